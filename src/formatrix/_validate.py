"""Input checks shared by every layer: they turn bad input into formatrix errors.

Private module. Each function returns a clean numpy array or raises with a message
that names the parameter, what was expected and what arrived.
"""

from __future__ import annotations

import numbers

import numpy as np

from .exceptions import FormatrixTypeError, FormatrixValueError


def _describe(value) -> str:
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape} and dtype {value.dtype}"
    return f"{type(value).__name__} {value!r}"[:120]


def float_array(value, name: str, *, ndim: int | None = None, shape: tuple | None = None) -> np.ndarray:
    """``value`` as a finite float64 array, checking its number of dimensions / shape.

    ``shape`` may hold ``None`` for a free axis.
    """
    if isinstance(value, (str, bytes, dict)):
        raise FormatrixTypeError(f"`{name}` must be an array of numbers, got {_describe(value)}")
    try:
        raw = np.asarray(value) if not isinstance(value, np.ndarray) else value
    except (TypeError, ValueError) as exc:
        raise FormatrixTypeError(f"`{name}` must be a (rectangular) array of numbers, got {_describe(value)}") from exc
    if raw.dtype.kind in "cbOSUV" and not (raw.dtype.kind == "O" and raw.size and all(
            isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) for v in raw.ravel())):
        what = {"c": "complex", "b": "boolean"}.get(raw.dtype.kind, "non-numeric")
        raise FormatrixTypeError(f"`{name}` must be an array of real numbers, got {what} values ({_describe(value)})")
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise FormatrixTypeError(f"`{name}` must be an array of numbers, got {_describe(value)}") from exc
    if ndim is not None and arr.ndim != ndim:
        raise FormatrixValueError(f"`{name}` must be {ndim}-dimensional, got shape {arr.shape}")
    if shape is not None:
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
            raise FormatrixValueError(f"`{name}` must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise FormatrixValueError(
            f"`{name}` must be finite, got {arr[tuple(bad)]} at index {tuple(int(b) for b in bad)}"
        )
    return arr


def positions(value, name: str = "positions", *, n: int | None = None) -> np.ndarray:
    """Agent positions, shape (n, d) with d >= 1."""
    arr = float_array(value, name, ndim=2)
    if arr.shape[1] < 1:
        raise FormatrixValueError(f"`{name}` must have shape (n, d) with d >= 1, got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise FormatrixValueError(f"`{name}` must have {n} rows (one per agent), got {arr.shape[0]}")
    return arr


def scalar(value, name: str, *, positive: bool = False, nonnegative: bool = False, unit: str = "") -> float:
    """A finite real scalar, optionally > 0 or >= 0."""
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, np.floating, np.integer)):
        raise FormatrixTypeError(f"`{name}` must be a real number, got {_describe(value)}")
    v = float(value)
    u = f" {unit}" if unit else ""
    if not np.isfinite(v):
        raise FormatrixValueError(f"`{name}` must be finite, got {v}")
    if positive and not v > 0:
        raise FormatrixValueError(f"`{name}` must be > 0{u}, got {v}")
    if nonnegative and not v >= 0:
        raise FormatrixValueError(f"`{name}` must be >= 0{u}, got {v}")
    return v


def per_item(value, name: str, count: int, *, positive: bool = False, nonnegative: bool = False,
             unit: str = "") -> np.ndarray:
    """A scalar broadcast to ``count`` items, or an array of ``count`` values."""
    arr = float_array(value, name)
    if arr.ndim == 0:
        arr = np.full(count, float(arr))
    elif arr.shape != (count,):
        raise FormatrixValueError(f"`{name}` must be a scalar or have shape ({count},), got {arr.shape}")
    u = f" {unit}" if unit else ""
    if positive and np.any(arr <= 0):
        k = int(np.argmax(arr <= 0))
        raise FormatrixValueError(f"`{name}` must be > 0{u}, got {arr[k]} at index {k}")
    if nonnegative and np.any(arr < 0):
        k = int(np.argmax(arr < 0))
        raise FormatrixValueError(f"`{name}` must be >= 0{u}, got {arr[k]} at index {k}")
    return arr


def gain_matrix(value, name: str, size: int, *, definite: bool = True) -> np.ndarray:
    """A gain: scalar (times identity), vector (diagonal) or symmetric positive (semi)definite matrix."""
    arr = float_array(value, name)
    if arr.ndim == 0:
        arr = float(arr) * np.eye(size)
    elif arr.ndim == 1:
        if arr.shape != (size,):
            raise FormatrixValueError(f"`{name}` as a diagonal must have shape ({size},), got {arr.shape}")
        arr = np.diag(arr)
    elif arr.shape != (size, size):
        raise FormatrixValueError(f"`{name}` must be a scalar, a ({size},) diagonal or a ({size}, {size}) matrix, got shape {arr.shape}")
    if not np.allclose(arr, arr.T, rtol=1e-12, atol=1e-12):
        raise FormatrixValueError(f"`{name}` must be symmetric, got a matrix with max |G - G^T| = {np.abs(arr - arr.T).max():.3g}")
    eig = np.linalg.eigvalsh(arr)
    if definite and eig.min() <= 0:
        raise FormatrixValueError(f"`{name}` must be positive definite, got smallest eigenvalue {eig.min():.6g}")
    if not definite and eig.min() < -1e-12 * max(1.0, abs(eig.max())):
        raise FormatrixValueError(f"`{name}` must be positive semidefinite, got smallest eigenvalue {eig.min():.6g}")
    return arr

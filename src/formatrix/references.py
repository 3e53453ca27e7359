"""Reference signals with exact first and second time derivatives.

A reference is a callable ``ref(t) -> (value, velocity, acceleration)``, each of shape
``(k,)`` for a scalar t (or ``(..., k)`` for an array of times (...)). Built from data only:
no user text is ever evaluated. Each reference is written once, against the array API
(``t`` may be a float, a numpy array or a JAX array), and registered as a pytree so that
every engine evaluates the same definition.
"""

from __future__ import annotations

import bisect
from abc import ABC, abstractmethod
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from . import _validate
from ._backend import ScalarNamespace, as_float, concat_last, is_numpy, namespace, pytree, stack
from .exceptions import FormatrixTypeError, FormatrixValueError

__all__ = ["Reference", "ConstantReference", "PaperPath", "HelixPath", "WaypointSpline", "StackedReference"]


class Reference(ABC):
    """Interface: ``size`` (k) and ``evaluate(t) -> (value, d/dt, d2/dt2)``, each (..., k) for t (...).

    ``evaluate`` must be written against the array API (``xp = namespace(t)``), and the class
    registered with :func:`formatrix._backend.pytree`."""

    size: int

    @abstractmethod
    def evaluate(self, t):
        """``(value, d/dt, d2/dt2)`` at time t [s] (float or array (...)), each (..., k).

        Parameters
        ----------
        t : float or (...) array [s]
            Time (a batch: one time per sample).
        """

    def __call__(self, t):
        return self.evaluate(t)

    def params(self) -> dict:
        """The parameters as plain data (for saving a configuration)."""
        return {"type": type(self).__name__}


@pytree(data=("value",))
@dataclass(frozen=True, eq=False, init=False, kw_only=True)
class ConstantReference(Reference):
    """A constant value; derivatives are zero.

    Parameters
    ----------
    value : float or (k,) array
        The constant value (any unit: that of the signal it stands for).

    >>> ConstantReference(value=[1.0, 2.0])(3.0)[0]
    array([1., 2.])
    """

    value: np.ndarray

    def __init__(self, *, value):
        v = np.atleast_1d(_validate.float_array(value, "value")).astype(float)
        v.flags.writeable = False
        object.__setattr__(self, "value", v)

    @property
    def size(self) -> int:
        """Number of components k."""
        return int(self.value.shape[0])

    @cached_property
    def _zero(self) -> np.ndarray:
        """The rates at one time, made once (read-only; the rhs asks on every call)."""
        zero = np.zeros_like(np.asarray(self.value, dtype=float))
        zero.flags.writeable = False
        return zero

    def evaluate(self, t):
        if type(t) in _PLAIN:                       # one time as a number: no array to build
            return self.value, self._zero, self._zero
        t = as_float(t)
        xp = namespace(t, self.value)
        v = self.value if t.ndim == 0 else xp.broadcast_to(self.value, tuple(t.shape) + tuple(self.value.shape))
        z = xp.zeros_like(v)
        return v, z, z

    def params(self) -> dict:
        return {"type": "constant", "value": self.value.tolist()}


@pytree(data=(), static=("start", "displacement", "amplitude", "duration"))
@dataclass(frozen=True, eq=False, kw_only=True)
class PaperPath(Reference):
    """The reconstructed reference path of the paper's scenarios (``docs/paper_scenarios.md``).

    With ``tau = clip(t / T, 0, 1)`` and ``s = 10 tau^3 - 15 tau^4 + 6 tau^5``:
    ``x = x0 + dx s``, ``y = y0 + dy s + A sin(2 pi s)``. Defaults: start (-6, 5),
    displacement (12, -4), amplitude 2 m, duration T = 50 s. Derivatives are exact
    (chain rule through s; s' and s'' vanish at tau = 0 and 1, so the path is C2).

    Parameters
    ----------
    start : (2,) [m]
        ``(x0, y0)`` (default (-6, 5)).
    displacement : (2,) [m]
        ``(dx, dy)`` from start to end (default (12, -4)).
    amplitude : float [m]
        Amplitude A of the sine in y (default 2).
    duration : float [s], > 0
        Time T of the motion (default 50).

    >>> p = PaperPath()
    >>> p(0.0)[0], p(50.0)[0], p(80.0)[1]
    (array([-6.,  5.]), array([6., 1.]), array([0., 0.]))
    """

    start: tuple = (-6.0, 5.0)
    displacement: tuple = (12.0, -4.0)
    amplitude: float = 2.0
    duration: float = 50.0
    size = 2

    def __post_init__(self):
        _validate.float_array(self.start, "start", shape=(2,))
        _validate.float_array(self.displacement, "displacement", shape=(2,))
        _validate.scalar(self.amplitude, "amplitude")
        _validate.scalar(self.duration, "duration", positive=True, unit="s")

    @cached_property
    def _numbers(self) -> tuple:
        """``(x0, y0, dx, dy, A, T)`` as floats (the rhs evaluates the path on every call)."""
        return tuple(float(v) for v in (*self.start, *self.displacement, self.amplitude, self.duration))

    def evaluate(self, t):
        t, xp = _time(t)
        x0, y0, dx, dy, A, T = self._numbers
        s, ds, dds = _quintic_ramp(t, T, xp)
        w = 2 * np.pi
        ws = w * s
        sn, cs = xp.sin(ws), xp.cos(ws)
        x = x0 + dx * s
        y = y0 + dy * s + A * sn
        vx = dx * ds
        gy = dy + A * w * cs                # dy/ds
        vy = gy * ds
        ax = dx * dds
        ay = gy * dds - A * w**2 * sn * (ds * ds)
        if xp is _Floats:       # one time: plain numbers
            return np.array((x, y)), np.array((vx, vy)), np.array((ax, ay))
        return stack([x, y]), stack([vx, vy]), stack([ax, ay])

    def params(self) -> dict:
        return {"type": "paper_path", "start": list(self.start), "displacement": list(self.displacement),
                "amplitude": self.amplitude, "duration": self.duration}


class _Floats(ScalarNamespace):
    """:class:`~formatrix._backend.ScalarNamespace` with ``pow``: the namespace of a reference
    evaluated at one time given as a plain number (what the numpy engine's solver and the fused
    rhs of large teams pass): Python floats, the same IEEE
    operations as numpy's on one value at a tenth of their per-call cost, and the same values as
    before this namespace, when one time ran through numpy's 0-d arrays and scalars: the ramp's
    powers of a numpy scalar were C's ``pow``, as Python's ``**`` is (numpy's ``power`` on arrays
    differs from it in the last bit for about one number in twenty), a square of a 0-d array
    numpy's own ``x * x``; ``math``'s sine and cosine give numpy's values bit for bit (300,000
    random angles, on the project's machine)."""

    @staticmethod
    def pow(x, k):
        """``x ** k`` of a float (C's ``pow``)."""
        return x ** k


def _time(t):
    """``(t, xp)`` for a reference's ``evaluate``: a plain number (or a 0-d numpy array) as a Python
    float with :class:`_Floats`, anything else as a float array with its namespace."""
    if type(t) in _PLAIN or (type(t) is np.ndarray and t.ndim == 0):
        return float(t), _Floats
    t = as_float(t)
    return t, namespace(t)


_PLAIN = (float, int, np.float64)


def _quintic_ramp(t, T: float, xp=None):
    """``s = 10 tau^3 - 15 tau^4 + 6 tau^5``, ``tau = clip(t / T, 0, 1)``, with s' and s'' [1/s, 1/s^2]
    (zero outside (0, T)): a C2 ramp from 0 to 1 that starts and ends at rest. ``xp``: the
    namespace of t (default ``namespace(t)``; :class:`_Floats` for a plain number)."""
    xp = namespace(t) if xp is None else xp
    tau = xp.minimum(xp.maximum(t / T, 0.0), 1.0)
    inside = (t > 0) & (t < T)
    # each power once (the rhs evaluates this on every call)
    t2, t3, t4 = xp.pow(tau, 2), xp.pow(tau, 3), xp.pow(tau, 4)
    s = 10 * t3 - 15 * t4 + 6 * xp.pow(tau, 5)
    ds = xp.where(inside, (30 * t2 - 60 * t3 + 30 * t4) / T, 0.0)
    dds = xp.where(inside, (60 * tau - 180 * t2 + 120 * t3) / T**2, 0.0)
    return s, ds, dds


@pytree(data=(), static=("center", "radius", "turns", "climb", "phase_deg", "duration"))
@dataclass(frozen=True, eq=False, kw_only=True)
class HelixPath(Reference):
    """A climbing helix in space, at rest at both ends: with the ramp s(t) of :class:`PaperPath`,
    ``phi = phase + 2 pi turns s``, ``x = cx + R cos phi``, ``y = cy + R sin phi``,
    ``z = z0 + climb s``. Derivatives are exact (chain rule through s).

    Parameters
    ----------
    center : (3,) [m]
        ``(cx, cy, z0)``: the axis of the helix and the height it starts at.
    radius : float [m], > 0
        Radius R.
    turns : float
        Turns over the motion (negative: clockwise seen from above).
    climb : float [m]
        Height gained over the motion.
    phase_deg : float [deg]
        Angle phi of the start point about the axis (default 0: on the +x side).
    duration : float [s], > 0
        Time T of the motion.

    >>> h = HelixPath(center=(0, 0, 1), radius=2.0, turns=1.0, climb=3.0, duration=10.0)
    >>> h(0.0)[0].round(12) + 0.0, h(10.0)[0].round(12) + 0.0, h(12.0)[1]
    (array([2., 0., 1.]), array([2., 0., 4.]), array([0., 0., 0.]))
    """

    center: tuple = (0.0, 0.0, 0.0)
    radius: float = 1.0
    turns: float = 1.0
    climb: float = 0.0
    phase_deg: float = 0.0
    duration: float = 30.0
    size = 3

    def __post_init__(self):
        object.__setattr__(self, "center", tuple(float(v) for v in _validate.float_array(self.center, "center", shape=(3,))))
        for name, kw in (("radius", {"positive": True, "unit": "m"}), ("turns", {}), ("climb", {"unit": "m"}),
                         ("phase_deg", {"unit": "deg"}), ("duration", {"positive": True, "unit": "s"})):
            object.__setattr__(self, name, _validate.scalar(getattr(self, name), name, **kw))
        # extreme but finite values can overflow the path or its derivatives: an error naming the
        # keys instead of a numpy warning and an infinite reference
        try:
            with np.errstate(all="ignore"):
                samples = self.evaluate(np.linspace(0.0, self.duration, 9))
            finite = all(np.all(np.isfinite(a)) for a in samples)
        except OverflowError:
            finite = False
        if not finite:
            raise FormatrixValueError(
                f"the helix with `center` = {list(self.center)}, `radius` = {self.radius:g} m, `turns` = {self.turns:g}, "
                f"`climb` = {self.climb:g} m, `phase_deg` = {self.phase_deg:g} and `duration` = {self.duration:g} s "
                "has a position, velocity or acceleration that is not finite: the values are out of range")

    def evaluate(self, t):
        t, xp = _time(t)
        s, ds, dds = _quintic_ramp(t, float(self.duration), xp)
        cx, cy, z0 = self.center
        R, k = float(self.radius), 2 * np.pi * float(self.turns)
        phi = np.radians(float(self.phase_deg)) + k * s
        c, sn = xp.cos(phi), xp.sin(phi)
        w, al = k * ds, k * dds                                   # phi', phi''
        pos = stack([cx + R * c, cy + R * sn, z0 + self.climb * s])
        vel = stack([-R * sn * w, R * c * w, self.climb * ds])
        acc = stack([-R * (sn * al + c * w * w), R * (c * al - sn * w * w), self.climb * dds])
        return pos, vel, acc

    def params(self) -> dict:
        return {"type": "helix", "center": list(self.center), "radius": self.radius, "turns": self.turns,
                "climb": self.climb, "phase_deg": self.phase_deg, "duration": self.duration}


#: Splines with up to this many pieces are evaluated piece by piece in JAX (see WaypointSpline).
UNROLL_PIECES = 32


@pytree(data=("_breaks", "_coefficients"), static=("times", "points"))
@dataclass(frozen=True, eq=False, init=False, kw_only=True)
class WaypointSpline(Reference):
    """A C2 quintic spline through waypoints (scipy ``make_interp_spline``, k = 5), at rest at both ends.

    Velocity and acceleration are zero at the first and last waypoint, so holding the
    first point before and the last point after keeps the reference C2 everywhere
    (the feed-forward ``M r*''`` never jumps).

    Parameters
    ----------
    times : (w,) strictly increasing [s]
    points : (w, k) waypoints

    >>> ref = WaypointSpline(times=[0, 10], points=[[0, 0], [5, 5]])
    >>> ref(10.0)[0], ref(20.0)[1]
    (array([5., 5.]), array([0., 0.]))
    """

    times: np.ndarray
    points: np.ndarray

    def __init__(self, *, times, points):
        t = _validate.float_array(times, "times", ndim=1)
        p = _validate.float_array(points, "points")
        if p.ndim == 1:
            p = p[:, None]
        if t.shape[0] < 2:
            raise FormatrixValueError(f"`times` needs at least 2 waypoints, got {t.shape[0]}")
        if p.shape[0] != t.shape[0]:
            raise FormatrixValueError(f"`points` must have one row per time ({t.shape[0]}), got {p.shape[0]}")
        if np.any(np.diff(t) <= 0):
            k = int(np.argmax(np.diff(t) <= 0))
            raise FormatrixValueError(f"`times` must be strictly increasing, got {t[k]} then {t[k + 1]}")
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "points", p)
        rest = [(1, np.zeros(p.shape[1])), (2, np.zeros(p.shape[1]))]
        from scipy.interpolate import make_interp_spline   # at first use: scipy.interpolate costs 0.3 s to import

        spline = make_interp_spline(t, p, k=5, bc_type=(rest, rest), axis=0)
        breaks, coef = _power_basis(spline)
        object.__setattr__(self, "_breaks", breaks)
        object.__setattr__(self, "_coefficients", coef)

    @property
    def size(self) -> int:
        """Number of components k (columns of ``points``)."""
        return int(self.points.shape[1])

    def evaluate(self, t):
        """The spline and its first two derivatives by Horner's rule on its power-basis pieces
        (scipy fits it; the evaluation is array-API code, the same in every engine)."""
        if type(t) in _PLAIN or (type(t) is np.ndarray and t.ndim == 0):
            return self._evaluate_one(float(t))
        t = as_float(t)
        xp = namespace(t, self._breaks)
        x, C = self._breaks, self._coefficients              # (w,), (3, k+1, w-1, comp)
        shape = tuple(t.shape)
        tf = xp.reshape(t, (-1,))
        tc = xp.minimum(xp.maximum(tf, self.times[0]), self.times[-1])
        if not is_numpy(tc) and x.shape[0] - 1 <= UNROLL_PIECES:
            return self._evaluate_unrolled(xp, tf, tc, shape)
        i = xp.minimum(xp.maximum(xp.searchsorted(x, tc, side="right") - 1, 0), x.shape[0] - 2)
        h = (tc - xp.take(x, i, axis=0))[:, None]
        # at and beyond the end waypoints the spline is at rest: its derivatives are exactly 0
        inside = ((tf > self.times[0]) & (tf < self.times[-1]))[:, None]
        outs = []
        for q in range(3):
            acc = xp.take(C[q, 0], i, axis=0)
            for p in range(1, C.shape[1]):
                acc = acc * h + xp.take(C[q, p], i, axis=0)             # (B, comp)
            acc = acc if q == 0 else xp.where(inside, acc, 0.0)
            outs.append(xp.reshape(acc, shape + (C.shape[-1],)))
        return tuple(outs)

    def _evaluate_one(self, t: float):
        """:meth:`evaluate` at one time given as a number (what the numpy engine's solver passes): the
        piece found by ``bisect`` and Horner's rule on its coefficients of the value and both
        derivatives at once (3, comp), the same operations value by value as the array branch."""
        x, C = self._breaks, self._coefficients
        t0, t1 = float(self.times[0]), float(self.times[-1])
        tc = min(max(t, t0), t1)
        i = min(max(bisect.bisect_right(x, tc) - 1, 0), x.shape[0] - 2)     # searchsorted(side="right") - 1
        h = tc - float(x[i])
        Ci = C[:, :, i, :]                                                   # (3, k+1, comp)
        acc = Ci[:, 0]
        for p in range(1, C.shape[1]):
            acc = acc * h + Ci[:, p]
        if not t0 < t < t1:             # at rest at and beyond the end waypoints: derivatives exactly 0
            zero = np.zeros(C.shape[-1])
            return acc[0], zero, zero.copy()
        return acc[0], acc[1], acc[2]

    def _evaluate_unrolled(self, xp, tf, tc, shape):
        """:meth:`evaluate` for JAX with few pieces: each piece's polynomial where t lies in it, summed
        (only elementwise operations: no search, no gather, so the batch-last engine keeps every
        primitive; ``searchsorted`` and ``take`` would go through vmap)."""
        x, C = self._breaks, self._coefficients
        w = x.shape[0]
        inside = ((tf > self.times[0]) & (tf < self.times[-1]))[:, None]
        outs = [0.0, 0.0, 0.0]
        for k in range(w - 1):
            # piece k holds x[k] <= t < x[k+1] (the last piece also its right end), as searchsorted - 1
            conds = ([tc >= x[k]] if k > 0 else []) + ([tc < x[k + 1]] if k < w - 2 else [])
            mask = (conds[0] & conds[1] if len(conds) == 2 else conds[0] if conds else tc == tc)[:, None]
            h = (tc - x[k])[:, None]
            for q in range(3):
                acc = C[q, 0, k] + 0.0 * h
                for p in range(1, C.shape[1]):
                    acc = acc * h + C[q, p, k]
                outs[q] = outs[q] + xp.where(mask, acc, 0.0)
        return tuple(xp.reshape(o if q == 0 else xp.where(inside, o, 0.0), shape + (C.shape[-1],))
                     for q, o in enumerate(outs))

    def params(self) -> dict:
        return {"type": "waypoints", "times": self.times.tolist(), "points": self.points.tolist()}


@pytree(data=("parts",))
@dataclass(frozen=True, eq=False, init=False, kw_only=True)
class StackedReference(Reference):
    """Concatenate references component-wise (e.g. a path (x, y) and a constant angle).

    Parameters
    ----------
    parts : sequence of Reference
        The references, concatenated in order (sizes add up).

    >>> ref = StackedReference(parts=(PaperPath(), ConstantReference(value=[np.pi / 3])))
    >>> ref.size, ref(0.0)[0].round(4)
    (3, array([-6.    ,  5.    ,  1.0472]))
    """

    parts: tuple

    def __init__(self, *, parts):
        parts = tuple(parts)
        if not parts:
            raise FormatrixValueError("`parts` must hold at least one Reference, got none")
        for k, part in enumerate(parts):
            if not isinstance(part, Reference):
                raise FormatrixTypeError(f"`parts[{k}]` must be a Reference, got {type(part).__name__}")
        object.__setattr__(self, "parts", parts)

    @property
    def size(self) -> int:
        """Number of components: the sum over the parts."""
        return sum(p.size for p in self.parts)

    def evaluate(self, t):
        outs = [p.evaluate(t) for p in self.parts]
        if type(t) in _PLAIN:       # one time: (k_i,) numpy parts, joined by numpy's C loop
            return tuple(np.concatenate([o[i] for o in outs]) for i in range(3))
        return tuple(concat_last([o[i] for o in outs]) for i in range(3))

    def params(self) -> dict:
        return {"type": "stacked", "parts": [p.params() for p in self.parts]}


def _power_basis(spline):
    """A scipy BSpline (values along axis 0) as breakpoints x (w,) and the power-basis
    coefficients of its value, first and second derivative, C (3, k+1, w-1, comp)."""
    c = spline.c.reshape(spline.c.shape[0], -1)
    from scipy.interpolate import PPoly

    parts = [PPoly.from_spline((spline.t, c[:, j], spline.k)) for j in range(c.shape[1])]
    x = parts[0].x
    keep = np.flatnonzero(np.diff(x) > 0)                  # drop the zero-length end intervals
    k1 = parts[0].c.shape[0]
    C = np.zeros((3, k1, keep.size, len(parts)))
    for q in range(3):
        for j, pp in enumerate(parts):
            dq = pp.derivative(q) if q else pp
            C[q, k1 - dq.c.shape[0]:, :, j] = dq.c[:, keep]
    return np.append(x[keep], x[keep[-1] + 1]), C

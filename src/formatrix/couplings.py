"""Elementary Coupling Blocks (ECBs): virtual springs H(zt) and dampers b, vectorised over edges.

A coupling is the spring part of an ECB: an energy ``H(zt)`` of the length error
``zt = z - z*`` on every edge, with force ``f_r = dH/dzt`` (positive attracts) and
stiffness ``d2H/dzt2``. The damper is the per-edge coefficient ``b_k`` [N s/m] kept
beside it by the controllers (paper eq. model_ECBk: ``f = dH/dzt + b zeta``).

To add a Hamiltonian, subclass :class:`Coupling` in one place and provide ``energy``,
``force`` and ``stiffness``: pure functions of ``zt`` (..., m) written against the array API
(``xp = namespace(zt)``), batch-first, so that the numpy engine, the JAX engine and the
controller alone all evaluate the same definition; decorate it with
:func:`formatrix._backend.pytree` naming its array parameters (``docs/architecture.md``).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from . import _validate
from ._backend import as_float, namespace, pytree
from .exceptions import FormatrixTypeError, FormatrixValueError

__all__ = ["Coupling", "BarrierSpring", "QuadraticSpring", "CompositeCoupling"]


class Coupling(ABC):
    """Interface of a spring Hamiltonian on m edges.

    Subclasses hold ``z_star`` (shape (m,), [m]) and implement, for ``zt`` of shape (..., m)
    (leading batch axes broadcast) in any array-API namespace:

    * ``energy(zt) -> (..., m)`` [J], with minimum 0 at ``zt = 0``;
    * ``force(zt) -> (..., m)`` [N], ``dH/dzt``;
    * ``stiffness(zt) -> (..., m)`` [N/m], ``d2H/dzt2``.
    """

    z_star: np.ndarray

    #: The force as arithmetic on plain values, ``force_law(where, zt, *law_parameters)``, or None.
    #: A coupling that gives it writes :meth:`force` as this one function, called with its
    #: namespace's ``where`` (numpy or JAX arrays); the fused kernel of large graphs compiles
    #: the same function with numba for one edge at a time (floats, a scalar ``where``;
    #: ``formatrix._backend.fused_formation_forces``). Only operators, ``where`` and constants:
    #: no namespace calls.
    force_law = None

    @property
    def law_parameters(self) -> tuple:
        """The per-edge parameter arrays (m,) that :attr:`force_law` takes after ``zt``, in order."""
        return ()

    @property
    def m(self) -> int:
        """Number of edges."""
        return int(self.z_star.shape[0])

    @abstractmethod
    def energy(self, zt):
        """The spring energy ``H(zt)`` per edge [J], for zt (..., m) [m].

        Parameters
        ----------
        zt : (..., m) array [m]
            Edge length errors ``z - z*``.
        """

    @abstractmethod
    def force(self, zt):
        """The spring force ``dH/dzt`` per edge [N] (positive attracts), for zt (..., m) [m].

        Parameters
        ----------
        zt : (..., m) array [m]
            Edge length errors ``z - z*``.
        """

    @abstractmethod
    def stiffness(self, zt):
        """The stiffness ``d2H/dzt2`` per edge [N/m], for zt (..., m) [m].

        Parameters
        ----------
        zt : (..., m) array [m]
            Edge length errors ``z - z*``.
        """

    def total_energy(self, zt) -> float:
        """``H_s(zt) = sum_k H_k(zt_k)`` [J].

        Parameters
        ----------
        zt : (..., m) array [m]
            Edge length errors ``z - z*``.
        """
        return float(np.sum(self.energy(as_float(zt))))

    def params(self) -> dict:
        """The parameters as plain lists (for saving a configuration)."""
        return {"type": type(self).__name__}

    def on_edges(self, keep, z_star_new):
        """The same coupling on another edge list (a topology change): new edge k is old edge
        ``keep[k]``, or an added one (``keep[k] = -1``) with rest length ``z_star_new[k]`` [m] and
        the per-edge parameters the old edges share. Generic over the subclass's per-edge fields
        (those of shape (m,)), which its constructor must accept by name.

        Parameters
        ----------
        keep : (m_new,) int array
            For each new edge, the index of the old edge it was, or -1 for an added edge.
        z_star_new : (m_new,) array [m]
            Rest lengths of the new edges (those of added edges are used).
        """
        from dataclasses import fields

        from .graph import remap_edge_values

        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray) and v.shape == (self.m,):
                kw[f.name] = remap_edge_values(v, keep, f.name, z_star_new if f.name == "z_star" else None)
            else:
                kw[f.name] = v
        return type(self)(**kw)


def _zstar(z_star, m):
    return _validate.per_item(z_star, "z_star", m if m is not None else np.size(z_star), positive=True, unit="m")


@pytree(data=("z_star", "mu"))
@dataclass(frozen=True, eq=False, init=False, kw_only=True)
class BarrierSpring(Coupling):
    """The paper's barrier Hamiltonian (Section IX):

    ``H(zt) = mu (zt + z*^3 / (2 (zt + z*)^2) - z*/2)`` for ``zt < 0`` (compression),
    ``H(zt) = (3 / (2 z*)) mu zt^2`` for ``zt >= 0`` (traction).

    H is C2 at ``zt = 0`` (force 0, stiffness ``3 mu / z*`` on both sides) and its
    force ``mu (1 - z*^3 / z^3)`` tends to ``-inf`` as the distance ``z = zt + z*`` tends
    to 0, which keeps coupled agents apart.

    Parameters
    ----------
    z_star : float or (m,) array [m], > 0
        Rest lengths (desired distances).
    mu : float or (m,) array [N], > 0
        Strength ``mu_R``.
    m : int, optional
        Number of edges when both parameters are scalars (default 1).

    >>> s = BarrierSpring(z_star=1.5, mu=10.0)
    >>> s.energy(np.array([0.0, 0.5]))
    array([0. , 2.5])
    >>> s.force(np.array([0.0, -1.0]))
    array([   0., -260.])
    """

    z_star: np.ndarray
    mu: np.ndarray

    def __init__(self, *, z_star, mu, m: int | None = None):
        if m is None:
            m = max(np.size(z_star), np.size(mu))
        object.__setattr__(self, "z_star", _zstar(z_star, m))
        object.__setattr__(self, "mu", _validate.per_item(mu, "mu", m, positive=True, unit="N"))

    def energy(self, zt):
        zt = as_float(zt)
        xp = namespace(zt)
        zs, mu = self.z_star, self.mu
        z = zt + zs
        # mu (zt + z*^3 / (2 z^2) - z*/2) over a common denominator: mu zt^2 (3 z* + 2 zt) / (2 z^2).
        # Same function, but free of the cancellation that made H slightly negative for small |zt|.
        with np.errstate(all="ignore"):      # overflow to inf is the answer for huge stretches
            comp = mu * zt**2 * (3.0 * zs + 2.0 * zt) / (2.0 * z**2)
            return xp.where(zt < 0, xp.where(z > 0, comp, np.inf), 1.5 * mu * zt**2 / zs)

    @staticmethod
    def force_law(where, zt, z_star, mu):
        """``dH/dzt`` [N] from plain values (arrays of any namespace, or floats with a scalar
        ``where``): the one definition of the barrier force.

        Parameters
        ----------
        where : callable
            ``where(condition, a, b)`` of the values' namespace.
        zt : array or float [m]
            Length errors ``z - z*``.
        z_star, mu : arrays or floats [m], [N]
            Rest lengths and strengths.
        """
        z = zt + z_star
        # mu (1 - z*^3 / z^3) written as mu zt (z^2 + z z* + z*^2) / z^3 (no cancellation near zt = 0)
        comp = mu * zt * (z**2 + z * z_star + z_star**2) / z**3
        return where(zt < 0, where(z > 0, comp, -math.inf), 3.0 * mu * zt / z_star)

    @property
    def law_parameters(self) -> tuple:
        return (self.z_star, self.mu)

    def force(self, zt):
        zt = as_float(zt)
        with np.errstate(all="ignore"):
            return self.force_law(namespace(zt).where, zt, self.z_star, self.mu)

    def stiffness(self, zt):
        zt = as_float(zt)
        xp = namespace(zt)
        zs, mu = self.z_star, self.mu
        z = zt + zs
        with np.errstate(all="ignore"):
            comp = 3.0 * mu * zs**3 / z**4
            return xp.where(zt < 0, xp.where(z > 0, comp, np.inf), 3.0 * mu / zs + 0.0 * zt)

    def params(self) -> dict:
        return {"type": "barrier", "z_star": self.z_star.tolist(), "mu": self.mu.tolist()}

    def __repr__(self) -> str:
        return f"BarrierSpring(m={self.m})"


@pytree(data=("z_star", "k"))
@dataclass(frozen=True, eq=False, init=False, kw_only=True)
class QuadraticSpring(Coupling):
    """A linear spring ``H(zt) = k zt^2 / 2`` (no collision barrier).

    Parameters
    ----------
    z_star : float or (m,) array [m], > 0
    k : float or (m,) array [N/m], > 0
    m : int, optional
        Number of edges when both parameters are scalars (default 1).

    >>> QuadraticSpring(z_star=1.0, k=4.0).force(np.array([0.5]))
    array([2.])
    """

    z_star: np.ndarray
    k: np.ndarray

    def __init__(self, *, z_star, k, m: int | None = None):
        if m is None:
            m = max(np.size(z_star), np.size(k))
        object.__setattr__(self, "z_star", _zstar(z_star, m))
        object.__setattr__(self, "k", _validate.per_item(k, "k", m, positive=True, unit="N/m"))

    def energy(self, zt):
        return 0.5 * self.k * as_float(zt) ** 2

    @staticmethod
    def force_law(where, zt, k):
        """``k zt`` [N] from plain values: the one definition of the linear spring's force.

        Parameters
        ----------
        where : callable
            ``where(condition, a, b)`` of the values' namespace (unused: no branch).
        zt : array or float [m]
            Length errors ``z - z*``.
        k : array or float [N/m]
            Stiffnesses.
        """
        return k * zt

    @property
    def law_parameters(self) -> tuple:
        return (self.k,)

    def force(self, zt):
        return self.force_law(None, as_float(zt), self.k)

    def stiffness(self, zt):
        return self.k + 0.0 * as_float(zt)

    def params(self) -> dict:
        return {"type": "quadratic", "z_star": self.z_star.tolist(), "k": self.k.tolist()}

    def __repr__(self) -> str:
        return f"QuadraticSpring(m={self.m})"


@pytree(data=("z_star", "couplings"), static=("_index", "_inverse"))
@dataclass(frozen=True, eq=False, init=False, kw_only=True)
class CompositeCoupling(Coupling):
    """Different Hamiltonians on different edges: ``parts`` is a list of ``(edge_indices, coupling)``.

    Every edge belongs to exactly one part.

    Parameters
    ----------
    m : int
        Number of edges.
    parts : sequence of (edge_indices, Coupling)
        The couplings and the edges each acts on; every edge in exactly one part.

    >>> c = CompositeCoupling(m=2, parts=[([0], BarrierSpring(z_star=1.0, mu=10.0)),
    ...                               ([1], QuadraticSpring(z_star=2.0, k=4.0))])
    >>> c.z_star, c.force(np.array([0.5, 0.5]))
    (array([1., 2.]), array([15.,  2.]))
    """

    z_star: np.ndarray
    couplings: tuple

    def on_edges(self, keep, z_star_new):
        """Not supported: which part's Hamiltonian an added edge gets would be a guess.

        Parameters
        ----------
        keep : (m_new,) int array
            For each new edge, the index of the old edge it was, or -1 for an added edge.
        z_star_new : (m_new,) array [m]
            Rest lengths of the new edges (those of added edges are used).
        """
        raise FormatrixValueError("a topology change on a per-edge mix of Hamiltonians (CompositeCoupling) is not "
                                  "supported; give every edge the same [ecb] Hamiltonian")

    def __init__(self, *, m: int, parts):
        owner = np.full(int(m), -1)
        clean = []
        for p, (idx, coupling) in enumerate(parts):
            idx = np.asarray(idx, dtype=np.int64).ravel()
            if not isinstance(coupling, Coupling):
                raise FormatrixTypeError(f"part {p}: expected a Coupling, got {type(coupling).__name__}")
            if idx.size != coupling.m:
                raise FormatrixValueError(f"part {p}: {idx.size} edges but its coupling has {coupling.m}")
            if np.any((idx < 0) | (idx >= m)):
                raise FormatrixValueError(f"part {p}: edge index out of range 0..{m - 1}")
            uniq, counts = np.unique(idx, return_counts=True)
            if np.any(counts > 1):
                raise FormatrixValueError(f"part {p} lists edge {int(uniq[np.argmax(counts > 1)])} twice")
            if np.any(owner[idx] >= 0):
                k = int(idx[np.argmax(owner[idx] >= 0)])
                raise FormatrixValueError(f"edge {k} is given two Hamiltonians (parts {owner[k]} and {p})")
            owner[idx] = p
            clean.append((idx, coupling))
        if np.any(owner < 0):
            raise FormatrixValueError(f"edge {int(np.argmax(owner < 0))} has no Hamiltonian")
        zs = np.empty(int(m))
        for idx, c in clean:
            zs[idx] = c.z_star
        object.__setattr__(self, "z_star", zs)
        object.__setattr__(self, "couplings", tuple(c for _, c in clean))
        # the edges of each part, and the permutation that puts the parts' outputs back in edge order
        object.__setattr__(self, "_index", tuple(idx for idx, _ in clean))
        object.__setattr__(self, "_inverse", np.argsort(np.concatenate([idx for idx, _ in clean]), kind="stable"))

    @property
    def parts(self) -> tuple:
        """``((edge_indices, coupling), ...)``, one pair per part."""
        return tuple(zip(self._index, self.couplings))

    def _map(self, method, zt):
        zt = as_float(zt)
        xp = namespace(zt)
        outs = [getattr(c, method)(xp.take(zt, idx, axis=-1)) for idx, c in zip(self._index, self.couplings)]
        return xp.take(xp.concat(outs, axis=-1), self._inverse, axis=-1)

    def energy(self, zt):
        return self._map("energy", zt)

    def force(self, zt):
        return self._map("force", zt)

    def stiffness(self, zt):
        return self._map("stiffness", zt)

    def params(self) -> dict:
        return {"type": "composite", "parts": [{"edges": i.tolist(), **c.params()} for i, c in self.parts]}

"""The port-Hamiltonian structure of the Interconnected Physical Structure (paper Section IV).

Full form, state ``x = (r, p, zt)`` of length ``2 d n + m`` (eq. dynamics_CbI_1)::

    xdot = (J(x) - R(x)) grad W(x) + g nu
    J = [[0, I, 0], [-I, 0, -F^T], [0, F, 0]],   R = diag(0, F^T B F, 0)
    W(p, zt) = p^T M^-1 p / 2 + H_s(zt),          grad W = (0, M^-1 p, f_r(zt))

Reduced form on the Casimir leaf Omega_c (``zt = F(r) r - z*``), state ``(r, p)``::

    J_c = [[0, I], [-I, 0]],  R_c = diag(0, F^T B F),  W_c(r, p) = H_p(p) + H_s(F(r) r - z*)

and ``grad_r W_c = F(r)^T f_r`` by Lemma 1. The Casimir is ``K(r, zt) = F(r) r - zt``.

These are the paper's matrices, built dense for analysis and tests; the simulator uses
the matrix-free products of :mod:`formatrix.geometry` instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _validate
from .couplings import Coupling
from .exceptions import FormatrixValueError
from .geometry import formation_matrix, formation_product, formation_transpose_product, _units
from .graph import Graph

__all__ = ["IPSModel", "casimir"]


def casimir(positions, edges, zt) -> np.ndarray:
    """The Casimir ``K(r, zt) = F(r) r - zt = z - zt``, shape (m,) [m].

    Constant along the IPS dynamics; equal to ``z*`` on the leaf Omega_c.

    Parameters
    ----------
    positions : (n, d) array [m]
        Agent positions, one row per agent.
    edges : (m, 2) int array or Graph edges
        Oriented edges ``(i, j)``, 0-based agent indices.
    zt : (m,) array [m]
        The controller state (edge length errors).

    >>> casimir([[0, 0], [3, 4]], [(0, 1)], [1.0])
    array([4.])
    """
    F = formation_matrix(positions, edges)
    r = np.asarray(positions, dtype=float).ravel()
    return F @ r - np.asarray(zt, dtype=float)


@dataclass(frozen=True, eq=False, kw_only=True)
class IPSModel:
    """The IPS of n point masses coupled by m ECBs, as a port-Hamiltonian system.

    Parameters
    ----------
    graph : Graph
    coupling : Coupling
        Spring Hamiltonians on the m edges.
    damping : (m,) array [N s/m], >= 0
        Damper coefficients ``b_k`` (B = diag(b)).
    masses : (n,) array [kg], > 0
    d : int
        Dimension of the space (2 in the paper).

    The flat state ``x = (r, p, zt)`` is packed / unpacked only by :meth:`pack` / :meth:`unpack`.
    """

    graph: Graph
    coupling: Coupling
    damping: np.ndarray
    masses: np.ndarray
    d: int = 2

    def __post_init__(self):
        n, m = self.graph.n, self.graph.m
        if self.coupling.m != m:
            raise FormatrixValueError(f"`coupling` is defined on {self.coupling.m} edges, the graph has {m}")
        object.__setattr__(self, "damping", _validate.per_item(self.damping, "damping", m, nonnegative=True, unit="N s/m"))
        object.__setattr__(self, "masses", _validate.per_item(self.masses, "masses", n, positive=True, unit="kg"))

    # --- layout -------------------------------------------------------------------------
    @property
    def size(self) -> int:
        """Length of the full state ``2 d n + m``."""
        return 2 * self.d * self.graph.n + self.graph.m

    def pack(self, positions, momenta, zt) -> np.ndarray:
        """Flat state from positions (n, d) [m], momenta (n, d) [kg m/s], zt (m,) [m].

        Parameters
        ----------
        positions : (n, d) array [m]
            Agent positions.
        momenta : (n, d) array [kg m/s]
            Agent momenta p = M rdot.
        zt : (m,) array [m]
            Edge length errors (controller state).
        """
        return np.concatenate([np.ravel(positions), np.ravel(momenta), np.ravel(zt)]).astype(float)

    def unpack(self, x):
        """``(positions (n, d), momenta (n, d), zt (m,))`` from a flat state.

        Parameters
        ----------
        x : (2 n d + m,) array
            The flat pH state ``(r, p, zt)`` (:meth:`pack`).
        """
        x = np.asarray(x, dtype=float)
        n, d, m = self.graph.n, self.d, self.graph.m
        if x.shape != (self.size,):
            raise FormatrixValueError(f"the IPS state must have shape ({self.size},), got {x.shape}")
        k = d * n
        return x[:k].reshape(n, d), x[k:2 * k].reshape(n, d), x[2 * k:]

    # --- matrices ----------------------------------------------------------------------
    def mass_matrix(self) -> np.ndarray:
        """``M = diag(m_i I_d)``, shape (d n, d n) [kg]."""
        return np.diag(np.repeat(self.masses, self.d))

    def J(self, x) -> np.ndarray:
        """Skew-symmetric interconnection matrix J(x) of the full form.

        Parameters
        ----------
        x : (2 n d + m,) array
            The flat pH state ``(r, p, zt)`` (:meth:`pack`).
        """
        r, _, _ = self.unpack(x)
        F = formation_matrix(r, self.graph.edges)
        k, m = self.d * self.graph.n, self.graph.m
        J = np.zeros((self.size, self.size))
        J[:k, k:2 * k] = np.eye(k)
        J[k:2 * k, :k] = -np.eye(k)
        J[k:2 * k, 2 * k:] = -F.T
        J[2 * k:, k:2 * k] = F
        return J

    def R(self, x) -> np.ndarray:
        """Symmetric positive semidefinite dissipation matrix R(x) = diag(0, F^T B F, 0).

        Parameters
        ----------
        x : (2 n d + m,) array
            The flat pH state ``(r, p, zt)`` (:meth:`pack`).
        """
        r, _, _ = self.unpack(x)
        F = formation_matrix(r, self.graph.edges)
        k = self.d * self.graph.n
        R = np.zeros((self.size, self.size))
        R[k:2 * k, k:2 * k] = F.T @ (self.damping[:, None] * F)
        return R

    def g(self) -> np.ndarray:
        """Input matrix of the external signal nu: (0, I, 0), shape (size, d n)."""
        k = self.d * self.graph.n
        G = np.zeros((self.size, k))
        G[k:2 * k] = np.eye(k)
        return G

    # --- energy -----------------------------------------------------------------------
    def kinetic_energy(self, momenta) -> float:
        """``H_p = p^T M^-1 p / 2`` [J].

        Parameters
        ----------
        momenta : (n, d) array [kg m/s]
            Agent momenta p = M rdot.
        """
        p = np.asarray(momenta, dtype=float)
        return float(0.5 * np.sum(p**2 / self.masses[:, None]))

    def energy(self, x) -> float:
        """``W(p, zt) = H_p(p) + H_s(zt)`` [J] (eq. W_CbI; Phi_s = 0 for the built-in springs).

        Parameters
        ----------
        x : (2 n d + m,) array
            The flat pH state ``(r, p, zt)`` (:meth:`pack`).
        """
        _, p, zt = self.unpack(x)
        return self.kinetic_energy(p) + self.coupling.total_energy(zt)

    def grad_W(self, x) -> np.ndarray:
        """``grad W = (0, M^-1 p, f_r(zt))``.

        Parameters
        ----------
        x : (2 n d + m,) array
            The flat pH state ``(r, p, zt)`` (:meth:`pack`).
        """
        r, p, zt = self.unpack(x)
        return self.pack(np.zeros_like(r), p / self.masses[:, None], self.coupling.force(zt))

    def vector_field(self, x, nu=None) -> np.ndarray:
        """``xdot`` of eq. dynamics_CbI_1, computed matrix-free in O(n + m).

        Parameters
        ----------
        x : (2 n d + m,) array
            The flat pH state ``(r, p, zt)`` (:meth:`pack`).
        nu : (n d,) array [N], optional
            The external input (default zero).
        """
        r, p, zt = self.unpack(x)
        e = self.graph.edges
        _, u = _units(r[e[:, 1]] - r[e[:, 0]], e)
        v = p / self.masses[:, None]
        zdot = formation_product(u, e, v)
        f = self.coupling.force(zt) + self.damping * zdot
        pdot = -formation_transpose_product(u, e, f, self.graph.n)
        if nu is not None:
            pdot = pdot + self._nu(nu)
        return self.pack(v, pdot, zdot)

    def _nu(self, nu) -> np.ndarray:
        n, d = self.graph.n, self.d
        arr = _validate.float_array(nu, "nu")
        if arr.size != n * d:
            raise FormatrixValueError(f"`nu` must have shape ({n}, {d}) or ({n * d},), got {arr.shape}")
        return arr.reshape(n, d)

    def power_flows(self, x, nu=None) -> dict:
        """Power flows [W] at state x: into the masses, into the springs, dissipated, supplied.

        ``dW/dt = supplied - dissipated`` with ``dissipated = zdot^T B zdot`` and
        ``supplied = rdot^T nu``; ``kinetic + spring = dW/dt``.

        Parameters
        ----------
        x : (2 n d + m,) array
            The flat pH state ``(r, p, zt)`` (:meth:`pack`).
        nu : (n d,) array [N], optional
            The external input (default zero).
        """
        r, p, zt = self.unpack(x)
        xdot = self.vector_field(x, nu)
        v, pdot, zdot = self.unpack(xdot)
        nu_ = np.zeros_like(v) if nu is None else self._nu(nu)
        return {
            "kinetic": float(np.sum(v * pdot)),
            "spring": float(self.coupling.force(zt) @ zdot),
            "dissipated": float(zdot @ (self.damping * zdot)),
            "supplied": float(np.sum(v * nu_)),
        }

    def casimir(self, x) -> np.ndarray:
        """``K(r, zt) = F(r) r - zt`` [m].

        Parameters
        ----------
        x : (2 n d + m,) array
            The flat pH state ``(r, p, zt)`` (:meth:`pack`).
        """
        r, _, zt = self.unpack(x)
        return casimir(r, self.graph.edges, zt)

    # --- reduced form on Omega_c ---------------------------------------------------------
    def reduced_energy(self, positions, momenta) -> float:
        """``W_c(r, p) = H_p(p) + H_s(F(r) r - z*)`` [J].

        Parameters
        ----------
        positions : (n, d) array [m]
            Agent positions.
        momenta : (n, d) array [kg m/s]
            Agent momenta p = M rdot.
        """
        r = np.asarray(positions, dtype=float)
        e = self.graph.edges
        z = np.linalg.norm(r[e[:, 1]] - r[e[:, 0]], axis=1)
        return self.kinetic_energy(momenta) + self.coupling.total_energy(z - self.coupling.z_star)

    def reduced_structure(self, positions) -> tuple[np.ndarray, np.ndarray]:
        """``(J_c, R_c)`` of the reduced (r, p) form, each (2 d n, 2 d n).

        Parameters
        ----------
        positions : (n, d) array [m]
            Agent positions.
        """
        F = formation_matrix(positions, self.graph.edges)
        k = self.d * self.graph.n
        J = np.block([[np.zeros((k, k)), np.eye(k)], [-np.eye(k), np.zeros((k, k))]])
        R = np.zeros((2 * k, 2 * k))
        R[k:, k:] = F.T @ (self.damping[:, None] * F)
        return J, R

    def reduced_grad_W(self, positions, momenta) -> np.ndarray:
        """``grad W_c = (F(r)^T f_r(F r - z*), M^-1 p)`` (Lemma 1 gives the r part).

        Parameters
        ----------
        positions : (n, d) array [m]
            Agent positions.
        momenta : (n, d) array [kg m/s]
            Agent momenta p = M rdot.
        """
        r = np.asarray(positions, dtype=float)
        e = self.graph.edges
        z, u = _units(r[e[:, 1]] - r[e[:, 0]], e)
        fr = self.coupling.force(z - self.coupling.z_star)
        gr = formation_transpose_product(u, e, fr, self.graph.n)
        return np.concatenate([gr.ravel(), (np.asarray(momenta, dtype=float) / self.masses[:, None]).ravel()])

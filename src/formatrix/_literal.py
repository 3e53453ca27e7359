"""The paper's equations, literally: dense matrices built on every call (test oracle, benchmark baseline).

Nothing here is meant to be fast. Every product of the paper is formed as the paper writes it:

* ``F(r) = beta(r)^T (D^T kron I_2)`` with the dense Kronecker product and the dense
  block-diagonal ``beta(r)`` (eq. formation_matrix), rebuilt at every call;
* ``u = -F^T (f_r(zt) + B F rdot)`` with ``B = diag(b)`` dense (eq. feedback_control_law);
* leader control ``nu = A(r)^T (K_Pa (a*' - A(r) rdot) + K_Ia at)`` with the dense ``A(r)``;
* position control ``nu = M r*'' + K_Ds rt' + K_Ps rt + omega``, ``lambda = 2 D^T Q xi`` with
  the dense ``(4n, 4n)`` Lyapunov solution Q and ``D = [0; M^-1]``;
* the omni bases: ``tau = G(q)^-1 (u_r + u_phi + C qdot)`` by ``np.linalg.solve`` with the dense
  ``G_i(q_i)`` of each robot, then ``M_b qddot = G(q) tau - C(q, qdot) qdot`` solved per robot.

The gains, springs and references are read from a :class:`~formatrix.closedloop.ClosedLoop`,
so the literal model and the library's vectorised one describe the same system.

>>> import formatrix as fx
>>> sc = fx.load_scenario("paper-leader")
>>> lit = LiteralModel(sc.problem.closed_loop)
>>> y = sc.problem.y0()
>>> bool(np.allclose(lit.rhs(1.0, y), sc.problem.closed_loop.rhs(1.0, y), rtol=1e-12, atol=1e-12))
True
"""

from __future__ import annotations

import numpy as np

from .agents import omni_input_matrix
from .closedloop import ClosedLoop
from .controllers import LeaderControl, PositionControl, sliding_term
from .geometry import beta_matrix, dense_incidence_kron, leader_attitude, leader_matrix, wrap_angle

__all__ = ["LiteralModel"]


class LiteralModel:
    """Dense, literal right-hand side of a closed loop (same state layout as ``closed_loop.rhs``).

    Parameters
    ----------
    closed_loop : ClosedLoop
        Supplies the graph, springs, gains, references and robot parameters.
    """

    def __init__(self, closed_loop: ClosedLoop):
        self.cl = closed_loop
        g = closed_loop.graph
        self.n, self.m, self.d = g.n, g.m, closed_loop.plant.d
        self.edges = np.array(g.edges)
        self.DkI = dense_incidence_kron(self.n, self.edges, self.d)       # D^T kron I_d, (d m, d n)
        self.B = np.diag(closed_loop.formation.damping)                    # (m, m)
        ext = closed_loop.external
        if isinstance(ext, PositionControl):
            k = self.d * self.n
            self.Q = ext.Q_matrix()                                         # (2dn, 2dn)
            self.Dxi = np.vstack([np.zeros((k, k)), np.diag(1.0 / np.repeat(ext.masses, self.d))])  # (2dn, dn)
            self.M2 = np.diag(np.repeat(ext.masses, self.d))
            self.KPs = np.diag(ext.KPs) if ext.KPs.ndim == 1 else ext.KPs
            self.KDs = np.diag(ext.KDs) if ext.KDs.ndim == 1 else ext.KDs

    # ---------------------------------------------------------------- pieces
    def formation_matrix(self, r):
        """``F(r) = beta(r)^T (D^T kron I_d)``, dense (m, d n), built from scratch."""
        return beta_matrix(r, self.edges).T @ self.DkI

    def forces(self, t, r, v, zt_state=None):
        """``u_r = -F^T (f_r + B F rdot) + nu``, (d n,), and the edge quantities."""
        cl = self.cl
        rv, vv = r.ravel(), v.ravel()
        F = self.formation_matrix(r)
        z = F @ rv                                   # eq. distance_2: F(r) r = z
        zdot = F @ vv
        zt = z - cl.formation.z_star if zt_state is None else zt_state
        f = cl.formation.coupling.force(zt) + self.B @ zdot
        u = -F.T @ f
        nu = np.zeros_like(u)
        ext = cl.external
        if isinstance(ext, LeaderControl) and ext.third is not None:
            A = leader_matrix(r, ext.leader, ext.neighbour, ext.third)     # (6, 3n)
            a_ref, a_ref_dot, _ = ext.reference.evaluate(t)
            a = np.concatenate([r[ext.leader], leader_attitude(r, ext.leader, ext.neighbour, ext.third)])
            at = a_ref - a
            at[3:] = wrap_angle(at[3:])
            atdot = a_ref_dot - A @ vv
            nu = A.T @ (ext.KPa @ atdot + ext.KIa @ at)
        elif isinstance(ext, LeaderControl):
            A = leader_matrix(r, ext.leader, ext.neighbour)                # (3, 2n)
            a_ref, a_ref_dot, _ = ext.reference.evaluate(t)
            dv = r[ext.leader] - r[ext.neighbour]
            a = np.array([r[ext.leader, 0], r[ext.leader, 1], np.arctan2(dv[1], dv[0])])
            at = a_ref - a
            at[2] = wrap_angle(at[2])
            atdot = a_ref_dot - A @ vv
            nu = A.T @ (ext.KPa @ atdot + ext.KIa @ at)
        elif isinstance(ext, PositionControl):
            rs, vs, acc = ext.target(t)
            rt, rtd = (rs - r).ravel(), (vs - v).ravel()
            xi = np.concatenate([rt, rtd])
            lam = 2.0 * self.Dxi.T @ self.Q @ xi
            omega = sliding_term(lam, ext.rho, ext.eps) if ext.rho > 0 else np.zeros_like(lam)
            nu = self.M2 @ acc.ravel() + self.KDs @ rtd + self.KPs @ rt + omega
        return u + nu, zdot

    def torques(self, t, y):
        """Wheel torques ``tau = G(q)^-1 (u_r + u_phi + C qdot)`` per robot, (n, 3), by linear solves."""
        return self._rigid(t, y)[0]

    def _rigid(self, t, y):
        cl, n = self.cl, self.n
        r, v, phi, w, zt = cl.layout.unpack(y)
        u_r, zdot = self.forces(t, r, v, zt)
        ori = cl.orientation
        ref, dref, ddref = (0.0, 0.0, 0.0) if ori.reference is None else ori.reference.evaluate(t)
        err = ref - phi
        if ori.wrap:
            err = wrap_angle(err)
        u_phi = ori.inertia * (ddref + ori.KD * (dref - w) + ori.KP * err)
        p = cl.plant
        G = omni_input_matrix(phi, p.wheel_radius, p.arm)
        a = p.coriolis_coefficient
        tau = np.empty((n, 3))
        qdd = np.empty((n, 3))
        for i in range(n):
            C = np.array([[0.0, a[i] * w[i], 0.0], [-a[i] * w[i], 0.0, 0.0], [0.0, 0.0, 0.0]])
            Mb = np.diag([p.translational_mass[i], p.translational_mass[i], p.rotational_inertia[i]])
            qd = np.array([v[i, 0], v[i, 1], w[i]])
            wrench = np.array([u_r[2 * i], u_r[2 * i + 1], u_phi[i]]) + C @ qd
            tau[i] = np.linalg.solve(G[i], wrench)
            qdd[i] = np.linalg.solve(Mb, G[i] @ tau[i] - C @ qd)
        return tau, qdd, zdot

    # ---------------------------------------------------------------- rhs
    def rhs(self, t, y) -> np.ndarray:
        """``dy/dt`` at time t [s], flat state y (the closed loop's :class:`StateLayout`)."""
        cl = self.cl
        lay = cl.layout
        r, v, phi, w, zt = lay.unpack(np.asarray(y, dtype=float))
        if cl.plant.rigid_body:
            _, qdd, zdot = self._rigid(t, y)
            acc, alpha = qdd[:, :2], qdd[:, 2]
        else:
            u_r, zdot = self.forces(t, r, v, zt)
            Minv = np.diag(1.0 / np.repeat(cl.plant.translational_mass, self.d))
            acc, alpha = (Minv @ u_r).reshape(self.n, self.d), None
        return lay.pack(v, acc, w, alpha, zdot if lay.m_dynamic else None)

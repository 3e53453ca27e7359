"""The controller alone, for a control loop: wheel torques from a measured state, in microseconds.

:func:`make_torque_law` turns a scenario (or a :class:`~formatrix.closedloop.ClosedLoop` of
omni-wheel robots) into a function ``law(t, q, qdot) -> tau`` with ``q = (x, y, phi)`` and
``qdot`` per robot, (n, 3) each, and ``tau`` the (n, 3) wheel torques [N m] of the simulator's
law ``tau = G(q)^-1 (u_r + u_phi + C(q, qdot) qdot)``, with ``u_r`` the CbI formation law plus the
leader or position control and ``u_phi`` the orientation PD.

Small teams are overhead-bound, not arithmetic-bound: a numpy call costs about a microsecond
whatever its size, so the law is evaluated with plain Python floats and :mod:`math` on
precomputed per-edge and per-robot tuples, one pass over the edges and one over the robots,
and only the result becomes an array. The numbers are the simulator's to rounding (a test
compares them to 1e-12).
"""

from __future__ import annotations

import math

import numpy as np

from ..closedloop import ClosedLoop
from ..controllers import LeaderControl, PositionControl
from ..couplings import BarrierSpring, CompositeCoupling, QuadraticSpring
from ..exceptions import FormatrixTypeError, FormatrixValueError
from ..references import ConstantReference, PaperPath, StackedReference

__all__ = ["make_torque_law"]

_TWO_PI = 2.0 * math.pi
_H = math.sqrt(3.0) / 2.0


def _wrap(a: float) -> float:
    w = math.fmod(a + math.pi, _TWO_PI)
    if w < 0:
        w += _TWO_PI
    w -= math.pi
    return math.pi if w == -math.pi else w


def _scalar_reference(ref):
    """``f(t) -> (values, rates, accelerations)`` as tuples of floats."""
    if isinstance(ref, ConstantReference):
        v = tuple(float(x) for x in ref.value)
        z = (0.0,) * len(v)
        return lambda t: (v, z, z)
    if isinstance(ref, PaperPath):
        x0, y0 = (float(v) for v in ref.start)
        dx, dy = (float(v) for v in ref.displacement)
        A, T = float(ref.amplitude), float(ref.duration)
        w = _TWO_PI

        def path(t):
            tau = min(max(t / T, 0.0), 1.0)
            t2 = tau * tau
            s = t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2)
            if 0.0 < t < T:
                ds = (30 * t2 - 60 * t2 * tau + 30 * t2 * t2) / T
                dds = (60 * tau - 180 * t2 + 120 * t2 * tau) / (T * T)
            else:
                ds = dds = 0.0
            c, sn = math.cos(w * s), math.sin(w * s)
            k = dy + A * w * c
            return ((x0 + dx * s, y0 + dy * s + A * sn), (dx * ds, k * ds),
                    (dx * dds, k * dds - A * w * w * sn * ds * ds))
        return path
    if isinstance(ref, StackedReference):
        parts = [_scalar_reference(p) for p in ref.parts]

        def stacked(t):
            outs = [p(t) for p in parts]
            return tuple(sum((o[k] for o in outs), ()) for k in range(3))
        return stacked

    def generic(t):  # any other reference: its own (numpy) evaluation
        v, dv, ddv = ref.evaluate(float(t))
        return tuple(map(float, v)), tuple(map(float, dv)), tuple(map(float, ddv))
    return generic


def _edge_springs(coupling, m):
    """Per edge ``(kind, z*, parameter)``: kind 0 barrier (mu), 1 quadratic (k)."""
    out = [None] * m
    if isinstance(coupling, CompositeCoupling):
        for idx, part in coupling.parts:
            sub = _edge_springs(part, part.m)
            for k, e in enumerate(idx.tolist()):
                out[e] = sub[k]
        return out
    if isinstance(coupling, BarrierSpring):
        return [(0, float(z), float(mu)) for z, mu in zip(coupling.z_star, coupling.mu)]
    if isinstance(coupling, QuadraticSpring):
        return [(1, float(z), float(k)) for z, k in zip(coupling.z_star, coupling.k)]
    raise FormatrixValueError(f"the real-time law has no kernel for the coupling {type(coupling).__name__}")


def make_torque_law(scenario_or_loop):
    """A lean ``law(t, q, qdot) -> tau``, (n, 3) each, of an omni-wheel team's controller.

    Parameters
    ----------
    scenario_or_loop : Scenario, Problem or ClosedLoop
        Omni-wheel robots with the static formation law and leader, position or no external
        control (the orientation PD always).

    Returns
    -------
    callable ``law(t, q, qdot)``: ``t`` [s], ``q`` (n, 3) [m, m, rad], ``qdot`` (n, 3)
    [m/s, m/s, rad/s] -> ``tau`` (n, 3) [N m], the torques ``ClosedLoop`` applies at that state.

    >>> import formatrix as fx
    >>> from formatrix.engines.realtime import make_torque_law
    >>> sc = fx.load_scenario("paper-leader")
    >>> law = make_torque_law(sc)
    >>> q = np.column_stack([sc.problem.initial.positions, sc.problem.initial.angles])
    >>> law(0.0, q, np.zeros((6, 3))).shape
    (6, 3)
    """
    cl = scenario_or_loop
    if hasattr(cl, "to_problem"):
        cl = cl.to_problem()
    if hasattr(cl, "closed_loop"):
        cl = cl.closed_loop
    if not isinstance(cl, ClosedLoop):
        raise FormatrixTypeError(f"make_torque_law() needs a scenario, Problem or ClosedLoop, got {type(cl).__name__}")
    if not cl.plant.rigid_body:
        raise FormatrixValueError("wheel torques exist for omni-wheel robots only; this team is point masses")
    if cl.formation.dynamic:
        raise FormatrixValueError("the real-time law implements the static formation law (zt = F(r) r - z*)")
    g = cl.graph
    n = g.n
    springs = _edge_springs(cl.formation.coupling, g.m)
    edges = tuple((int(i), int(j), sp[0], sp[1], sp[2], float(b))
                  for (i, j), sp, b in zip(g.edges.tolist(), springs, cl.formation.damping))
    p, ori = cl.plant, cl.orientation
    a = p.coriolis_coefficient
    robots = tuple((float(p.wheel_radius[i]), float(p.arm[i]), float(a[i]), float(ori.inertia[i]),
                    float(ori.KP[i]), float(ori.KD[i])) for i in range(n))
    ori_ref = _scalar_reference(ori.reference) if ori.reference is not None else None
    wrap_ori = bool(ori.wrap)
    ext = cl.external
    leader = position = None
    if isinstance(ext, LeaderControl):
        leader = (int(ext.leader), int(ext.neighbour), tuple(map(tuple, ext.KPa.tolist())),
                  tuple(map(tuple, ext.KIa.tolist())), _scalar_reference(ext.reference))
    elif isinstance(ext, PositionControl):
        if ext.KPs.ndim != 1 or ext.KDs.ndim != 1 or ext._Q[0] != "diag":
            raise FormatrixValueError("the real-time law implements position control with diagonal gains and Q")
        m2, cp, cd = ext._coefficients
        rows = tuple((float(ext.shape[i, 0]), float(ext.shape[i, 1]), float(m2[2 * i]),
                      float(ext.KPs[2 * i]), float(ext.KPs[2 * i + 1]), float(ext.KDs[2 * i]), float(ext.KDs[2 * i + 1]),
                      float(cp[2 * i]), float(cp[2 * i + 1]), float(cd[2 * i]), float(cd[2 * i + 1])) for i in range(n))
        fa = _scalar_reference(ext.frame_angle) if ext.frame_angle is not None else None
        position = (rows, _scalar_reference(ext.frame_position), fa, float(ext.rho), float(ext.eps))
    sqrt, atan2, cos, sin = math.sqrt, math.atan2, math.cos, math.sin

    def law(t, q, qdot):
        t = float(t)
        Q = q.tolist() if isinstance(q, np.ndarray) else [list(r) for r in q]
        V = qdot.tolist() if isinstance(qdot, np.ndarray) else [list(r) for r in qdot]
        fx = [0.0] * n                        # u_r, x and y, accumulated
        fy = [0.0] * n
        # formation law u = -F^T (f_r(zt) + b zdot), edge by edge: +u_k f_k at i, -u_k f_k at j
        for i, j, kind, zs, par, b in edges:
            qi, qj, vi, vj = Q[i], Q[j], V[i], V[j]
            dx, dy = qj[0] - qi[0], qj[1] - qi[1]
            z = sqrt(dx * dx + dy * dy)
            ux, uy = dx / z, dy / z
            zt = z - zs
            if kind == 0:
                fr = (par * zt * (z * z + z * zs + zs * zs) / (z * z * z)) if zt < 0 else 3.0 * par * zt / zs
            else:
                fr = par * zt
            f = fr + b * (ux * (vj[0] - vi[0]) + uy * (vj[1] - vi[1]))
            wx, wy = ux * f, uy * f
            fx[i] += wx
            fy[i] += wy
            fx[j] -= wx
            fy[j] -= wy
        if leader is not None:
            L, j, KP, KI, ref = leader
            (ax, ay, aal), (vx, vy, val), _ = ref(t)
            qL, qj, vL, vj = Q[L], Q[j], V[L], V[j]
            dx, dy = qL[0] - qj[0], qL[1] - qj[1]
            z2 = dx * dx + dy * dy
            at = (ax - qL[0], ay - qL[1], _wrap(aal - atan2(dy, dx)))
            ad = (vx - vL[0], vy - vL[1], val - (dx * (vL[1] - vj[1]) - dy * (vL[0] - vj[0])) / z2)
            w = [KP[r][0] * ad[0] + KP[r][1] * ad[1] + KP[r][2] * ad[2]
                 + KI[r][0] * at[0] + KI[r][1] * at[1] + KI[r][2] * at[2] for r in range(3)]
            w2 = w[2] / z2
            gx, gy = -dy * w2, dx * w2
            fx[L] += w[0] + gx
            fy[L] += w[1] + gy
            fx[j] -= gx
            fy[j] -= gy
        elif position is not None:
            rows, fp, fa, rho, eps = position
            (px, py), (pvx, pvy), (pax, pay) = fp(t)
            if fa is None:
                c = 1.0
                s = om = al = 0.0
            else:
                (ph,), (om,), (al,) = fa(t)
                c, s = cos(ph), sin(ph)
            nus = []
            lam2 = 0.0
            for i in range(n):
                Sx, Sy, mi, kpx, kpy, kdx, kdy, cpx, cpy, cdx, cdy = rows[i]
                RSx, RSy = Sx * c - Sy * s, Sx * s + Sy * c
                ex, ey = px + RSx - Q[i][0], py + RSy - Q[i][1]
                edx = pvx - om * RSy - V[i][0]
                edy = pvy + om * RSx - V[i][1]
                accx = pax - al * RSy - om * om * RSx
                accy = pay + al * RSx - om * om * RSy
                lx, ly = cpx * ex + cdx * edx, cpy * ey + cdy * edy
                lam2 += lx * lx + ly * ly
                nus.append((mi * accx + kdx * edx + kpx * ex, mi * accy + kdy * edy + kpy * ey, lx, ly))
            den = max(sqrt(lam2), eps)
            k_om = rho / den if (rho > 0 and den > 0) else 0.0
            for i in range(n):
                nx, ny, lx, ly = nus[i]
                fx[i] += nx + k_om * lx
                fy[i] += ny + k_om * ly
        ref = ori_ref(t) if ori_ref is not None else None
        out = []
        for i in range(n):
            R, La, ac, I, KP_, KD_ = robots[i]
            qi, vi = Q[i], V[i]
            phi, w = qi[2], vi[2]
            if ref is None:
                e, de, dde = -phi, -w, 0.0
            else:
                e, de, dde = ref[0][i] - phi, ref[1][i] - w, ref[2][i]
            if wrap_ori:
                e = _wrap(e)
            u_phi = I * (dde + KD_ * de + KP_ * e)
            cw = ac * w
            Fx = fx[i] + cw * vi[1]           # u_r + C(q, qdot) qdot
            Fy = fy[i] - cw * vi[0]
            cc, ss = cos(phi), sin(phi)
            c1, s1 = 0.5 * cc - _H * ss, 0.5 * ss + _H * cc
            c3, s3 = 0.5 * cc + _H * ss, 0.5 * ss - _H * cc
            m3 = u_phi / (3.0 * La)
            k = 2.0 / 3.0
            out.append((R * (k * (c1 * Fx + s1 * Fy) + m3), R * (k * (-cc * Fx - ss * Fy) + m3),
                        R * (k * (c3 * Fx + s3 * Fy) + m3)))
        return np.array(out)

    return law

"""The JAX engine: the closed loops of :mod:`formatrix.closedloop`, compiled with JAX.

Install with ``pip install formatrix[jax]``. Use through ``formatrix.simulate(problem,
engine="jax")`` or ``formatrix.simulate_batch(..., engine="jax")``.

What it computes is the numpy engine's model, term by term: the static or dynamic CbI
formation law on the edges (barrier, quadratic or composite springs, dampers), the leader
control, the position control with its sliding term (diagonal or dense gains and Q), the
orientation PD and, for omni-wheel bases, the inverse-dynamics torques
``tau = G(q)^-1 (u_r + u_phi + C qdot)`` fed to the plant ``M_b qddot = G(q) tau - C qdot``.
References (constant, the paper path, waypoint splines, stacks of those) are evaluated with
their exact derivatives. Floats are 64-bit.

How:

* The model is translated once into a hashable *structure* (plant, springs, laws, references)
  and a pytree of arrays (:func:`compile_model`); :func:`rhs` is a pure function of them,
  for one state (size,) or many, batch-last (size, N), each with its own time.
* Integration: method "DOP853" (the default, as in the numpy engine) is scipy's DOP853
  algorithm ported step for step (tableau, 5/3 error estimate, step-size control, initial
  step, dense output) into one ``jax.lax.while_loop`` over runs along the last axis, each run
  with its own time, step and status. A single run therefore takes the numpy engine's steps
  and agrees with it to rounding. "Dopri8", "Tsit5", "Dopri5"/"RK45" use diffrax's
  ``diffeqsolve`` with a ``PIDController(rtol, atol)``. Why DOP853 is the default, with
  measurements: ``docs/performance.md``.
* One ``jax.jit`` program per structure, mode and shape is compiled ahead of time and kept
  (:func:`compile_time`); the output grid is padded to a power of two so that one program
  serves many horizons. The :class:`~formatrix.simulation.Result` is built by the same
  ``Result.from_run`` as the numpy engine's, so every diagnostic is computed identically.
* Agents meeting stops a run, as in the numpy engine: for n <= ``EVENT_AGENTS`` the all-pairs
  minimum distance is tested at every output sample and step end inside the loop, and the
  contact time is then located on DOP853's dense output by ``brentq`` (diffrax methods: an
  ``Event``); larger teams are checked on the output samples afterwards.
* A batch (:func:`simulate_many`) splits the runs over the JAX devices: one CPU device per core
  (``jax_num_cpu_devices``, set when this module is imported before JAX starts; override with
  ``FORMATRIX_JAX_CPU_DEVICES``), or the GPU.
* Edge sums: small graphs (<= ``UNROLL_EDGES`` edges) edge by edge with static indices; larger
  ones gathers and ``segment_sum`` (O(n + m) memory, never a dense F).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
import weakref

import numpy as np

try:
    import jax
except ImportError as exc:  # pragma: no cover - the extra is missing
    import sys

    if "_pytest" in sys.modules:     # pytest's doctest collection without the extra: skip this module
        import pytest

        pytest.skip("the jax extra is not installed", allow_module_level=True)
    raise ImportError("the jax engine needs JAX and diffrax (the optional extra formatrix[jax])") from exc

jax.config.update("jax_enable_x64", True)


def _cpu_devices_wanted() -> int:
    env = os.environ.get("FORMATRIX_JAX_CPU_DEVICES")
    if env:
        return max(1, int(env))
    return max(1, min(os.cpu_count() or 1, 16))


try:  # one CPU device per core (only possible before JAX initialises its backends)
    if _cpu_devices_wanted() > 1:
        jax.config.update("jax_num_cpu_devices", _cpu_devices_wanted())
except RuntimeError:  # JAX already started: keep its devices
    pass

import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optimistix as optx  # noqa: E402

from ..controllers import LeaderControl, PositionControl  # noqa: E402
from ..couplings import BarrierSpring, CompositeCoupling, QuadraticSpring  # noqa: E402
from ..exceptions import FormatrixValueError  # noqa: E402
from ..references import ConstantReference, PaperPath, StackedReference, WaypointSpline  # noqa: E402
from ..simulation import Problem, Result, _Progress, min_pair_distance  # noqa: E402

__all__ = ["simulate", "simulate_many", "compile_model", "compile_time", "EVENT_AGENTS", "SOLVERS"]

#: Up to this many agents a run stops exactly where two agents meet (a diffrax Event on all pairs).
EVENT_AGENTS = 256
#: Graphs with at most this many edges have their edge sums written out edge by edge.
UNROLL_EDGES = 64
#: Larger teams with n * m up to this use dense incidence matmuls for the edge sums.
DENSE_INCIDENCE = 20_000
#: diffrax solvers by name; "DOP853" (the numpy default) maps to Dopri8.
SOLVERS = {"Dopri8": diffrax.Dopri8, "DOP853": diffrax.Dopri8, "Tsit5": diffrax.Tsit5, "RK45": diffrax.Dopri5,
           "Dopri5": diffrax.Dopri5}
MAX_STEPS = 5_000_000



# ====================================================================== translation
def _reference(ref, where):
    """(structure, arrays) of a reference signal."""
    if ref is None:
        return ("none",), ()
    if isinstance(ref, ConstantReference):
        return ("constant",), (jnp.asarray(ref.value),)
    if isinstance(ref, PaperPath):
        p = np.array([*ref.start, *ref.displacement, ref.amplitude, ref.duration], dtype=float)
        return ("paper_path",), (jnp.asarray(p),)
    if isinstance(ref, WaypointSpline):
        x, C = _piecewise(ref._spline)
        return ("spline",), (jnp.asarray(x), jnp.asarray(C))
    if isinstance(ref, StackedReference):
        parts = [_reference(p, where) for p in ref.parts]
        return ("stack", tuple(s for s, _ in parts)), tuple(a for _, a in parts)
    raise FormatrixValueError(f"the jax engine cannot evaluate the reference {type(ref).__name__} ({where}); "
                              "use engine='numpy'")


def _piecewise(spline):
    """A scipy spline (PPoly or BSpline, values along axis 0) as breakpoints x (w,) and the
    power-basis coefficients of the value, first and second derivative, C (3, k+1, w-1, comp)."""
    from scipy.interpolate import PPoly

    if isinstance(spline, PPoly):
        parts = [spline]
    else:
        c = spline.c.reshape(spline.c.shape[0], -1)
        parts = [PPoly.from_spline((spline.t, c[:, j], spline.k)) for j in range(c.shape[1])]
    x = parts[0].x
    keep = np.flatnonzero(np.diff(x) > 0)                  # drop the zero-length end intervals
    k1 = parts[0].c.shape[0]
    C = np.zeros((3, k1, keep.size, len(parts) if not isinstance(spline, PPoly) else int(np.prod(spline.c.shape[2:]))))
    for q in range(3):
        for j, pp in enumerate(parts):
            dq = pp.derivative(q) if q else pp
            cq = dq.c.reshape(dq.c.shape[0], dq.c.shape[1], -1)[:, keep]
            if isinstance(spline, PPoly):
                C[q, k1 - cq.shape[0]:] = cq
            else:
                C[q, k1 - cq.shape[0]:, :, j] = cq[..., 0]
    return np.append(x[keep], x[keep[-1] + 1]), C


def _coupling(c):
    if isinstance(c, BarrierSpring):
        return ("barrier",), (jnp.asarray(c.z_star), jnp.asarray(c.mu))
    if isinstance(c, QuadraticSpring):
        return ("quadratic",), (jnp.asarray(c.z_star), jnp.asarray(c.k))
    if isinstance(c, CompositeCoupling):
        parts = [(_coupling(p), jnp.asarray(idx.astype(np.int32))) for idx, p in c.parts]
        return ("composite", tuple(s for (s, _), _ in parts)), tuple((a, i) for (_, a), i in parts)
    raise FormatrixValueError(f"the jax engine has no kernel for the coupling {type(c).__name__}; use engine='numpy'")


_translated = weakref.WeakKeyDictionary()


def compile_model(closed_loop):
    """Translate a :class:`~formatrix.closedloop.ClosedLoop` into ``(structure, arrays)``.

    ``structure`` is a hashable description (it selects the compiled program), ``arrays`` a
    pytree of JAX arrays (the parameters). :func:`rhs` evaluates the right-hand side from them.
    The translation is kept with the (immutable) closed loop.
    """
    try:
        return _translated[closed_loop]
    except (KeyError, TypeError):
        pass
    out = _translate(closed_loop)
    try:
        _translated[closed_loop] = out
    except TypeError:
        pass
    return out


def _translate(closed_loop):
    cl = closed_loop
    g = cl.graph
    n, m, d = g.n, g.m, cl.plant.d
    heads = g.edges[:, 1].astype(np.int32)
    tails = g.edges[:, 0].astype(np.int32)
    dense = "unrolled" if m <= UNROLL_EDGES else n * m <= DENSE_INCIDENCE
    topo = {"heads": jnp.asarray(heads), "tails": jnp.asarray(tails)}
    if dense is True:
        topo["D"] = jnp.asarray(g.incidence())            # (n, m)
    cs, ca = _coupling(cl.formation.coupling)
    arrays = {"topo": topo, "coupling": ca, "damping": jnp.asarray(cl.formation.damping),
              "z_star": jnp.asarray(cl.formation.z_star)}
    ext = cl.external
    if ext is None:
        es = ("none",)
    elif isinstance(ext, LeaderControl):
        rs, ra = _reference(ext.reference, "the leader reference")
        es = ("leader", int(ext.leader), int(ext.neighbour), rs)
        arrays["external"] = {"KPa": jnp.asarray(ext.KPa), "KIa": jnp.asarray(ext.KIa), "ref": ra}
    elif isinstance(ext, PositionControl):
        kind, data = ext._Q
        m2, cp, cd = ext._coefficients
        fps, fpa = _reference(ext.frame_position, "the frame position r_S(t)")
        fas, faa = _reference(ext.frame_angle, "the frame angle phi_S(t)")
        es = ("position", kind, ext.KPs.ndim, ext.KDs.ndim, float(ext.rho) > 0, fps, fas)
        pa = {"shape": jnp.asarray(ext.shape), "m2": jnp.asarray(m2), "KPs": jnp.asarray(ext.KPs),
              "KDs": jnp.asarray(ext.KDs), "rho": jnp.asarray(float(ext.rho)), "eps": jnp.asarray(float(ext.eps)),
              "fp": fpa, "fa": faa}
        if kind == "diag":
            pa["cp"], pa["cd"] = jnp.asarray(cp), jnp.asarray(cd)
        else:
            k = 2 * ext.n
            minv = ext._minv()
            pa["Q21"] = jnp.asarray(2.0 * minv[:, None] * data[k:, :k])
            pa["Q22"] = jnp.asarray(2.0 * minv[:, None] * data[k:, k:])
        arrays["external"] = pa
    else:  # pragma: no cover - ClosedLoop validates
        raise FormatrixValueError(f"the jax engine has no kernel for {type(ext).__name__}")
    if cl.plant.rigid_body:
        p = cl.plant
        ori = cl.orientation
        os_, oa = _reference(ori.reference, "the orientation reference")
        ps = ("omni", bool(ori.wrap), os_)
        arrays["plant"] = {"R": jnp.asarray(p.wheel_radius), "L": jnp.asarray(p.arm), "a": jnp.asarray(p.coriolis_coefficient),
                           "mass": jnp.asarray(p.translational_mass), "inertia": jnp.asarray(p.rotational_inertia),
                           "I": jnp.asarray(ori.inertia), "KP": jnp.asarray(ori.KP), "KD": jnp.asarray(ori.KD), "ref": oa}
    else:
        ps = ("point_mass",)
        arrays["plant"] = {"mass": jnp.asarray(cl.plant.translational_mass)}
    if dense == "unrolled":
        dense = ("unrolled", tuple(int(x) for x in heads), tuple(int(x) for x in tails))
    structure = (n, m, d, dense, bool(cl.formation.dynamic), cs, es, ps)
    return structure, arrays


# ====================================================================== kernels
# Every function below works on one state or on many: per-run arrays carry trailing batch
# axes B (y (size, *B), t () or B), parameters are broadcast against them with _col.
def _col(x, nb):
    """x with nb trailing unit axes (to broadcast a parameter against batch-last arrays)."""
    return x.reshape(x.shape + (1,) * nb) if nb else x


def _eval_reference(s, a, t):
    """``(value, d/dt, d2/dt2)``, each (k, *t.shape)."""
    kind = s[0]
    t = jnp.asarray(t)
    nb = t.ndim
    if kind == "constant":
        (v,) = a
        val = jnp.broadcast_to(_col(v, nb), v.shape + t.shape)
        z = jnp.zeros_like(val)
        return val, z, z
    if kind == "paper_path":
        (p,) = a
        x0, y0, dx, dy, A, T = (p[i] for i in range(6))
        tau = jnp.clip(t / T, 0.0, 1.0)
        inside = (t > 0) & (t < T)
        s_ = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
        ds = jnp.where(inside, (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / T, 0.0)
        dds = jnp.where(inside, (60 * tau - 180 * tau**2 + 120 * tau**3) / T**2, 0.0)
        w = 2 * jnp.pi
        c, sn = jnp.cos(w * s_), jnp.sin(w * s_)
        val = jnp.stack([x0 + dx * s_, y0 + dy * s_ + A * sn])
        vel = jnp.stack([dx * ds, (dy + A * w * c) * ds])
        acc = jnp.stack([dx * dds, (dy + A * w * c) * dds - A * w**2 * sn * ds**2])
        return val, vel, acc
    if kind == "spline":
        x, C = a                                   # breakpoints (w,), coefficients (3, k+1, w-1, comp)
        tc = jnp.clip(t, x[0], x[-1])
        i = jnp.clip(jnp.searchsorted(x, tc, side="right") - 1, 0, x.shape[0] - 2)
        h = (tc - x[i])[..., None]
        inside = ((t >= x[0]) & (t <= x[-1]))[..., None]
        outs = []
        for q in range(3):
            acc = C[q, 0][i]
            for p in range(1, C.shape[1]):
                acc = acc * h + C[q, p][i]                 # Horner, (*B, comp)
            outs.append(acc if q == 0 else jnp.where(inside, acc, 0.0))
        return tuple(jnp.moveaxis(o, -1, 0) for o in outs)
    if kind == "stack":
        outs = [_eval_reference(ps, pa, t) for ps, pa in zip(s[1], a)]
        return tuple(jnp.concatenate([o[k] for o in outs]) for k in range(3))
    raise AssertionError(kind)  # pragma: no cover


def _force(s, a, zt, nb):
    """Spring forces dH/dzt, zt (m, *B)."""
    kind = s[0]
    if kind == "barrier":
        zs, mu = _col(a[0], nb), _col(a[1], nb)
        z = zt + zs
        comp = mu * zt * (z * z + z * zs + zs * zs) / (z * z * z)
        return jnp.where(zt < 0, jnp.where(z > 0, comp, -jnp.inf), 3.0 * mu * zt / zs)
    if kind == "quadratic":
        return _col(a[1], nb) * zt
    if kind == "composite":
        out = jnp.zeros_like(zt)
        for ps, (pa, idx) in zip(s[1], a):
            out = out.at[idx].set(_force(ps, pa, zt[idx], nb))
        return out
    raise AssertionError(kind)  # pragma: no cover


def _wrap(x):
    """Angles to (-pi, pi] (geometry.wrap_angle)."""
    w = x - (2 * jnp.pi) * jnp.floor((x + jnp.pi) / (2 * jnp.pi))
    return jnp.where(w <= -jnp.pi, w + 2 * jnp.pi, w)


def rhs(structure, arrays, t, y, *, parts=False):
    """``dy/dt`` of the compiled model (pure JAX), the layout of ``ClosedLoop.rhs``.

    y is (size,) or batch-last (size, *B) with t () or B. ``parts=True`` also returns the
    wheel torques (n, 3, *B) of omni bases (None for point masses).
    """
    n, m, d, dense, dynamic, cs, es, ps = structure
    y = jnp.asarray(y)
    B = y.shape[1:]
    nb = len(B)
    k = n * d
    r = y[:k].reshape((n, d) + B)
    v = y[k:2 * k].reshape((n, d) + B)
    o = 2 * k
    rigid = ps[0] == "omni"
    if rigid:
        phi, w = y[o:o + n], y[o + n:o + 2 * n]
        o += 2 * n
    topo = arrays["topo"]
    unrolled = isinstance(dense, tuple)
    if unrolled:                                            # small graphs: edge by edge, static indices
        _, hs_, ts_ = dense
        dr = jnp.stack([r[a] - r[b] for a, b in zip(hs_, ts_)])
        dv = jnp.stack([v[a] - v[b] for a, b in zip(hs_, ts_)])
    elif dense:
        D = topo["D"]                                       # (n, m): (D^T kron I) r gives r_j - r_i
        dr, dv = jnp.einsum("nm,nd...->md...", D, r), jnp.einsum("nm,nd...->md...", D, v)
    else:
        h, tl = topo["heads"], topo["tails"]
        dr, dv = r[h] - r[tl], v[h] - v[tl]
    z = jnp.sqrt(jnp.sum(dr * dr, axis=1))                 # (m, *B)
    u = dr / z[:, None]
    zdot = jnp.sum(u * dv, axis=1)
    zt = y[o:o + m] if dynamic else z - _col(arrays["z_star"], nb)
    f = _force(cs, arrays["coupling"], zt, nb) + _col(arrays["damping"], nb) * zdot
    wf = u * f[:, None]
    if unrolled:
        acc_ = [None] * n
        for kk, (a, b) in enumerate(zip(hs_, ts_)):     # -F^T f: agent j gets -u f, agent i +u f
            acc_[a] = -wf[kk] if acc_[a] is None else acc_[a] - wf[kk]
            acc_[b] = wf[kk] if acc_[b] is None else acc_[b] + wf[kk]
        zero = jnp.zeros_like(wf[0])
        u_r = jnp.stack([zero if x is None else x for x in acc_])
    elif dense:
        u_r = -jnp.einsum("nm,md...->nd...", D, wf)
    else:
        u_r = -(jax.ops.segment_sum(wf, topo["heads"], n) - jax.ops.segment_sum(wf, topo["tails"], n))
    if es[0] == "leader":
        _, L, j, rs = es
        pa = arrays["external"]
        a_ref, a_ref_dot, _ = _eval_reference(rs, pa["ref"], jnp.broadcast_to(t, B))
        dx, dy = r[L, 0] - r[j, 0], r[L, 1] - r[j, 1]
        z2 = dx * dx + dy * dy
        dvx, dvy = v[L, 0] - v[j, 0], v[L, 1] - v[j, 1]
        alpha = jnp.arctan2(dy, dx)
        at = jnp.stack([a_ref[0] - r[L, 0], a_ref[1] - r[L, 1], _wrap(a_ref[2] - alpha)])
        atdot = jnp.stack([a_ref_dot[0] - v[L, 0], a_ref_dot[1] - v[L, 1], a_ref_dot[2] - (dx * dvy - dy * dvx) / z2])
        wl = jnp.einsum("ij,j...->i...", pa["KPa"], atdot) + jnp.einsum("ij,j...->i...", pa["KIa"], at)
        w2 = wl[2] / z2
        gx, gy = -dy * w2, dx * w2
        u_r = u_r.at[L].add(jnp.stack([wl[0] + gx, wl[1] + gy])).at[j].add(jnp.stack([-gx, -gy]))
    elif es[0] == "position":
        _, kind, kp_nd, kd_nd, sliding, fps, fas = es
        pa = arrays["external"]
        tb = jnp.broadcast_to(t, B)
        p, pv, pacc = (x[None] for x in _eval_reference(fps, pa["fp"], tb))      # (1, 2, *B)
        S = _col(pa["shape"], nb)                                              # (n, 2, *1)
        if fas[0] == "none":
            rs_, vs_, as_ = p + S, jnp.broadcast_to(pv, r.shape), jnp.broadcast_to(pacc, r.shape)
        else:
            ph, om, al = (x[0] for x in _eval_reference(fas, pa["fa"], tb))    # each B
            c, s = jnp.cos(ph), jnp.sin(ph)
            RS = jnp.stack([S[:, 0] * c - S[:, 1] * s, S[:, 0] * s + S[:, 1] * c], axis=1)
            JRS = jnp.stack([-RS[:, 1], RS[:, 0]], axis=1)
            rs_, vs_, as_ = p + RS, pv + om * JRS, pacc + al * JRS - om**2 * RS
        rt = (rs_ - r).reshape((2 * n,) + B)
        rtd = (vs_ - v).reshape((2 * n,) + B)
        if kind == "diag":
            lam = _col(pa["cp"], nb) * rt + _col(pa["cd"], nb) * rtd
        else:
            lam = jnp.einsum("ij,j...->i...", pa["Q21"], rt) + jnp.einsum("ij,j...->i...", pa["Q22"], rtd)
        if sliding:
            den = jnp.maximum(jnp.sqrt(jnp.sum(lam * lam, axis=0)), pa["eps"])
            omega = jnp.where(den == 0.0, 0.0, pa["rho"] / jnp.where(den == 0.0, 1.0, den)) * lam
        else:
            omega = 0.0
        KPs, KDs = pa["KPs"], pa["KDs"]
        nu = (_col(pa["m2"], nb) * as_.reshape((2 * n,) + B)
              + (_col(KDs, nb) * rtd if kd_nd == 1 else jnp.einsum("ij,j...->i...", KDs, rtd))
              + (_col(KPs, nb) * rt if kp_nd == 1 else jnp.einsum("ij,j...->i...", KPs, rt)) + omega)
        u_r = u_r + nu.reshape((n, d) + B)
    pl = arrays["plant"]
    tau = None
    if rigid:
        _, wrap, ors = ps
        if ors[0] == "none":
            ref = dref = ddref = 0.0
        else:
            ref, dref, ddref = _eval_reference(ors, pl["ref"], jnp.broadcast_to(t, B))
        err = ref - phi
        if wrap:
            err = _wrap(err)
        u_phi = _col(pl["I"], nb) * (ddref + _col(pl["KD"], nb) * (dref - w) + _col(pl["KP"], nb) * err)
        R, Larm, mass = _col(pl["R"], nb), _col(pl["L"], nb), _col(pl["mass"], nb)
        cw = _col(pl["a"], nb) * w
        cqx, cqy = cw * v[:, 1], -cw * v[:, 0]              # C(q, qdot) qdot (third entry 0)
        Fx, Fy, Mz = u_r[:, 0] + cqx, u_r[:, 1] + cqy, u_phi
        # G(q) and G(q)^-1 from cos(phi), sin(phi) alone (angle sums; OmniRobot writes them with
        # cos(phi + pi/3) etc., which agree to rounding)
        c, s = jnp.cos(phi), jnp.sin(phi)
        hh = math.sqrt(3.0) / 2.0
        c1, s1 = 0.5 * c - hh * s, 0.5 * s + hh * c            # phi + pi/3
        c3, s3 = 0.5 * c + hh * s, 0.5 * s - hh * c            # phi - pi/3
        # tau = G^-1 wrench: row w of G^-1 is R (2/3 cos(ang_w), 2/3 sin(ang_w), 1/(3 L)),
        # ang = (phi + pi/3, phi + pi, phi - pi/3)
        m3 = Mz / (3.0 * Larm)
        t1 = R * ((2.0 / 3.0) * (c1 * Fx + s1 * Fy) + m3)
        t2 = R * ((2.0 / 3.0) * (-c * Fx - s * Fy) + m3)
        t3 = R * ((2.0 / 3.0) * (c3 * Fx + s3 * Fy) + m3)
        # the plant: M_b qddot = G tau - C qdot, G = (1/R) [[c1, -c, c3], [s1, -s, s3], [L, L, L]]
        # (-cos(phi + pi/6) = sin(phi - pi/3) = s3)
        gx = (c1 * t1 - c * t2 + c3 * t3) / R
        gy = (s1 * t1 - s * t2 + s3 * t3) / R
        gz = Larm * (t1 + t2 + t3) / R
        acc = jnp.stack([(gx - cqx) / mass, (gy - cqy) / mass], axis=1)
        alpha = gz / _col(pl["inertia"], nb)
        out = [v.reshape((k,) + B), acc.reshape((k,) + B), w, alpha]
        if parts:
            tau = jnp.stack([t1, t2, t3], axis=1)
    else:
        acc = u_r / _col(pl["mass"], nb)[:, None]
        out = [v.reshape((k,) + B), acc.reshape((k,) + B)]
    if dynamic:
        out.append(zdot)
    ydot = jnp.concatenate(out)
    return (ydot, tau) if parts else ydot


# ====================================================================== solving
def _min_pair(n, d, y):
    """Smallest distance over all pairs of agents, y (size, *B) -> B [m]."""
    r = y[:n * d].reshape((n, d) + y.shape[1:])
    i, j = np.triu_indices(n, 1)
    diff = r[i] - r[j]
    return jnp.sqrt(jnp.min(jnp.sum(diff * diff, axis=1), axis=0))


def _dop853_tables():
    from scipy.integrate._ivp import dop853_coefficients as dc
    return dc


def _rms(x):
    return jnp.sqrt(jnp.sum(x * x, axis=0) / x.shape[0])


def _combine(K, coef):
    """sum_j coef_j K_j over the nonzero coefficients (static), K a list of (size, N)."""
    out = None
    for kj, cj in zip(K, coef):
        if cj == 0.0:
            continue
        term = kj * float(cj)
        out = term if out is None else out + term
    return out if out is not None else jnp.zeros_like(K[0])


@functools.lru_cache(maxsize=64)
def _dop853_program(structure, mode, check):
    """Batched DOP853, the algorithm of scipy's ``DOP853`` step for step, over runs in the last axis.

    ``(arrays, Y0 (size, N), grid (G,), t_end, rtol, atol, contact) -> dict``. Each run keeps its own
    time, step size and status (0 running, 1 reached t_end, 2 agents met, 3 step too small,
    4 non-finite); the loop ends when none is running. Output samples come from DOP853's own
    dense output (3 extra stages per step), as in the numpy engine. mode "full" stores every
    sample (G, size, N); "summary" keeps the minimum pair distance over the samples. With
    ``check`` contact is tested at the samples and step ends and the step holding the first
    contact is kept for the exact root search (done in numpy afterwards, like scipy's brentq).
    """
    dc = _dop853_tables()
    n, m, d = structure[:3]
    ns = dc.N_STAGES
    A, Bc, C, E3, E5, Dd = dc.A, dc.B, dc.C, dc.E3, dc.E5, dc.D
    expo = -1.0 / 8.0                      # error estimator order 7

    def fun(arrays, t, y):
        return rhs(structure, arrays, t, y)

    def run(arrays, Y0, grid, t_end, rtol, atol, contact):
        S, N = Y0.shape
        G = grid.shape[0]
        t_end = jnp.asarray(t_end, dtype=Y0.dtype)
        t0 = jnp.zeros(N)
        f0 = fun(arrays, t0, Y0)
        # select_initial_step (scipy.integrate._ivp.common)
        scale = atol + jnp.abs(Y0) * rtol
        d0, d1 = _rms(Y0 / scale), _rms(f0 / scale)
        h0 = jnp.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / jnp.where(d1 == 0, 1.0, d1))
        h0 = jnp.minimum(h0, t_end)
        f1 = fun(arrays, t0 + h0, Y0 + h0 * f0)
        d2 = _rms((f1 - f0) / scale) / h0
        h1 = jnp.where((d1 <= 1e-15) & (d2 <= 1e-15), jnp.maximum(1e-6, h0 * 1e-3),
                       (0.01 / jnp.maximum(jnp.maximum(d1, d2), 1e-300)) ** (1.0 / 8.0))
        h_abs = jnp.minimum(jnp.minimum(100 * h0, h1), t_end)
        z_s = jnp.zeros_like(Y0)
        c = {"t": t0, "y": Y0, "f": f0, "h": h_abs, "rej": jnp.zeros(N, bool), "status": jnp.zeros(N, jnp.int32),
             "gi": jnp.ones(N, jnp.int32), "nacc": jnp.zeros(N, jnp.int32), "natt": jnp.zeros(N, jnp.int32),
             "hit_a": jnp.zeros(N), "hit_b": jnp.zeros(N), "hit_t": jnp.zeros(N), "hit_h": jnp.ones(N),
             "hit_y": z_s, "hit_F": jnp.zeros((7,) + Y0.shape)}
        if mode == "full":
            c["out"] = jnp.zeros((G,) + Y0.shape).at[0].set(Y0)
        else:
            c["mp"] = _min_pair(n, d, Y0) if n >= 2 else jnp.full(N, jnp.inf)
            c["mpk"] = jnp.zeros(N, jnp.int32)

        def body(c):
            running = c["status"] == 0
            t, y, f = c["t"], c["y"], c["f"]
            min_step = 10.0 * jnp.abs(jnp.nextafter(t, jnp.inf) - t)
            too_small = running & c["rej"] & (c["h"] < min_step)
            h_abs = jnp.where(c["rej"], c["h"], jnp.maximum(c["h"], min_step))
            t_new = jnp.minimum(t + h_abs, t_end)
            h = t_new - t
            h_abs = jnp.abs(h)
            K = [f]
            for st in range(1, ns):
                K.append(fun(arrays, t + C[st] * h, y + _combine(K, A[st, :st]) * h))
            y_new = y + h * _combine(K, Bc)
            f_new = fun(arrays, t + h, y_new)
            K.append(f_new)
            sc_ = atol + jnp.maximum(jnp.abs(y), jnp.abs(y_new)) * rtol
            e5 = jnp.sum((_combine(K, E5) / sc_) ** 2, axis=0)
            e3 = jnp.sum((_combine(K, E3) / sc_) ** 2, axis=0)
            den = jnp.sqrt((e5 + 0.01 * e3) * S)
            err = jnp.where((e5 == 0) & (e3 == 0), 0.0, h_abs * e5 / jnp.where(den == 0, 1.0, den))
            err = jnp.where(jnp.isfinite(err), err, jnp.inf)
            ok = err < 1
            powe = jnp.where(err > 0, err, 1.0) ** expo
            fac_ok = jnp.where(err == 0, 10.0, jnp.minimum(10.0, 0.9 * powe))
            fac_ok = jnp.where(c["rej"], jnp.minimum(1.0, fac_ok), fac_ok)
            fac_bad = jnp.maximum(0.2, 0.9 * jnp.where(jnp.isfinite(err), powe, 0.0))
            h_next = h_abs * jnp.where(ok, fac_ok, fac_bad)
            acc = running & ~too_small & ok
            # dense output of the step (scipy's Dop853DenseOutput)
            for st in range(ns + 1, dc.N_STAGES_EXTENDED):
                K.append(fun(arrays, t + C[st] * h, y + _combine(K, A[st, :st]) * h))
            dy = y_new - y
            F = [dy, h * f - dy, 2 * dy - h * (f_new + f)] + [h * _combine(K, Dd[i]) for i in range(Dd.shape[0])]
            finite = jnp.all(jnp.isfinite(y_new), axis=0)
            for Fi in F:
                finite &= jnp.all(jnp.isfinite(Fi), axis=0)
            nonfin = acc & ~finite
            acc = acc & finite

            def interp(x):
                yv = jnp.zeros_like(y)
                for i, Fi in enumerate(reversed(F)):
                    yv = (yv + Fi) * (x if i % 2 == 0 else 1 - x)
                return yv + y

            new = dict(c)
            hs = jnp.where(h == 0, 1.0, h)

            # the output samples inside the step, one per run per inner iteration
            def pending(s):
                gi = s["gi"]
                return acc & ~s["hit"] & (gi < G) & (grid[jnp.minimum(gi, G - 1)] <= t_new)

            def inner_cond(s):
                return jnp.any(pending(s))

            def inner_body(s):
                pend = pending(s)
                gi = s["gi"]
                tk = grid[jnp.minimum(gi, G - 1)]
                yk = interp((tk - t) / hs)
                s = dict(s)
                if check:
                    gap = _min_pair(n, d, yk) - contact
                    hit = pend & (gap <= 0)
                    s["hit"] = s["hit"] | hit
                    s["a"] = jnp.where(hit, s["tprev"], s["a"])
                    s["b"] = jnp.where(hit, tk, s["b"])
                    keep = pend & ~hit
                else:
                    keep = pend
                if mode == "full":
                    cur = s["out"][jnp.minimum(gi, G - 1), :, jnp.arange(N)].T       # (size, N)
                    s["out"] = s["out"].at[jnp.minimum(gi, G - 1), :, jnp.arange(N)].set(jnp.where(keep, yk, cur).T)
                else:
                    dist = gap + contact if check else _min_pair(n, d, yk)
                    better = keep & (dist < s["mp"])
                    s["mp"] = jnp.where(better, dist, s["mp"])
                    s["mpk"] = jnp.where(better, gi, s["mpk"])
                s["gi"] = gi + keep.astype(jnp.int32)
                s["tprev"] = jnp.where(keep, tk, s["tprev"])
                return s

            s0 = {"gi": c["gi"], "hit": jnp.zeros(N, bool), "a": jnp.zeros(N), "b": jnp.zeros(N), "tprev": t}
            if mode == "full":
                s0["out"] = c["out"]
            else:
                s0["mp"], s0["mpk"] = c["mp"], c["mpk"]
            s1 = jax.lax.while_loop(inner_cond, inner_body, s0)
            hit = s1["hit"]
            if check:      # the step end (scipy's solver.y) is checked too
                gap_end = _min_pair(n, d, y_new) - contact
                end_hit = acc & ~hit & (gap_end <= 0)
                s1["a"] = jnp.where(end_hit, s1["tprev"], s1["a"])
                s1["b"] = jnp.where(end_hit, t_new, s1["b"])
                hit = hit | end_hit
            new["gi"] = s1["gi"]
            if mode == "full":
                new["out"] = s1["out"]
            else:
                new["mp"], new["mpk"] = s1["mp"], s1["mpk"]
            new["hit_a"] = jnp.where(hit, s1["a"], c["hit_a"])
            new["hit_b"] = jnp.where(hit, s1["b"], c["hit_b"])
            new["hit_t"] = jnp.where(hit, t, c["hit_t"])
            new["hit_h"] = jnp.where(hit, h, c["hit_h"])
            new["hit_y"] = jnp.where(hit, y, c["hit_y"])
            new["hit_F"] = jnp.where(hit, jnp.stack(F), c["hit_F"])
            new["t"] = jnp.where(acc, t_new, t)
            new["y"] = jnp.where(acc, y_new, y)
            new["f"] = jnp.where(acc, f_new, f)
            new["h"] = jnp.where(running, h_next, c["h"])
            new["rej"] = jnp.where(running, ~ok, c["rej"])
            new["nacc"] = c["nacc"] + acc.astype(jnp.int32)
            new["natt"] = c["natt"] + running.astype(jnp.int32)
            status = c["status"]
            status = jnp.where(too_small, 3, status)
            status = jnp.where(nonfin, 4, status)
            status = jnp.where(acc & (t_new >= t_end), 1, status)
            status = jnp.where(hit, 2, status)
            new["status"] = status
            return new

        c = jax.lax.while_loop(lambda c: jnp.any(c["status"] == 0), body, c)
        return c

    return run


@functools.lru_cache(maxsize=64)
def _dop853_jitted(structure, mode, check):
    return jax.jit(_dop853_program(structure, mode, check))


@functools.lru_cache(maxsize=64)
def _diffrax_program(structure, solver_name, check):
    """diffrax ``diffeqsolve`` of one run: states on ts and at the end (a contact Event when check)."""
    n, m, d = structure[:3]
    solver = SOLVERS[solver_name]()
    term = diffrax.ODETerm(lambda t, y, args: rhs(structure, args, t, y))

    def run(arrays, y0, ts, t_end, rtol, atol, contact):
        ev = None
        if check:
            ev = diffrax.Event(lambda t, y, args, **kw: _min_pair(n, d, y) - contact,
                               root_finder=optx.Newton(rtol=1e-12, atol=1e-12))
        save = diffrax.SaveAt(subs=[diffrax.SubSaveAt(ts=ts), diffrax.SubSaveAt(t1=True)])
        sol = diffrax.diffeqsolve(
            term, solver, 0.0, t_end, None, y0, args=arrays, saveat=save,
            stepsize_controller=diffrax.PIDController(rtol=rtol, atol=atol),
            adjoint=diffrax.ForwardMode(), event=ev, max_steps=MAX_STEPS, throw=False)
        (ts_out, t1), (ys_out, y1) = sol.ts, sol.ys
        return {"ts": ts_out, "ys": ys_out, "t1": t1[0], "y1": y1[0], "result": sol.result._value,
                "steps": sol.stats["num_steps"], "accepted": sol.stats["num_accepted_steps"]}

    return jax.jit(run)


def _grid(problem: Problem):
    """The numpy engine's output grid: every output_dt, the snapshot times and t_end."""
    opts = problem.solver
    t_end = float(problem.t_end)
    grid = np.arange(0.0, t_end + 0.5 * opts.output_dt, opts.output_dt)
    return np.union1d(grid[grid <= t_end], [t for t in problem.snapshot_times if 0 <= t <= t_end] + [t_end])


def _padded(grid):
    """The grid padded with +inf to a power of two (>= 64): one compiled program serves many horizons."""
    size = max(64, 1 << int(math.ceil(math.log2(max(grid.size, 1)))))
    return jnp.asarray(np.concatenate([grid, np.full(size - grid.size, np.inf)]))


def compile_time() -> float:
    """Seconds spent compiling programs in this process so far (each structure and shape once)."""
    return float(sum(v[0] for v in _compiled.values()))


_compiled: dict = {}


def _call(key, fn, args):
    """Run a jitted function, compiling it ahead of time once per key (timed)."""
    if key not in _compiled:
        t0 = time.perf_counter()
        exe = fn.lower(*args).compile()
        _compiled[key] = (time.perf_counter() - t0, exe)
        fresh = _compiled[key][0]
    else:
        fresh = 0.0
    exe = _compiled[key][1]
    t0 = time.perf_counter()
    out = jax.tree_util.tree_map(np.asarray, exe(*args))
    return out, time.perf_counter() - t0, fresh


class _Opts:
    """SolverOptions with a method name that only the jax engine knows (e.g. diffrax's "Dopri8")."""

    def __init__(self, base, method):
        self.__dict__.update({k: getattr(base, k) for k in ("rtol", "atol", "max_step", "output_dt")})
        self.method = method


def _check_options(problem):
    opts = problem.solver
    if opts.method not in SOLVERS:
        raise FormatrixValueError(f"the jax engine offers the methods {sorted(SOLVERS)}, got {opts.method!r}; "
                                  "use engine='numpy' for the implicit solvers")
    if not math.isinf(opts.max_step):
        raise FormatrixValueError("the jax engine does not support `max_step`; use engine='numpy'")


def _dense(t_old, h, y_old, F):
    """scipy's Dop853DenseOutput as a function of t (numpy)."""
    def sol(tt):
        x = (tt - t_old) / h
        yv = np.zeros_like(y_old)
        for i, Fi in enumerate(reversed(F)):
            yv += Fi
            yv *= x if i % 2 == 0 else 1 - x
        return yv + y_old
    return sol


def _finish(problem, c, k, grid, t1_, y1_):
    """(t, Y or None, status, message, (tc, yc) or None) of run k of a DOP853 program output."""
    cl = problem.closed_loop
    n, d = cl.graph.n, cl.plant.d
    code = int(c["status"][k])
    gi = int(c["gi"][k])
    contact = float(problem.collision_distance)
    t = grid[:gi]
    end = None
    if code == 1:
        return t, "success", "the run reached t_end", end
    if code == 2:
        sol = _dense(float(c["hit_t"][k]), float(c["hit_h"][k]), np.array(c["hit_y"][:, k]), np.array(c["hit_F"][:, :, k]))
        a, b = float(c["hit_a"][k]), float(c["hit_b"][k])

        def gap(tt):
            return min_pair_distance(sol(tt)[:n * d].reshape(n, d))[0] - contact
        from scipy.optimize import brentq
        tc = brentq(gap, a, b, xtol=1e-12) if gap(a) > 0 else b
        yc = sol(tc)
        keep = t < tc
        dmin, i, j = min_pair_distance(yc[:n * d].reshape(n, d))
        msg = (f"agents {cl.graph.label(i)} and {cl.graph.label(j)} met at t = {tc:.6g} s "
               f"(distance {dmin:.4g} m <= collision distance {contact} m)")
        return t[keep], "collision", msg, (tc, yc)
    tt = float(t1_[k])
    if code == 3:
        return t, "solver_failure", (f"the DOP853 solver failed at t = {tt:.6g} s: Required step size is less than "
                                     "spacing between numbers."), end
    return t, "non_finite", f"the state became non-finite at t = {tt:.6g} s", end


def _post_check(problem, t, Y):
    """Contact on the output samples (teams above EVENT_AGENTS): (t, Y, status, message) cut at the first."""
    cl = problem.closed_loop
    n, d = cl.graph.n, cl.plant.d
    contact = problem.collision_distance
    for k in range(t.size):
        dmin, i, j = min_pair_distance(Y[k, :n * d].reshape(n, d))
        if dmin <= contact:
            return t[:k + 1], Y[:k + 1], "collision", (
                f"agents {cl.graph.label(i)} and {cl.graph.label(j)} met by t = {t[k]:.6g} s (distance {dmin:.4g} m "
                f"<= collision distance {contact} m, found on the output samples)")
    return t, Y, None, None


def simulate(problem: Problem, progress=None, *, method: str | None = None) -> Result:
    """Integrate ``problem`` with the JAX engine; the same :class:`Result` as the numpy engine.

    ``problem.solver.method`` (or ``method``): "DOP853" (default): scipy's DOP853 algorithm (same
    tableau, error estimate, step control and dense output) compiled with JAX; "Dopri8", "Tsit5",
    "Dopri5"/"RK45": diffrax's solvers with a ``PIDController(rtol, atol)``. ``rtol``, ``atol``
    and the output grid are the problem's.
    """
    if method is not None:
        if method not in SOLVERS:
            raise FormatrixValueError(f"the jax engine offers the methods {sorted(SOLVERS)}, got {method!r}")
        problem = dataclasses.replace(problem, solver=_Opts(problem.solver, method))
    _check_options(problem)
    cl = problem.closed_loop
    opts = problem.solver
    structure, arrays = compile_model(cl)
    check = cl.graph.n <= EVENT_AGENTS
    grid = _grid(problem)
    y0 = problem.y0()
    prog = _Progress(progress, float(problem.t_end))
    prog(0.0, final=True)
    scal = (float(problem.t_end), float(opts.rtol), float(opts.atol), float(problem.collision_distance))
    if opts.method == "DOP853":
        gp = _padded(grid)
        args = (arrays, jnp.asarray(y0[:, None]), gp) + scal
        c, wall, comp = _call(("dop853", structure, "full", check, 1, gp.size), _dop853_jitted(structure, "full", check), args)
        t, status, message, end = _finish(problem, c, 0, grid, c["t"], c["y"])
        Y = c["out"][:t.size, :, 0]
        if end is not None:
            t, Y = np.append(t, end[0]), np.vstack([Y, end[1][None]])
        nsteps, natt = int(c["nacc"][0]), int(c["natt"][0])
        nfev = 2 + 12 * natt + 3 * nsteps
        solver = "DOP853 (JAX)"
    else:
        args = (arrays, jnp.asarray(y0), jnp.asarray(grid)) + scal
        c, wall, comp = _call(("diffrax", structure, opts.method, check, grid.size), _diffrax_program(structure, opts.method, check), args)
        t1 = float(c["t1"])
        ts, ys = np.asarray(c["ts"]), np.asarray(c["ys"])
        keep = np.isfinite(ts) & (ts <= t1) & np.all(np.isfinite(ys), axis=1)
        t, Y = ts[keep], ys[keep]
        code = int(c["result"])
        status, message = "success", "the run reached t_end"
        if code == int(diffrax.RESULTS.event_occurred._value):
            n, d = cl.graph.n, cl.plant.d
            y1 = np.asarray(c["y1"])
            t, Y = np.append(t[t < t1], t1), np.vstack([Y[t < t1], y1[None]])
            dmin, i, j = min_pair_distance(y1[:n * d].reshape(n, d))
            status = "collision"
            message = (f"agents {cl.graph.label(i)} and {cl.graph.label(j)} met at t = {t1:.6g} s "
                       f"(distance {dmin:.4g} m <= collision distance {problem.collision_distance} m)")
        elif code != int(diffrax.RESULTS.successful._value):
            status = "solver_failure"
            message = (f"the diffrax {opts.method} solver stopped at t = {t1:.6g} s (it reached {MAX_STEPS} steps "
                       "or could not keep the error below the tolerances)")
        nsteps = int(c["accepted"])
        nfev = int(c["steps"]) * _STAGES[opts.method]
        solver = SOLVERS[opts.method].__name__ + " (diffrax)"
    if not check and status == "success":
        t, Y, st, msg = _post_check(problem, t, Y)
        if st:
            status, message = st, msg
    prog(float(t[-1]) if t.size else 0.0, final=True)
    stats = {"method": opts.method, "engine": "jax", "solver": solver, "rtol": opts.rtol, "atol": opts.atol,
             "nfev": int(nfev), "njev": 0, "nlu": 0, "nsteps": int(nsteps), "wall_time_s": float(wall),
             "compile_time_s": float(comp)}
    return Result.from_run(problem, t, Y, status, message, stats)


_STAGES = {"Dopri8": 13, "Tsit5": 6, "Dopri5": 6, "RK45": 6}


def simulate_many(problem: Problem, Y0, *, full: bool = False, chunk: int | None = None):
    """Integrate many initial states of one problem at once (DOP853, runs along a batch axis).

    Parameters
    ----------
    problem : Problem
        The model, horizon, tolerances (``solver.method`` must be "DOP853") and output grid.
    Y0 : (N, size) flat initial states (the ``ClosedLoop.initial_state`` layout).
    full : bool
        True: also return every sampled trajectory (memory N x n_t x size; for small N).
    chunk : int, optional
        Runs per compiled call (default min(N, 4096)), split evenly over the JAX devices.

    Returns
    -------
    dict: ``t`` (n_t,) the grid; per run ``status`` (N,) str, ``message`` (N,) str,
    ``t_final`` (N,) [s], ``y_final`` (N, size), ``min_pair_distance`` (N,) [m] over the output
    samples and ``min_pair_time`` (N,) [s], ``nsteps`` (N,), ``n_samples`` (N,) and with ``full``
    ``ys`` (N, n_t, size) (rows past ``n_samples`` are unused; a collision's last sample is at
    ``t_final``); ``compile_time_s``, ``wall_time_s``.
    """
    _check_options(problem)
    if problem.solver.method != "DOP853":
        raise FormatrixValueError(f"batched runs use DOP853; got method {problem.solver.method!r}")
    cl = problem.closed_loop
    n, d = cl.graph.n, cl.plant.d
    check = n <= EVENT_AGENTS
    if not check and not full:
        raise FormatrixValueError(f"batched summaries need n <= {EVENT_AGENTS} agents (all-pairs distances in the "
                                  f"compiled program), got {n}; pass full=True or loop over simulate()")
    Y0 = np.asarray(Y0, dtype=float)
    N, S = Y0.shape
    structure, arrays = compile_model(cl)
    grid = _grid(problem)
    opts = problem.solver
    devices = jax.devices()
    ndev = len(devices)
    chunk = max(1, min(chunk or 4096, N))
    per = -(-chunk // ndev) * ndev
    mode = "full" if full else "summary"
    fn = _dop853_jitted(structure, mode, check)
    gp = _padded(grid)
    scal = (float(problem.t_end), float(opts.rtol), float(opts.atol), float(problem.collision_distance))
    res = {"t": grid, "status": np.empty(N, dtype=object), "message": np.empty(N, dtype=object),
           "t_final": np.empty(N), "y_final": np.empty((N, S)), "min_pair_distance": np.empty(N),
           "min_pair_time": np.empty(N), "nsteps": np.empty(N, np.int64), "n_samples": np.empty(N, np.int64)}
    if full:
        res["ys"] = np.full((N, grid.size, S), np.nan)
    comp = wall = 0.0
    for i0 in range(0, N, per):
        Yc = Y0[i0:i0 + per]
        cnt = Yc.shape[0]
        if cnt < per:
            Yc = np.concatenate([Yc, np.repeat(Yc[:1], per - cnt, axis=0)])
        Yd = jnp.asarray(Yc.T)
        if ndev > 1:
            Yd = _shard(Yd, devices)
        c, w, cp = _call(("dop853", structure, mode, check, per, gp.size), fn, (arrays, Yd, gp) + scal)
        comp += cp
        wall += w
        for k in range(cnt):
            q = i0 + k
            t, status, message, end = _finish(problem, c, k, grid, c["t"], c["y"])
            res["status"][q], res["message"][q] = status, message
            res["nsteps"][q] = int(c["nacc"][k])
            if end is not None:
                res["t_final"][q], res["y_final"][q] = end
            else:
                res["t_final"][q], res["y_final"][q] = float(c["t"][k]), c["y"][:, k]
            if full:
                Y = c["out"][:t.size, :, k]
                if end is not None:
                    Y = np.vstack([Y, end[1][None]])
                res["ys"][q, :Y.shape[0]] = Y
                res["n_samples"][q] = Y.shape[0]
                mp = [min_pair_distance(yy[:n * d].reshape(n, d))[0] for yy in Y] if check else [np.inf]
                kk = int(np.argmin(mp))
                tt = np.append(t, end[0]) if end is not None else t
                res["min_pair_distance"][q], res["min_pair_time"][q] = mp[kk], tt[kk]
            else:
                res["n_samples"][q] = t.size + (1 if end is not None else 0)
                mp, tk = float(c["mp"][k]), float(grid[int(c["mpk"][k])])
                if end is not None:
                    dend = min_pair_distance(end[1][:n * d].reshape(n, d))[0]
                    if dend < mp:
                        mp, tk = dend, end[0]
                res["min_pair_distance"][q], res["min_pair_time"][q] = mp, tk
    res["compile_time_s"], res["wall_time_s"] = comp, wall
    return res


def _shard(Y, devices):
    """Y (size, N) split along the runs over the devices."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.array(devices), ("run",))
    return jax.device_put(Y, NamedSharding(mesh, PartitionSpec(None, "run")))

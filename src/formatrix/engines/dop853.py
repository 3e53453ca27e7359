"""scipy's DOP853 algorithm as a batched JAX loop: a standalone solver, given the vector field.

Why a port of DOP853 next to diffrax: for formatrix's non-stiff closed loops its 7th-order
error estimator (scipy's ``DOP853``: the 5th/3rd-order combination of Hairer's DOP853) takes
fewer steps at the same tolerances than diffrax's ``Dopri8`` with a ``PIDController``, and a
single run then takes exactly the numpy engine's steps (same tableau, error norm, step-size
control, initial step, dense output), so the two engines agree to rounding. The measurement
that justifies keeping it is in ``docs/performance.md``; ``tests/test_dop853.py`` checks it
against ``scipy.integrate.DOP853`` step count by step count on the Arenstorf orbit, a Kepler
orbit and the Van der Pol oscillator.

The solver knows nothing of formations: :func:`program` takes

* ``fun(args, t, y) -> ydot``: the vector field of one run, ``t`` () [s] and ``y`` (S,);
* ``event(args, y) -> g`` (): a function whose sign change to ``<= 0`` stops a run (agents in
  contact, for formatrix) or None.

and integrates N runs at once, each with its own time, step and status. Inside the loop the
runs are the last (minor, contiguous) axis of every array, states (S, N): both functions are
applied to all runs by :func:`formatrix.engines.batching.batch_last`, which keeps that layout
through every intermediate (XLA on a CPU vectorises its loops over the minor axis). Inputs and
outputs are batch-first, (N, S).

The Butcher tableau is read from scipy's public ``scipy.integrate.DOP853`` class attributes.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from scipy.integrate import DOP853

from .batching import batch_last

__all__ = ["program", "single", "Single", "dense_output", "RUNNING", "DONE", "EVENT", "STEP_TOO_SMALL", "NON_FINITE"]

#: Run status codes of the loop.
RUNNING, DONE, EVENT, STEP_TOO_SMALL, NON_FINITE = 0, 1, 2, 3, 4

_NS = DOP853.n_stages                                   # 12
_A = np.vstack([np.pad(DOP853.A, ((0, 0), (0, DOP853.A_EXTRA.shape[1] - _NS))),
                np.pad(DOP853.B, (0, DOP853.A_EXTRA.shape[1] - _NS))[None],
                DOP853.A_EXTRA])   # (16, 16): stages 0..15; row 12 is B (stage 12 is f(t + h, y_new))
_C = np.concatenate([DOP853.C, [1.0], DOP853.C_EXTRA])  # node of every stage
_B, _E3, _E5, _D = DOP853.B, DOP853.E3, DOP853.E5, DOP853.D
_N_EXTENDED = _A.shape[0]                               # 16: 12 stages, f(t+h), 3 extra for dense output
_EXPONENT = -1.0 / (DOP853.error_estimator_order + 1)   # -1/8


def _rms(x):
    return jnp.sqrt(jnp.sum(x * x, axis=0) / x.shape[0])


def _c(v):
    """A per-run value (N,) as a row against states (S, N)."""
    return v[None, :]


def _combine(K, coef):
    """``sum_j coef_j K_j`` over the nonzero coefficients (static), K a list of (S, N)."""
    out = None
    for kj, cj in zip(K, coef):
        if cj == 0.0:
            continue
        term = kj * float(cj)
        out = term if out is None else out + term
    return out if out is not None else jnp.zeros_like(K[0])


def _stage_input(st, KA, y, hc):
    """The state at which stage ``st`` (traced) evaluates the vector field, ``y + h sum_j A[st, j] K_j``,
    from the stacked stages ``KA`` (16, S, N): a ``lax.switch`` over the tableau's 16 rows, each a sum
    with its coefficients as constants (zeros skipped), reading only the stages before ``st``, the
    step's ``y + ... * hc`` inside the branch. A tensordot of the row read at ``st`` with all 16
    stages (the loop before) took 7 % more CPU per run of a 1,024-run paper-leader batch (4.6-6.2
    against 4.5-5.6 ms, alternated in one process, loaded machine; a single run's 840 steps: 73
    against 15 ms, ``single``); the product ``y + sum * hc`` outside the switch 1 % more."""
    def row(KA, y, hc, r):
        return y + _combine([KA[j] for j in range(max(r, 1))], _A[r, :max(r, 1)]) * hc

    rows = [functools.partial(row, r=r) for r in range(_N_EXTENDED)]
    return jax.lax.switch(st, rows, KA, y, hc)


def _interpolate(F, y_old, x):
    """scipy's ``Dop853DenseOutput`` at the fraction x of the step (F: the 7 coefficient arrays):
    the one dense output, for JAX arrays in the compiled loops and numpy arrays on the host."""
    yv = np.zeros_like(y_old) if isinstance(y_old, np.ndarray) else jnp.zeros_like(y_old)
    for i, Fi in enumerate(reversed(F)):
        yv = (yv + Fi) * (x if i % 2 == 0 else 1 - x)
    return yv + y_old


def dense_output(t_old: float, h: float, y_old: np.ndarray, F: np.ndarray):
    """The dense output of one kept step as a numpy function of t (scipy's Dop853DenseOutput)."""
    return lambda tt: _interpolate(F, y_old, (tt - t_old) / h)


def _first_step(fun, args, t0, Y0, t_end, rtol, atol):
    """``f(t0, y0)`` and the first step size (scipy's ``select_initial_step``, error estimator order 7).

    Its two evaluations of the vector field are one loop of two iterations, so that the vector
    field appears once more in the program, not twice (compilation: each copy of paper-leader's
    right-hand side is a few hundred fused operations)."""
    scale = atol + jnp.abs(Y0) * rtol
    d0 = _rms(Y0 / scale)

    def h0_of(f0):
        d1 = _rms(f0 / scale)
        h0 = jnp.where((d0 < 1e-5) | (d1 < 1e-5), 1e-6, 0.01 * d0 / jnp.where(d1 == 0, 1.0, d1))
        return d1, jnp.minimum(h0, t_end)

    def evaluate(i, fs):       # i = 0: f(t0, y0); i = 1: f(t0 + h0, y0 + h0 f0)
        f0 = fs[0]
        h0 = jnp.where(i == 0, 0.0, h0_of(f0)[1])
        f = fun(args, t0 + h0, Y0 + _c(h0) * jnp.where(i == 0, 0.0, f0))
        return jnp.where(i == 0, f, f0), f

    f0, f1 = jax.lax.fori_loop(0, 2, evaluate, (jnp.zeros_like(Y0), jnp.zeros_like(Y0)))
    # scipy.integrate._ivp.common.select_initial_step, with the error estimator order 7
    d1, h0 = h0_of(f0)
    d2 = _rms((f1 - f0) / scale) / h0
    h1 = jnp.where((d1 <= 1e-15) & (d2 <= 1e-15), jnp.maximum(1e-6, h0 * 1e-3),
                   (0.01 / jnp.maximum(jnp.maximum(d1, d2), 1e-300)) ** (1.0 / 8.0))
    h_abs = jnp.minimum(jnp.minimum(100 * h0, h1), t_end)
    return f0, h_abs


def _attempt(t, h, rej, running, t_end):
    """The step to attempt from t with the proposed size h: ``(too_small, t_new, h, |h|)`` (scipy's
    ``min_step``: a rejected step below it stops the run)."""
    min_step = 10.0 * jnp.abs(jnp.nextafter(t, jnp.inf) - t)
    too_small = running & rej & (h < min_step)
    h_abs = jnp.where(rej, h, jnp.maximum(h, min_step))
    t_new = jnp.minimum(t + h_abs, t_end)
    h = t_new - t
    return too_small, t_new, h, jnp.abs(h)


def _accept(K, y, y_new, f, hc, h_abs, rej, trying, rtol, atol):
    """scipy's error estimate, step-size control and dense output of one attempted step.

    ``K`` the 16 stages (S, N) (``K[12]`` is f(t + h, y_new)), ``trying`` (N,) the runs that take
    the step. Returns ``(f_new, F, ok, h_next, acc, nonfin)``: F the 7 dense-output coefficient
    arrays, ``acc`` the runs whose step is kept, ``nonfin`` those whose step left finite numbers."""
    S = y.shape[0]
    f_new = K[_NS]
    sc_ = atol + jnp.maximum(jnp.abs(y), jnp.abs(y_new)) * rtol
    e5 = jnp.sum((_combine(K, _E5) / sc_) ** 2, axis=0)
    e3 = jnp.sum((_combine(K, _E3) / sc_) ** 2, axis=0)
    den = jnp.sqrt((e5 + 0.01 * e3) * S)
    err = jnp.where((e5 == 0) & (e3 == 0), 0.0, h_abs * e5 / jnp.where(den == 0, 1.0, den))
    err = jnp.where(jnp.isfinite(err), err, jnp.inf)
    ok = err < 1
    powe = jnp.where(err > 0, err, 1.0) ** _EXPONENT
    fac_ok = jnp.where(err == 0, 10.0, jnp.minimum(10.0, 0.9 * powe))
    fac_ok = jnp.where(rej, jnp.minimum(1.0, fac_ok), fac_ok)
    fac_bad = jnp.maximum(0.2, 0.9 * jnp.where(jnp.isfinite(err), powe, 0.0))
    h_next = h_abs * jnp.where(ok, fac_ok, fac_bad)
    acc = trying & ok
    # the dense output of the step (scipy's Dop853DenseOutput)
    dy = y_new - y
    F = [dy, hc * f - dy, 2 * dy - hc * (f_new + f)] + [hc * _combine(K, _D[i]) for i in range(_D.shape[0])]
    # y_new and every F_i finite, in one pass over them: x * 0 is 0 for a finite x and NaN for an
    # infinite or NaN one (eight separate tests fused the dense output's sums into each again)
    zero = y_new * 0.0
    for Fi in F:
        zero = zero + Fi * 0.0
    finite = jnp.all(jnp.isfinite(zero), axis=0)
    nonfin = acc & ~finite
    acc = acc & finite
    return f_new, F, ok, h_next, acc, nonfin


#: What the summary and observe modes carry through the loop over the output samples.
_CARRIED = ("gmin", "gmin_index", "gmin_y", "ylast")


def _runs_event(event):
    """The event of one run, ``event(args, y)``, over runs: ``g(args, t (N,), Y (S, N)) -> (N,)``."""
    return batch_last(lambda args, t, y: event(args, y))


@functools.lru_cache(maxsize=64)
def program(fun, event, mode: str, rolled: bool = True, observe=None, slots: int | None = None):
    """The batched DOP853 loop ``run(args, Y0 (N, S), grid (G,), t_end, rtol, atol) -> carry``.

    Every run keeps its own time, step size and status (:data:`RUNNING`, :data:`DONE`,
    :data:`EVENT`, :data:`STEP_TOO_SMALL`, :data:`NON_FINITE`); the loop ends when none is
    running. Output samples come from DOP853's own dense output. ``mode`` "full" stores every
    sample in ``carry["out"]`` (G, N, S); "summary" keeps the smallest event value over the
    samples (``carry["gmin"]``, ``carry["gmin_index"]``); "observe" does the same, keeps the
    state there (``carry["gmin_y"]``) and at the last sample (``carry["ylast"]`` (N, S)), and
    reduces ``observe(args, t, y) -> (k,)`` (a few numbers of one run at one state) over the
    loop's accepted points: t = 0 and the end of every accepted step (not the step holding the
    event): ``carry["obs_max"]`` (N, k) the largest value of each (NaN ignored),
    ``carry["obs_after"]`` (N, k) the time of the point after the last one at which it was
    reached (NaN while that is the latest point), ``carry["obs_last"]`` (N, k) its value at the
    last point: what a study needs of each run without its trajectory. The observation is
    evaluated once per step, at its end (t + h, y_new), after the stage loop, which is then the
    summary mode's own: the runs are bit for bit those of "summary". (Measured on paper-leader,
    256 runs of 20 s, idle 2-core machine: +8.4 % CPU over "summary", against +22.0 % with the
    observer traced beside stage 12 in a conditional branch of the stage loop, the form before;
    observing at every output sample cost 20-37 % of the loop.) With an
    ``event``, it is tested at the samples and the step ends, and the step holding its first zero
    is kept (``hit_*``: times, state and dense-output coefficients) for an exact root search on
    the host.

    ``rolled`` (default) computes the 15 stages of a step in one ``fori_loop``, so the vector
    field appears once in the program: compilation is 3-4x shorter (paper-leader: 15 s against
    50-60 s on a loaded 2-core machine). ``rolled=False`` writes every stage out (XLA fuses
    across stages; the stage sums skip the tableau's zeros).

    ``slots`` (fewer than the runs N): at most this many runs step at once, and a run that stops
    hands its slot to the next run waiting (:func:`_queued`), so that the loop does not keep
    stepping (masked) the runs that ended early while the slowest finishes. The result is that of
    the whole batch in one loop, run by run (each run's arithmetic does not depend on its slot).
    """
    check = event is not None
    fun = batch_last(fun)
    if check:
        event = _runs_event(event)
    if mode == "observe":
        observe = batch_last(observe)

        def fun_observed(args, t, y):
            # the vector field and the observation of the same states in one traced call: XLA
            # evaluates their common part (the controller) once
            return fun(args, t, y), observe(args, t, y)

    def run(args, Y0, grid, t_end, rtol, atol):
        N, S = Y0.shape
        out = _loop(args, Y0.T, grid, t_end, rtol, atol)
        for key in ("y", "f", "hit_y", "gmin_y", "ylast", "obs_max", "obs_after", "obs_last"):
            if key in out:
                out[key] = out[key].T
        out["hit_F"] = jnp.swapaxes(out["hit_F"], 1, 2)                   # (7, N, S)
        return out

    def _loop(args, Y0, grid, t_end, rtol, atol):
        S, N = Y0.shape
        G = grid.shape[0]
        t_end = jnp.asarray(t_end, dtype=Y0.dtype)
        t0 = jnp.zeros(N)
        f0, h_abs = _first_step(fun, args, t0, Y0, t_end, rtol, atol)
        c = {"t": t0, "y": Y0, "f": f0, "h": h_abs, "rej": jnp.zeros(N, bool),
             # a run whose initial state is NaN is inert padding: stopped from the start
             "status": jnp.where(jnp.isnan(Y0[0]), DONE, RUNNING).astype(jnp.int32),
             "gi": jnp.ones(N, jnp.int32), "nacc": jnp.zeros(N, jnp.int32), "natt": jnp.zeros(N, jnp.int32),
             "hit_a": jnp.zeros(N), "hit_b": jnp.zeros(N), "hit_t": jnp.zeros(N), "hit_h": jnp.ones(N),
             "hit_y": jnp.zeros_like(Y0), "hit_F": jnp.zeros((7,) + Y0.shape)}      # (7, S, N)
        if mode == "full":
            c["out"] = jnp.zeros((G, N, S)).at[0].set(Y0.T)
        else:
            c["gmin"] = event(args, t0, Y0) if check else jnp.full(N, jnp.inf)
            c["gmin_index"] = jnp.zeros(N, jnp.int32)
        if mode == "observe":
            c["gmin_y"] = Y0
            o0 = observe(args, t0, Y0)                                    # (k, N)
            c["obs_max"], c["obs_after"], c["obs_last"] = o0, jnp.full(o0.shape, jnp.nan), o0
            c["ylast"] = Y0

        def body(c):
            N = c["t"].shape[0]                 # the runs in the loop (the slots, with a queue)
            running = c["status"] == RUNNING
            t, y, f = c["t"], c["y"], c["f"]
            too_small, t_new, h, h_abs = _attempt(t, c["h"], c["rej"], running, t_end)
            hc = _c(h)
            if rolled:
                # every stage, f(t + h, y_new) and the three extra stages of the dense output in
                # one loop: the vector field appears once in the program instead of 15 times; each
                # stage's input is a switch over the tableau's rows (:func:`_stage_input`)
                C = jnp.asarray(_C)

                def stage(st, KA):
                    return KA.at[st].set(fun(args, t + C[st] * h, _stage_input(st, KA, y, hc)))

                # the stacked stages: the work queue's scratch buffer of the previous step when it
                # has one (a stage reads only the stages of its own step, so nothing is zeroed)
                KA0 = (c[_SCRATCH] if _SCRATCH in c else jnp.zeros((_N_EXTENDED,) + y.shape)).at[0].set(f)
                KA = jax.lax.fori_loop(1, _N_EXTENDED, stage, KA0)
                K = [KA[j] for j in range(_N_EXTENDED)]
                y_new = y + _combine(K, _A[_NS]) * hc
                if mode == "observe":
                    # the step end's observation after the stage loop (see the docstring)
                    ob_end = observe(args, t + h, y_new)
            else:
                # every stage written out (XLA fuses across stages; the sums skip the tableau's zeros)
                K = [f]
                for st in range(1, _NS):
                    K.append(fun(args, t + _C[st] * h, y + _combine(K, _A[st, :st]) * hc))
                y_new = y + hc * _combine(K, _B)
                if mode == "observe":
                    f_end, ob_end = fun_observed(args, t + h, y_new)
                    K.append(f_end)
                else:
                    K.append(fun(args, t + h, y_new))
                for st in range(_NS + 1, _N_EXTENDED):
                    K.append(fun(args, t + _C[st] * h, y + _combine(K, _A[st, :st]) * hc))
            f_new, F, ok, h_next, acc, nonfin = _accept(K, y, y_new, f, hc, h_abs, c["rej"], running & ~too_small,
                                                        rtol, atol)
            new = dict(c)
            if _SCRATCH in c:
                new[_SCRATCH] = KA
            hs = jnp.where(h == 0, 1.0, h)

            # the output samples inside the step, one per run per inner iteration
            def pending(s):
                gi = s["gi"]
                return acc & ~s["hit"] & (gi < G) & (grid[jnp.minimum(gi, G - 1)] <= t_new)

            def inner_body(s):
                pend = pending(s)
                gi = s["gi"]
                tk = grid[jnp.minimum(gi, G - 1)]
                yk = _interpolate(F, y, _c((tk - t) / hs))
                s = dict(s)
                if check:
                    g = event(args, tk, yk)
                    hit = pend & (g <= 0)
                    s["hit"] = s["hit"] | hit
                    s["a"] = jnp.where(hit, s["tprev"], s["a"])
                    s["b"] = jnp.where(hit, tk, s["b"])
                    keep = pend & ~hit
                else:
                    keep = pend
                if mode == "full":
                    cur = s["out"][jnp.minimum(gi, G - 1), jnp.arange(N)]             # (N, S)
                    s["out"] = s["out"].at[jnp.minimum(gi, G - 1), jnp.arange(N)].set(jnp.where(keep[:, None], yk.T,
                                                                                                  cur))
                elif check:
                    better = keep & (g < s["gmin"])
                    s["gmin"] = jnp.where(better, g, s["gmin"])
                    s["gmin_index"] = jnp.where(better, gi, s["gmin_index"])
                    if mode == "observe":
                        s["gmin_y"] = jnp.where(_c(better), yk, s["gmin_y"])
                if mode == "observe":
                    s["ylast"] = jnp.where(_c(keep), yk, s["ylast"])
                s["gi"] = gi + keep.astype(jnp.int32)
                s["tprev"] = jnp.where(keep, tk, s["tprev"])
                return s

            s0 = {"gi": c["gi"], "hit": jnp.zeros(N, bool), "a": jnp.zeros(N), "b": jnp.zeros(N), "tprev": t}
            if mode == "full":
                s0["out"] = c["out"]
            else:
                for key in _CARRIED:
                    if key in c:
                        s0[key] = c[key]
            s1 = jax.lax.while_loop(lambda s: jnp.any(pending(s)), inner_body, s0)
            hit = s1["hit"]
            if check:      # the step end (scipy's solver.y) is checked too
                end_hit = acc & ~hit & (event(args, t_new, y_new) <= 0)
                s1["a"] = jnp.where(end_hit, s1["tprev"], s1["a"])
                s1["b"] = jnp.where(end_hit, t_new, s1["b"])
                hit = hit | end_hit
            new["gi"] = s1["gi"]
            if mode == "full":
                new["out"] = s1["out"]
            else:
                for key in _CARRIED:
                    if key in s1:
                        new[key] = s1[key]
            if mode == "observe":
                # the observation at the accepted step's end (not the step holding the event: the
                # host adds the observation at the event)
                kept = _c(acc & ~hit)
                top = jnp.where(kept, jnp.fmax(c["obs_max"], ob_end), c["obs_max"])
                reached = kept & (ob_end >= top)
                follows = kept & jnp.isnan(c["obs_after"]) & ~jnp.isnan(top)      # the point after the max
                new["obs_after"] = jnp.where(reached, jnp.nan, jnp.where(follows, _c(t_new), c["obs_after"]))
                new["obs_max"] = top
                new["obs_last"] = jnp.where(kept, ob_end, c["obs_last"])
            # the step holding the event (at most once per run): written in a conditional taken only
            # when a run hits, so that the step's dense output is not combined again for it every step
            hit_keys = ("hit_a", "hit_b", "hit_t", "hit_h", "hit_y", "hit_F")

            def record_hit(old):
                put = dict(zip(hit_keys, (s1["a"], s1["b"], t, h, y, jnp.stack(F))))
                return tuple(jnp.where(hit.reshape((1,) * (o.ndim - 1) + (-1,)), put[k], o)
                             for k, o in zip(hit_keys, old))

            recorded = jax.lax.cond(jnp.any(hit), record_hit, lambda old: old, tuple(c[k] for k in hit_keys))
            new.update(zip(hit_keys, recorded))
            new["t"] = jnp.where(acc, t_new, t)
            new["y"] = jnp.where(_c(acc), y_new, y)
            new["f"] = jnp.where(_c(acc), f_new, f)
            new["h"] = jnp.where(running, h_next, c["h"])
            new["rej"] = jnp.where(running, ~ok, c["rej"])
            new["nacc"] = c["nacc"] + acc.astype(jnp.int32)
            new["natt"] = c["natt"] + running.astype(jnp.int32)
            status = c["status"]
            status = jnp.where(too_small, STEP_TOO_SMALL, status)
            status = jnp.where(nonfin, NON_FINITE, status)
            status = jnp.where(acc & (t_new >= t_end), DONE, status)
            status = jnp.where(hit, EVENT, status)
            new["status"] = status
            return new

        if slots is not None and slots < N:
            return _queued(body, c, slots, rolled)
        return jax.lax.while_loop(lambda c: jnp.any(c["status"] == RUNNING), body, c)

    return run


#: The work queue's carry entry of the stacked stages (16, S, slots) of the rolled loop.
_SCRATCH = "_stages"

#: Carry entries whose run axis is not the last one (their axis 1: (G, N, ...)).
_RUN_AXIS_1 = ("out",)


def _take(x, key, idx):
    """Columns ``idx`` (runs) of one carry entry."""
    return jnp.take(x, idx, axis=1 if key in _RUN_AXIS_1 else x.ndim - 1)


def _put(x, key, idx, v):
    """Columns ``idx`` of one carry entry set to ``v`` (indices out of range dropped)."""
    if key in _RUN_AXIS_1:
        return x.at[:, idx].set(v, mode="drop")
    return x.at[..., idx].set(v, mode="drop")


def _where_runs(mask, key, new, old):
    """``new`` where ``mask`` (per run, (B,)) else ``old``, for one carry entry."""
    shape = [1] * old.ndim
    shape[1 if key in _RUN_AXIS_1 else old.ndim - 1] = mask.shape[0]
    return jnp.where(mask.reshape(shape), new, old)


def _queued(body, c, slots, rolled=False):
    """The loop ``body`` over N runs with at most ``slots`` stepping at once: a work queue.

    ``c`` is the initial carry of all N runs (every entry with the runs along its run axis). The
    loop steps a working carry of ``slots`` runs; after a step, once enough of them have stopped
    (1/32 of the slots, or all), their carries are written back to their columns of the N-run
    carry and the next waiting runs' initial carries are taken from it in their place (a waiting
    run's column still holds its initial carry). Slots left when the queue is empty idle (not
    running) until the last run stops. Returns the N-run carry, as the plain loop would.
    """
    N = c["t"].shape[0]
    keys = sorted(c)
    work = {k: _take(c[k], k, jnp.arange(slots)) for k in keys}
    if rolled:
        # the stacked stages of the slots, carried from step to step (not part of any run's carry)
        work[_SCRATCH] = jnp.zeros((_N_EXTENDED,) + work["y"].shape, work["y"].dtype)
    least = max(1, slots // 32)

    def harvest(state):
        work, res, slot_run, nxt = state
        stopped = (work["status"] != RUNNING) & (slot_run >= 0)
        idx = jnp.where(stopped, slot_run, N)                      # N: out of range, dropped
        res = {k: _put(res[k], k, idx, work[k]) for k in keys}
        new = nxt + jnp.cumsum(stopped.astype(jnp.int32), dtype=jnp.int32) - 1   # the next waiting runs, in slot order
        take = stopped & (new < N)
        src = jnp.where(take, new, 0)
        work = {**work, **{k: _where_runs(take, k, _take(res[k], k, src), work[k]) for k in keys}}
        slot_run = jnp.where(take, new, jnp.where(stopped, -1, slot_run)).astype(jnp.int32)
        nxt = jnp.minimum(nxt + jnp.sum(stopped.astype(jnp.int32)), N).astype(jnp.int32)
        return work, res, slot_run, nxt

    def steps(state):
        # steps until enough runs have stopped (or none runs), then one harvest: a loop inside the
        # loop, not a conditional harvest after every step (a conditional copies the whole working
        # carry through its untaken branch)
        work, res, slot_run, nxt = state

        def stepping(work):
            stopped = (work["status"] != RUNNING) & (slot_run >= 0)
            return (jnp.sum(stopped.astype(jnp.int32)) < least) & jnp.any(work["status"] == RUNNING)

        work = jax.lax.while_loop(stepping, body, work)
        return harvest((work, res, slot_run, nxt))

    def more(state):
        work, res, slot_run, nxt = state
        return jnp.any(work["status"] == RUNNING) | (nxt < N)

    state = (work, c, jnp.arange(slots, dtype=jnp.int32), jnp.asarray(slots, jnp.int32))
    work, res, slot_run, nxt = jax.lax.while_loop(more, steps, state)
    return harvest((work, res, slot_run, nxt))[1]


def nfev(n_accepted: int, n_attempted: int) -> int:
    """Right-hand-side evaluations of a run, counted as scipy counts them: 2 for the initial
    step, 12 per attempted step and 3 per accepted one (its dense output)."""
    return 2 + 12 * n_attempted + 3 * n_accepted


#: :func:`single`: at most this many floats in one call's records (the accepted steps one compiled call
#: returns: 1,024 steps of paper-leader, fewer for larger states).
RECORD_FLOATS = 1 << 20
#: :func:`single`: at most this many steps recorded per compiled call (paper-leader's 80 s take 748).
RECORD_STEPS = 1024
#: :func:`single`: samples interpolated on the host at a time.
HOST_SAMPLES = 1024


class Single:
    """One run of DOP853 with all its output samples (:func:`single` builds it).

    ``program(args, c, t_end, rtol, atol) -> (c, n, rec)``: the compiled part, a pure JAX function:
    up to ``R`` steps from the carry ``c`` (:meth:`start`), the ``n`` accepted ones recorded in the
    rows of ``rec`` (R, 8 S + 4): the state at the step's start, its 7 dense-output coefficients,
    t, t_new, h and the attempts so far. ``run(args, Y0, grid, t_end, rtol, atol, call=None)``:
    the whole run, calling ``program`` until the run stops and interpolating the samples of the
    recorded steps on the host; ``call(inputs) -> outputs`` (numpy) runs the program (default: its
    ``jax.jit``), so that the caller may compile it ahead of time and time it.
    """

    def __init__(self, program, host_event, chunk, host_fun):
        self.program = program
        self.host_event = host_event
        self.host_fun = host_fun
        self.chunk = chunk
        self._jit = None

    def records(self, S: int) -> int:
        """Steps recorded per compiled call for a state of S numbers."""
        return self.chunk or max(16, min(RECORD_STEPS, RECORD_FLOATS // (8 * S + 4)))

    def start(self, Y0, args=None, t_end=None, rtol=None, atol=None):
        """The program's initial carry for the state Y0 (1, S) (numpy). With ``host_fun`` the first
        step (f(0, y0) and the initial step size) is scipy's own, ``scipy.integrate.DOP853``'s
        constructor with ``host_fun``; else the program's first call computes it."""
        Y0 = np.asarray(Y0, dtype=float).T
        c = {"t": np.zeros(1), "y": Y0, "f": np.zeros_like(Y0), "h": np.zeros(1), "rej": np.zeros(1, bool),
             "status": np.zeros(1, np.int32), "nacc": np.zeros(1, np.int32), "natt": np.zeros(1, np.int32),
             "fresh": np.ones(1, bool)}
        if self.host_fun is not None:
            first = DOP853(lambda t, y: self.host_fun(args, t, y), 0.0, Y0[:, 0], float(t_end), rtol=rtol, atol=atol)
            c["f"][:, 0], c["h"][0], c["fresh"][0] = first.f, first.h_abs, False
        return c

    def run(self, args, Y0, grid, t_end, rtol, atol, call=None):
        """The run from Y0 (1, S) with its samples on ``grid`` (G,) (numpy, sorted, grid[0] = 0): the
        carry of :func:`program` in mode "full" with N = 1, as numpy arrays (``t`` and ``y``: the end
        of the last step kept; for a run stopped by the event, of the step holding it)."""
        if call is None:
            if self._jit is None:
                self._jit = jax.jit(self.program)
            call = lambda inputs: jax.tree_util.tree_map(np.asarray, self._jit(*inputs))   # noqa: E731
        grid = np.asarray(grid, dtype=float)
        G, S = grid.shape[0], np.shape(Y0)[-1]
        out = np.zeros((G, S))
        out[0] = np.asarray(Y0, dtype=float)[0]
        c = self.start(Y0, args, t_end, rtol, atol)
        res = {"gi": np.ones(1, np.int64), "hit_a": np.zeros(1), "hit_b": np.zeros(1), "hit_t": np.zeros(1),
               "hit_h": np.ones(1), "hit_y": np.zeros((1, S)), "hit_F": np.zeros((7, 1, S))}
        gi = 1
        while True:
            nacc0 = int(c["nacc"][0])
            c, n, rec = call((args, c, t_end, rtol, atol))
            c = {key: np.array(v) for key, v in c.items()}
            n = int(n)
            rec = rec[:n]
            status = int(c["status"][0])
            hit, k = False, n - 1
            if n:
                ends = rec[:, 8 * S + 1]
                hi = int(np.searchsorted(grid, ends[-1], side="right"))      # the samples inside these steps
                if hi > gi:
                    tk = grid[gi:hi]
                    j = np.searchsorted(ends, tk, side="left")                # the step holding each
                    h = rec[j, 8 * S + 2]
                    x = ((tk - rec[j, 8 * S]) / np.where(h == 0, 1.0, h))[:, None]
                    coef = rec[:, S:8 * S].reshape(n, 7, S).transpose(1, 0, 2)    # (7, n, S)
                    # HOST_SAMPLES at a time (the temporaries stay small), the event checked on each
                    # block; the first block with a sample at the event ends the run
                    for w0 in range(0, tk.size, HOST_SAMPLES):
                        w = slice(w0, w0 + HOST_SAMPLES)
                        yk = _interpolate(list(np.take(coef, j[w], axis=1)), rec[j[w], :S], x[w])    # (W, S)
                        keep = yk.shape[0]
                        if self.host_event is not None:
                            hits = np.asarray(self.host_event(args, yk)) <= 0
                            if hits.any():
                                hit = True
                                keep = int(np.argmax(hits))
                                k = int(j[w0 + keep])
                        out[gi:gi + keep] = yk[:keep]
                        gi += keep
                        if hit:
                            break
            if hit:
                # a sample at the event: the run ends at its step k (the steps recorded after it dropped)
                status = EVENT
                res["hit_b"][0] = grid[gi]
                c["nacc"][0] = nacc0 + k + 1
                c["natt"][0] = int(rec[k, 8 * S + 3])
                c["t"][0] = rec[k, 8 * S + 1]
                c["y"][:, 0] = rec[k, :S] + rec[k, S:2 * S]
            elif status == EVENT:
                res["hit_b"][0] = rec[k, 8 * S + 1]                           # the step end
            if status == EVENT:
                res["hit_t"][0], res["hit_h"][0] = rec[k, 8 * S], rec[k, 8 * S + 2]
                res["hit_y"][0] = rec[k, :S]
                res["hit_F"][:, 0] = rec[k, S:8 * S].reshape(7, S)
                # the bracket's left end: the last sample kept inside the step, or the step's start
                res["hit_a"][0] = max(res["hit_t"][0], grid[max(gi - 1, 0)])
            if status != RUNNING:
                break
        c["status"][0] = status
        res["gi"][0] = gi
        res.update({"t": c["t"], "y": c["y"].T, "f": c["f"].T, "h": c["h"], "rej": c["rej"], "status": c["status"],
                    "nacc": c["nacc"], "natt": c["natt"], "out": out[:, None, :]})
        return res


@functools.lru_cache(maxsize=16)
def single(fun, event, chunk: int | None = None, host_event=None, host_fun=None) -> Single:
    """DOP853 for ONE run with all its output samples (:class:`Single`): the same steps, samples,
    statuses, counts and event bracket as :func:`program` in mode "full" with N = 1. Built for
    small states, where a step costs the fixed overhead of its few hundred small XLA operations,
    not arithmetic.

    How it differs from :func:`program`:

    * XLA:CPU runs a sequence of operations inline on the calling thread only when every buffer
      it touches is at most 512 bytes or it has at most 8 operations (otherwise as a concurrent
      task graph, several times slower per operation). So a step (15 stages in one rolled loop,
      error estimate, step-size control, dense output, the event at the step end) is one
      conditional whose buffers are all one run's state: the 16 stages are separate (S, 1)
      arrays, not one (16, S, 1) array. The loop around it only writes the step's record.
    * The stage sum of stage s is a ``lax.switch`` over the tableau's rows, each a sum with its
      coefficients as constants (zeros skipped): a product with the row read at s, or a
      tensordot with the stacked stages as in :func:`program`, cost 3-8x the vector field.
    * The compiled program only steps: it returns the accepted steps (state, dense-output
      coefficients, t, t_new, h, attempts), up to :meth:`Single.records` per call, and the host
      interpolates the samples inside them with numpy (:func:`_interpolate`, the one dense output)
      and checks ``host_event`` at each; a sample at the event ends the run at its step. (The
      samples' pass inside the program was a fifth of its compile time; on the host it costs
      about a millisecond for paper-leader's 4,001 samples.) The event at the step ends is tested
      in the program, which stops there.

    * With ``host_fun(args, t, y (S,))``, the vector field in numpy, the first step (f(0, y0) and
      the initial step size) is computed on the host by ``scipy.integrate.DOP853`` itself: the
      program then holds the vector field once, in the stage loop, not twice (paper-leader: its
      compile takes 2.2 s of CPU instead of 3.2 s). The arithmetic of the first step is then
      numpy's, not XLA's (the same to rounding).

    ``event(args, y)`` is traced (the step ends); ``host_event(args, Y (W, S)) -> (W,)`` is its
    numpy twin for the samples (default: ``event`` itself, when it is array-API code that numpy
    runs). ``chunk``: steps per call (default :meth:`Single.records`).
    """
    check = event is not None
    fun_b = batch_last(fun)
    if check:
        event_b = _runs_event(event)

    def stages(args, t, y, f, h):
        """The 16 stages of the step of size h from (t, y), f = f(t, y): a tuple of (S, 1) arrays."""
        hc = _c(h)
        C = jnp.asarray(_C)
        # the stage sum of stage st with the tableau's row as constants, one branch per row (a
        # product with the row read at st, or a tensordot with the stacked stages, costs 3-8x
        # the vector field itself: paper-leader, 840 steps of 15 stages, 15 ms against 47-125 ms)
        rows = [functools.partial(lambda K, r: _combine(list(K), _A[r]), r=r) for r in range(_N_EXTENDED)]

        def stage(st, K):
            new = fun_b(args, t + C[st] * h, y + jax.lax.switch(st, rows, K) * hc)
            return (K[0],) + tuple(jnp.where(st == j, new, K[j]) for j in range(1, _N_EXTENDED))

        K0 = (f,) + tuple(jnp.zeros_like(f) for _ in range(1, _N_EXTENDED))
        return jax.lax.fori_loop(1, _N_EXTENDED, stage, K0)

    def core(args, t, y, f, h_prop, rej, running, t_end, rtol, atol):
        too_small, t_new, h, h_abs = _attempt(t, h_prop, rej, running, t_end)
        K = list(stages(args, t, y, f, h))
        hc = _c(h)
        y_new = y + _combine(K, _A[_NS]) * hc
        f_new, F, ok, h_next, acc, nonfin = _accept(K, y, y_new, f, hc, h_abs, rej, running & ~too_small, rtol, atol)
        r = {"too_small": too_small, "t_new": t_new, "h": h, "y_new": y_new, "f_new": f_new, "F": F, "ok": ok,
             "h_next": h_next, "acc": acc, "nonfin": nonfin}
        r["end_g"] = event_b(args, t_new, y_new) if check else jnp.ones_like(t)
        return r

    def program(args, c, t_end, rtol, atol):
        S = c["y"].shape[0]
        R = chunk or max(16, min(RECORD_STEPS, RECORD_FLOATS // (8 * S + 4)))
        t_end = jnp.asarray(t_end, dtype=c["y"].dtype)
        c = dict(c)
        if host_fun is None:       # the first call: f(t0, y0) and the first step size
            c["f"], c["h"] = jax.lax.cond(c["fresh"][0],
                                          lambda: _first_step(fun_b, args, c["t"], c["y"], t_end, rtol, atol),
                                          lambda: (c["f"], c["h"]))
        c["fresh"] = jnp.zeros_like(c["fresh"])
        width = 8 * S + 4

        def step(c):
            """One step of the run from the carry ``c`` (all small arrays): the new carry (the event at
            the step end counted) and the step's record."""
            running = c["status"] == RUNNING
            r = core(args, c["t"], c["y"], c["f"], c["h"], c["rej"], running, t_end, rtol, atol)
            t, y, acc = c["t"], c["y"], r["acc"]
            hit = acc & (r["end_g"] <= 0) if check else jnp.zeros_like(acc)
            new = dict(c)
            new["t"] = jnp.where(acc, r["t_new"], t)
            new["y"] = jnp.where(_c(acc), r["y_new"], y)
            new["f"] = jnp.where(_c(acc), r["f_new"], c["f"])
            new["h"] = jnp.where(running, r["h_next"], c["h"])
            new["rej"] = jnp.where(running, ~r["ok"], c["rej"])
            new["nacc"] = c["nacc"] + acc.astype(jnp.int32)
            new["natt"] = c["natt"] + running.astype(jnp.int32)
            status = c["status"]
            status = jnp.where(r["too_small"], STEP_TOO_SMALL, status)
            status = jnp.where(r["nonfin"], NON_FINITE, status)
            status = jnp.where(acc & (r["t_new"] >= t_end), DONE, status)
            new["status"] = jnp.where(hit, EVENT, status)
            # the record: y, the 7 dense-output coefficients, t, t_new, h, attempts so far
            record = (y,) + tuple(r["F"]) + (t[:, None], r["t_new"][:, None], r["h"][:, None],
                                             new["natt"].astype(y.dtype)[:, None])
            return new, record, acc[0]

        def skip_step(c):          # not taken (the loop runs while the run does): the carry as it is
            return c, (c["y"],) * 8 + (c["t"][:, None],) * 4, jnp.asarray(False)

        def steps(state):
            """One step, recorded (row n of ``rec``): the step itself is a conditional whose buffers
            are all one run's state, so XLA runs its operations inline; the loop's own body (the
            conditional, the record's write) is a few operations."""
            c, n, rec = state
            c, record, acc = jax.lax.cond(c["status"][0] == RUNNING, step, skip_step, c)
            rec = jax.lax.dynamic_update_slice(rec, jnp.concatenate(record, axis=0)[:, 0][None], (n, jnp.int32(0)))
            return c, n + acc.astype(jnp.int32), rec

        return jax.lax.while_loop(lambda s: (s[0]["status"][0] == RUNNING) & (s[1] < R), steps,
                                  (c, jnp.int32(0), jnp.zeros((R, width), c["y"].dtype)))

    return Single(program, (host_event or event) if check else None, chunk, host_fun)

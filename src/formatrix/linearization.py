"""The closed loop linearised about its target: why a formation converges slowly.

:func:`linearize` gives the python-control ``StateSpace`` ``(A, B, C, D)`` of the closed loop
at an operating point (default: the target at time t), with inputs the external forces on
the agents and outputs their positions and the edge lengths; :func:`predict_convergence`
reads from ``A`` the eigenvalues, the slowest decay rate, the predicted settling time and the
slowest mode's shape, and :func:`measured_convergence` measures the same figures on a run.

The Jacobians are taken of :meth:`ClosedLoop.rhs <formatrix.ClosedLoop.rhs>` itself, the one
vector field every engine integrates: exactly by JAX forward-mode differentiation when the
JAX extra is installed, otherwise by central differences whose truncation error is estimated
by Richardson comparison with a doubled step and reported (``jacobian_error``).

Under the formation law alone the target is not isolated: translating or turning the whole
formation costs nothing, so ``A`` has ``2 k`` zero eigenvalues for the ``k = d (d + 1) / 2``
trivial motions (translation and rotation, each a position and a velocity). They are split
off exactly, on the invariant subspace those motions span, and reported as ``neutral``; the
slowest *decay* is taken over the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .closedloop import ClosedLoop
from .exceptions import FormatrixError, FormatrixValueError
from .geometry import formation_matrix, place_shape
from .rigidity import trivial_motions

__all__ = ["Linearization", "ConvergencePrediction", "linearization", "linearize", "predict_convergence",
           "measured_convergence", "SETTLING_FRACTION"]

#: The settling criterion: the error stays within this fraction of its initial size (2 %).
SETTLING_FRACTION = 0.02


@dataclass(frozen=True, eq=False)
class Linearization:
    """``x' = A x + B f``, ``y = C x + D f`` about ``state`` at time ``t`` (deviations from it).

    A (s, s), B (s, n d), C (n d + m, s), D (n d + m, n d) with s the state size (the layout of
    :class:`~formatrix.StateLayout`); inputs are the external forces on the agents [N], outputs
    the positions [m] and the edge lengths [m].

    Attributes
    ----------
    A, B, C, D : arrays
        The state-space matrices (shapes above).
    t : float [s]
        The time at which the references were frozen.
    state : (s,) array
        The operating point (flat state).
    closed_loop : ClosedLoop
        The loop that was linearised.
    residual : float
        ``|f(t, x*) - x*'|_inf`` (see below).
    jacobian : str
        How A and B were obtained.
    jacobian_error : float
        Estimated largest error of an entry of A.
    state_names, input_names, output_names : tuple of str
        Names of the states, inputs and outputs, in order.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    t: float
    state: np.ndarray
    closed_loop: ClosedLoop = field(repr=False)
    #: ``|f(t, x*) - x*'|_inf``: 0 at an equilibrium or on an exact trajectory of the loop; the
    #: target of leader control on an accelerating path is neither, and the linearisation is
    #: then the frozen-time one.
    residual: float
    #: "jax" (exact) or "finite-difference".
    jacobian: str
    #: Estimated largest error of an entry of A (0 for JAX).
    jacobian_error: float
    state_names: tuple
    input_names: tuple
    output_names: tuple

    def statespace(self):
        """The python-control ``StateSpace`` (needs the ``linear`` extra: python-control)."""
        try:
            import control
        except ImportError as exc:
            raise FormatrixError("`linearize` returns a python-control StateSpace: install python-control "
                                 "(pip install 'formatrix[linear]'), or use `linearization(...)` for the matrices") from exc
        return control.ss(self.A, self.B, self.C, self.D, states=list(self.state_names),
                          inputs=list(self.input_names), outputs=list(self.output_names),
                          name="formatrix closed loop")


@dataclass(frozen=True, eq=False)
class ConvergencePrediction:
    """What the linearisation predicts about the approach to the target.

    Attributes
    ----------
    eigenvalues : (s,) complex [1/s]
        Sorted by decreasing real part (slowest first), neutral ones excluded.
    neutral : int
        The zero eigenvalues of the trivial motions split off.
    decay_rate : float [1/s]
        ``-max Re(lambda)`` (<= 0: not asymptotically stable).
    settling_time : float [s]
        ``ln(1 / 0.02) / decay_rate`` (inf when not stable).
    slowest_eigenvalue : complex
    mode : (n, d) real
        The slowest mode's position part (largest agent displacement 1), up to sign.
    damping_ratio : float
        ``-Re / |lambda|`` of the slowest eigenvalue.
    linearization : Linearization
        The linearisation it was computed from.
    """

    eigenvalues: np.ndarray
    neutral: int
    decay_rate: float
    settling_time: float
    slowest_eigenvalue: complex
    mode: np.ndarray
    damping_ratio: float
    linearization: Linearization = field(repr=False)

    def as_dict(self) -> dict:
        """JSON-ready: rates [1/s], times [s]."""
        lam = self.slowest_eigenvalue
        return {
            "predicted_decay_rate": self.decay_rate,
            "predicted_settling_time_s": None if math.isinf(self.settling_time) else self.settling_time,
            "slowest_eigenvalue": [lam.real, lam.imag],
            "slowest_damping_ratio": self.damping_ratio,
            "neutral_modes": self.neutral,
            "linearized_at_t": self.linearization.t,
            "jacobian": self.linearization.jacobian,
        }

    def describe(self) -> str:
        """Two lines for ``formatrix show``."""
        lam = self.slowest_eigenvalue
        if self.decay_rate <= 0:
            return (f"linearisation at the target: NOT asymptotically stable (slowest eigenvalue "
                    f"{lam.real:.4g}{lam.imag:+.4g}j 1/s)")
        kind = "oscillatory" if abs(lam.imag) > 1e-9 * abs(lam) else "real"
        extra = f", {self.neutral} neutral (trivial motions)" if self.neutral else ""
        return (f"linearisation at the target: slowest decay rate {self.decay_rate:.4g} 1/s "
                f"({kind} mode, eigenvalue {lam.real:.4g}{lam.imag:+.4g}j, damping ratio {self.damping_ratio:.3g}{extra})\n"
                f"predicted settling time (2 %): {self.settling_time:.4g} s")


# ---------------------------------------------------------------------------- the operating point
def _problem_of(obj):
    from .scenarios import Scenario
    from .simulation import Problem

    if isinstance(obj, Scenario):
        return obj.problem, obj.shape
    if isinstance(obj, Problem):
        return obj, None
    if isinstance(obj, ClosedLoop):
        return None, None
    raise FormatrixValueError(f"expected a Scenario, a Problem or a ClosedLoop, got {type(obj).__name__}")


def target_state(closed_loop: ClosedLoop, t: float = 0.0, shape=None) -> np.ndarray:
    """The flat state of the target at time t [s]: the VRS (position control), the shape placed at
    ``a*(t)`` (leader control) or the shape at rest (formation law alone; ``shape`` (n, d) [m]
    needed), headings at their references, ``zt = 0``."""
    cl = closed_loop
    t = float(t)
    kind = cl.kind
    if kind == "position":
        r, v, _ = cl.external.target(t)
    elif kind == "leader":
        ext = cl.external
        S = ext.target if ext.target is not None else shape
        if S is None:
            raise FormatrixValueError("leader control without a `target` shape: pass `state=` to linearise")
        a, adot, _ = ext.reference.evaluate(t)
        r, v = place_shape(S, ext.leader, ext.neighbour, a, adot, third=ext.third)
    else:
        if shape is None:
            raise FormatrixValueError("the formation law alone has no target position: pass a Scenario with a "
                                      "[shape], or `state=`")
        r = np.asarray(shape, dtype=float)
        v = np.zeros_like(r)
    phi = w = None
    if cl.layout.attitude:
        phi, w = cl.plant.hover_attitude()          # quadrotors: level at the desired yaw
    elif cl.plant.rigid_body:
        ori = cl.orientation
        if ori.reference is None:
            phi = w = np.zeros(cl.graph.n)
        else:
            phi, w, _ = ori.reference.evaluate(t)
    zt = np.zeros(cl.graph.m) if cl.formation.dynamic else None
    return cl.layout.pack(np.asarray(r, float), np.asarray(v, float), phi, w, zt)


def _names(cl: ClosedLoop):
    g, lay = cl.graph, cl.layout
    ax = "xyz"[:lay.d] if lay.d <= 3 else [f"q{k}" for k in range(lay.d)]
    lab = [g.label(i) for i in range(g.n)]
    states = [f"{a}_{i}" for i in lab for a in ax] + [f"v{a}_{i}" for i in lab for a in ax]
    if lay.attitude:
        states += [f"q{c}_{i}" for i in lab for c in "wxyz"] + [f"w{c}_{i}" for i in lab for c in "123"]
    elif lay.rigid:
        states += [f"phi_{i}" for i in lab] + [f"w_{i}" for i in lab]
    edges = [f"({g.label(int(a))},{g.label(int(b))})" for a, b in g.edges]
    states += [f"zt_{e}" for e in edges][:lay.m_dynamic]
    inputs = [f"f{a}_{i}" for i in lab for a in ax]
    outputs = [f"{a}_{i}" for i in lab for a in ax] + [f"z_{e}" for e in edges]
    return tuple(states), tuple(inputs), tuple(outputs)


# ---------------------------------------------------------------------------- Jacobians
def _rhs(closed_loop, t, y, f):
    return closed_loop.rhs(t, y, f)


_JAX_JACOBIAN = []   # the jitted Jacobian, built on first use (compiled once per team structure)

#: XLA options of the Jacobian's program: it is evaluated once per operating point (every `run`,
#: `show` and `reproduce` of a team structure compiles it), so XLA's optimisation passes cost far
#: more than they could save: the paper teams' program compiles in 0.28-0.43 s instead of
#: 1.4-1.8 s with XLA's defaults (0.71-0.75 s with the test suite's cheaper flags) and runs in
#: 3 ms either way. Not fast-math: the same IEEE operations, fused and ordered differently, so
#: entries of A move by rounding only (paper-leader: 3.9e-14 absolute against XLA's defaults,
#: the same as the test suite's flags give; docs/linearization.md).
_ONE_SHOT_XLA = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True,
                 "xla_cpu_use_fusion_emitters": False}


def _jax_jacobians(cl, t, y, f):
    try:
        from .engines import jax_engine  # noqa: F401  (64-bit floats, pytree registration)
        import jax
        import jax.numpy as jnp
    except ImportError:
        return None
    if not _JAX_JACOBIAN:
        _JAX_JACOBIAN.append(jax.jit(jax.jacfwd(_rhs, argnums=(2, 3)), compiler_options=_ONE_SHOT_XLA))
    A, B = _JAX_JACOBIAN[0](cl, jnp.asarray(float(t)), jnp.asarray(y), jnp.asarray(f))
    return np.asarray(A).reshape(y.size, y.size), np.asarray(B).reshape(y.size, f.size), 0.0


def _fd_jacobians(cl, t, y, f):
    """Central differences in every state and input coordinate at steps h and 2 h, combined by
    Richardson extrapolation. The reported error is their largest difference, which bounds the
    extrapolated Jacobian's error both where the loop is smooth (O(h^2) differences) and at the
    target of the paper's barrier spring, whose force has a jump in its second derivative at
    zt = 0 (there the differences are only O(h))."""
    x0 = np.concatenate([y, f.ravel()])
    ny = y.size

    def fun(x):
        return np.asarray(cl.rhs(t, x[:ny], x[ny:].reshape(f.shape)), dtype=float)

    def central(h):
        J = np.empty((ny, x0.size))
        for k in range(x0.size):
            e = np.zeros_like(x0)
            e[k] = h[k]
            J[:, k] = (fun(x0 + e) - fun(x0 - e)) / (2 * h[k])
        return J

    h = np.cbrt(np.finfo(float).eps) * np.maximum(1.0, np.abs(x0))
    J1, J2 = central(h), central(2 * h)
    err = float(np.max(np.abs(J2 - J1)))
    J = (4.0 * J1 - J2) / 3.0
    return J[:, :ny], J[:, ny:], err


def linearization(scenario_or_problem, state=None, *, t: float = 0.0, exact: bool | None = None) -> Linearization:
    """The matrices of :func:`linearize` and how they were obtained (no python-control needed).

    Parameters
    ----------
    scenario_or_problem : Scenario, Problem or ClosedLoop
    state : (s,) array, optional
        The operating point (the flat state, :class:`~formatrix.StateLayout`); default the target
        at time t (:func:`target_state`).
    t : float [s]
        The time at which time-varying references are frozen (default 0).
    exact : bool or None
        True: JAX derivatives (an error without JAX); False: checked finite differences; None
        (default): JAX when installed.
    """
    problem, shape = _problem_of(scenario_or_problem)
    cl = scenario_or_problem if problem is None else problem.closed_loop
    if not cl.plant.holonomic:
        raise FormatrixValueError(
            "linearisation needs holonomic robots; a differential drive's heading is neutral internal dynamics "
            "(any heading is an equilibrium): linearise its hand points, which follow the point-mass closed loop "
            "exactly under feedback linearisation: `problem.as_point_masses()` (docs/diffdrive.md)")
    lay = cl.layout
    if not math.isfinite(t):
        raise FormatrixValueError(f"`t` must be a finite time [s], got {t}")
    if state is None:
        y = target_state(cl, t, shape)
    else:
        y = np.asarray(state, dtype=float)
        if y.shape != (lay.size,):
            raise FormatrixValueError(f"`state` must be the flat state of shape ({lay.size},), got {y.shape}")
        if not np.all(np.isfinite(y)):
            raise FormatrixValueError("`state` has non-finite entries")
    f = np.zeros((lay.n, lay.d))
    jac = None if exact is False else _jax_jacobians(cl, t, y, f)
    if jac is None and exact:
        raise FormatrixError("exact Jacobians need JAX: install the jax extra (pip install 'formatrix[jax]')")
    how = "jax" if jac is not None else "finite-difference"
    A, B, err = jac if jac is not None else _fd_jacobians(cl, t, y, f)
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise FormatrixValueError(f"the closed loop is not differentiable at this state (t = {t} s): "
                                  "the Jacobian has non-finite entries")
    r, v = lay.unpack(y)[:2]
    # the target's own motion: x*' for an exact trajectory (positions move with v, the rest is
    # compared with the loop's answer, which is exact for position control's feedforward)
    ydot = np.asarray(cl.rhs(t, y), dtype=float)
    nd = lay.n * lay.d
    residual = float(np.max(np.abs(ydot[:nd] - v.ravel()))) if nd else 0.0
    if state is None and cl.kind == "position":
        acc = cl.external.target(t)[2]
        residual = max(residual, float(np.max(np.abs(ydot[nd:2 * nd] - np.asarray(acc).ravel()))))
    elif state is None:
        residual = max(residual, float(np.max(np.abs(ydot[nd:2 * nd]))))
    # outputs: positions and edge lengths, dz = F(r) dr
    C = np.zeros((nd + cl.graph.m, lay.size))
    C[:nd, :nd] = np.eye(nd)
    C[nd:, :nd] = formation_matrix(np.asarray(r), cl.graph.edges)
    D = np.zeros((C.shape[0], nd))
    states, inputs, outputs = _names(cl)
    return Linearization(A=A, B=B, C=C, D=D, t=float(t), state=y, closed_loop=cl, residual=residual,
                         jacobian=how, jacobian_error=err, state_names=states, input_names=inputs,
                         output_names=outputs)


def linearize(scenario_or_problem, state=None, *, t: float = 0.0, exact: bool | None = None):
    """The closed loop linearised at its target (or at ``state``): a python-control ``StateSpace``.

    Inputs: the external forces on the agents ``f_x_i, f_y_i`` [N]; outputs: the positions
    ``x_i, y_i`` [m] and the edge lengths ``z_(i,j)`` [m]; states: deviations of the flat state
    (positions, velocities, headings, their rates, ``zt``) from the operating point.

    Parameters
    ----------
    scenario_or_problem, state, t, exact :
        As for :func:`linearization`.

    >>> import formatrix as fx
    >>> sys = fx.linearize(fx.load_scenario("paper-position"), exact=False)
    >>> sys.nstates, sys.ninputs, sys.noutputs
    (36, 12, 27)
    """
    return linearization(scenario_or_problem, state, t=t, exact=exact).statespace()


# ---------------------------------------------------------------------------- reading A
def _trivial_basis(lin: Linearization):
    """Orthonormal basis (s, 2 k) of the trivial motions' invariant subspace: rigid displacements
    of the positions and the same as velocities (formation law alone), else empty."""
    cl = lin.closed_loop
    lay = cl.layout
    if cl.kind != "formation":
        return np.zeros((lay.size, 0))
    r = lay.unpack(lin.state)[0]
    T = trivial_motions(np.asarray(r)).T                       # (n d, k)
    nd, k = T.shape
    V = np.zeros((lay.size, 2 * k))
    V[:nd, :k] = T
    V[nd:2 * nd, k:] = T
    return V


def predict_convergence(scenario_or_problem, state=None, *, t: float = 0.0, exact: bool | None = None) -> ConvergencePrediction:
    """Eigenvalues, slowest decay rate, predicted settling time and slowest mode at the target.

    Parameters
    ----------
    scenario_or_problem : Scenario, Problem, ClosedLoop or Linearization
        What to predict for (a Linearization is used as it is).
    state, t, exact :
        As for :func:`linearization`.

    >>> import formatrix as fx
    >>> p = fx.predict_convergence(fx.load_scenario("paper-position"), exact=False)
    >>> round(p.decay_rate, 3), p.neutral
    (0.95, 0)
    """
    lin = (scenario_or_problem if isinstance(scenario_or_problem, Linearization)
           else linearization(scenario_or_problem, state, t=t, exact=exact))
    A = lin.A
    V = _trivial_basis(lin)
    if V.shape[1]:
        # complete V to an orthonormal basis; the rigid motions are invariant, so in that basis A
        # is block upper triangular and the decaying part is the lower-right block
        Q, _ = np.linalg.qr(np.hstack([V, np.eye(A.shape[0])]))
        Q[:, :V.shape[1]] = V
        Qp = Q[:, V.shape[1]:]
        Ap = Qp.T @ A @ Qp
        lam, W = np.linalg.eig(Ap)
        vecs = Qp @ W
    else:
        lam, vecs = np.linalg.eig(A)
    order = np.lexsort((np.abs(lam.imag), -lam.real))
    lam, vecs = lam[order], vecs[:, order]
    slow = complex(lam[0])
    rate = float(-slow.real)
    settling = math.log(1.0 / SETTLING_FRACTION) / rate if rate > 0 else math.inf
    lay = lin.closed_loop.layout
    u = vecs[:lay.n * lay.d, 0]
    # the real shape of the mode: turn its phase so the real part is as large as possible
    ph = 0.5 * np.angle(np.sum(u * u)) if np.any(u) else 0.0
    mode = np.real(u * np.exp(-1j * ph)).reshape(lay.n, lay.d)
    big = np.max(np.linalg.norm(mode, axis=1))
    mode = mode / big if big > 0 else mode
    zeta = -slow.real / abs(slow) if slow != 0 else 0.0
    return ConvergencePrediction(eigenvalues=lam, neutral=V.shape[1], decay_rate=rate, settling_time=settling,
                                 slowest_eigenvalue=slow, mode=mode, damping_ratio=float(zeta), linearization=lin)


# ---------------------------------------------------------------------------- measured on a run
def convergence_error(result) -> tuple[np.ndarray, np.ndarray]:
    """The run's distance to its target over time, (n_t,) [m]: the position error (position
    control), the distance to the shape placed at a* (leader control), the largest edge-length
    error (formation law alone); with its times."""
    from .analysis import leader_formation_target

    if result.controller == "position":
        e = result.position_error_norm
    elif result.controller == "leader" and leader_formation_target(result) is not None:
        e = np.linalg.norm(result.positions - leader_formation_target(result), axis=(1, 2))
    else:
        e = np.max(np.abs(result.distance_errors), axis=1)
    return result.t, np.asarray(e, dtype=float)


def measured_convergence(result, *, floor: float = 1e-7) -> dict:
    """The decay rate [1/s] and the 2 % settling time [s] measured on a run.

    The rate is the slope of the log of the error's upper envelope (``max`` over the rest of the
    run, which removes oscillation) where that envelope lies between 1 % of its start and
    ``floor`` [m] (below it solver tolerances dominate); None when the run gives under ten such
    samples. The settling time is the first time after which the error stays below 2 % of its
    initial value (None if it never does).
    """
    t, e = convergence_error(result)
    out = {"measured_decay_rate": None, "measured_settling_time_s": None}
    if t.size < 3 or not np.all(np.isfinite(e)) or e[0] <= 0:
        return out
    env = np.maximum.accumulate(e[::-1])[::-1]
    below = np.flatnonzero(env <= SETTLING_FRACTION * e[0])
    if below.size:
        out["measured_settling_time_s"] = float(t[below[0]])
    sel = (env <= 0.01 * env[0]) & (env >= floor)
    if np.count_nonzero(sel) >= 10:
        slope = np.polyfit(t[sel], np.log(env[sel]), 1)[0]
        out["measured_decay_rate"] = float(-slope)
    return out


def convergence_summary(prediction: ConvergencePrediction | None, result) -> dict:
    """Predicted and measured convergence side by side (the ``convergence`` entry of a summary)."""
    out = dict(prediction.as_dict()) if prediction is not None else {}
    out.update(measured_convergence(result))
    return out


"""The law as a robot runs it: sampled, delayed, noisy, saturated, with lost messages.

A :class:`Deployment` (scenario section ``[deployment]``) turns the continuous closed loop into a
sampled-data one. At every sample instant ``t_k = k / rate`` the controller measures the true
state plus Gaussian noise, evaluates the law (:meth:`ClosedLoop.commands`, the one definition),
clips each actuator command to ``+-saturation`` and sends it; the command reaches the robot
``delay`` seconds later, unless that robot's message is lost (probability ``loss``, independently
per robot and sample), in which case the robot holds its last command. Between these instants the
commands are held (zero-order hold) and the plant alone (:meth:`ClosedLoop.plant_rhs`) is
integrated by the same solvers as a continuous run. Every random draw comes from one
``numpy.random.Generator`` seeded by ``seed``, in a fixed order, so a run is reproducible.

Under the dynamic formation law the controller's state zt is the sampled controller's own, as in
:class:`~formatrix.control.Controller`: started on the Casimir leaf of the first (noisy)
measurement and integrated by the trapezoid rule from sample to sample; the run's zt block holds it
between samples.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass

import numpy as np

from .. import _validate
from ..exceptions import FormatrixValueError
from .result import Result

__all__ = ["Deployment", "simulate_sampled"]


@dataclass(frozen=True, kw_only=True)
class Deployment:
    """How the controller runs on the robots.

    Parameters
    ----------
    rate : float [Hz], > 0
        Sample rate of the controller.
    delay : float [s], >= 0
        From measurement to the command's arrival at the robot.
    noise_position : float [m], >= 0
        Standard deviation of the measured positions' error, per coordinate.
    noise_velocity : float [m/s], >= 0
        The same for velocities.
    noise_angle_deg : float [deg], >= 0
        The same for headings (omni bases; angular rates get ``noise_angle_deg`` per second).
    loss : float in [0, 1)
        Probability that a robot's command update is lost (it keeps its last command).
    saturation : float or None
        Limit on every actuator command, in the model's units (N for point masses, N m for wheel
        torques); None (default): the robot model's own limit (``OmniRobot.max_wheel_torque``, or a
        differential drive's), no limit when the model has none (point masses).
    seed : int
        Seed of every random draw.
    """

    rate: float
    delay: float = 0.0
    noise_position: float = 0.0
    noise_velocity: float = 0.0
    noise_angle_deg: float = 0.0
    loss: float = 0.0
    saturation: float | None = None
    seed: int = 0

    def __post_init__(self):
        _validate.scalar(self.rate, "rate", positive=True, unit="Hz")
        for name, unit in (("delay", "s"), ("noise_position", "m"), ("noise_velocity", "m/s"),
                           ("noise_angle_deg", "deg")):
            _validate.scalar(getattr(self, name), name, nonnegative=True, unit=unit)
        if isinstance(self.loss, bool) or not isinstance(self.loss, (int, float)) or not 0.0 <= self.loss < 1.0:
            raise FormatrixValueError(f"`loss` must be a probability in [0, 1), got {self.loss!r}")
        if self.saturation is not None:
            _validate.scalar(self.saturation, "saturation", positive=True)
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise FormatrixValueError(f"`seed` must be an integer >= 0, got {self.seed!r}")

    @property
    def period(self) -> float:
        """The sample period [s]."""
        return 1.0 / self.rate


def _measure(lay, y, dep, rng):
    """The measured state: the true one plus noise (positions, velocities, headings, rates)."""
    out = np.array(y, dtype=float)
    n, d = lay.n, lay.d
    k = n * d
    if dep.noise_position:
        out[:k] += dep.noise_position * rng.standard_normal(k)
    if dep.noise_velocity:
        out[k:2 * k] += dep.noise_velocity * rng.standard_normal(k)
    if lay.rigid and dep.noise_angle_deg:
        s = math.radians(dep.noise_angle_deg)
        out[2 * k:2 * k + n] += s * rng.standard_normal(n)
        out[2 * k + n:2 * k + 2 * n] += s * rng.standard_normal(n)
    return out


def simulate_sampled(problem, progress=None, choice=None) -> Result:
    """The numpy engine over a run with a :class:`Deployment` (see the module docstring)."""
    import dataclasses

    from .solvers import _begin, _integrate, _stats

    dep = problem.deployment
    cl = problem.closed_loop
    lay = cl.layout
    from ..control.controller import Controller

    if lay.attitude and dep.noise_angle_deg:
        raise FormatrixValueError("`noise_angle_deg` is the noise of planar headings; quadrotor attitudes take none "
                                  "(set it to 0)")
    y, t_end, grid, prog, counters, wall0 = _begin(problem, progress)
    counters.update(choice or {})
    # the dynamic law's zt is the controller's state: the controller alone keeps it (one definition)
    stateful = Controller(cl, engine="numpy") if cl.formation.dynamic else None
    rng = np.random.default_rng(dep.seed)
    h = dep.period
    n_samples = int(math.floor(t_end / h + 1e-9)) + 1
    sample_times = np.arange(n_samples) * h
    shape = tuple(np.shape(cl.commands(0.0, y)))
    held = np.zeros(shape)                 # nothing has arrived before the first command
    pending = []                           # (arrival time, command, delivered mask)
    events = sorted(set(sample_times.tolist()) | {float(t_end)})
    if dep.delay:
        events = sorted(set(events) | {float(t + dep.delay) for t in sample_times if t + dep.delay < t_end})
    ts, ys, applied = [0.0], [y.copy()], []
    status, message, solver = "success", "the run reached t_end", None
    sat = dep.saturation if dep.saturation is not None else model_limit(cl.plant)
    lim = None if sat is None else (np.asarray(sat, dtype=float)[:, None] if np.ndim(sat) else float(sat))
    k_sample = 0
    t0 = 0.0
    for t_ev in events:
        if t_ev > t0:
            inside = grid[(grid > t0) & (grid <= t_ev)]
            cmd = held.copy()
            seg = dataclasses.replace(problem, deployment=None)
            new_t, new_y, status, message, solver = _integrate(
                seg, y, t0, t_ev, inside, prog, counters, vector_field=lambda t, yy, c=cmd: cl.plant_rhs(t, yy, c))
            ts += new_t
            ys += new_y
            applied += [cmd] * len(new_t)
            if status != "success":
                break
            y = np.array(new_y[-1]) if new_t and new_t[-1] == t_ev else _end_state(solver, y)
            t0 = t_ev
        # a sample: measure, compute, clip, send
        if k_sample < n_samples and abs(t_ev - sample_times[k_sample]) < 1e-12:
            meas = _measure(lay, y, dep, rng)
            if stateful is None:
                u = np.asarray(cl.commands(t_ev, meas), dtype=float)
            else:
                r, v, phi, w, _ = lay.unpack(meas)
                u = stateful.step(t_ev, positions=r, velocities=v, angles=phi, angular_velocities=w)
                y = np.array(y, dtype=float)
                lay.unpack(y)[4][:] = stateful.state["zt"]      # held until the next sample
            if lim is not None:
                u = np.clip(u, -lim, lim)
            delivered = rng.random(shape[0]) >= dep.loss if dep.loss else np.ones(shape[0], dtype=bool)
            pending.append((t_ev + dep.delay, u, delivered))
            k_sample += 1
        # arrivals: a robot whose message got through takes the new command
        still = []
        for arrival, u, delivered in pending:
            if arrival <= t_ev + 1e-12:
                held = np.where(delivered[:, None], u, held)
            else:
                still.append((arrival, u, delivered))
        pending = still
        if t_ev >= t_end:
            break
    prog(ts[-1], final=True)
    stats = _stats(problem, counters, solver, _time.perf_counter() - wall0)
    stats["deployment"] = dataclasses.asdict(dep)
    if dep.saturation is None and sat is not None:      # the model's limit, as the figure and summary show it
        stats["deployment"]["saturation"] = float(np.max(sat))
        stats["deployment"]["saturation_from"] = "the robot model's limit"
    cmds = np.array([applied[0] if applied else held] + applied)
    return Result.from_run(problem, np.array(ts), np.array(ys), status, message, stats, sampled_commands=cmds)


def model_limit(plant):
    """The robot model's actuator limit [model units], (n,) per robot, or None: the wheel-torque limit
    ``max_wheel_torque`` of models that carry one (omni bases, differential drives); point masses
    have none."""
    return getattr(plant, "max_wheel_torque", None)


def _end_state(solver, y):
    return np.array(solver.y) if solver is not None else y

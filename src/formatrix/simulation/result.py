"""The outcome of a run: :class:`Result`, named time-first views over an ``xarray.Dataset``
(NetCDF on disk), built the same way by every engine from the sampled states."""

from __future__ import annotations

import json
import os
from typing import TYPE_CHECKING

import numpy as np

from ..closedloop import ClosedLoop
from ..exceptions import FormatrixError, FormatrixValueError
from .events import _VECTOR_PAIRS, _near_miss_events, _pair_minima, _pair_table, agent_labels
from .problem import Problem

if TYPE_CHECKING:              # imported where first used: its import costs every process 0.2-0.5 s
    import xarray as xr

__all__ = ["Result"]

def _series(cl: ClosedLoop, t, Y):
    """Per-sample diagnostics stacked time-first.

    Evaluated for many samples at once (:meth:`ClosedLoop.diagnostics_batch`, in chunks that
    bound the memory); a chunk holding a degenerate state falls back to one sample at a time,
    and the samples that fail are NaN.
    """
    t = np.asarray(t, dtype=float)
    Y = np.asarray(Y, dtype=float)
    nt = t.shape[0]
    width = max(cl.graph.m, cl.graph.n * cl.plant.d, 1)
    chunk = max(1, min(nt, 1_000_000 // width))
    pieces = []
    with np.errstate(all="ignore"):
        for i0 in range(0, nt, chunk):
            sl = slice(i0, min(nt, i0 + chunk))
            try:
                pieces.append((sl, cl.diagnostics_batch(t[sl], Y[sl])))
                continue
            except (FormatrixError, FloatingPointError):
                pass
            rows = []
            for i in range(sl.start, sl.stop):
                try:
                    rows.append(cl.diagnostics(float(t[i]), Y[i]))
                except (FormatrixError, FloatingPointError):
                    rows.append(None)
            tpl = next((r for r in rows if r is not None), None)
            if tpl is not None:
                pieces.append((sl, {k: np.array([np.full(np.shape(v), np.nan) if r is None else r[k] for r in rows])
                                    for k, v in tpl.items()}))
    if not pieces:
        return {}
    template = pieces[0][1]
    out = {k: np.full((nt,) + np.shape(v)[1:], np.nan) for k, v in template.items()}
    for sl, d in pieces:
        for k in out:
            out[k][sl] = d[k]
    return out



_EDGE_SERIES = ("distances", "distance_errors", "spring_forces", "ecb_forces")


def _segment_series(segments, t, Y, m_union):
    """:func:`_series` of a run whose graph changed: each stretch by its own closed loop, the
    per-edge series placed on the union of edges (NaN where an edge is absent)."""
    parts = [(sl, idx, _series(cl, t[sl], Y[sl])) for sl, cl, idx in segments]
    keys = [k for k in parts[0][2]]
    out = {}
    for k in keys:
        shape = np.shape(parts[0][2][k])[1:]
        out[k] = np.full((t.shape[0], m_union) if k in _EDGE_SERIES else (t.shape[0],) + shape, np.nan)
        for sl, idx, ser in parts:
            if k not in ser:
                continue
            if k in _EDGE_SERIES:
                out[k][sl][:, idx] = ser[k]
            else:
                out[k][sl] = ser[k]
    return out


def _union_z_star(segments, m_union):
    z = [None] * m_union
    for _, cl, idx in segments:
        for k, zk in zip(idx, cl.formation.z_star):
            z[int(k)] = float(zk)
    return z


def _diagnostic_variables(cl: ClosedLoop, ser: dict, coords: dict, dv: dict) -> None:
    """The per-sample diagnostics ``ser`` (:func:`_series`) as data variables of ``dv``, with their
    coordinates in ``coords``."""
    units = {"kinetic_energy": "J", "spring_energy": "J", "total_energy": "J", "lyapunov": "J",
             "rotational_energy": "J", "power_dissipated": "W", "power_supplied": "W",
             "power_balance_residual": "W", "rho_margin": "N"}
    for key in ("kinetic_energy", "spring_energy", "total_energy", "lyapunov", "rotational_energy",
                "power_dissipated", "power_supplied", "power_balance_residual", "rho_margin"):
        if key in ser:
            dv[key] = (("time",), ser[key], {"units": units[key]})
    for key, u in (("distances", "m"), ("distance_errors", "m"), ("spring_forces", "N"), ("ecb_forces", "N")):
        if key in ser:
            dv[key] = (("time", "edge"), ser[key], {"units": u})
    if "nu" in ser:
        dv["nu"] = (("time", "agent", "axis"), ser["nu"], {"units": "N"})
    if "wheel_torques" in ser:
        coords["wheel"] = ("wheel", [1, 2, 3])
        dv["wheel_torques"] = (("time", "agent", "wheel"), ser["wheel_torques"], {"units": "N m"})
        dv["angle_error"] = (("time", "agent"), ser["angle_error"], {"units": "rad"})
    if "hand_positions" in ser:
        coords["side"] = ("side", ["left", "right"])
        dv["hand_positions"] = (("time", "agent", "axis"), ser["hand_positions"], {"units": "m"})
        dv["hand_velocities"] = (("time", "agent", "axis"), ser["hand_velocities"], {"units": "m/s"})
        dv["wheel_speeds"] = (("time", "agent", "side"), ser["wheel_speeds"], {"units": "rad/s"})
        kind = cl.plant.commands_kind
        dv[kind if kind == "wheel_torques" else "wheel_accelerations"] = (
            ("time", "agent", "side"), ser["wheel_commands"], {"units": "N m" if kind == "wheel_torques" else "rad/s^2"})
    if "thrust_torques" in ser:
        coords["command"] = ("command", ["f", "M1", "M2", "M3"])
        coords["rotor"] = ("rotor", [1, 2, 3, 4])
        dv["thrust_torques"] = (("time", "agent", "command"), ser["thrust_torques"], {"units": "N, N m, N m, N m"})
        dv["rotor_thrusts"] = (("time", "agent", "rotor"), ser["rotor_thrusts"], {"units": "N"})
        dv["thrust"] = (("time", "agent"), ser["thrust"], {"units": "N"})
        dv["attitude_error"] = (("time", "agent"), ser["attitude_error"], {"units": "rad"})
    if "leader_error" in ser:
        spatial = ser["leader_error"].shape[-1] == 6
        coords["leader_component"] = ("leader_component", LEADER_COMPONENTS[spatial])
        dv["leader_error"] = (("time", "leader_component"), ser["leader_error"], {"units": LEADER_UNITS[spatial]})
    if "position_error" in ser:
        dv["position_error"] = (("time", "agent", "axis"), ser["position_error"], {"units": "m"})
        dv["omega"] = (("time", "agent", "axis"), ser["omega"], {"units": "N"})
        dv["target_positions"] = (("time", "agent", "axis"), ser["target_positions"], {"units": "m"})


def _view(name: str, doc: str) -> property:
    """A read-only view of the data variable ``name`` (an AttributeError naming it when the run has none)."""
    return property(lambda self: self._get(name), doc=doc)


class Result:
    """The outcome of a run, with named, time-first views over an ``xarray.Dataset``.

    Views: ``t`` (n_t,), ``positions``/``velocities`` (n_t, n, d), ``angles``
    (n_t, n), ``distances``/``distance_errors`` (n_t, m), ``min_pair_distance`` (float,
    over all pairs) and ``min_pair_distance_time``, ``leader_error`` (n_t, 3; 6 in space) or
    ``position_error`` (n_t, n, d) and ``position_error_norm``, ``omega`` and
    ``omega_norm``, ``wheel_torques`` (n_t, n, 3), ``kinetic_energy``, ``spring_energy``,
    ``total_energy`` (W), ``lyapunov``, ``power_balance_residual``, ``events``,
    ``status``/``message``, ``solver_stats`` and ``config``.

    Parameters
    ----------
    dataset : xarray.Dataset
        The samples and attributes of a run (as :meth:`from_run` builds them and :meth:`load` reads them).
    """

    def __init__(self, dataset: xr.Dataset):
        self.dataset = dataset
        self._attrs_pending = None

    # ------------------------------------------------------------------ building
    @classmethod
    def from_run(cls, problem: Problem, t, Y, status, message, stats, *, segments=None, graph=None,
                 topology_changes=(), sampled_commands=None) -> "Result":
        """The result of a run: the samples t (n_t,) [s] and Y (n_t, size) of ``problem``, with every
        diagnostic evaluated on them, the typed metadata of the model and the stop ``status`` and
        ``message``, and the solver statistics ``stats``.

        A run whose graph changed passes ``segments``: ``(slice, closed_loop, edge_index)`` per
        stretch of samples, ``edge_index`` mapping the stretch's edges into ``graph``, the union of
        every edge the run had; per-edge series are NaN while an edge is absent. ``topology_changes``
        (dicts) are kept in ``attrs["topology_changes"]`` and among the events. A sampled run
        passes the commands its robots held at each sample, ``sampled_commands`` (n_t, n, k).

        The diagnostics are evaluated at the first use of :attr:`dataset` (on copies of the samples
        taken here, with the same values): the states, the pair distances, the events, the status
        and the other attributes are known when this returns. (For paper-leader's 4,001 samples the
        diagnostics and the ``xarray.Dataset`` cost about 25 ms, half of a compiled JAX run.)

        Parameters
        ----------
        problem : Problem
            The run's problem.
        t : (n_t,) array [s]
            Sample times.
        Y : (n_t, size) array
            Flat states at the samples.
        status, message : str
            How and why the run ended.
        stats : dict
            Solver statistics.
        segments : list of (slice, ClosedLoop, edge_index), optional
            Stretches of samples with their own graph (see above).
        graph : Graph, optional
            The union of every edge the run had (default the problem's graph).
        topology_changes : sequence of dict
            The topology changes of the run.
        sampled_commands : (n_t, n, k) array, optional
            The commands held at each sample (sampled-data runs).
        """
        cl = problem.closed_loop
        g = cl.graph if graph is None else graph
        lay = cl.layout
        n, d = g.n, cl.plant.d
        axes = ["x", "y", "z"][:d] if d <= 3 else [f"x{i}" for i in range(d)]
        t = np.array(t, dtype=float)
        # copies: the diagnostics are evaluated on these samples later, at the first use of the dataset
        Y = np.array(Y, dtype=float).reshape(len(t), lay.size)
        R_, V_, phi_, w_, zt_ = lay.unpack(Y)
        R, V = np.array(R_), np.array(cl.plant.position_rates(phi_, V_))
        coords = {"time": ("time", t, {"units": "s"}), "agent": ("agent", np.arange(n)),
                  "axis": ("axis", axes), "edge": ("edge", np.arange(g.m)),
                  "agent_name": ("agent", agent_labels(g)),
                  "edge_tail": ("edge", g.edges[:, 0]), "edge_head": ("edge", g.edges[:, 1])}
        dv = {"positions": (("time", "agent", "axis"), R, {"units": "m"}),
              "velocities": (("time", "agent", "axis"), V, {"units": "m/s"})}
        if lay.attitude:
            coords["quaternion"] = ("quaternion", ["w", "x", "y", "z"])
            coords["body_axis"] = ("body_axis", ["b1", "b2", "b3"])
            dv["attitude"] = (("time", "agent", "quaternion"), np.array(phi_), {"units": "1"})
            dv["body_rates"] = (("time", "agent", "body_axis"), np.array(w_), {"units": "rad/s"})
        elif lay.rigid:
            dv["angles"] = (("time", "agent"), np.array(phi_), {"units": "rad"})
            dv["angular_velocities"] = (("time", "agent"), np.array(w_), {"units": "rad/s"})
        if lay.nonholonomic:
            dv["speeds"] = (("time", "agent"), np.array(V_), {"units": "m/s"})
        if lay.m_dynamic:
            dv["controller_zt"] = (("time", "edge"), np.array(zt_), {"units": "m"})
        tail_coords, tail = {}, {}
        if sampled_commands is not None:
            k = np.shape(sampled_commands)[-1]
            tail_coords["actuator"] = ("actuator", np.arange(1, k + 1))
            tail["sampled_commands"] = (("time", "agent", "actuator"), np.array(sampled_commands, dtype=float),
                                        {"units": {"forces": "N", "wheel_torques": "N m",
                                                   "thrust_torques": "N, N m, N m, N m"}.get(cl.plant.commands_kind, "rad/s^2")})
        meta = _typed_metadata(cl, t, float(problem.t_end), tail_coords, tail)
        # the bodies contacts and near misses are measured between (figures draw them this size)
        tail["body_radius"] = (("agent",), np.asarray(problem.body_radius, dtype=float), {"units": "m"})
        # all-pairs minimum distance per sample
        table = _pair_table(R) if R.shape[0] and n <= _VECTOR_PAIRS else None     # shared by both below
        mp = _pair_minima(R, table)
        tail["pair_distance_min"] = (("time",), mp[:, 0], {"units": "m"})
        tail["pair_distance_min_agents"] = (("time", "pair"), mp[:, 1:].astype(np.int64))
        events = []
        if problem.near_distance is not None:
            events = _near_miss_events(g, t, R, problem.near_distance, problem.body_radius, table=table)
        for ch in topology_changes:
            events.append({"kind": "topology", **ch})
        events.sort(key=lambda e: e.get("time", 0.0))
        if status == "collision":
            a, b = (int(x) for x in mp[-1, 1:])
            events.append({"kind": "collision", "time": float(t[-1]), "agents": [agent_labels(g)[a], agent_labels(g)[b]],
                           "distance": float(mp[-1, 0])})
        attrs = {
            "name": problem.name, "status": status, "message": message, "controller": cl.kind,
            "plant": cl.plant.params()["model"], "dynamic_formation_law": int(bool(lay.m_dynamic)),
            "t_end_requested": float(problem.t_end), "collision_distance": float(problem.collision_distance),
            "events": json.dumps(events), "solver_stats": json.dumps(stats),
            "config": json.dumps(problem.config, default=_json_default),
            "snapshot_times": json.dumps([float(s) for s in problem.snapshot_times]),
            "z_star": json.dumps(cl.formation.z_star.tolist() if segments is None else _union_z_star(segments, g.m)),
            "topology_changes": json.dumps(list(topology_changes)),
            "formatrix_version": __import__("formatrix").__version__,
            **meta,
        }
        segments = None if segments is None else list(segments)

        def build() -> xr.Dataset:
            """The dataset with every diagnostic (:func:`_series`) evaluated on the samples."""
            co, var = dict(coords), dict(dv)
            ser = _series(cl, t, Y) if segments is None else _segment_series(segments, t, Y, g.m)
            _diagnostic_variables(cl, ser, co, var)
            co.update(tail_coords)
            var.update(tail)
            import xarray as xr     # at first use: a process that never builds a dataset (the CLI's
            #                         checks, a worker of a study) does not import xarray and pandas (0.5 s)

            return xr.Dataset(var, coords=co, attrs=attrs)

        res = cls.__new__(cls)
        res._dataset, res._build, res._attrs_pending = None, build, attrs
        res._eager = {"time": t, **{k: v[1] for k, v in dv.items()}, **{k: v[1] for k, v in tail.items()}}
        res._eager_coords = {k: v[1] for k, v in coords.items()}
        return res

    @property
    def dataset(self) -> xr.Dataset:
        """The samples, diagnostics and attributes of the run (``xarray.Dataset``).

        A result of :meth:`from_run` builds it at its first use: the engines return once the states,
        the pair distances, the events and the attributes are known, and the per-sample diagnostics
        (energies, powers, edge lengths and forces, commands, errors: :meth:`ClosedLoop.diagnostics_batch`)
        are evaluated then, on the same samples, with the same values. The views of the states,
        ``status``, ``message``, ``events``, ``solver_stats`` and the other attributes do not need it.
        """
        if self._dataset is None:
            self._dataset = self._build()
            self._build = self._eager = self._eager_coords = None
        return self._dataset

    @dataset.setter
    def dataset(self, value: xr.Dataset) -> None:
        self._dataset, self._build, self._eager, self._eager_coords = value, None, None, None

    @property
    def _attrs(self) -> dict:
        return self._attrs_pending if self._dataset is None else self._dataset.attrs

    def __getstate__(self):
        return {"dataset": self.dataset}          # a pending result is built before it is pickled or copied

    def __setstate__(self, state):
        self.dataset = state["dataset"]

    # ------------------------------------------------------------------ views
    def _get(self, name):
        if self._dataset is None and name in self._eager:
            return self._eager[name]
        if name not in self.dataset:
            raise AttributeError(f"this result has no `{name}` (controller: {self.dataset.attrs['controller']}, "
                                 f"plant: {self.dataset.attrs['plant']})")
        return self.dataset[name].values

    def _coord(self, name):
        if self._dataset is None:
            return self._eager_coords[name]
        return self.dataset[name].values

    t = property(lambda self: self._get("time"), doc="Sample times (n_t,) [s].")
    positions = _view("positions", "Positions (n_t, n, d) [m].")
    velocities = _view("velocities", "Velocities (n_t, n, d) [m/s].")
    angles = _view("angles", "Headings (n_t, n) [rad] (rigid bodies only).")
    speeds = _view("speeds", "Forward speeds (n_t, n) [m/s] (differential drives only).")
    hand_positions = _view("hand_positions", "The controlled hand points (n_t, n, 2) [m] (differential drives only).")
    hand_velocities = _view("hand_velocities", "The hand points' velocities (n_t, n, 2) [m/s] (differential drives only).")
    wheel_speeds = _view("wheel_speeds", "Wheel speeds (left, right) (n_t, n, 2) [rad/s] (differential drives only).")
    angular_velocities = _view("angular_velocities", "Turn rates (n_t, n) [rad/s] (rigid bodies only).")
    distances = _view("distances", "Edge lengths z (n_t, m) [m].")
    distance_errors = _view("distance_errors", "Edge length errors zt = z - z* (n_t, m) [m].")
    leader_error = _view("leader_error", "Leader error at = a* - a (n_t, 3) [m, m, rad], in space (n_t, 6) [m, m, m, rad, rad, rad] (leader control only).")
    position_error = _view("position_error", "Position error rt = r* - r (n_t, n, 2) [m] (position control only).")
    omega = _view("omega", "Sliding term omega (n_t, n, 2) [N] (position control only).")
    wheel_torques = _view("wheel_torques", "Wheel torques (n_t, n, 3) [N m] (omni robots only).")
    attitude = _view("attitude", "Attitude quaternions (w, x, y, z) (n_t, n, 4) (quadrotors only).")
    body_rates = _view("body_rates", "Body rates Omega (n_t, n, 3) [rad/s] (quadrotors only).")
    thrust_torques = _view("thrust_torques", "Commands: collective thrust [N] and body moments [N m] (n_t, n, 4) "
                                             "(quadrotors only, before the rotor limits).")
    rotor_thrusts = _view("rotor_thrusts", "Rotor thrusts the plant applies (clipped) (n_t, n, 4) [N] (quadrotors only).")
    thrust = _view("thrust", "Collective thrust the plant applies (n_t, n) [N] (quadrotors only).")
    attitude_error = _view("attitude_error", "Angle of R_d^T R (n_t, n) [rad] (quadrotors only).")
    kinetic_energy = _view("kinetic_energy", "Kinetic energy (n_t,) [J].")
    spring_energy = _view("spring_energy", "Spring energy H_s(zt) (n_t,) [J].")
    total_energy = _view("total_energy", "Total energy W = kinetic + spring (n_t,) [J].")
    lyapunov = _view("lyapunov", "The controller's Lyapunov function (n_t,) [J].")
    power_balance_residual = _view("power_balance_residual",
                                   "dW/dt - (supplied - dissipated power) (n_t,) [W]: zero up to rounding.")
    rho_margin = _view("rho_margin", "rho - |F^T f| (n_t,) [N]: the sliding term's margin (position control only).")
    pair_distance_min = _view("pair_distance_min", "Smallest distance between any two agents at each sample (n_t,) [m].")

    @property
    def position_error_norm(self) -> np.ndarray:
        """``|rt|`` over the whole team, (n_t,) [m]."""
        e = self.position_error
        return np.sqrt(np.sum(e.reshape(e.shape[0], -1) ** 2, axis=1))

    @property
    def omega_norm(self) -> np.ndarray:
        """``|omega|``, (n_t,) [N]."""
        w = self.omega
        return np.sqrt(np.sum(w.reshape(w.shape[0], -1) ** 2, axis=1))

    @property
    def min_pair_distance(self) -> float:
        """Smallest distance between any two agents over the run [m]."""
        return float(np.min(self.pair_distance_min))

    @property
    def min_pair_distance_time(self) -> float:
        """When :attr:`min_pair_distance` happened [s]."""
        return float(self.t[int(np.argmin(self.pair_distance_min))])

    @property
    def min_pair_agents(self) -> tuple[int, int]:
        """The two agents ``(i, j)`` at :attr:`min_pair_distance`."""
        k = int(np.argmin(self.pair_distance_min))
        return tuple(int(v) for v in self._get("pair_distance_min_agents")[k])

    @property
    def status(self) -> str:
        """How the run ended: success, collision, solver_failure, non_finite, degenerate or interrupted."""
        return self._attrs["status"]

    @property
    def success(self) -> bool:
        """True when the run reached t_end."""
        return self.status == "success"

    @property
    def message(self) -> str:
        """The stop message (one line, for people)."""
        return self._attrs["message"]

    @property
    def events(self) -> list:
        """Recorded events (near misses, contacts), list of dict."""
        return json.loads(self._attrs["events"])

    @property
    def solver_stats(self) -> dict:
        """Integrator statistics: method, tolerances, nfev, nsteps, wall time."""
        return json.loads(self._attrs["solver_stats"])

    @property
    def method_choice(self) -> str:
        """Which integrator ran and why: for ``method = "auto"`` the stiffness estimate's verdict,
        e.g. ``"auto: stiffness ratio 1.3e+03 > 200 -> Radau"``; else ``"<method> (named)"``."""
        stats = self.solver_stats
        return stats.get("method_choice") or f"{stats.get('method', '?')} (named)"

    @property
    def config(self) -> dict:
        """The configuration that produced the run (dict; empty for a problem built in Python)."""
        return json.loads(self._attrs["config"])

    @property
    def controller(self) -> str:
        """The controller kind: ``"leader"``, ``"position"`` or ``"formation"``."""
        return self._attrs["controller"]

    @property
    def topology_changes(self) -> list:
        """The graph changes of the run: dicts with ``time`` [s], ``change``, ``rigid``,
        ``minimally_rigid``, ``needed``, ``ok`` and ``repair`` (agent-name pairs, or None)."""
        return json.loads(self._attrs.get("topology_changes", "[]"))

    @property
    def z_star(self) -> np.ndarray:
        """The rest lengths z* (m,) [m]."""
        return np.array(json.loads(self._attrs["z_star"]))

    @property
    def edges(self) -> np.ndarray:
        """The oriented edges (m, 2), 0-based."""
        return np.column_stack([self._coord("edge_tail"), self._coord("edge_head")])

    @property
    def agent_names(self) -> list[str]:
        """The agent names, one per agent: the scenario's names, else ``"1"`` .. ``"n"``."""
        return [str(s) for s in self._coord("agent_name")]

    def at(self, time: float) -> int:
        """Index of the sample nearest to ``time`` [s].

        Parameters
        ----------
        time : float [s]
            The time wanted.
        """
        return int(np.argmin(np.abs(self.t - time)))

    def __repr__(self) -> str:
        return (f"Result({self._attrs['name']!r}, status={self.status!r}, t=[0, {self.t[-1]:.4g}] s, "
                f"{self.t.size} samples)")

    # ------------------------------------------------------------------ I/O
    def save(self, path) -> str:
        """Write NetCDF (h5netcdf engine) atomically: a temporary file, then rename.

        Parameters
        ----------
        path : str or path
            The NetCDF file.
        """
        from .._io import atomic_path

        with atomic_path(path, suffix=".nc") as tmp:
            self.dataset.to_netcdf(tmp, engine="h5netcdf")
        return os.fspath(path)

    @classmethod
    def load(cls, path) -> "Result":
        """Read a result written by :meth:`save` (bit for bit).

        Parameters
        ----------
        path : str or path
            The NetCDF file.
        """
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FormatrixValueError(f"no result file at {path!r}")
        import xarray as xr

        try:
            ds = xr.load_dataset(path, engine="h5netcdf")
        except Exception as exc:  # noqa: BLE001 - any reader failure means "not a result file"
            raise FormatrixValueError(f"{path!r} is not a formatrix result (NetCDF): {exc}") from None
        if "status" not in ds.attrs or "positions" not in ds:
            raise FormatrixValueError(f"{path!r} is a NetCDF file but not a formatrix result")
        return cls(ds)


#: The leader coordinates a (plane, space) and their units.
LEADER_COMPONENTS = {False: ["x", "y", "alpha"], True: ["x", "y", "z", "azimuth", "elevation", "twist"]}
LEADER_UNITS = {False: "m, m, rad", True: "m, m, m, rad, rad, rad"}

#: Samples of the reference path kept with a result (for its figures), over [0, t_end].
PATH_SAMPLES = 801


def _typed_metadata(cl: ClosedLoop, t, t_end: float, coords: dict, dv: dict) -> dict:
    """What analysis, figures and the report need to know of the model, from the model itself
    (never from a configuration): adds data variables to ``dv`` and returns the attributes.

    * ``leader``, ``neighbour`` (attributes, 0-based) and ``leader_reference`` a*(t) (time, 3)
      for leader control; ``shape`` (agent, axis) [m]: the leader control's target shape, or the
      VRS of position control;
    * ``reference_path`` (path_sample, axis) [m]: the leader's a*(t) or the VRS frame origin
      r_S(t) on ``PATH_SAMPLES`` times over [0, t_end] (coordinate ``path_time``);
    * ``arm`` (agent,) [m]: the omni base's arm L (where the figures draw the wheels).

    (``body_radius`` (agent,) [m], the problem's body radii, is added by :meth:`Result.from_run`.)
    """
    from ..controllers import LeaderControl, PositionControl

    attrs = {"plant_d": int(cl.plant.d)}
    ext = cl.external
    ts = np.linspace(0.0, t_end, PATH_SAMPLES)
    plane = ["x", "y", "z"][:cl.plant.d]
    if isinstance(ext, LeaderControl):
        attrs["leader"], attrs["neighbour"] = int(ext.leader), int(ext.neighbour)
        if ext.third is not None:
            attrs["third"] = int(ext.third)
        dv["leader_reference"] = (("time", "leader_component"), np.asarray(ext.reference.evaluate(t)[0]),
                                  {"units": LEADER_UNITS[ext.third is not None]})
        path = np.asarray(ext.reference.evaluate(ts)[0])[:, :cl.plant.d]
        if ext.target is not None:
            dv["shape"] = (("agent", "axis"), np.asarray(ext.target, dtype=float), {"units": "m"})
    elif isinstance(ext, PositionControl):
        dv["shape"] = (("agent", "axis"), np.asarray(ext.shape, dtype=float), {"units": "m"})
        path = np.asarray(ext.frame_position.evaluate(ts)[0])
    else:
        path = None
    if path is not None:
        coords["path_time"] = ("path_time", ts, {"units": "s"})
        dv["reference_path"] = (("path_time", "plane"), path, {"units": "m"})
        coords["plane"] = ("plane", plane[:path.shape[1]])
    if cl.plant.rigid_body:
        if getattr(cl.plant, "arm", None) is not None:       # omni bases: where the figures draw the wheels
            dv["arm"] = (("agent",), np.asarray(cl.plant.arm, dtype=float), {"units": "m"})
    if not cl.plant.holonomic:
        for key, unit in (("hand_offset", "m"), ("track_width", "m"), ("wheel_radius", "m"),
                          ("max_wheel_speed", "rad/s"), ("max_wheel_torque", "N m")):
            value = getattr(cl.plant, key, None)
            if value is not None:
                dv[key] = (("agent",), np.asarray(value, dtype=float), {"units": unit})
    if cl.layout.attitude:
        # the rotor limits and the weight, for the thrust figures
        for key in ("max_thrust", "min_thrust"):
            dv[key] = (("agent",), np.asarray(getattr(cl.plant, key), dtype=float), {"units": "N"})
        dv["weight"] = (("agent",), np.asarray(cl.plant.mass * cl.plant.gravity, dtype=float), {"units": "N"})
    ground = getattr(cl.plant, "ground", None)
    if ground is not None:      # robots in space on a ground: where they stand, and below which they fly level
        attrs["ground_height"], attrs["ground_clearance"] = float(ground.height), float(ground.clearance)
    return attrs


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


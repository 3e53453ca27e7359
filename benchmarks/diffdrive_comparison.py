"""Omni-wheel bases against differential drives on the paper's two scenarios (issue 13): the
formation error against time, the time to converge and the peak wheel speed.

    python benchmarks/diffdrive_comparison.py [--out DIR]

Writes ``DIR/diffdrive_comparison.json`` and ``DIR/diffdrive_comparison.png`` (default DIR:
benchmarks/); docs/diffdrive.md quotes the numbers. The numpy engine at each scenario's own
tolerances, the full 80 s.

* formation error: ``max_k |zt_k|`` [m] (the hand points' edges for the differential drives);
* time to converge: the first time after which the formation error stays below ``TOL_M`` and the
  controller's own error (leader ``|at|`` or position ``|rt|``) below ``TOL_M`` too;
* peak wheel speed [rad/s]: omni wheels ``G(q)^T qdot`` (the power dual of the torque map),
  differential drives ``(v -+ omega b / 2) / R``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

TOL_M = 1e-2
PAIRS = (("paper-leader", "paper-leader-diffdrive"), ("paper-position", "paper-position-diffdrive"))


def _errors(res):
    zt = np.nanmax(np.abs(res.distance_errors), axis=1)
    own = (np.abs(res.leader_error).max(axis=1) if res.controller == "leader"
           else np.linalg.norm(res.position_error, axis=2).max(axis=1))
    return zt, own


def _convergence_time(t, *errors):
    bad = np.zeros_like(t, dtype=bool)
    for e in errors:
        bad |= ~(e < TOL_M)
    if bad[-1]:
        return None
    last_bad = np.flatnonzero(bad)
    return float(t[last_bad[-1] + 1]) if last_bad.size else float(t[0])


def _peak_wheel_speed(problem, res):
    import formatrix as fx

    plant = problem.closed_loop.plant
    if "wheel_speeds" in res.dataset:
        return float(np.abs(res.wheel_speeds).max())
    G = fx.agents.omni_input_matrix(res.angles, plant.wheel_radius, plant.arm)       # (n_t, n, 3, 3)
    qdot = np.concatenate([res.velocities, res.angular_velocities[..., None]], axis=-1)
    return float(np.abs(np.einsum("...ij,...i->...j", G, qdot)).max())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.dirname(os.path.abspath(__file__)))
    args = ap.parse_args(argv)
    import formatrix as fx
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows, series = {}, {}
    for pair in PAIRS:
        for name in pair:
            sc = fx.load_scenario(name)
            res = fx.simulate(sc.problem)
            zt, own = _errors(res)
            speed = res.speeds if "speeds" in res.dataset else np.linalg.norm(res.velocities, axis=2)
            rows[name] = {"status": res.status, "time_to_converge_s": _convergence_time(res.t, zt, own),
                          "final_formation_error_m": float(zt[-1]), "final_controller_error": float(own[-1]),
                          "peak_wheel_speed_rad_s": _peak_wheel_speed(sc.problem, res),
                          "peak_speed_m_s": float(np.abs(speed).max()),
                          "min_pair_distance_m": float(res.min_pair_distance)}
            series[name] = (res.t, zt)
            print(name, rows[name], flush=True)
    fig = Figure(figsize=(6.4, 5.4), layout="constrained")
    FigureCanvasAgg(fig)
    for ax, pair in zip(fig.subplots(2, 1, sharex=True), PAIRS):
        for name, style in zip(pair, ("-", "--")):
            t, zt = series[name]
            ax.semilogy(t, np.maximum(zt, 1e-14), ls=style, label="omni-wheel bases" if style == "-" else
                        "differential drives (hand points)")
        ax.axhline(TOL_M, color="0.3", ls=":", lw=0.9, label=f"{TOL_M:g} m")
        ax.set_ylabel(r"formation error max$_k |\tilde z_k|$ [m]")
        ax.set_title(f"{pair[0]}: omni against differential drive")
        ax.legend(fontsize=8)
    ax.set_xlabel("time $t$ [s]")
    os.makedirs(args.out, exist_ok=True)
    fig.savefig(os.path.join(args.out, "diffdrive_comparison.png"), dpi=130)
    with open(os.path.join(args.out, "diffdrive_comparison.json"), "w") as f:
        json.dump({"tolerance_m": TOL_M, "runs": rows}, f, indent=1)
        f.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

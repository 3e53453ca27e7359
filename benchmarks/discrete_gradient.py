"""The discrete-gradient integrator against DOP853: accuracy against cost (issue 15, item 3).

    python benchmarks/discrete_gradient.py [--t-end 20] [--out benchmarks/discrete_gradient.json]

The paper's two scenarios with their robots replaced by point masses of the same translational
mass (the scheme's energy statement is about W = kinetic + spring energy), integrated over
t_end by both methods at several tolerances. The error is the largest position error over the
output grid against DOP853 at rtol 1e-12 / atol 1e-13; the energy residual is the discrete
gradient's largest per-step |W+ - W - h (supplied - dissipated)|. Wall times are the best of
two runs; nothing is asserted (the tests check correctness).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

import formatrix as fx

HERE = os.path.dirname(os.path.abspath(__file__))
CASES = [("DOP853", 1e-6), ("DOP853", 1e-8), ("discrete-gradient", 1e-4), ("discrete-gradient", 1e-6),
         ("discrete-gradient", 1e-8)]


def point_masses(name, t_end):
    """A paper scenario with its robots replaced by point masses of the same translational mass."""
    return fx.load_scenario(name).problem.as_point_masses(t_end=t_end)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-end", type=float, default=20.0, help="simulated time per run [s] (default 20)")
    ap.add_argument("--out", default=os.path.join(HERE, "discrete_gradient.json"))
    args = ap.parse_args(argv)
    rows = []
    for name in ("paper-leader", "paper-position"):
        problem = point_masses(name, args.t_end)
        ref = fx.simulate(problem, rtol=1e-12, atol=1e-13).positions
        for method, rtol in CASES:
            best = None
            for _ in range(2):
                t0 = time.perf_counter()
                res = fx.simulate(problem, method=method, rtol=rtol, atol=rtol * 1e-2)
                wall = time.perf_counter() - t0
                best = wall if best is None else min(best, wall)
            st = res.solver_stats
            row = {"scenario": name, "method": method, "rtol": rtol, "wall_s": best, "nsteps": st["nsteps"],
                   "nfev": st["nfev"], "max_position_error_m": float(np.max(np.abs(res.positions - ref))),
                   "energy_residual_max_J": st.get("energy_residual_max")}
            rows.append(row)
            print(f"{name:16s} {method:18s} rtol {rtol:7.0e}  {best:7.2f} s  {st['nsteps']:6d} steps  "
                  f"{st['nfev']:7d} f-evals  error {row['max_position_error_m']:.2e} m  "
                  f"energy residual {row['energy_residual_max_J'] if row['energy_residual_max_J'] is not None else '-'}",
                  flush=True)
    with open(args.out, "w") as fh:
        json.dump({"t_end_s": args.t_end, "rows": rows}, fh, indent=1)
    print(f"written {args.out}")


if __name__ == "__main__":
    main()

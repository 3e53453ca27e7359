"""Omni-wheel bases against differential drives on the paper's two scenarios (issue 13): the
formation error against time, the time to converge and the peak wheel speed.

    python benchmarks/diffdrive_comparison.py [--out DIR]

Writes ``DIR/diffdrive_comparison.json`` and ``DIR/diffdrive_comparison.png`` (default DIR:
benchmarks/); docs/diffdrive.md quotes the numbers. The numpy engine at each scenario's own
tolerances, the full 80 s; the quantities are those of :mod:`formatrix.drives` (the same
comparison ``formatrix reproduce`` puts in its report).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

PAIRS = (("paper-leader", "paper-leader-diffdrive"), ("paper-position", "paper-position-diffdrive"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.dirname(os.path.abspath(__file__)))
    args = ap.parse_args(argv)
    import formatrix as fx
    from formatrix.drives import TOLERANCE_M, drive_metrics, plot_drive_comparison

    rows, results = {}, {}
    for pair in PAIRS:
        for name in pair:
            sc = fx.load_scenario(name)
            results[name] = fx.simulate(sc.problem)
            rows[name] = drive_metrics(results[name], sc.problem.closed_loop.plant)
            print(name, rows[name], flush=True)
    fig = plot_drive_comparison([(omni, results[omni], results[dd]) for omni, dd in PAIRS])
    os.makedirs(args.out, exist_ok=True)
    fig.savefig(os.path.join(args.out, "diffdrive_comparison.png"), dpi=130)
    with open(os.path.join(args.out, "diffdrive_comparison.json"), "w") as f:
        json.dump({"tolerance_m": TOLERANCE_M, "runs": rows}, f, indent=1)
        f.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Robustness margins of the sampled controller (formatrix margins): the parallel search on the
study machinery (a real two-process LocalCluster) against a plain serial bisection, monotone
margins, the step limit, the command line, bad requests."""

import copy
import dataclasses
import json
import tomllib

import numpy as np
import pytest

import formatrix as fx
from formatrix.cli import main
from formatrix.margins import FACTORS, converges, margins
from formatrix.scenarios import scenario_from_dict

#: Three point masses under the formation law, a 20 Hz controller: its delay margin lies between
#: 0.06 and 0.07 s, each run takes a fraction of a second.
TINY = {"name": "tiny-sampled", "agents": {"count": 3, "model": "point_mass", "mass": 1.0},
        "initial": {"positions": [[0, 0], [1.6, 0], [0.9, 1.5]]},
        "graph": {"edges": [[1, 2], [2, 3], [1, 3]]},
        "ecb": {"mu": 2.0, "damping": 1.0, "z_star": 1.0},
        "simulation": {"t_end": 5.0, "rtol": 1e-6, "atol": 1e-8}, "deployment": {"rate": 20.0}}
RES = 0.1


@pytest.fixture(scope="module")
def tiny():
    return scenario_from_dict(copy.deepcopy(TINY))


@pytest.fixture(scope="module")
def found(client, tiny):
    return margins(tiny, factors=["delay"], resolution=RES, client=client)


def _delayed(sc, delay):
    return fx.simulate(dataclasses.replace(sc.problem, deployment=dataclasses.replace(sc.problem.deployment,
                                                                                        delay=delay)))


def test_the_parallel_search_finds_the_serial_bisections_delay_margin(found, tiny):
    d = found["delay"]
    lo, hi = d["bracket"]
    assert d["margin"] == lo and hi is not None and lo < hi and (hi - lo) <= RES * hi
    assert found["candidates"] == "auto" and set(d["candidates"]) == {2} and found["workers"] == 2 and d["n_runs"] == len(d["runs"]) == len(d["outcomes"])
    assert found["n_runs"] == 1 + d["n_runs"] and d["rounds"] >= 2 and d["monotone"]
    # every run at or below the margin converged, every run above it did not
    for value, ok, _ in d["runs"]:
        assert ok == (value <= d["margin"] + 1e-15)
    # the plain serial search: fx.simulate one run at a time, doubling then bisection
    good, bad, start = 0.0, None, FACTORS["delay"][1]
    while bad is None:
        x = 2 * good if good else start
        good, bad = (x, None) if converges(_delayed(tiny, x), tiny.problem.closed_loop) else (good, x)
    while bad - good > RES * bad:
        mid = 0.5 * (good + bad)
        good, bad = (mid, bad) if converges(_delayed(tiny, mid), tiny.problem.closed_loop) else (good, mid)
    # both brackets hold the one threshold (monotone): the margins agree within the resolution
    assert max(lo, good) < min(hi, bad)
    assert abs(d["margin"] - good) <= RES * max(hi, bad)


def test_convergence_at_the_found_delay_implies_it_at_smaller_delays(found, tiny):
    m = found["delay"]["margin"]
    for delay in np.random.default_rng(3).uniform(0.0, m, 3):
        assert converges(_delayed(tiny, float(delay)), tiny.problem.closed_loop), delay


def test_the_command_line_on_an_existing_scheduler(client, tmp_path):
    (tmp_path / "tiny.toml").write_text(
        fx.scenarios.scenario_from_dict(copy.deepcopy(TINY)).to_toml())
    out = tmp_path / "m"
    assert main(["--quiet", "margins", str(tmp_path / "tiny.toml"), "--factors", "rate", "--resolution", "0.3",
                 "--candidates", "3", "--scheduler", client.scheduler.address, "--out", str(out)]) == 0
    found = json.loads((out / "margins.json").read_text())
    assert (out / "margins.png").stat().st_size > 0
    for key in ("base", "tolerance_m", "resolution", "criterion", "step_limit", "candidates", "workers", "n_runs",
                "rounds", "wall_time_s", "cluster_start_s", "base_run"):
        assert key in found
    assert found["candidates"] == 3 and set(found["rate"]["candidates"]) == {3}
    rate = found["rate"]
    good, bad = rate["bracket"]
    assert rate["direction"] == "min" and bad < good <= 20.0 and (good - bad) <= 0.3 * good
    assert found["n_runs"] == 1 + rate["n_runs"]


def test_a_run_that_takes_too_many_steps_does_not_converge():
    sc = scenario_from_dict({**copy.deepcopy(TINY), "simulation": {**TINY["simulation"], "step_limit": 30}})
    res = fx.simulate(sc)
    assert res.status == "solver_failure" and "step_limit = 30" in res.message
    assert res.solver_stats["nsteps"] == 30 and not converges(res, sc.problem.closed_loop)
    assert fx.simulate(scenario_from_dict(copy.deepcopy(TINY))).solver_stats["nsteps"] > 30
    # a scenario key like the other solver options: written back by `show --toml`
    assert scenario_from_dict(tomllib.loads(sc.to_toml())).problem.solver.step_limit == 30


def test_bad_margin_requests():
    sc = fx.load_scenario("paper-position")
    with pytest.raises(fx.FormatrixValueError, match="unknown factor 'jitter'"):
        margins(sc, factors=["jitter"])
    with pytest.raises(fx.FormatrixValueError, match="resolution"):
        margins(sc, factors=["delay"], resolution=1.5)
    with pytest.raises(fx.FormatrixValueError, match="resolution"):
        margins(sc, factors=["delay"], resolution=0)
    with pytest.raises(fx.FormatrixValueError, match="`workers` sizes a local cluster"):
        margins(sc, factors=["delay"], scheduler="tcp://127.0.0.1:1", workers=2)
    with pytest.raises(fx.FormatrixTypeError, match="needs a scenario"):
        margins(sc.problem, factors=["delay"])
    assert main(["--quiet", "margins", "paper-position", "--factors", "jitter", "--out", "/tmp/never"]) == 2

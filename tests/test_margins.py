"""Robustness margins of the sampled controller (formatrix margins)."""

import dataclasses
import json

import pytest

import formatrix as fx
from formatrix.cli import main
from formatrix.margins import converges, margins


def test_margins_command_finds_a_monotone_delay_margin(tmp_path, capsys):
    out = tmp_path / "m"
    assert main(["--quiet", "margins", "paper-position", "--t-end", "12", "--factors", "delay",
                 "--resolution", "0.3", "--out", str(out)]) == 0
    found = json.loads((out / "margins.json").read_text())
    assert (out / "margins.png").stat().st_size > 0
    d = found["delay"]
    lo, hi = d["bracket"]
    assert d["margin"] == lo and hi is not None and lo < hi and (hi - lo) <= 0.3 * hi
    # every run below the margin converged and every run above it did not (one factor at a time)
    for value, ok, _ in d["runs"]:
        assert ok == (value <= d["margin"] + 1e-15)
    # and a delay inside the margin converges (monotone where it must be)
    sc = fx.load_scenario("paper-position", overrides={"simulation": {"t_end": 12.0}})
    base = fx.Deployment(**found["base"])
    res = fx.simulate(dataclasses.replace(sc.problem, deployment=dataclasses.replace(base, delay=0.5 * d["margin"])))
    assert converges(res)


def test_bad_margin_requests():
    sc = fx.load_scenario("paper-position")
    with pytest.raises(fx.FormatrixValueError, match="unknown factor 'jitter'"):
        margins(sc, factors=["jitter"])
    with pytest.raises(fx.FormatrixValueError, match="resolution"):
        margins(sc, factors=["delay"], resolution=1.5)
    assert main(["--quiet", "margins", "paper-position", "--factors", "jitter", "--out", "/tmp/never"]) == 2

"""Faults during a run stop it cleanly; the partial result is kept, saved, reloads and plots."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

import formatrix as fx


class Blowup(fx.Coupling):
    """A repulsive 'spring' whose force grows with the distance: finite-time blow-up."""

    def __init__(self):
        self.z_star = np.array([1.0])

    def energy(self, zt):
        return -10.0 * (zt + 1.0) ** 3 / 3

    def force(self, zt):
        return -10.0 * (zt + 1.0) ** 2

    def stiffness(self, zt):
        return -20.0 * (zt + 1.0)


class NaNAfter(fx.QuadraticSpring):
    def force(self, zt):
        f = super().force(zt)
        return np.where(np.abs(zt) < 0.2, np.nan, f)


def _pair(coupling, v=0.0):
    g = fx.Graph(2, [(0, 1)])
    loop = fx.ClosedLoop(plant=fx.PointMass(masses=1.0, n=2),
                         formation=fx.FormationLaw(graph=g, coupling=coupling, damping=0.0))
    return fx.Problem(closed_loop=loop, initial=fx.InitialState(positions=[[0, 0], [1.5, 0]], velocities=[[v, 0], [-v, 0]]),
                      t_end=5.0)


def test_solver_failure_keeps_partial_result(tmp_path):
    res = fx.simulate(_pair(Blowup()))
    assert res.status == "solver_failure"
    assert "Required step size" in res.message
    assert 0 < res.t[-1] < 5.0
    assert np.all(np.isfinite(res.positions))
    back = fx.Result.load(res.save(tmp_path / "r.nc"))
    assert back.status == "solver_failure" and back.t.size == res.t.size


def test_non_finite_state_stops_cleanly():
    res = fx.simulate(_pair(NaNAfter(z_star=1.0, k=1.0)))
    assert res.status == "non_finite"
    assert np.all(np.isfinite(res.positions))


def test_partial_result_is_plotted(tmp_path):
    from formatrix.plots import write_figures

    res = fx.simulate(_pair(Blowup()))
    paths = write_figures(res, tmp_path / "figures")
    assert paths and all(os.path.getsize(p) > 0 for p in paths)


def test_sigint_saves_partial_result(tmp_path):
    out = tmp_path / "out"
    # a long horizon (1000 s simulated, ~100 s of work) so that the interrupt lands during the
    # integration however fast the machine is. The first progress line ("(0 %)") is printed from
    # inside the integration loop, after the first step; a second later the run has samples.
    # The child installs Python's SIGINT handler itself: a shell's background job starts with
    # SIGINT ignored, and Python then installs none (no preexec_fn: forking a process that runs
    # JAX's threads is unsafe).
    cli = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
           "from formatrix.cli import main; sys.exit(main())")
    # (no figures: a partial result's figures are test_cli.py's collision run; here the interrupt and the save)
    proc = subprocess.Popen([sys.executable, "-c", cli, "run", "paper-position", "--out", str(out),
                             "--no-animation", "--t-end", "1000", "--set", "outputs.figures=false"],
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    seen = False
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if "paper-position: t =" in line:
            seen = True
            break
        if proc.poll() is not None:
            break
    assert seen, "the run never reported progress"
    time.sleep(1.0)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(signal.SIGINT)
    rest = proc.stderr.read()
    assert proc.wait(timeout=120) == 1
    assert "interrupted" in rest and "result.nc" in rest
    res = fx.Result.load(out / "result.nc")
    assert res.status == "interrupted"
    assert 0 < res.t[-1] < 1000.0
    # what the run measured, and no linearisation after the interrupt (the command ends at once)
    conv = json.loads((out / "summary.json").read_text())["convergence"]
    assert "measured_decay_rate" in conv and "predicted_decay_rate" not in conv
    assert not [p for p in out.iterdir() if p.name.startswith(".tmp-")]

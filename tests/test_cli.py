"""The formatrix command: list, show, run, bondgraph (reproduce is exercised by test_paper.py)."""

import json

import numpy as np
import pytest

import formatrix as fx
from formatrix.cli import main


def test_list(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for name in fx.list_scenarios():
        assert name in out


def test_show_prints_config_and_rigidity(capsys):
    assert main(["show", "paper-leader"]) == 0
    out = capsys.readouterr().out
    assert '"controller"' in out and "minimally rigid" in out and "rank F(r) = 9" in out
    assert "slowest decay rate 0.1298 1/s" in out and "predicted settling time (2 %): 30.15 s" in out


def test_run_writes_every_output(tmp_path, capsys):
    out = tmp_path / "run"
    # 2 frames/s: the animation is written (its frames and timing are test_animation.py's)
    assert main(["--quiet", "run", "paper-position", "--out", str(out), "--t-end", "4",
                 "--set", "outputs.animation_fps=2"]) == 0
    assert capsys.readouterr().err == ""
    summ = json.loads((out / "summary.json").read_text())
    assert summ["scenario"] == "paper-position" and summ["t_end"] == 4.0
    assert fx.Result.load(out / "result.nc").success
    assert (out / "figures" / "omega_norm.png").stat().st_size > 0
    assert (out / "figures" / "slowest_mode.png").stat().st_size > 0
    conv = summ["convergence"]
    assert conv["predicted_decay_rate"] > 0 and conv["jacobian"] == "jax"
    assert {"measured_decay_rate", "measured_settling_time_s", "predicted_settling_time_s"} <= set(conv)
    anims = list(out.glob("animation.*"))
    assert len(anims) == 1 and anims[0].suffix in {".gif", ".mp4"} and anims[0].stat().st_size > 0
    # a second run into the same folder needs --force
    assert main(["--quiet", "run", "paper-position", "--out", str(out), "--t-end", "1"]) == 2
    assert main(["--quiet", "run", "paper-position", "--out", str(out), "--t-end", "1", "--force", "--no-animation",
                 "--set", "outputs.figures=false"]) == 0           # (what --force replaces: the test below)


def test_collision_run_exits_1_and_keeps_partial_result(tmp_path, capsys):
    f = tmp_path / "crash.toml"
    f.write_text("""
name = "crash"
[agents]
count = 3
mass = 1.0
[initial]
positions = [[0, 0], [1, 0.001], [0.5, 2]]
velocities = [[5, 0], [-5, 0], [0, 0]]
[graph]
edges = [[1, 3], [2, 3]]
[ecb]
hamiltonian = "quadratic"
stiffness = 1.0
damping = 0.0
z_star = 2.0
[simulation]
t_end = 5.0
""")
    out = tmp_path / "out"
    assert main(["run", str(f), "--out", str(out), "--no-animation"]) == 1
    err = capsys.readouterr().err
    assert "collision" in err and "result.nc" in err
    res = fx.Result.load(out / "result.nc")
    assert res.status == "collision" and res.events[-1]["kind"] == "collision"
    assert (out / "figures").is_dir() and any((out / "figures").iterdir())


def test_bondgraph_command(tmp_path):
    out = tmp_path / "bg"
    assert main(["--quiet", "bondgraph", "paper-leader", "--out", str(out)]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"bondgraph.json", "bondgraph.dot", "equations.md"} <= names
    assert "bondgraph.png" in names or "bondgraph.svg" in names
    assert "MTF" in (out / "bondgraph.dot").read_text()


def test_scenario_cannot_name_output_paths():
    import pytest

    with pytest.raises(fx.ScenarioError, match="unknown key"):
        fx.load_scenario("paper-leader", overrides={"outputs": {"path": "../../etc"}})


def test_run_3d_team(tmp_path):
    f = tmp_path / "tetra.toml"
    f.write_text("""
name = "tetra"
[agents]
count = 4
mass = 1.0
dimension = 3
[shape]
positions = [[0, 0, 0], [1, 0, 0], [0.5, 0.866, 0], [0.5, 0.289, 0.816]]
[initial]
positions = [[0, 0, 0], [1.3, 0, 0], [0.5, 1.2, 0.1], [0.4, 0.2, 1.2]]
[graph]
generator = "complete"
[ecb]
mu = 5.0
damping = 2.0
[simulation]
t_end = 20.0
""")
    out = tmp_path / "out"
    # the 3D animation: test_space3d.py
    assert main(["--quiet", "run", str(f), "--out", str(out), "--no-animation"]) == 0
    res = fx.Result.load(out / "result.nc")
    assert res.positions.shape[2] == 3
    assert abs(res.distance_errors[-1]).max() < 1e-3
    assert (out / "figures" / "energies.png").exists()


def test_force_replaces_formatrix_outputs_and_keeps_the_users_files(tmp_path, capsys):
    """Also what the second (0.5 s) run reports: the snapshots it drops, by name, and honest timings."""
    out = tmp_path / "run"
    # paper-position's snapshot list at a tenth of its times (4, 10, 30, 80 s): the same cases in
    # runs of 1.1 and 0.5 s instead of 11 and 5 s (the early transient is the costly part of a run)
    snaps = ["--set", "outputs.snapshots=[0.4, 1.0, 3.0, 8.0]"]
    assert main(["--quiet", "run", "paper-position", "--out", str(out), "--t-end", "1.1", "--no-animation", *snaps]) == 0
    assert (out / "figures" / "plane_t=1s.png").exists()
    (out / "notes.txt").write_text("mine")
    (out / "figures" / "my-sketch.png").write_bytes(b"not formatrix's")
    capsys.readouterr()
    assert main(["run", "paper-position", "--out", str(out), "--t-end", "0.5", "--no-animation", "--force", *snaps]) == 0
    err = capsys.readouterr().err
    # a 0.5 s run draws the 0.4 s snapshot and says so of the rest
    for t in (1, 3, 8):
        assert f"no plane snapshot at t = {t} s for paper-position: the run ends at 0.5 s" in err
    assert "done in" in err and "(simulation" in err and "figures" in err              # the timings of each part
    # the 1.1 s run's snapshot is gone with the rest of its outputs; the user's files stay
    assert not (out / "figures" / "plane_t=1s.png").exists()
    assert (out / "figures" / "plane_t=0.4s.png").exists()
    assert (out / "notes.txt").read_text() == "mine" and (out / "figures" / "my-sketch.png").exists()
    assert json.loads((out / "summary.json").read_text())["t_end"] == 0.5
    assert not [p for p in out.iterdir() if p.name.startswith(".formatrix-staging")]


def test_a_failed_command_leaves_the_folder_as_it_was(tmp_path):
    from formatrix._io import OutputFolder, write_text

    out = tmp_path / "o"
    with OutputFolder(out) as o:
        write_text(f"{o.staging}/summary.json", "old")
    try:
        with OutputFolder(out) as o:
            write_text(f"{o.staging}/summary.json", "new, half done")
            raise RuntimeError("the run broke")
    except RuntimeError:
        pass
    assert (out / "summary.json").read_text() == "old"
    assert sorted(p.name for p in out.iterdir()) == [".formatrix-outputs.json", "summary.json"]


def test_run_reports_progress_then_plot_and_report_from_the_saved_run(tmp_path, capsys):
    """One paper-leader run (3 s) for both: the progress and the solver choice it reports on
    stderr, then ``plot`` and ``report`` from what it saved."""
    run = tmp_path / "leader"
    assert main(["run", "paper-leader", "--out", str(run), "--t-end", "3", "--no-animation"]) == 0
    err = capsys.readouterr().err
    assert "paper-leader: t =" in err and "100 %" in err
    assert "paper-leader: auto: stiffness ratio" in err and "-> DOP853" in err      # method = "auto" says what ran
    summ = json.loads((run / "summary.json").read_text())
    assert summ["method_choice"].startswith("auto: stiffness ratio") and summ["solver"]["method"] == "DOP853"
    figs = tmp_path / "figs"
    assert main(["--quiet", "plot", str(run / "result.nc"), "--out", str(figs)]) == 0
    assert (figs / "figures" / "leader_error.png").stat().st_size > 0
    assert main(["--quiet", "plot", str(run / "result.nc"), "--out", str(run), "--force"]) == 2
    assert "holds the result itself" in capsys.readouterr().err
    page = tmp_path / "report.html"
    assert main(["--quiet", "report", str(run), "--out", str(page), "--title", "my runs"]) == 0
    text = page.read_text()
    assert "my runs" in text and "paper-leader" in text and text.count("data:image/png;base64") >= 5
    assert main(["--quiet", "report", str(run), "--out", str(page)]) == 2          # exists: needs --force
    assert main(["--quiet", "report", str(tmp_path / "nothing"), "--out", str(tmp_path / "r2.html")]) == 2


def test_set_overrides_scenario_keys_and_unset_removes_inherited_ones(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["--quiet", "run", "paper-position", "--out", str(out), "--t-end", "1", "--no-animation",
                 "--set", "ecb.mu=12", "--set", "simulation.method=RK45", "--set", "controller.position.rho=0",
                 "--set", "outputs.figures=false"]) == 0
    cfg = json.loads((out / "summary.json").read_text())
    assert cfg["solver"]["method"] == "RK45"
    res = fx.Result.load(out / "result.nc")
    assert res.config["ecb"]["mu"] == 12 and res.config["controller"]["position"]["rho"] == 0
    assert main(["--quiet", "run", "paper-position", "--out", str(tmp_path / "x"), "--set", "ecb.mu"]) == 2
    assert "expected KEY=VALUE" in capsys.readouterr().err
    # a point-mass variant of a paper scenario: the omni keys it inherits are removed with `unset`
    f = tmp_path / "pm.toml"
    f.write_text('extends = "paper-leader"\nunset = ["agents.base_mass", "agents.arm", "agents.wheel_radius", '
                 '"agents.base_inertia", "agents.wheel_inertia", "initial.angles_deg", "initial.angular_velocities", '
                 '"orientation"]\n[agents]\nmodel = "point_mass"\nmass = 1.5\n')
    sc = fx.load_scenario(f)
    assert sc.problem.closed_loop.plant.rigid_body is False
    f.write_text('extends = "paper-leader"\nunset = ["agents.colour"]\n')
    with pytest.raises(fx.ScenarioError, match="`unset` names 'agents.colour', which the extended scenario does not have"):
        fx.load_scenario(f)


def test_leader_angle_defaults_to_the_shape(tmp_path):
    a = fx.load_scenario("paper-leader")
    f = tmp_path / "a.toml"
    f.write_text('extends = "paper-leader"\nunset = ["controller.leader.angle_deg"]\n')
    b = fx.load_scenario(f)
    ra, rb = a.problem.closed_loop.external.reference, b.problem.closed_loop.external.reference
    np.testing.assert_allclose(rb.evaluate(0.0)[0], ra.evaluate(0.0)[0], atol=1e-12)   # 60 deg: the shape's


@pytest.mark.parametrize("name", sorted(fx.list_scenarios()))
def test_show_toml_loads_back_to_the_same_scenario(name, tmp_path, capsys):
    assert main(["show", name, "--toml"]) == 0
    text = capsys.readouterr().out
    f = tmp_path / "resolved.toml"
    f.write_text(text)
    a, b = fx.load_scenario(name), fx.load_scenario(f)
    pa, pb = a.problem, b.problem
    assert "extends" not in text and "[graph]" in text and "method =" in text
    assert a.graph.edges.tolist() == b.graph.edges.tolist() and a.graph.names == b.graph.names
    np.testing.assert_array_equal(pa.y0(), pb.y0())
    np.testing.assert_array_equal(pa.closed_loop.rhs(0.5, pa.y0()), pb.closed_loop.rhs(0.5, pb.y0()))
    assert pa.solver == pb.solver and pa.t_end == pb.t_end and a.outputs == b.outputs
    assert pa.snapshot_times == pb.snapshot_times and pa.collision_distance == pb.collision_distance


def test_new_writes_a_commented_scenario_that_runs(tmp_path, capsys):
    f = tmp_path / "my-team.toml"
    assert main(["new", str(f)]) == 0
    assert "formatrix run" in capsys.readouterr().err
    text = f.read_text()
    assert text.count("#") > 20 and "[simulation]" in text and "[outputs]" in text
    sc = fx.load_scenario(f)
    assert sc.graph.n == 4 and sc.graph.names == ("A", "B", "C", "D")
    out = tmp_path / "run"
    # no figures: what is checked is that the template runs (the figures of a run: the tests above)
    assert main(["--quiet", "run", str(f), "--out", str(out), "--t-end", "2", "--no-animation",
                 "--set", "outputs.figures=false"]) == 0
    assert fx.Result.load(out / "result.nc").success
    # never overwrites without --force (exit 2, the file unchanged)
    f.write_text("# mine\n" + text)
    assert main(["new", str(f)]) == 2
    assert "exists; use --force" in capsys.readouterr().err and f.read_text().startswith("# mine")
    assert main(["--quiet", "new", str(f), "--force"]) == 0 and f.read_text() == text
    assert main(["new", str(tmp_path / "x.txt")]) == 2
    assert main(["new", str(tmp_path / "y.toml"), "--from", "no-such-scenario"]) == 2
    assert not (tmp_path / "y.toml").exists()


def test_new_from_a_scenario_is_that_scenario_resolved(tmp_path):
    f = tmp_path / "leader.toml"
    assert main(["--quiet", "new", str(f), "--from", "paper-leader"]) == 0
    text = f.read_text()
    assert "extends" not in text and "# [N] barrier strength" in text
    a, b = fx.load_scenario("paper-leader"), fx.load_scenario(f)
    assert a.graph.edges.tolist() == b.graph.edges.tolist()
    np.testing.assert_array_equal(a.problem.y0(), b.problem.y0())
    np.testing.assert_array_equal(a.problem.closed_loop.rhs(0.5, a.problem.y0()), b.problem.closed_loop.rhs(0.5, b.problem.y0()))


def test_seed_seeds_every_random_part(tmp_path, capsys):
    from formatrix.cli import _load, _Reporter, _study, build_parser

    f = tmp_path / "noisy.toml"
    f.write_text('extends = "four-robots"\n[initial.positions]\nfrom_shape = true\nnoise = 0.3\nseed = 0\n')

    def start(*seed):
        args = build_parser().parse_args(["run", str(f), "--out", "o", *seed])
        return _load(args, _Reporter(True)).problem.initial.positions
    p0, p3, p3b, p4 = start(), start("--seed", "3"), start("--seed", "3"), start("--seed", "4")
    np.testing.assert_array_equal(p3, p3b)
    assert not np.allclose(p3, p4) and not np.allclose(p0, p3)
    # end to end: the seed reaches the saved run
    assert main(["--quiet", "run", str(f), "--out", str(tmp_path / "s3"), "--t-end", "0.2", "--no-animation",
                 "--set", "outputs.figures=false", "--seed", "3"]) == 0
    res = fx.Result.load(tmp_path / "s3" / "result.nc")
    assert res.config["initial"]["positions"]["seed"] == 3
    np.testing.assert_array_equal(res.positions[0], p3)
    # a scenario with nothing random says so; a negative seed is bad input
    _load(build_parser().parse_args(["run", "four-robots", "--out", "o", "--seed", "1"]), _Reporter(False))
    assert "four-robots has nothing random" in capsys.readouterr().err
    assert main(["--quiet", "run", str(f), "--out", str(tmp_path / "y"), "--seed", "-1"]) == 2
    # a study's --seed replaces the study's seed
    args = build_parser().parse_args(["study", "paper-leader-robustness", "--out", "o", "--seed", "5"])
    assert _study(args).seed == 5 and _study(args).rng(0).random() != fx.load_study("paper-leader-robustness").rng(0).random()

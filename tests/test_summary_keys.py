"""Every key of a run's summary (summary.json) and of a batch's summaries is documented, with its
unit, in the table of docs/simulation.md; the batch's keys are the single run's keys."""

import pathlib
import re

import formatrix as fx
from formatrix.analysis import summary
from formatrix.cli import _Reporter, run_scenario
from formatrix.scenarios import scenario_from_dict

DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "simulation.md"
QUIET = {"outputs": {"figures": False, "animation": False}}


def _documented():
    text = DOC.read_text()
    table = text[text.index("## summary.json: every key and its unit"):text.index("## Measured on the paper")]
    keys = set()
    for row in table.splitlines():
        if row.startswith("| `"):
            keys |= set(re.findall(r"`([^`]+)`", row.split(" | ")[0]))
    return keys


def _flat(summ):
    """The summary's keys: nested tables as `a.b`, list entries as `a[].b`."""
    out = set()
    for k, v in summ.items():
        out.add(k)
        if isinstance(v, dict):
            out |= {f"{k}.{kk}" for kk in v}
        if isinstance(v, list) and v and isinstance(v[0], dict):
            out |= {f"{k}[].{kk}" for e in v for kk in e}
    return out


def _run(name, t_end, **extra):
    return fx.simulate(fx.load_scenario(name, overrides={"simulation": {"t_end": t_end}, **QUIET, **extra}))


def test_every_summary_key_is_documented(tmp_path):
    documented = _documented()
    found = set()
    # summary.json as `formatrix run` writes it (convergence; deployment for a sampled controller)
    sc = fx.load_scenario("four-robots", overrides={"simulation": {"t_end": 0.5}, "deployment": {"rate": 50.0}, **QUIET})
    found |= _flat(run_scenario(sc, str(tmp_path), _Reporter(True), animation=False)[1])
    # each kind of run: leader (omni), position (omni), point masses, formation only, topology changes,
    # near misses and a collision
    found |= _flat(summary(_run("paper-leader", 1.5, events=[{"at": 1.0, "remove_edges": [["2", "3"]],
                                                                  "on_loss": "continue"}])))
    found |= _flat(summary(_run("paper-position", 0.5)))
    found |= _flat(summary(_run("lattice-position", 0.2)))
    doc = fx.load_scenario("four-robots").to_document()
    doc.update(controller={"type": "none"}, outputs=QUIET["outputs"],
               initial={"positions": [[0, 0], [2, 0], [2, 2], [0.6, 0.1]], "velocities": [[0, 0], [0, 0], [0, 0], [-1, 0]]})
    doc["simulation"]["t_end"] = 3.0
    crash = summary(fx.simulate(scenario_from_dict(doc)))
    assert {e["kind"] for e in crash["events"]} == {"near_miss", "collision"} and crash["controller"] == "formation"
    found |= _flat(crash)
    sc = fx.load_scenario("four-robots", overrides={"simulation": {"t_end": 0.5}, **QUIET})
    batch = fx.simulate_batch(sc, [sc.problem.initial])
    found |= _flat(batch.summaries[0])
    missing = sorted(found - documented)
    assert not missing, f"summary keys not documented in docs/simulation.md: {missing}"
    # the batch's keys are a single run's keys, under the same names
    assert set(batch.summaries[0]) - {"run"} <= set(summary(fx.simulate(sc)))


def test_one_naming_of_agents_in_every_output():
    # a hand-built team without names: 1-based labels in the result, its events, its message and
    # the summary; 0-based indices only in arrays (min_pair_agents)
    g = fx.Graph(2, [(0, 1)])
    loop = fx.ClosedLoop(plant=fx.PointMass(masses=1.0, n=2),
                         formation=fx.FormationLaw(graph=g, coupling=fx.QuadraticSpring(z_star=1.0, k=1.0), damping=0.0))
    res = fx.simulate(loop, fx.InitialState(positions=[[0, 0], [1.0, 0]], velocities=[[1, 0], [-1, 0]]), t_end=2.0)
    assert res.status == "collision" and res.agent_names == ["1", "2"]
    assert res.message.startswith("agents 1 and 2 met") and res.min_pair_agents == (0, 1)
    assert all(e["agents"] == ["1", "2"] for e in res.events)
    assert summary(res)["min_pair_agents"] == ["1", "2"]
    # a scenario without names: the same labels, and its files refer to agents by them
    assert fx.load_scenario("lattice-position").graph.names[:3] == ("1", "2", "3")


def test_slowest_mode_figure_labels_agents_by_name():
    from formatrix.linearization import predict_convergence
    from formatrix.plots import plot_slowest_mode

    sc = fx.load_scenario("four-robots")
    fig = plot_slowest_mode(predict_convergence(sc), name=sc.name)
    ax = fig.axes[0]
    assert ax.get_title().startswith("four-robots: slowest mode")
    assert [t.get_text() for t in ax.texts] == ["A", "B", "C", "D"]

"""The HTML report: valid HTML5, figures embedded, the paper's claims table."""

from __future__ import annotations

import base64
import html.parser
import os
import re

import numpy as np
import pytest

from formatrix import plots
from formatrix.exceptions import FormatrixTypeError, FormatrixValueError
from formatrix.report import Claim, ReportEntry, paper_claims, write_report
from formatrix.simulation import Result

VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source", "track", "wbr"}


class _Checker(html.parser.HTMLParser):
    """Collects tags, checks that they balance, and gathers <img> sources and table cells."""

    def __init__(self):
        super().__init__()
        self.stack, self.errors, self.imgs, self.th, self.td_classes, self.ids = [], [], [], [], [], []
        self._in_th = False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a)
        if tag == "td" and "class" in a:
            self.td_classes.append(a["class"])
        if "id" in a:
            self.ids.append(a["id"])
        if tag == "th":
            self._in_th = True
            self.th.append("")
        if tag not in VOID:
            self.stack.append(tag)

    def handle_startendtag(self, tag, attrs):
        self.handle_starttag(tag, attrs)
        if tag not in VOID:
            self.stack.pop()

    def handle_endtag(self, tag):
        if tag in VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"</{tag}> closes {self.stack[-1] if self.stack else 'nothing'}")
        else:
            self.stack.pop()
        if tag == "th":
            self._in_th = False

    def handle_data(self, data):
        if self._in_th:
            self.th[-1] += data


def _check(text):
    c = _Checker()
    c.feed(text)
    c.close()
    assert not c.errors, c.errors
    assert not c.stack, f"unclosed tags: {c.stack}"
    return c


@pytest.fixture(scope="module")
def report_entries(short_paper_results, tmp_path_factory):
    folder = tmp_path_factory.mktemp("figs")
    entries = []
    for name, result in short_paper_results.items():
        figs = []
        for stem, fig in (("distance_errors", plots.plot_distance_errors(result)), ("plane_t=1s", plots.plot_plane(result, 1.0))):
            p = folder / name / f"{stem}.png"
            p.parent.mkdir(exist_ok=True)
            fig.savefig(p, dpi=25)
            figs.append(str(p))
        entries.append(ReportEntry(name, f"Scenario {name}", f"{name} <short run>", figs, paper_claims(name, result),
                                   {"status": result.status, "t_end": float(result.t[-1]), "events": result.events,
                                    "solver": {"method": "DOP853"}, "missing": None},
                                   [("result.nc", f"{name}/result.nc")]))
    return entries


def test_report_is_valid_self_contained_html(report_entries, tmp_path):
    path = write_report(report_entries, tmp_path / "report.html", title="formatrix & the paper")
    assert path == str(tmp_path / "report.html")
    assert os.listdir(tmp_path) == ["report.html"]  # atomic: no temporary file left
    text = open(path, encoding="utf-8").read()
    assert text.startswith("<!DOCTYPE html>")
    c = _check(text)
    assert len(c.imgs) == 6
    for img in c.imgs:
        src = img["src"]
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
        assert img.get("alt")
    assert "formatrix &amp; the paper" in text
    assert "&lt;short run&gt;" in text and "<short run>" not in text  # text is escaped
    assert set(c.ids) >= {"paper-leader", "paper-position", "paper-position-no-omega"}
    for head in ("what the paper claims", "what formatrix measured", "holds?"):
        assert head in c.th
    n_claims = sum(len(e.claims) for e in report_entries)
    assert c.td_classes.count("holds") + c.td_classes.count("fails") >= n_claims
    assert 'href="paper-leader/result.nc"' in text
    assert "method DOP853" in text and ">missing<" not in text  # dicts flattened, None skipped


def test_claim_rows_per_scenario(short_paper_results):
    counts = {"paper-leader": 5, "paper-position": 6, "paper-position-no-omega": 3}
    for name, result in short_paper_results.items():
        rows = paper_claims(name, result)
        assert len(rows) == counts[name]
        for row in rows:
            assert isinstance(row, Claim) and row.scenario == name and isinstance(row.holds, bool)
            assert any(u in row.measured for u in (" m", " J", " N", " deg", " m/s", "before"))
    # 3 s is too short to settle: the convergence claims fail, honestly
    rows = {r.claim: r for r in paper_claims("paper-position", short_paper_results["paper-position"])}
    assert not rows["the desired topology is formed by t = 10 s"].holds
    assert "before 10 s" in rows["the desired topology is formed by t = 10 s"].measured
    assert paper_claims("some-other-run", short_paper_results["paper-leader"]) == []


def _perfect(result):
    """A synthetic run that meets every claim: time x 30 (0..90 s), errors, speeds and omega
    zeroed from 9 s on, V decreasing, pairs 1.2 m apart."""
    ds = result.dataset.copy(deep=True)
    ds = ds.assign_coords(time=ds["time"].values * 30.0)
    for name in ("position_error", "distance_errors", "omega", "velocities", "angle_error"):
        ds[name].values[ds.sizes["time"] // 10:] = 0.0
    ds["lyapunov"].values[:] = np.linspace(10.0, 0.0, ds.sizes["time"])
    ds["pair_distance_min"].values[:] = 1.2
    if "rho_margin" in ds:
        ds["rho_margin"].values[:] = 1.0
    return Result(ds)


def test_claims_hold_on_a_run_that_meets_them(position_result):
    rows = paper_claims("paper-position", _perfect(position_result))
    assert all(r.holds for r in rows), [r for r in rows if not r.holds]


def test_no_omega_claims(no_omega_result):
    rows = {r.claim.split(":")[0]: r for r in paper_claims("paper-position-no-omega", no_omega_result)}
    # initial condition: agents 4 and 5 are exactly 1.0 m apart at t = 0; accepted (>= 0.99 m)
    assert rows["collisions are avoided"].holds
    assert "1.000 m at t = 0 s" in rows["collisions are avoided"].measured
    assert rows["V_p never increases (Lyapunov stability)"].holds


def test_a_stopped_run_verifies_nothing(position_result):
    ds = position_result.dataset.copy(deep=True)
    ds.attrs["status"] = "collision"
    rows = paper_claims("paper-position", Result(_perfect(Result(ds)).dataset))
    assert rows and not any(r.holds for r in rows)
    assert all("run stopped" in r.measured for r in rows)


def test_bad_entries_are_errors(tmp_path):
    with pytest.raises(FormatrixTypeError, match="`holds` must be a bool"):
        Claim("s", "c", "m", "yes")
    with pytest.raises(FormatrixTypeError, match="Claim rows"):
        ReportEntry("a", "A", claims=["not a claim"])
    with pytest.raises(FormatrixValueError, match="pairs"):
        ReportEntry("a", "A", links=["x"])
    with pytest.raises(FormatrixValueError, match="named 'a'"):
        write_report([ReportEntry("a", "A"), ReportEntry("a", "B")], tmp_path / "r.html")
    with pytest.raises(FormatrixValueError, match="does not exist"):
        write_report([ReportEntry("a", "A", figures=[str(tmp_path / "none.png")])], tmp_path / "r.html")
    with pytest.raises(FormatrixValueError, match="expected one of"):
        write_report([ReportEntry("a", "A", figures=["x.pdf"])], tmp_path / "r.html")
    assert not (tmp_path / "r.html").exists()
    assert os.listdir(tmp_path) == []


def test_empty_report_is_still_valid(tmp_path):
    _check(open(write_report([], tmp_path / "empty.html"), encoding="utf-8").read())


# --- the scenario sections: parameters with units, one description, labelled summary, bond graph ----
class _Sections(html.parser.HTMLParser):
    """Per table class its rows (cell texts); every <p class="description">; <img> by figure class."""

    def __init__(self):
        super().__init__()
        self.tables, self.descriptions, self.figure_imgs, self.text = {}, [], {}, []
        self._table, self._row, self._cell, self._p, self._figure = None, None, None, False, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table":
            self._table = a.get("class", "")
            self.tables.setdefault(self._table, [])
        elif tag == "tr" and self._table is not None:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = ""
        elif tag == "p" and a.get("class") == "description":
            self._p = True
            self.descriptions.append("")
        elif tag == "figure":
            self._figure = a.get("class", "")
        elif tag == "img":
            self.figure_imgs.setdefault(self._figure, []).append(a["src"])

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append(self._cell.strip())
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None
        elif tag == "p":
            self._p = False
        elif tag == "figure":
            self._figure = None

    def handle_data(self, data):
        self.text.append(data)
        if self._cell is not None:
            self._cell += data
        if self._p:
            self.descriptions[-1] += data


@pytest.fixture(scope="module")
def scenario_page(short_paper_results, tmp_path_factory):
    from formatrix.analysis import summary
    from formatrix.bondgraph import write_formation_picture
    from formatrix.graph import Graph
    from formatrix.report import scenario_entry
    from formatrix.scenarios import load_scenario

    folder = tmp_path_factory.mktemp("page")
    picture = write_formation_picture(Graph(3, [(0, 1), (1, 2), (0, 2)]), folder / "bondgraph.png",
                                      [[0, 0], [1.5, 0], [0.75, 1.3]])
    entries = []
    for name, result in short_paper_results.items():
        sc = load_scenario(name)
        entries.append(scenario_entry(name, result, config=sc.config, summary=summary(result), bondgraph=picture,
                                      closed_loop=sc.problem.closed_loop, links=[("result.nc", f"{name}/result.nc")]))
    path = write_report(entries, folder / "report.html")
    text = open(path, encoding="utf-8").read()
    _check(text)
    page = _Sections()
    page.feed(text)
    return page, text, entries


def test_parameter_table_with_units(scenario_page):
    page, _, entries = scenario_page
    rows = page.tables["parameters"]
    assert rows[0] == ["group", "quantity", "value"]
    values = {}
    for row in rows[1:]:
        values.setdefault(row[1], set()).add(row[2])
    expect = {"barrier gain μ": "10 N", "damping b": "20 N s/m", "base mass": "1.5 kg", "sliding gain ρ": "50 N",
              "position gain K_Ps": "5 N/m", "position gain K_Ds": "10 N s/m", "leader gain K_Pa (on x̃', ỹ')": "20 N s/m",
              "leader gain K_Ia (on x̃, ỹ)": "20 N/m", "orientation gain K_P": "16 1/s²", "base inertia": "0.0216 kg m²",
              "path duration T (a* constant after it)": "50 s", "horizon t_end": "80 s"}
    for quantity, value in expect.items():
        assert value in values[quantity], (quantity, values.get(quantity))
    assert any("kg (all 6)" in v for v in values["translational mass M_i (base and wheels)"])
    assert values["boundary layer ε of the sliding term"] == {"0.1 (in the unit of λ = 2 Dᵀ Q ξ)"}
    # every value of a quantity with a physical unit carries it (rtol, P, counts: pure numbers, unit "1")
    from formatrix.report import PARAMETER_LABELS

    units = {q: u for _, q, u in PARAMETER_LABELS.values()}
    units.update({"translational mass M_i (base and wheels)": "kg", "rotational inertia I_i": "kg m²"})
    checked = 0
    for _, quantity, value in rows[1:]:
        unit = units.get(quantity)
        if unit not in (None, "1") and value != "from the target shape":
            assert value.endswith(unit) or f" {unit} (all " in value, (quantity, value, unit)
            checked += 1
    assert checked > 40
    assert len([r for r in rows if r[0] == "group"]) == len(entries)           # one table per scenario


def test_one_description_per_scenario(scenario_page):
    page, text, entries = scenario_page
    from formatrix.scenarios import load_scenario

    for e in entries:
        desc = load_scenario(e.name).description
        assert text.count(html.escape(desc)) == 1, e.name
        assert e.title == e.name
    assert len(page.descriptions) == len(entries)


def test_summary_has_labels_and_units_not_raw_keys(scenario_page):
    page, text, _ = scenario_page
    rows = page.tables["summary"]
    labels = {r[0]: r[1] for r in rows[1:] if len(r) == 2}
    assert labels["final largest distance error |z̃|"].endswith(" m")
    assert labels["smallest distance between two robots"].endswith(" m")
    assert labels["simulation wall time"].endswith(" s")
    assert "right-hand-side evaluations" in labels["solver"]
    visible = "".join(page.text)
    for raw in ("final_max_abs_distance_error", "min_pair_distance", "wall_time_s", "max_power_balance_residual",
                "lyapunov_max_increase", "final_leader_angle_error", "nfev", "base_mass", "KPs", "angle_deg",
                "paper_path"):
        assert raw not in visible, raw
    assert not any(re.fullmatch(r"[a-z0-9]+(_[a-z0-9]+)+", r[0]) for r in rows)     # no snake_case key shown


def test_bond_graph_is_embedded(scenario_page):
    page, text, entries = scenario_page
    imgs = page.figure_imgs["bondgraph"]
    assert len(imgs) == len(entries)
    assert all(src.startswith("data:image/png;base64,") for src in imgs)
    assert base64.b64decode(imgs[0].split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert 'href="bondgraph' not in text and "bondgraph.png" not in text


def test_every_scenario_key_and_summary_key_is_labelled(short_paper_results):
    from formatrix.analysis import summary
    from formatrix.report import PARAMETER_LABELS, SUMMARY_LABELS, _NOT_PARAMETERS
    from formatrix.scenarios.schema import SCHEMA

    for section, keys in SCHEMA.items():
        for key in keys:
            path = f"{section}.{key}" if section else key
            if (section == "" and key in _NOT_PARAMETERS or keys[key] == "table"
                    or section.split(".")[0] in ("events", "outputs") or section == "ecb.override"):
                continue
            label = path if section != "reference" else f"reference.{key}"
            assert label in PARAMETER_LABELS, label
    for result in short_paper_results.values():
        assert set(summary(result)) <= set(SUMMARY_LABELS)

"""The HTML report: valid HTML5, figures embedded, the paper's claims table."""

from __future__ import annotations

import base64
import html.parser
import os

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

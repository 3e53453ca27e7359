"""docs/tutorial.md works as written, and no file of the repository points outside it.

The tutorial's fenced blocks are run in order in a fresh folder: ``sh`` lines that start with
``formatrix`` through the CLI's ``main`` (the two install lines are the only others), ``toml``
blocks whose first line is ``# FILE`` written to FILE, ``python`` blocks executed. After
``formatrix new`` the horizon is cut from 20 s to 2 s and ``formatrix run`` writes no figures or
animation (the only changes, to keep the test fast: drawing is most of a short run's time); the
figures are drawn by the Python block's ``write_figures`` and by the prose's ``formatrix plot``.
The inline ``formatrix ... --...`` commands of the prose are run at the end.
"""

import pathlib
import re
import shlex

import formatrix as fx
from formatrix.cli import main

ROOT = pathlib.Path(__file__).resolve().parents[1]
TUTORIAL = ROOT / "docs" / "tutorial.md"
INSTALL = ("python -m venv .venv && . .venv/bin/activate", "pip install -e .")


def _blocks(text):
    return re.findall(r"^```(\w+)\n(.*?)^```", text, flags=re.S | re.M)


def _formatrix(line):
    args = shlex.split(line, comments=True)
    assert args[0] == "formatrix", line
    assert main(["--quiet", *args[1:]]) == 0, line


def test_the_tutorial_runs_as_written(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    text = TUTORIAL.read_text()
    ran = set()
    for lang, body in _blocks(text):
        ran.add(lang)
        if lang == "sh":
            for line in filter(None, (ln.strip() for ln in body.splitlines())):
                if line.startswith("formatrix "):
                    _formatrix(line)
                    if line.startswith("formatrix new my-team.toml"):
                        f = tmp_path / "my-team.toml"
                        assert "t_end = 20.0" in f.read_text()
                        f.write_text(f.read_text().replace("t_end = 20.0", "t_end = 2.0")
                                     .replace("figures = true", "figures = false")
                                     .replace("animation = true", "animation = false"))
                else:
                    assert shlex.split(line, comments=True) and line.split("  #")[0].strip() in INSTALL, line
        elif lang == "toml":
            name = body.splitlines()[0].lstrip("# ").strip()
            (tmp_path / name).write_text(body)
        elif lang == "python":
            exec(compile(body, str(TUTORIAL), "exec"), {"__name__": "tutorial"})
    assert ran == {"sh", "toml", "python"}
    for cmd in re.findall(r"`(formatrix [^`]+ --[^`]+)`", text):
        _formatrix(cmd)
    # what the tutorial says the outputs are
    assert (tmp_path / "report.html").stat().st_size > 0
    assert (tmp_path / "runs" / "my-team" / "summary.json").exists()
    assert (tmp_path / "redrawn" / "figures" / "leader_error.png").exists()
    assert (tmp_path / "softer.nc").exists() and (tmp_path / "softer-figures" / "x.png").exists()
    wide = fx.load_scenario(tmp_path / "wide.toml")
    assert wide.name == "wide" and wide.problem.closed_loop.formation.damping.tolist() == [10.0] * 5


# a path that leaves the repository: the old shared folder, absolute paths of a machine
_OUTSIDE = re.compile("|".join([r"\.\./" + "shared", r"\b" + "shared/" + "paper"] + ["/" + p + "/" for p in ("work", "home", "Users")]))


def test_no_file_points_outside_the_repository():
    files = [ROOT / "README.md", *ROOT.joinpath("docs").rglob("*.md")]
    for folder in ("src", "tests", "benchmarks"):
        files += [p for p in ROOT.joinpath(folder).rglob("*") if p.suffix in {".py", ".toml", ".md", ".txt", ".cfg"}]
    bad = [f"{p.relative_to(ROOT)}:{n}: {line.strip()}" for p in files if p.is_file()
           for n, line in enumerate(p.read_text(errors="replace").splitlines(), 1) if _OUTSIDE.search(line)]
    assert not bad, "\n".join(bad)
    # every relative markdown link resolves to a file inside the repository
    for p in [ROOT / "README.md", *ROOT.joinpath("docs").rglob("*.md")]:
        for target in re.findall(r"\]\(([^)#\s]+)\)", p.read_text()):
            if "://" in target or target.startswith("mailto:"):
                continue
            dest = (p.parent / target).resolve()
            assert dest.is_relative_to(ROOT) and dest.exists(), f"{p.relative_to(ROOT)} links to {target}"

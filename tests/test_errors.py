"""One test per row of docs/errors.md: the exception type and its exact message."""

import pathlib
import subprocess
import sys

import pytest

from formatrix.cli import main

import error_cases as ec


@pytest.fixture(scope="module")
def messages(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cycle")
    return tmp, dict(zip([c[0] for c in ec.CASES], ec.all_messages(tmp)))


def _documented():
    rows = {}
    for line in ec.DOC.read_text().splitlines():
        if line.startswith("| ") and not line.startswith("| bad input"):
            cells = [c.strip() for c in line.strip("|").split(" | ")]
            rows[cells[0]] = (cells[2].strip("`"), cells[3].replace("\\|", "|"))
    return rows


@pytest.mark.parametrize("case", ec.CASES, ids=[c[0] for c in ec.CASES])
def test_error_row(case, tmp_path):
    name, _, thunk, exc_type = case
    if thunk is None:
        thunk = ec.cycle_thunk(tmp_path)
    with pytest.raises(exc_type) as info:
        thunk()
    assert isinstance(info.value, (ValueError, TypeError))
    assert isinstance(info.value, ec.fx.FormatrixError)
    doc_type, doc_msg = _documented()[name]
    assert doc_type == exc_type.__name__
    assert str(info.value).replace(str(tmp_path), "<dir>") == doc_msg


def test_errors_doc_is_complete_and_current(messages):
    assert ec.DOC.read_text() == ec.render(list(messages[1].values()))


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "formatrix.cli", *args], capture_output=True, text=True, timeout=120)


def test_cli_bad_input_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "paper-leader"\n[ecb]\ndampin = 3.0\n')
    p = _cli("run", str(bad), "--out", str(tmp_path / "out"))
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("formatrix: error: ")
    assert "did you mean 'damping'" in lines[0]
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_cli_debug_shows_traceback(tmp_path):
    p = _cli("--debug", "show", "no-such-scenario")
    assert p.returncode != 0
    assert "Traceback" in p.stderr


def test_cli_refuses_non_empty_output_folder(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    keep = out / "mine.txt"
    keep.write_text("precious")
    # in-process: the same main() as `python -m formatrix.cli` (whose exit codes the tests above check)
    assert main(["run", "paper-leader", "--out", str(out), "--t-end", "0.5", "--no-animation"]) == 2
    assert "--force" in capsys.readouterr().err
    assert keep.read_text() == "precious"


def test_cli_usage_errors_exit_2(capsys):
    assert _cli("frobnicate").returncode == 2          # the process's exit status
    for argv, code in ((["run"], 2), (["--help"], 0)):  # argparse exits from main() itself
        with pytest.raises(SystemExit) as info:
            main(argv)
        assert info.value.code == code
    assert "reproduce" in capsys.readouterr().out


def test_no_eval_exec_or_pickle_in_the_package():
    src = pathlib.Path(ec.fx.__file__).parent
    for f in src.rglob("*.py"):
        text = f.read_text()
        for bad in ("eval(", "exec(", "import pickle", "pickle.load", "__import__(input"):
            assert bad not in text.replace("literal_eval(", ""), f"{bad} in {f}"

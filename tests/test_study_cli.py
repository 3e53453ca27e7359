"""``formatrix study`` end to end: a real ``dask scheduler`` and ``dask worker`` started as
subprocesses on localhost and reached with ``--scheduler``; the outputs; ``--report``."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys
import time
import tomllib

import pytest

from formatrix.cli import main

STUDY = """
name = "cli-study"
runs = 3
seed = 11
[scenario]
extends = "paper-leader"
[scenario.simulation]
t_end = 0.3
output_dt = 0.05
rtol = 1e-6
atol = 1e-8
[perturb]
positions = 0.2
[[vary]]
key = "ecb.mu"
loguniform = [5, 20]
[execution]
engine = "numpy"
chunk_size = 2
"""


def _env():
    env = dict(os.environ)
    src = str(pathlib.Path(__file__).resolve().parents[1] / "src")
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.fixture
def scheduler(tmp_path):
    dask = shutil.which("dask", path=os.path.dirname(sys.executable)) or shutil.which("dask")
    assert dask, "the `dask` command (package distributed) is not installed"
    sfile = tmp_path / "scheduler.json"
    common = dict(env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    procs = [subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sfile)], **common)]
    try:
        # started at once: the worker reads the scheduler's address from the file when it appears
        procs.append(subprocess.Popen([dask, "worker", "--scheduler-file", str(sfile), "--nthreads", "1",
                                       "--no-nanny", "--no-dashboard", "--host", "127.0.0.1", "--preload", "formatrix.studies"],
                                      **common))
        deadline = time.monotonic() + 60
        while not sfile.is_file() or not sfile.read_text().strip():
            assert time.monotonic() < deadline, "the dask scheduler did not start"
            time.sleep(0.1)
        yield json.loads(sfile.read_text())["address"]
    finally:
        for p in reversed(procs):                  # our two processes, by handle
            p.kill()
            p.wait(timeout=20)


def test_study_on_a_real_scheduler_writes_every_output(scheduler, tmp_path, capsys):
    spec = tmp_path / "s.toml"
    spec.write_text(STUDY)
    out = tmp_path / "out"
    # the command in this process (its imports, the study's scenario and the client in a third Python
    # process cost about 2-3 CPU-s); the scheduler and the worker are the subprocesses it reaches
    assert main(["study", str(spec), "--out", str(out), "--scheduler", scheduler, "--no-figures"]) == 0
    captured = capsys.readouterr()
    assert "3/3 runs" in captured.err and "runs/s" in captured.err and "ETA" in captured.err, captured.err
    assert "cli-study: 3 runs" in captured.out
    assert sorted(os.listdir(out / "runs")) == ["chunk-000000.parquet", "chunk-000001.parquet"]
    meta = json.loads((out / "study.json").read_text())
    assert meta["chunk_size"] == 2 and len(meta["hash"]) == 64 and "dask" in meta["versions"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["runs"] == 3 and sum(summary["counts"].values()) == 3
    assert set(summary["rates"]["stalled"]) == {"rate", "low", "high"}
    assert [f["runs"] for f in summary["per_factor"]["ecb.mu"]] == [1, 1, 1]
    assert "cli-study" in (out / "report.html").read_text()
    # rerunning resumes: nothing left to run
    assert main(["study", str(spec), "--out", str(out), "--scheduler", scheduler, "--no-figures"]) == 0
    assert "2 finished chunks kept, 0 run now" in capsys.readouterr().err


def test_report_redraws_from_the_table_alone(tmp_path, capsys):
    from formatrix.studies import run_chunk, study_from_dict
    from formatrix.studies.execute import _write_chunk

    st = study_from_dict(tomllib.loads(STUDY))
    out = tmp_path / "out"
    _write_chunk(out, 0, run_chunk(st, 0))          # a table with one chunk, nothing else
    assert main(["study", "--report", str(out)]) == 0
    assert "cli-study: 2 runs" in capsys.readouterr().out
    page = (out / "report.html").read_text()
    assert "data:image/png;base64," in page and "cli-study" in page
    for name in ("outcomes.png", "outcome_rate_vs_ecb.mu.png", "min_pair_distance.png", "convergence_time.png",
                 "gallery.png"):
        assert (out / "figures" / name).stat().st_size > 1000
    assert json.loads((out / "summary.json").read_text())["runs"] == 2


def test_usage_errors_and_help(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["study", "--help"])
    assert info.value.code == 0 and "--scheduler" in capsys.readouterr().out
    assert main(["study", "paper-leader-robustness"]) == 2            # no --out
    assert "--out" in capsys.readouterr().err
    assert main(["study", "no-such-study", "--out", str(tmp_path / "o")]) == 2
    assert "no study 'no-such-study'" in capsys.readouterr().err
    assert main(["study", "--report", str(tmp_path / "empty")]) == 2
    assert "no run table" in capsys.readouterr().err


"""The animation of the plane: written (GIF or MP4), subsampled, atomic."""

from __future__ import annotations

import os

import numpy as np
import pytest
from matplotlib import animation as mpl_animation
from PIL import Image

from formatrix import animation
from formatrix.exceptions import FormatrixValueError


def test_gif_is_written_with_the_expected_frames(leader_result, tmp_path):
    calls = []
    path = animation.write_animation(leader_result, tmp_path / "anim.gif", fps=10,
                                     progress=lambda done, total: calls.append((done, total)))
    assert path == str(tmp_path / "anim.gif")
    assert os.path.getsize(path) > 0
    assert os.listdir(tmp_path) == ["anim.gif"]  # atomic: no temporary file left
    n = animation.frame_indices(leader_result.t, fps=10).size
    with Image.open(path) as im:
        assert im.n_frames == n
        assert im.size[0] % 2 == 0 and im.size[1] % 2 == 0
    assert calls == [(k, n) for k in range(1, n + 1)]


def test_extension_is_chosen_by_the_writer_available(position_result, tmp_path, monkeypatch):
    monkeypatch.setattr(mpl_animation.writers, "is_available", lambda name: False)
    path = animation.write_animation(position_result, tmp_path / "movie.mp4", fps=4, duration=1.0)
    assert path == str(tmp_path / "movie.gif")
    path = animation.write_animation(position_result, tmp_path / "plain", fps=4, duration=1.0)
    assert path == str(tmp_path / "plain.gif")
    assert sorted(os.listdir(tmp_path)) == ["movie.gif", "plain.gif"]


def test_default_path_without_extension(no_omega_result, tmp_path):
    path = animation.write_animation(no_omega_result, tmp_path / "animation", fps=4, duration=1.0)
    want = ".mp4" if mpl_animation.writers.is_available("ffmpeg") else ".gif"
    assert path == str(tmp_path / "animation") + want and os.path.getsize(path) > 0


def test_a_failed_write_leaves_nothing(leader_result, tmp_path):
    def boom(done, total):
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        animation.write_animation(leader_result, tmp_path / "anim.gif", fps=10, progress=boom)
    assert os.listdir(tmp_path) == []


def test_frame_indices_subsample_evenly():
    t = np.linspace(0.0, 80.0, 4001)
    idx = animation.frame_indices(t)
    assert idx.size == 201                       # 80 s at 4x real time: 20 s of video at 10 frames/s
    assert idx[0] == 0 and idx[-1] == t.size - 1 and np.all(np.diff(idx) > 0)
    assert np.allclose(np.diff(t[idx]), 80.0 / (idx.size - 1), atol=0.03)
    assert animation.frame_indices(np.linspace(0, 3, 61), fps=40).size == 61  # never more than the samples
    assert animation.frame_indices(t, fps=40, speed=1).size == animation.MAX_FRAMES


def test_default_speed_is_real_time_or_stated(leader_result, tmp_path):
    assert animation.playback_speed(15.0) == 1 and animation.playback_speed(80.0) == 4
    assert animation.playback_speed(21.0) == 2 and animation.playback_speed(80.0, 8.0) == 8.0
    span = float(leader_result.t[-1] - leader_result.t[0])
    path = animation.write_animation(leader_result, tmp_path / "a.gif", speed=2.0)
    with Image.open(path) as im:
        frames = im.n_frames
        ms = sum(im.info["duration"] for _ in _each(im))
    # the frames play the run at the stated speed: (frames - 1) intervals cover span / 2 s of video
    assert ms * (frames - 1) / frames == pytest.approx(1000 * span / 2.0, rel=0.05)
    with pytest.raises(FormatrixValueError, match="`speed`"):
        animation.playback_speed(10.0, 0.0)
    with pytest.raises(FormatrixValueError, match="not both"):
        animation.write_animation(leader_result, tmp_path / "b.gif", speed=2.0, duration=3.0)


def _each(im):
    for k in range(im.n_frames):
        im.seek(k)
        yield k


def test_bad_arguments(leader_result, tmp_path):
    with pytest.raises(FormatrixValueError, match=".mp4 or .gif"):
        animation.write_animation(leader_result, tmp_path / "a.avi")
    with pytest.raises(FormatrixValueError, match="`fps`"):
        animation.write_animation(leader_result, tmp_path / "a.gif", fps=0)
    with pytest.raises(FormatrixValueError, match="`duration`"):
        animation.frame_indices(leader_result.t, duration=-1.0)
    assert os.listdir(tmp_path) == []


def test_plot_command_uses_the_runs_animation_settings(leader_result, tmp_path):
    import json

    import formatrix as fx
    from formatrix.cli import main

    ds = leader_result.dataset.copy()
    cfg = json.loads(ds.attrs["config"])
    cfg["outputs"] = {**cfg.get("outputs", {}), "animation_speed": 3.0, "animation_fps": 5, "animation_dpi": 30}
    ds.attrs["config"] = json.dumps(cfg)
    path = fx.Result(ds).save(tmp_path / "r.nc")
    assert main(["--quiet", "plot", str(path), "--out", str(tmp_path / "p"), "--animation"]) == 0
    gif = next((tmp_path / "p").glob("animation.*"))
    if gif.suffix == ".gif":
        with Image.open(gif) as im:
            span = float(leader_result.t[-1] - leader_result.t[0])
            assert im.n_frames == round(span / 3.0 * 5) + 1 and im.info["duration"] == 200

"""An animation of the plane: the drawing of :func:`formatrix.plots.plot_plane`, per frame (for a
team in space the 3D view with its projections of :func:`formatrix.plots3d.plot_space`).

Small by default: 10 frames per second at 60 dpi, real time for runs up to 20 s and a stated
speed factor beyond ("4x real time" in the title of the paper's 80 s runs); a GIF of a few hundred
kB. ``[outputs]`` ``animation_fps``, ``animation_speed`` and ``animation_dpi`` (or the arguments of
:func:`write_animation`) change it.

MP4 through matplotlib's ``FFMpegWriter`` when ffmpeg is available, otherwise an animated
GIF through ``PillowWriter`` (pillow is a dependency). The artists are built once and moved
each frame (``set_data``, ``set_offsets``, ``set_segments``); the layout is computed once.
"""

from __future__ import annotations

import math
import os

import matplotlib
import numpy as np
from matplotlib import animation as _mpl_animation

from ._io import atomic_path
from .exceptions import FormatrixValueError
from .plots import _STYLE, _plane_figure, _plane_title

__all__ = ["write_animation", "frame_indices", "playback_speed", "speed_text", "MAX_FRAMES", "FPS", "DPI", "MAX_VIDEO"]

#: Upper bound on the number of frames of one animation.
MAX_FRAMES = 400
#: Default frames per second [1/s], resolution [dots per inch] and longest default video [s]: an
#: 80 s run plays in 20 s at 4x real time, 200 frames of 510 x 266 pixels, a GIF of about 470 kB.
FPS, DPI, MAX_VIDEO = 10.0, 60, 20.0
#: The playback speeds chosen by default (simulated seconds per second of video): the first that
#: keeps the video within :data:`MAX_VIDEO`.
SPEEDS = (1, 2, 4, 5, 10, 20, 50, 100, 200, 500, 1000)

_EXTENSIONS = (".mp4", ".gif")


def playback_speed(span: float, speed: float | None = None) -> float:
    """The playback speed (simulated s per s of video) of a run lasting ``span`` [s]: ``speed`` when
    given, else real time (1) when the run fits in :data:`MAX_VIDEO`, else the first of
    :data:`SPEEDS` that makes it fit.

    >>> playback_speed(20.0), playback_speed(80.0), playback_speed(80.0, 2.0), playback_speed(600.0)
    (1, 4, 2.0, 50)
    """
    if speed is not None:
        if isinstance(speed, bool) or not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0):
            raise FormatrixValueError(f"`speed` must be > 0 (simulated seconds per second of video), got {speed!r}")
        return speed
    return next((s for s in SPEEDS if span / s <= MAX_VIDEO), span / MAX_VIDEO)


def speed_text(speed: float) -> str:
    """How the title states the playback speed.

    >>> speed_text(1), speed_text(4), speed_text(0.5)
    ('real time', '4x real time', '0.5x real time')
    """
    return "real time" if speed == 1 else f"{speed:g}x real time"


def frame_indices(t, *, fps: float = FPS, speed: float | None = None, duration: float | None = None) -> np.ndarray:
    """Sample indices of the frames: evenly spaced in time, at most :data:`MAX_FRAMES`,
    never more than the samples, for a video of the run at ``speed`` (:func:`playback_speed`;
    or lasting ``duration`` [s]) at ``fps`` [1/s].

    >>> frame_indices(np.linspace(0, 80, 4001)).size      # 80 s at 4x: 20 s of video at 10 frames/s
    201
    >>> frame_indices(np.linspace(0, 3, 61), fps=10).tolist()[:3]
    [0, 2, 4]
    """
    t = np.asarray(t, dtype=float)
    n = _frame_count(t.size, _video_length(t, speed, duration), fps)
    want = np.linspace(t[0], t[-1], n)
    idx = np.clip(np.searchsorted(t, want), 0, t.size - 1)
    prev = np.clip(idx - 1, 0, t.size - 1)
    idx = np.where(np.abs(t[prev] - want) < np.abs(t[idx] - want), prev, idx)
    return np.unique(idx)


def _centiseconds(fps: float) -> int:
    """The frame interval in hundredths of a second (what a GIF stores), at least 2."""
    return max(2, round(100.0 / fps))


def _frame_count(samples: int, length: float, fps: float) -> int:
    """Frames for ``length`` [s] of video: one per frame interval (whole centiseconds, so that a
    GIF plays at the stated speed) plus the first, at most :data:`MAX_FRAMES` and the samples."""
    return int(max(1, min(MAX_FRAMES, samples, round(100.0 * length / _centiseconds(fps)) + 1)))


def _video_length(t, speed, duration) -> float:
    """The video's length [s]: the run's span at ``speed``, or ``duration``."""
    span = float(t[-1] - t[0])
    if duration is not None:
        if speed is not None:
            raise FormatrixValueError("give `speed` or `duration` of the animation, not both")
        if not (duration > 0):
            raise FormatrixValueError(f"`duration` must be > 0 s, got {duration!r}")
        return float(duration)
    return max(span, 1e-9) / playback_speed(span, speed)


def _choose(path: str) -> tuple[str, str]:
    """The path actually written and the writer name ("ffmpeg" or "pillow")."""
    root, ext = os.path.splitext(os.fspath(path))
    ext = ext.lower()
    if ext and ext not in _EXTENSIONS:
        raise FormatrixValueError(f"an animation is written as .mp4 or .gif (or give no extension), got {ext!r}")
    has_ffmpeg = _mpl_animation.writers.is_available("ffmpeg")
    if ext == ".gif":
        return root + ".gif", "pillow"
    if has_ffmpeg:
        return root + ".mp4", "ffmpeg"
    return root + ".gif", "pillow"


class _Frames:
    """Renders frames by blitting: the static plane (axes, legend, reference path) is
    drawn once; each frame restores it and draws only the moving artists."""

    def __init__(self, fig, ax, plane, title):
        self.fig, self.ax, self.plane, self.title = fig, ax, plane, title
        self.moving = sorted(plane.moving_artists() + [title], key=lambda a: a.get_zorder())
        for a in self.moving:
            a.set_animated(True)
        canvas = fig.canvas
        canvas.draw()
        self.background = canvas.copy_from_bbox(fig.bbox)

    def render(self) -> memoryview:
        canvas = self.fig.canvas
        canvas.restore_region(self.background)
        renderer = canvas.get_renderer()
        for a in self.moving:
            a.draw(renderer)
        return canvas.buffer_rgba()


def _no_savefig_options(options: dict) -> None:
    """The blitting writers render frames themselves: savefig options would be ignored, so refuse them."""
    if options:
        raise TypeError(f"grab_frame() renders the frame itself and takes no savefig options, got {sorted(options)}")


class _BlitPillowWriter(_mpl_animation.PillowWriter):
    """PillowWriter fed from :class:`_Frames` instead of a full savefig per frame."""

    frames: _Frames | None = None

    def grab_frame(self, **savefig_kwargs):
        from PIL import Image

        _no_savefig_options(savefig_kwargs)
        buf = self.frames.render()
        im = Image.frombuffer("RGBA", self.frame_size, buf, "raw", "RGBA", 0, 1).convert("RGB")
        # GIF needs <= 256 colours: the first frame's fast octree palette (median cut is 7x slower)
        # for every frame, undithered, so that pillow stores each frame as its change from the last
        # (a palette per frame made every frame whole: 3x the file size)
        if not self._frames:
            self._frames.append(im.quantize(256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE))
        else:
            self._frames.append(im.quantize(palette=self._frames[0], dither=Image.Dither.NONE))


class _BlitFFMpegWriter(_mpl_animation.FFMpegWriter):
    """FFMpegWriter (raw RGBA frames on its pipe) fed from :class:`_Frames`."""

    frames: _Frames | None = None

    def grab_frame(self, **savefig_kwargs):
        _no_savefig_options(savefig_kwargs)
        self._proc.stdin.write(bytes(self.frames.render()))


def _even_size(fig, dpi):
    """Give the figure whole, even pixel dimensions at ``dpi`` (what video codecs want)."""
    w, h = fig.get_size_inches()
    fig.set_size_inches(2 * round(w * dpi / 2) / dpi, 2 * round(h * dpi / 2) / dpi)


def write_animation(result, path, *, fps: float = FPS, speed: float | None = None, duration: float | None = None,
                    dpi: int = DPI, progress=None) -> str:
    """Write an animation of the plane of ``result``; returns the path actually written.

    The title states the playback speed ("real time", "4x real time"); the frames are spaced so
    that the video plays the run at that speed.

    Parameters
    ----------
    result : Result
    path : str or path-like
        Target file. ``.mp4`` needs ffmpeg; without it (or with no extension given) the
        extension is chosen for the writer available: ``.mp4`` (ffmpeg) or ``.gif`` (pillow).
    fps : float [1/s]
        Frames per second of the video (default 10; fewer when the run has fewer samples).
    speed : float, optional
        Simulated seconds per second of video; default :func:`playback_speed`: real time for
        runs up to 20 s, else 2x, 4x, 5x, 10x, ... so that the video lasts at most 20 s.
    duration : float [s], optional
        The video's length instead of ``speed`` (the speed is then the run's span / duration).
    dpi : int
        Resolution of the frames (default 60: 510 x 266 pixels for the paper's runs).
    progress : callable ``(done, total)``, optional
        Called after each frame.

    The file is written atomically (a temporary file, then a rename).
    """
    if isinstance(fps, bool) or not (isinstance(fps, (int, float)) and fps > 0):
        raise FormatrixValueError(f"`fps` must be > 0 frames/s, got {fps!r}")
    if isinstance(dpi, bool) or not (isinstance(dpi, (int, float)) and dpi > 0):
        raise FormatrixValueError(f"`dpi` must be > 0, got {dpi!r}")
    out, writer_name = _choose(path)
    t = result.t
    spatial = result.positions.shape[2] == 3
    if spatial:
        from .plots3d import _space_figure, space_title
    title_of = space_title if spatial else _plane_title
    frames = frame_indices(t, fps=fps, speed=speed, duration=duration)
    length = _video_length(t, speed, duration)
    if frames.size > 1:
        # the frames play the run at the stated speed: whole centiseconds per frame (a GIF's unit)
        fps = 100.0 / max(2, round(100.0 * length / (frames.size - 1)))
    shown = speed_text(round(float(t[-1] - t[0]) / length, 3) if duration is not None else playback_speed(
        float(t[-1] - t[0]), speed))
    with matplotlib.rc_context(_STYLE):
        if spatial:
            fig, ax, title, plane = _space_figure(result)
        else:
            fig, ax, plane = _plane_figure(result)
        fig.set_dpi(dpi)
        _even_size(fig, dpi)
        plane.update(int(frames[-1]))  # the last frame's title and labels fix the layout
        if spatial:
            title.set_text(f"{title_of(result, t[frames[-1]], '.1f')} ({shown})")
        else:
            title = ax.set_title(f"{title_of(result, t[frames[-1]], '.1f')} ({shown})")
        fig.canvas.draw()
        fig.set_layout_engine("none")
        if writer_name == "ffmpeg":
            writer = _BlitFFMpegWriter(fps=fps, metadata={"title": f"{result.dataset.attrs.get('name', 'run')}: "
                                                               + ("the team in space" if spatial else "the plane")})
        else:
            writer = _BlitPillowWriter(fps=fps)
        with atomic_path(out, suffix=os.path.splitext(out)[1]) as tmp:
            with writer.saving(fig, tmp, dpi):
                writer.frames = _Frames(fig, ax, plane, title)
                for done, k in enumerate(frames, start=1):
                    plane.update(int(k))
                    title.set_text(f"{title_of(result, t[k], '.1f')} ({shown})")
                    writer.grab_frame()
                    if progress is not None:
                        progress(done, len(frames))
    return out

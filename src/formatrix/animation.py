"""An animation of the plane: the drawing of :func:`formatrix.plots.plot_plane`, per frame (for a
team in space the 3D view with its projections of :func:`formatrix.plots3d.plot_space`).

MP4 through matplotlib's ``FFMpegWriter`` when ffmpeg is available, otherwise an animated
GIF through ``PillowWriter`` (pillow is a dependency). The artists are built once and moved
each frame (``set_data``, ``set_offsets``, ``set_segments``); the layout is computed once.
"""

from __future__ import annotations

import os

import matplotlib
import numpy as np
from matplotlib import animation as _mpl_animation

from ._io import atomic_path
from .exceptions import FormatrixValueError
from .plots import _STYLE, _plane_figure, _plane_title

__all__ = ["write_animation", "frame_indices", "MAX_FRAMES"]

#: Upper bound on the number of frames of one animation.
MAX_FRAMES = 400
#: Video length [s] aimed at when ``duration`` is not given: the run's span / 4, clipped.
TARGET_DURATION = (15.0, 25.0)

_EXTENSIONS = (".mp4", ".gif")


def frame_indices(t, *, fps: float = 20.0, duration: float | None = None) -> np.ndarray:
    """Sample indices of the frames: evenly spaced in time, at most :data:`MAX_FRAMES`,
    never more than the samples, for ``duration`` [s] of video at ``fps`` [1/s]
    (default duration: the run's span / 4, clipped to 15..25 s).

    >>> frame_indices(np.linspace(0, 80, 4001)).size
    400
    >>> frame_indices(np.linspace(0, 3, 61), fps=10).tolist()[:3]
    [0, 1, 2]
    """
    t = np.asarray(t, dtype=float)
    if duration is None:
        duration = float(np.clip((t[-1] - t[0]) / 4.0, *TARGET_DURATION))
    if not (duration > 0):
        raise FormatrixValueError(f"`duration` must be > 0 s, got {duration!r}")
    n = int(max(1, min(MAX_FRAMES, t.size, round(fps * duration))))
    want = np.linspace(t[0], t[-1], n)
    idx = np.clip(np.searchsorted(t, want), 0, t.size - 1)
    prev = np.clip(idx - 1, 0, t.size - 1)
    idx = np.where(np.abs(t[prev] - want) < np.abs(t[idx] - want), prev, idx)
    return np.unique(idx)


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
        # a fast octree palette per frame: GIF needs <= 256 colours, median cut is 7x slower
        self._frames.append(im.quantize(256, method=Image.Quantize.FASTOCTREE))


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


def write_animation(result, path, *, fps: float = 20.0, duration: float | None = None, dpi: int = 80,
                    progress=None) -> str:
    """Write an animation of the plane of ``result``; returns the path actually written.

    Parameters
    ----------
    result : Result
    path : str or path-like
        Target file. ``.mp4`` needs ffmpeg; without it (or with no extension given) the
        extension is chosen for the writer available: ``.mp4`` (ffmpeg) or ``.gif`` (pillow).
    fps : float [1/s]
        Frames per second of the video.
    duration : float [s], optional
        Length of the video; default: the run's span / 4, clipped to 15..25 s. Frames are
        subsampled from the run (at most 400, never more than the run's samples), so a
        short run gives a shorter video.
    dpi : int
        Resolution of the frames.
    progress : callable ``(done, total)``, optional
        Called after each frame.

    The file is written atomically (a temporary file, then a rename).
    """
    if isinstance(fps, bool) or not (isinstance(fps, (int, float)) and fps > 0):
        raise FormatrixValueError(f"`fps` must be > 0 frames/s, got {fps!r}")
    if isinstance(dpi, bool) or not (isinstance(dpi, (int, float)) and dpi > 0):
        raise FormatrixValueError(f"`dpi` must be > 0, got {dpi!r}")
    out, writer_name = _choose(path)
    frames = frame_indices(result.t, fps=fps, duration=duration)
    t = result.t
    spatial = result.positions.shape[2] == 3
    if spatial:
        from .plots3d import _space_figure, space_title
    title_of = space_title if spatial else _plane_title
    with matplotlib.rc_context(_STYLE):
        if spatial:
            fig, ax, title, plane = _space_figure(result)
        else:
            fig, ax, plane = _plane_figure(result)
        fig.set_dpi(dpi)
        _even_size(fig, dpi)
        plane.update(int(frames[-1]))  # the last frame's title and labels fix the layout
        if spatial:
            title.set_text(title_of(result, t[frames[-1]], ".1f"))
        else:
            title = ax.set_title(title_of(result, t[frames[-1]], ".1f"))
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
                    title.set_text(title_of(result, t[k], ".1f"))
                    writer.grab_frame()
                    if progress is not None:
                        progress(done, len(frames))
    return out

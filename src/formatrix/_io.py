"""Atomic file output: write to a temporary file in the target folder, then rename.

A reader never sees a half-written file, and a failed write leaves what was there before.
"""

from __future__ import annotations

import contextlib
import os
import tempfile


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path, suffix: str = ""):
    """Yield a temporary path next to ``path``; on success it replaces ``path``.

    >>> import pathlib, tempfile as tf
    >>> target = pathlib.Path(tf.mkdtemp()) / "a.txt"
    >>> with atomic_path(target) as tmp:
    ...     _ = open(tmp, "w").write("hello")
    >>> target.read_text()
    'hello'
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix or os.path.splitext(path)[1], dir=folder)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_text(path, text: str) -> str:
    """Write text atomically (UTF-8); returns the path."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
    return os.fspath(path)


def write_bytes(path, data: bytes) -> str:
    """Write bytes atomically; returns the path."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
    return os.fspath(path)


#: The list of files formatrix wrote into an output folder (relative paths), kept in the folder.
MANIFEST = ".formatrix-outputs.json"

#: What formatrix writes into an output folder, for folders without a manifest (older ones).
KNOWN_OUTPUTS = ("result.nc", "summary.json", "report.html", "animation.gif", "animation.mp4", "figures/*.png",
                 "bondgraph/*", "*/result.nc", "*/summary.json", "*/animation.gif", "*/animation.mp4",
                 "*/figures/*.png", "*/bondgraph/*")


class OutputFolder:
    """A command's output folder, replaced as a whole.

    Outputs are written under :attr:`staging`, a hidden folder inside the target; on
    :meth:`commit` (the end of a ``with`` block without an exception) the outputs formatrix wrote
    there before (listed in the folder's :data:`MANIFEST`, or matching :data:`KNOWN_OUTPUTS` when
    there is no manifest) are removed, the new ones moved in, and the manifest rewritten. Files
    formatrix did not write are left untouched; if the command fails, the folder keeps what it had.

    >>> import pathlib, tempfile as tf
    >>> root = pathlib.Path(tf.mkdtemp()) / "out"
    >>> with OutputFolder(root) as o:
    ...     _ = write_text(os.path.join(o.staging, "summary.json"), "{}")
    >>> sorted(p.name for p in root.iterdir())
    ['.formatrix-outputs.json', 'summary.json']
    """

    def __init__(self, path):
        self.path = os.path.abspath(os.fspath(path))
        os.makedirs(self.path, exist_ok=True)
        self.staging = tempfile.mkdtemp(prefix=".formatrix-staging-", dir=self.path)

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        if kind is None:
            self.commit()
        else:
            self.discard()
        return False

    def final(self, path) -> str:
        """Where a file written under the staging folder lands after the commit."""
        return os.path.join(self.path, os.path.relpath(os.fspath(path), self.staging))

    def _previous(self) -> list[str]:
        import glob
        import json

        manifest = os.path.join(self.path, MANIFEST)
        if os.path.exists(manifest):
            with open(manifest, encoding="utf-8") as fh:
                return [p for p in json.load(fh).get("files", []) if isinstance(p, str)]
        found = []
        for pattern in KNOWN_OUTPUTS:
            found += [os.path.relpath(p, self.path) for p in glob.glob(os.path.join(self.path, pattern))
                      if os.path.isfile(p) and not os.path.relpath(p, self.path).startswith(".")]
        return found

    def commit(self) -> list[str]:
        """Swap the staged outputs in; returns their paths relative to the folder."""
        import json
        import shutil

        new = sorted(os.path.relpath(os.path.join(d, f), self.staging)
                     for d, _, files in os.walk(self.staging) for f in files)
        emptied = set()
        for rel in set(self._previous()) | set(new):
            target = os.path.abspath(os.path.join(self.path, rel))
            inside = os.path.commonpath([self.path, target]) == self.path
            if inside and os.path.isfile(target):
                os.unlink(target)
                emptied.add(os.path.dirname(target))
        for rel in new:
            target = os.path.join(self.path, rel)
            os.makedirs(os.path.dirname(target), exist_ok=True)
            os.replace(os.path.join(self.staging, rel), target)
        # folders that the old outputs alone filled go too (never the target itself)
        for d in sorted(emptied, key=len, reverse=True):
            while d != self.path and os.path.isdir(d) and not os.listdir(d):
                os.rmdir(d)
                d = os.path.dirname(d)
        shutil.rmtree(self.staging, ignore_errors=True)
        write_text(os.path.join(self.path, MANIFEST), json.dumps({"files": new}, indent=1) + "\n")
        return new

    def discard(self) -> None:
        """Drop the staged outputs; the folder keeps what it had."""
        import shutil

        shutil.rmtree(self.staging, ignore_errors=True)

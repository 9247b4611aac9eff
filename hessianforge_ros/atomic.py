"""Atomic file output: write to a temporary name in the target folder, then rename into place.

A reader (or a crash) never sees a half-written file: either the old file or the complete new one.
A failed write (a full or read-only disk) leaves the old file as it was and raises the OSError that
says why.
"""
from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path


def _umask() -> int:
    """The process's file-creation mask, read without changing it (os.umask would, for every
    thread at once); 0o022 where /proc does not tell."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


@contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path next to ``path``; on success it replaces ``path``, on error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial" + path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb") as written:  # on disk before it takes the old file's place
            os.fsync(written.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # as an ordinary new file (mkstemp makes it 0600)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: str | Path, text: str) -> None:
    write_bytes(path, text.encode())


def save_png(fig, path: str | Path, dpi: float | None = None) -> None:
    """Write the matplotlib figure ``fig`` to ``path`` as a PNG (at ``dpi``, else the figure's own),
    atomically, and close it, written or not."""
    import matplotlib.pyplot as plt  # only the callers that draw need matplotlib
    try:
        with atomic_path(path) as temporary:
            fig.savefig(temporary, format="png", dpi=dpi)
    finally:
        plt.close(fig)


class _Recording:
    """A binary file that remembers the OSError of a failed write (a writer that wraps it in an
    error of its own, as torch.save does, loses the reason)."""

    def __init__(self, handle):
        self.handle, self.error = handle, None

    def write(self, data) -> int:
        try:
            return self.handle.write(data)
        except OSError as exc:
            self.error = exc
            raise

    def flush(self) -> None:
        self.handle.flush()


def write_with(path: str | Path, write) -> None:
    """Atomically write ``path`` by calling ``write(file)`` with a binary file object; a failed
    write raises its OSError (ENOSPC, EROFS, ...), whatever ``write`` made of it."""
    with atomic_path(path) as tmp, open(tmp, "wb") as handle:
        recording = _Recording(handle)
        try:
            write(recording)
            handle.flush()
        except Exception:
            error = recording.error
            if error is not None:  # the reason, naming the file the caller asked for
                raise OSError(error.errno, error.strerror, str(path)) from None
            raise


def export_mesh(mesh, path: str | Path) -> None:
    """Save a trimesh mesh atomically; the format follows the file extension (.ply, .obj, ...)."""
    path = Path(path)
    write_with(path, lambda handle: mesh.export(handle, file_type=path.suffix.lstrip(".") or "ply"))

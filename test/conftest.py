import os
import subprocess
import sys
from pathlib import Path

import pytest

# the package imports from the repository root (the tests run from a checkout, built or not)
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


@pytest.fixture
def disk(tmp_path):
    """A 256 MB file system of the test's own (tmpfs), to fill or make read-only; skipped where
    mounting is not allowed."""
    mount = tmp_path / "disk"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256m", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({made.stderr.strip() or made.returncode})")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def remount(mount: Path, mode: str) -> None:
    """``mode``: "ro" or "rw"."""
    done = subprocess.run(["mount", "-o", f"remount,{mode}", str(mount)], capture_output=True, text=True)
    if done.returncode != 0:
        raise OSError(f"cannot remount {mount} {mode}: {done.stderr.strip()}")


def fill_disk(mount: Path, room: int) -> None:
    """Fill the file system of ``mount`` but for ``room`` bytes (a file named filler)."""
    stat = os.statvfs(mount)
    with open(mount / "filler", "ab") as handle:
        handle.write(b"\0" * max(0, stat.f_bavail * stat.f_frsize - room))

"""Atomic file output: the old file survives any failed write, and the reason is the OSError."""
import errno
import os
import stat

import numpy as np
import pytest
import torch
import trimesh

from conftest import fill_disk, remount
from hessianforge_ros import atomic


def _leftovers(folder):
    return [p.name for p in folder.iterdir() if ".partial" in p.name]


def test_a_failing_writer_leaves_the_old_file_and_no_partial_file(tmp_path):
    target = tmp_path / "map.pt"
    target.write_bytes(b"old")

    def half_then_fail(handle):
        handle.write(b"new, half")
        raise RuntimeError("the writer broke")

    with pytest.raises(RuntimeError, match="the writer broke"):
        atomic.write_with(target, half_then_fail)
    assert target.read_bytes() == b"old" and not _leftovers(tmp_path)
    atomic.write_with(target, lambda handle: handle.write(b"new"))
    assert target.read_bytes() == b"new"
    atomic.write_with(tmp_path / "made" / "anew.bin", lambda handle: handle.write(b"x"))  # folders made
    assert (tmp_path / "made" / "anew.bin").read_bytes() == b"x"
    umask = os.umask(0o022)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask  # readable as any new file, not 0600


def test_full_and_read_only_disks_raise_their_reason_and_keep_the_old_files(disk):
    state = {"features": torch.zeros(2_000_000)}  # 8 MB
    mesh = trimesh.creation.icosphere(subdivisions=6)
    for name in ("map.pt", "mesh.ply"):
        (disk / name).write_bytes(b"old")
    fill_disk(disk, 64 * 1024)
    # torch.save itself reports a full disk as "enforce fail ... unexpected pos"
    with pytest.raises(OSError) as full:
        atomic.write_with(disk / "map.pt", lambda handle: torch.save(state, handle))
    assert full.value.errno == errno.ENOSPC
    with pytest.raises(OSError) as full:
        atomic.export_mesh(mesh, disk / "mesh.ply")
    assert full.value.errno == errno.ENOSPC
    (disk / "filler").unlink()
    remount(disk, "ro")
    try:
        with pytest.raises(OSError) as read_only:
            atomic.write_with(disk / "map.pt", lambda handle: torch.save(state, handle))
        assert read_only.value.errno == errno.EROFS
    finally:
        remount(disk, "rw")
    assert (disk / "map.pt").read_bytes() == (disk / "mesh.ply").read_bytes() == b"old"
    assert not _leftovers(disk)
    atomic.write_with(disk / "map.pt", lambda handle: torch.save(state, handle))
    np.testing.assert_array_equal(torch.load(disk / "map.pt", weights_only=True)["features"].numpy(), 0.0)


def test_a_figure_is_written_whole_and_closed_even_when_the_write_fails(tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 1))
    ax.plot([0, 1], [0, 1])
    atomic.save_png(fig, tmp_path / "plots" / "a.png", dpi=50)
    assert (tmp_path / "plots" / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not plt.fignum_exists(fig.number) and not _leftovers(tmp_path / "plots")

    (tmp_path / "plots" / "b.png").write_bytes(b"old")
    fig, _ = plt.subplots()
    fig.savefig = lambda *args, **kwargs: (_ for _ in ()).throw(RuntimeError("cannot draw"))
    with pytest.raises(RuntimeError, match="cannot draw"):
        atomic.save_png(fig, tmp_path / "plots" / "b.png")
    assert (tmp_path / "plots" / "b.png").read_bytes() == b"old"
    assert not plt.fignum_exists(fig.number) and not _leftovers(tmp_path / "plots")

"""KITTI layout: write -> read round trips, input validation, and the real KITTI 00 scans."""
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from hessianforge_ros.datasets.kitti import (
    Frame,
    KittiFormatError,
    KittiSequence,
    read_poses_kitti,
    write_kitti_sequence,
    write_poses_kitti,
)

REAL_KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti00_frames0-5"


def _pose(rng):
    pose = np.eye(4)
    pose[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    pose[:3, 3] = rng.uniform(-100.0, 100.0, 3)
    return pose


def _frames(rng, count=3, with_times=True, with_pose=True):
    frames = []
    for k in range(count):
        n = int(rng.integers(50, 200))
        frames.append(Frame(
            points=rng.normal(0.0, 20.0, (n, 3)).astype(np.float32),
            intensity=rng.random(n).astype(np.float32),
            times=rng.uniform(0.0, 0.1, n).astype(np.float32) if with_times else None,
            stamp=0.1037 * k,
            pose=_pose(rng) if with_pose else None,
            index=k,
        ))
    return frames


@pytest.mark.parametrize("identity_tr", [True, False])
def test_round_trip_is_exact(tmp_path, identity_tr):
    rng = np.random.default_rng(1)
    frames = _frames(rng)
    tr = None if identity_tr else _pose(rng)
    assert write_kitti_sequence(tmp_path, iter(frames), calib_tr=tr) == 3
    seq = KittiSequence(tmp_path)
    assert len(seq) == 3 and seq.poses.shape == (3, 4, 4)
    for written, read in zip(frames, seq):
        assert read.points.dtype == np.float32 and read.points.shape == written.points.shape
        assert np.array_equal(read.points, written.points)
        assert np.array_equal(read.intensity, written.intensity)
        assert np.array_equal(read.times, written.times)
        assert read.stamp == written.stamp and read.index == written.index
        np.testing.assert_allclose(read.pose, written.pose, atol=1e-6)
    if not identity_tr:  # poses.txt holds camera poses, which differ from the LiDAR poses
        assert not np.allclose(read_poses_kitti(tmp_path / "poses.txt"), seq.poses, atol=1e-3)


def test_rewrite_removes_the_earlier_sequence(tmp_path):
    rng = np.random.default_rng(2)
    write_kitti_sequence(tmp_path, _frames(rng, count=4))
    write_kitti_sequence(tmp_path, _frames(rng, count=2, with_times=False, with_pose=False))
    seq = KittiSequence(tmp_path)
    assert len(seq) == 2 and seq.poses is None and seq[1].times is None and seq[-1].pose is None
    assert not (tmp_path / "velodyne_times").exists()


def test_defaults_without_optional_files(tmp_path):
    rng = np.random.default_rng(3)
    frames = _frames(rng, count=3)
    write_kitti_sequence(tmp_path, frames)
    for name in ("times.txt", "calib.txt"):
        (tmp_path / name).unlink()
    camera_like = np.stack([_pose(rng) for _ in range(3)])
    write_poses_kitti(tmp_path / "poses.txt", camera_like)
    seq = KittiSequence(tmp_path)
    np.testing.assert_allclose([f.stamp for f in seq], [0.0, 0.1, 0.2])
    np.testing.assert_allclose(seq.poses, camera_like, atol=1e-12)  # no calib: poses are LiDAR poses



def test_the_kitti_download_layout_finds_its_poses_beside_the_sequences(tmp_path):
    """dataset/sequences/07/ with dataset/poses/07.txt, as KITTI's archives unpack."""
    rng = np.random.default_rng(8)
    sequence = tmp_path / "dataset" / "sequences" / "07"
    frames = _frames(rng, count=2)
    write_kitti_sequence(sequence, frames)
    (tmp_path / "dataset" / "poses").mkdir()
    (sequence / "poses.txt").rename(tmp_path / "dataset" / "poses" / "07.txt")
    seq = KittiSequence(sequence)
    np.testing.assert_allclose(seq.poses, np.stack([f.pose for f in frames]), atol=1e-6)
    link = tmp_path / "elsewhere"  # a link to the sequence finds nothing beside the link
    link.symlink_to(sequence)
    assert KittiSequence(link).poses is None
    linked = tmp_path / "mirror" / "dataset" / "sequences"  # a linked sequence in a layout of links
    linked.mkdir(parents=True)
    (linked / "07").symlink_to(sequence)
    (tmp_path / "mirror" / "dataset" / "poses").symlink_to(tmp_path / "dataset" / "poses")
    assert KittiSequence(linked / "07").poses is not None
    runs = tmp_path / "runs" / "x" / "07"  # not under sequences/: ../../poses/07.txt is not its own
    write_kitti_sequence(runs, _frames(rng, count=2, with_pose=False))
    (tmp_path / "runs" / "poses").mkdir()
    (tmp_path / "runs" / "poses" / "07.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n" * 2)
    assert KittiSequence(runs).poses is None
    (tmp_path / "dataset" / "poses" / "07.txt").rename(tmp_path / "dataset" / "poses" / "08.txt")
    assert KittiSequence(sequence).poses is None

def test_pose_file_round_trip(tmp_path):
    poses = np.stack([_pose(np.random.default_rng(s)) for s in range(5)])
    write_poses_kitti(tmp_path / "poses.txt", poses)
    assert np.array_equal(read_poses_kitti(tmp_path / "poses.txt"), poses)
    assert len((tmp_path / "poses.txt").read_text().splitlines()) == 5


def test_bad_inputs_name_the_file(tmp_path):
    rng = np.random.default_rng(4)
    write_kitti_sequence(tmp_path, _frames(rng, count=2))
    times_file = tmp_path / "velodyne_times" / "000000.bin"
    times_file.write_bytes(times_file.read_bytes()[:-4])
    with pytest.raises(KittiFormatError, match=r"velodyne_times.000000\.bin: .* B, expected"):
        KittiSequence(tmp_path)[0]
    bad = tmp_path / "velodyne" / "000001.bin"
    bad.write_bytes(bad.read_bytes()[:-4])
    with pytest.raises(KittiFormatError, match=r"000001\.bin.*multiple of 16"):
        KittiSequence(tmp_path)
    bad.unlink()

    with pytest.raises(KittiFormatError, match=r"times\.txt: 2 stamps for 1 scans"):
        KittiSequence(tmp_path)
    (tmp_path / "times.txt").unlink()
    poses = tmp_path / "poses.txt"
    with pytest.raises(KittiFormatError, match=r"poses\.txt: 2 poses for 1 scans"):
        KittiSequence(tmp_path)
    poses.write_text("1 0 0\n")
    with pytest.raises(KittiFormatError, match=r"poses\.txt: line 1 has 3 values"):
        KittiSequence(tmp_path)
    (tmp_path / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    write_poses_kitti(poses, np.eye(4)[None])
    with pytest.raises(KittiFormatError, match=r"calib\.txt: no 'Tr:' line"):
        KittiSequence(tmp_path)
    with pytest.raises(KittiFormatError, match="velodyne"):
        KittiSequence(tmp_path / "missing")


def test_writer_rejects_mixed_frames(tmp_path):
    frames = _frames(np.random.default_rng(5), count=2)
    frames[1].pose = None
    with pytest.raises(ValueError, match="frame 1"):
        write_kitti_sequence(tmp_path, frames)


def test_real_kitti_scans():
    if not REAL_KITTI.is_dir():
        pytest.skip(f"the real KITTI 00 scans are not present at {REAL_KITTI}")
    seq = KittiSequence(REAL_KITTI)
    assert len(seq) == 6 and seq[0].times is None
    frame0, frame1 = seq[0], seq[1]
    assert 120_000 < len(frame0.points) < 130_000 and frame0.points.dtype == np.float32
    steps = np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.86, atol=0.03)
    assert seq.poses[1][0, 3] > 0.8  # the car drives forwards, along the LiDAR x axis

    rng = np.random.default_rng(0)
    above_ground = frame1.points[frame1.points[:, 2] > -1.3]  # the LiDAR is 1.73 m up; the ground aligns anyway
    sample = above_ground[rng.choice(len(above_ground), 5000, replace=False)].astype(np.float64)
    relative = np.linalg.inv(frame0.pose) @ frame1.pose
    in_frame0 = sample @ relative[:3, :3].T + relative[:3, 3]
    tree = cKDTree(frame0.points)
    aligned = np.median(tree.query(in_frame0)[0])
    unaligned = np.median(tree.query(sample)[0])
    assert aligned < 0.3 and aligned < 0.6 * unaligned

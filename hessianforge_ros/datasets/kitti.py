"""The KITTI odometry folder layout: reader and writer.

A sequence folder holds::

    velodyne/NNNNNN.bin        float32 x y z reflectance per point, LiDAR frame (m)
    velodyne_times/NNNNNN.bin  optional, float32 per-point time (s) relative to the scan stamp
    times.txt                  optional, one scan stamp (s) per line; without it scans are 0.1 s apart
    poses.txt                  optional, one 3x4 row-major pose per line; without it, for a folder
                               ``.../sequences/NN``, the KITTI download's ``.../poses/NN.txt``
    calib.txt                  optional, ``Tr:`` followed by 12 floats, the velodyne -> camera 0 transform

KITTI publishes the poses of the left camera (camera 0): with ``Tr`` as a 4x4 matrix, the LiDAR pose
in the world is ``T_world_lidar = inv(Tr) @ P_cam @ Tr``; the world is then the LiDAR frame of the
first scan. Without ``calib.txt`` the poses are taken as LiDAR poses.

The reader also takes the variants other datasets ship with the same text files: scans as PLY or PCD
files (:mod:`.point_files`) in ``velodyne/`` (MaiCity: ``velodyne/*.ply``), ``ply/`` or ``pcd/``
(the Newer College examples of SHINE-Mapping and PIN-SLAM), per-point times then read from the
file's time field. Scan files are ordered by name, numbers compared as numbers. Without
``times.txt``, names that end in ``<UNIX seconds>_<nanoseconds>`` (Newer College's
``cloud_1583836591_182590976.pcd``) give the stamps; files beginning with a dot are skipped.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from msg_adapters.point_cloud2 import ABSOLUTE_TIME_MEDIAN

from ..atomic import write_bytes
from .point_files import SUFFIXES as POINT_FILE_SUFFIXES, PointFileError, read_point_file

DEFAULT_SCAN_PERIOD = 0.1  # s between stamps when times.txt is missing
SCAN_FOLDERS = ("velodyne", "ply", "pcd")  # where a sequence's scans may be, in this order
SCAN_SUFFIXES = (".bin", *POINT_FILE_SUFFIXES)


def scan_folder(path: str | Path) -> Path | None:
    """The scan folder of a sequence: the first of ``velodyne/``, ``ply/``, ``pcd/`` present, else None."""
    return next((Path(path) / name for name in SCAN_FOLDERS if (Path(path) / name).is_dir()), None)


def _natural_key(file: Path) -> tuple:
    """Sort key of a file that compares runs of digits in its stem as numbers (scan_9 before
    scan_10); equal keys (a01, a1) fall back to the name, so the order never depends on the listing."""
    parts = [(0, int(part), "") if part.isdigit() else (1, 0, part)
             for part in re.split(r"(\d+)", file.stem) if part]
    return parts, file.name


def _stamps_from_names(files: list[Path]) -> np.ndarray | None:
    """Stamps (s) from names ending in ``<seconds>_<nanoseconds>``, with UNIX seconds (9 digits or
    more), when every name has one and they increase; else None."""
    matches = [re.search(r"(\d{9,})_(\d{9})$", f.stem) for f in files]
    if not all(matches):
        return None
    stamps = np.array([int(m.group(1)) + int(m.group(2)) * 1e-9 for m in matches])
    return stamps if np.all(np.diff(stamps) > 0) else None


class KittiFormatError(ValueError):
    """A file of a KITTI sequence is missing, malformed or inconsistent with the others."""


@dataclass
class Frame:
    """One LiDAR scan.

    points: (N, 3) float32, LiDAR frame (m). intensity: (N,) float32 reflectance.
    times: (N,) float32 per-point time (s) relative to ``stamp``, or None when unknown.
    stamp: scan time (s). pose: (4, 4) float64 T_world_lidar at ``stamp``, or None.
    index: the scan number: the NNNNNN of its file, or its place in the sequence when the name
    is not a number.
    """

    points: np.ndarray
    intensity: np.ndarray
    times: np.ndarray | None
    stamp: float
    pose: np.ndarray | None
    index: int


def _to_homogeneous(rows: np.ndarray) -> np.ndarray:
    """(M, 12) row-major 3x4 matrices -> (M, 4, 4)."""
    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    poses[:, 3, 3] = 1.0
    return poses


def _read_rows(path: Path, width: int) -> np.ndarray:
    """The non-empty lines of a text file as an (M, width) float64 array; errors name file and line."""
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split()
        if len(fields) != width:
            raise KittiFormatError(f"{path}: line {number} has {len(fields)} values, expected {width}")
        try:
            rows.append([float(v) for v in fields])
        except ValueError as error:
            raise KittiFormatError(f"{path}: line {number} is not numeric ({error})") from None
    return np.asarray(rows, dtype=np.float64).reshape(-1, width)


def read_poses_kitti(path: str | Path) -> np.ndarray:
    """Read a plain pose file (one 3x4 row-major matrix per line) as (M, 4, 4) float64."""
    return _to_homogeneous(_read_rows(Path(path), 12))


def read_calib_tr(path: str | Path) -> np.ndarray:
    """The ``Tr:`` entry of a KITTI ``calib.txt`` (velodyne -> camera 0) as a (4, 4) float64 matrix."""
    path = Path(path)
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        key, _, values = line.partition(":")
        if key.strip() != "Tr":
            continue
        try:
            floats = [float(v) for v in values.split()]
        except ValueError as error:
            raise KittiFormatError(f"{path}: line {number} (Tr) is not numeric ({error})") from None
        if len(floats) != 12:
            raise KittiFormatError(f"{path}: line {number} (Tr) has {len(floats)} values, expected 12")
        return _to_homogeneous(np.asarray(floats)[None])[0]
    raise KittiFormatError(f"{path}: no 'Tr:' line (the velodyne -> camera 0 transform)")


def _format_rows(matrices: np.ndarray) -> bytes:
    """(M, 4, 4) -> text lines of the 12 values of the top 3x4 block (shortest exact float64 text)."""
    lines = (" ".join(repr(float(v)) for v in m[:3, :].ravel()) for m in matrices)
    return "".join(line + "\n" for line in lines).encode()


def write_poses_kitti(path: str | Path, poses: np.ndarray) -> None:
    """Write (M, 4, 4) poses as one 3x4 row-major line each (atomically)."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{path}: poses must have shape (M, 4, 4), got {poses.shape}")
    write_bytes(Path(path), _format_rows(poses))


class KittiSequence:
    """Random access to the scans of one KITTI-layout sequence folder (scans load on demand)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        scans = self.scan_dir = scan_folder(self.path)
        if scans is None:
            folders = ", ".join(f"{name}/" for name in SCAN_FOLDERS)
            raise KittiFormatError(f"{self.path / 'velodyne'}: folder missing (expected velodyne/NNNNNN.bin "
                                   f"scans, or .ply / .pcd scans in one of {folders})")
        self.scan_files = sorted((f for f in scans.iterdir()
                                  if f.suffix.lower() in SCAN_SUFFIXES and not f.name.startswith(".")),
                                 key=_natural_key)
        if not self.scan_files:
            raise KittiFormatError(f"{scans}: no scans ({', '.join(SCAN_SUFFIXES)} files)")
        suffixes = {f.suffix.lower() for f in self.scan_files}
        if len(suffixes) > 1:
            raise KittiFormatError(f"{scans}: scans of several kinds ({', '.join(sorted(suffixes))}); "
                                   "keep one kind per folder")
        self.suffix = suffixes.pop()
        if self.suffix == ".bin":
            for file in self.scan_files:
                size = file.stat().st_size
                if size % 16:
                    raise KittiFormatError(f"{file}: size {size} B is not a multiple of 16 "
                                           "(float32 x y z reflectance)")
        numbered = all(f.stem.isdigit() for f in self.scan_files)
        self.indices = [int(f.stem) if numbered else k for k, f in enumerate(self.scan_files)]

        times_file = self.path / "times.txt"
        self.stamps_given = True  # False: scans spaced DEFAULT_SCAN_PERIOD apart from 0
        if times_file.exists():
            self.stamps = _read_rows(times_file, 1)[:, 0]
            self._check_count(times_file, len(self.stamps), "stamps")
        else:
            self.stamps = _stamps_from_names(self.scan_files)
            if self.stamps is None:
                self.stamps = DEFAULT_SCAN_PERIOD * np.arange(len(self.scan_files), dtype=np.float64)
                self.stamps_given = False

        self.poses = self._read_lidar_poses()

        times_dir = self.path / "velodyne_times"
        self.time_files = None
        if times_dir.is_dir() and self.suffix == ".bin":
            self.time_files = [times_dir / f.name for f in self.scan_files]
            missing = [f for f in self.time_files if not f.exists()]
            if missing:
                raise KittiFormatError(f"{missing[0]}: missing ({len(missing)} scans lack per-point times)")

    def _check_count(self, file: Path, count: int, what: str) -> None:
        if count != len(self.scan_files):
            raise KittiFormatError(f"{file}: {count} {what} for {len(self.scan_files)} scans in "
                                   f"{self.scan_dir.name}/")

    def _read_lidar_poses(self) -> np.ndarray | None:
        """(M, 4, 4) T_world_lidar from poses.txt or ../../poses/NN.txt (and calib.txt), or None."""
        poses_file = self.path / "poses.txt"
        sequence = Path(os.path.abspath(self.path))  # as the user names it: symlinks not followed
        if not poses_file.exists() and sequence.parent.name == "sequences":
            poses_file = sequence.parent.parent / "poses" / f"{sequence.name}.txt"
        if not poses_file.exists():
            return None
        poses = read_poses_kitti(poses_file)
        self._check_count(poses_file, len(poses), "poses")
        calib_file = self.path / "calib.txt"
        if not calib_file.exists():
            return poses
        tr = read_calib_tr(calib_file)
        return np.linalg.inv(tr) @ poses @ tr

    def __len__(self) -> int:
        return len(self.scan_files)

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(f"{self.path}: scan {i} out of range (sequence has {len(self)})")
        i %= len(self)
        file = self.scan_files[i]
        stamp = float(self.stamps[i])
        pose = None if self.poses is None else self.poses[i].copy()
        if self.suffix != ".bin":
            try:
                cloud = read_point_file(file, stamp)
            except PointFileError as exc:
                raise KittiFormatError(str(exc)) from None
            if (not self.stamps_given and cloud.times is not None
                    and np.median(cloud.times) > ABSOLUTE_TIME_MEDIAN):
                raise KittiFormatError(f"{file}: its per-point times are absolute (UNIX time), but the "
                                       "sequence gives no scan stamps: add times.txt (one stamp per "
                                       "scan, s, on the clock of those times)")
            intensity = (np.zeros(len(cloud.xyz), np.float32) if cloud.intensity is None
                         else cloud.intensity)
            times = None if cloud.times is None else cloud.times.astype(np.float32)
            return Frame(points=cloud.xyz, intensity=intensity, times=times, stamp=stamp, pose=pose,
                         index=self.indices[i])
        raw = np.fromfile(file, dtype=np.float32).reshape(-1, 4)
        times = None
        if self.time_files is not None:
            times_file = self.time_files[i]
            if times_file.stat().st_size != 4 * len(raw):
                raise KittiFormatError(f"{times_file}: {times_file.stat().st_size} B, expected "
                                       f"{4 * len(raw)} B (one float32 per point of {file})")
            times = np.fromfile(times_file, dtype=np.float32)
        return Frame(
            points=np.ascontiguousarray(raw[:, :3]),
            intensity=np.ascontiguousarray(raw[:, 3]),
            times=times,
            stamp=stamp,
            pose=pose,
            index=self.indices[i],
        )

    def __iter__(self) -> Iterator[Frame]:
        return (self[i] for i in range(len(self)))


def _calib_text(tr: np.ndarray) -> bytes:
    """calib.txt with identity-like P0..P3 (3x4 [I | 0]) and the given Tr."""
    p = np.eye(4)[None]
    lines = _format_rows(np.concatenate([p, p, p, p, tr[None]])).decode().splitlines()
    keys = ["P0", "P1", "P2", "P3", "Tr"]
    return "".join(f"{k}: {line}\n" for k, line in zip(keys, lines)).encode()


def write_kitti_sequence(out_dir: str | Path, frames: Iterable[Frame], calib_tr: np.ndarray | None = None) -> int:
    """Write frames as a KITTI sequence folder; returns the number of scans written.

    Scans are numbered by their order in ``frames`` (which may be a generator: each scan is written
    as it arrives). Either all frames carry a pose, or none does; the same for per-point times.
    Poses are T_world_lidar; with ``calib_tr`` (4, 4) velodyne -> camera 0, identity when None,
    they are stored in the camera convention ``Tr @ T_world_lidar @ inv(Tr)`` so that
    :class:`KittiSequence` returns them unchanged. Files of an earlier sequence in ``out_dir``
    (extra scans, poses.txt, velodyne_times/) are removed. Every file is written atomically.
    """
    out_dir = Path(out_dir)
    calib_tr = np.eye(4) if calib_tr is None else np.asarray(calib_tr, dtype=np.float64)
    if calib_tr.shape != (4, 4):
        raise ValueError(f"calib_tr must be a (4, 4) matrix, got shape {calib_tr.shape}")
    velodyne, times_dir = out_dir / "velodyne", out_dir / "velodyne_times"
    velodyne.mkdir(parents=True, exist_ok=True)
    stamps, poses, written = [], [], set()
    has_times = has_pose = None
    for number, frame in enumerate(frames):
        name = f"{number:06d}.bin"
        points = np.asarray(frame.points, dtype=np.float32)
        intensity = np.asarray(frame.intensity, dtype=np.float32)
        if points.ndim != 2 or points.shape[1] != 3 or intensity.shape != (len(points),):
            raise ValueError(f"frame {number}: points must be (N, 3) and intensity (N,), got "
                             f"{points.shape} and {intensity.shape}")
        if number == 0:
            has_times, has_pose = frame.times is not None, frame.pose is not None
        if (frame.times is not None) != has_times or (frame.pose is not None) != has_pose:
            raise ValueError(f"frame {number}: all frames or none must carry times, and the same for poses")
        write_bytes(velodyne / name, np.column_stack([points, intensity]).tobytes())
        if has_times:
            times = np.asarray(frame.times, dtype=np.float32)
            if times.shape != (len(points),):
                raise ValueError(f"frame {number}: times must have shape ({len(points)},), got {times.shape}")
            times_dir.mkdir(exist_ok=True)
            write_bytes(times_dir / name, times.tobytes())
            written.add(times_dir / name)
        if has_pose:
            poses.append(np.asarray(frame.pose, dtype=np.float64))
        stamps.append(float(frame.stamp))
        written.add(velodyne / name)
    if not stamps:
        raise ValueError(f"{out_dir}: no frames to write")

    for stale in [*velodyne.glob("*.bin"), *times_dir.glob("*.bin")]:
        if stale not in written:
            stale.unlink()
    if times_dir.is_dir() and not any(times_dir.iterdir()):
        times_dir.rmdir()
    write_bytes(out_dir / "times.txt", "".join(f"{s!r}\n" for s in stamps).encode())
    write_bytes(out_dir / "calib.txt", _calib_text(calib_tr))
    poses_file = out_dir / "poses.txt"
    if has_pose:
        write_poses_kitti(poses_file, calib_tr @ np.stack(poses) @ np.linalg.inv(calib_tr))
    elif poses_file.exists():
        poses_file.unlink()
    return len(stamps)

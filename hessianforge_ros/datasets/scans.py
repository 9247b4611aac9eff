"""A sequence of scans, from a KITTI-layout folder or a rosbag2, as one iterator of ``Scan``.

The offline pipeline (``pipeline.map_sequence``) reads any input through ``open_scans``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from .kitti import KittiSequence, scan_folder


@dataclass
class Scan:
    """One scan of a sequence, with its ground-truth pose when the input has one."""
    points: np.ndarray            # (N,3) sensor frame, m
    times: np.ndarray | None      # (N,) s or None
    stamp: float                  # s
    gt_pose: np.ndarray | None    # (4,4) T_world_lidar or None


def kitti_scans(path: Path, start: int, count: int | None) -> tuple[int, Iterator[Scan]]:
    seq = KittiSequence(path)
    stop = len(seq) if count is None else min(len(seq), start + count)

    def gen():
        for i in range(start, stop):
            f = seq[i]
            yield Scan(f.points, f.times, f.stamp, f.pose)
    return max(0, stop - start), gen()


def bag_scans(path: Path, topic: str | None, gt_topic: str, start: int, count: int | None):
    from . import rosbag
    info = rosbag.bag_info(path)
    gt = None
    if gt_topic in info.topics:
        stamps, poses = rosbag.read_odometry(path, gt_topic)
        gt = dict(zip(np.round(stamps, 6), poses))
    clouds = sum(n for name, (msgtype, n) in info.topics.items()
                 if msgtype == "sensor_msgs/msg/PointCloud2" and (topic is None or name == topic))
    total = max(0, min(clouds, start + count) if count is not None else clouds) - start

    def gen():
        for i, (stamp, cloud) in enumerate(rosbag.read_clouds(path, topic)):
            if i < start:
                continue
            if count is not None and i >= start + count:
                return
            pose = gt.get(round(stamp, 6)) if gt else None
            yield Scan(cloud.xyz, cloud.times, stamp, pose)
    return total, gen()


def open_scans(path: Path, start: int = 0, count: int | None = None, topic: str | None = None,
               gt_topic: str = "/ground_truth") -> tuple[int, Iterator[Scan]]:
    """(number of scans, iterator over them) of a KITTI-layout folder or a rosbag2 (its PointCloud2
    ``topic``, default the only one; ground-truth poses from the Odometry ``gt_topic``), from
    scan ``start``, ``count`` of them (None: all)."""
    if scan_folder(path) is not None:
        return kitti_scans(path, start, count)
    return bag_scans(path, topic, gt_topic, start, count)

"""The scan side of mapping: a scan in, its pose and the map update it brings out.

``FrontEnd`` poses a scan (KISS-ICP, or a given pose) and prepares what it adds to the map
(``ingest.Ingestor.prepare``: leaves, seen-free marks, normals, samples). It holds no part of the
neural field, so it can run anywhere: in the mapper's own thread (``map``, the benchmarks) or in a
process of its own beside training (the node: ``front_end_process.FrontEndProcess``).
"""
from __future__ import annotations

import numpy as np

from .config import MapperConfig
from .ingest import Ingestor, ScanUpdate
from .odometry import Odometry


def transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4,4) pose to (N,3) points."""
    return points @ pose[:3, :3].T + pose[:3, 3]


class FrontEnd:
    def __init__(self, cfg: MapperConfig, use_odometry: bool = True):
        self.cfg = cfg
        self.odometry = Odometry(cfg.odometry) if use_odometry else None
        self.ingestor = Ingestor(cfg)

    def register(self, points: np.ndarray, times: np.ndarray | None = None, stamp: float = 0.0,
                 pose: np.ndarray | None = None) -> tuple[float, np.ndarray, np.ndarray]:
        """Pose a scan: KISS-ICP unless a known ``pose`` (4,4) T_world_lidar is given.

        Args: points (N,3) sensor frame (m); times (N,) per-point s relative to stamp, or None;
        stamp (s). A given pose refers to the stamp; an odometry pose to the time KISS-ICP deskewed
        to (the end of the sweep).
        Returns: the pose's time (s), the pose (4,4) and the scan's (deskewed) points in the world
        frame (M,3) float32.
        """
        pose_time = float(stamp)
        if pose is None:
            if self.odometry is None:
                raise ValueError("this mapper has no odometry: give each scan a pose")
            pose, points, offset = self.odometry.register(points, times)
            pose_time += offset
        pose = np.asarray(pose, dtype=np.float64)
        return pose_time, pose, transform(pose, np.asarray(points, dtype=np.float64)).astype(np.float32)

    def prepare(self, world_points: np.ndarray, origin: np.ndarray, share: float = 1.0) -> ScanUpdate:
        """What a posed scan adds to the map (``Ingestor.prepare``)."""
        return self.ingestor.prepare(world_points, origin, share)

    def process(self, points, times=None, stamp: float = 0.0, pose=None, share: float = 1.0):
        """register + prepare: (pose time s, pose (4,4), update)."""
        pose_time, pose, world = self.register(points, times, stamp, pose)
        return pose_time, pose, self.prepare(world, pose[:3, 3], share)

    def resume_at(self, pose: np.ndarray) -> None:
        """Odometry continues from ``pose`` (a map continued from a checkpoint)."""
        if self.odometry is not None:
            self.odometry.resume_at(pose)

    def state(self) -> dict:
        """What the next scan's preparation depends on (``Ingestor.state``)."""
        return self.ingestor.state()

    def load_state(self, state: dict) -> None:
        self.ingestor.load_state(state)

    def memory_bytes(self) -> int:
        return self.ingestor.memory_bytes()

"""LiDAR odometry: KISS-ICP through its Python API, with deskewing from per-point times."""
from __future__ import annotations

import numpy as np
from kiss_icp.config.parser import load_config as kiss_default_config
from kiss_icp.kiss_icp import KissICP

from .config import OdometryConfig


class Odometry:
    """Scan-to-map registration. Poses are T_world_lidar (4,4), world = the first scan's frame."""

    def __init__(self, cfg: OdometryConfig):
        kiss = kiss_default_config(None)
        kiss.data.max_range = cfg.max_range
        kiss.data.min_range = cfg.min_range
        kiss.data.deskew = cfg.deskew
        kiss.registration.max_num_threads = cfg.threads
        kiss.mapping.voxel_size = cfg.voxel_size if cfg.voxel_size > 0 else cfg.max_range / 100.0
        self.cfg = cfg
        self.icp = KissICP(kiss)

    def resume_at(self, pose: np.ndarray) -> None:
        """Continue from ``pose`` (4,4) T_world_lidar: the next scan is matched from there (a map
        resumed from a checkpoint; KISS-ICP's local map starts empty)."""
        self.icp.last_pose = np.asarray(pose, dtype=np.float64).copy()

    def register(self, points: np.ndarray, times: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, float]:
        """Register one scan.

        Args: points (N,3) sensor frame (m); times (N,) per-point seconds relative to the scan stamp,
        or None.
        Returns: pose (4,4) T_world_lidar; the range-filtered, deskewed points (M,3) in the sensor
        frame; and the time (s, relative to the stamp) the pose and points refer to. KISS-ICP deskews
        to the end of the sweep, so that is max(times) when deskewing, else 0.
        """
        pts = np.ascontiguousarray(points, dtype=np.float64)
        if times is not None and self.cfg.deskew and len(times) and np.ptp(times) > 0:
            t = np.asarray(times, dtype=np.float64)
            stamps = (t - t.min()) / np.ptp(t)  # KISS-ICP expects the sweep normalised to [0, 1]
            reference = float(t.max())
        else:
            stamps, reference = np.array([], dtype=np.float64), 0.0
        frame, _ = self.icp.register_frame(pts, stamps)
        return self.icp.last_pose.copy(), np.asarray(frame), reference

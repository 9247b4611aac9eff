"""Poses along a trajectory: a sensor's poses within one sweep, and the pose at any time of a
timestamped trajectory (translation linearly, rotation by slerp). Poses are (4, 4) T_world_sensor.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


def sweep_poses(pose_start: np.ndarray, pose_end: np.ndarray, fractions: np.ndarray) -> np.ndarray:
    """Poses between two (4, 4) poses at ``fractions`` (K,) of the way (0 -> start, 1 -> end), (K, 4, 4).

    Translation is interpolated linearly and rotation by slerp.
    """
    fractions = np.asarray(fractions, dtype=np.float64)
    rotations = Rotation.from_matrix(np.stack([pose_start[:3, :3], pose_end[:3, :3]]))
    poses = np.tile(np.eye(4), (len(fractions), 1, 1))
    poses[:, :3, :3] = Slerp([0.0, 1.0], rotations)(fractions).as_matrix()
    poses[:, :3, 3] = (1.0 - fractions)[:, None] * pose_start[:3, 3] + fractions[:, None] * pose_end[:3, 3]
    return poses


def pose_at(stamps: np.ndarray, poses: np.ndarray, t: float) -> np.ndarray:
    """The (4, 4) pose at time ``t`` (s) of a trajectory (M,) stamps, (M, 4, 4) poses, interpolated
    between its neighbours (clamped to the ends)."""
    stamps = np.asarray(stamps, dtype=np.float64)
    k = int(np.clip(np.searchsorted(stamps, t) - 1, 0, max(len(stamps) - 2, 0)))
    if len(stamps) < 2:
        return np.asarray(poses[0], dtype=np.float64)
    frac = float(np.clip((t - stamps[k]) / (stamps[k + 1] - stamps[k]), 0.0, 1.0))
    return sweep_poses(poses[k], poses[k + 1], np.array([frac]))[0]

"""A simulated spinning multi-beam LiDAR, ray cast against a triangle mesh with Embree.

Conventions:

* Sensor frame: x forward, y left, z up. Beam elevations are evenly spaced from ``fov_up`` (ring 0,
  the top beam) down to ``fov_down``.
* The head spins clockwise seen from above, as Velodyne sensors do, and a sweep starts and ends
  behind the sensor: column c (of ``columns``) has azimuth ``pi - 2 pi (c + 0.5) / columns`` and is
  fired at ``c / (columns * rate)`` s after the scan start, so per-point times lie in [0, 1 / rate).
* Without an end pose the sensor stands still at ``pose_start`` during the sweep. With ``pose_end``
  (the pose 1 / rate s after the start) the pose at each column is interpolated between the two
  (translation linearly, rotation by slerp) and each point is reported in the sensor frame of its
  own capture time, as a real spinning sensor does: ``sweep_poses(...) @ point`` gives it back in the
  world (motion distortion).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


from ..trajectory import sweep_poses


@dataclass
class LidarConfig:
    """Sensor model; the defaults resemble a Velodyne HDL-64E at 10 Hz. Angles in degrees, ranges in metres."""

    beams: int = 64
    fov_up: float = 2.0  # elevation of the top beam
    fov_down: float = -24.8  # elevation of the bottom beam
    columns: int = 2048  # firings per revolution
    rate: float = 10.0  # revolutions per second (Hz)
    range_noise: float = 0.02  # std of the Gaussian range error along the ray (m)
    dropout: float = 0.0  # probability that a return is lost
    max_range: float = 80.0
    min_range: float = 1.0

    def __post_init__(self):
        if not (1 <= self.beams <= 65535 and 1 <= self.columns <= 65535):
            raise ValueError(f"lidar: beams and columns must be in [1, 65535], got {self.beams} and {self.columns}")
        if self.beams > 1 and not self.fov_down < self.fov_up:
            raise ValueError(f"lidar: fov_down ({self.fov_down}) must be below fov_up ({self.fov_up})")
        if self.rate <= 0 or self.range_noise < 0 or not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"lidar: need rate > 0, range_noise >= 0 and 0 <= dropout < 1, got "
                             f"{self.rate}, {self.range_noise}, {self.dropout}")
        if not 0 <= self.min_range < self.max_range:
            raise ValueError(f"lidar: need 0 <= min_range < max_range, got {self.min_range}, {self.max_range}")


@dataclass
class Scan:
    """One sweep, ordered by column then ring.

    points: (N, 3) float32, sensor frame at each point's capture time (m).
    times: (N,) float32 capture time (s) relative to the scan start, in [0, 1 / rate).
    intensity: (N,) float32 in [0, 1], the cosine of the incidence angle.
    ring: (N,) uint16 beam index (0 = top beam). column: (N,) uint16 firing index (0 = first).
    """

    points: np.ndarray
    times: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    column: np.ndarray


def beam_directions(cfg: LidarConfig) -> np.ndarray:
    """Unit ray directions in the sensor frame, (columns, beams, 3) float64."""
    elevation = np.radians(np.linspace(cfg.fov_up, cfg.fov_down, cfg.beams))
    azimuth = np.pi - 2.0 * np.pi * (np.arange(cfg.columns) + 0.5) / cfg.columns
    az, el = np.meshgrid(azimuth, elevation, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)


def column_times(cfg: LidarConfig) -> np.ndarray:
    """Firing time of each column (s) relative to the scan start, (columns,) float64."""
    return np.arange(cfg.columns) / (cfg.columns * cfg.rate)


def scan(mesh_intersector, pose_start: np.ndarray, lidar_cfg: LidarConfig, rng: np.random.Generator,
         pose_end: np.ndarray | None = None) -> Scan:
    """Simulate one sweep from T_world_sensor ``pose_start`` (4, 4); see the module notes for frames and times.

    ``mesh_intersector`` is a trimesh ray intersector of the scene (``trimesh.ray.ray_pyembree
    .RayMeshIntersector(mesh)``); ``rng`` draws the range noise and dropouts.
    """
    cfg = lidar_cfg
    for name, pose in (("pose_start", pose_start), ("pose_end", pose_end)):
        if pose is not None and np.shape(pose) != (4, 4):
            raise ValueError(f"scan: {name} must be a (4, 4) matrix, got shape {np.shape(pose)}")
    local = beam_directions(cfg)  # (C, B, 3)
    times = column_times(cfg)
    if pose_end is None:
        poses = np.broadcast_to(np.asarray(pose_start, dtype=np.float64), (cfg.columns, 4, 4))
    else:
        poses = sweep_poses(np.asarray(pose_start, np.float64), np.asarray(pose_end, np.float64), times * cfg.rate)
    directions = np.einsum("cij,cbj->cbi", poses[:, :3, :3], local).reshape(-1, 3)
    origins = np.repeat(poses[:, :3, 3], cfg.beams, axis=0)
    locations, ray_ids, triangle_ids = mesh_intersector.intersects_location(origins, directions, multiple_hits=False)
    order = np.argsort(ray_ids)  # column-major ray order, i.e. by time
    locations, ray_ids, triangle_ids = locations[order], ray_ids[order], triangle_ids[order]

    ranges = np.linalg.norm(locations - origins[ray_ids], axis=1)
    keep = (ranges >= cfg.min_range) & (ranges <= cfg.max_range)
    if cfg.dropout > 0.0:
        keep &= rng.random(len(ranges)) >= cfg.dropout
    ranges, ray_ids, triangle_ids = ranges[keep], ray_ids[keep], triangle_ids[keep]
    if cfg.range_noise > 0.0:
        ranges = ranges + rng.normal(0.0, cfg.range_noise, len(ranges))

    normals = mesh_intersector.mesh.face_normals[triangle_ids]
    intensity = np.abs(np.einsum("ij,ij->i", normals, directions[ray_ids]))
    column, ring = np.divmod(ray_ids, cfg.beams)
    return Scan(
        points=(local.reshape(-1, 3)[ray_ids] * ranges[:, None]).astype(np.float32),
        times=times[column].astype(np.float32),
        intensity=np.clip(intensity, 0.0, 1.0).astype(np.float32),
        ring=ring.astype(np.uint16),
        column=column.astype(np.uint16),
    )

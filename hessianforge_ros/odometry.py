"""LiDAR odometry: KISS-ICP through its Python API, with deskewing from per-point times.

KISS-ICP registers a voxel-downsampled copy of each scan but deskews every point first (18 of its
35 ms for a 124k-point scan on one core). Here every point is deskewed by the same motion model in a
compiled loop (2 ms; equal to KISS-ICP's to 1e-13 m), and KISS-ICP gets the scan thinned to the
first point of each cube of a tenth of its voxel: its own downsampling (the first point of each
voxel of 0.5 and 1.5 voxel edges, grids the tenth-voxel cubes nest in) then keeps the same points
it would have kept from the whole scan. Only their order differs, which ICP's iterations turn into
centimetre differences over a drive; against the ground truth of three simulated streets the
position error was the same (median 0.08 / 0.05 / 0.19 m against 0.11 / 0.06 / 0.19 m), at 25
instead of 38 ms a scan.
"""
from __future__ import annotations

import numba
import numpy as np
from kiss_icp.config.parser import load_config as kiss_default_config
from kiss_icp.kiss_icp import KissICP

from .config import OdometryConfig
from .raycast import first_per_cube

CUBE_SHARE = 0.1  # the thinning cube, as a share of KISS-ICP's voxel (0.5 / 0.1 and 1.5 / 0.1: whole)


def _so3_log(rotation: np.ndarray) -> np.ndarray:
    """(3,3) rotation -> (3,) rotation vector."""
    cos = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos))
    axis = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0],
                     rotation[1, 0] - rotation[0, 1]])
    if theta < 1e-9:
        return 0.5 * axis
    return theta / (2.0 * np.sin(theta)) * axis


def se3_log(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(4,4) rigid transform -> twist (rho (3,), omega (3,)): pose = exp([rho, omega])."""
    omega = _so3_log(pose[:3, :3])
    theta = float(np.linalg.norm(omega))
    k = np.array([[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]])
    if theta < 1e-9:
        v_inv = np.eye(3) - 0.5 * k + k @ k / 12.0
    else:
        v_inv = (np.eye(3) - 0.5 * k
                 + (1.0 - theta * np.sin(theta) / (2.0 * (1.0 - np.cos(theta)))) / theta ** 2 * (k @ k))
    return v_inv @ pose[:3, 3], omega


@numba.njit(cache=True, nogil=True)
def _deskew(points, stamps, rho, omega, out):  # pragma: no cover (compiled)
    for i in range(points.shape[0]):
        t = stamps[i] - 1.0  # to the end of the sweep
        wx, wy, wz = t * omega[0], t * omega[1], t * omega[2]
        rx, ry, rz = t * rho[0], t * rho[1], t * rho[2]
        theta2 = wx * wx + wy * wy + wz * wz
        theta = np.sqrt(theta2)
        if theta < 1e-9:
            a, b, c = 1.0, 0.5, 1.0 / 6.0
        else:
            a = np.sin(theta) / theta
            b = (1.0 - np.cos(theta)) / theta2
            c = (theta - np.sin(theta)) / (theta2 * theta)
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        # R p = p + a (w x p) + b w x (w x p); V r = r + b (w x r) + c w x (w x r)
        cx, cy, cz = wy * pz - wz * py, wz * px - wx * pz, wx * py - wy * px
        ccx, ccy, ccz = wy * cz - wz * cy, wz * cx - wx * cz, wx * cy - wy * cx
        dx, dy, dz = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx
        ddx, ddy, ddz = wy * dz - wz * dy, wz * dx - wx * dz, wx * dy - wy * dx
        out[i, 0] = px + a * cx + b * ccx + rx + b * dx + c * ddx
        out[i, 1] = py + a * cy + b * ccy + ry + b * dy + c * ddy
        out[i, 2] = pz + a * cz + b * ccz + rz + b * dz + c * ddz


def deskew(points: np.ndarray, stamps: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Points (N,3) of a sweep, each moved to the end of it: exp((s - 1) log(delta)) p, s the
    point's time in the sweep normalised to [0, 1], ``delta`` (4,4) the motion over one sweep
    (KISS-ICP's constant-velocity model)."""
    rho, omega = se3_log(np.asarray(delta, dtype=np.float64))
    out = np.empty((points.shape[0], 3))
    _deskew(np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(stamps, dtype=np.float64),
            rho, omega, out)
    return out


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
        self.cube = CUBE_SHARE * kiss.mapping.voxel_size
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
        Returns: pose (4,4) T_world_lidar; the deskewed finite points (M,3) in the sensor frame at
        the pose's time (KISS-ICP applies its range limits to the registration only); and that time
        (s, relative to the stamp): the end of the sweep, max(times), when deskewing, else 0.
        Raises ValueError for a scan without a finite point, or without one within ``max_range``.
        """
        pts = np.ascontiguousarray(points, dtype=np.float64)
        finite = np.isfinite(pts).all(axis=1)
        if not finite.all():
            pts, times = pts[finite], (None if times is None else np.asarray(times)[finite])
        if len(pts) == 0:
            raise ValueError("the scan has no finite point")
        if times is not None and self.cfg.deskew and len(times) and np.ptp(times) > 0:
            t = np.asarray(times, dtype=np.float64)
            frame = deskew(pts, (t - t.min()) / np.ptp(t), self.icp.last_delta)
            reference = float(t.max())
        else:
            frame, reference = pts, 0.0
        # KISS-ICP uses nothing beyond its range; far points (a driver's 1e38) would not even fit
        # the cube keys
        near = frame[np.einsum("ij,ij->i", frame, frame) <= self.cfg.max_range ** 2]
        if len(near) == 0:
            raise ValueError(f"the scan has no point within odometry.max_range ({self.cfg.max_range} m)")
        self.icp.register_frame(near[first_per_cube(near, self.cube)], np.array([], dtype=np.float64))
        return self.icp.last_pose.copy(), frame, reference

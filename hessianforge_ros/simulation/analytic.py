"""An analytic test scene (ground plane + box + sphere) with exact ray casting and exact SDF.

Small and dependency-free, so engine tests do not need the street simulator. Metres, z up.
"""
from __future__ import annotations

import numpy as np

BOX_CENTER = np.array([4.0, 0.0, 0.75])
BOX_HALF = np.array([1.0, 1.0, 0.75])
SPHERE_CENTER = np.array([-3.0, 2.5, 1.2])
SPHERE_RADIUS = 1.0


def sdf(points: np.ndarray) -> np.ndarray:
    """(N,3) -> (N,) exact distance to the union's surface outside the solids (negative inside)."""
    plane = points[:, 2]
    q = np.abs(points - BOX_CENTER) - BOX_HALF
    box = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
    sphere = np.linalg.norm(points - SPHERE_CENTER, axis=1) - SPHERE_RADIUS
    return np.minimum(np.minimum(plane, box), sphere)


def _ray_box(o, d):
    inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
    t1 = (BOX_CENTER - BOX_HALF - o) * inv
    t2 = (BOX_CENTER + BOX_HALF - o) * inv
    tmin = np.minimum(t1, t2).max(axis=1)
    tmax = np.maximum(t1, t2).min(axis=1)
    return np.where((tmax >= tmin) & (tmin > 0), tmin, np.inf)


def _ray_sphere(o, d):
    oc = o - SPHERE_CENTER
    b = (oc * d).sum(axis=1)
    c = (oc * oc).sum(axis=1) - SPHERE_RADIUS**2
    disc = b * b - c
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _ray_plane(o, d):
    t = -o[:, 2] / np.where(d[:, 2] < -1e-9, d[:, 2], -1e-9)
    return np.where(d[:, 2] < -1e-9, t, np.inf)


def lidar_directions(beams: int = 32, columns: int = 360, fov=(-25.0, 5.0)) -> np.ndarray:
    """(beams*columns, 3) unit ray directions of a spinning LiDAR."""
    el = np.deg2rad(np.linspace(fov[0], fov[1], beams))
    az = np.linspace(-np.pi, np.pi, columns, endpoint=False)
    el, az = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)


def scan(origin, noise: float = 0.0, rng=None, max_range: float = 20.0, x_limit: float | None = None,
         **lidar) -> tuple[np.ndarray, np.ndarray]:
    """Cast a LiDAR sweep from ``origin`` (3,) -> (noisy hits (N,3), exact hits (N,3)), world frame.

    ``x_limit`` = (lo, hi) keeps only hits whose x lies in the interval (to map one region only).
    """
    rng = rng or np.random.default_rng(0)
    d = lidar_directions(**lidar)
    o = np.broadcast_to(np.asarray(origin, float), d.shape)
    t = np.minimum(np.minimum(_ray_plane(o, d), _ray_box(o, d)), _ray_sphere(o, d))
    keep = t < max_range
    exact = o[keep] + d[keep] * t[keep, None]
    noisy = o[keep] + d[keep] * (t[keep] + rng.normal(0.0, noise, keep.sum()))[:, None]
    if x_limit is not None:
        sel = (exact[:, 0] >= x_limit[0]) & (exact[:, 0] <= x_limit[1])
        exact, noisy = exact[sel], noisy[sel]
    return noisy.astype(np.float32), exact.astype(np.float32)

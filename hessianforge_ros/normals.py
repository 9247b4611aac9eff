"""Surface normals of a scan and the incidence angle of each ray, for tangent-plane labels.

The projective label r - t of a sample at t along a ray that hits at range r is the distance to the
hit along the ray; the distance to the surface is (r - t) * |cos a|, a the angle between the ray and
the surface normal, wherever the surface is planar over that distance. On ground seen at grazing
incidence (|cos a| ~ 0.1 at 15 m for a sensor 1.7 m up) projective labels call a sample 3 cm above
the ground "0.3 m free", which pushes the zero level set down where the ground is sparsely hit.

Normals come from a principal component analysis of each hit's k nearest neighbours in the scan
(scipy KD-tree). A neighbourhood gives no normal when it is a line (one ring of a spinning LiDAR far
out on the ground: the rings are metres apart) or not a plane (edges, foliage); those rays keep the
projective label (cosine 1), which is an upper bound of the distance.

Where the scan's own neighbourhood gives no normal, a ``HitMap`` of earlier scans' hits (one per
voxel, world frame) joins the neighbour search: ground that one scan sees as rings metres apart was
seen by earlier scans from elsewhere, and the union resolves its plane (simulated street, ground
hits 20-30 m out: a valid normal for 44 % from the scan alone, 84 % with the map). The scan's own
normal is kept where it is valid: near the sensor it is the more accurate one (dense, one pose).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

LINE_RATIO = 0.05  # middle / largest eigenvalue below this: the neighbourhood is a line
RESOLVED_RATIO = 9.0  # middle / smallest eigenvalue below this: the normal is not resolved (a noisy
# line's two short axes are both range noise: on one scan of the street this rule cut the 90th
# percentile of the cosine error on ground 10-20 m out from 0.026 to 0.006)
PLANE_RATIO = 0.05  # smallest / sum of eigenvalues above this: the neighbourhood is not a plane


def pca_normals(points: np.ndarray, k: int, query: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (M,3) and a validity mask (M,) bool at query points (M,3) m (None: the cloud
    itself), from the k nearest neighbours in a cloud points (N,3) m."""
    query = points if query is None else query
    n = points.shape[0]
    if n < 3:
        return np.zeros((query.shape[0], 3)), np.zeros(query.shape[0], dtype=bool)
    k = min(k, n)
    _, idx = cKDTree(points).query(query, k=k, workers=-1)
    nb = points[idx]  # (M,k,3)
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb) / k
    eigval, eigvec = np.linalg.eigh(cov)  # ascending
    eigval = np.maximum(eigval, 0.0)
    total = eigval.sum(axis=1) + 1e-12
    valid = ((eigval[:, 1] > LINE_RATIO * eigval[:, 2]) & (eigval[:, 1] > RESOLVED_RATIO * eigval[:, 0])
             & (eigval[:, 0] < PLANE_RATIO * total))
    return eigvec[:, :, 0], valid


class HitMap:
    """Hits of earlier scans for the neighbour search, one point per cubic voxel (the first seen),
    kept within ``radius`` of the latest sensor position.

    Args: voxel edge (m); radius (m).
    """

    _BITS = 21  # per axis: keys are unique over +-2**20 voxels

    def __init__(self, voxel: float, radius: float):
        if voxel <= 0.0 or radius <= 0.0:
            raise ValueError(f"HitMap needs a positive voxel and radius, got {voxel} and {radius}")
        self.voxel = float(voxel)
        self.radius = float(radius)
        self.points = np.zeros((0, 3))  # (M,3) m, world frame
        self._keys = np.zeros(0, dtype=np.int64)  # (M,) packed voxel keys of points

    def _key(self, points: np.ndarray) -> np.ndarray:
        cell = np.floor(points / self.voxel).astype(np.int64) + (1 << (self._BITS - 1))
        if cell.size and (cell.min() < 0 or cell.max() >= (1 << self._BITS)):
            raise ValueError(f"hits beyond +-{(1 << (self._BITS - 1)) * self.voxel:.0f} m of the "
                             "world origin do not fit the hit map's voxel keys")
        return (cell[:, 0] << (2 * self._BITS)) | (cell[:, 1] << self._BITS) | cell[:, 2]

    def add(self, points: np.ndarray, origin: np.ndarray) -> None:
        """Insert a scan's hits (N,3) m (non-finite rows skipped) into voxels not yet taken, then
        drop points farther than ``radius`` from origin (3,) m."""
        points = np.asarray(points, dtype=np.float64)
        points = points[np.isfinite(points).all(axis=1)]
        keys = self._key(points)
        keys, first = np.unique(keys, return_index=True)
        new = ~np.isin(keys, self._keys, assume_unique=True)
        pts = np.concatenate([self.points, points[first[new]]])
        keys = np.concatenate([self._keys, keys[new]])
        near = np.linalg.norm(pts - np.asarray(origin, dtype=np.float64).reshape(1, 3), axis=1) <= self.radius
        self.points, self._keys = pts[near], keys[near]

    def load(self, points: np.ndarray) -> None:
        """Replace the map by ``points`` (M,3) m, e.g. a checkpoint's; of several points in one voxel
        the first is kept, and the order is kept (the next ``add`` applies the radius)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        points = points[np.isfinite(points).all(axis=1)]
        keys = self._key(points)
        first = np.sort(np.unique(keys, return_index=True)[1])
        self.points, self._keys = points[first], keys[first]


def incidence_cosines(points: np.ndarray, origin: np.ndarray, k: int, floor: float,
                      index: np.ndarray | None = None, support: np.ndarray | None = None) -> np.ndarray:
    """|cos| of the angle between each hit's ray and its surface normal, in [floor, 1].

    Args: points (N,3) hits (m) and origin (3,) sensor position (m), in one frame; k neighbours per
    normal; floor: the smallest cosine returned (a ray exactly along the surface gives no label);
    index (M,) the hits to return cosines for (None: all), their neighbours taken from all points;
    support (K,3) further points (m, same frame; a ``HitMap``'s) that join the neighbour search for
    the hits whose neighbourhood in the scan gives no normal.
    Returns (M,) cosines; rays without a valid normal get 1 (the projective label).
    """
    points = np.asarray(points, dtype=np.float64)
    query = points if index is None else points[np.asarray(index)]
    cos = np.ones(query.shape[0])
    cloud = points[np.isfinite(points).all(axis=1)]
    finite = np.isfinite(query).all(axis=1)
    if not finite.any():
        return cos
    query = query[finite]
    normals, valid = pca_normals(cloud, k, query)
    if support is not None and len(support) and not valid.all():
        redo = np.flatnonzero(~valid)
        normals[redo], valid[redo] = pca_normals(
            np.concatenate([cloud, np.asarray(support, dtype=np.float64)]), k, query[redo])
    ray = query - np.asarray(origin, dtype=np.float64).reshape(1, 3)
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    c = np.abs(np.einsum("ni,ni->n", ray, normals))
    cos[np.flatnonzero(finite)] = np.where(valid, np.clip(c, floor, 1.0), 1.0)
    return cos

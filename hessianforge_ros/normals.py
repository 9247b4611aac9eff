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


def incidence_cosines(points: np.ndarray, origin: np.ndarray, k: int, floor: float,
                      index: np.ndarray | None = None) -> np.ndarray:
    """|cos| of the angle between each hit's ray and its surface normal, in [floor, 1].

    Args: points (N,3) hits (m) and origin (3,) sensor position (m), in one frame; k neighbours per
    normal; floor: the smallest cosine returned (a ray exactly along the surface gives no label);
    index (M,) the hits to return cosines for (None: all), their neighbours taken from all points.
    Returns (M,) cosines; rays without a valid normal get 1 (the projective label).
    """
    points = np.asarray(points, dtype=np.float64)
    query = points if index is None else points[np.asarray(index)]
    cos = np.ones(query.shape[0])
    cloud = points[np.isfinite(points).all(axis=1)]
    finite = np.isfinite(query).all(axis=1)
    if not finite.any():
        return cos
    normals, valid = pca_normals(cloud, k, query[finite])
    ray = query[finite] - np.asarray(origin, dtype=np.float64).reshape(1, 3)
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    c = np.abs(np.einsum("ni,ni->n", ray, normals))
    cos[np.flatnonzero(finite)] = np.where(valid, np.clip(c, floor, 1.0), 1.0)
    return cos

"""Smoothness: the discrete mean curvature of a mesh, averaged where the ground truth is flat.

Lengths are metres unless a name says otherwise (``_cm``); point arrays are float ``(N, 3)``.
"""

from __future__ import annotations

import math

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..refine import laplacian_vectors
from .reference import Reference, sample_mesh
from .region import voxel_down_sample


def vertex_mean_curvature(mesh: trimesh.Trimesh) -> np.ndarray:
    """Absolute discrete mean curvature of every vertex (1/m).

    With the cotangent weights w_ij = cot(a_ij) + cot(b_ij) of the two angles facing edge ij,
    the mean-curvature normal is 2 H n = (1 / (2 A_i)) sum_j w_ij (x_i - x_j), hence
    |H_i| = ||sum_j w_ij (x_j - x_i)|| / (4 A_i). A_i is the barycentric area (one third of the
    incident faces' areas). H is the mean of the principal curvatures: 1/r on a sphere of radius
    r, 0 on a plane.

    Returns:
        ``(V,)`` float64 |H|; NaN at vertices on a boundary or non-manifold edge (where the
        formula measures the rim, not the surface), and at vertices without area.
    """
    laplace, rim, area = laplacian_vectors(mesh.vertices, mesh.faces, drop_slivers=True)
    curvature = np.full(len(area), np.nan)
    ok = ~rim & (area > 0)
    # the Laplacian's weights are (cot a + cot b) / 2: |H| = ||2 L v|| / (4 A)
    curvature[ok] = np.linalg.norm(laplace[ok], axis=1) / (2.0 * area[ok])
    return curvature


def mean_abs_curvature(mesh: trimesh.Trimesh, vertex_mask: np.ndarray | None = None) -> float:
    """Mean absolute discrete mean curvature (1/m) over the selected vertices.

    Args:
        mesh: the predicted mesh.
        vertex_mask: ``(V,)`` bool selecting the vertices, e.g. ``flat_region_mask(mesh.vertices,
            gt)``; None selects all. Rim vertices (see :func:`vertex_mean_curvature`) never count.

    Returns:
        The mean; NaN when no selected vertex has a curvature.
    """
    curvature = vertex_mean_curvature(mesh)
    if vertex_mask is not None:
        vertex_mask = np.asarray(vertex_mask, dtype=bool)
        if vertex_mask.shape != curvature.shape:
            raise ValueError(f"vertex_mask has shape {vertex_mask.shape}, the mesh has "
                             f"{len(curvature)} vertices")
        curvature = curvature[vertex_mask]
    curvature = curvature[np.isfinite(curvature)]
    return float(curvature.mean()) if len(curvature) else math.nan


def flat_region_mask(points: np.ndarray, gt: Reference, radius: float = 0.5,
                     max_variation: float = 0.005, max_distance: float = 0.2,
                     seed: int = 0) -> np.ndarray:
    """Which points lie on a part of the GT that is planar (ground, walls, facades).

    Rule: a GT mesh is sampled (4 points per (radius / 2.5)**2), a GT cloud used as it is, and
    reduced to anchors by voxel down-sampling at ``radius / 2.5``. An anchor is planar when the
    anchors within ``radius`` of it (at least 6, at most the nearest 24) have surface variation
    l0 / (l0 + l1 + l2) <= ``max_variation``, with l0 <= l1 <= l2 the eigenvalues of their
    covariance. A query point is flat when it is closer than ``max_distance`` to a GT point and
    its nearest anchor is planar. Edges, corners, poles and vegetation give large variation; on
    a plane with noise s the variation is about 2 s**2 / radius**2, so the default tolerates
    about 2.5 cm of GT noise at the default radius.

    Args:
        points: ``(N, 3)`` query points (m), e.g. the predicted mesh's vertices.
        gt: GT mesh or ``(M, 3)`` point cloud (m).
        radius: neighbourhood radius of the planarity test (m).
        max_variation: largest surface variation counted as planar.
        max_distance: farthest a query point may be from the GT (m).
        seed: seed of the GT mesh's sampling.

    Returns:
        ``(N,)`` bool.
    """
    spacing = radius / 2.5
    if isinstance(gt, trimesh.Trimesh):
        gt_points = sample_mesh(gt, max(1, int(4.0 * gt.area / spacing**2)), seed)
    else:
        gt_points = np.asarray(gt, dtype=np.float64).reshape(-1, 3)
    points = np.asarray(points, dtype=np.float64)
    near, _ = cKDTree(gt_points).query(points, k=1, distance_upper_bound=max_distance,
                                       workers=-1)
    anchors = voxel_down_sample(gt_points, spacing)
    tree = cKDTree(anchors)
    planar = np.zeros(len(anchors), dtype=bool)
    padded = np.vstack([anchors, np.zeros((1, 3))])  # cKDTree reports missing neighbours as n
    chunk = 65536
    for start in range(0, len(anchors), chunk):
        block = anchors[start:start + chunk]
        dist, index = tree.query(block, k=24, distance_upper_bound=radius, workers=-1)
        weight = np.isfinite(dist).astype(np.float64)
        count = weight.sum(axis=1)
        neighbours = padded[index]
        mean = np.einsum("ak,akd->ad", weight, neighbours) / count[:, None]
        centred = (neighbours - mean[:, None, :]) * weight[:, :, None]
        covariance = np.einsum("aki,akj->aij", centred, centred) / count[:, None, None]
        eigen = np.linalg.eigvalsh(covariance)
        total = eigen.sum(axis=1)
        variation = np.where(total > 0, eigen[:, 0] / np.where(total > 0, total, 1.0), 1.0)
        planar[start:start + chunk] = (count >= 6) & (variation <= max_variation)
    _, nearest = tree.query(points, k=1, workers=-1)
    return (near < max_distance) & planar[nearest]

"""Ground truths and predictions as files and point sets: loading meshes and clouds,
sampling meshes uniformly by area.

Lengths are metres unless a name says otherwise (``_cm``); point arrays are float ``(N, 3)``.
"""

from __future__ import annotations

from pathlib import Path
import os

import numpy as np
import trimesh

from ..datasets.point_files import PointFileError, read_point_file


Reference = trimesh.Trimesh | np.ndarray
"""A ground truth: a triangle mesh, or an ``(N, 3)`` point cloud in metres."""


class EvalInputError(ValueError):
    """An input file is missing, unreadable, of the wrong kind, or empty; the message names it."""


def load_mesh(path: str | os.PathLike) -> trimesh.Trimesh:
    """Read a triangle mesh (any format trimesh reads; a multi-part scene is merged).

    Raises:
        EvalInputError: the file is missing, unreadable, not a triangle mesh, or has no faces.
    """
    geometry = _load(path)
    if isinstance(geometry, trimesh.Scene):
        if not geometry.geometry:
            raise EvalInputError(f"{path}: the file holds no geometry")
        geometry = geometry.to_geometry()
    if not isinstance(geometry, trimesh.Trimesh):
        raise EvalInputError(f"{path}: not a triangle mesh ({type(geometry).__name__})")
    if len(geometry.faces) == 0:
        raise EvalInputError(f"{path}: the mesh has no faces")
    return geometry


def load_reference(path: str | os.PathLike) -> Reference:
    """Read a ground truth: a triangle mesh, or a point cloud (``.ply``, ``.pcd``, ...) returned as
    ``(N, 3)`` float64.

    Raises:
        EvalInputError: the file is missing, unreadable, or holds no points or faces.
    """
    if Path(path).suffix.lower() == ".pcd" and Path(path).is_file():
        try:
            return read_point_file(path, points_only=True).xyz.astype(np.float64)
        except PointFileError as exc:
            raise EvalInputError(str(exc)) from None
    geometry = _load(path)
    if isinstance(geometry, trimesh.PointCloud):
        points = np.asarray(geometry.vertices, dtype=np.float64)
        if len(points) == 0:
            raise EvalInputError(f"{path}: the point cloud is empty")
        return points
    return load_mesh(path)


def _load(path: str | os.PathLike):
    if not Path(path).is_file():
        raise EvalInputError(f"{path}: no such file")
    try:
        return trimesh.load(path)
    except Exception as exc:  # trimesh raises many kinds for unreadable files
        raise EvalInputError(f"{path}: cannot read it as a mesh or point cloud ({exc})") from exc


def sample_mesh(mesh: trimesh.Trimesh, n: int, seed: int = 0) -> np.ndarray:
    """Sample ``n`` points uniformly by area on a triangle mesh.

    Args:
        mesh: the surface (m).
        n: number of points.
        seed: seed of the random generator.

    Returns:
        ``(n, 3)`` float64 points (m).

    Raises:
        ValueError: the mesh has no faces or zero area.
    """
    return sample_surface(mesh, n, seed)[0]


def sample_surface(mesh: trimesh.Trimesh, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`sample_mesh`'s points (the same ones for the same seed) and the ``(n,)`` index of
    the face each lies on."""
    return _sample_triangles(np.asarray(mesh.triangles, dtype=np.float64), n, seed, faces=True)


def _triangle_areas(triangles: np.ndarray) -> np.ndarray:
    """``(F,)`` areas (m^2) of ``(F, 3, 3)`` triangles."""
    return 0.5 * np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0],
                                         triangles[:, 2] - triangles[:, 0]), axis=1)


def _sample_triangles(triangles: np.ndarray, n: int, seed: int, faces: bool = False):
    """``n`` area-uniform points on ``(F, 3, 3)`` triangles; with ``faces``, also the ``(n,)``
    index of the triangle of each."""
    if len(triangles) == 0:
        raise ValueError("cannot sample a mesh without faces")
    edge1 = triangles[:, 1] - triangles[:, 0]
    edge2 = triangles[:, 2] - triangles[:, 0]
    area = _triangle_areas(triangles)
    total = area.sum()
    if not total > 0:
        raise ValueError("cannot sample a mesh of zero area")
    rng = np.random.default_rng(seed)
    face = np.minimum(np.searchsorted(np.cumsum(area), rng.random(n) * total, side="right"),
                      len(triangles) - 1)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0  # reflect the far half of the parallelogram back into the triangle
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    points = triangles[face, 0] + u[:, None] * edge1[face] + v[:, None] * edge2[face]
    return (points, face) if faces else points

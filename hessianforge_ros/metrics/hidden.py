"""Ground truth that no sensor can see: surface inside the scene's solids.

A scene built from overlapping parts keeps surface that lies within another part: the ground
under each car and building, the top of a car's body under its cabin, the walls two touching
buildings share, the half of a bush sunk into the ground. That surface is no part of the scene's
boundary, no ray reaches it, and a reconstruction that is right everywhere still misses it, so a
score counts it out.

Lengths are metres; point arrays are float ``(N, 3)``.
"""
from __future__ import annotations

import numpy as np
import trimesh

UP = np.array([0.0, 0.0, 1.0])


def inside_solids(mesh: trimesh.Trimesh, points: np.ndarray, faces: np.ndarray,
                  offset: float = 0.01) -> np.ndarray:
    """``(N,)`` bool: True where a point on ``mesh`` (``points`` on the faces ``faces`` (N,)),
    moved ``offset`` along its face's normal to the free side, lies inside a solid of the mesh.

    Inside means that the ray from there straight up (+z) leaves more solids than it enters:
    of the faces it crosses, more face up (crossed along their outward normal) than down. The
    test holds for closed parts, for parts open at the bottom that stand on the ground or sink
    into it, and for a ground sheet with its normals up (below it counts as inside: the ray
    leaves through it). It needs outward normals. Two coplanar faces at one crossing may count
    once; a point there can count as outside (as it did before this test).
    """
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    normals = mesh.face_normals[np.asarray(faces)]
    origins = points + offset * normals
    directions = np.broadcast_to(UP, origins.shape)
    tri, ray = RayMeshIntersector(mesh).intersects_id(origins, directions, multiple_hits=True)
    if len(tri) == 0:
        return np.zeros(len(points), dtype=bool)
    crossing = np.sign(mesh.face_normals[tri, 2])  # +1 leaving a solid, -1 entering one
    return np.bincount(ray, weights=crossing, minlength=len(points)) > 0.5

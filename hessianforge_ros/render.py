"""A shaded picture of a mesh, without a display or OpenGL: dense surface samples, each lit by its
triangle's normal (two lights, Lambert), splatted into an image through a z-buffer.

``render_mesh_png(mesh, path)`` looks down on the scene from the side and above (azimuth and
elevation in degrees, from +x towards +y), fitting the whole mesh in the frame.
"""
from __future__ import annotations

import os

import numpy as np
import trimesh

from .atomic import save_png

BACKGROUND = (1.0, 1.0, 1.0)
BASE_COLOUR = np.array([0.72, 0.74, 0.78])


def _camera(azimuth: float, elevation: float) -> np.ndarray:
    """(3,3) rows: image right, image up, viewing direction (into the scene), world frame."""
    az, el = np.radians(azimuth), np.radians(elevation)
    forward = -np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return np.stack([right, up, forward])


def render_mesh_png(mesh: trimesh.Trimesh, path: str | os.PathLike, width: int = 1600,
                    azimuth: float = -60.0, elevation: float = 45.0, samples: int = 4_000_000,
                    title: str | None = None, seed: int = 0) -> None:
    """Write a shaded PNG of ``mesh`` (m) to ``path`` (atomically); ``samples`` surface points are drawn, so keep them dense
    enough that neighbouring pixels meet (about 4 per pixel of surface)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len(mesh.faces) == 0:
        raise ValueError("the mesh has no faces to render")
    points, faces = trimesh.sample.sample_surface(mesh, samples, seed=seed)
    normals = mesh.face_normals[faces]
    cam = _camera(azimuth, elevation)
    normals = np.where((normals @ cam[2])[:, None] > 0, -normals, normals)  # face the camera
    light = [np.array([0.3, -0.5, 0.8]), np.array([-0.6, 0.4, 0.3])]
    shade = 0.25 + 0.6 * np.clip(normals @ (light[0] / np.linalg.norm(light[0])), 0, 1) \
        + 0.2 * np.clip(normals @ (light[1] / np.linalg.norm(light[1])), 0, 1)
    uvz = points @ cam.T  # image right, image up, depth
    lo, hi = uvz[:, :2].min(axis=0), uvz[:, :2].max(axis=0)
    scale = (width - 1) / max(hi[0] - lo[0], 1e-9)
    height = max(2, int(np.ceil((hi[1] - lo[1]) * scale)) + 1)
    col = np.clip(((uvz[:, 0] - lo[0]) * scale).astype(np.int64), 0, width - 1)
    row = np.clip(((hi[1] - uvz[:, 1]) * scale).astype(np.int64), 0, height - 1)
    pixel = row * width + col
    order = np.lexsort((uvz[:, 2], pixel))  # per pixel, the nearest sample first
    first = np.ones(order.size, dtype=bool)
    first[1:] = pixel[order][1:] != pixel[order][:-1]
    nearest = order[first]
    image = np.empty((height * width, 3))
    image[:] = BACKGROUND
    image[pixel[nearest]] = np.clip(shade[nearest, None] * BASE_COLOUR * 1.2, 0, 1)
    image = image.reshape(height, width, 3)
    dpi = 100
    fig = plt.figure(figsize=(width / dpi, height / dpi + (0.4 if title else 0)), dpi=dpi)
    ax = fig.add_axes((0, 0, 1, height / (height + (40 if title else 0))))
    ax.imshow(image, interpolation="nearest")
    ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=14)
    save_png(fig, path, dpi=dpi)

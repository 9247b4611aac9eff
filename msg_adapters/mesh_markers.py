"""Triangle mesh -> visualization_msgs/MarkerArray of TRIANGLE_LIST markers, for RViz.

A large mesh is cut into chunks of at most ``max_triangles`` faces; chunk k is the marker with id
k in namespace ``ns``, so ids stay stable from one update to the next and RViz replaces markers in
place. Chunks that existed in the previous update but not in this one get DELETE markers (never
DELETEALL, which would also wipe other namespaces' markers).

Speed: building geometry_msgs/Point objects dominates. One Point and one ColorRGBA is built per
*mesh vertex* (colours through a small quantised palette), and the triangle lists refer to those
shared objects, so a vertex used by six triangles is built once. Treat the returned messages as
read-only: editing one Point would move it in every triangle that uses it.
"""
from __future__ import annotations

import numpy as np

from .poses import seconds_to_time

# Control points of the height colormap (blue -> cyan -> green -> yellow -> red), RGB in [0, 1].
HEIGHT_COLORMAP = np.array([
    [0.19, 0.07, 0.60],
    [0.12, 0.47, 0.93],
    [0.10, 0.80, 0.75],
    [0.40, 0.90, 0.30],
    [0.95, 0.85, 0.15],
    [0.95, 0.45, 0.10],
    [0.70, 0.10, 0.05],
])
PALETTE_LEVELS = 256  # height colours in the palette
NORMAL_LEVELS = 17  # levels per RGB channel of normal colours (odd: n = 0 maps to 0.5)


def colormap(values: np.ndarray) -> np.ndarray:
    """(N,) values in [0, 1] (clipped) -> (N, 3) float RGB by piecewise-linear interpolation of
    ``HEIGHT_COLORMAP``."""
    stops = np.linspace(0.0, 1.0, len(HEIGHT_COLORMAP))
    v = np.clip(values, 0.0, 1.0)
    return np.stack([np.interp(v, stops, HEIGHT_COLORMAP[:, c]) for c in range(3)], axis=1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit area-weighted vertex normals of a mesh with (F, 3) faces; (0, 0, 0) for
    vertices in no face (or only in degenerate ones)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    face_normals = np.cross(b - a, c - a)  # length = 2 * area
    normals = np.zeros_like(vertices, dtype=np.float64)
    for k in range(3):
        for axis in range(3):
            normals[:, axis] += np.bincount(faces[:, k], weights=face_normals[:, axis],
                                            minlength=len(vertices))
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def height_range(vertices: np.ndarray) -> tuple[float, float]:
    """The heights (m) the height colormap spans: the 2nd and 98th percentile of z."""
    lo, hi = np.percentile(np.asarray(vertices)[:, 2], [2.0, 98.0]) if len(vertices) else (0.0, 1.0)
    return float(lo), float(hi)


def _palette_indices(vertices, faces, color_by: str, heights=None) -> tuple[np.ndarray, np.ndarray]:
    """Quantised per-vertex colours: ((P, 3) RGB palette, (V,) index into it per vertex);
    ``heights`` (lo, hi) m: the span of the height colormap (default: this mesh's)."""
    if color_by == "height":
        z = vertices[:, 2]
        lo, hi = heights if heights is not None else height_range(vertices)
        scaled = (z - lo) / (hi - lo) if hi > lo else np.full_like(z, 0.5)
        index = np.rint(np.clip(scaled, 0.0, 1.0) * (PALETTE_LEVELS - 1)).astype(np.int64)
        return colormap(np.linspace(0.0, 1.0, PALETTE_LEVELS)), index
    if color_by == "normal":
        cells = np.rint((vertex_normals(vertices, faces) + 1.0) / 2.0 * (NORMAL_LEVELS - 1))
        cells = cells.astype(np.int64)
        codes = (cells[:, 0] * NORMAL_LEVELS + cells[:, 1]) * NORMAL_LEVELS + cells[:, 2]
        used, index = np.unique(codes, return_inverse=True)
        rgb = np.stack([used // NORMAL_LEVELS**2, used // NORMAL_LEVELS % NORMAL_LEVELS,
                        used % NORMAL_LEVELS], axis=1) / (NORMAL_LEVELS - 1)
        return rgb, index.reshape(-1)
    raise ValueError(f"color_by must be 'height' or 'normal', got {color_by!r}")


def mesh_to_markers(vertices, faces, frame_id: str, stamp: float, max_triangles: int = 65536,
                    previous_ids=frozenset(), color_by: str = "height", ns: str = "mesh"):
    """Mesh -> (rclpy ``visualization_msgs.msg.MarkerArray``, set of marker ids now in use).

    Args:
        vertices: (V, 3) vertex positions (m) in ``frame_id`` (the map frame).
        faces: (F, 3) integer vertex indices per triangle; F may be 0 (empty mesh).
        frame_id: header frame id of every marker.
        stamp: header stamp (s).
        max_triangles: most triangles per marker.
        previous_ids: ids returned by the previous call for the same ``ns``; those not used now
            are deleted.
        color_by: per-vertex colour, ``'height'`` (colormap over z, 2nd..98th percentile) or
            ``'normal'`` (RGB = (n + 1) / 2 of the unit vertex normal).
        ns: marker namespace.

    Returns:
        (markers, ids): ADD markers with ids 0..K-1 for the K = ceil(F / max_triangles) chunks
        (identity pose, scale 1, opaque), then one DELETE marker per id in ``previous_ids`` that is
        not in ``ids``. An empty mesh gives only DELETE markers and an empty ``ids``.
    """
    from visualization_msgs.msg import MarkerArray

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {vertices.shape}")
    if faces.size == 0:
        faces = np.zeros((0, 3), dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must be an integer array of shape (F, 3), got {faces.shape} "
                         f"{faces.dtype}")
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ValueError(f"face indices must lie in 0..{len(vertices) - 1}")
    if max_triangles < 1:
        raise ValueError(f"max_triangles must be >= 1, got {max_triangles}")

    marker = _marker_factory(frame_id, stamp, ns)
    array = MarkerArray()
    ids = set()
    if len(faces):
        faces = faces.astype(np.int64)
        points, colors = _vertex_objects(vertices, faces, color_by, None)
        for k, start in enumerate(range(0, len(faces), max_triangles)):
            array.markers.append(_filled(marker(k, ADD), faces[start:start + max_triangles], points, colors))
            ids.add(k)
    for stale in sorted(set(previous_ids) - ids):
        array.markers.append(marker(stale, DELETE))
    return array, ids


ADD, DELETE = 0, 2  # visualization_msgs/Marker actions


def _marker_factory(frame_id: str, stamp: float, ns: str):
    """marker(id, action) -> an empty TRIANGLE_LIST Marker (identity pose, scale 1, opaque)."""
    from visualization_msgs.msg import Marker

    time_msg = seconds_to_time(stamp)

    def marker(marker_id: int, action: int) -> Marker:
        m = Marker(ns=ns, id=marker_id, type=Marker.TRIANGLE_LIST, action=action)
        m.header.frame_id = frame_id
        m.header.stamp = time_msg
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = 1.0
        m.color.r = m.color.g = m.color.b = m.color.a = 1.0
        return m
    return marker


def _vertex_objects(vertices, faces, color_by: str, heights):
    """One shared Point and ColorRGBA per vertex (see the module notes)."""
    from geometry_msgs.msg import Point
    from std_msgs.msg import ColorRGBA

    points = [Point(x=x, y=y, z=z, check_fields=False) for x, y, z in vertices.tolist()]
    rgb, color_index = _palette_indices(vertices, faces, color_by, heights)
    palette = [ColorRGBA(r=r, g=g, b=b, a=1.0, check_fields=False) for r, g, b in rgb.tolist()]
    return points, [palette[i] for i in color_index.tolist()]


def _filled(m, faces, points, colors):
    corners = faces.reshape(-1).tolist()
    m.points = [points[i] for i in corners]
    m.colors = [colors[i] for i in corners]
    return m


def tiles_to_markers(tiles, removed, frame_id: str, stamp: float, heights, color_by: str = "height",
                     ns: str = "mesh"):
    """Tiles of a mesh (``tiles.MeshTiles``) -> rclpy ``visualization_msgs.msg.MarkerArray``: one
    ADD marker per tile of ``tiles`` ({id: (vertices (V,3) m, faces (F,3))}), its id the tile's,
    and one DELETE marker per id in ``removed``. ``heights`` (lo, hi) m: the span of the height
    colormap, the same for every tile (``height_range`` of the whole mesh)."""
    from visualization_msgs.msg import MarkerArray

    marker = _marker_factory(frame_id, stamp, ns)
    array = MarkerArray()
    for tile, (vertices, faces) in sorted(tiles.items()):
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        points, colors = _vertex_objects(vertices, faces, color_by, heights)
        array.markers.append(_filled(marker(int(tile), ADD), faces, points, colors))
    array.markers.extend(marker(int(tile), DELETE) for tile in sorted(removed))
    return array

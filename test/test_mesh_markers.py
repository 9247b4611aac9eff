"""Mesh -> TRIANGLE_LIST marker chunks: counts, ids, deletions, geometry, colours."""
import numpy as np
import pytest
from visualization_msgs.msg import Marker

from msg_adapters.mesh_markers import colormap, mesh_to_markers, vertex_normals


def grid_mesh(n):
    """(n*n, 3) vertices on a wavy grid, 2*(n-1)^2 triangles."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    vertices = np.stack([i.ravel() * 0.1, j.ravel() * 0.1, np.sin(i.ravel() * 0.3)], axis=1)
    a = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    faces = np.concatenate([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)])
    return vertices, faces


def corners(marker):
    return np.array([[p.x, p.y, p.z] for p in marker.points])


def test_chunks_ids_and_geometry():
    vertices, faces = grid_mesh(12)  # 242 triangles
    array, ids = mesh_to_markers(vertices, faces, "map", 3.5, max_triangles=100)
    assert ids == {0, 1, 2}
    assert [m.id for m in array.markers] == [0, 1, 2]
    assert [len(m.points) for m in array.markers] == [300, 300, 126]
    for m in array.markers:
        assert (m.type, m.action, m.ns, m.header.frame_id) == (Marker.TRIANGLE_LIST, Marker.ADD,
                                                              "mesh", "map")
        assert m.header.stamp.sec == 3 and m.header.stamp.nanosec == 500_000_000
        assert m.pose.orientation.w == 1.0 and m.pose.position.x == 0.0
        assert (m.scale.x, m.scale.y, m.scale.z) == (1.0, 1.0, 1.0)
        assert len(m.colors) == len(m.points)
    got = np.concatenate([corners(m) for m in array.markers])
    np.testing.assert_array_equal(got, vertices[faces.reshape(-1)])


def test_ids_stable_and_vanished_chunks_deleted():
    vertices, faces = grid_mesh(12)
    _, first = mesh_to_markers(vertices, faces, "map", 0.0, max_triangles=100)
    array, second = mesh_to_markers(vertices, faces[:150], "map", 1.0, max_triangles=100,
                                    previous_ids=first, ns="surface")
    assert second == {0, 1}
    assert [(m.id, m.action, m.ns) for m in array.markers] == [
        (0, Marker.ADD, "surface"), (1, Marker.ADD, "surface"), (2, Marker.DELETE, "surface")]
    again, third = mesh_to_markers(vertices, faces[:150], "map", 2.0, max_triangles=100,
                                   previous_ids=second)
    assert third == second and all(m.action == Marker.ADD for m in again.markers)


def test_empty_mesh_gives_only_deletes():
    array, ids = mesh_to_markers(np.zeros((0, 3)), np.zeros((0, 3), int), "map", 0.0,
                                 previous_ids={0, 1})
    assert ids == set()
    assert [(m.id, m.action) for m in array.markers] == [(0, Marker.DELETE), (1, Marker.DELETE)]
    assert mesh_to_markers(np.zeros((0, 3)), [], "map", 0.0)[0].markers == []


def test_height_colours_follow_z():
    vertices, faces = grid_mesh(20)
    array, _ = mesh_to_markers(vertices, faces, "map", 0.0)
    marker = array.markers[0]
    z = corners(marker)[:, 2]
    rgb = np.array([[c.r, c.g, c.b, c.a] for c in marker.colors])
    assert np.all(rgb[:, 3] == 1.0) and rgb.min() >= 0.0 and rgb.max() <= 1.0
    # Lowest vertices take the first colormap stop, highest the last.
    np.testing.assert_allclose(rgb[np.argmin(z), :3], colormap(np.array([0.0]))[0], atol=1e-6)
    np.testing.assert_allclose(rgb[np.argmax(z), :3], colormap(np.array([1.0]))[0], atol=1e-6)
    # Equal heights, equal colours.
    same = z == z[0]
    assert len({(c.r, c.g, c.b) for c, s in zip(marker.colors, same) if s}) == 1


def test_normal_colours_and_vertex_normals():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]], float)
    faces = np.array([[0, 1, 2]])
    np.testing.assert_allclose(vertex_normals(vertices, faces),
                               [[0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 0]])
    array, _ = mesh_to_markers(vertices, faces, "map", 0.0, color_by="normal")
    for c in array.markers[0].colors:
        assert (c.r, c.g, c.b) == (0.5, 0.5, 1.0)  # (n + 1) / 2


def test_invalid_arguments():
    vertices, faces = grid_mesh(3)
    with pytest.raises(ValueError, match="color_by"):
        mesh_to_markers(vertices, faces, "map", 0.0, color_by="curvature")
    with pytest.raises(ValueError, match="face indices"):
        mesh_to_markers(vertices, faces + 100, "map", 0.0)
    with pytest.raises(ValueError, match="faces"):
        mesh_to_markers(vertices, faces.astype(float), "map", 0.0)
    with pytest.raises(ValueError, match="vertices"):
        mesh_to_markers(vertices[:, :2], faces, "map", 0.0)

"""A mesh cut into tiles that keep their ids, and the node's incremental mesh markers."""
import numpy as np
import pytest
import trimesh

from hessianforge_ros.tiles import MeshTiles


def grid_mesh(nx: int, ny: int, spacing: float = 0.5, z=None) -> trimesh.Trimesh:
    """A flat grid of (nx+1) x (ny+1) vertices 0.3 m up (inside the tiles' layer, not on its
    face), two triangles per square; ``z`` (rows) heights added."""
    x, y = np.meshgrid(np.arange(nx + 1) * spacing, np.arange(ny + 1) * spacing, indexing="ij")
    heights = 0.3 + (np.zeros_like(x) if z is None else z)
    vertices = np.stack([x, y, heights], -1).reshape(-1, 3)
    i = np.arange(nx)[:, None] * (ny + 1) + np.arange(ny)[None, :]
    a, b, c, d = i, i + ny + 1, i + ny + 2, i + 1
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return trimesh.Trimesh(vertices, faces, process=False)


def test_tiles_hold_every_triangle_once_with_stable_ids():
    mesh = grid_mesh(16, 8)  # 8 m x 4 m in 2 m tiles: 4 x 2 tiles
    tiles = MeshTiles(2.0)
    changed, removed = tiles.update(mesh.vertices, mesh.faces)
    assert len(changed) == 8 and not removed
    assert sum(len(f) for _, f in changed.values()) == len(mesh.faces)
    for vertices, faces in changed.values():  # each tile's triangles lie in its 2 m square
        centroids = vertices[faces].mean(axis=1)
        assert np.ptp(np.floor(centroids[:, :2] / 2.0), axis=0).max() == 0
    again, removed = tiles.update(mesh.vertices, mesh.faces)
    assert again == {} and removed == set()  # nothing changed, nothing sent


def test_only_the_tiles_that_changed_are_sent_and_gone_ones_removed():
    mesh = grid_mesh(16, 8)
    tiles = MeshTiles(2.0)
    first, _ = tiles.update(mesh.vertices, mesh.faces)
    ids = {tuple(np.floor(v[f].mean(axis=1)[0, :2] / 2.0).astype(int)): t for t, (v, f) in first.items()}
    z = np.zeros((17, 9))
    z[0:3, 0:3] = 0.1  # a bump in the first tile only (x, y < 1 m)
    bumped = grid_mesh(16, 8, z=z)
    changed, removed = tiles.update(bumped.vertices, bumped.faces)
    assert set(changed) == {ids[(0, 0)]} and not removed
    # the mesh loses its last metres in x: the tiles there are removed, their ids never reused
    shorter = grid_mesh(12, 8, z=z[:13])
    changed, removed = tiles.update(shorter.vertices, shorter.faces)
    assert removed == {ids[(3, 0)], ids[(3, 1)]} and not changed
    back, _ = tiles.update(bumped.vertices, bumped.faces)
    assert set(back) == {ids[(3, 0)], ids[(3, 1)]}
    assert set(tiles.current) == set(first)


def test_a_tile_that_moved_less_than_the_tolerance_is_not_sent_again():
    mesh = grid_mesh(16, 8)
    tiles = MeshTiles(2.0, tolerance=0.01)
    tiles.update(mesh.vertices, mesh.faces)
    sent = {t: v.copy() for t, (v, _) in tiles.current.items()}
    jitter = np.random.default_rng(0).normal(0.0, 1e-4, mesh.vertices.shape)  # training's drift
    changed, removed = tiles.update(mesh.vertices + jitter, mesh.faces)
    assert changed == {} and removed == set()
    assert all(np.array_equal(tiles.current[t][0], v) for t, v in sent.items())  # the sent ones kept
    z = np.zeros((17, 9))
    z[14:, 6:] = 0.05  # a 5 cm step in the far corner: one tile
    changed, _ = tiles.update(grid_mesh(16, 8, z=z).vertices, mesh.faces)
    assert len(changed) == 1


def test_tile_markers_add_and_delete_by_tile_id_with_one_colour_scale():
    pytest.importorskip("visualization_msgs")
    from visualization_msgs.msg import Marker

    from msg_adapters.mesh_markers import height_range, tiles_to_markers

    z = np.linspace(0.0, 1.5, 17)[:, None] * np.ones((1, 9))
    mesh = grid_mesh(16, 8, z=z)
    tiles = MeshTiles(2.0)
    changed, _ = tiles.update(mesh.vertices, mesh.faces)
    markers = tiles_to_markers(changed, {99}, "map", 1.5, height_range(mesh.vertices))
    adds = [m for m in markers.markers if m.action == Marker.ADD]
    assert sorted(m.id for m in adds) == sorted(changed)
    assert [m.id for m in markers.markers if m.action == Marker.DELETE] == [99]
    assert all(m.header.frame_id == "map" and m.type == Marker.TRIANGLE_LIST for m in markers.markers)
    assert sum(len(m.points) for m in adds) == 3 * len(mesh.faces)
    # one colour scale for all tiles: equal heights, equal colours, whichever tile they are in
    colour = {}
    for m in adds:
        for p, c in zip(m.points, m.colors):
            colour.setdefault(round(p.z, 6), set()).add((c.r, c.g, c.b))
    assert all(len(c) == 1 for c in colour.values())

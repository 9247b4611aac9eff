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


def by_square(mesh: trimesh.Trimesh, edge: float = 2.0) -> dict:
    """The mesh cut into blocks of ``edge`` m by face centroid, as the mesher's blocks hold it."""
    block = np.floor(mesh.triangles_center / edge).astype(int)
    out = {}
    for key in {tuple(b) for b in block}:
        faces = mesh.faces[(block == key).all(axis=1)]
        used, local = np.unique(faces, return_inverse=True)
        out[key] = (mesh.vertices[used], local.reshape(-1, 3))
    return out


def test_tiles_keep_their_ids_and_only_changed_blocks_are_sent():
    tiles = MeshTiles()
    blocks = by_square(grid_mesh(16, 8))  # 8 m x 4 m: 4 x 2 blocks
    changed, removed = tiles.update(blocks)
    assert len(changed) == 8 and not removed and tiles.size()[1] == 2 * 16 * 8
    ids = {key: tile for tile, (v, f) in changed.items() for key in blocks if blocks[key][0] is v}
    assert sorted(ids.values()) == list(range(8))
    again, removed = tiles.update(blocks)
    assert again == {} and removed == set()  # nothing changed, nothing sent

    z = np.zeros((17, 9))
    z[0:3, 0:3] = 0.1  # a bump in the first block only (x, y < 1 m)
    bumped = by_square(grid_mesh(16, 8, z=z))
    changed, removed = tiles.update({(0, 0, 0): bumped[(0, 0, 0)], (1, 0, 0): bumped[(1, 0, 0)]})
    assert set(changed) == {ids[(0, 0, 0)]} and not removed
    # blocks that lost their mesh are removed, their ids never reused; the others stay
    changed, removed = tiles.update({}, gone=[(3, 0, 0), (3, 1, 0), (9, 9, 9)])
    assert removed == {ids[(3, 0, 0)], ids[(3, 1, 0)]} and not changed
    assert len(tiles.current) == 6
    back, _ = tiles.update({(3, 0, 0): blocks[(3, 0, 0)]})
    assert set(back) == {ids[(3, 0, 0)]}
    assert len(tiles.sample_vertices(20)) < tiles.size()[0] and len(tiles.sample_vertices(10**6)) == tiles.size()[0]


def test_a_tile_that_moved_less_than_the_tolerance_is_not_sent_again():
    mesh = grid_mesh(16, 8)
    tiles = MeshTiles(tolerance=0.01)
    tiles.update(by_square(mesh))
    sent = {t: v.copy() for t, (v, _) in tiles.current.items()}
    jitter = np.random.default_rng(0).normal(0.0, 1e-4, mesh.vertices.shape)  # training's drift
    changed, removed = tiles.update(by_square(trimesh.Trimesh(mesh.vertices + jitter, mesh.faces, process=False)))
    assert changed == {} and removed == set()
    assert all(np.array_equal(tiles.current[t][0], v) for t, v in sent.items())  # the sent ones kept
    z = np.zeros((17, 9))
    z[14:, 6:] = 0.05  # a 5 cm step in the far corner: one block
    changed, _ = tiles.update(by_square(grid_mesh(16, 8, z=z)))
    assert len(changed) == 1


def test_tile_markers_add_and_delete_by_tile_id_with_one_colour_scale():
    pytest.importorskip("visualization_msgs")
    from visualization_msgs.msg import Marker

    from msg_adapters.mesh_markers import height_range, tiles_to_markers

    z = np.linspace(0.0, 1.5, 17)[:, None] * np.ones((1, 9))
    mesh = grid_mesh(16, 8, z=z)
    tiles = MeshTiles()
    changed, _ = tiles.update(by_square(mesh))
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

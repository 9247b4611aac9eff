"""Morton codes, hash-table lookups and interpolation of the feature octree."""
import numpy as np
import pytest
import torch

from hessianforge_ros import morton
from hessianforge_ros.config import OctreeConfig
from hessianforge_ros.octree import FeatureOctree


def test_morton_round_trip_random_and_boundary():
    g = torch.Generator().manual_seed(0)
    ijk = torch.randint(morton.LOW, morton.HIGH + 1, (50000, 3), generator=g)
    edges = torch.tensor([[morton.LOW] * 3, [morton.HIGH] * 3, [0, 0, 0], [-1, -1, -1],
                          [morton.LOW, 0, morton.HIGH], [morton.HIGH, morton.LOW, -1]])
    ijk = torch.cat([ijk, edges])
    codes = morton.encode(ijk)
    assert (codes >= 0).all()
    assert torch.equal(morton.decode(codes), ijk)
    assert torch.unique(codes).numel() == torch.unique(ijk, dim=0).shape[0]


def test_morton_interleaves_bits_in_xyz_order():
    o = morton.OFFSET
    base = morton.encode(torch.tensor([[-o, -o, -o]]))
    assert int(base) == 0
    for axis, bit in ((0, 1), (1, 2), (2, 4)):
        p = torch.tensor([[-o, -o, -o]]); p[0, axis] += 1
        assert int(morton.encode(p)) == bit


def test_morton_rejects_out_of_range():
    with pytest.raises(ValueError, match="outside the Morton range"):
        morton.encode(torch.tensor([[morton.HIGH + 1, 0, 0]]))


def _tree(levels=3, leaf=0.25, dim=4, **kw):
    return FeatureOctree(OctreeConfig(leaf_size=leaf, levels=levels, feature_dim=dim, feature_init_std=1.0, **kw))


def test_trilinear_reproduces_a_linear_field_exactly():
    tree = _tree()
    pts = torch.rand(2000, 3) * 6 - 3
    tree.allocate(pts)
    a, b = torch.tensor([0.3, -1.2, 2.0]), 0.7
    with torch.no_grad():  # set every corner feature to the linear field at the corner
        for level in range(tree.levels):
            codes = tree.corners[level].keys
            corner_xyz = morton.decode(codes).float() * tree.node_size(level)
            rows = tree.corners[level].values
            tree.features[level][rows] = (corner_xyz @ a + b)[:, None].expand(-1, tree.dim)
    q = pts[:500] + torch.rand(500, 3) * 0.01
    feats, inside = tree.interpolate(q)
    expected = q @ a + b
    for level in range(tree.levels):
        err = (feats[inside, level, 0] - expected[inside]).abs().max()
        assert err < 1e-4, f"level {level}: {err}"
    assert inside.float().mean() > 0.9


def test_query_matches_brute_force_reference():
    tree = _tree(levels=2, leaf=0.5, dim=3)
    g = torch.Generator().manual_seed(1)
    alloc = torch.rand(300, 3, generator=g) * 8 - 4
    tree.allocate(alloc[:150])
    tree.allocate(alloc[150:])  # a second allocation must keep earlier rows valid
    # Reference: Python dicts from integer corner coordinates to feature rows.
    ref = []
    for level in range(tree.levels):
        table = {}
        for code, row in zip(tree.corners[level].keys.tolist(), tree.corners[level].values.tolist()):
            table[tuple(morton.decode(torch.tensor(code)).tolist())] = tree.features[level][row].detach()
        ref.append(table)
    leaves = {tuple(np.floor(p / 0.5).astype(int)) for p in alloc.numpy()}
    q = torch.cat([alloc + (torch.rand(300, 3, generator=g) - 0.5) * 0.4, torch.rand(200, 3, generator=g) * 12 - 6])
    feats, weights, inside = tree.query(q)
    for n, p in enumerate(q.numpy()):
        leaf = tuple(np.floor(p / 0.5).astype(int))
        assert bool(inside[n]) == (leaf in leaves)
        if not inside[n]:
            continue
        for level in range(tree.levels):
            size = 0.5 * 2**level
            base = np.floor(p / size).astype(int)
            frac = p / size - base
            for c in range(8):
                off = np.array([(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1])
                w = np.prod(np.where(off == 1, frac, 1 - frac))
                assert torch.allclose(feats[n, level, c], ref[level][tuple(base + off)])
                assert abs(float(weights[n, level, c]) - w) < 1e-5


def test_memory_grows_with_surface_not_volume():
    tree = _tree(levels=3, leaf=0.2, dim=8)
    plane = torch.rand(20000, 3) * torch.tensor([20.0, 20.0, 0.0])
    tree.allocate(plane)
    one_plane = tree.memory_bytes()
    tree.allocate(plane + torch.tensor([0.0, 0.0, 15.0]))  # a second plane far above: doubles, no fill
    assert 1.7 < tree.memory_bytes() / one_plane < 2.3
    assert tree.num_leaves() < 2 * (20 / 0.2 + 1) ** 2 * 1.05


def test_state_round_trip_preserves_queries():
    tree = _tree()
    pts = torch.rand(500, 3) * 4
    tree.allocate(pts)
    twin = FeatureOctree.from_state(tree.state())
    a, _ = tree.interpolate(pts)
    b, _ = twin.interpolate(pts)
    assert torch.allclose(a, b)


def test_leaves_count_their_training_samples_and_keep_the_count_in_state():
    tree = FeatureOctree(OctreeConfig(leaf_size=0.5, levels=2, feature_dim=2))
    pts = torch.tensor([[0.1, 0.1, 0.1], [0.2, 0.3, 0.1], [1.2, 0.1, 0.1], [5.0, 5.0, 5.0]])
    tree.allocate(pts[:3])
    tree.add_support(pts)  # the last point has no leaf: ignored
    tree.add_support(pts[:1])
    assert tree.support(pts).tolist() == [3, 3, 1, 0]
    again = FeatureOctree.from_state(tree.state())
    assert again.support(pts).tolist() == [3, 3, 1, 0]
    old_map = tree.state()
    del old_map["leaf_support"]  # a map saved before leaves counted samples: all were sampled
    assert FeatureOctree.from_state(old_map).support(pts).tolist() == [1, 1, 1, 0]
    tree.allocate(torch.tensor([[-3.0, 0.0, 0.0]]))  # growth keeps the counts with their leaves
    assert tree.support(torch.cat([pts, torch.tensor([[-3.0, 0.0, 0.0]])])).tolist() == [3, 3, 1, 0, 0]


def test_leaves_seen_free_are_kept_apart_from_allocation_and_in_state():
    tree = FeatureOctree(OctreeConfig(leaf_size=0.5, levels=2, feature_dim=2))
    pts = torch.tensor([[0.1, 0.1, 0.1], [1.2, 0.1, 0.1], [5.0, 5.0, 5.0], [-0.1, 0.1, 0.1]])
    tree.allocate(pts[:2])
    tree.add_seen(pts[1:3])  # seen free: allocated or not
    tree.add_seen(pts[1:2])  # marking twice changes nothing
    assert tree.seen_free(pts).tolist() == [False, True, True, False]
    assert len(tree.seen) == 2
    tree.allocate(pts[3:])  # growth leaves the marks alone
    assert FeatureOctree.from_state(tree.state()).seen_free(pts).tolist() == [False, True, True, False]
    old_map = tree.state()
    del old_map["seen_leaves"]  # a map saved before leaves were marked: every allocated leaf is seen
    assert FeatureOctree.from_state(old_map).seen_free(pts).tolist() == [True, True, False, True]


def test_leaves_mark_their_hit_cells_and_keep_them_in_state_parts_and_copies():
    tree = FeatureOctree(OctreeConfig(leaf_size=0.4, levels=2, feature_dim=2))
    hits = torch.tensor([[0.05, 0.05, 0.05], [0.06, 0.04, 0.09], [0.35, 0.15, 0.25], [1.0, 0.12, 0.12],
                         [5.0, 5.0, 5.0]])
    tree.allocate(hits[:4])
    tree.mark_hits(hits)  # the last hit has no leaf: ignored
    tree.mark_hits(hits[:1])  # marking twice changes nothing
    cells = [[0.05, 0.05, 0.05], [0.35, 0.15, 0.25], [1.05, 0.15, 0.15]]  # quarter-leaf cell centres
    def centres(octree, codes=None):
        codes = octree.leaves.keys if codes is None else codes
        return sorted(np.round(octree.hit_cells_at(codes).numpy(), 6).tolist())

    assert centres(tree) == sorted(cells)
    assert centres(tree, tree.leaf_codes(hits[:1])) == sorted(cells[:2])  # the first leaf's
    assert centres(FeatureOctree.from_state(tree.state())) == sorted(cells)
    assert centres(tree.copy()) == sorted(cells)
    ids, _ = tree.leaves.find(tree.leaf_codes(hits[3:4]))
    part, _ = tree.part_state(ids, torch.zeros(0, dtype=torch.int64))
    tree.drop(ids, torch.zeros(0, dtype=torch.int64))
    assert centres(tree) == sorted(cells[:2])
    tree.merge(part)
    assert centres(tree) == sorted(cells)
    old_map = tree.state()
    del old_map["leaf_hits"]  # a map saved before leaves marked hits: every cell counts as hit
    assert len(centres(FeatureOctree.from_state(old_map))) == 64 * 2


@pytest.mark.parametrize("min_merge", [4, 1 << 16])
def test_sorted_keys_match_a_dict_through_inserts_finds_and_merges(monkeypatch, min_merge):
    from hessianforge_ros import sorted_keys

    monkeypatch.setattr(sorted_keys, "MIN_MERGE", min_merge)  # 4: merges happen all along
    table, reference = sorted_keys.SortedKeys(torch.device("cpu")), {}
    rng = np.random.default_rng(8)
    for _ in range(60):
        candidates = torch.from_numpy(rng.integers(-500, 500, rng.integers(1, 40)))
        new = table.missing(candidates)
        assert new.tolist() == sorted(set(candidates.tolist()) - set(reference))
        values = torch.from_numpy(rng.integers(0, 10**6, new.numel()))
        table.insert(new, values)
        reference.update(zip(new.tolist(), values.tolist()))
        query = torch.from_numpy(rng.integers(-600, 600, 50))
        found_values, found = table.find(query)
        for q, v, f in zip(query.tolist(), found_values.tolist(), found.tolist()):
            assert f == (q in reference) and v == reference.get(q, 0)
        assert len(table) == len(reference)
    assert table.keys.tolist() == sorted(reference)
    assert table.values.tolist() == [reference[k] for k in sorted(reference)]
    assert table.nbytes() == 16 * len(reference)

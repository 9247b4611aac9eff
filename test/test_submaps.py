"""Regions of the map swapped to disk and back: nothing of the field, Adam or the mesh is lost."""
import numpy as np
import pytest
import torch

from hessianforge_ros import morton
from hessianforge_ros.mapper import Mapper
from hessianforge_ros.simulation import analytic as scenes
from test_training import TRAJECTORY, small_config

REGION = {"submaps.region_size": 3.0, "submaps.keep_radius": 0.0}  # 3.2 m regions (0.2 m leaves)


@pytest.fixture(scope="module")
def trained():
    """A mapper after three scans and a few steps, and the exact surface it saw (M,3)."""
    mapper = Mapper(small_config(**REGION, **{"trainer.steps_per_scan": 10}), use_odometry=False)
    rng = np.random.default_rng(0)
    exact = []
    for origin in TRAJECTORY[:3]:
        noisy, surface = scenes.scan(origin, noise=0.02, rng=rng, max_range=8.0)
        mapper.integrate(noisy, origin)
        exact.append(surface)
    return mapper, np.concatenate(exact)[::7]


def corner_state(mapper):
    """{level: {corner code: (feature, first moment, second moment)}} of the whole octree."""
    octree, adam = mapper.trainer.field.octree, mapper.trainer.feature_optimizer
    out = {}
    for level, table in enumerate(octree.corners):
        rows = table.values
        m, v = adam.rows(level, rows, octree.features[level])
        out[level] = dict(zip(table.keys.tolist(), zip(octree.features[level].detach()[rows], m, v)))
    return out


def busiest_region(mapper):
    sub = mapper.submaps
    keys = mapper.trainer.field.octree.leaves.keys.numpy() >> (3 * sub.shift)
    values, counts = np.unique(keys, return_counts=True)
    return int(values[np.argmax(counts)])


def test_a_region_swapped_out_and_back_gives_the_same_field_moments_and_leaves(trained, tmp_path):
    mapper, exact = trained
    mapper.submaps._folder = tmp_path
    sub, octree, tr = mapper.submaps, mapper.trainer.field.octree, mapper.trainer
    sub.resident = set(int(k) for k in sub.keys(octree.leaves.keys))
    key = busiest_region(mapper)
    # a swap leaves the matrices without spare rows: leaves allocated after it, before the next
    # step, have rows that Adam has no moments for yet
    sub.swap_out(tr, [min(k for k in sub.resident if k != key)])
    rng = np.random.default_rng(3)
    octree.allocate(torch.from_numpy(scenes.scan(TRAJECTORY[3], rng=rng, max_range=8.0)[1].astype(np.float32)))
    assert any(octree.features[n].shape[0] > tr.feature_optimizer.exp_avg[n].shape[0] for n in range(octree.levels))
    points = torch.from_numpy(exact.astype(np.float32))
    in_region = (octree.leaf_codes(points) >> (3 * sub.shift)) == key
    before_sdf, before_inside = mapper.trainer.field.query(points)
    before = corner_state(mapper)
    leaves, seen = octree.leaves.keys.clone(), octree.seen.keys.clone()
    support = octree.support(points)
    hits = octree.hit_cells_at(octree.leaves.keys)
    assert len(hits) > 100
    replay_before = len(tr.replay)

    sub.swap_out(tr, [key])
    assert sub.swapped and (tmp_path / f"region-{key}.pt").exists()
    assert octree.num_leaves() < leaves.numel()
    assert not ((octree.leaves.keys >> (3 * sub.shift)) == key).any()
    assert len(tr.replay) < replay_before
    # the rest of the map answers as before, the region no more
    sdf, inside = mapper.trainer.field.query(points)
    assert not inside[in_region].any()
    assert torch.equal(inside[~in_region], before_inside[~in_region])
    assert torch.allclose(sdf[~in_region & inside], before_sdf[~in_region & inside])

    sub.swap_in(tr, key)
    assert torch.equal(octree.leaves.keys, leaves) and torch.equal(octree.seen.keys, seen)
    assert torch.equal(octree.support(points), support)
    assert torch.equal(octree.hit_cells_at(octree.leaves.keys), hits)
    sdf, inside = mapper.trainer.field.query(points)
    assert torch.equal(inside, before_inside)
    assert torch.allclose(sdf[inside], before_sdf[inside])
    after = corner_state(mapper)
    for level in before:
        assert after[level].keys() == before[level].keys()
        for code, values in before[level].items():
            assert all(torch.equal(a, b) for a, b in zip(after[level][code], values))
    mapper.train(3)  # the renumbered rows train on
    assert np.isfinite(mapper.stats.last_losses["total"])


def test_corners_trained_while_their_region_was_out_keep_their_new_values(trained, tmp_path):
    mapper, _ = trained
    mapper.submaps._folder = tmp_path
    sub, octree, tr = mapper.submaps, mapper.trainer.field.octree, mapper.trainer
    key = busiest_region(mapper)
    sub.swap_out(tr, [key])
    # a corner the region shares with resident leaves is trained on; swapping in keeps it
    level = octree.levels - 1
    with torch.no_grad():
        octree.features[level][:] += 1.0
    moved = dict(zip(octree.corners[level].keys.tolist(), octree.features[level].detach()[octree.corners[level].values]))
    sub.swap_in(tr, key)
    table = octree.corners[level]
    now = dict(zip(table.keys.tolist(), octree.features[level].detach()[table.values]))
    assert all(torch.equal(now[code], value) for code, value in moved.items())
    with torch.no_grad():
        octree.features[level][:] -= 1.0


def test_follow_swaps_out_far_regions_and_a_scan_reaching_one_loads_it(tmp_path):
    cfg = small_config(**{**REGION, "submaps.keep_radius": 9.0, "submaps.folder": str(tmp_path),
                          "sampling.max_range": 8.0, "trainer.steps_per_scan": 2})
    mapper = Mapper(cfg, use_odometry=False)
    assert mapper.submaps.radius == pytest.approx(8.0 + 1.6)  # at least the reach + half a region
    rng = np.random.default_rng(1)
    first = mapper.ingest(scenes.scan(TRAJECTORY[0], noise=0.02, rng=rng, max_range=8.0)[0], TRAJECTORY[0])
    leaves = mapper.trainer.field.octree.num_leaves()
    mapper.apply(_far_update(first, TRAJECTORY[0] + np.array([40.0, 0.0, 0.0])))
    assert mapper.trainer.field.octree.num_leaves() == 0 and mapper.submaps.swapped
    assert mapper.has_map()
    mapper.apply(first)  # the first scan again: its regions come back
    assert mapper.trainer.field.octree.num_leaves() == leaves and not mapper.submaps.swapped
    assert mapper.regions()["swaps_in"] == mapper.regions()["swaps_out"] > 0


def test_the_whole_mesh_and_a_checkpoint_include_swapped_regions(trained, tmp_path):
    mapper, _ = trained
    mapper.submaps._folder = tmp_path
    whole = mapper.full_mesh(refine=False, live=True)
    sub, tr = mapper.submaps, mapper.trainer
    sub.resident = set(int(k) for k in sub.keys(tr.field.octree.leaves.keys))
    sub.swap_out(tr, sorted(sub.resident)[::2])  # several at once: one renumbering
    assert sub.swapped
    split = mapper.full_mesh(refine=False, live=True)
    assert len(split.faces) == len(whole.faces)
    assert np.allclose(np.sort(split.vertices, axis=0), np.sort(whole.vertices, axis=0), atol=1e-5)
    # swapped regions answer with the decoder they left with, whatever the live one does after
    view = mapper._whole(tr.field)
    points = torch.from_numpy(whole.vertices.astype(np.float32))
    out = torch.from_numpy(np.isin((tr.field.octree.leaf_codes(points) >> (3 * sub.shift)).numpy(),
                                   list(sub.swapped)))
    before = view.query(points)[0]
    with torch.no_grad():
        saved = [p.clone() for p in tr.field.decoder.parameters()]
        for p in tr.field.decoder.parameters():
            p.add_(0.05 * torch.randn_like(p))
    after = view.query(points)[0]
    read = before.isfinite()  # vertices on the map's outer faces lie in no leaf (NaN): left out
    assert torch.equal(after[out & read], before[out & read])
    assert not torch.allclose(after[~out & read], before[~out & read])
    with torch.no_grad():
        for p, value in zip(tr.field.decoder.parameters(), saved):
            p.copy_(value)

    mapper.save_checkpoint(tmp_path / "map.pt")
    restored = Mapper.from_checkpoint(tmp_path / "map.pt", use_odometry=False)
    assert set(restored.submaps.swapped) == set(sub.swapped)
    assert restored.submaps.resident == sub.resident
    again = restored.full_mesh(refine=False, live=True)
    assert len(again.faces) == len(whole.faces)
    for key in list(restored.submaps.swapped):
        restored.submaps.swap_in(restored.trainer, key)
    for key in list(sub.swapped):
        sub.swap_in(tr, key)
    assert torch.equal(restored.trainer.field.octree.leaves.keys, tr.field.octree.leaves.keys)


def test_region_keys_are_leaf_codes_shifted_and_boxes_hold_their_leaves(trained):
    mapper, _ = trained
    sub, octree = mapper.submaps, mapper.trainer.field.octree
    assert sub.edge == pytest.approx(3.2)
    keys = octree.leaves.keys.numpy() >> (3 * sub.shift)
    lo, hi = sub.boxes(keys)
    centres = (morton.decode_array(octree.leaves.keys.numpy()) + 0.5) * octree.leaf_size
    assert np.all((centres >= lo) & (centres <= hi))


def test_the_mesh_tool_meshes_a_saved_map_and_refuses_what_is_no_map(trained, tmp_path, capsys):
    from hessianforge_ros.metrics import load_mesh
    from hessianforge_ros.tools import mesh as mesh_tool

    mapper, _ = trained
    mapper.save_checkpoint(tmp_path / "map.pt")
    expected = mapper.full_mesh(refine=False, live=True)
    assert mesh_tool.main([str(tmp_path / "map.pt"), "--out", str(tmp_path / "mesh.ply"), "--no-refine"]) == 0
    assert len(load_mesh(tmp_path / "mesh.ply").faces) == len(expected.faces) > 0
    assert mesh_tool.main([str(tmp_path / "map.pt"), "--out", str(tmp_path / "x.ply"),
                           "--set", "trainer.batch_size=2"]) == 2
    assert "trainer.batch_size: only mesher.* and refine.*" in capsys.readouterr().err
    (tmp_path / "junk.pt").write_bytes(b"junk")
    assert mesh_tool.main([str(tmp_path / "junk.pt"), "--out", str(tmp_path / "x.ply")]) == 2
    assert "junk.pt: not a readable hessianforge_ros checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "x.ply").exists()


def _far_update(update, origin):
    """An update with nothing in it, from ``origin``: it only moves the sensor."""
    return type(update)(update.leaves[:0], update.seen[:0], update.samples.select(
        torch.zeros(len(update.samples), dtype=torch.bool)), 0, 0, origin=origin)


def test_a_region_that_cannot_be_written_stays_and_one_that_cannot_be_read_is_named(tmp_path):
    blocked = tmp_path / "not-a-folder"
    blocked.write_text("a file where the regions' folder should be")
    cfg = small_config(**{**REGION, "submaps.keep_radius": 9.0, "submaps.folder": str(blocked / "regions"),
                          "sampling.max_range": 8.0})
    mapper = Mapper(cfg, use_odometry=False)
    rng = np.random.default_rng(2)
    first = mapper.ingest(scenes.scan(TRAJECTORY[0], noise=0.02, rng=rng, max_range=8.0)[0], TRAJECTORY[0])
    leaves = mapper.trainer.field.octree.num_leaves()
    mapper.apply(_far_update(first, TRAJECTORY[0] + np.array([40.0, 0.0, 0.0])))
    assert mapper.trainer.field.octree.num_leaves() == leaves and not mapper.submaps.swapped
    assert mapper.regions()["swap_errors"] == 1
    assert "could not be written to" in mapper.submaps.last_error and "stay in memory" in mapper.submaps.last_error

    mapper.submaps._folder, mapper.submaps._retry_at = tmp_path, 0  # a folder again
    mapper.apply(_far_update(first, TRAJECTORY[0] + np.array([40.0, 0.0, 0.0])))
    assert mapper.trainer.field.octree.num_leaves() == 0
    damaged = next(iter(mapper.submaps.swapped.values()))
    damaged.write_bytes(b"damaged")
    mapper.apply(first)  # mapping goes on; the damaged region is named and lost
    assert mapper.regions()["swap_errors"] == 2
    assert f"could not be loaded back from {damaged} and is lost" in mapper.submaps.last_error
    assert 0 < mapper.trainer.field.octree.num_leaves()

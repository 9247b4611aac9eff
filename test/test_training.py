"""The engine end to end on the analytic scene: accuracy, no forgetting, finite losses."""
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from hessianforge_ros.simulation import analytic as scenes
from hessianforge_ros.config import ConfigError, config_from_flat
from hessianforge_ros import trainer as trainer_module
from hessianforge_ros.mapper import Mapper
from hessianforge_ros.raycast import first_per_cube
from hessianforge_ros.row_adam import RowAdam
from hessianforge_ros.sampling import FreshStrata
from hessianforge_ros.trainer import spread

TRAJECTORY = [np.array([x, -1.0, 1.5]) for x in np.linspace(-5.0, 6.0, 6)]


def small_config(**overrides):
    """CPU-sized settings: narrow MLPs and small batches, same method."""
    values = {"decoder.hidden_dim": 32, "decoder.latent_dim": 8, "trainer.batch_size": 2048,
              "sampling.rays_per_scan": 8000, "trainer.steps_per_scan": 40, "loss.hessian_samples": 64,
              "trainer.torch_threads": 2}
    values.update(overrides)
    return config_from_flat(values)


def engine(**overrides) -> Mapper:
    """A mapper with the small settings, fed posed scans (no odometry)."""
    return Mapper(small_config(**overrides), use_odometry=False)


def surface_error(mapper, exact):
    """RMS of the predicted SDF (m) at exact surface points (|grad u| ~ 1: distance to the zero set)."""
    pts = torch.from_numpy(exact)
    sdf, inside = mapper.trainer.field.query(pts)
    assert inside.float().mean() > 0.8
    return float(sdf[inside].pow(2).mean().sqrt())


def dense_region(points, origins, radius=6.0):
    d = np.min(np.linalg.norm(points[:, None, :2] - np.asarray(origins)[None, :, :2], axis=2), axis=1)
    return points[d < radius]


def map_trajectory(mapper):
    """Map the six scans of TRAJECTORY (2 cm noise); returns the densely seen exact surface (M,3)."""
    rng = np.random.default_rng(0)
    exact_all = []
    for origin in TRAJECTORY:
        noisy, exact = scenes.scan(origin, noise=0.02, rng=rng, max_range=12.0)
        exact_all.append(exact)
        mapper.integrate(noisy, origin)
    return dense_region(np.concatenate(exact_all)[::3], TRAJECTORY)


def test_zero_level_set_within_2cm_rms_of_the_true_surface():
    mapper = engine(**{"loss.hessian_mode": "off"})
    exact = map_trajectory(mapper)
    mapper.train(200)
    rms = surface_error(mapper, exact)
    print(f"surface RMS {rms * 100:.2f} cm over {len(exact)} points")
    assert rms < 0.02


def test_region_a_is_not_forgotten_while_training_region_b():
    mapper = engine(**{"loss.hessian_mode": "off", "trainer.steps_per_scan": 30})
    rng = np.random.default_rng(1)
    a_origins = TRAJECTORY[:3]
    exact_a = []
    for o in a_origins:
        noisy, exact = scenes.scan(o, noise=0.01, rng=rng, max_range=8.0, x_limit=(-9.0, -0.5))
        exact_a.append(exact)
        mapper.integrate(noisy, o)
    mapper.train(60)
    exact_a = dense_region(np.concatenate(exact_a)[::3], a_origins, 5.0)
    before = surface_error(mapper, exact_a)
    for o in TRAJECTORY[3:]:
        noisy, _ = scenes.scan(o, noise=0.01, rng=rng, max_range=8.0, x_limit=(0.5, 12.0))
        mapper.integrate(noisy, o, steps=60)
    after = surface_error(mapper, exact_a)
    print(f"region A RMS before {before * 100:.2f} cm, after B {after * 100:.2f} cm")
    assert after - before < 0.01


def test_thousand_steps_with_every_term_stay_finite():
    mapper = engine(**{"trainer.batch_size": 512, "loss.hessian_mode": "hybrid",
                       "loss.hessian_samples": 32, "loss.hessian_weight": 1e-4,
                       "sampling.rays_per_scan": 2000, "decoder.hidden_dim": 16})
    rng = np.random.default_rng(2)
    noisy, _ = scenes.scan(TRAJECTORY[2], noise=0.05, rng=rng, beams=16, columns=180)
    noisy[::50] += rng.normal(0, 1.0, noisy[::50].shape).astype(np.float32)  # outliers
    mapper.ingest(noisy, TRAJECTORY[2])
    seen = set()
    for _ in range(1000):
        losses = mapper.step()
        seen |= set(losses)
        assert all(np.isfinite(v) for v in losses.values()), losses
    assert {"bce", "eikonal", "hessian"} <= set(seen)
    for p in mapper.trainer.field.parameters():
        assert torch.isfinite(p).all()


def test_feature_moments_follow_octree_growth_and_only_touched_rows_move():
    mapper = engine(**{"loss.hessian_mode": "off", "trainer.batch_size": 256})
    noisy, _ = scenes.scan(TRAJECTORY[0], noise=0.01, max_range=6.0)
    mapper.integrate(noisy, TRAJECTORY[0], steps=3)
    octree, adam = mapper.trainer.field.octree, mapper.trainer.feature_optimizer
    rows_before = [p.shape[0] for p in octree.features]
    noisy, _ = scenes.scan(TRAJECTORY[-1], noise=0.01, max_range=6.0)
    mapper.ingest(noisy, TRAJECTORY[-1])
    assert any(p.shape[0] > n for p, n in zip(octree.features, rows_before)), "the octree should have grown"
    before = [p.detach().clone() for p in octree.features]
    mapper.trainer.step()
    for p, old, m, v in zip(octree.features, before, adam.exp_avg, adam.exp_avg_sq):
        assert m.shape == p.shape == v.shape
        moved = (p.detach() != old).any(dim=1)
        assert moved.any() and not moved[(m == 0).all(dim=1)].any()  # only rows with a gradient
    finest = (octree.features[0].detach() != before[0]).any(dim=1)
    assert int(finest.sum()) < 0.5 * octree.counts[0]  # a batch touches a few of the leaves' rows


def test_snapshot_is_independent_of_further_training():
    mapper = engine(**{"loss.hessian_mode": "off"})
    noisy, exact = scenes.scan(TRAJECTORY[1], noise=0.01, max_range=6.0)
    mapper.integrate(noisy, TRAJECTORY[1], steps=5)
    snap = mapper.trainer.snapshot()
    q = torch.from_numpy(exact[:1000])
    before = snap.query(q)[0].clone()
    mapper.train(5)
    assert torch.allclose(snap.query(q)[0], before, equal_nan=True)
    assert not torch.allclose(mapper.trainer.field.query(q)[0], before, equal_nan=True)


def test_the_local_mesh_is_the_whole_maps_mesh_in_the_box_made_from_a_snapshot_of_the_box():
    mapper = engine(**{"loss.hessian_mode": "off", "mesher.local_radius": 2.0,
                       "mesher.resolution": 0.1, "mesher.block_cells": 16})
    for origin in TRAJECTORY[1:4]:
        noisy, _ = scenes.scan(origin, noise=0.01, max_range=6.0)
        mapper.integrate(noisy, origin, steps=10)
    center = TRAJECTORY[2]
    pose = np.eye(4)
    pose[:3, 3] = center
    mapper.record_pose(0.0, pose)

    # the box's snapshot answers as the whole field does in the box's leaves, for a part of the map
    whole = mapper.snapshot()
    box = mapper.snapshot(center - 2.0, center + 2.0)
    assert 0 < box.octree.num_leaves() < 0.5 * whole.octree.num_leaves()
    q = torch.from_numpy(center + np.random.default_rng(1).uniform(-2.0, 2.0, (4000, 3))).float()
    inside = box.octree.inside(q)
    assert inside.float().mean() > 0.05 and torch.equal(inside, whole.octree.inside(q) & inside)
    assert torch.equal(box.query(q[inside])[0], whole.query(q[inside])[0])

    reference = mapper.full_mesh(refine=False)  # every block cached
    blocks, gone = mapper.local_mesh(refine=False)
    mesher = mapper.mesher
    assert blocks and set(blocks) < set(mesher.cache)  # the box, not the map
    lo, hi = center - 2.0, center + 2.0
    assert all(np.all((np.array(k) + 1) * mesher.block_size >= lo) and np.all(np.array(k) * mesher.block_size <= hi)
               for k in set(blocks) | gone)
    local = np.concatenate([v[f] for v, f in blocks.values()]).reshape(-1, 9)
    near = reference.vertices[reference.faces].reshape(-1, 9)
    block_of = np.floor(reference.vertices[reference.faces].mean(axis=1) / mesher.block_size).astype(int)
    near = near[[tuple(b) in blocks for b in block_of]]
    assert len(local) == len(near)
    assert np.array_equal(np.unique(local.round(6), axis=0), np.unique(near.round(6), axis=0))

    # refined with the ring of blocks around the box, the box's vertices move as in the whole mesh
    refined, _ = mapper.local_mesh(refine=True)
    whole_refined = mapper.full_mesh(refine=True)
    local = np.concatenate([v for v, _ in refined.values()])
    distance, _ = cKDTree(whole_refined.vertices).query(local)
    assert np.percentile(distance, 99) < 1e-4


def test_a_map_continued_from_its_checkpoint_trains_on_as_if_never_stopped(tmp_path):
    # Checkpoint after two scans; the original and its restored copy then take the same third scan.
    # One process holds both, so each continues from the same state of torch's global generator
    # (a real resume restores it from the file). Without Adam's moments (checkpoints before they
    # were saved) the first steps after a restart are full-size and the two fields part.
    settings = {"loss.hessian_mode": "hybrid", "trainer.steps_per_scan": 10, "sampling.rays_per_scan": 2000}
    rng = np.random.default_rng(5)
    scans = [scenes.scan(o, noise=0.01, rng=rng, max_range=8.0)[0] for o in TRAJECTORY[:3]]

    def feed(mapper, i):  # scan i in the sensor frame, with its pose
        pose = np.eye(4)
        pose[:3, 3] = TRAJECTORY[i]
        mapper.process((scans[i] - TRAJECTORY[i]).astype(np.float32), pose=pose)

    original = Mapper(small_config(**settings), use_odometry=False)
    for i in range(2):
        feed(original, i)
    original.save_checkpoint(tmp_path / "map.pt")
    restored, stale, idle = (Mapper.from_checkpoint(tmp_path / "map.pt", small_config(**settings), False)
                             for _ in range(3))
    stale.trainer.optimizer.state.clear()
    stale.trainer.feature_optimizer = RowAdam(stale.trainer.field.octree.levels,
                                              stale.cfg.trainer.learning_rate)
    rng_state = torch.get_rng_state()
    hit_map = lambda mapper: mapper.front.ingestor.normals.map  # noqa: E731
    assert len(hit_map(restored)) == len(hit_map(original)) > 0
    fields = {}
    for name, mapper in (("original", original), ("restored", restored), ("stale", stale)):
        torch.set_rng_state(rng_state)
        feed(mapper, 2)
        fields[name] = mapper.trainer.field
    probe = torch.from_numpy(np.concatenate(scans).astype(np.float32)[::7])
    probe = torch.cat([probe, probe + 0.05])
    sdf = {name: f.query(probe)[0] for name, f in fields.items()}
    inside = fields["original"].query(probe)[1]
    diff = {name: (sdf[name] - sdf["original"])[inside].abs() for name in ("restored", "stale")}
    resumed, restarted = (float(diff[name].max()) for name in ("restored", "stale"))
    print(f"SDF difference to the uninterrupted run (largest, median): restored {resumed:.2e}, "
          f"{float(diff['restored'].median()):.2e} m; with fresh Adam moments {restarted:.2e}, "
          f"{float(diff['stale'].median()):.2e} m")
    assert resumed < 1e-5 and restarted > 100 * 1e-5
    assert np.array_equal(hit_map(restored).points, hit_map(original).points)
    np.testing.assert_array_equal(hit_map(restored).normal_range, hit_map(original).normal_range)
    # a restored map can be finished (final steps) before any new scan arrives
    assert {"bce", "eikonal"} <= set(idle.consolidate(2))


class _RunsCode:
    """Unpickled, it would create the file ``marker``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _saved_one_scan_map(path):
    """A mapper after one scan, its checkpoint saved at ``path``."""
    mapper = Mapper(small_config(**{"sampling.rays_per_scan": 300}), use_odometry=False)
    origin = TRAJECTORY[0]
    noisy, _ = scenes.scan(origin, noise=0.01, rng=np.random.default_rng(0), max_range=8.0)
    mapper.record_pose(0.0, np.eye(4))
    mapper.ingest(noisy, origin)
    mapper.save_checkpoint(path)
    return mapper


def test_a_map_file_holds_only_tensors_and_data_and_one_that_would_run_code_is_refused(tmp_path):
    mapper = _saved_one_scan_map(tmp_path / "map.pt")
    torch.load(tmp_path / "map.pt", weights_only=True)  # no pickled object in it
    restored = Mapper.from_checkpoint(tmp_path / "map.pt", use_odometry=False)
    np.testing.assert_array_equal(restored.front.state()["hit_map"], mapper.front.state()["hit_map"])

    marker = tmp_path / "ran"
    state = torch.load(tmp_path / "map.pt", weights_only=True)
    state["poses"] = _RunsCode(marker)
    torch.save(state, tmp_path / "crafted.pt")
    with pytest.raises(ValueError, match="refused"):
        Mapper.from_checkpoint(tmp_path / "crafted.pt", use_odometry=False)
    assert not marker.exists()


def test_a_damaged_or_foreign_map_file_is_refused_naming_it(tmp_path):
    _saved_one_scan_map(tmp_path / "map.pt")
    good = (tmp_path / "map.pt").read_bytes()
    (tmp_path / "truncated.pt").write_bytes(good[: len(good) // 3])
    (tmp_path / "noise.pt").write_bytes(np.random.default_rng(1).bytes(4096))
    for name in ("truncated.pt", "noise.pt", "absent.pt"):
        with pytest.raises(ValueError, match=f"{name}: not a readable hessianforge_ros checkpoint"):
            Mapper.from_checkpoint(tmp_path / name, use_odometry=False)

    def damaged(edit):
        state = torch.load(tmp_path / "map.pt", weights_only=True)
        edit(state)
        torch.save(state, tmp_path / "damaged.pt")
        with pytest.raises(ValueError, match="damaged.pt: not a map this package can continue") as err:
            Mapper.from_checkpoint(tmp_path / "damaged.pt", use_odometry=False)
        return str(err.value)

    assert "'field'" in damaged(lambda state: state.pop("field"))
    assert "4 x 4" in damaged(lambda state: state.update(poses=[(0.0, [[1.0, 2.0]])]))
    assert "octree.leaf_size" in damaged(lambda state: state["config"].update({"octree.leaf_size": -1.0}))


def scanned_once(**overrides):
    """A mapper after one noiseless scan of which 200 rays were drawn: (mapper, hits (N,3),
    rays from the sensor to them (N,3), their lengths (N,1))."""
    mapper = engine(**{"sampling.rays_per_scan": 200, **overrides})
    origin = TRAJECTORY[2]
    noisy, _ = scenes.scan(origin, noise=0.0, rng=np.random.default_rng(2), max_range=10.0)
    mapper.ingest(noisy, origin)
    hits = torch.from_numpy(noisy.astype(np.float32))
    ray = hits - torch.from_numpy(origin.astype(np.float32))
    return mapper, hits, ray, ray.norm(dim=1, keepdim=True)


@pytest.fixture(scope="module")
def one_scan():
    return scanned_once()


def test_every_measured_hit_gets_feature_nodes_not_only_the_sampled_rays(one_scan):
    # 200 of ~10^4 rays are drawn for training; the octree must still cover every hit, with
    # leaves on both sides of the surface along the ray, or the mesher leaves holes between the
    # drawn rays.
    mapper, hits, ray, r = one_scan
    valid = r[:, 0] > mapper.cfg.sampling.min_range
    d = ray / r
    sigma = mapper.cfg.sampling.surface_sigma
    offset = (torch.rand(int(valid.sum()), 1) * 4.0 - 2.0) * sigma  # anywhere in the +-2 sigma band
    covered = mapper.trainer.field.octree.inside(hits[valid] + offset * d[valid]).float().mean()
    # one ray is walked per quarter-leaf cube of hits: its neighbours in the cube run within
    # that distance and cross the same leaves but for slivers
    assert covered > 0.995, covered


def test_the_last_stretch_of_every_ray_before_its_hit_is_seen_free():
    # with the free-side rule on, the mesher keeps a zero crossing only where its free side lies
    # in such leaves
    depth = 1.0
    mapper, hits, ray, r = scanned_once(**{"mesher.free_side_depth": depth})
    valid = (r[:, 0] > mapper.cfg.sampling.min_range) & (r[:, 0] > depth)
    t = torch.rand(int(valid.sum()), 1) * depth
    before = hits[valid] - t * ray[valid] / r[valid]
    octree = mapper.trainer.field.octree
    assert octree.seen_free(before).float().mean() > 0.995  # slivers, as for the band
    assert not octree.seen_free(hits[valid] + 2.0 * ray[valid] / r[valid]).all()


def test_without_the_free_side_rule_no_leaf_is_marked_seen_free(one_scan):
    # the marks cost a walk of every ray's last metre at each scan; only the rule reads them
    mapper, *_ = one_scan
    assert mapper.cfg.mesher.free_side_depth == 0.0
    assert len(mapper.trainer.field.octree.seen) == 0


def test_a_thinned_scan_walks_fewer_hits_but_draws_as_many_rays():
    # thinning saves the walk of the hits (leaves, marks, neighbourhoods); the rays drawn for
    # training are what coverage needs and stay
    origin = TRAJECTORY[2]
    noisy, _ = scenes.scan(origin, noise=0.0, rng=np.random.default_rng(2), max_range=10.0)
    full = engine(**{"sampling.rays_per_scan": 300}).prepare(noisy, origin, 1.0)
    thin = engine(**{"sampling.rays_per_scan": 300}).prepare(noisy, origin, 0.3)
    assert thin.share == 0.3 and full.share == 1.0
    assert thin.rays == full.rays == 300
    assert abs(thin.hits - 0.3 * full.hits) <= 1
    assert len(thin.leaves) < len(full.leaves)
    assert np.isin(thin.leaves, full.leaves).mean() > 0.99  # the same surface, sparser walked


def test_first_per_cube_keeps_the_first_point_of_each_cube_in_input_order():
    pts = np.array([[0.01, 0.0, 0.0], [5.0, 5.0, 5.0], [0.04, 0.02, 0.03], [-0.01, 0.0, 0.0],
                    [5.04, 5.01, 5.0], [0.06, 0.0, 0.0]])
    assert first_per_cube(pts, 0.05).tolist() == [0, 1, 3, 5]
    assert first_per_cube(pts[:0], 0.05).size == 0


def test_fresh_strata_draw_the_cubes_no_scan_drew_from_first_and_forget_far_ones():
    rng = np.random.default_rng(0)
    pool = (np.stack(np.meshgrid(np.arange(10), np.arange(10), [0], indexing="ij"), -1).reshape(-1, 3)
            + 0.5) * 0.2  # one hit in each of 100 cubes of 0.2 m
    strata = FreshStrata(0.2, forget=100.0)
    drawn = [set(strata.pick(pool, 30, np.zeros(3), rng).tolist()) for _ in range(3)]
    assert all(len(d) == 30 for d in drawn)
    assert not (drawn[0] & drawn[1]) and not (drawn[2] & (drawn[0] | drawn[1]))  # fresh ones first
    fourth = strata.pick(pool, 30, np.zeros(3), rng)
    assert len(fourth) == 30 and set(range(100)) - set().union(*drawn) <= set(fourth.tolist())
    assert len(strata.codes) == 100
    far = pool + np.array([500.0, 0.0, 0.0])
    for _ in range(FreshStrata.PRUNE_EVERY - 4):  # the sensor moved on: the first cubes are forgotten
        strata.pick(far, 100, np.array([500.0, 0.0, 0.0]), rng)
    assert len(strata.codes) == 100 and len(strata.pick(pool, 30, np.zeros(3), rng)) == 30


def test_gradient_spikes_are_clipped_before_the_optimiser_step():
    # A blow-up of the Hessian term once produced a gradient norm of 1e10; Adam, being scale-free,
    # would have moved every weight by ~3 lr. The step must clip the total norm first.
    mapper = engine(**{"loss.hessian_mode": "off", "trainer.max_grad_norm": 1.0})
    origin = TRAJECTORY[2]
    noisy, _ = scenes.scan(origin, noise=0.0, rng=np.random.default_rng(3), max_range=8.0)
    mapper.ingest(noisy, origin)
    tr = mapper.trainer
    tr.cfg.loss.bce_weight = 1e8  # a loss 1e8 times too large: an exploding term
    clipped = tr._clipped(tr._gradients(tr.forward(tr._batch())))
    assert tr.stats.last_grad_norm > 1e3
    assert float(torch.nn.utils.get_total_norm([g for g in clipped if g is not None])) <= 1.0 + 1e-4
    tr.step()
    assert tr.stats.last_grad_norm > 1e3


def _split_gradients(tr) -> tuple[list, list, object]:
    """The data terms' and the Hessian term's gradients of one batch, each on its own."""
    torch.manual_seed(5)
    graph = tr.forward(tr._batch())
    terms = graph.terms
    data = sum(v for k, v in terms.items() if k not in ("hessian", "total"))
    g_data = torch.autograd.grad(data, graph.params, allow_unused=True, retain_graph=True)
    g_hess = torch.autograd.grad(terms["hessian"], graph.params, allow_unused=True, retain_graph=True)
    return list(g_data), list(g_hess), graph


def _norm(grads) -> float:
    return float(torch.sqrt(sum((g ** 2).sum() for g in grads if g is not None)))


@pytest.mark.parametrize("weight, bounded", [(1e-2, True), (1e-12, False)])
def test_hessian_gradient_is_bounded_by_a_fraction_of_the_data_gradient(weight, bounded):
    # The biharmonic residual once fed back through the decoder until the field blew up; its
    # gradient may steer the fit but never outweigh the data: |g_hess| <= ratio * |g_data|.
    mapper = engine(**{"loss.hessian_mode": "off", "trainer.hessian_grad_ratio": 0.5})
    origin = TRAJECTORY[2]
    noisy, _ = scenes.scan(origin, noise=0.0, rng=np.random.default_rng(3), max_range=8.0)
    mapper.integrate(noisy, origin, steps=30)  # a fitted field has curvature for the term to see
    tr = mapper.trainer
    tr.cfg.loss.hessian_mode, tr.cfg.loss.hessian_weight = "hybrid", weight
    g_data, g_hess, graph = _split_gradients(tr)
    grads = tr._gradients(graph)
    scale = tr.stats.hessian_grad_scale
    expected = 0.5 * _norm(g_data) / _norm(g_hess) if bounded else 1.0
    assert (expected < 1.0) == bounded
    assert scale == pytest.approx(expected, rel=1e-4)
    for g, gd, gh, p in zip(grads, g_data, g_hess, graph.params):
        if gd is not None or gh is not None:
            want = (0 if gd is None else gd) + (0 if gh is None else scale * gh)
            torch.testing.assert_close(g, torch.as_tensor(want).expand_as(p), rtol=1e-4, atol=1e-9)


def test_hessian_samples_are_spread_over_the_newest_scan_and_the_replayed_map(monkeypatch):
    # The batch is [newest scan | replay]; the term must regularise the whole map, not only the
    # newest scan's samples (the first near-surface rows of the batch).
    mapper = engine(**{"loss.hessian_mode": "hybrid", "loss.hessian_weight": 1e-6,
                       "trainer.replay_fraction": 0.5})
    rng = np.random.default_rng(4)
    for origin in (TRAJECTORY[0], TRAJECTORY[-1]):  # two scans 11 m apart
        noisy, _ = scenes.scan(origin, noise=0.0, rng=rng, max_range=5.0)
        mapper.ingest(noisy, origin)
    seen = []
    stencil = trainer_module.stencil_points
    monkeypatch.setattr(trainer_module, "stencil_points", lambda xs, h: seen.append(xs) or stencil(xs, h))
    tr = mapper.trainer
    tr.forward(tr._batch())
    (xs,) = seen
    assert xs.shape[0] == tr.cfg.loss.hessian_samples
    first, last = TRAJECTORY[0][0], TRAJECTORY[-1][0]
    near_first = (xs[:, 0] - first).abs() < 5.5
    near_last = (xs[:, 0] - last).abs() < 5.5
    assert near_last.sum() > 10 and near_first.sum() > 10  # the newest scan and the replayed one


def test_spread_picks_evenly_including_both_ends():
    assert spread(10, 4).tolist() == [0, 3, 6, 9]
    assert spread(3, 8).tolist() == [0, 1, 2]
    assert len(set(spread(1001, 64).tolist())) == 64

# `map` settings small enough for a test: a narrow decoder, few rays, small batches.
TINY_MAP = ["--set", "decoder.hidden_dim=16", "--set", "decoder.latent_dim=4", "--set", "sampling.rays_per_scan=2000",
            "--set", "trainer.batch_size=512", "--set", "loss.hessian_samples=16"]


def test_map_writes_mesh_poses_and_per_scan_loss_maxima(tmp_path):
    # run.json keeps, per scan, the largest value of each loss term over its steps: the record
    # that shows a diverging run without a hand-made log.
    import json
    from hessianforge_ros.tools import map as map_tool, simulate
    sim = tmp_path / "sim"
    assert simulate.main(["--frames", "3", "--beams", "16", "--columns", "256", "--out", str(sim)]) == 0
    out = tmp_path / "map"
    argv = [str(sim), "--poses", "gt", "--out", str(out), "--steps", "4", "--final-steps", "3", "--no-refine",
            *TINY_MAP]
    assert map_tool.main(argv) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["scans"] == 3 and run["steps"] == 3 * 4 + 3 and run["timing"]["final_s"] > 0
    maxima = run["scan_loss_max"]
    assert {"bce", "eikonal", "total", "grad_norm"} <= set(maxima)
    assert all(len(v) == 3 for v in maxima.values())
    assert {"bce", "grad_norm"} <= set(run["final_loss_max"])
    assert all(b > 0 for b in maxima["bce"]) and maxima["total"][0] >= maxima["bce"][0]
    assert len((out / "poses.txt").read_text().splitlines()) == 3 and (out / "mesh.ply").stat().st_size > 0
    assert not (out / "map.pt").exists()  # only with --save-map


def test_map_saves_the_trained_map_that_the_mesh_tool_meshes_as_map_did(tmp_path):
    # `map --save-map` then `mesh map.pt`: the same mesh as map's own, so a batch run can be
    # meshed again at other mesher settings without training again; the front end's hit map
    # (kept in its own process while mapping) is in the file, so mapping can go on from it.
    import trimesh
    from hessianforge_ros.tools import map as map_tool, mesh as mesh_tool, simulate
    sim = tmp_path / "sim"
    assert simulate.main(["--frames", "3", "--beams", "16", "--columns", "256", "--out", str(sim)]) == 0
    out = tmp_path / "map"
    assert map_tool.main([str(sim), "--poses", "gt", "--out", str(out), "--steps", "30", "--final-steps", "10",
                          "--no-refine", "--save-map", *TINY_MAP]) == 0
    assert mesh_tool.main([str(out / "map.pt"), "--out", str(tmp_path / "again.ply"), "--no-refine"]) == 0
    made, again = (trimesh.load(p, force="mesh", process=False) for p in (out / "mesh.ply", tmp_path / "again.ply"))
    assert len(made.faces) > 100 and made.faces.shape == again.faces.shape
    np.testing.assert_allclose(np.sort(again.vertices, axis=0), np.sort(made.vertices, axis=0), atol=1e-5)
    restored = Mapper.from_checkpoint(out / "map.pt", use_odometry=False)
    assert len(restored.poses) == 3
    assert len(restored.front.state()["hit_map"]) > 0



def test_a_mesh_save_with_no_surface_yet_is_refused_and_keeps_the_earlier_file(tmp_path):
    from hessianforge_ros.mapper import EmptyMesh
    from hessianforge_ros.tools import mesh as mesh_tool
    path = tmp_path / "mesh.ply"
    path.write_bytes(b"an earlier run's mesh")
    mapper = engine()  # no scan yet: no leaf, no surface
    with pytest.raises(EmptyMesh, match="no surface yet .*mesh.ply not written"):
        mapper.save_mesh(path)
    mapper.save_checkpoint(tmp_path / "map.pt")
    assert mesh_tool.main([str(tmp_path / "map.pt"), "--out", str(path)]) == 1
    assert path.read_bytes() == b"an earlier run's mesh"


def test_a_saved_map_is_not_meshed_or_continued_with_a_free_side_rule_deeper_than_its_marks(tmp_path, capsys):
    # the seen-free marks are made while mapping, as deep as mesher.free_side_depth then said:
    # meshing or continuing with a deeper rule would drop surface that was seen, so both refuse it
    from hessianforge_ros.tools import mesh as mesh_tool
    engine(**{"mesher.free_side_depth": 0.5}).save_checkpoint(tmp_path / "map.pt")
    assert mesh_tool.main([str(tmp_path / "map.pt"), "--out", str(tmp_path / "m.ply"),
                           "--set", "mesher.free_side_depth=1"]) == 2
    assert "mesher.free_side_depth: 1 m is more than the 0.5 m this map was made with" in capsys.readouterr().err
    restored = Mapper.from_checkpoint(tmp_path / "map.pt", use_odometry=False)
    restored.set_output({"mesher.free_side_depth": 0.25})  # less, or 0: the marks cover it
    assert restored.cfg.mesher.free_side_depth == 0.25 and not (tmp_path / "m.ply").exists()
    # continuing the map (the node's node.map_file) under such a rule is refused the same way
    deeper = small_config(**{"mesher.free_side_depth": 1.0})
    with pytest.raises(ConfigError, match="mesher.free_side_depth: 1 m is more than the 0.5 m"):
        Mapper.from_checkpoint(tmp_path / "map.pt", deeper, False)
    shallower = Mapper.from_checkpoint(tmp_path / "map.pt", small_config(), False)
    assert shallower.cfg.mesher.free_side_depth == 0.0


def test_map_reads_a_bag_and_poses_it_by_odometry_in_the_ground_truths_frame(tmp_path):
    """``map BAG --poses odometry``: KISS-ICP poses the scans, anchored at the first scan to the
    bag's ground truth, so mesh and poses land in the dataset's frame. The scans start at full
    speed (scan 15 of the drive): KISS-ICP's first match, from a standing start of its velocity
    model, falls 0.2 m short of the 0.8 m step in this street, and later ones catch up."""
    import json
    from hessianforge_ros.datasets.kitti import KittiSequence, read_poses_kitti
    from hessianforge_ros.tools import map as map_tool, simulate
    sim = tmp_path / "sim"
    assert simulate.main(["--frames", "20", "--beams", "32", "--columns", "512", "--out", str(sim),
                          "--bag"]) == 0
    out = tmp_path / "map"
    argv = [str(sim / "bag"), "--start", "15", "--poses", "odometry", "--out", str(out), "--steps", "2",
            "--final-steps", "0", "--no-refine", *TINY_MAP]
    assert map_tool.main(argv) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["scans"] == 5 and run["poses"] == "odometry"
    assert (run["peak_gpu_mb"] is None) == (not torch.cuda.is_available())
    estimated, truth = read_poses_kitti(out / "poses.txt"), KittiSequence(sim).poses[15:]
    np.testing.assert_allclose(estimated[0], truth[0], atol=1e-6)  # the anchor
    gaps = np.linalg.norm(estimated[:, :3, 3] - truth[:, :3, 3], axis=1)
    travelled = np.linalg.norm(truth[-1, :3, 3] - truth[0, :3, 3])
    print(f"odometry through the bag: {travelled:.2f} m travelled, position gaps {np.round(gaps, 3)} m")
    assert travelled > 3.0 and gaps.max() < 0.35 and np.all(np.diff(estimated[:, 0, 3]) > 0.5)


def test_final_steps_decay_the_learning_rate_over_replayed_batches_and_restore_it():
    mapper = engine(**{"loss.hessian_mode": "off", "trainer.steps_per_scan": 2,
                       "trainer.final_lr_factor": 0.1})
    noisy, _ = scenes.scan(TRAJECTORY[0], noise=0.01, rng=np.random.default_rng(4), max_range=8.0)
    mapper.integrate(noisy, TRAJECTORY[0])
    tr = mapper.trainer
    lr0, seen = tr.cfg.trainer.learning_rate, []
    batch = tr._batch

    def recording_batch(replay_only=False):
        assert tr.feature_optimizer.lr == tr.optimizer.param_groups[0]["lr"]
        seen.append((tr.optimizer.param_groups[0]["lr"], replay_only))
        return batch(replay_only)
    tr._batch = recording_batch
    tr.consolidate(5)
    lrs = [lr for lr, _ in seen]
    assert all(replay_only for _, replay_only in seen) and len(seen) == 5
    assert lrs[0] == pytest.approx(lr0) and lrs[-1] == pytest.approx(0.1 * lr0)
    assert all(a > b for a, b in zip(lrs, lrs[1:]))
    assert all(g["lr"] == lr0 for g in tr.optimizer.param_groups) and tr.feature_optimizer.lr == lr0

    # taken one at a time (the node, while no scan comes), then the rest: the same schedule
    seen.clear()
    for i in range(2):
        tr.final_step(i, 5)
        assert tr.feature_optimizer.lr == lr0  # restored after each
    tr.consolidate(5, start=2)
    assert len(seen) == 5 and [lr for lr, _ in seen] == pytest.approx(lrs)


def test_final_steps_fit_the_surface_better_than_as_many_constant_rate_steps():
    # the same map finished two ways: 200 more ordinary steps, or 200 final steps
    errors = {}
    for finish in ("steps", "final"):
        mapper = engine(**{"loss.hessian_mode": "off"})
        exact = map_trajectory(mapper)
        if finish == "final":
            mapper.consolidate(200)
        else:
            mapper.train(200)
        errors[finish] = surface_error(mapper, exact)
    print({k: f"{v * 100:.2f} cm" for k, v in errors.items()})
    assert errors["final"] < errors["steps"]

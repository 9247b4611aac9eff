"""The quality benchmark's own parts: the ray-based TSDF baseline, the target verdicts, the
kinds of surface each scene is scored by and which earlier rows may be reused."""
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from quality.baselines import RayTSDF  # noqa: E402
from quality.report import comparisons  # noqa: E402
from quality.rows import ORDER, previous_rows  # noqa: E402
from quality.scoring import observed_row, off_surface, region_samples, surface_points, harmonic_f  # noqa: E402

from hessianforge_ros import metrics  # noqa: E402
from hessianforge_ros.simulation import SCENES  # noqa: E402


def _rays(origin, hits, noise, seed=0):
    """Hits moved along their rays by Gaussian range noise (m)."""
    delta = hits - origin
    dirs = delta / np.linalg.norm(delta, axis=1, keepdims=True)
    return hits + dirs * np.random.default_rng(seed).normal(0.0, noise, (len(hits), 1))


def test_tsdf_fuses_a_plane_seen_from_above_at_its_height():
    """A sensor 1.73 m above the ground, rays on a 6 m square: the fused surface lies on z = 0 to
    well under the 2 cm noise (averaged over scans), with its sign convention right."""
    tsdf = RayTSDF(voxel=0.05, truncation=0.15, min_range=0.5, max_range=20.0)
    rng = np.random.default_rng(1)
    for k in range(6):
        origin = np.array([0.3 * k, 0.0, 1.73])
        hits = np.column_stack([rng.uniform(-3, 3, 15_000), rng.uniform(-3, 3, 15_000), np.zeros(15_000)])
        tsdf.integrate(_rays(origin, hits, 0.02, seed=k), origin)
    mesh = tsdf.mesh(block=16)
    inner = np.all(np.abs(mesh.vertices[:, :2]) < 2.5, axis=1)
    assert inner.sum() > 1000 and mesh.area > 20.0
    heights = mesh.vertices[inner, 2]
    assert abs(np.median(heights)) < 0.003 and np.percentile(np.abs(heights), 95) < 0.012


def test_tsdf_of_a_sphere_seen_from_inside_has_its_radius():
    tsdf = RayTSDF(voxel=0.05, truncation=0.15, min_range=0.5, max_range=20.0)
    rng = np.random.default_rng(2)
    dirs = rng.normal(size=(60_000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    tsdf.integrate(2.0 * dirs, np.zeros(3))
    radii = np.linalg.norm(tsdf.mesh(block=16).vertices, axis=1)
    assert len(radii) > 1000 and np.abs(radii - 2.0).max() < 0.003


def _row(c_l1, f, smooth=0.5):
    return {"chamfer_l1_m": c_l1, "f_score": f, "smoothness": smooth}


def test_every_target_gets_a_verdict_the_unmet_ones_included():
    rows = {"plain": _row(0.030, 90.0), "vcycle": _row(0.028, 91.0), "hessian": _row(0.029, 91.0),
            "refine": _row(0.027, 93.0, smooth=0.2), "tsdf": _row(0.03, 92.0, smooth=4.0),
            "poisson": _row(0.02, 94.0, smooth=0.8)}
    verdicts = [(c["what"].split(":")[0], c["met"], c["verdict"])
                for c in comparisons(rows)]
    assert verdicts == [
        ("V-cycle decoder vs plain MLP", True, "improved"),
        ("+ Hessian loss vs V-cycle decoder", False, "did NOT improve"),
        ("+ refinement vs + Hessian loss", True, "improved"),
        ("full method vs TSDF", True, "met"),
        ("full method vs the best baseline (screened Poisson (Open3D))", False, "aim NOT met"),
        ("full method vs the smoothest baseline (screened Poisson (Open3D))", True, "smoother: met"),
    ]
    rows["refine"] = _row(0.027, 96.5, smooth=0.9)
    by_what = {c["what"].split(":")[0]: c["met"] for c in comparisons(rows)}
    assert by_what["full method vs the best baseline (screened Poisson (Open3D))"]  # 96.5 >= 94 + 2
    assert not by_what["full method vs the smoothest baseline (screened Poisson (Open3D))"]


def test_the_whole_mesh_f_is_judged_against_the_best_baseline_by_its_own_figure():
    """F whole picks its own best baseline (the TSDF here, Poisson by the region's F)."""
    rows = {"refine": _row(0.027, 93.0), "tsdf": _row(0.03, 92.0), "poisson": _row(0.02, 94.0)}
    for name, value in (("refine", 95.5), ("tsdf", 93.0), ("poisson", 90.0)):
        rows[name]["whole_f"] = value
    by_what = {c["what"].split(":")[0]: c for c in comparisons(rows)}
    assert not by_what["full method vs the best baseline (screened Poisson (Open3D))"]["met"]
    judged = [c for c in comparisons(rows) if "F whole" in c["what"]]
    assert len(judged) == 1 and "TSDF" in judged[0]["what"]
    assert judged[0]["met"] and judged[0]["before"] == 93.0  # 95.5 >= 93 + 2
    rows["refine"]["whole_f"] = 94.9
    assert not [c for c in comparisons(rows) if "F whole" in c["what"]][0]["met"]
    for name, value in (("refine", 96.0), ("tsdf", 80.0), ("poisson", 96.5)):  # F obs., its own best
        rows[name]["observed_f"] = value
    judged = [c for c in comparisons(rows) if "F obs." in c["what"]]
    assert len(judged) == 1 and "Poisson" in judged[0]["what"] and not judged[0]["met"]
    assert harmonic_f(100.0, 50.0) == pytest.approx(200.0 / 3) and harmonic_f(0.0, 0.0) == 0.0
    assert harmonic_f(float("nan"), 0.0) == 0.0  # no point of the mesh in the observed region


def _sheet(x0, x1, y0, y1, z=0.0, edge=None):
    """A rectangle at height z of two triangles, or of triangles with edges up to ``edge`` (m)."""
    vertices, faces = [[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], [[0, 1, 2], [0, 2, 3]]
    if edge is not None:
        vertices, faces = trimesh.remesh.subdivide_to_size(vertices, faces, max_edge=edge)
    return trimesh.Trimesh(vertices, faces)


def test_region_samples_keep_the_density_of_the_whole_ground_truth_on_a_small_part_of_it():
    """A 200 m ground of two triangles, a 2 m x 2 m region on it: the samples (only the faces
    near the region are sampled) have the metrics' 1.5 points per 2 cm voxel, all inside."""
    gt = _sheet(-100.0, 100.0, -100.0, 100.0)
    patch = np.stack(np.meshgrid(np.linspace(10.1, 11.9, 40), np.linspace(-4.9, -3.1, 40), [0.0]), -1).reshape(-1, 3)
    region = metrics.common_region([patch])
    points, hidden = region_samples(gt, region, 0.02, seed=0)
    inside = region.contains(np.stack(np.meshgrid(np.linspace(9, 13, 801), np.linspace(-6, -2, 801), [0.0]),
                                      -1).reshape(-1, 3)).mean() * 16.0  # the region's area on the ground, m²
    assert hidden == 0.0 and region.contains(points).all()
    assert len(points) == pytest.approx(1.5 * inside / 0.02**2, rel=0.03)


def test_observed_recall_is_the_share_of_the_observed_ground_truth_a_mesh_has():
    """Ground observed over 10 m x 4 m; a mesh of its left half (small faces, as a mesher's)
    recalls half of it, at full precision inside the region; a mesh away from it recalls none."""
    from hessianforge_ros.metrics import EvalConfig
    gt = _sheet(-20.0, 20.0, -20.0, 20.0)
    hits = np.stack(np.meshgrid(np.arange(-5, 5, 0.1), np.arange(-2, 2, 0.1), [0.0]), -1).reshape(-1, 3)
    region = metrics.common_region([hits])
    cfg = EvalConfig()
    points, _ = region_samples(gt, region, cfg.down_sample, seed=1)
    half = observed_row(_sheet(-20.0, 0.0, -20.0, 20.0, edge=0.5), points, region, cfg, 100_000)
    assert half["observed_recall"] == pytest.approx(100.0 * np.mean(points[:, 0] < cfg.threshold), abs=1.5)
    assert half["observed_precision"] > 99.0
    assert observed_row(_sheet(30.0, 31.0, 0.0, 1.0), points, region, cfg, 10_000)["observed_recall"] == 0.0


@pytest.mark.parametrize("missing", ["tsdf", "refine"])
def test_targets_need_the_rows_they_compare(missing):
    rows = {n: _row(0.03, 90.0) for n in ORDER if n != missing}
    whats = [c["what"] for c in comparisons(rows)]
    assert not any("TSDF" in w for w in whats)
    assert any("best baseline" in w for w in whats) == (missing != "refine")


@pytest.mark.parametrize("scene", list(SCENES))
def test_every_scene_is_scored_by_each_kind_of_its_surface(scene, tmp_path):
    """Every scene the simulator makes (not only the street) names its kinds of surface, and each
    kind gets points within the bounds of that kind's own mesh."""
    layout, parts_of = SCENES[scene]
    cfg = layout(length=60.0, seed=3)
    (tmp_path / "scene.json").write_text(json.dumps({"scene": scene, scene: dataclasses.asdict(cfg)}))
    points, kinds, names = surface_points(tmp_path, spacing=0.5)
    parts = parts_of(cfg)
    assert len(names) == len(set(names)) == len(parts) + (scene == "street")  # the street's ground splits
    assert set(np.unique(kinds)) == set(range(len(names)))
    for name in set(names) & set(parts):  # points of a kind lie within its mesh's bounds
        lo, hi = parts[name].bounds
        on = points[kinds == names.index(name)]
        assert ((on >= lo - 1e-4) & (on <= hi + 1e-4)).all(), name


def test_off_surface_counts_the_area_away_from_the_ground_truth_wherever_it_lies():
    """A mesh that is the ground truth has no surface off it; the same with a 2 m² sheet 0.5 m
    above the box and a 1 m² one 0.05 m above (within the threshold) has the 2 m² alone, in m²
    and as a share of its area."""
    from hessianforge_ros.metrics import EvalConfig
    gt = trimesh.creation.box(extents=(4.0, 4.0, 1.0))  # top at z = 0.5

    def sheet(side, z):
        return trimesh.Trimesh([[0, 0, z], [side, 0, z], [side, side, z], [0, side, z]], [[0, 1, 2], [0, 2, 3]])

    ghost = trimesh.util.concatenate([gt, sheet(np.sqrt(2.0), 1.0), sheet(1.0, 0.55)])
    out = off_surface({"exact": gt, "ghost": ghost}, gt, EvalConfig(), samples=200_000)
    assert out["exact"]["off_gt_m2"] < 0.02
    assert out["ghost"]["off_gt_m2"] == pytest.approx(2.0, abs=0.1)
    assert out["ghost"]["off_gt_pct"] == pytest.approx(100 * 2.0 / ghost.area, rel=0.05)


def _seed_rows(vcycle, hessian):
    return {seed: {"vcycle": {"chamfer_l1_m": v, "accuracy_cm": 1.0, "completeness_cm": 2.0, "f_score": 90.0,
                              "smoothness": 0.5},
                   "hessian": {"chamfer_l1_m": h, "accuracy_cm": 1.0, "completeness_cm": 2.0, "f_score": 90.0,
                               "smoothness": 0.4}}
            for seed, (v, h) in enumerate(zip(vcycle, hessian))}


def test_the_hessian_gain_counts_only_beyond_the_seed_spread():
    from bench_prior import summarise
    summary = summarise({
        # lower on every seed by 0.0010, the V-cycle row's seeds 0.0002 apart: a gain
        "clear": _seed_rows([0.0300, 0.0302, 0.0304], [0.0290, 0.0292, 0.0294]),
        # lower on every seed, but by less than the seeds differ
        "small": _seed_rows([0.0300, 0.0310, 0.0320], [0.0299, 0.0309, 0.0319]),
        # a large mean gain carried by one seed while another gets worse
        "mixed": _seed_rows([0.0300, 0.0300, 0.0300], [0.0250, 0.0301, 0.0299]),
        # one seed proves nothing
        "one": _seed_rows([0.0300], [0.0200]),
    })
    assert {name: entry["beyond_spread"] for name, entry in summary.items()} == \
        {"clear": True, "small": False, "mixed": False, "one": False}
    assert summary["clear"]["mean_gain"] == pytest.approx(0.0010)
    assert summary["clear"]["chamfer_differences"] == pytest.approx([-0.0010] * 3)


def test_label_check_reads_the_true_cosine_off_the_exact_mesh_and_the_overstatement():
    """bench_normals: rays from 1.73 m up to a flat ground get |cos| = height / range from the
    mesh; estimates of twice that, and of 1 (no normal), are read as 2x and range / height."""
    import trimesh
    from bench_normals import summary_rows, true_cosines
    ground = trimesh.creation.box(bounds=[[-30.0, -30.0, -1.0], [30.0, 30.0, 0.0]])
    r = np.linspace(5.0, 25.0, 200)
    hits = np.stack([r, np.zeros_like(r), np.zeros_like(r)], axis=1)
    origins = np.tile([0.0, 0.0, 1.73], (len(r), 1))
    truth = true_cosines(ground, hits, origins)
    np.testing.assert_allclose(truth, 1.73 / np.hypot(r, 1.73), rtol=1e-6)
    estimated = np.where(np.arange(len(r)) % 2 == 0, 2.0 * truth, 1.0)
    rows = summary_rows(r, np.zeros(len(r), dtype=int), ["ground"], estimated, truth)
    assert [row["range_m"] for row in rows] == [[0, 10], [10, 20], [20, 30]]
    for row in rows:
        assert row["no_normal_pct"] == pytest.approx(50.0, abs=3.0)
        assert row["over_p50"] >= 2.0 and row["over_p90"] > 5.0
        assert row["over_2x_pct"] == pytest.approx(50.0, abs=3.0)


def test_a_poisson_row_is_reused_only_when_made_with_the_same_poisson_inputs(tmp_path):
    """Poisson reads its own inputs, not the mapper's grid: a previous row made with other inputs
    (or by a run that did not record them) is refused, one made with the same is reused whatever
    the mapper's settings were; a learned row is reused whatever Poisson's inputs were."""
    from quality.baselines import POISSON
    (tmp_path / "rows" / "poisson").mkdir(parents=True)
    (tmp_path / "rows" / "poisson" / "mesh.ply").write_text("")
    inputs = dataclasses.asdict(POISSON)

    def previous(settings):
        rows = [{"name": "poisson", "faces": 10}]
        (tmp_path / "quality.json").write_text(json.dumps({"rows": rows, "settings": settings}))

    now = {"config": {"mesher": {"resolution": 0.05}}, "poisson": inputs}
    previous({"config": {"mesher": {"resolution": 0.1}}, "poisson": inputs})
    assert previous_rows(tmp_path, ["poisson"], False, now)["poisson"]["faces"] == 10
    previous({"config": {"mesher": {"resolution": 0.05}}, "poisson": {**inputs, "voxel": 0.025}})
    with pytest.raises(SystemExit, match="poisson.voxel"):
        previous_rows(tmp_path, ["poisson"], False, now)
    previous({"config": {"mesher": {"resolution": 0.05}}})
    with pytest.raises(SystemExit, match="row poisson"):
        previous_rows(tmp_path, ["poisson"], False, now)
    (tmp_path / "rows" / "hessian").mkdir()
    (tmp_path / "rows" / "hessian" / "mesh.ply").write_text("")
    rows = [{"name": "hessian", "faces": 5}]
    (tmp_path / "quality.json").write_text(json.dumps({"rows": rows, "settings": now | {"poisson": {}}}))
    assert previous_rows(tmp_path, ["hessian"], False, now)["hessian"]["faces"] == 5, \
        "a learned row does not depend on Poisson's inputs"

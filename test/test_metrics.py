"""Reconstruction metrics against analytic cases: shifted planes, concentric spheres, half cover."""
import json
import math

import numpy as np
import pytest
import trimesh

from hessianforge_ros import metrics
from hessianforge_ros.metrics import EvalConfig
from hessianforge_ros.tools import evaluate

# 1 cm voxels and >= 2 samples per voxel: sampling adds well under 1 mm to a 3 cm offset.
FINE = EvalConfig(samples=120_000, gt_samples=120_000, down_sample=0.01, crop_padding=0.1)


def square(size=2.0, z=0.0, x_range=None):
    """Two-triangle square of edge ``size`` (m) at height ``z``, optionally spanning ``x_range``."""
    h = size / 2
    x0, x1 = x_range if x_range is not None else (-h, h)
    vertices = np.array([[x0, -h, z], [x1, -h, z], [x1, h, z], [x0, h, z]], dtype=float)
    return trimesh.Trimesh(vertices, [[0, 1, 2], [0, 2, 3]], process=False)


def grid(n=21, size=2.0, jitter=0.0, seed=0):
    """Planar z=0 grid of n x n vertices, interior vertices moved in-plane by up to ``jitter``."""
    u = np.linspace(-size / 2, size / 2, n)
    x, y = np.meshgrid(u, u, indexing="ij")
    vertices = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    interior = (np.abs(vertices[:, :2]) < size / 2 - 1e-9).all(axis=1)
    offsets = np.random.default_rng(seed).uniform(-jitter, jitter, (n * n, 2))
    vertices[interior, :2] += offsets[interior]
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    return trimesh.Trimesh(vertices, np.r_[np.c_[a, b, c], np.c_[a, c, d]], process=False)


# ------------------------------------------------------------------------------- protocol


@pytest.mark.parametrize("d", [0.03, 0.07])
def test_shifted_plane_gives_the_offset_both_ways(d):
    # Same footprint, shifted along the normal only: every nearest neighbour lies straight
    # across, so no border region biases the means (a lateral shift or a crop that clips one
    # side would leave GT edge points facing a farther surface).
    m = metrics.evaluate_mesh(square(z=d), square(), FINE)
    assert m.accuracy_cm == pytest.approx(100 * d, abs=0.1)
    assert m.completeness_cm == pytest.approx(100 * d, abs=0.1)
    assert m.chamfer_l1_m == pytest.approx(d, abs=1e-3)
    assert m.chamfer_l2_m == pytest.approx(d, abs=1e-3)
    assert (m.precision, m.recall, m.f_score) == (100.0, 100.0, 100.0)
    assert m.n_pred_dropped == 0 and m.n_gt_clamped == 0


def test_plane_beyond_the_threshold_scores_zero():
    cfg = EvalConfig(**{**FINE.to_dict(), "crop": False})  # a 15 cm shift leaves the padded box
    m = metrics.evaluate_mesh(square(z=0.15), square(), cfg)
    assert m.accuracy_cm == pytest.approx(15.0, abs=0.1)
    assert (m.precision, m.recall, m.f_score) == (0.0, 0.0, 0.0)


def test_crop_removes_prediction_outside_the_gt_box():
    extra = square(z=3.0)  # a surface the ground truth never saw
    pred = trimesh.util.concatenate([square(), extra])
    cropped = metrics.evaluate_mesh(pred, square(), FINE)
    assert cropped.n_pred_dropped == 0 and cropped.accuracy_cm < 0.5
    uncropped = metrics.evaluate_mesh(pred, square(), EvalConfig(**{**FINE.to_dict(),
                                                                    "crop": False}))
    # Points beyond the 0.5 m truncation leave accuracy and precision, as in the protocol.
    assert uncropped.n_pred_dropped > 0.4 * uncropped.n_pred
    assert uncropped.precision == 100.0 and uncropped.accuracy_cm < 0.5
    with pytest.raises(ValueError, match="ground-truth bounds"):
        metrics.evaluate_mesh(extra, square(), FINE)


def test_concentric_spheres():
    pred = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    gt = trimesh.creation.icosphere(subdivisions=5, radius=1.05)
    cfg = EvalConfig(**{**FINE.to_dict(), "samples": 300_000, "gt_samples": 300_000})
    m = metrics.evaluate_mesh(pred, gt, cfg)
    assert m.accuracy_cm == pytest.approx(5.0, abs=0.1)
    assert m.completeness_cm == pytest.approx(5.0, abs=0.1)
    assert m.f_score == 100.0


def test_identical_meshes_err_only_by_the_sample_spacing():
    m = metrics.evaluate_mesh(square(), square(), FINE)
    # Independent samplings on one surface: voxel means a fraction of a voxel apart.
    assert 0 < m.accuracy_cm < 0.5 * 100 * FINE.down_sample
    assert 0 < m.completeness_cm < 0.5 * 100 * FINE.down_sample
    assert m.f_score == 100.0


def test_half_cover():
    pred = square(x_range=(-1.0, 0.0))
    m = metrics.evaluate_mesh(pred, square(), FINE)
    assert m.precision == 100.0
    # GT points with x < threshold are matched: (1 + 0.1) / 2 of the square.
    assert m.recall == pytest.approx(55.0, abs=1.0)
    # Right half: distance x clamped at 0.5, mean (0.5**2 / 2 + 0.5 * 0.5) / 1 = 0.375 m;
    # over the whole square 0.1875 m.
    assert m.completeness_cm == pytest.approx(18.75, abs=0.3)
    assert m.n_gt_clamped / m.n_gt == pytest.approx(0.25, abs=0.01)


def test_common_region_compares_methods_on_shared_surface():
    # The half square ends inside the voxel column [-0.25, 0): the region ends at x = 0, plus the
    # 5 cm margin.
    full, half = square(), square(x_range=(-1.0, -0.1))
    samples = [metrics.sample_mesh(p, 50_000, seed=3) for p in (full, half)]
    region = metrics.common_region(samples, voxel=0.25)
    assert region.contains(np.array([[-0.5, 0.0, 0.0], [0.5, 0.0, 0.0], [-0.5, 0.0, 1.0],
                                     [0.03, 0.0, 0.0], [0.07, 0.0, 0.0]])
                           ).tolist() == [True, False, False, True, False]
    for pred, missed in ((full, 0.0), (half, 0.05)):
        m = metrics.evaluate_mesh(pred, square(), FINE, region=region)
        assert m.precision == 100.0
        # the region's GT spans x in [-1, 0.05]; the half misses the strip 10-15 cm past its end
        assert m.recall == pytest.approx(100.0 * (1.0 - missed / 1.05), abs=0.5)
    empty = metrics.common_region([samples[0], samples[1] + 10.0])
    assert len(empty.codes) == 0
    with pytest.raises(ValueError, match="region"):
        metrics.evaluate_mesh(full, square(), FINE, region=empty)


def test_common_region_answers_the_same_in_batches():
    region = metrics.common_region([metrics.sample_mesh(square(x_range=(-1.0, -0.1)), 20_000, seed=5)])
    points = np.random.default_rng(6).uniform(-1.2, 1.2, (5_000, 3)) * [1.0, 1.0, 0.1]
    whole = region.contains(points, batch=len(points))
    assert 0 < whole.sum() < len(points)
    assert region.contains(points, batch=7).tolist() == whole.tolist()


def test_common_region_holds_a_surface_on_a_voxel_face():
    # The GT plane z = 0 lies on a face of the region's voxel grid; one method predicts it 1 cm
    # below (voxel layer -1 only), the other 1 cm above (layer 0 only). Strict voxel membership
    # would leave no shared voxel (or drop the GT points) and score correct surfaces as missing.
    below, above = square(z=-0.01), square(z=0.01)
    samples = [metrics.sample_mesh(p, 50_000, seed=4) for p in (below, above)]
    region = metrics.common_region(samples, voxel=0.25)
    assert region.contains(np.array([[0.3, 0.3, 0.0], [0.3, 0.3, -0.04], [0.3, 0.3, 0.4]])
                           ).tolist() == [True, True, False]
    for pred in (below, above):
        m = metrics.evaluate_mesh(pred, square(), FINE, region=region)
        assert m.precision == 100.0 and m.recall == 100.0
        assert m.accuracy_cm == pytest.approx(1.0, abs=0.1)
        assert m.n_gt > 0.9 * metrics.evaluate_mesh(pred, square(), FINE).n_gt


def test_evaluate_points_matches_analytic_offset():
    rng = np.random.default_rng(0)
    gt = np.c_[rng.uniform(-1, 1, (60_000, 2)), np.zeros(60_000)]
    pred = np.c_[rng.uniform(-1, 1, (60_000, 2)), np.full(60_000, 0.05)]
    m = metrics.evaluate_points(pred, gt, EvalConfig(down_sample=0.02, crop_padding=0.1))
    assert m.accuracy_cm == pytest.approx(5.0, abs=0.1)
    assert m.completeness_cm == pytest.approx(5.0, abs=0.1)


def test_sparse_sampling_warns():
    with pytest.warns(RuntimeWarning, match="biased"):
        metrics.evaluate_mesh(square(), square(), EvalConfig(samples=1000, gt_samples=1000))


def test_all_points_dropped_leaves_accuracy_undefined():
    m = metrics.metrics_from_distances(np.full(10, 2.0), np.full(10, 2.0))
    assert math.isnan(m.accuracy_cm) and m.precision == 0.0 and m.f_score == 0.0
    assert m.completeness_cm == pytest.approx(50.0)  # clamped at truncation_com
    d = m.to_dict()
    assert d["accuracy_cm"] is None and d["chamfer_l1_m"] is None
    json.dumps(d, allow_nan=False)


@pytest.mark.parametrize("field, value", [("threshold", 0.0), ("samples", 0),
                                          ("down_sample", -0.1), ("truncation_com", -1.0)])
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        EvalConfig(**{field: value})


# ------------------------------------------------------------------------------- point sets


def test_sample_mesh_is_uniform_by_area_and_seeded():
    # Triangle A (area 0.5) and triangle B (area 1.5) side by side in the z=0 plane.
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 3, 0]], dtype=float)
    mesh = trimesh.Trimesh(vertices, [[0, 1, 2], [1, 3, 2]], process=False)
    points = metrics.sample_mesh(mesh, 40_000, seed=7)
    assert points.shape == (40_000, 3) and np.all(points[:, 2] == 0)
    in_a = points[:, 0] + points[:, 1] <= 1.0 + 1e-12
    assert in_a.mean() == pytest.approx(0.25, abs=0.01)
    assert np.array_equal(points, metrics.sample_mesh(mesh, 40_000, seed=7))
    with pytest.raises(ValueError, match="zero area"):
        metrics.sample_mesh(trimesh.Trimesh(vertices[:3] * [1, 0, 0], [[0, 1, 2]],
                                            process=False), 10)


def test_voxel_down_sample_keeps_one_mean_per_voxel():
    points = np.array([[0.01, 0.01, 0.01], [0.03, 0.03, 0.03],   # voxel (0, 0, 0)
                       [-0.01, 0.0, 0.0],                          # voxel (-1, 0, 0)
                       [0.11, 0.0, 0.0], [0.19, 0.0, 0.0]])        # voxel (1, 0, 0)
    out = metrics.voxel_down_sample(points, 0.1)
    expected = np.array([[-0.01, 0.0, 0.0], [0.02, 0.02, 0.02], [0.15, 0.0, 0.0]])
    assert np.allclose(out[np.lexsort(out.T[::-1])], expected)
    far = metrics.voxel_down_sample(points + 1e5, 0.1)  # UTM-sized coordinates
    assert np.allclose(np.sort(far[:, 0]) - 1e5, np.sort(expected[:, 0]), atol=1e-9)
    assert metrics.voxel_down_sample(np.zeros((0, 3)), 0.1).shape == (0, 3)


def test_crop_to_bounds_includes_the_bounds():
    points = np.array([[0, 0, 0], [1, 1, 1], [1.01, 0, 0], [0.5, -0.5, 0.5]])
    out = metrics.crop_to_bounds(points, np.zeros(3), np.ones(3))
    assert out.tolist() == [[0, 0, 0], [1, 1, 1]]


# ------------------------------------------------------------------------------- smoothness


def test_curvature_is_zero_on_a_plane():
    mesh = grid(jitter=0.02)
    curvature = metrics.vertex_mean_curvature(mesh)
    rim = (np.abs(mesh.vertices[:, :2]) > 0.999).any(axis=1)
    assert np.all(np.isnan(curvature[rim])) and np.all(np.isfinite(curvature[~rim]))
    assert metrics.mean_abs_curvature(mesh) < 1e-9


@pytest.mark.parametrize("radius", [0.5, 2.0])
def test_curvature_of_a_sphere_is_one_over_radius(radius):
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    assert metrics.mean_abs_curvature(mesh) == pytest.approx(1 / radius, rel=0.02)


def test_curvature_mask_selects_vertices():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    plane = grid()
    plane.apply_translation([5.0, 0.0, 0.0])
    mesh = trimesh.util.concatenate([sphere, plane])
    on_plane = mesh.vertices[:, 0] > 3.0
    assert metrics.mean_abs_curvature(mesh, on_plane) < 1e-9
    assert metrics.mean_abs_curvature(mesh, ~on_plane) == pytest.approx(1.0, rel=0.03)
    assert math.isnan(metrics.mean_abs_curvature(mesh, np.zeros(len(mesh.vertices), bool)))
    with pytest.raises(ValueError, match="vertex_mask"):
        metrics.mean_abs_curvature(mesh, on_plane[:-1])


@pytest.mark.parametrize("as_points", [False, True])
def test_flat_region_mask_finds_planes(as_points):
    ground = square(size=4.0)
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.6)
    ball.apply_translation([0.0, 0.0, 2.0])
    gt = trimesh.util.concatenate([ground, ball])
    if as_points:
        gt = metrics.sample_mesh(gt, 20_000, seed=1)
    on_ground = metrics.sample_mesh(ground, 500, seed=2)
    on_ball = metrics.sample_mesh(ball, 500, seed=3)
    away = on_ground + [0.0, 0.0, 1.0]
    mask = metrics.flat_region_mask(np.vstack([on_ground, on_ball, away]), gt)
    assert mask[:500].all()
    assert not mask[500:].any()


def test_observed_part_keeps_the_ground_truth_near_hits():
    # hits over the left half of the unit square only: its right half was never observed
    rng = np.random.default_rng(0)
    hits = np.column_stack([rng.uniform(0, 0.4, 500), rng.uniform(-0.5, 0.5, 500), np.zeros(500)])
    kept = metrics.observed_part(square(1.0, x_range=(0.0, 1.0)), np.vstack([hits, [np.nan, 0, 0]]), radius=0.05,
                                 samples=20_000)
    assert kept[:, 0].max() < 0.46
    assert 0.40 < len(kept) / 20_000 < 0.47  # the left 0.4 m and its 5 cm fringe
    with pytest.raises(metrics.EvalInputError, match="no finite hit"):
        metrics.observed_part(square(), np.full((3, 3), np.nan))


def _bottomless_box(lo, hi) -> trimesh.Trimesh:
    box = trimesh.creation.box(bounds=[lo, hi])
    return trimesh.Trimesh(box.vertices, box.faces[box.face_normals[:, 2] > -0.5], process=False)


def test_inside_solids_finds_the_surface_that_other_parts_cover():
    # a ground sheet (normals up); a car's body open at the bottom on it, a closed cabin on the
    # body; two buildings touching along x = 5; a ball half sunk into the ground; a closed slab
    # floating 2-3 m above the ground (a canopy: the ground under it is seen from the side)
    ground = trimesh.creation.box(bounds=[[-10, -10, -1], [10, 10, 0]])
    ground = trimesh.Trimesh(ground.vertices, ground.faces[ground.face_normals[:, 2] > 0.5], process=False)
    body = _bottomless_box([0, 0, 0], [2, 4, 1])
    cabin = trimesh.creation.box(bounds=[[0.2, 1, 1], [1.8, 3, 1.5]])
    tall, low = _bottomless_box([3, 0, 0], [5, 2, 3]), _bottomless_box([5, 0, 0], [7, 2, 2])
    ball = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    ball.apply_translation([-5, -5, 0])
    canopy = trimesh.creation.box(bounds=[[-8, 5, 2], [-6, 7, 3]])
    mesh = trimesh.util.concatenate([ground, body, cabin, tall, low, ball, canopy])
    points, faces = metrics.sample_surface(mesh, 200_000, seed=3)
    assert np.array_equal(points, metrics.sample_mesh(mesh, 200_000, seed=3))
    hidden = metrics.inside_solids(mesh, points, faces)
    x, y, z = points.T
    normal = mesh.face_normals[faces]

    def within(lo, hi, margin=0.02):
        return np.all((points > np.add(lo, margin)) & (points < np.subtract(hi, margin)), axis=1)

    def all_hidden(selected):
        assert selected.sum() > 100 and hidden[selected].all()

    on_ground = (z == 0) & (normal[:, 2] > 0.99)
    for under in (within([0, 0, -1], [2, 4, 1]), within([3, 0, -1], [7, 2, 1]), np.hypot(x + 5, y + 5) < 0.98):
        all_hidden(on_ground & under)
    free = on_ground & ~np.any([within([-0.04, -0.04, -1], [2.04, 4.04, 1]), within([2.96, -0.04, -1], [7.04, 2.04, 1]),
                                np.hypot(x + 5, y + 5) < 1.02], axis=0)
    assert free.sum() > 1000 and not hidden[free].any()
    body_top = (np.abs(z - 1) < 1e-9) & (normal[:, 2] > 0.99)
    all_hidden(body_top & within([0.2, 1, 0], [1.8, 3, 2]))
    assert not hidden[body_top & ~within([0.18, 0.98, 0], [1.82, 3.02, 2], margin=0)].any()
    shared = (np.abs(x - 5) < 1e-9) & (np.abs(normal[:, 0]) > 0.99)  # the walls at x = 5, both sides
    all_hidden(shared & (z < 1.98))
    assert not hidden[shared & (z > 2.02)].any()
    on_ball = np.abs(np.hypot(np.hypot(x + 5, y + 5), z) - 1) < 0.02
    all_hidden(on_ball & (z < -0.05))
    assert not hidden[on_ball & (z > 0.05)].any()
    below_canopy = on_ground & within([-8, 5, -1], [-6, 7, 1])
    assert below_canopy.sum() > 100 and not hidden[below_canopy].any()
    walls = (np.abs(normal[:, 2]) < 0.01) & (points[:, 0] < 2.5)  # the car's sides and the cabin's
    assert not hidden[walls & (z > 0.02)].any()
    assert len(metrics.inside_solids(mesh, points[:0], faces[:0])) == 0


# ------------------------------------------------------------------------------- figures


def test_side_by_side_png(tmp_path):
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 1, (1000, 3))
    out = tmp_path / "sub" / "bench.png"
    metrics.render_meshes_side_by_side([("a", points, points[:, 0] * 0.1),
                                        ("b", points + 0.5, points[:, 1] * 0.2)], out,
                                       max_error=0.1, title="two methods")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in out.parent.iterdir()] == ["bench.png"]  # no temporary left
    with pytest.raises(ValueError, match="errors"):
        metrics.render_error_png(points, np.zeros(3), tmp_path / "x.png")


def test_shaded_render_png(tmp_path):
    from hessianforge_ros.render import render_mesh_png
    out = tmp_path / "shaded.png"
    render_mesh_png(trimesh.creation.icosphere(2), out, width=200, samples=50_000, title="sphere")
    image = plt_imread(out)
    assert [p.name for p in tmp_path.iterdir()] == ["shaded.png"]
    lit = (image[..., :3] < 0.99).any(axis=2)
    assert 0.2 < lit.mean() < 0.95  # the sphere fills part of the frame, not all of it
    assert image[..., :3][lit].std() > 0.02  # shaded, not flat
    with pytest.raises(ValueError, match="no faces"):
        render_mesh_png(trimesh.Trimesh(), tmp_path / "empty.png")


def plt_imread(path):
    import matplotlib.image
    return matplotlib.image.imread(path)


# ------------------------------------------------------------------------------- command line


def _write(tmp_path):
    pred, gt = tmp_path / "pred.ply", tmp_path / "gt.ply"
    # 1.5 cm: inside the default 2 cm padding of the flat GT's bounding box
    pred.write_bytes(trimesh.exchange.ply.export_ply(square(z=0.015)))
    cloud = trimesh.PointCloud(metrics.sample_mesh(square(), 40_000, seed=1))
    gt.write_bytes(trimesh.exchange.ply.export_ply(cloud))
    return pred, gt


def test_cli_prints_json_and_plots(tmp_path, capsys):
    pred, gt = _write(tmp_path)
    png = tmp_path / "err.png"
    rc = evaluate.main([str(pred), str(gt), "--samples", "40000", "--threshold", "0.05",
                        "--plot", str(png)])
    out = capsys.readouterr().out.strip().splitlines()
    assert rc == 0 and len(out) == 1
    record = json.loads(out[0])
    assert set(metrics.Metrics.__dataclass_fields__) <= set(record)
    assert {"pred", "gt", "settings", "plot", "mean_abs_curvature_flat_inv_m"} <= set(record)
    assert record["settings"]["threshold"] == 0.05 and record["threshold_m"] == 0.05
    assert record["accuracy_cm"] == pytest.approx(1.5, abs=0.3)
    assert png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("case", ["missing", "garbage", "points"])
def test_cli_bad_input_names_the_file(tmp_path, capsys, case):
    pred, gt = _write(tmp_path)
    if case == "missing":
        pred = tmp_path / "nowhere.ply"
    elif case == "garbage":
        pred.write_text("not a mesh\n")
    else:
        pred = gt  # a point cloud where a mesh is needed
    rc = evaluate.main([str(pred), str(gt)])
    captured = capsys.readouterr()
    assert rc == 2 and captured.out == ""
    assert str(pred) in captured.err


def test_cli_prediction_outside_gt(tmp_path, capsys):
    pred, gt = _write(tmp_path)
    pred.write_bytes(trimesh.exchange.ply.export_ply(square(z=5.0)))
    assert evaluate.main([str(pred), str(gt)]) == 2
    err = capsys.readouterr().err
    assert str(pred) in err and str(gt) in err


def test_cli_help_lists_defaults(capsys):
    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(["--help"])
    assert exit_info.value.code == 0
    assert "default: 0.1" in capsys.readouterr().out


def test_cli_common_with_scores_every_method_on_the_surface_all_of_them_cover(tmp_path, capsys):
    """A full and a partial reconstruction of a 2 m square: alone, the partial one misses a third
    of the recall; compared on their common region (each run naming the other), both are complete, and
    both runs use the same region."""
    gt, full, half = tmp_path / "gt.ply", tmp_path / "full.ply", tmp_path / "half.ply"
    gt.write_bytes(trimesh.exchange.ply.export_ply(square()))
    full.write_bytes(trimesh.exchange.ply.export_ply(square(z=0.01)))
    # The half ends 0.2 m into a 0.25 m region voxel: the region's border then lies within the
    # F-score threshold of its edge (see metrics.common_region for the border rule).
    half.write_bytes(trimesh.exchange.ply.export_ply(square(z=-0.01, x_range=(-1.0, 0.2))))
    settings = ["--samples", "40000", "--gt-samples", "40000"]

    def run(*argv):
        assert evaluate.main([*argv, *settings]) == 0
        return json.loads(capsys.readouterr().out)

    alone = run(str(half), str(gt))
    assert 60.0 < alone["recall"] < 70.0 and "common_region_voxels" not in alone
    half_run = run(str(half), str(gt), "--common-with", str(full))
    full_run = run(str(full), str(gt), "--common-with", str(half))
    assert half_run["common_region_voxels"] == full_run["common_region_voxels"] > 0
    assert half_run["common_with"] == [str(full)]
    for record in (half_run, full_run):
        assert record["recall"] > 98.0 and record["accuracy_cm"] == pytest.approx(1.0, abs=0.25)


def test_cli_truncations_and_a_pcd_ground_truth(tmp_path, capsys):
    """The truncations reach the metrics; a ground-truth point cloud may be a PCD file."""
    pred = tmp_path / "pred.ply"
    pred.write_bytes(trimesh.exchange.ply.export_ply(square(z=0.2)))
    points = metrics.sample_mesh(square(), 40_000, seed=1).astype(np.float32)
    header = ("VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
              f"WIDTH {len(points)}\nHEIGHT 1\nPOINTS {len(points)}\nDATA binary\n").encode()
    gt = tmp_path / "gt.pcd"
    gt.write_bytes(header + points.tobytes())
    assert evaluate.main([str(pred), str(gt), "--samples", "40000", "--no-crop"]) == 0
    wide = json.loads(capsys.readouterr().out)
    assert wide["accuracy_cm"] == pytest.approx(20.0, abs=0.2)
    assert evaluate.main([str(pred), str(gt), "--samples", "40000", "--no-crop", "--truncation-acc",
                          "0.1", "--truncation-com", "0.15"]) == 0
    tight = json.loads(capsys.readouterr().out)
    assert tight["accuracy_cm"] is None and tight["precision"] == 0.0  # every point 0.2 m off
    assert tight["completeness_cm"] == pytest.approx(15.0, abs=0.1)
    assert tight["settings"]["truncation_acc"] == 0.1
    gt.write_bytes(b"VERSION 0.7\nFIELDS x y z\n")
    assert evaluate.main([str(pred), str(gt)]) == 2
    assert str(gt) in capsys.readouterr().err

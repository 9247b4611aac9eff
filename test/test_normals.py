"""Scan normals, incidence cosines, and the tangent-plane labels built from them."""
import numpy as np
import torch

from hessianforge_ros.simulation import analytic as scenes
from hessianforge_ros.config import SamplingConfig
from hessianforge_ros.normals import HitMap, ScanNormals, _eigen, incidence_cosines, pca_normals
from hessianforge_ros.sampling import sample_scan


def test_pca_normals_of_a_noisy_plane_and_no_normal_on_a_line():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-2.0, 2.0, (2000, 2))
    tilt = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    plane = np.c_[xy, -(tilt[0] * xy[:, 0] + tilt[1] * xy[:, 1]) / tilt[2]]
    plane += rng.normal(0.0, 0.005, plane.shape)
    normals, valid = pca_normals(plane, 16)
    assert valid.mean() > 0.95
    assert np.median(np.abs(normals[valid] @ tilt)) > 0.99
    line = np.c_[np.linspace(0.0, 5.0, 500), np.zeros(500), np.zeros(500)] + rng.normal(0, 1e-4, (500, 3))
    assert not pca_normals(line, 16)[1].any()


ORIGIN = np.array([0.0, 0.0, 1.7])  # sensor height over the analytic scene's ground z = 0


def ground_hits() -> np.ndarray:
    """Exact hits (N,3) on the ground of one scan from ORIGIN."""
    _, hits = scenes.scan(ORIGIN, max_range=12.0)
    return hits[np.abs(hits[:, 2]) < 1e-6]


def sample_ground(cfg: SamplingConfig, plane: bool = True):
    """Samples of the ground scan (tangent-plane labels, or projective ones) and each ray's cosine (N,)."""
    ground = ground_hits()
    cos = incidence_cosines(ground, ORIGIN, 32, floor=0.01)
    samples = sample_scan(ground, ORIGIN, cfg, np.random.default_rng(0), cos if plane else None)
    return samples, torch.tensor(cos, dtype=torch.float32)


def test_incidence_cosine_on_the_ground_is_height_over_range():
    ground = ground_hits()
    cos = incidence_cosines(ground, ORIGIN, 32, floor=0.01)
    expected = ORIGIN[2] / np.linalg.norm(ground - ORIGIN, axis=1)
    resolved = cos < 1.0  # rays whose neighbourhood gave a normal
    assert resolved.mean() > 0.8
    np.testing.assert_allclose(cos[resolved], expected[resolved], atol=0.02)


def test_plane_labels_are_the_distance_to_the_ground_and_ray_labels_overstate_it():
    cfg = SamplingConfig(rays_per_scan=10**6, free_samples=8, truncation=10.0)
    plane, cos = sample_ground(cfg)
    ray, _ = sample_ground(cfg, plane=False)
    resolved = (cos < 1.0).repeat_interleave(cfg.surface_samples + cfg.free_samples)
    height = plane.points[:, 2]  # the exact signed distance to the ground plane z = 0
    err_plane = (plane.labels - height)[resolved].abs()
    err_ray = (ray.labels - height)[resolved].abs()
    assert float(err_plane.max()) < 0.02
    assert float(err_ray.median()) > 10 * float(err_plane.median())


def test_plane_label_band_reaches_sigma_off_the_surface_at_grazing_incidence():
    cfg = SamplingConfig(rays_per_scan=10**6, free_samples=0, truncation=10.0)
    s, cos = sample_ground(cfg)
    ray_cos = cos.repeat_interleave(cfg.surface_samples)
    steep = (ray_cos < 1.0) & (ray_cos >= 1.0 / cfg.max_band_stretch)
    grazing = ray_cos < 0.5 / cfg.max_band_stretch
    # perpendicular spread sigma where the stretch is not capped, sigma*cos*stretch beyond
    assert abs(float(s.labels[steep].std()) - cfg.surface_sigma) < 0.1 * cfg.surface_sigma
    assert float(s.labels[grazing].std()) < 0.6 * cfg.surface_sigma


def test_cosines_of_chosen_rays_use_the_whole_scan_as_neighbours():
    _, hits = scenes.scan(ORIGIN, max_range=12.0)
    hits[::97] = np.nan  # dropouts must not break the neighbour search
    index = np.random.default_rng(1).choice(len(hits), 500, replace=False)
    full = incidence_cosines(hits, ORIGIN, 32, floor=0.01)
    np.testing.assert_allclose(incidence_cosines(hits, ORIGIN, 32, floor=0.01, index=index), full[index])
    assert np.all(full[::97] == 1.0)


def rows(points) -> list:
    """Points as a sorted list of rows (the hit map keeps them in voxel-key order)."""
    return sorted(map(tuple, np.asarray(points).tolist()))


def test_hit_map_keeps_the_first_point_per_voxel_within_the_radius():
    m = HitMap(voxel=0.5, radius=10.0)
    m.add(np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [1.1, 0.0, 0.0], [np.nan, 0.0, 0.0]]), np.zeros(3))
    m.add(np.array([[0.3, 0.3, 0.3], [9.0, 0.0, 0.0]]), np.zeros(3))  # first voxel taken: skipped
    assert rows(m.points) == rows([[0.1, 0.1, 0.1], [1.1, 0.0, 0.0], [9.0, 0.0, 0.0]])
    assert np.all(np.diff(m.keys) > 0)
    m.add(np.zeros((0, 3)), np.array([15.0, 0.0, 0.0]))  # the sensor moved: only x = 9 is near
    np.testing.assert_allclose(m.points, [[9.0, 0.0, 0.0]])


def test_a_loaded_hit_map_keeps_one_point_per_voxel_and_goes_on_as_before():
    saved = np.array([[1.1, 0.0, 0.0], [0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [np.inf, 0.0, 0.0]])
    m = HitMap(voxel=0.5, radius=10.0)
    m.load(saved)
    assert rows(m.points) == rows([[1.1, 0.0, 0.0], [0.1, 0.1, 0.1]])
    m.add(np.array([[0.3, 0.3, 0.3], [2.6, 0.0, 0.0]]), np.zeros(3))  # its voxels count as taken
    assert rows(m.points) == rows([[1.1, 0.0, 0.0], [0.1, 0.1, 0.1], [2.6, 0.0, 0.0]])


def test_closed_form_eigen_decomposition_matches_lapack():
    rng = np.random.default_rng(3)
    spread = rng.normal(size=(500, 32, 3)) * np.array([1.0, 0.3, 0.01])
    rot = np.linalg.qr(rng.normal(size=(500, 3, 3)))[0]
    nb = spread @ rot
    nb -= nb.mean(axis=1, keepdims=True)
    cov = np.matmul(nb.transpose(0, 2, 1), nb) / 32
    values, vector = _eigen(cov)
    ref_values, ref_vectors = np.linalg.eigh(cov)
    np.testing.assert_allclose(values, ref_values, atol=1e-12 * np.abs(ref_values).max())
    assert np.abs(np.einsum("ni,ni->n", vector, ref_vectors[:, :, 0])).min() > 1 - 1e-9


def test_scan_normals_reuse_estimates_and_look_again_from_closer():
    # A second scan from the same place reuses every estimate; rays into the same voxels from
    # under half the range estimate again, and both agree with estimates from scratch.
    hits, _ = scenes.scan(ORIGIN, max_range=12.0)
    r = np.linalg.norm(hits - ORIGIN, axis=1)
    patch = np.flatnonzero((np.abs(hits[:, 2]) < 1e-6) & (r > 7.0) & (r < 9.0) & (np.abs(hits[:, 1]) < 1.2) & (hits[:, 0] < 0))
    assert len(patch) > 50
    normals = ScanNormals(k=32, floor=0.01, voxel=0.1, radius=40.0)
    first = normals.cosines(hits[patch], ORIGIN, hits)
    assert normals.estimated == len(patch)
    np.testing.assert_allclose(first, incidence_cosines(hits, ORIGIN, 32, 0.01, index=patch))
    again = normals.cosines(hits[patch], ORIGIN, hits)
    assert normals.estimated == 0
    np.testing.assert_allclose(again, first)
    above = np.r_[hits[patch, :2].mean(axis=0), ORIGIN[2]]  # over the patch: ranges under 3 m
    closer = normals.cosines(hits[patch], above, hits)
    assert normals.estimated == len(patch)
    expected = above[2] / np.linalg.norm(hits[patch] - above, axis=1)
    resolved = closer < 1.0
    assert resolved.mean() > 0.8
    np.testing.assert_allclose(closer[resolved], expected[resolved], atol=0.02)

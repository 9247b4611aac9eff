"""Mesh refinement: cotangent Laplacian, the gated update by hand, noisy sphere, cube and plane."""
import math

import numpy as np
import pytest
import torch
import trimesh

from hessianforge_ros.config import RefineConfig
from hessianforge_ros.device import pick_device
from hessianforge_ros.refine import cotangent_laplacian, mean_laplacian_norm, refine_mesh
from test_metrics import grid


@pytest.fixture(autouse=True)
def one_thread():
    """Small tensors run faster on one intra-op thread than on contended shared cores."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def dense_laplacian(vertices, faces):
    v = torch.as_tensor(np.asarray(vertices, dtype=np.float64))
    return cotangent_laplacian(v, torch.as_tensor(np.asarray(faces))).to_dense().numpy()


def noisy_sphere(subdivisions=4, sigma=0.01, seed=0):
    """Unit icosphere with Gaussian noise of ``sigma`` (m) along the normals."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    noise = np.random.default_rng(seed).normal(0.0, sigma, (len(mesh.vertices), 1))
    return mesh.vertices * (1.0 + noise), mesh.faces


def plane_grid(n=31):
    """z=0 grid of n x n vertices over [-1, 1]^2 (m): ``(V, 3)`` vertices, ``(F, 3)`` faces."""
    mesh = grid(n=n, size=2.0)
    return np.array(mesh.vertices), np.array(mesh.faces)


def pyramid(height):
    """Apex 0 at (0, 0, height) over the rim (+-1, 0, 0), (0, +-1, 0): four faces, open base."""
    vertices = np.array([[0, 0, height], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], float)
    return vertices, np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])


def unit_normals(vertices, faces):
    n = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                 vertices[faces[:, 2]] - vertices[faces[:, 0]])
    return n / np.linalg.norm(n, axis=1, keepdims=True)


# ------------------------------------------------------------------------------ Laplacian


@pytest.mark.parametrize("kind", ["closed", "open"])
def test_laplacian_symmetric_with_zero_row_sums(kind):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    vertices = mesh.vertices + np.random.default_rng(1).normal(0, 0.02, mesh.vertices.shape)
    faces = mesh.faces if kind == "closed" else mesh.faces[mesh.triangles_center[:, 2] < 0.3]
    lap = dense_laplacian(vertices, faces)
    assert np.array_equal(lap, lap.T)
    assert np.abs(lap.sum(axis=1)).max() < 1e-12
    edges = {tuple(e) for e in np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)}
    off = np.argwhere(np.triu(lap, 1) != 0)
    assert {tuple(e) for e in off} <= edges  # weights only on mesh edges


def test_laplacian_by_hand():
    # right isosceles triangle: cot 90 = 0 faces edge 12, cot 45 = 1 faces edges 02 and 01
    lap = dense_laplacian([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    np.testing.assert_allclose(lap, [[-1.0, 0.5, 0.5], [0.5, -0.5, 0.0], [0.5, 0.0, -0.5]],
                               atol=1e-15)
    # pyramid: spokes w = cot = 1/sqrt(2h^2+1) (two faces each), rim w = h^2/(2 sqrt(2h^2+1))
    h = 0.5
    lap = dense_laplacian(*pyramid(h))
    root = math.sqrt(2 * h * h + 1)
    np.testing.assert_allclose(lap[0, 1:], 1 / root)
    np.testing.assert_allclose([lap[1, 2], lap[2, 3], lap[3, 4], lap[4, 1]], h * h / (2 * root))
    assert lap[1, 3] == 0.0 and lap[2, 4] == 0.0


def test_mean_laplacian_norm_matches_matrix():
    vertices, faces = noisy_sphere(subdivisions=2)
    lv = dense_laplacian(vertices, faces) @ vertices
    assert mean_laplacian_norm(vertices, faces) == pytest.approx(
        np.linalg.norm(lv, axis=1).mean(), rel=1e-12)


def test_degenerate_triangles_give_finite_weights():
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0],   # 3 coincides with 1
                         [2, 0, 0], [1, 1, 1]], float)
    faces = np.array([[0, 1, 2],
                      [1, 3, 5],      # zero area: two coincident corners
                      [0, 1, 4],      # zero area: three collinear corners
                      [1, 4, 5],
                      [2, 2, 5]])     # repeated index
    lap = dense_laplacian(vertices, faces)
    assert np.isfinite(lap).all()
    assert np.array_equal(lap, lap.T)
    assert np.abs(lap.sum(axis=1)).max() < 1e-9
    assert np.abs(lap - np.diag(np.diag(lap))).max() <= 100.0  # |cot| <= 100, two halves
    refined, info = refine_mesh(vertices, faces, RefineConfig(iterations=3))
    assert np.isfinite(refined).all() and math.isfinite(info["mean_lv_after"])


# ------------------------------------------------------------------------------ update rule


@pytest.mark.parametrize("gate_scale", [0.0, 2.0])
def test_one_step_by_hand(gate_scale):
    h, step = 0.5, 0.5
    vertices, faces = pyramid(h)
    refined, info = refine_mesh(vertices, faces, RefineConfig(iterations=1, step=step,
                                                              gate_scale=gate_scale))
    # spoke and rim weights as in test_laplacian_by_hand; (Lv)_0 = spoke * (0, 0, -4h) and at
    # rim vertex (1, 0, 0): spoke * (-1, 0, h) + rim * ((-1, 1, 0) + (-1, -1, 0))
    root = math.sqrt(2 * h * h + 1)
    spoke, rim = 1 / root, h * h / (2 * root)
    apex_lv = 4 * h * spoke
    rim_lv = math.hypot(spoke + 2 * rim, spoke * h)
    gate = math.exp(-gate_scale * apex_lv)
    # vbar_0 is the centroid of the four rim vertices (the apex itself left out): the origin
    np.testing.assert_allclose(refined[0], [0, 0, h - step * gate * h], atol=1e-12)
    np.testing.assert_allclose(refined[1:], vertices[1:], atol=1e-15)  # rim corners turn 90 deg
    assert info["mean_lv_before"] == pytest.approx((apex_lv + 4 * rim_lv) / 5)
    assert info["iterations"] == 1 and info["fixed_vertices"] == 4


def test_plane_boundary_slides_and_interior_flattens():
    vertices, faces = plane_grid()
    noisy = vertices.copy()
    noisy[:, 2] = np.random.default_rng(2).normal(0.0, 0.01, len(vertices))
    faces_before = faces.copy()
    refined, info = refine_mesh(noisy, faces, RefineConfig(iterations=10))
    assert np.array_equal(faces, faces_before) and refined.shape == noisy.shape
    on_x = np.isclose(np.abs(vertices[:, 0]), 1.0)
    on_y = np.isclose(np.abs(vertices[:, 1]), 1.0)
    corners = on_x & on_y
    np.testing.assert_allclose(refined[corners], noisy[corners], atol=1e-12)
    np.testing.assert_allclose(refined[on_x, 0], noisy[on_x, 0], atol=1e-12)  # stays on its side
    np.testing.assert_allclose(refined[on_y, 1], noisy[on_y, 1], atol=1e-12)
    interior = ~(on_x | on_y)
    assert np.abs(refined[interior, 2]).mean() < 0.3 * np.abs(noisy[interior, 2]).mean()
    assert np.abs(refined[:, 2]).mean() < np.abs(noisy[:, 2]).mean()
    # the rim is constrained: corners fixed, the others sliding (or fixed where the noise makes
    # the rim turn by more than feature_angle)
    assert info["sliding_vertices"] + info["fixed_vertices"] == 4 * 30
    assert info["sliding_vertices"] > 100


def test_curved_rim_does_not_shrink():
    vertices, faces = noisy_sphere(subdivisions=3)
    cap = trimesh.Trimesh(vertices, faces[vertices[faces].mean(axis=1)[:, 2] < 0.3], process=False)
    cap.remove_unreferenced_vertices()
    vertices, faces = np.array(cap.vertices), np.array(cap.faces)
    refined, info = refine_mesh(vertices, faces, RefineConfig(iterations=10))
    rim = np.unique(cap.edges[trimesh.grouping.group_rows(cap.edges_sorted, require_count=1)])
    radius_change = (np.linalg.norm(refined[rim, :2], axis=1)
                     - np.linalg.norm(vertices[rim, :2], axis=1))
    assert radius_change.min() > -1e-3  # the rim circle keeps its radius to within 1 mm ...
    assert info["mean_displacement"] > 0.02  # ... while the cap shrinks by centimetres


def test_converged_mesh_stops_early():
    vertices, faces = plane_grid(n=11)  # every vertex already at its 1-ring centroid
    refined, info = refine_mesh(vertices, faces, RefineConfig(iterations=10))
    assert info["iterations"] == 1 and info["mean_move"] < 1e-12
    np.testing.assert_allclose(refined, vertices, atol=1e-12)


def test_disabled_returns_input():
    vertices, faces = noisy_sphere(subdivisions=1)
    refined, info = refine_mesh(vertices, faces, RefineConfig(enabled=False))
    np.testing.assert_allclose(refined, vertices, atol=1e-12)
    assert info["iterations"] == 0


def test_device_and_dtypes():
    vertices, faces = noisy_sphere(subdivisions=1)
    out32, info = refine_mesh(vertices.astype(np.float32), faces, RefineConfig(device="auto"))
    assert out32.dtype == np.float32 and info["device"] == str(pick_device("auto"))
    if not torch.cuda.is_available():
        assert info["device"] == "cpu"
    out64, _ = refine_mesh(torch.from_numpy(vertices), torch.from_numpy(faces),
                           RefineConfig(device="cpu"))
    assert isinstance(out64, np.ndarray) and out64.dtype == np.float64
    np.testing.assert_allclose(out32, out64, atol=1e-5)


# ------------------------------------------------------------------------------ shapes


def test_noisy_sphere_gets_smoother_and_closer():
    vertices, faces = noisy_sphere(subdivisions=4, sigma=0.01)
    # uniform smoothing shrinks a 1 m sphere at 8 cm edges by ~0.7 mm per iteration at step 0.5,
    # so a few iterations remove most of the 1 cm noise before the shrinkage shows
    refined, info = refine_mesh(vertices, faces, RefineConfig(iterations=3))
    assert info["mean_lv_before"] == pytest.approx(mean_laplacian_norm(vertices, faces))
    assert info["mean_lv_after"] == pytest.approx(mean_laplacian_norm(refined, faces))
    assert info["mean_lv_after"] < 0.5 * info["mean_lv_before"]
    before = np.abs(np.linalg.norm(vertices, axis=1) - 1.0).mean()
    after = np.abs(np.linalg.norm(refined, axis=1) - 1.0).mean()
    assert after < 0.7 * before


def noisy_cube(subdivisions=4, sigma=0.005, seed=3):
    """Unit cube, each face a 16 x 16 grid at 4 subdivisions, isotropic noise ``sigma`` (m)."""
    mesh = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    for _ in range(subdivisions):
        mesh = mesh.subdivide()
    noise = np.random.default_rng(seed).normal(0.0, sigma, mesh.vertices.shape)
    return np.asarray(mesh.vertices), mesh.vertices + noise, np.asarray(mesh.faces)


def test_noisy_cube_flattens_and_keeps_its_edges():
    clean, noisy, faces = noisy_cube()
    # face-interior vertices lie on exactly one cube face, at |coordinate| = 0.5 along its axis
    on_face = (np.abs(np.abs(clean) - 0.5) < 1e-9).sum(axis=1) == 1
    axis = np.argmax(np.abs(clean), axis=1)[on_face]

    def off_plane(v):
        return np.abs(np.abs(v[on_face, axis]) - 0.5).mean()

    # mesh edges on the 12 cube edges: adjacent clean faces lie on different cube faces
    pairs = trimesh.Trimesh(clean, faces, process=False).face_adjacency
    n = unit_normals(clean, faces)
    pairs = pairs[np.abs((n[pairs[:, 0]] * n[pairs[:, 1]]).sum(axis=1)) < 0.5]
    assert len(pairs) == 12 * 16

    def dihedral(v):
        n = unit_normals(v, faces)
        cos = np.clip((n[pairs[:, 0]] * n[pairs[:, 1]]).sum(axis=1), -1.0, 1.0)
        return np.degrees(np.arccos(cos))

    # gate_scale 1: the gate stays ~1, i.e. the strongest smoothing; the feature rule must hold alone
    refined, info = refine_mesh(noisy, faces, RefineConfig(iterations=10, gate_scale=1.0,
                                                           feature_preserving=True))
    assert off_plane(refined) < 0.35 * off_plane(noisy)
    angles = dihedral(refined)
    assert angles.mean() > 80.0 and np.percentile(angles, 10) > 80.0
    assert info["fixed_vertices"] == 8 and info["sliding_vertices"] == 12 * 15
    # without the feature rule the same smoothing rounds the edges off
    rounded, _ = refine_mesh(noisy, faces, RefineConfig(iterations=10, gate_scale=1.0,
                                                        feature_preserving=False))
    assert dihedral(rounded).mean() < 60.0
    # a sharper gate (the default) already spares the rough edges somewhat on its own
    gated, _ = refine_mesh(noisy, faces, RefineConfig(iterations=10, feature_preserving=False))
    assert dihedral(gated).mean() > dihedral(rounded).mean() + 5.0

"""Blocked marching cubes: chunking invariance, masking to observed space, accuracy, orientation,
local updates, small-component removal, empty maps, and a trained field end to end.

Most tests replace the decoder by the exact SDF of the analytic scene (``scenes``), so the mesher is
checked on its own: the octree is allocated from scans as the trainer does, only the values differ.
The scene is moved by a small offset that is not a multiple of the grid step, so no surface passes
exactly through grid samples (zero values there make marching cubes' triangles degenerate).
"""
import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.csgraph
import scipy.spatial
import torch

from hessianforge_ros.simulation import analytic as scenes
from hessianforge_ros.config import config_from_flat
from hessianforge_ros.field import NeuralSDF
from hessianforge_ros.mesher import FACE_STEP, Mesher, query_closed
from hessianforge_ros import morton
from hessianforge_ros.ingest import scan_leaves
from hessianforge_ros.mapper import Mapper
from hessianforge_ros.sampling import SURFACE, sample_scan
from test_training import TRAJECTORY, small_config

SHIFT = np.array([0.013, 0.017, 0.011])  # scene offset (m), off the 0.1 m grid
ORIGINS = [np.array([x, -1.0, 1.5]) + SHIFT for x in (-4.0, 0.0, 4.0)]
RES = 0.1


def true_sdf(points: np.ndarray) -> np.ndarray:
    """Exact distance to the shifted analytic scene (m), positive in free space."""
    return scenes.sdf(np.asarray(points, dtype=np.float64) - SHIFT)


class ExactField(NeuralSDF):
    """A NeuralSDF whose values come from a function instead of the decoder (octree kept)."""

    def __init__(self, cfg, fn=true_sdf):
        super().__init__(cfg.octree, cfg.decoder)
        self.fn = fn
        self.offset = 0.0  # added to every value (m): a "changed" field for update tests

    def forward(self, points):
        values = self.fn(points.detach().cpu().numpy()) + self.offset
        return torch.as_tensor(values, dtype=torch.float32), self.octree.inside(points)


def mesher_config(**overrides):
    values = {"mesher.resolution": RES, "mesher.block_cells": 16}
    values.update(overrides)
    return config_from_flat(values)


def fill(field, points, seen=None):
    """Allocate leaves over ``points``, mark them as hits and count them as training samples, as
    ingestion and the trainer do, and mark the leaves of ``seen`` (default: ``points``) seen free."""
    field.octree.allocate(points)
    field.octree.mark_hits(points)
    field.octree.add_support(points)
    field.octree.add_seen(points if seen is None else seen)


def leaf_centres(field, codes: np.ndarray) -> torch.Tensor:
    """(K,3) centres (m) of the leaves of Morton ``codes``."""
    ijk = morton.decode(torch.from_numpy(codes)).float()
    return (ijk + 0.5) * field.octree.leaf_size


def seen_by(field, cfg, hits: np.ndarray, origin: np.ndarray, depth: float) -> torch.Tensor:
    """Centres of the leaves the last ``depth`` metres of the rays to ``hits`` cross, as ingestion
    marks them seen free."""
    _, seen = scan_leaves(hits, origin, field.octree.leaf_size, cfg.sampling.surface_sigma, depth, 0.0)
    return leaf_centres(field, seen)


def allocate_from_scans(field, cfg, origins=ORIGINS, x_limit=None, max_range=8.0):
    """Grow the octree over the surface samples of exact scans (as training fits them) and mark
    the leaves their rays see free, as ingestion does."""
    rng = np.random.default_rng(0)
    for origin in origins:
        _, exact = scenes.scan(origin - SHIFT, max_range=max_range, x_limit=x_limit,
                               beams=16, columns=180)
        hits = (exact + SHIFT).astype(np.float32)
        samples = sample_scan(hits, origin, cfg.sampling, rng)
        fill(field, samples.points[samples.kind == SURFACE],
             seen_by(field, cfg, hits, origin, cfg.mesher.free_side_depth))
    return field


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Small tensor operations run faster on one thread, above all on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def scene_field():
    cfg = mesher_config()
    return allocate_from_scans(ExactField(cfg), cfg)


@pytest.fixture(scope="module")
def scene_mesh(scene_field):
    return Mesher(mesher_config().mesher).full_mesh(scene_field)


def canonical_faces(mesh) -> np.ndarray:
    """Faces as rows of 9 vertex coordinates, each rotated to start at its smallest vertex (winding
    kept) and rounded, then sorted: equal for meshes with the same triangles in any order."""
    tri = np.round(mesh.vertices[mesh.faces] / RES * 1e4).astype(np.int64)  # (F,3,3)
    keys = tri @ np.array([1, 1 << 20, 1 << 40], dtype=np.int64)  # one sortable key per vertex
    start = np.argmin(keys, axis=1)
    order = (start[:, None] + np.arange(3)[None, :]) % 3
    tri = np.take_along_axis(tri, order[:, :, None], axis=1).reshape(-1, 9)
    return tri[np.lexsort(tri.T[::-1])]


def same_mesh(a, b) -> bool:
    return len(a.faces) == len(b.faces) and np.array_equal(canonical_faces(a), canonical_faces(b))


def within_allocated_leaves(field, vertices: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    """(V,) bool: the vertex lies in the closed box of some allocated leaf."""
    w = field.octree.leaf_size
    g = vertices / w
    found = np.zeros(len(vertices), dtype=bool)
    for corner in range(8):
        side = np.array([(corner >> a) & 1 for a in range(3)]) * 2 - 1
        leaf = np.floor(g + side * eps)
        centers = torch.from_numpy(((leaf + 0.5) * w).astype(np.float32))
        found |= field.octree.inside(centers).numpy()
    return found


def components(mesh) -> np.ndarray:
    """Connected components of faces sharing a vertex -> (F,) labels."""
    f = mesh.faces
    rows = np.repeat(np.arange(len(f)), 3)
    incidence = scipy.sparse.coo_matrix((np.ones(rows.size), (rows, f.ravel())),
                                        shape=(len(f), len(mesh.vertices))).tocsr()
    _, labels = scipy.sparse.csgraph.connected_components(incidence @ incidence.T, directed=False)
    return labels


# ---------------------------------------------------------------------------- (a) chunking
def test_mesh_does_not_depend_on_the_query_chunk(scene_field):
    tiny = Mesher(mesher_config(**{"mesher.chunk_points": 1000}).mesher)
    huge = Mesher(mesher_config(**{"mesher.chunk_points": 10**9}).mesher)
    blocks = tiny.blocks(scene_field)
    grid_points = len(blocks) * (tiny.cells + 1) ** 3
    assert grid_points > 100 * 1000  # many query chunks (and one block per group) for ``tiny``
    a, b = tiny.full_mesh(scene_field), huge.full_mesh(scene_field)
    assert len(a.faces) > 1000
    assert np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.faces, b.faces)


def test_the_field_is_evaluated_only_where_a_kept_cell_needs_it(scene_field, scene_mesh, monkeypatch):
    evaluated = []
    query = scene_field.query
    monkeypatch.setattr(scene_field, "query", lambda points, chunk: evaluated.append(points) or query(points, chunk))
    mesher = Mesher(mesher_config().mesher)
    mesh = mesher.full_mesh(scene_field)
    assert same_mesh(mesh, scene_mesh)
    asked = torch.cat(evaluated)
    # grid points, some moved FACE_STEP of a cell into the allocated leaf they border
    assert np.abs(asked.numpy() / RES - np.round(asked.numpy() / RES)).max() < 2 * FACE_STEP
    points = asked[scene_field.octree.inside(asked)]  # where the decoder ran
    monkeypatch.undo()
    readable = sum(int(np.isfinite(query_closed(scene_field, torch.from_numpy(mesher._grid(b)), RES, 10**6)).sum())
                   for b in mesher.blocks(scene_field))
    assert len(points) < 0.9 * readable  # allocated leaves away from the fitted, seen surface skipped
    # every vertex lies on an edge between two evaluated grid points
    grid = {tuple(p) for p in np.round(points.numpy() / RES).astype(np.int64)}
    on_grid = np.round(mesh.vertices / RES)
    edge_axis = np.argmax(np.abs(mesh.vertices / RES - on_grid), axis=1)
    low = np.floor(mesh.vertices / RES).astype(np.int64)
    low[np.arange(len(low)), (edge_axis + 1) % 3] = on_grid[np.arange(len(low)), (edge_axis + 1) % 3]
    low[np.arange(len(low)), (edge_axis + 2) % 3] = on_grid[np.arange(len(low)), (edge_axis + 2) % 3]
    assert all(tuple(v) in grid for v in low[::50])
    assert mesher.estimate_seconds(scene_field) > 0
    assert mesher.estimate_seconds(ExactField(mesher_config())) == 0.0  # nothing allocated


# ---------------------------------------------------------------------------- (b) masking
def test_no_surface_where_the_scans_never_looked():
    cfg = mesher_config()
    mesher = Mesher(cfg.mesher)
    seen = allocate_from_scans(ExactField(cfg), cfg, x_limit=(-50.0, 0.0))
    mesh = mesher.full_mesh(seen)
    assert len(mesh.faces) > 1000
    w = seen.octree.leaf_size
    leaf_hi = float((seen.octree.leaf_coords()[:, 0].max() + 1) * w)
    # hits stop at x = SHIFT[0]; surface samples reach 3 sigma (0.3 m) past them along the rays
    assert leaf_hi <= SHIFT[0] + 0.3 + w + 1e-6
    assert mesh.vertices[:, 0].max() <= leaf_hi + 1e-6
    assert mesh.vertices[:, 0].max() <= 2 * w + 1e-6
    assert within_allocated_leaves(seen, mesh.vertices).all()
    # the same field with the whole scene seen does have the box (x in [3, 5]) and more
    full = mesher.full_mesh(allocate_from_scans(ExactField(cfg), cfg))
    assert (full.vertices[:, 0] > 3.0).sum() > 100


def test_every_vertex_lies_in_an_allocated_leaf(scene_field, scene_mesh):
    assert len(scene_mesh.vertices) > 1000
    assert within_allocated_leaves(scene_field, scene_mesh.vertices).all()


def test_unobserved_holes_stay_open():
    """A square hole in the allocated ground sheet is not bridged, though the SDF is valid there."""
    cfg = mesher_config()
    field = ExactField(cfg, fn=lambda p: p[:, 2] - 0.011)
    w = field.octree.leaf_size
    u = (np.arange(-15, 15) + 0.5) * w  # leaf centres, x and y in [-3, 3]
    x, y = np.meshgrid(u, u, indexing="ij")
    hole = (np.abs(x) < 1.0) & (np.abs(y) < 1.0)  # the leaves of [-1, 1]^2 stay unallocated
    pts = np.stack([x[~hole], y[~hole]], -1)
    for z in (-0.5 * w, 0.5 * w):
        fill(field, torch.from_numpy(np.c_[pts, np.full(len(pts), z)].astype(np.float32)))
    mesh = Mesher(cfg.mesher).full_mesh(field)
    assert len(mesh.faces) > 1000
    v = mesh.vertices
    assert not ((np.abs(v[:, 0]) < 0.99) & (np.abs(v[:, 1]) < 0.99)).any()


def test_a_leaf_is_meshed_up_to_its_faces_where_no_leaf_lies_beyond():
    """A row of three leaves with a plane through their upper half, nothing allocated around: every
    cell inside them is meshed (the corners on their outer faces read from the row's side), and
    no vertex leaves the row's closed box."""
    cfg = mesher_config(**{"mesher.min_component_faces": 0})
    field = ExactField(cfg, fn=lambda p: p[:, 2] - 0.13)
    w = field.octree.leaf_size
    row = np.c_[(np.arange(3) + 0.5) * w, np.full(3, 0.5 * w), np.full(3, 0.5 * w)].astype(np.float32)
    above = row + np.float32([0.0, 0.0, w])  # the free side the rays crossed
    fill(field, torch.from_numpy(row), seen=torch.from_numpy(np.concatenate([row, above])))
    mesh = Mesher(cfg.mesher).full_mesh(field)
    assert mesh.area == pytest.approx(3 * w * w, rel=1e-3)
    # within the step the outer corners were read FACE_STEP of a cell inside (|grad u| = 1)
    assert np.abs(mesh.vertices[:, 2] - 0.13).max() < 1.1 * FACE_STEP * RES
    assert (mesh.vertices.min(axis=0) >= -1e-5).all()
    assert (mesh.vertices.max(axis=0) <= np.array([3 * w, w, w]) + 1e-5).all()


def test_allocated_leaves_without_training_samples_are_meshed_only_next_to_their_hits():
    """Leaves exist wherever a scan measured surface, but the field is fitted only in leaves that
    samples fell in. A sheet fitted at x < 0 and hit, beyond, only along the line y = 0.0125 m:
    the unfitted half is meshed in a strip within ``unfitted_reach`` of that line's hit cells (the
    field carried over meets measured points there), not at all with ``unfitted_reach`` 0, and
    whole when every allocated leaf counts as fitted (``min_leaf_samples`` 0)."""
    cfg = mesher_config()
    field = ExactField(cfg, fn=lambda p: p[:, 2] - 0.011)
    w = field.octree.leaf_size
    u = (np.arange(-15, 15) + 0.5) * w  # leaf centres, x and y in [-3, 3]
    x, y = np.meshgrid(u, u, indexing="ij")
    pts = np.stack([x.ravel(), y.ravel()], -1)
    fitted = pts[:, 0] < 0.0
    for z in (-0.5 * w, 0.5 * w):
        layer = torch.from_numpy(np.c_[pts, np.full(len(pts), z)].astype(np.float32))
        field.octree.allocate(layer)  # the whole sheet
        field.octree.mark_hits(layer[torch.from_numpy(fitted)])
        field.octree.add_support(layer[torch.from_numpy(fitted)])  # samples only at x < 0
        field.octree.add_seen(layer)
    q = w / 4
    line = np.c_[(np.arange(0, 60) + 0.5) * q, np.full(60, 0.5 * q), np.full(60, 0.011)]
    field.octree.mark_hits(torch.from_numpy(line.astype(np.float32)))
    with_mesher = lambda **kw: Mesher(type(cfg.mesher)(**{**cfg.mesher.__dict__, **kw})).full_mesh(field).vertices
    v = with_mesher()
    assert len(v) > 1000 and v[:, 0].min() < -2.5
    beyond = v[v[:, 0] > RES]
    assert beyond[:, 0].max() > 2.5
    centres = (np.floor(line / q) + 0.5) * q
    d, _ = scipy.spatial.cKDTree(centres).query(beyond)
    assert d.max() <= cfg.mesher.unfitted_reach + 1e-6 and np.ptp(beyond[:, 1]) >= RES
    assert with_mesher(unfitted_reach=0.0)[:, 0].max() <= 1e-6  # the last fitted leaves end at x = 0
    everything = with_mesher(min_leaf_samples=0, hit_distance=0.0)
    assert everything[:, 0].max() > 2.5 and np.abs(everything[everything[:, 0] > RES][:, 1]).max() > 2.5


def hit_sheet(cfg, hits: np.ndarray):
    """The fitted, seen sheet z = 0.011 m over |x|, |y| < 3 m, hit only at ``hits`` (N,3) m."""
    field = ExactField(cfg, fn=lambda p: p[:, 2] - 0.011)
    w = field.octree.leaf_size
    u = (np.arange(-15, 15) + 0.5) * w
    x, y = np.meshgrid(u, u, indexing="ij")
    pts = np.stack([x.ravel(), y.ravel()], -1)
    for z in (-0.5 * w, 0.5 * w):
        fill(field, torch.from_numpy(np.c_[pts, np.full(len(pts), z)].astype(np.float32)))
    field.octree._hits.zero_()
    field.octree.mark_hits(torch.from_numpy(hits.astype(np.float32)))
    return field


def test_surface_far_from_every_hit_is_not_meshed():
    """A fitted sheet whose hits lie at x < 0 only, one per leaf (leaves beyond come from the band,
    as far out around a ring of hits; hits 0.2 m apart are sparse, so the reach is the whole
    ``hit_distance``): its surface stops ``hit_distance`` past the last hit cell's centre."""
    cfg = mesher_config()
    w = cfg.octree.leaf_size
    u = (np.arange(-15, 15) + 0.5) * w
    x, y = np.meshgrid(u, u, indexing="ij")
    pts = np.stack([x.ravel(), y.ravel()], -1)
    hits = np.c_[pts[pts[:, 0] < 0] + 0.013, np.full((pts[:, 0] < 0).sum(), 0.011)]  # off cell faces
    field = hit_sheet(cfg, hits)
    last = (np.floor(hits[:, 0].max() / (w / 4)) + 0.5) * (w / 4)  # the last hit cell's centre along x
    for d in (0.15, 0.3):
        mesh = Mesher(type(cfg.mesher)(**{**cfg.mesher.__dict__, "hit_distance": d})).full_mesh(field)
        v = mesh.vertices
        assert len(mesh.faces) > 1000 and v[:, 0].min() < -2.5
        assert last + d - RES < v[:, 0].max() <= last + d
    everything = Mesher(type(cfg.mesher)(**{**cfg.mesher.__dict__, "hit_distance": 0.0})).full_mesh(field)
    assert everything.vertices[:, 0].max() > 2.5


def test_surface_reaches_farther_past_sparse_hits_than_past_dense_ones():
    """A sheet hit in every quarter-leaf cell at x < 0 stops about hit_distance_dense past its last
    hits (the radius that holds 16 other hit cells there); one hit along lines 0.5 m apart (the
    rings of far ground) is meshed between the lines, where a fixed 0.2 m leaves a strip
    unmeshed midway, and stops hit_distance past the last line."""
    cfg = mesher_config()
    q = cfg.octree.leaf_size / 4  # the hit cells' edge
    ys = (np.arange(-60, 60) + 0.5) * q
    def on_sheet(xs):
        x, y = np.meshgrid(xs, ys, indexing="ij")
        return np.c_[x.ravel(), y.ravel(), np.full(x.size, 0.011)]
    middle = lambda v: v[np.abs(v[:, 1]) < 2.0]  # away from the sheet's ends along y
    dense = on_sheet((np.arange(-60, 0) + 0.5) * q)
    centre = (np.floor(dense / q) + 0.5) * q  # the hit cells' centres
    edge = centre[np.argmin(np.abs(centre[:, 0] - centre[:, 0].max()) + np.abs(centre[:, 1] - 0.5 * q))]
    reach = np.sort(np.linalg.norm(centre - edge, axis=1))[cfg.mesher.hit_neighbours]
    assert cfg.mesher.hit_distance_dense <= reach < 0.6 * cfg.mesher.hit_distance
    v = middle(Mesher(cfg.mesher).full_mesh(hit_sheet(cfg, dense)).vertices)
    along = np.hypot(reach, 0.011 - edge[2])  # in the sheet's plane, past the last cells' centres
    assert edge[0] + along - RES < v[:, 0].max() <= edge[0] + along + 1e-6
    lines = -(0.5 * q + 0.5 * np.arange(6))  # x of the lines, at cell centres
    sparse = on_sheet(lines)
    v = middle(Mesher(cfg.mesher).full_mesh(hit_sheet(cfg, sparse)).vertices)
    cfg_fixed = type(cfg.mesher)(**{**cfg.mesher.__dict__, "hit_distance": 0.2, "hit_neighbours": 0})
    fixed = middle(Mesher(cfg_fixed).full_mesh(hit_sheet(cfg, sparse)).vertices)
    between = lines[:-1] - 0.25  # midway between neighbouring lines
    gap = lambda vs: np.abs(vs[:, 0][:, None] - between[None, :]).min(axis=0)  # per midline
    assert (gap(v) < 0.5 * RES).all() and (gap(fixed) > 0.03).all()
    far = np.hypot(cfg.mesher.hit_distance, 0.011 - 0.5 * q)
    assert lines.max() + far - RES < v[:, 0].max() <= lines.max() + far + 1e-6


def test_ground_at_grazing_incidence_under_a_leaf_face_is_meshed_with_the_band_margin():
    """Ground 3.5 cm under the leaf face z = 0.2 m, seen 12-20 m out from 1.7 m up: the ray band
    rises under 3 cm, so the leaves above come only from the hits moved one grid step, and without
    them the free-side rule (on here) finds no marching-cubes cell across the face (top corners at
    z = 0.2) with a free corner seen. Without that rule (the default) the ground is meshed all the same:
    corners on the face of the mapped region take the field's value from below."""
    z0 = 0.165
    cfg = mesher_config(**{"mesher.free_side_depth": 1.0})
    r, a = np.meshgrid(np.arange(12.0, 20.0, 0.1), np.deg2rad(np.arange(-20.0, 20.0, 0.25)), indexing="ij")
    hits = np.stack([r * np.cos(a), r * np.sin(a), np.full_like(r, z0)], -1).reshape(-1, 3)
    origin = np.array([0.0, 0.0, z0 + 1.7])

    def mesh_with(margin, c=cfg):
        field = ExactField(c, fn=lambda p: p[:, 2] - z0)
        band, _ = scan_leaves(hits, origin, field.octree.leaf_size, c.sampling.surface_sigma, 0.0, margin)
        fill(field, leaf_centres(field, band))
        return Mesher(c.mesher).full_mesh(field)

    assert len(mesh_with(0.0).faces) == 0
    inner = hits[(r.ravel() > 13.0) & (r.ravel() < 19.0) & (np.abs(a.ravel()) < np.deg2rad(18.0))]
    for mesh in (mesh_with(RES), mesh_with(0.0, mesher_config())):
        assert np.abs(mesh.vertices[:, 2] - z0).max() < 1e-3
        d, _ = scipy.spatial.cKDTree(mesh.sample(200_000, return_index=False)[:, :2]).query(inner[:, :2])
        assert np.mean(d < 0.1) > 0.99


GHOST_Z0 = 0.111  # the ground's height (m) in the ghost-layer tests


@pytest.fixture(scope="module")
def ghost_scene():
    """Ground hit densely by rays from 1.7 m above it, and the points of a band from 0.1 m above it
    to 0.5 m below, where training samples fall: ((N,3) hits, (3,) origin, (M,3) band points)."""
    r, a = np.meshgrid(np.arange(3.0, 10.0, 0.1), np.deg2rad(np.arange(-20.0, 20.0, 0.5)), indexing="ij")
    hits = np.stack([r * np.cos(a), r * np.sin(a), np.full_like(r, GHOST_Z0)], -1).reshape(-1, 3).astype(np.float32)
    origin = np.array([0.0, 0.0, GHOST_Z0 + 1.7])
    behind = torch.cat([torch.from_numpy(hits) + torch.tensor([0.0, 0.0, dz]) for dz in np.arange(RES, -0.5, -0.05)])
    return hits, origin, behind


def ghost_field(c):
    """A field zero at the ground and again 0.3 m under it, positive between (a ghost layer, as the
    trained field gives under the street's sidewalks, deeper than the surface samples' band)."""
    return ExactField(c, fn=lambda p: np.abs(p[:, 2] - GHOST_Z0 + 0.15) - 0.15)


def test_the_hit_rule_removes_a_ghost_layer_behind_densely_hit_ground(ghost_scene):
    """With the default settings (free-side rule off) the ghost layer's vertices lie 0.3 m from
    the nearest hit, beyond the dense hits' reach, and only the ground is meshed."""
    hits, _, behind = ghost_scene
    c = mesher_config()
    assert c.mesher.free_side_depth == 0.0 and c.mesher.hit_distance_dense < 0.3 - RES
    field = ghost_field(c)
    field.octree.allocate(behind)
    field.octree.add_support(behind)
    field.octree.mark_hits(torch.from_numpy(hits))
    mesh = Mesher(c.mesher).full_mesh(field)
    assert np.abs(mesh.vertices[:, 2] - GHOST_Z0).max() < 1e-3
    assert len(mesh.vertices) > 1000


def test_a_field_turning_positive_again_behind_the_ground_is_not_meshed_there(ghost_scene):
    """The free-side rule (off by default) removes the ghost layer by itself, hit rule aside
    (here every band point counts as a hit): its cells have their free side in leaves no ray
    crossed, and only the ground is meshed."""
    z0 = GHOST_Z0
    hits, origin, behind = ghost_scene
    r = np.hypot(hits[:, 0], hits[:, 1])
    a = np.arctan2(hits[:, 1], hits[:, 0])

    def mesh_with(depth):
        c = mesher_config(**{"mesher.free_side_depth": depth})
        field = ghost_field(c)
        fill(field, behind, seen_by(field, c, hits, origin, 1.0))
        return Mesher(c.mesher).full_mesh(field)

    ghost = mesh_with(0.0).vertices[:, 2]
    assert (np.abs(ghost - z0) < 1e-3).sum() > 1000 and (np.abs(ghost - z0 + 0.3) < 1e-3).sum() > 1000
    mesh = mesh_with(1.0)
    assert np.abs(mesh.vertices[:, 2] - z0).max() < 1e-3  # the ghost layer is gone
    inner = hits[(r > 3.5) & (r < 9.5) & (np.abs(a) < np.deg2rad(19.0))]
    d, _ = scipy.spatial.cKDTree(mesh.sample(200_000, return_index=False)[:, :2]).query(inner[:, :2])
    assert np.mean(d < 0.1) > 0.99  # and the ground is whole


# ---------------------------------------------------------------------------- (c) accuracy
def test_vertices_lie_on_the_true_surface(scene_mesh):
    v = scene_mesh.vertices
    assert len(v) > 1000
    err = np.abs(true_sdf(v))
    # away from the box (whose creases with the ground linear interpolation rounds off) ...
    q = np.abs(v - (scenes.BOX_CENTER + SHIFT)) - scenes.BOX_HALF
    off_box = np.linalg.norm(np.maximum(q, 0.0), axis=1) > 2 * RES
    assert off_box.mean() > 0.5
    assert err[off_box].max() < RES / 10
    # ... and everywhere, creases included
    assert err.max() < RES / 4
    # the sphere and the ground are both there, not just one of them
    on_sphere = np.abs(np.linalg.norm(v - (scenes.SPHERE_CENTER + SHIFT), axis=1) - scenes.SPHERE_RADIUS)
    assert (on_sphere < RES / 10).sum() > 100
    assert (np.abs(v[:, 2] - SHIFT[2]) < RES / 10).sum() > 1000


def test_normals_point_into_free_space(scene_mesh):
    c, n = scene_mesh.triangles_center, scene_mesh.face_normals
    to_sphere = c - (scenes.SPHERE_CENTER + SHIFT)
    r = np.linalg.norm(to_sphere, axis=1)
    sphere = np.abs(r - scenes.SPHERE_RADIUS) < 0.02
    assert sphere.sum() > 100
    assert ((n[sphere] * to_sphere[sphere]).sum(axis=1) / r[sphere] > 0.9).all()
    ground = (np.abs(c[:, 2] - SHIFT[2]) < 0.02) & (true_sdf(c + [0, 0, 0.3]) > 0.25)
    assert ground.sum() > 1000
    assert (n[ground, 2] > 0.99).all()
    # everywhere (box included): the SDF grows along the normal
    step = RES / 4
    grows = true_sdf(c + step * n) > true_sdf(c - step * n)
    assert grows.mean() > 0.995


# ---------------------------------------------------------------------------- (d) local update
def test_update_remeshes_only_near_the_center(scene_field):
    cfg = mesher_config(**{"mesher.local_radius": 2.0})
    mesher = Mesher(cfg.mesher)
    first = mesher.full_mesh(scene_field)
    before = dict(mesher.cache)
    center = ORIGINS[0]
    lo, hi = center - 2.0, center + 2.0
    size = mesher.block_size
    near = {k for k in before  # blocks overlapping the box [lo, hi]
            if np.all((np.array(k) * size <= hi) & ((np.array(k) + 1) * size >= lo))}
    far = set(before) - near
    assert near and len(far) > len(near)

    meshed, gone = mesher.update(scene_field, center)
    assert set(meshed) | gone == near and not set(meshed) & gone
    assert all(mesher.cache[k] is before[k] for k in far)
    assert all(mesher.cache[k] is not before[k] for k in near if k in mesher.cache)
    again = mesher.assemble()[0]
    assert same_mesh(again, first)
    assert same_mesh(mesher.full_mesh(scene_field), again)

    # the box meshed from a field holding only the leaves near it: the same blocks
    local = ExactField(cfg)
    reach = 2.0 + size + cfg.octree.leaf_size
    local.octree = scene_field.octree.part(center - reach, center + reach)
    assert 0 < local.octree.num_leaves() < 0.5 * scene_field.octree.num_leaves()
    from_part, gone_part = Mesher(cfg.mesher).update(local, center)
    assert set(from_part) == set(meshed) and not gone_part
    for key, (vertices, faces) in meshed.items():
        assert np.array_equal(from_part[key][0], vertices) and np.array_equal(from_part[key][1], faces)

    # a changed field: only the blocks near the center follow it, until the next full mesh
    scene_field.offset = -0.03  # the surface moves 3 cm into free space
    try:
        mesher.cache = dict(before)
        mesher.update(scene_field, center)
        moved = mesher.assemble()[0]
        assert all(mesher.cache[k] is before[k] for k in far)
        remeshed = [k for k in near if k in mesher.cache]
        assert remeshed
        for k in remeshed:
            assert np.abs(true_sdf(mesher.cache[k][0]) - 0.03).max() < RES / 10
        assert not same_mesh(moved, first)
        assert not same_mesh(mesher.full_mesh(scene_field), moved)
    finally:
        scene_field.offset = 0.0


def test_update_adds_newly_allocated_blocks():
    cfg = mesher_config(**{"mesher.local_radius": 3.0})
    field = ExactField(cfg)
    allocate_from_scans(field, cfg, origins=ORIGINS[:1], max_range=5.0)
    mesher = Mesher(cfg.mesher)
    mesher.full_mesh(field)
    known = set(mesher.cache)
    allocate_from_scans(field, cfg, origins=ORIGINS[2:], max_range=5.0)
    meshed, _ = mesher.update(field, ORIGINS[2])
    assert set(meshed) - known and set(meshed) <= set(mesher.cache)  # blocks around the new origin
    mesh = mesher.assemble()[0]
    assert known <= set(mesher.cache)  # and the old ones kept
    assert (mesh.vertices[:, 0] > 3.0).sum() > 100 and (mesh.vertices[:, 0] < -3.0).sum() > 100


# ---------------------------------------------------------------------------- (e) small parts
def test_small_components_are_dropped():
    center = np.array([0.513, 0.517, 0.9])
    radius = 0.1

    def plane_and_pebble(p):
        return np.minimum(p[:, 2] - 0.011, np.linalg.norm(p - center, axis=1) - radius)

    cfg = mesher_config(**{"mesher.min_component_faces": 0})
    field = ExactField(cfg, fn=plane_and_pebble)
    u = np.arange(-2.0, 2.0, 0.05)
    x, y, z = np.meshgrid(u, u, np.arange(-0.2, 1.3, 0.05), indexing="ij")
    fill(field, torch.from_numpy(np.stack([x, y, z], -1).reshape(-1, 3).astype(np.float32)))

    def mesh_with(threshold):
        return Mesher(mesher_config(**{"mesher.min_component_faces": threshold}).mesher).full_mesh(field)

    everything = mesh_with(0)
    labels = components(everything)
    sizes = np.bincount(labels)
    assert len(sizes) == 2
    pebble_label = labels[np.argmax(everything.triangles_center[:, 2])]
    pebble = int(sizes[pebble_label])
    ground = int(sizes.sum() - pebble)
    assert 0 < pebble < 50 < ground

    def has_pebble(mesh):
        return bool((mesh.vertices[:, 2] > 0.5).any())

    kept = mesh_with(pebble)  # a component of exactly min_component_faces faces stays
    assert has_pebble(kept) and len(kept.faces) == pebble + ground
    dropped = mesh_with(pebble + 1)
    assert not has_pebble(dropped) and len(dropped.faces) == ground
    default = Mesher(config_from_flat({"mesher.resolution": RES}).mesher)  # 50 faces
    assert not has_pebble(default.full_mesh(field))
    assert len(mesh_with(ground + 1).faces) == 0


# ---------------------------------------------------------------------------- (f) empty
def test_empty_field_gives_an_empty_mesh():
    cfg = mesher_config()
    mesher = Mesher(cfg.mesher)
    field = NeuralSDF(cfg.octree, cfg.decoder)
    assert mesher.blocks(field).shape == (0, 3)
    assert mesher.update(field, [0.0, 0.0, 0.0]) == ({}, set())
    for mesh in (mesher.full_mesh(field), mesher.assemble()[0]):
        assert mesh.vertices.shape == (0, 3) and mesh.faces.shape == (0, 3)
    assert mesher.cache == {}


def test_field_without_a_zero_crossing_gives_an_empty_mesh():
    cfg = mesher_config()
    for value in (0.5, -0.5):
        field = ExactField(cfg, fn=lambda p, value=value: np.full(len(p), value))
        fill(field, torch.rand(2000, 3) * 4.0)
        mesh = Mesher(cfg.mesher).full_mesh(field)
        assert len(mesh.vertices) == 0 and len(mesh.faces) == 0


# ---------------------------------------------------------------------------- (g) trained field
def test_trained_field_meshes_near_the_true_surface():
    mapper = Mapper(small_config(**{"loss.hessian_mode": "off", "trainer.batch_size": 1024,
                                    "trainer.torch_threads": 1}), use_odometry=False)
    rng = np.random.default_rng(0)
    for origin in TRAJECTORY[1:3]:
        noisy, _ = scenes.scan(origin, noise=0.02, rng=rng, max_range=8.0, beams=16, columns=180)
        mapper.integrate(noisy, origin)
    mapper.train(40)
    tr = mapper.trainer
    mesh = Mesher(tr.cfg.mesher).full_mesh(tr.snapshot())
    assert len(mesh.faces) > 1000
    err = np.abs(scenes.sdf(mesh.vertices))
    print(f"trained mesh: {len(mesh.faces)} faces, mean |sdf| {err.mean() * 100:.2f} cm, "
          f"median {np.median(err) * 100:.2f} cm")
    assert err.mean() < 0.05
    assert within_allocated_leaves(tr.field, mesh.vertices).all()

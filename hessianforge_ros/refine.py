"""Test-time mesh refinement: curvature-gated Laplacian smoothing (HessianForge, Sec. refinement).

Every iteration recomputes the cotangent Laplacian L from the current vertex positions and moves
each vertex part of the way to the centroid of its 1-ring, less where the surface is rough:

    (Lv)_i = sum_j w_ij (v_j - v_i)                      w_ij = (cot a_ij + cot b_ij) / 2
    g_i    = exp(-k * ||(Lv)_i||)                        k = ``RefineConfig.gate_scale`` (1/m)
    vbar_i = mean of the distinct 1-ring neighbours of i (i itself excluded)
    v_i   <- v_i + eta * g_i * (vbar_i - v_i)            eta = ``RefineConfig.step``

a_ij, b_ij are the angles facing edge ij in its two triangles (a boundary edge has only one).
(Lv)_i is the mean-curvature normal scaled by the vertex area, in metres; the gate is 1 on flat
regions and falls off where the curvature is high. It scales with the mesh resolution: at 8 cm
edges on a 1 m sphere ||Lv|| is about 1 cm, so with k = 1/m the gate stays near 1 and the update
is plain uniform Laplacian smoothing, which shrinks convex shapes a little every iteration.
Connectivity never changes.

Constrained vertices. An edge is a *crease* if it is a *rim* edge, i.e. a boundary edge (one
face) or a non-manifold edge (three or more faces), or, with ``feature_preserving``, a *feature*
edge: its two face normals differ by more than ``feature_angle`` degrees (faces must be
consistently oriented). Creases are found again every iteration, like L, so feature edges that
only noise made sharp are released once the faces around them flatten. By the number c_i of
crease edges at vertex i, with p, q the two crease neighbours when c_i = 2:

* c_i <= 1: the free update above (a lone feature edge is mostly noise, and a crease that fades
  out into a smooth surface has nothing to hold its end).
* c_i = 2 and the crease turns at i by at most ``feature_angle`` (the angle between p -> v_i and
  v_i -> q): the vertex stays on its crease. On a feature line it moves by
  eta * g_i * (m - v_i) towards the midpoint m = (p + q) / 2, which straightens the line (and
  keeps a sharp edge sharp) without pulling it into either face. On a rim it moves only along
  the chord, by eta * g_i * ((m - v_i) . t) t with t = (q - p) / |q - p|, so an open mesh does
  not shrink inward from its boundary; its boundary vertices just even out along it.
* otherwise (corners where three or more creases meet, or where a crease turns sharply, e.g. the
  corner of a square sheet): the vertex stays fixed.

Degenerate triangles. cot = dot / |cross| of the two edge vectors at a corner. |cross| (twice the
area) is clamped below to ``_AREA_EPS`` times the squared longest edge of its triangle (and to the
smallest positive float, for a triangle collapsed to a point) so the division stays finite, and
cot is clamped to +-``_COT_MAX`` (angles under about 0.6 degrees, or within it of 180, count as
0.6 degrees from there). A zero-area triangle thus gives bounded weights, and the gate of a vertex
with a huge |Lv| is about 0, so such vertices hardly move.

Shapes: vertices ``(V, 3)`` float in metres, faces ``(F, 3)`` int vertex indices, edges ``(E, 2)``.
Everything is vectorised torch and runs on the device ``RefineConfig.device`` picks.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .config import RefineConfig
from .device import pick_device

_COT_MAX = 100.0
"""Bound on |cot| of a corner angle (cot(0.573 deg) = 100)."""
_AREA_EPS = 1e-12
"""Smallest |cross| of a corner's edge vectors, relative to the triangle's squared longest edge."""


@dataclass
class _Topology:
    """Edge structure of a triangle mesh (fixed while the vertices move).

    Attributes:
        edges: ``(E, 2)`` long, distinct undirected edges ``i < j``; self-loops (faces repeating a
            vertex index) are left out.
        half_edge: ``(3F,)`` long, for half-edge ``3f + k`` (the side facing corner k of face f)
            its row in ``edges``, or E for a self-loop.
        rim: ``(E,)`` bool, edges not shared by exactly two distinct faces.
        face_pair: ``(E, 2)`` long, the two faces of each non-rim edge (0 on rim edges).
        degree: ``(V,)`` long, distinct neighbours of each vertex.
    """
    edges: torch.Tensor
    half_edge: torch.Tensor
    rim: torch.Tensor
    face_pair: torch.Tensor
    degree: torch.Tensor


def _topology(faces: torch.Tensor, n_vertices: int) -> _Topology:
    """Edges, half-edge map, rim flags, face pairs and degrees of ``(F, 3)`` long faces."""
    a = faces[:, [1, 2, 0]].reshape(-1)
    b = faces[:, [2, 0, 1]].reshape(-1)
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    proper = lo != hi
    keys, inverse, counts = torch.unique(lo[proper] * n_vertices + hi[proper], return_inverse=True,
                                         return_counts=True)
    n_edges = len(keys)
    edges = torch.stack([keys // n_vertices, keys % n_vertices], dim=1)
    half_edge = torch.full_like(a, n_edges)
    half_edge[proper] = inverse
    face = torch.div(torch.nonzero(proper).squeeze(1), 3, rounding_mode="floor")
    first = torch.full_like(keys, len(faces)).scatter_reduce(0, inverse, face, reduce="amin")
    last = torch.full_like(keys, -1).scatter_reduce(0, inverse, face, reduce="amax")
    rim = (counts != 2) | (first == last)
    face_pair = torch.where(rim[:, None], 0, torch.stack([first, last], dim=1))
    degree = torch.bincount(edges.reshape(-1), minlength=n_vertices)
    return _Topology(edges, half_edge, rim, face_pair, degree)


def _face_geometry(vertices: torch.Tensor, faces: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Face normals and squared side lengths.

    Returns:
        ``(F, 3)`` normals (p1 - p0) x (p2 - p0), of length twice the face area (m^2), and
        ``(F, 3)`` squared lengths (m^2) of side k, the one facing corner k.
    """
    p0, p1, p2 = vertices[faces].unbind(dim=1)
    a, b, c = p2 - p1, p0 - p2, p1 - p0
    squared = torch.stack([(a * a).sum(1), (b * b).sum(1), (c * c).sum(1)], dim=1)
    return torch.linalg.cross(b, c), squared


def _edge_weights(normals: torch.Tensor, squared: torch.Tensor, topo: _Topology,
                  drop_slivers: bool = False) -> torch.Tensor:
    """``(E,)`` cotangent weights w_ij = (cot a_ij + cot b_ij) / 2 (dimensionless).

    Args:
        normals, squared: ``(F, 3)`` from :func:`_face_geometry`.
        drop_slivers: degenerate triangles (see the module notes) give no weight instead of
            clamped cotangents, and the rest are not clamped (a measure of the mesh as it is,
            rather than a smoother that must stay stable).
    """
    # law of cosines: the dot product of the two sides meeting at corner k is
    # (sum of the squared sides - 2 * squared side k) / 2
    dot = 0.5 * squared.sum(dim=1, keepdim=True) - squared                 # (F, 3)
    floor = torch.clamp(_AREA_EPS * squared.amax(dim=1), min=torch.finfo(normals.dtype).tiny)
    double_area = normals.norm(dim=1)
    if drop_slivers:
        usable = double_area > floor
        cot = torch.where(usable[:, None], dot / torch.where(usable, double_area, 1.0)[:, None], 0.0)
    else:
        cot = (dot / torch.maximum(double_area, floor)[:, None]).clamp(-_COT_MAX, _COT_MAX)
    weights = torch.zeros(len(topo.edges) + 1, dtype=normals.dtype, device=normals.device)
    return weights.index_add_(0, topo.half_edge, 0.5 * cot.reshape(-1))[:-1]


def _apply_laplacian(vertices: torch.Tensor, edges: torch.Tensor, weights: torch.Tensor
                     ) -> torch.Tensor:
    """``(V, K, 3)`` sum_j w_ij^k (v_j - v_i) (m) for ``(E, K)`` edge weights w^k."""
    i, j = edges[:, 0], edges[:, 1]
    flow = weights[:, :, None] * (vertices[j] - vertices[i])[:, None, :]
    out = torch.zeros(len(vertices), weights.shape[1], 3, dtype=vertices.dtype,
                      device=vertices.device)
    return out.index_add_(0, i, flow).index_add_(0, j, -flow)


def _as_tensors(vertices, faces, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    v = torch.as_tensor(vertices)
    if not v.is_floating_point():
        v = v.to(torch.float64)
    elif v.dtype in (torch.float16, torch.bfloat16):
        v = v.to(torch.float32)
    f = torch.as_tensor(faces).to(device=device, dtype=torch.long)
    return v.to(device), f


def cotangent_laplacian(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """The symmetric cotangent Laplacian of a triangle mesh.

    Args:
        vertices: ``(V, 3)`` float positions (m).
        faces: ``(F, 3)`` long vertex indices, on the same device.

    Returns:
        Coalesced sparse COO ``(V, V)`` tensor, dtype and device of ``vertices``: L_ij = w_ij for
        every edge ij (both ways), L_ii = -sum_j w_ij, so rows sum to zero and (L @ v)_i equals
        sum_j w_ij (v_j - v_i). Weights are dimensionless; see the module notes on degenerate
        triangles.
    """
    n = len(vertices)
    topo = _topology(faces, n)
    weights = _edge_weights(*_face_geometry(vertices, faces), topo)
    i, j = topo.edges[:, 0], topo.edges[:, 1]
    diagonal = -torch.zeros(n, dtype=weights.dtype, device=weights.device).index_add_(
        0, i, weights).index_add_(0, j, weights)
    every = torch.arange(n, device=vertices.device)
    indices = torch.stack([torch.cat([i, j, every]), torch.cat([j, i, every])])
    return torch.sparse_coo_tensor(indices, torch.cat([weights, weights, diagonal]), (n, n),
                                   check_invariants=False).coalesce()


def laplacian_vectors(vertices: np.ndarray, faces: np.ndarray, drop_slivers: bool = False
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(L v)_i = sum_j w_ij (v_j - v_i) of every vertex, with the cotangent Laplacian L.

    Args: vertices (V,3) m; faces (F,3) int; drop_slivers as for the weights (the metrics' rule).
    Returns: L v (V,3) m, float64; rim (V,) bool: the vertex is on an edge not shared by exactly
    two faces; area (V,) m^2: a third of the incident faces' areas.
    """
    v, f = _as_tensors(np.asarray(vertices, dtype=np.float64), faces, torch.device("cpu"))
    topo = _topology(f, len(v))
    normals, squared = _face_geometry(v, f)
    lv = _apply_laplacian(v, topo.edges, _edge_weights(normals, squared, topo, drop_slivers)[:, None])[:, 0]
    rim = torch.zeros(len(v), dtype=torch.bool)
    rim[topo.edges[topo.rim].reshape(-1)] = True
    area = torch.zeros(len(v), dtype=v.dtype).index_add_(
        0, f.reshape(-1), (normals.norm(dim=1) / 6.0).repeat_interleave(3))
    return lv.numpy(), rim.numpy(), area.numpy()


def mean_laplacian_norm(vertices, faces) -> float:
    """Mean over vertices of ||(Lv)_i|| (m), with L the cotangent Laplacian.

    Args:
        vertices: ``(V, 3)`` float positions (m), numpy or torch (computed where a tensor lives,
            numpy on the CPU).
        faces: ``(F, 3)`` int vertex indices.
    """
    device = vertices.device if isinstance(vertices, torch.Tensor) else torch.device("cpu")
    v, f = _as_tensors(vertices, faces, device)
    topo = _topology(f, len(v))
    lv = _apply_laplacian(v, topo.edges, _edge_weights(*_face_geometry(v, f), topo)[:, None])
    return lv[:, 0].norm(dim=1).mean().item()


def _feature_edges(normals: torch.Tensor, topo: _Topology, angle: float) -> torch.Tensor:
    """``(E,)`` bool: the normals of the edge's two faces differ by more than ``angle`` (deg).

    Rim edges and edges next to a zero-area face are never feature edges.

    Args:
        normals: ``(F, 3)`` face normals of any length.
    """
    length = normals.norm(dim=1)
    n1, n2 = normals[topo.face_pair[:, 0]], normals[topo.face_pair[:, 1]]
    scale = length[topo.face_pair[:, 0]] * length[topo.face_pair[:, 1]]
    return ~topo.rim & (scale > 0) & ((n1 * n2).sum(dim=1) < math.cos(math.radians(angle)) * scale)


@dataclass
class _Constraints:
    """How each vertex may move (see the module notes).

    Attributes:
        fixed: ``(V,)`` bool, vertices that never move.
        sliding: ``(S,)`` long, vertices that stay on their crease (c_i = 2, no sharp turn).
        ends: ``(S, 2)`` long, the two crease neighbours p, q of each sliding vertex.
        on_rim: ``(S,)`` bool, sliding vertices on a rim (they move parallel to the chord q - p;
            the others, on feature lines, towards its midpoint).
    """
    fixed: torch.Tensor
    sliding: torch.Tensor
    ends: torch.Tensor
    on_rim: torch.Tensor


def _constraints(vertices: torch.Tensor, normals: torch.Tensor, topo: _Topology,
                 cfg: RefineConfig) -> _Constraints:
    """Creases and the vertex rules they give, for ``(V, 3)`` positions and ``(F, 3)`` normals."""
    crease = topo.rim
    if cfg.feature_preserving:
        crease = crease | _feature_edges(normals, topo, cfg.feature_angle)
    ce = topo.edges[crease]
    source = torch.cat([ce[:, 0], ce[:, 1]])
    target = torch.cat([ce[:, 1], ce[:, 0]])
    order = torch.argsort(source, stable=True)
    target = target[order]
    count = torch.bincount(source, minlength=len(vertices))
    rim_count = torch.bincount(topo.edges[topo.rim].reshape(-1), minlength=len(vertices))
    start = torch.cumsum(count, 0) - count
    candidates = torch.nonzero(count == 2).squeeze(1)
    ends = torch.stack([target[start[candidates]], target[start[candidates] + 1]], dim=1)
    incoming = vertices[candidates] - vertices[ends[:, 0]]
    outgoing = vertices[ends[:, 1]] - vertices[candidates]
    scale = incoming.norm(dim=1) * outgoing.norm(dim=1)
    cos_turn = (incoming * outgoing).sum(dim=1) / scale.clamp(min=torch.finfo(vertices.dtype).tiny)
    straight = (scale > 0) & (cos_turn >= math.cos(math.radians(cfg.feature_angle)))
    fixed = count > 1
    sliding = candidates[straight]
    fixed[sliding] = False
    return _Constraints(fixed, sliding, ends[straight], rim_count[sliding] > 0)


def refine_mesh(vertices, faces, cfg: RefineConfig) -> tuple[np.ndarray, dict]:
    """Refine a mesh by curvature-gated Laplacian smoothing (see the module notes).

    Args:
        vertices: ``(V, 3)`` float positions (m), numpy array or torch tensor.
        faces: ``(F, 3)`` int vertex indices, numpy or torch; unchanged by the refinement.
        cfg: iterations, step eta, gate_scale k (1/m), tolerance (m), feature_preserving,
            feature_angle (deg) and device. With ``enabled`` false the vertices come back as given.

    Returns:
        ``(V, 3)`` numpy refined positions (m), of the input's float dtype (float64 for integer
        input, float32 for half precision), and an info dict:
        ``iterations`` run; ``mean_lv_before`` / ``mean_lv_after``, the mean ||(Lv)_i|| (m) of
        the input and of the result; ``mean_move``, the mean vertex move of the last iteration
        (m; the early stop compares it with ``tolerance``); ``mean_displacement``, the mean
        distance from input to output position (m); ``fixed_vertices`` and ``sliding_vertices``,
        the counts of constrained vertices in the last iteration; ``device``.
    """
    device = pick_device(cfg.device)
    v, f = _as_tensors(vertices, faces, device)
    origin = v.mean(dim=0)
    v = v - origin  # small coordinates keep float32 differences exact far from the map origin
    start = v.clone()
    topo = _topology(f, len(v))
    cot_and_uniform = torch.ones(len(topo.edges), 2, dtype=v.dtype, device=device)

    def laplacians(v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Lv and sum_j (v_j - v_i), each ``(V, 3)`` in metres, and the ``(F, 3)`` face normals."""
        normals, squared = _face_geometry(v, f)
        cot_and_uniform[:, 0] = _edge_weights(normals, squared, topo)
        both = _apply_laplacian(v, topo.edges, cot_and_uniform)
        return both[:, 0], both[:, 1], normals

    lv, umbrella, normals = laplacians(v)
    info = {"iterations": 0, "mean_lv_before": lv.norm(dim=1).mean().item(), "mean_move": 0.0,
            "fixed_vertices": 0, "sliding_vertices": 0, "device": str(device)}
    if cfg.enabled:
        degree = topo.degree.clamp(min=1).to(v.dtype)[:, None]
        for it in range(cfg.iterations):
            rule = _constraints(v, normals, topo, cfg)
            gate = torch.exp(-cfg.gate_scale * lv.norm(dim=1))
            delta = umbrella / degree                                # vbar_i - v_i
            p, q = v[rule.ends[:, 0]], v[rule.ends[:, 1]]
            chord = q - p
            t = chord / chord.norm(dim=1, keepdim=True).clamp(min=torch.finfo(v.dtype).tiny)
            to_mid = 0.5 * (p + q) - v[rule.sliding]
            along = (to_mid * t).sum(dim=1, keepdim=True) * t
            delta[rule.sliding] = torch.where(rule.on_rim[:, None], along, to_mid)
            delta = torch.where(rule.fixed[:, None], 0.0, delta * (cfg.step * gate)[:, None])
            v = v + delta
            lv, umbrella, normals = laplacians(v)
            info.update(iterations=it + 1, mean_move=delta.norm(dim=1).mean().item(),
                        fixed_vertices=int(rule.fixed.sum()), sliding_vertices=len(rule.sliding))
            if info["mean_move"] < cfg.tolerance:
                break
    info["mean_lv_after"] = lv.norm(dim=1).mean().item()
    info["mean_displacement"] = (v - start).norm(dim=1).mean().item()
    return (v + origin).cpu().numpy(), info

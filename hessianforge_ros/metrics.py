"""Reconstruction quality of a predicted mesh against a ground truth (GT) mesh or point cloud.

Protocol (the one SHINE-Mapping and PIN-SLAM report their mapping results with):

1. The predicted mesh is sampled uniformly by area; a GT mesh is sampled the same way, a GT point
   cloud is used as it is.
2. The prediction is cropped to the GT's axis-aligned bounding box, padded by ``crop_padding``:
   what lies outside cannot be checked against the GT.
3. Both point sets are voxel down-sampled (one mean point per 2 cm voxel), which makes the result
   independent of how densely either side was sampled or scanned.
4. Nearest-neighbour distances are taken both ways. Accuracy is the mean prediction-to-GT distance
   over the prediction points closer than ``truncation_acc`` to the GT; farther points are dropped
   from accuracy and from precision. Completeness is the mean GT-to-prediction distance with every
   distance clamped at ``truncation_com``, so a hole costs at most that much per GT point.
5. Chamfer-L1 is (accuracy + completeness) / 2; Chamfer-L2 is the root of the mean of the two mean
   squared distances, over the same truncated and clamped distances. Precision and recall are the
   percentages of the retained prediction points and of the GT points whose distance is below the
   F-score threshold (0.1 m; the published Newer College tables use 0.2 m); the F-score is their
   harmonic mean.

Two steps differ in detail from the published scripts, without changing the numbers they give on
large scenes: the crop keeps the sampled points inside the box (rather than whole triangles), and
the padding applies to all three axes (rather than only to z).

Comparing several methods on one region: :func:`common_region` keeps the coarse voxels that every
prediction occupies (sampled by :func:`coverage_samples`), and passing it as ``region`` crops the GT
and each prediction to it.

Smoothness: :func:`mean_abs_curvature` averages the absolute discrete mean curvature of the
predicted mesh over the vertices selected by :func:`flat_region_mask`, i.e. where the GT is planar.

Lengths are metres unless a name says otherwise (``_cm``); point arrays are float ``(N, 3)``.
"""
from __future__ import annotations

import dataclasses
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from .atomic import atomic_path
from .datasets.point_files import PointFileError, read_point_file

Reference = trimesh.Trimesh | np.ndarray
"""A ground truth: a triangle mesh, or an ``(N, 3)`` point cloud in metres."""


class EvalInputError(ValueError):
    """An input file is missing, unreadable, of the wrong kind, or empty; the message names it."""


@dataclass(frozen=True)
class EvalConfig:
    """Settings of the evaluation protocol (lengths in metres).

    Attributes:
        threshold: F-score distance threshold; 0.1 m as in the published MaiCity and KITTI tables,
            0.2 m for Newer College.
        samples: points sampled uniformly by area on the predicted mesh (on the part of it that
            touches the crop box). The mean spacing is about sqrt(area / samples); keep it below
            ``down_sample`` (samples >= area / down_sample**2) or completeness grows by roughly
            spacing**2 / (2 * distance).
        gt_samples: points sampled on the GT when it is a mesh (a point cloud is used as it is).
        down_sample: voxel edge of the down-sampling of both sides; 0 turns it off.
        truncation_acc: prediction points at least this far from the GT are dropped from accuracy
            and precision (outliers, e.g. surfaces the GT never saw).
        truncation_com: GT-to-prediction distances are clamped at this value in completeness.
        crop: crop the prediction to the GT's axis-aligned bounds.
        crop_padding: growth of the crop box on every side.
        seed: seed of the prediction's sampling; the GT mesh is sampled with ``seed + 1`` so that
            two identical meshes are not sampled at identical points.
    """

    threshold: float = 0.1
    samples: int = 1_000_000
    gt_samples: int = 1_000_000
    down_sample: float = 0.02
    truncation_acc: float = 0.5
    truncation_com: float = 0.5
    crop: bool = True
    crop_padding: float = 0.02
    seed: int = 0

    def __post_init__(self):
        for name in ("threshold", "truncation_acc", "truncation_com"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("samples", "gt_samples"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("down_sample", "crop_padding"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        """The settings as a JSON-ready dict."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Metrics:
    """Result of one evaluation. Non-finite values mean "undefined" (no point to average).

    Attributes:
        accuracy_cm: mean prediction-to-GT distance over the retained prediction points (cm).
        completeness_cm: mean clamped GT-to-prediction distance (cm).
        chamfer_l1_m: (accuracy + completeness) / 2 (m).
        chamfer_l2_m: sqrt((mean d_acc**2 + mean d_com**2) / 2) over the same distances (m).
        precision: retained prediction points closer than the threshold to the GT (%); 0 when
            every prediction point was dropped.
        recall: GT points closer than the threshold to the prediction (%).
        f_score: harmonic mean of precision and recall (%); 0 when both are 0.
        threshold_m: the F-score threshold (m).
        n_pred: prediction points after sampling, crop and down-sampling.
        n_gt: GT points after sampling and down-sampling.
        n_pred_dropped: prediction points at least ``truncation_acc`` from the GT.
        n_gt_clamped: GT points at least ``truncation_com`` from the prediction.
    """

    accuracy_cm: float
    completeness_cm: float
    chamfer_l1_m: float
    chamfer_l2_m: float
    precision: float
    recall: float
    f_score: float
    threshold_m: float
    n_pred: int
    n_gt: int
    n_pred_dropped: int
    n_gt_clamped: int

    def to_dict(self) -> dict:
        """The metrics as a JSON-ready dict; NaN and infinities become None."""
        out = {}
        for key, value in dataclasses.asdict(self).items():
            if isinstance(value, float) and not math.isfinite(value):
                value = None
            out[key] = value
        return out


# ---------------------------------------------------------------------------------------------
# Loading


def load_mesh(path: str | os.PathLike) -> trimesh.Trimesh:
    """Read a triangle mesh (any format trimesh reads; a multi-part scene is merged).

    Raises:
        EvalInputError: the file is missing, unreadable, not a triangle mesh, or has no faces.
    """
    geometry = _load(path)
    if isinstance(geometry, trimesh.Scene):
        if not geometry.geometry:
            raise EvalInputError(f"{path}: the file holds no geometry")
        geometry = geometry.to_geometry()
    if not isinstance(geometry, trimesh.Trimesh):
        raise EvalInputError(f"{path}: not a triangle mesh ({type(geometry).__name__})")
    if len(geometry.faces) == 0:
        raise EvalInputError(f"{path}: the mesh has no faces")
    return geometry


def load_reference(path: str | os.PathLike) -> Reference:
    """Read a ground truth: a triangle mesh, or a point cloud (``.ply``, ``.pcd``, ...) returned as
    ``(N, 3)`` float64.

    Raises:
        EvalInputError: the file is missing, unreadable, or holds no points or faces.
    """
    if Path(path).suffix.lower() == ".pcd" and Path(path).is_file():
        try:
            return read_point_file(path, points_only=True).xyz.astype(np.float64)
        except PointFileError as exc:
            raise EvalInputError(str(exc)) from None
    geometry = _load(path)
    if isinstance(geometry, trimesh.PointCloud):
        points = np.asarray(geometry.vertices, dtype=np.float64)
        if len(points) == 0:
            raise EvalInputError(f"{path}: the point cloud is empty")
        return points
    return load_mesh(path)


def _load(path: str | os.PathLike):
    if not Path(path).is_file():
        raise EvalInputError(f"{path}: no such file")
    try:
        return trimesh.load(path)
    except Exception as exc:  # trimesh raises many kinds for unreadable files
        raise EvalInputError(f"{path}: cannot read it as a mesh or point cloud ({exc})") from exc


# ---------------------------------------------------------------------------------------------
# Point sets


def sample_mesh(mesh: trimesh.Trimesh, n: int, seed: int = 0) -> np.ndarray:
    """Sample ``n`` points uniformly by area on a triangle mesh.

    Args:
        mesh: the surface (m).
        n: number of points.
        seed: seed of the random generator.

    Returns:
        ``(n, 3)`` float64 points (m).

    Raises:
        ValueError: the mesh has no faces or zero area.
    """
    return _sample_triangles(np.asarray(mesh.triangles, dtype=np.float64), n, seed)


def _triangle_areas(triangles: np.ndarray) -> np.ndarray:
    """``(F,)`` areas (m^2) of ``(F, 3, 3)`` triangles."""
    return 0.5 * np.linalg.norm(np.cross(triangles[:, 1] - triangles[:, 0],
                                         triangles[:, 2] - triangles[:, 0]), axis=1)


def _sample_triangles(triangles: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` area-uniform points on ``(F, 3, 3)`` triangles."""
    if len(triangles) == 0:
        raise ValueError("cannot sample a mesh without faces")
    edge1 = triangles[:, 1] - triangles[:, 0]
    edge2 = triangles[:, 2] - triangles[:, 0]
    area = _triangle_areas(triangles)
    total = area.sum()
    if not total > 0:
        raise ValueError("cannot sample a mesh of zero area")
    rng = np.random.default_rng(seed)
    face = np.minimum(np.searchsorted(np.cumsum(area), rng.random(n) * total, side="right"),
                      len(triangles) - 1)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0  # reflect the far half of the parallelogram back into the triangle
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    return triangles[face, 0] + u[:, None] * edge1[face] + v[:, None] * edge2[face]


def _voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """Integer ``(N, 3)`` indices of the voxels holding the points."""
    return np.floor(points / voxel).astype(np.int64)


def _encode(keys: np.ndarray, lo: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """One int64 per ``(N, 3)`` voxel index inside the grid that starts at ``lo`` with ``dims``."""
    if math.prod(int(d) for d in dims) >= 2**62:
        raise ValueError("the point set is too large for its voxel size")
    k = keys - lo
    return (k[:, 0] * dims[1] + k[:, 1]) * dims[2] + k[:, 2]


def voxel_down_sample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Replace the points of each voxel by their mean.

    Args:
        points: ``(N, 3)`` points (m).
        voxel: voxel edge (m), > 0; voxels are aligned to the origin.

    Returns:
        ``(M, 3)`` float64 points, M <= N, one per occupied voxel, ordered by voxel.
    """
    if not voxel > 0:
        raise ValueError(f"voxel must be > 0, got {voxel}")
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return points.reshape(0, 3)
    keys = _voxel_keys(points, voxel)
    lo = keys.min(axis=0)
    _, inverse, counts = np.unique(_encode(keys, lo, keys.max(axis=0) - lo + 1),
                                   return_inverse=True, return_counts=True)
    origin = points[0]  # sums relative to one point keep full precision far from the origin
    sums = np.stack([np.bincount(inverse, weights=points[:, d] - origin[d]) for d in range(3)],
                    axis=1)
    return sums / counts[:, None] + origin


def crop_to_bounds(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The points inside the axis-aligned box ``[lo, hi]`` (bounds included).

    Args:
        points: ``(N, 3)`` points (m).
        lo, hi: ``(3,)`` box corners (m).

    Returns:
        ``(M, 3)`` points, in their original order.
    """
    points = np.asarray(points, dtype=np.float64)
    inside = np.all((points >= np.asarray(lo)) & (points <= np.asarray(hi)), axis=1)
    return points[inside]


@dataclass(frozen=True)
class VoxelRegion:
    """A set of occupied voxels of edge ``voxel`` (m), stored as sorted codes of a grid.

    Attributes:
        voxel: voxel edge (m).
        lo: ``(3,)`` int64 index of the grid's first voxel.
        dims: ``(3,)`` int64 grid size in voxels.
        codes: ``(K,)`` sorted int64 codes of the occupied voxels.
        margin: a point belongs to the region when it lies within this distance (m) of an
            occupied voxel (see :meth:`contains`).
    """

    voxel: float
    lo: np.ndarray
    dims: np.ndarray
    codes: np.ndarray
    margin: float = 0.05

    def __post_init__(self):
        if not 0 <= self.margin < self.voxel / 2:
            raise ValueError(f"margin must be in [0, voxel / 2), got {self.margin} for voxel {self.voxel}")

    def contains(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: which of the ``(N, 3)`` points (m) lie within ``margin`` of an occupied voxel."""
        index, keys = _voxels_near(points, self.voxel, self.margin)
        ok = np.all((keys >= self.lo) & (keys < self.lo + self.dims), axis=1)
        hit = np.zeros(len(keys), dtype=bool)
        query = _encode(keys[ok], self.lo, self.dims)
        at = np.minimum(np.searchsorted(self.codes, query), max(len(self.codes) - 1, 0))
        hit[ok] = self.codes[at] == query if len(self.codes) else False
        mask = np.zeros(len(np.asarray(points).reshape(-1, 3)), dtype=bool)
        mask[index[hit]] = True
        return mask


_NEIGHBOURS = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)


def _voxels_near(points: np.ndarray, voxel: float, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Every (point, voxel) pair with the voxel within ``margin`` (m) of the point.

    Args:
        points: ``(N, 3)`` points (m).
        voxel: voxel edge (m), grid aligned to the origin.
        margin: distance (m), below half the voxel.

    Returns:
        ``(index (M,), keys (M, 3))``: point indices and integer voxel indices; each point's own
        voxel comes first, so ``M >= N``.
    """
    scaled = np.asarray(points, dtype=np.float64).reshape(-1, 3) / voxel
    own = np.floor(scaled).astype(np.int64)
    frac = (scaled - own) * voxel  # position inside the own voxel (m)
    index, keys = [np.arange(len(own))], [own]
    for offset in _NEIGHBOURS[np.any(_NEIGHBOURS != 0, axis=1)]:
        gap = np.where(offset < 0, frac, np.where(offset > 0, voxel - frac, 0.0))  # to its box
        near = np.flatnonzero(np.einsum("nd,nd->n", gap, gap) <= margin**2)
        index.append(near)
        keys.append(own[near] + offset)
    return np.concatenate(index), np.concatenate(keys)


def coverage_samples(mesh: trimesh.Trimesh, voxel: float = 0.25, seed: int = 0) -> np.ndarray:
    """Points sampled on ``mesh`` to find what it covers (:func:`common_region`'s input).

    About four points per voxel face of the region's ``voxel`` (m), i.e. 64 per m² at 0.25 m, at
    least 300 000 and at most 5 000 000; ``(N, 3)`` float64 (m), seeded.
    """
    count = min(max(300_000, 4.0 * mesh.area / voxel**2), 5_000_000)
    return sample_mesh(mesh, int(count), seed=seed)


def common_region(point_sets: Sequence[np.ndarray], voxel: float = 0.25,
                  margin: float = 0.05) -> VoxelRegion:
    """The voxels every point set reaches, e.g. samples of every compared prediction.

    Rule: a voxel of edge ``voxel`` belongs to the region when each set has at least one point in
    it or within ``margin`` of it; a point belongs to the region when it lies in, or within
    ``margin`` of, a region voxel. Evaluating every method and the GT inside the region compares
    them on the surface all of them reconstructed. The margin makes the rule indifferent to where
    a surface lies in the grid: a road on the face z = 0 between two voxel layers, predicted a
    centimetre below by one method and a centimetre above by another, is in the region with its
    GT points on the face; strict voxel membership would lose it, and score correct surface as
    false. Borders: the region ends at the voxel face past the last point of the shortest
    surface, plus one more voxel when that point lies within the margin of the face (so up to
    one voxel plus the margin beyond it). The default 0.25 m is coarse enough that two
    reconstructions of one surface a few centimetres apart share their voxels, and fine enough
    to exclude holes of a metre.

    Args:
        point_sets: one or more ``(N_i, 3)`` point arrays (m).
        voxel: voxel edge (m).
        margin: tolerance (m), in [0, voxel / 2); by default half the 10 cm F-score threshold,
            more than the few centimetres by which good reconstructions straddle a face.

    Returns:
        The region; it may be empty.
    """
    if not point_sets:
        raise ValueError("common_region needs at least one point set")
    if not voxel > 0:
        raise ValueError(f"voxel must be > 0, got {voxel}")
    empty = VoxelRegion(voxel, np.zeros(3, np.int64), np.ones(3, np.int64), np.zeros(0, np.int64),
                        margin)  # also validates the margin before any work
    keys = [_voxels_near(p, voxel, margin)[1] for p in point_sets]
    if any(len(k) == 0 for k in keys):
        return empty
    lo = np.min([k.min(axis=0) for k in keys], axis=0)
    dims = np.max([k.max(axis=0) for k in keys], axis=0) - lo + 1
    codes = np.unique(_encode(keys[0], lo, dims))
    for k in keys[1:]:
        codes = np.intersect1d(codes, _encode(k, lo, dims))
    return VoxelRegion(voxel, lo, dims, codes, margin)


# ---------------------------------------------------------------------------------------------
# Metrics


def prepare_points(pred: Reference, gt: Reference, cfg: EvalConfig = EvalConfig(),
                   region: VoxelRegion | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Steps 1-3 of the protocol: sample, crop, keep the region, down-sample.

    Args:
        pred: predicted mesh, or ``(N, 3)`` points already sampled on it (m).
        gt: GT mesh or ``(M, 3)`` point cloud (m).
        cfg: protocol settings.
        region: when given, both sides keep only their points inside it.

    Returns:
        ``(pred_points (P, 3), gt_points (G, 3))`` in metres.

    Raises:
        ValueError: either side ends up with no point (e.g. the prediction lies outside the GT
            bounds); the message says which.
    """
    if isinstance(gt, trimesh.Trimesh):
        lo, hi = gt.bounds
        gt_points = sample_mesh(gt, cfg.gt_samples, cfg.seed + 1)
    else:
        gt_points = np.asarray(gt, dtype=np.float64).reshape(-1, 3)
        if len(gt_points) == 0:
            raise ValueError("the ground truth has no points")
        lo, hi = gt_points.min(axis=0), gt_points.max(axis=0)
    lo, hi = lo - cfg.crop_padding, hi + cfg.crop_padding

    if isinstance(pred, trimesh.Trimesh):
        triangles = np.asarray(pred.triangles, dtype=np.float64)
        if cfg.crop:  # sample only where the box is, so that the crop keeps the sample density
            touching = np.all((triangles.min(axis=1) <= hi) & (triangles.max(axis=1) >= lo), axis=1)
            triangles = triangles[touching]
            if len(triangles) == 0:
                raise ValueError("no face of the prediction reaches into the ground-truth bounds")
        _warn_if_sparse(triangles, cfg)
        pred_points = _sample_triangles(triangles, cfg.samples, cfg.seed)
    else:
        pred_points = np.asarray(pred, dtype=np.float64).reshape(-1, 3)
    if cfg.crop:
        pred_points = crop_to_bounds(pred_points, lo, hi)

    if region is not None:
        pred_points = pred_points[region.contains(pred_points)]
        gt_points = gt_points[region.contains(gt_points)]
    if cfg.down_sample > 0:
        pred_points = voxel_down_sample(pred_points, cfg.down_sample)
        gt_points = voxel_down_sample(gt_points, cfg.down_sample)
    if len(pred_points) == 0:
        where = "the ground-truth bounds" if region is None else "the region"
        raise ValueError(f"the prediction has no point inside {where}")
    if len(gt_points) == 0:
        raise ValueError("the ground truth has no point inside the region")
    return pred_points, gt_points


def _warn_if_sparse(triangles: np.ndarray, cfg: EvalConfig) -> None:
    """Warn when the prediction's samples are sparser than one per down-sampling voxel."""
    if cfg.down_sample == 0:
        return
    area = float(_triangle_areas(triangles).sum())
    needed = math.ceil(area / cfg.down_sample**2)
    if cfg.samples < needed:
        warnings.warn(f"{cfg.samples} samples on {area:.0f} m^2 of prediction are "
                      f"{math.sqrt(area / cfg.samples):.3f} m apart, wider than the "
                      f"{cfg.down_sample} m voxel: completeness is biased upwards; use at least "
                      f"{needed} samples", RuntimeWarning, stacklevel=3)


def nearest_distances(pred_points: np.ndarray, gt_points: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour distances both ways.

    Args:
        pred_points: ``(P, 3)`` points (m).
        gt_points: ``(G, 3)`` points (m).

    Returns:
        ``(d_pred (P,), d_gt (G,))``: each prediction point's distance to the nearest GT point,
        and each GT point's distance to the nearest prediction point (m).
    """
    d_pred, _ = cKDTree(gt_points).query(pred_points, k=1, workers=-1)
    d_gt, _ = cKDTree(pred_points).query(gt_points, k=1, workers=-1)
    return d_pred, d_gt


def metrics_from_distances(d_pred: np.ndarray, d_gt: np.ndarray,
                           cfg: EvalConfig = EvalConfig()) -> Metrics:
    """Steps 4-5 of the protocol from the two distance arrays of :func:`nearest_distances`.

    Args:
        d_pred: ``(P,)`` prediction-to-GT distances (m).
        d_gt: ``(G,)`` GT-to-prediction distances (m).
        cfg: thresholds.
    """
    d_pred, d_gt = np.asarray(d_pred, dtype=np.float64), np.asarray(d_gt, dtype=np.float64)
    if len(d_pred) == 0 or len(d_gt) == 0:
        raise ValueError("both distance arrays need at least one entry")
    kept = d_pred[d_pred < cfg.truncation_acc]
    com = np.minimum(d_gt, cfg.truncation_com)
    if len(kept):
        acc, acc_sq = float(kept.mean()), float(np.mean(kept**2))
        precision = 100.0 * float(np.mean(kept < cfg.threshold))
    else:
        acc = acc_sq = math.nan
        precision = 0.0
    comp, comp_sq = float(com.mean()), float(np.mean(com**2))
    recall = 100.0 * float(np.mean(d_gt < cfg.threshold))
    f_score = 2.0 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return Metrics(
        accuracy_cm=100.0 * acc,
        completeness_cm=100.0 * comp,
        chamfer_l1_m=0.5 * (acc + comp),
        chamfer_l2_m=math.sqrt(0.5 * (acc_sq + comp_sq)),
        precision=precision,
        recall=recall,
        f_score=f_score,
        threshold_m=cfg.threshold,
        n_pred=len(d_pred),
        n_gt=len(d_gt),
        n_pred_dropped=int(len(d_pred) - len(kept)),
        n_gt_clamped=int(np.count_nonzero(d_gt >= cfg.truncation_com)),
    )


def evaluate_points(pred_points: np.ndarray, gt_points: np.ndarray,
                    cfg: EvalConfig = EvalConfig(), region: VoxelRegion | None = None) -> Metrics:
    """The protocol for a prediction and a GT that are both point sets.

    Args:
        pred_points: ``(N, 3)`` points sampled on the prediction (m).
        gt_points: ``(M, 3)`` GT points (m).
        cfg: protocol settings (``samples`` and ``gt_samples`` are unused).
        region: optional common region (see :func:`common_region`).
    """
    pred, gt = prepare_points(np.asarray(pred_points), np.asarray(gt_points), cfg, region)
    return metrics_from_distances(*nearest_distances(pred, gt), cfg)


def evaluate_mesh(pred: trimesh.Trimesh, gt: Reference, cfg: EvalConfig = EvalConfig(),
                  region: VoxelRegion | None = None) -> Metrics:
    """The protocol for a predicted mesh against a GT mesh or ``(M, 3)`` point cloud (m).

    Args:
        pred: predicted mesh.
        gt: GT mesh or point cloud.
        cfg: protocol settings.
        region: optional common region (see :func:`common_region`).
    """
    pred_points, gt_points = prepare_points(pred, gt, cfg, region)
    return metrics_from_distances(*nearest_distances(pred_points, gt_points), cfg)


def observed_part(gt: trimesh.Trimesh, hits: np.ndarray, radius: float = 0.5,
                  samples: int = 2_000_000, seed: int = 0) -> np.ndarray:
    """The ground truth the scans observed: points (M,3) sampled uniformly on ``gt`` (``samples``
    of them) that lie within ``radius`` (m) of one of the scans' ``hits`` (N,3), world frame.

    Roofs, the backs of buildings and the street beyond the sensor's reach hold no hit; a mesh
    cannot be asked to recall them. The radius spans the gaps between a sweep's hits out at
    30-40 m (the rings and columns of a 64-beam sensor are 0.2-0.6 m apart there).
    """
    points = sample_mesh(gt, samples, seed)
    hits = np.asarray(hits, dtype=np.float64)
    hits = hits[np.isfinite(hits).all(axis=1)]
    if len(hits) == 0:
        raise EvalInputError("no finite hit: the scans observed nothing")
    d, _ = cKDTree(hits).query(points, distance_upper_bound=radius, workers=-1)
    return points[np.isfinite(d)]


# ---------------------------------------------------------------------------------------------
# Smoothness


def vertex_mean_curvature(mesh: trimesh.Trimesh) -> np.ndarray:
    """Absolute discrete mean curvature of every vertex (1/m).

    With the cotangent weights w_ij = cot(a_ij) + cot(b_ij) of the two angles facing edge ij,
    the mean-curvature normal is 2 H n = (1 / (2 A_i)) sum_j w_ij (x_i - x_j), hence
    |H_i| = ||sum_j w_ij (x_j - x_i)|| / (4 A_i). A_i is the barycentric area (one third of the
    incident faces' areas). H is the mean of the principal curvatures: 1/r on a sphere of radius
    r, 0 on a plane.

    Returns:
        ``(V,)`` float64 |H|; NaN at vertices on a boundary or non-manifold edge (where the
        formula measures the rim, not the surface), and at vertices without area.
    """
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    n = len(vertices)
    corners = vertices[faces]  # (F, 3, 3)
    double_area = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0],
                                          corners[:, 2] - corners[:, 0]), axis=1)
    longest = np.max(np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2), axis=1)
    usable = double_area > 1e-12 * longest**2  # slivers get no weight instead of huge cotangents

    laplace = np.zeros((n, 3))
    for c in range(3):
        a, b = (c + 1) % 3, (c + 2) % 3
        u = corners[:, a] - corners[:, c]
        v = corners[:, b] - corners[:, c]
        cot = np.where(usable, np.einsum("ij,ij->i", u, v) / np.where(usable, double_area, 1.0),
                       0.0)
        edge = cot[:, None] * (corners[:, b] - corners[:, a])  # w * (x_b - x_a)
        for d in range(3):
            laplace[:, d] += np.bincount(faces[:, a], weights=edge[:, d], minlength=n)
            laplace[:, d] -= np.bincount(faces[:, b], weights=edge[:, d], minlength=n)
    area = np.bincount(faces.ravel(), weights=np.repeat(double_area / 6.0, 3), minlength=n)

    edges = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    unique_edges, uses = np.unique(edges, axis=0, return_counts=True)
    rim = np.zeros(n, dtype=bool)
    rim[unique_edges[uses != 2].ravel()] = True

    curvature = np.full(n, np.nan)
    ok = ~rim & (area > 0)
    curvature[ok] = np.linalg.norm(laplace[ok], axis=1) / (4.0 * area[ok])
    return curvature


def mean_abs_curvature(mesh: trimesh.Trimesh, vertex_mask: np.ndarray | None = None) -> float:
    """Mean absolute discrete mean curvature (1/m) over the selected vertices.

    Args:
        mesh: the predicted mesh.
        vertex_mask: ``(V,)`` bool selecting the vertices, e.g. ``flat_region_mask(mesh.vertices,
            gt)``; None selects all. Rim vertices (see :func:`vertex_mean_curvature`) never count.

    Returns:
        The mean; NaN when no selected vertex has a curvature.
    """
    curvature = vertex_mean_curvature(mesh)
    if vertex_mask is not None:
        vertex_mask = np.asarray(vertex_mask, dtype=bool)
        if vertex_mask.shape != curvature.shape:
            raise ValueError(f"vertex_mask has shape {vertex_mask.shape}, the mesh has "
                             f"{len(curvature)} vertices")
        curvature = curvature[vertex_mask]
    curvature = curvature[np.isfinite(curvature)]
    return float(curvature.mean()) if len(curvature) else math.nan


def flat_region_mask(points: np.ndarray, gt: Reference, radius: float = 0.5,
                     max_variation: float = 0.005, max_distance: float = 0.2,
                     seed: int = 0) -> np.ndarray:
    """Which points lie on a part of the GT that is planar (ground, walls, facades).

    Rule: a GT mesh is sampled (4 points per (radius / 2.5)**2), a GT cloud used as it is, and
    reduced to anchors by voxel down-sampling at ``radius / 2.5``. An anchor is planar when the
    anchors within ``radius`` of it (at least 6, at most the nearest 24) have surface variation
    l0 / (l0 + l1 + l2) <= ``max_variation``, with l0 <= l1 <= l2 the eigenvalues of their
    covariance. A query point is flat when it is closer than ``max_distance`` to a GT point and
    its nearest anchor is planar. Edges, corners, poles and vegetation give large variation; on
    a plane with noise s the variation is about 2 s**2 / radius**2, so the default tolerates
    about 2.5 cm of GT noise at the default radius.

    Args:
        points: ``(N, 3)`` query points (m), e.g. the predicted mesh's vertices.
        gt: GT mesh or ``(M, 3)`` point cloud (m).
        radius: neighbourhood radius of the planarity test (m).
        max_variation: largest surface variation counted as planar.
        max_distance: farthest a query point may be from the GT (m).
        seed: seed of the GT mesh's sampling.

    Returns:
        ``(N,)`` bool.
    """
    spacing = radius / 2.5
    if isinstance(gt, trimesh.Trimesh):
        gt_points = sample_mesh(gt, max(1, int(4.0 * gt.area / spacing**2)), seed)
    else:
        gt_points = np.asarray(gt, dtype=np.float64).reshape(-1, 3)
    points = np.asarray(points, dtype=np.float64)
    near, _ = cKDTree(gt_points).query(points, k=1, distance_upper_bound=max_distance,
                                       workers=-1)
    anchors = voxel_down_sample(gt_points, spacing)
    tree = cKDTree(anchors)
    planar = np.zeros(len(anchors), dtype=bool)
    padded = np.vstack([anchors, np.zeros((1, 3))])  # cKDTree reports missing neighbours as n
    chunk = 65536
    for start in range(0, len(anchors), chunk):
        block = anchors[start:start + chunk]
        dist, index = tree.query(block, k=24, distance_upper_bound=radius, workers=-1)
        weight = np.isfinite(dist).astype(np.float64)
        count = weight.sum(axis=1)
        neighbours = padded[index]
        mean = np.einsum("ak,akd->ad", weight, neighbours) / count[:, None]
        centred = (neighbours - mean[:, None, :]) * weight[:, :, None]
        covariance = np.einsum("aki,akj->aij", centred, centred) / count[:, None, None]
        eigen = np.linalg.eigvalsh(covariance)
        total = eigen.sum(axis=1)
        variation = np.where(total > 0, eigen[:, 0] / np.where(total > 0, total, 1.0), 1.0)
        planar[start:start + chunk] = (count >= 6) & (variation <= max_variation)
    _, nearest = tree.query(points, k=1, workers=-1)
    return (near < max_distance) & planar[nearest]


# ---------------------------------------------------------------------------------------------
# Figures


def render_error_png(pred_points: np.ndarray, errors: np.ndarray, path: str | os.PathLike,
                     title: str = "", max_error: float = 0.1) -> None:
    """Top-down (x-y) view of points coloured by their error, with a colour bar in cm.

    Args:
        pred_points: ``(N, 3)`` points (m), e.g. the prediction's evaluation points.
        errors: ``(N,)`` per-point error (m), e.g. the distance to the GT.
        path: PNG to write (atomically; missing parent folders are created).
        title: figure title.
        max_error: top of the colour scale (m); larger errors take its colour.
    """
    render_meshes_side_by_side([(title, pred_points, errors)], path, max_error=max_error)


def render_meshes_side_by_side(panels: Sequence[tuple[str, np.ndarray, np.ndarray]],
                               path: str | os.PathLike, max_error: float = 0.1,
                               title: str | None = None) -> None:
    """Benchmark figure: one top-down panel per method (rows of up to 3), same axes and colour scale.

    Args:
        panels: ``(name, points (N_i, 3) in m, errors (N_i,) in m)`` per method, e.g. each
            mesh's evaluation points and their distances to the GT.
        path: PNG to write (atomically; missing parent folders are created).
        max_error: top of the shared colour scale (m).
        title: figure title above all panels.

    Each panel shows at most 300 000 points (a fixed random subset); higher points are drawn
    over lower ones, as seen from above.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    if not panels:
        raise ValueError("render_meshes_side_by_side needs at least one panel")
    if not max_error > 0:
        raise ValueError(f"max_error must be > 0, got {max_error}")
    shown = []
    for name, points, errors in panels:
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        errors = np.asarray(errors, dtype=np.float64).reshape(-1)
        if len(points) != len(errors):
            raise ValueError(f"panel {name!r}: {len(points)} points but {len(errors)} errors")
        if len(points) > 300_000:
            keep = np.random.default_rng(0).choice(len(points), 300_000, replace=False)
            points, errors = points[keep], errors[keep]
        order = np.argsort(points[:, 2], kind="stable")
        shown.append((name, points[order], errors[order]))
    everything = np.vstack([p for _, p, _ in shown])
    if len(everything) == 0:
        raise ValueError("no point to draw")
    lo, hi = everything[:, :2].min(axis=0), everything[:, :2].max(axis=0)
    margin = 0.02 * max(float((hi - lo).max()), 1e-6)

    # panels in rows of up to 3, each as wide as 7 in and as tall as the scene's aspect needs
    cols = min(3, len(shown))
    rows = math.ceil(len(shown) / cols)
    extent = hi - lo + 2.0 * margin
    panel_h = float(np.clip(7.0 * extent[1] / extent[0], 1.5, 7.0))
    fig = Figure(figsize=(7.0 * cols + 1.5, (panel_h + 0.9) * rows + 0.6), dpi=150,
                 layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.subplots(rows, cols, squeeze=False)
    axes = list(grid.reshape(-1))
    for spare in axes[len(shown):]:
        spare.set_visible(False)
    norm = Normalize(vmin=0.0, vmax=100.0 * max_error)
    for ax, (name, points, errors) in zip(axes, shown):
        scatter = ax.scatter(points[:, 0], points[:, 1], c=100.0 * errors, s=0.3, linewidths=0,
                             cmap="viridis", norm=norm, rasterized=True)
        ax.set_xlim(lo[0] - margin, hi[0] + margin)
        ax.set_ylim(lo[1] - margin, hi[1] + margin)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(name)
    fig.colorbar(scatter, ax=axes[:len(shown)], extend="max", label="error (cm)", shrink=0.9)
    if title:
        fig.suptitle(title)

    with atomic_path(path) as temporary:
        fig.savefig(temporary, format="png")

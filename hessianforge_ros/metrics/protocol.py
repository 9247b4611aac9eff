"""The evaluation protocol (see the package's notes): settings, the metrics, distances both ways.

Lengths are metres unless a name says otherwise (``_cm``); point arrays are float ``(N, 3)``.
"""

from __future__ import annotations

from dataclasses import dataclass
import dataclasses
import math
import warnings

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from .reference import Reference, _sample_triangles, _triangle_areas, sample_mesh
from .region import VoxelRegion, crop_to_bounds, voxel_down_sample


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

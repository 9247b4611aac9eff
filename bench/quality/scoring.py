"""Scoring the rows: the common region, the metrics of every mesh in worker processes, the
metrics per kind of surface of the simulated scene, and the surface each whole mesh has where the
GT has none.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import math
import multiprocessing
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from hessianforge_ros import metrics


def crop_mesh(mesh: trimesh.Trimesh, region) -> trimesh.Trimesh:
    """The faces of ``mesh`` with a vertex inside ``region`` (the metrics crop the points exactly)."""
    inside = region.contains(np.asarray(mesh.vertices))
    keep = inside[np.asarray(mesh.faces)].any(axis=1)
    out = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)[keep], process=False)
    out.remove_unreferenced_vertices()
    return out


def faces_near(gt: trimesh.Trimesh, region, edge: float = 1.0) -> tuple[trimesh.Trimesh, np.ndarray]:
    """``gt`` with its faces cut to edges of at most ``edge`` (m), and the ``(F,)`` indices of
    those that may hold a point of ``region`` (their centroid within ``edge`` plus a voxel's
    half-diagonal plus the region's margin of one of its voxels' centres): sampling only them
    gives the region the same points per m² as sampling the whole GT, and costs the region's
    area instead of the GT's."""
    vertices, faces = trimesh.remesh.subdivide_to_size(np.asarray(gt.vertices), np.asarray(gt.faces),
                                                       max_edge=edge)
    fine = trimesh.Trimesh(vertices, faces, process=False)
    if len(region.codes) == 0:
        return fine, np.zeros(0, dtype=np.int64)
    centres = (region.layout.unpack(region.codes) + 0.5) * region.voxel
    reach = edge + region.voxel * math.sqrt(3) / 2 + region.margin
    d, _ = cKDTree(centres).query(fine.triangles_center, k=1, distance_upper_bound=reach, workers=-1)
    return fine, np.flatnonzero(np.isfinite(d))


def region_samples(gt: trimesh.Trimesh, region, spacing: float, seed: int,
                   batch: int = 2_000_000, hidden_out: bool = True) -> tuple[np.ndarray, float]:
    """Points sampled uniformly by area on the GT, kept inside ``region`` where no solid of the
    scene covers them (``metrics.inside_solids``: the ground under a car, a car's body under its
    cabin; all of them when not ``hidden_out``), and the share (%) of the region's points so dropped.

    The density is 1.5 points per ``spacing``^2 (the metrics' down-sampling voxel), on the GT's
    faces that reach the region (:func:`faces_near`); sampling runs in batches so that only the
    points inside the region are held.
    """
    fine, near = faces_near(gt, region)
    if len(near) == 0:
        return np.zeros((0, 3)), 0.0
    part = trimesh.Trimesh(fine.vertices, fine.faces[near], process=False)
    total = int(math.ceil(1.5 * part.area / spacing**2))
    kept, done, k, inside, hidden = [], 0, 0, 0, 0
    while done < total:
        n = min(batch, total - done)
        pts, faces = metrics.sample_surface(part, n, seed=seed + 1000 * k)
        keep = region.contains(pts)
        covered = (metrics.inside_solids(fine, pts[keep], near[faces[keep]]) if hidden_out
                   else np.zeros(int(keep.sum()), dtype=bool))
        kept.append(pts[keep][~covered])
        inside += int(keep.sum())
        hidden += int(covered.sum())
        done += n
        k += 1
    return np.vstack(kept), 100.0 * hidden / max(inside, 1)


def off_surface(meshes: dict[str, trimesh.Trimesh], gt: trimesh.Trimesh, ecfg, samples: int = 2_000_000,
                seed: int = 0) -> dict[str, dict]:
    """Of each whole mesh, not cropped to the common region: the area (m²) and share (%) of it that
    lies farther than ``ecfg.threshold`` from the GT, wherever it lies (surface where there is
    none: what the region's precision cannot see beyond the region). ``samples`` points on each
    mesh; the GT is sampled as for the metrics, inside the voxels within the threshold of any of
    them, so that every GT point within the threshold of a mesh point is held. Returns {name:
    {"off_gt_m2", "off_gt_pct"}}."""
    points = {name: metrics.sample_mesh(mesh, samples, seed=seed) for name, mesh in meshes.items()}
    near = metrics.common_region([np.vstack(list(points.values()))], margin=ecfg.threshold)
    gt_points, _ = region_samples(gt, near, ecfg.down_sample, seed=seed + 7, hidden_out=False)
    tree = cKDTree(gt_points)
    out = {}
    for name, pts in points.items():
        d, _ = tree.query(pts, k=1, distance_upper_bound=2 * ecfg.threshold, workers=-1)
        share = float(np.mean(d > ecfg.threshold))
        out[name] = {"off_gt_m2": share * float(meshes[name].area), "off_gt_pct": 100.0 * share}
    return out


def region_metrics(mesh: trimesh.Trimesh, gt_points: np.ndarray, region, ecfg, eval_samples: int):
    """The metrics of ``mesh`` cropped to ``region`` against ``gt_points`` (G,3), the GT's samples
    inside it: ``(metrics dict, prediction points (P,3), GT points kept (G',3), their distances
    (P,) and (G',), the number of points sampled on the cropped mesh)``; raises ValueError when a
    side has no point."""
    cropped = crop_mesh(mesh, region)
    n_samples = max(eval_samples, int(math.ceil(1.5 * cropped.area / ecfg.down_sample**2)))
    mcfg = dataclasses.replace(ecfg, samples=n_samples)
    pred_points, gt_kept = metrics.prepare_points(cropped, gt_points, mcfg, region)
    d_pred, d_gt = metrics.nearest_distances(pred_points, gt_kept)
    result = metrics.metrics_from_distances(d_pred, d_gt, mcfg).to_dict()
    return result, pred_points, gt_kept, d_pred, d_gt, n_samples


def evaluate_row(mesh: trimesh.Trimesh, gt: trimesh.Trimesh, gt_points: np.ndarray, region, ecfg,
                 eval_samples: int, surfaces: tuple | None = None) -> dict:
    """Score a row's ``mesh`` inside the common ``region`` (run in a worker process).

    Args: gt the ground-truth mesh (for the flat-ground mask); gt_points (G,3) its samples inside
    the region; ecfg the metrics' settings; eval_samples the least number of points sampled on the
    cropped prediction; surfaces, from :func:`surface_points`, to score each kind of surface too.
    Returns the row's metrics (accuracy ... F, smoothness over the flat ground truth, counts, and
    ``by_surface``: {kind: {gt_share, accuracy_cm, completeness_cm, precision, recall}}), or
    ``{"reason": ...}`` when the evaluation fails.
    """
    try:
        result, pred_points, gt_kept, d_pred, d_gt, n_samples = region_metrics(
            mesh, gt_points, region, ecfg, eval_samples)
    except ValueError as exc:
        return {"reason": str(exc)}
    if surfaces is not None:
        result["by_surface"] = by_surface(pred_points, gt_kept, d_pred, d_gt, surfaces,
                                          dataclasses.replace(ecfg, samples=n_samples))
    verts = np.asarray(mesh.vertices)
    flat = metrics.flat_region_mask(verts, gt) & region.contains(verts)
    result.update(eval_samples=n_samples, smoothness=metrics.mean_abs_curvature(mesh, flat),
                  flat_vertices=int(flat.sum()))
    return result


def observed_region(sim_dir: Path, frames: int, voxel: float = 0.25):
    """The region the scans observed: the ``voxel`` (m) voxels that hold a hit of the first
    ``frames`` scans of the simulation in ``sim_dir`` (world frame), with the metrics' margin. It
    does not depend on any mesh, so scores in it do not change with the rows compared."""
    from .baselines import world_scans
    hits = np.concatenate([points for points, _ in world_scans(sim_dir, frames)])
    return metrics.common_region([hits[np.isfinite(hits).all(axis=1)]], voxel=voxel)


def observed_row(mesh: trimesh.Trimesh, gt_points: np.ndarray, region, ecfg, eval_samples: int) -> dict:
    """Recall and precision (%) of the whole ``mesh`` inside the observed ``region`` against the
    observed GT's points (run in a worker process): ``{"observed_recall", "observed_precision"}``,
    recall 0 when no part of the mesh lies in the region."""
    try:
        result = region_metrics(mesh, gt_points, region, ecfg, eval_samples)[0]
    except ValueError:
        return {"observed_recall": 0.0, "observed_precision": float("nan")}
    return {"observed_recall": result["recall"], "observed_precision": result["precision"]}


def harmonic_f(precision: float, recall: float) -> float:
    """F (%) of a precision and a recall (%), 0 where both are 0 or the precision is undefined (no
    point of the mesh in the region). With the whole mesh's precision (its share within the
    threshold of the GT, wherever it lies) and its observed recall: `F whole`, the mesh a user gets;
    with its precision inside the observed region: `F obs.`, what an evaluator confined to the
    observed region scores."""
    if not math.isfinite(precision):
        return 0.0
    total = precision + recall
    return 2.0 * precision * recall / total if total > 0 else 0.0


def surface_points(sim_dir: Path, spacing: float = 0.1) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Points spread over each kind of the simulated scene's surface (``simulation.SCENES``' parts),
    to give any point the kind of its nearest one: ``(K, 3)`` float32 (about one per
    ``spacing``^2, m), ``(K,)`` int8 indices into the kinds' names, and the names. The street's
    ground splits at half the curb height: road below, sidewalks (with the curbs' upper half) above."""
    from hessianforge_ros.simulation import SCENES
    scene = json.loads((sim_dir / "scene.json").read_text())
    name = scene.get("scene", "street")
    layout, parts_of = SCENES[name]
    cfg = layout(**scene[name])
    parts = parts_of(cfg)
    names = [k for k in parts if k != "ground"]
    names = (["road", "sidewalks"] if name == "street" else ["ground"]) + names
    points, kinds = [], []
    for part_name, part in parts.items():
        p = metrics.sample_mesh(part, max(1, int(math.ceil(part.area / spacing**2))), seed=2)
        if part_name == "ground" and name == "street":
            k = np.where(p[:, 2] > cfg.curb_height / 2, names.index("sidewalks"), names.index("road"))
        else:
            k = np.full(len(p), names.index(part_name))
        points.append(p.astype(np.float32))
        kinds.append(k.astype(np.int8))
    return np.concatenate(points), np.concatenate(kinds), names


def by_surface(pred_points: np.ndarray, gt_points: np.ndarray, d_pred: np.ndarray, d_gt: np.ndarray,
               surfaces: tuple, ecfg) -> dict[str, dict]:
    """The metrics of each kind of surface: prediction points (P,3) and their distances (P,) count
    for the kind of surface nearest to them, GT points (G,3) and theirs (G,) for their own.
    gt_share is the kind's share of the GT points."""
    points, kinds, names = surfaces
    tree = cKDTree(points)
    k_pred, k_gt = (kinds[tree.query(p, k=1, workers=-1)[1]] for p in (pred_points, gt_points))
    out = {}
    for i, name in enumerate(names):
        on_pred, on_gt = k_pred == i, k_gt == i
        if on_pred.any() and on_gt.any():
            m = metrics.metrics_from_distances(d_pred[on_pred], d_gt[on_gt], ecfg)
            out[name] = {"gt_share": float(on_gt.mean()), "accuracy_cm": m.accuracy_cm,
                         "completeness_cm": m.completeness_cm, "precision": m.precision,
                         "recall": m.recall}
    return out


def in_workers(fn, meshes: dict[str, trimesh.Trimesh], jobs: int, *args) -> dict[str, dict]:
    """``fn(mesh, *args)`` for each of the rows' ``meshes``, ``jobs`` at a time in worker
    processes (a 4M-face mesh pickles in well under a second; reading its PLY again takes
    seconds); results in the order of ``meshes``."""
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futures = {name: pool.submit(fn, mesh, *args) for name, mesh in meshes.items()}
        results = {}
        for name, future in futures.items():
            results[name] = future.result()
            print(f"row {name}: evaluated", flush=True)
    return results


def evaluate_rows(meshes: dict[str, trimesh.Trimesh], gt: trimesh.Trimesh, gt_points: np.ndarray,
                  region, ecfg, args, surfaces=None) -> dict[str, dict]:
    """:func:`evaluate_row` for each of the rows' ``meshes``, ``args.jobs`` at a time."""
    return in_workers(evaluate_row, meshes, args.jobs, gt, gt_points, region, ecfg, args.eval_samples,
                      surfaces)


def observed_rows(meshes: dict[str, trimesh.Trimesh], gt: trimesh.Trimesh, region, ecfg, args,
                  seed: int = 0) -> tuple[dict[str, dict], float]:
    """:func:`observed_row` for each of the rows' ``meshes`` against the GT sampled inside the
    observed ``region`` (the hidden GT left out), ``args.jobs`` at a time; and the share (%) of
    the region's GT points left out as hidden."""
    gt_points, hidden_pct = region_samples(gt, region, ecfg.down_sample, seed=seed + 11)
    return in_workers(observed_row, meshes, args.jobs, gt_points, region, ecfg, args.eval_samples), hidden_pct

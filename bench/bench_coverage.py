"""Why observed surface goes unmeshed: the missed ground truth by cause, range and incidence.

    python bench/bench_coverage.py --sim DIR [--frames 100] [--seed 0] [--params FILE]
                                   [--set KEY=VALUE ...] [--out DIR] [--no-tsdf]

Run it in the built environment. A street is simulated into DIR (kept when it exists with the same
settings; ``simulate``'s KITTI layout with its exact gt_mesh.ply), mapped in this process with
ground-truth poses and the given settings (default the node's CPU ones, ``params/demo.yaml``), and
its mesh is compared with the ground truth the scans observed (points sampled on the exact mesh
within 0.5 m of a hit, ``metrics.observed_part``). An observed point is *missed* when no mesh
point lies within 10 cm (the F-score threshold). Each missed point is put down to the first of
these that holds for the mesher's grid cell holding it (the mesher keeps a cell's triangles only
when all of this passes):

1. ``no hit within 10 cm``: the scans' hits pass it by farther than the threshold (observed only
   coarsely: far, grazing, or in the gaps between rings);
2. ``leaf not allocated``: the cell overlaps a leaf the octree did not allocate;
3. ``leaf not fitted``: a leaf the cell overlaps counted fewer than ``mesher.min_leaf_samples``
   training samples (no ray was drawn near it);
4. ``free side not seen``: no corner lies in a leaf seen free (``mesher.free_side_depth``);
5. ``no zero crossing``: the field has one sign at all 8 corners (it is wrong there);
6. ``no free corner``: no corner in a seen-free leaf has u > 0;
7. ``dropped later``: the cell passes, its triangles went later (small components, or the
   surface lies in the next cell).

The missed points of cause 1 are also put down to the first of rules 2-7 they fail, as if they had
a hit: whether the map never reached them (not allocated, not fitted) or the field there is wrong.

Also per range (from the sensor that saw the nearest hit) and incidence (angle between that ray and
the ground truth's normal): the observed points, the share missed, and their causes. With the TSDF
baseline (``bench/quality``'s ray TSDF at the mesher's voxel) scored on the same points, unless
``--no-tsdf``; and, as a guard that coverage is not bought with surface where there is none, the
precision of both (mesh points where the scans looked within 10 cm of the observed ground truth's
points). Writes DIR/coverage.json, DIR/coverage.md and DIR/coverage.png (top view of the
missed points by cause).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import trimesh
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from hessianforge_ros import atomic, metrics  # noqa: E402
from hessianforge_ros.params_file import parse_assignments  # noqa: E402
from hessianforge_ros.profiles import load_settings  # noqa: E402
from hessianforge_ros.datasets.kitti import KittiSequence  # noqa: E402
from hessianforge_ros.datasets.scans import open_scans  # noqa: E402
from hessianforge_ros.mesher import _CORNERS, cell_state, query_closed  # noqa: E402
from hessianforge_ros.pipeline import map_sequence  # noqa: E402

THRESHOLD = 0.1  # m, the F-score's
CAUSES = ["no hit within 10 cm", "leaf not allocated", "leaf not fitted", "free side not seen",
          "no zero crossing", "no free corner", "dropped later"]
RANGES = [0, 10, 20, 30, 45, 80]  # m
INCIDENCES = [0, 30, 60, 75, 90]  # degrees from the normal


def observations(sim: Path, frames: int, stride: int = 2):
    """(hits (N,3), the sensor position of each (N,3)) of the first ``frames`` scans, world frame."""
    seq = KittiSequence(sim)
    hits, origins = [], []
    for i in range(min(frames, len(seq))):
        frame = seq[i]
        world = frame.points[::stride].astype(np.float64) @ frame.pose[:3, :3].T + frame.pose[:3, 3]
        hits.append(world)
        origins.append(np.broadcast_to(frame.pose[:3, 3], world.shape))
    return np.concatenate(hits), np.concatenate(origins)


def observed_ground_truth(gt: trimesh.Trimesh, hits: np.ndarray, samples: int, seed: int = 0):
    """Points (M,3) on ``gt`` within 0.5 m of a hit, their normals (M,3) and the nearest hit's
    distance (M,) and index (M,)."""
    points, faces = trimesh.sample.sample_surface(gt, samples, seed=seed)
    normals = gt.face_normals[faces]
    d, idx = cKDTree(hits).query(points, distance_upper_bound=0.5, workers=-1)
    keep = np.isfinite(d)
    return points[keep], normals[keep], d[keep], idx[keep]


def distance_to(mesh: trimesh.Trimesh, points: np.ndarray, samples: int = 4_000_000) -> np.ndarray:
    """(M,) distance from each point to the nearest of ``samples`` points sampled on ``mesh``."""
    if len(mesh.faces) == 0:
        return np.full(len(points), np.inf)
    on_mesh = metrics.sample_mesh(mesh, samples, seed=1)
    return cKDTree(on_mesh).query(points, workers=-1)[0]


def precision_of(mesh: trimesh.Trimesh, truth: np.ndarray, hits: np.ndarray, samples: int = 1_000_000) -> float:
    """Share (%) of ``samples`` points on ``mesh`` within 0.5 m of a hit (where the scans looked)
    that lie within 10 cm of the ground-truth points ``truth`` (M,3): a guard that coverage is not
    bought with surface where there is none (biased down by the spacing of ``truth``, alike for
    every mesh scored on it)."""
    if len(mesh.faces) == 0:
        return float("nan")
    on_mesh = metrics.sample_mesh(mesh, samples, seed=2)
    near = np.isfinite(cKDTree(hits).query(on_mesh, distance_upper_bound=0.5, workers=-1)[0])
    return 100.0 * float((cKDTree(truth).query(on_mesh[near], workers=-1)[0] <= THRESHOLD).mean())


def causes_of(mapper, points: np.ndarray, hit_distance: np.ndarray) -> np.ndarray:
    """(M,) index into CAUSES of each missed point (see the module's docstring)."""
    import torch

    cfg = mapper.cfg.mesher
    field = mapper.trainer.field
    res = float(cfg.resolution)
    low = np.floor(points / res) * res
    inside, fitted = cell_state(field, low, res, cfg.min_leaf_samples)
    grid = torch.from_numpy(np.concatenate([low + np.array(c) * res for c in _CORNERS]).astype(np.float32))
    seen = field.octree.seen_free(grid).numpy().reshape(8, -1)
    sdf = query_closed(field, grid, res, cfg.chunk_points).reshape(8, -1)
    seen = seen if cfg.free_side_depth > 0 else np.ones_like(seen)
    finite = np.where(np.isfinite(sdf), sdf, 1.0)
    tests = [hit_distance > THRESHOLD, ~inside, ~fitted, ~seen.any(axis=0),
             (finite > 0).all(axis=0) | (finite < 0).all(axis=0), ~(seen & (finite > 0)).any(axis=0)]
    cause = np.full(len(points), len(CAUSES) - 1)
    for k in reversed(range(len(tests))):  # the first test that holds wins
        cause[tests[k]] = k
    return cause


def binned(values: np.ndarray, edges, missed: np.ndarray, cause: np.ndarray, label: str) -> list[dict]:
    """Per bin of ``values`` (M,) between ``edges``: observed points, share missed and the missed
    ones' causes (``cause`` (M,), -1 where not missed)."""
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        pick = (values >= lo) & (values < hi) if hi != edges[-1] else (values >= lo)
        n = int(pick.sum())
        row = {label: f"{lo}-{hi}" if hi != edges[-1] else f">= {lo}", "observed": n,
               "missed_pct": 100.0 * float(missed[pick].mean()) if n else float("nan")}
        lost = cause[pick & missed]
        for k, name in enumerate(CAUSES):
            row[name] = 100.0 * float((lost == k).mean()) if lost.size else 0.0
        rows.append(row)
    return rows


def table(rows: list[dict], label: str) -> list[str]:
    head = f"| {label} | observed points | missed % | " + " | ".join(CAUSES) + " |"
    lines = [head, "|---|" + "---:|" * (len(CAUSES) + 2)]
    for r in rows:
        lines.append(f"| {r[label]} | {r['observed']} | {r['missed_pct']:.1f} | "
                     + " | ".join(f"{r[c]:.1f}" for c in CAUSES) + " |")
    return lines


def plot(points: np.ndarray, cause: np.ndarray, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(12, 4))
    for k, name in enumerate(CAUSES):
        pick = cause == k
        if pick.any():
            ax.scatter(points[pick, 0], points[pick, 1], s=0.3, label=f"{name} ({pick.sum()})")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("observed ground truth left unmeshed, by cause (top view)")
    ax.legend(markerscale=15, fontsize=7, loc="upper right")
    fig.tight_layout()
    atomic.save_png(fig, path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sim", type=Path, default=Path("out/bench_coverage/sim"), help="simulated street folder")
    p.add_argument("--scene", choices=["street", "square", "hills"], default="street")
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--params", type=Path, default=REPO / "params" / "demo.yaml")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", type=Path, default=Path("out/bench_coverage"))
    p.add_argument("--samples", type=int, default=3_000_000, help="ground-truth points sampled")
    p.add_argument("--no-tsdf", action="store_true")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    from quality.rows import simulate
    simulate(args.sim, SimpleNamespace(scene=args.scene, frames=args.frames, seed=args.seed, noise=0.02,
                                       beams=64, columns=2048))
    cfg, profile = load_settings(args.params, overrides=parse_assignments(args.set))  # as the node reads it

    total, scans = open_scans(args.sim, 0, args.frames)
    started = time.perf_counter()
    result = map_sequence(cfg, scans, total=total, poses="gt", source=str(args.sim))
    map_s = time.perf_counter() - started
    gt = metrics.load_mesh(args.sim / "gt_mesh.ply")
    hits, origins = observations(args.sim, args.frames)
    points, normals, hit_d, hit_i = observed_ground_truth(gt, hits, args.samples)
    ray = points - origins[hit_i]
    ranges = np.linalg.norm(ray, axis=1)
    cosine = np.abs(np.einsum("ij,ij->i", ray, normals)) / np.maximum(ranges, 1e-9)
    incidence = np.degrees(np.arccos(np.clip(cosine, 0.0, 1.0)))
    missed = distance_to(result.mesh, points) > THRESHOLD
    cause = causes_of(result.mapper, points[missed], hit_d[missed])
    # the points with no hit near them may fail a mesher rule too: which one says whether the field
    # could fill them (their leaves exist and were fitted) or the map never reached them
    unhit = cause == 0
    rule = causes_of(result.mapper, points[missed][unhit], np.zeros(int(unhit.sum())))
    summary = {"settings": str(args.params), "profile": profile, "overrides": args.set, "frames": total,
               "map_s": map_s,
               "observed_points": int(len(points)), "recall_pct": 100.0 * float(1.0 - missed.mean()),
               "precision_pct": precision_of(result.mesh, points, hits),
               "missed_by_cause_pct": {name: 100.0 * float((cause == k).mean()) for k, name in enumerate(CAUSES)},
               "unhit_by_rule_pct": {name: 100.0 * float((rule == k).mean()) if rule.size else 0.0
                                     for k, name in enumerate(CAUSES) if k > 0},
               "by_range": binned(ranges, RANGES, missed, _spread(cause, missed), "range m"),
               "by_incidence": binned(incidence, INCIDENCES, missed, _spread(cause, missed), "incidence deg")}
    if not args.no_tsdf:
        from quality.baselines import run_tsdf
        tsdf, _ = run_tsdf(args.sim, cfg, args.out)
        summary["tsdf_recall_pct"] = 100.0 * float((distance_to(tsdf, points) <= THRESHOLD).mean())
        summary["tsdf_precision_pct"] = precision_of(tsdf, points, hits)
    lines = [f"# Coverage: {args.params.name} {' '.join(args.set)} on {total} scans of the {args.scene} "
             f"(profile {profile})", "",
             f"Recall at 10 cm on the observed ground truth: {summary['recall_pct']:.1f} %"
             + (f" (TSDF {summary['tsdf_recall_pct']:.1f} %)" if "tsdf_recall_pct" in summary else "")
             + f"; precision (to the observed ground truth's {len(points)} points) "
             f"{summary['precision_pct']:.1f} %"
             + (f" (TSDF {summary['tsdf_precision_pct']:.1f} %)" if "tsdf_precision_pct" in summary else "")
             + f"; mapping took {map_s:.0f} s.", "",
             "| cause of the missed points | share % |", "|---|---:|"]
    lines += [f"| {name} | {share:.1f} |" for name, share in summary["missed_by_cause_pct"].items()]
    lines += ["", f"The missed points with {CAUSES[0]}, by the mesher rule they fail:", "",
              "| rule | share % |", "|---|---:|"]
    lines += [f"| {name} | {share:.1f} |" for name, share in summary["unhit_by_rule_pct"].items()]
    lines += [""] + table(summary["by_range"], "range m") + [""] + table(summary["by_incidence"], "incidence deg")
    text = "\n".join(lines) + "\n"
    print(text)
    atomic.write_text(args.out / "coverage.md", text)
    atomic.write_text(args.out / "coverage.json", json.dumps(summary, indent=1))
    plot(points[missed], cause, args.out / "coverage.png")
    return 0


def _spread(cause_of_missed: np.ndarray, missed: np.ndarray) -> np.ndarray:
    """Causes indexed like all points (-1 where not missed)."""
    out = np.full(missed.shape, -1)
    out[missed] = cause_of_missed
    return out


if __name__ == "__main__":
    sys.exit(main())

"""How right are the tangent-plane labels far out? Each drawn ray's incidence cosine as training
gets it, against the exact mesh's, by range and kind of surface.

    python bench/bench_normals.py --sim DIR [--scene street|square|hills] [--frames 100]
                                  [--params FILE] [--set KEY=VALUE ...] [--out DIR]

Run it in the built environment. A scene is simulated into DIR (kept when it exists with the same
settings; the quality table's 1024 columns). For every scan, hits are kept and thinned as the
ingest does (``sampling.max_range``, one per quarter-leaf cube), ``sampling.rays_per_scan`` of
them are drawn at random (the ingest draws fresh cubes first: the far share differs a little, the
estimates do not), and ``normals.ScanNormals`` gives their |cos incidence| with its hit map, as in
training. The true cosine is the ray's against the normal of the exact mesh's face nearest to the
hit (the nearest of points sampled 4 cm apart on it). A label is the projective distance times the
cosine, so the ratio estimated / true cosine is the factor by which a label overstates the
distance to the surface (1: right; a ray with no normal gets cosine 1, the projective label).
Writes OUT/normals.md and OUT/normals.json.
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
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from hessianforge_ros import atomic, metrics  # noqa: E402
from hessianforge_ros.params_file import parse_assignments  # noqa: E402
from hessianforge_ros.datasets.kitti import KittiSequence  # noqa: E402
from hessianforge_ros.normals import ScanNormals  # noqa: E402
from hessianforge_ros.profiles import load_settings  # noqa: E402
from hessianforge_ros.raycast import first_per_cube  # noqa: E402
from hessianforge_ros.sampling import pick_rays, valid_rays  # noqa: E402

RANGES = [0, 10, 20, 30, 45, 80]  # m
GT_SPACING = 0.04  # m between the points sampled on the exact mesh


def drawn_cosines(sim: Path, frames: int, cfg, seed: int = 0):
    """(hits (R,3), sensor positions (R,3), estimated |cos| (R,)) of the rays drawn from each scan."""
    sc = cfg.sampling
    normals = ScanNormals.from_config(sc)
    rng = np.random.default_rng(seed)
    seq = KittiSequence(sim)
    hits, origins, cosines = [], [], []
    for i in tqdm(range(min(frames, len(seq))), desc="normals", unit="scan"):
        frame = seq[i]
        origin = frame.pose[:3, 3]
        world = frame.points.astype(np.float64) @ frame.pose[:3, :3].T + origin
        world = world[valid_rays(world, origin, sc)]
        traced = world[first_per_cube(world, 0.25 * cfg.octree.leaf_size)]
        drawn = traced[pick_rays(len(traced), sc.rays_per_scan, rng)]
        cosines.append(normals.cosines(drawn, origin, traced))
        hits.append(drawn)
        origins.append(np.broadcast_to(origin, drawn.shape))
    return np.concatenate(hits), np.concatenate(origins), np.concatenate(cosines)


def true_cosines(gt: trimesh.Trimesh, hits: np.ndarray, origins: np.ndarray) -> np.ndarray:
    """(R,) |cos| between each ray and the normal of the exact mesh's face nearest to its hit."""
    count = int(np.ceil(gt.area / GT_SPACING**2))
    points, faces = trimesh.sample.sample_surface(gt, count, seed=3)
    _, nearest = cKDTree(points).query(hits, workers=-1)
    ray = hits - origins
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    return np.abs(np.einsum("ij,ij->i", ray, gt.face_normals[faces[nearest]]))


def summary_rows(ranges, kinds, names, estimated, truth) -> list[dict]:
    """Per kind of surface and range bin: rays, the share with no normal, the median true cosine and
    the overstatement factor (estimated / true cosine) at its 50th, 75th and 90th percentiles."""
    ratio = estimated / np.maximum(truth, 1e-6)
    rows = []
    for k, name in enumerate(names):
        for lo, hi in zip(RANGES[:-1], RANGES[1:]):
            m = (kinds == k) & (ranges >= lo) & (ranges < hi)
            if m.sum() < 20:
                continue
            p50, p75, p90 = np.percentile(ratio[m], [50, 75, 90])
            rows.append({"kind": name, "range_m": [lo, hi], "rays": int(m.sum()),
                         "no_normal_pct": 100.0 * float((estimated[m] >= 1.0).mean()),
                         "true_cos_median": float(np.median(truth[m])),
                         "over_p50": float(p50), "over_p75": float(p75), "over_p90": float(p90),
                         "over_2x_pct": 100.0 * float((ratio[m] > 2.0).mean())})
    return rows


def markdown(rows: list[dict], title: str) -> str:
    lines = [f"# {title}", "",
             "Overstatement: estimated / true |cos incidence|, the factor by which a label overstates "
             "the distance to the surface.", "",
             "| surface | range m | rays | no normal % | true cos (median) | overstatement p50 | p75 | p90 "
             "| > 2x % |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lo, hi = r["range_m"]
        lines.append(f"| {r['kind']} | {lo}-{hi} | {r['rays']} | {r['no_normal_pct']:.1f} | "
                     f"{r['true_cos_median']:.3f} | {r['over_p50']:.2f} | {r['over_p75']:.2f} | "
                     f"{r['over_p90']:.2f} | {r['over_2x_pct']:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sim", type=Path, default=Path("out/bench_normals/sim"), help="simulated scene folder")
    p.add_argument("--scene", choices=["street", "square", "hills"], default="street")
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--params", type=Path, default=REPO / "params" / "demo.yaml")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", type=Path, default=Path("out/bench_normals"))
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    from quality.rows import simulate
    from quality.scoring import surface_points
    simulate(args.sim, SimpleNamespace(scene=args.scene, frames=args.frames, seed=args.seed, noise=0.02,
                                       beams=64, columns=1024))
    cfg, profile = load_settings(args.params, overrides=parse_assignments(args.set))
    if cfg.sampling.labels != "plane":
        print("sampling.labels is not 'plane': every ray gets the projective label", file=sys.stderr)
        return 2
    started = time.perf_counter()
    hits, origins, estimated = drawn_cosines(args.sim, args.frames, cfg, args.seed)
    estimate_s = time.perf_counter() - started
    truth = true_cosines(metrics.load_mesh(args.sim / "gt_mesh.ply"), hits, origins)
    points, kind_of, names = surface_points(args.sim)
    kinds = kind_of[cKDTree(points).query(hits, workers=-1)[1]]
    rows = summary_rows(np.linalg.norm(hits - origins, axis=1), kinds, names, estimated, truth)
    text = markdown(rows, f"Incidence cosines of the drawn rays: {args.scene}, {args.frames} scans, "
                          f"{args.params.name} {' '.join(args.set)} (profile {profile})")
    print(text)
    atomic.write_text(args.out / "normals.md", text)
    atomic.write_text(args.out / "normals.json", json.dumps(
        {"scene": args.scene, "frames": args.frames, "settings": str(args.params), "overrides": args.set,
         "profile": profile, "rays": int(len(hits)), "estimate_s": estimate_s, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

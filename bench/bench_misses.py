"""Where one row of a quality table misses ground truth that another row recalls.

    python bench/bench_misses.py --out DIR [--row refine] [--rival poisson] [--spacing 0.05]

Run it in the built environment on a folder ``bench/bench_quality.py`` wrote (DIR/sim, DIR/rows/*/
mesh.ply). The region every row of DIR covers is made again, as the quality table made it, and the
ground truth inside it is sampled (``--spacing`` apart, m) with the share inside the scene's solids
(``metrics.inside_solids``). Per row: recall at 10 cm on all of it, on what no solid covers, and on
what one does (the share no ray can reach). Then the points that ``--row`` misses and ``--rival``
recalls, and the other way round, by kind of surface and by the distance to the nearest hit of
any scan: a miss with a hit within 10 cm was observed, and the map holds what it needs there.
Writes DIR/misses.md, DIR/misses.json and DIR/misses.png (a top view of both sets of points).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "bench"))

from hessianforge_ros import atomic, metrics  # noqa: E402
from hessianforge_ros.datasets.kitti import KittiSequence  # noqa: E402
from quality.scoring import crop_mesh, surface_points  # noqa: E402

THRESHOLD = 0.1  # m, the F-score's
HIT_BINS = [0.0, 0.05, 0.1, 0.2, np.inf]  # m, the nearest hit's distance


def hit_distance(sim: Path, points: np.ndarray) -> np.ndarray:
    """(N,) distance (m) from each point to the nearest hit of any scan of ``sim``."""
    seq = KittiSequence(sim)
    hits = np.concatenate([f.points.astype(np.float64) @ f.pose[:3, :3].T + f.pose[:3, 3]
                           for f in (seq[i] for i in range(len(seq)))])
    return cKDTree(hits).query(points, workers=-1)[0]


def recall_distance(mesh: trimesh.Trimesh, region, points: np.ndarray, spacing: float) -> np.ndarray:
    """(N,) distance (m) from each point to the nearest point sampled on ``mesh`` inside ``region``
    (1.5 samples per ``spacing``^2 of the mesh)."""
    cropped = crop_mesh(mesh, region)
    on_mesh = metrics.sample_mesh(cropped, int(1.5 * cropped.area / spacing**2), seed=1)
    return cKDTree(on_mesh[region.contains(on_mesh)]).query(points, workers=-1)[0]


def breakdown(only: np.ndarray, kind: np.ndarray, names: list[str], near: np.ndarray) -> list[dict]:
    """Per kind of surface: the share (% of all points) in ``only``, split by nearest-hit bin."""
    rows = []
    for i, name in enumerate(names):
        on = only & (kind == i)
        rows.append({"kind": name, "share_pct": 100.0 * float(on.mean()),
                     "by_hit_pct": [100.0 * float((on & (near >= a) & (near < b)).mean())
                                    for a, b in zip(HIT_BINS[:-1], HIT_BINS[1:])]})
    return rows


def table(rows: list[dict], title: str) -> list[str]:
    heads = [f"hit {a:g}-{b:g} m" if np.isfinite(b) else f"hit >= {a:g} m" for a, b in zip(HIT_BINS[:-1], HIT_BINS[1:])]
    out = [f"| {title} | share % | " + " | ".join(heads) + " |", "|---|---:|" + "---:|" * len(heads)]
    for r in rows:
        out.append(f"| {r['kind']} | {r['share_pct']:.2f} | " + " | ".join(f"{v:.2f}" for v in r["by_hit_pct"]) + " |")
    return out


def plot(points: np.ndarray, sets: list[tuple[str, np.ndarray]], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(sets), figsize=(9 * len(sets), 8), squeeze=False)
    rng = np.random.default_rng(0)
    backdrop = rng.random(len(points)) < min(1.0, 200_000 / max(len(points), 1))
    for ax, (title, chosen) in zip(axes[0], sets):
        ax.scatter(points[backdrop, 0], points[backdrop, 1], s=0.1, c="0.85")
        shown = ax.scatter(points[chosen, 0], points[chosen, 1], s=0.4, c=points[chosen, 2], cmap="viridis")
        fig.colorbar(shown, ax=ax, label="height (m)")
        ax.set_title(title)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.tight_layout()
    atomic.save_png(fig, path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="a folder bench_quality.py wrote")
    p.add_argument("--row", default="refine")
    p.add_argument("--rival", default="poisson")
    p.add_argument("--spacing", type=float, default=0.05, help="ground-truth sample spacing (m)")
    args = p.parse_args(argv)
    sim = args.out / "sim"
    try:
        names = [r["name"] for r in json.loads((args.out / "quality.json").read_text())["rows"]
                 if not r.get("skipped")]
    except (OSError, ValueError, KeyError) as exc:
        raise SystemExit(f"{args.out}: no readable quality.json ({exc})")
    for name in (args.row, args.rival):
        if name not in names:
            raise SystemExit(f"--row/--rival: {name!r} is not a row of {args.out} ({' '.join(names)})")
    meshes = {n: metrics.load_mesh(args.out / "rows" / n / "mesh.ply") for n in names}
    region = metrics.common_region([metrics.coverage_samples(m) for m in meshes.values()])
    gt = metrics.load_mesh(sim / "gt_mesh.ply")
    points, faces = metrics.sample_surface(gt, int(1.5 * gt.area / args.spacing**2), seed=5)
    keep = region.contains(points)
    points, faces = points[keep], faces[keep]
    hidden = metrics.inside_solids(gt, points, faces)
    print(f"{len(points)} ground-truth points in the region, {100 * hidden.mean():.2f} % inside solids", flush=True)
    near = hit_distance(sim, points)
    surf, kinds, kind_names = surface_points(sim)
    kind = kinds[cKDTree(surf).query(points, workers=-1)[1]]
    recalled = {}
    summary = {"out": str(args.out), "points": int(len(points)), "hidden_pct": 100.0 * float(hidden.mean()),
               "recall_pct": {}}
    lines = [f"# Misses: {args.row} against {args.rival} ({args.out})", "",
             f"{len(points)} ground-truth points {args.spacing} m apart in the region every row covers; "
             f"{100 * hidden.mean():.2f} % of them lie inside the scene's solids (no ray reaches them).", "",
             "| row | recall % (all) | recall % (no solid covers it) | recall % (inside solids) |",
             "|---|---:|---:|---:|"]
    for name, mesh in meshes.items():
        ok = recall_distance(mesh, region, points, args.spacing / 2) <= THRESHOLD
        recalled[name] = ok
        r = [100.0 * float(ok.mean()), 100.0 * float(ok[~hidden].mean()), 100.0 * float(ok[hidden].mean()) if hidden.any() else float("nan")]
        summary["recall_pct"][name] = r
        lines.append(f"| {name} | {r[0]:.2f} | {r[1]:.2f} | {r[2]:.2f} |")
        print(lines[-1], flush=True)
    visible = ~hidden
    only_row = visible & recalled[args.rival] & ~recalled[args.row]
    only_rival = visible & recalled[args.row] & ~recalled[args.rival]
    summary["only_row"] = breakdown(only_row, kind, kind_names, near)
    summary["only_rival"] = breakdown(only_rival, kind, kind_names, near)
    lines += ["", f"Outside solids, recalled by {args.rival} and missed by {args.row} "
              f"({100 * only_row.mean():.2f} % of the points), by kind and nearest hit:", ""]
    lines += table(summary["only_row"], "kind")
    lines += ["", f"Outside solids, recalled by {args.row} and missed by {args.rival} "
              f"({100 * only_rival.mean():.2f} % of the points):", ""]
    lines += table(summary["only_rival"], "kind")
    text = "\n".join(lines) + "\n"
    print(text)
    atomic.write_text(args.out / "misses.md", text)
    atomic.write_text(args.out / "misses.json", json.dumps(summary, indent=1))
    plot(points, [(f"missed by {args.row} only", only_row), (f"missed by {args.rival} only", only_rival)],
         args.out / "misses.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())

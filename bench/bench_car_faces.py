"""How far meshes lie from the simulated scene's cars, on the boxes' faces and near their edges.

    python bench/bench_car_faces.py --sim DIR/sim --out OUT MESH [MESH ...] [--window X0 X1 Y0 Y1]

The cars of the simulated scenes are axis-aligned boxes (body and cabin), so each mesh point
within 0.15 m of one has an exact signed distance to it (positive outside), the face it is
nearest, and the distance to that face's nearest edge. For each mesh (sampled every ~4 cm) this
prints the mean |distance| (cm) on the faces' inner parts and within 15 cm of an edge, by face
orientation (tops; faces across x; faces across y), the mean signed distance, and the mean
|distance| of the inner parts in 20 m bins of x (the drive's direction). It writes OUT/car_faces.md
and OUT/car_faces.png: the signed distance on the fronts and the tops of the cars in the window
(default: the row at y -9.6..-4.4 m, x 20..45 m, of the square), one pair of panels per mesh.
A one-off diagnostic for docs/accuracy.md; the quality bench's per-kind table scores the same
cars by the protocol.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from hessianforge_ros import atomic, metrics
from hessianforge_ros.simulation import SCENES

NEAR = 0.15  # mesh points at most this far from a box count (m)
EDGE = 0.15  # points this close to an edge of their face count as near an edge (m)
SPACING = 0.04  # mesh sampling (m)


def car_boxes(sim: Path) -> np.ndarray:
    """(B, 2, 3) bounds (m) of the scene's car boxes (each body and each cabin)."""
    scene = json.loads((sim / "scene.json").read_text())
    name = scene.get("scene", "street")
    layout, parts_of = SCENES[name]
    cars = parts_of(layout(**scene[name]))["cars"]
    return np.array([part.bounds for part in cars.split(only_watertight=False)])


def box_distance(points: np.ndarray, boxes: np.ndarray, k: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (N,) m to the union of the nearest ``k`` boxes (by centre), and the (N,3)
    per-axis excess |p - c| - half-extent of the box that gives it (its largest entry names the
    face the point is nearest; the second largest, near 0, an edge)."""
    _, idx = cKDTree(boxes.mean(axis=1)).query(points, k=min(k, len(boxes)))
    idx = idx.reshape(len(points), -1)
    best = np.full(len(points), np.inf)
    excess = np.zeros_like(points)
    for j in range(idx.shape[1]):
        b = boxes[idx[:, j]]
        q = np.abs(points - b.mean(axis=1)) - (b[:, 1] - b[:, 0]) / 2
        d = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
        closer = d < best
        best[closer], excess[closer] = d[closer], q[closer]
    return best, excess


def near_points(mesh, boxes: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points sampled on ``mesh`` within NEAR of a car box: points (N,3), signed distance (N,),
    per-axis excess (N,3)."""
    points = metrics.sample_mesh(mesh, max(1, int(mesh.area / SPACING**2)), seed=seed)
    lo, hi = boxes[:, 0].min(axis=0) - NEAR, boxes[:, 1].max(axis=0) + NEAR
    points = points[np.all((points >= lo) & (points <= hi), axis=1) & (points[:, 2] > 0.05)]
    d, q = box_distance(points, boxes)
    on = np.abs(d) < NEAR
    return points[on], d[on], q[on]


def summary(points: np.ndarray, d: np.ndarray, q: np.ndarray) -> dict:
    """Mean |distance| (cm) overall and by face orientation and x bin, mean signed distance."""
    axis = q.argmax(axis=1)
    edge = np.sort(q, axis=1)[:, 1] > -EDGE

    def cm(m: np.ndarray) -> float:
        return float(100 * np.abs(d[m]).mean()) if m.any() else float("nan")
    out = {"points": int(len(d)), "abs_cm": cm(np.ones(len(d), bool)),
           "signed_cm": float(100 * d.mean()) if len(d) else float("nan")}
    for name, a in (("top", 2), ("across_x", 0), ("across_y", 1)):
        out[name] = {"face_cm": cm((axis == a) & ~edge), "edge_cm": cm((axis == a) & edge)}
    out["face_by_x"] = {f"{x0:.0f}-{x0 + 20:.0f}": cm(~edge & (points[:, 0] >= x0) & (points[:, 0] < x0 + 20))
                        for x0 in np.arange(np.floor(points[:, 0].min() / 20) * 20, points[:, 0].max(), 20)}
    return out


def plot(panels: list, window: list[float], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    x0, x1, y0, y1 = window
    fig, axes = plt.subplots(2 * len(panels), 1, figsize=(14, 3.2 * len(panels)), squeeze=False)
    for k, (label, p, d, q) in enumerate(panels):
        inside = (p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1)
        axis = q.argmax(axis=1)
        for row, (a, (u, v), what) in enumerate(((1, (0, 2), "faces across y (x, z)"),
                                                 (2, (0, 1), "tops (x, y)"))):
            ax = axes[2 * k + row, 0]
            m = inside & (axis == a)
            sc = ax.scatter(p[m, u], p[m, v], c=100 * d[m], s=1, cmap="RdBu_r", vmin=-6, vmax=6)
            ax.set_title(f"{label}: {what}, signed distance to the car (cm, + outside)")
            ax.set_aspect("equal")
            fig.colorbar(sc, ax=ax, fraction=0.02)
    fig.tight_layout()
    atomic.save_png(fig, path, dpi=80)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("meshes", nargs="+", type=Path)
    p.add_argument("--sim", type=Path, required=True, help="the simulated scene's folder (scene.json)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--window", type=float, nargs=4, default=[20.0, 45.0, -9.6, -4.4],
                   metavar=("X0", "X1", "Y0", "Y1"), help="the cars drawn in the figure (m)")
    args = p.parse_args(argv)
    try:
        boxes = car_boxes(args.sim)
    except (OSError, ValueError, KeyError) as exc:
        raise SystemExit(f"--sim {args.sim}: no simulated scene with cars ({exc})")
    args.out.mkdir(parents=True, exist_ok=True)
    lines = ["| mesh | points | abs cm | signed cm | tops: face / edge | across x: face / edge | "
             "across y: face / edge | faces by x (20 m bins) |", "|---|---:|---:|---:|---|---|---|---|"]
    results, panels = {}, []
    for path in args.meshes:
        pts, d, q = near_points(metrics.load_mesh(path), boxes)
        s = summary(pts, d, q)
        results[str(path)] = s
        panels.append((path.parent.name, pts, d, q))
        parts = [f"{s[k]['face_cm']:.2f} / {s[k]['edge_cm']:.2f}" for k in ("top", "across_x", "across_y")]
        bins = " ".join(f"{v:.2f}" for v in s["face_by_x"].values())
        lines.append(f"| {path} | {s['points']} | {s['abs_cm']:.2f} | {s['signed_cm']:+.2f} | "
                     + " | ".join(parts) + f" | {bins} |")
        print(lines[-1], flush=True)
    atomic.write_text(args.out / "car_faces.md", "\n".join(lines) + "\n")
    atomic.write_text(args.out / "car_faces.json", json.dumps(results, indent=2) + "\n")
    plot(panels, args.window, args.out / "car_faces.png")
    print(f"wrote {args.out}/car_faces.md, .json, .png")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Meshing time per million grid cells (full map) and the cost of a local update around the sensor.

    PYTHONPATH=. python bench/bench_mesher.py [--out DIR] [--fields neural analytic]
        [--scans 4] [--max-range 20] [--train-steps 15] [--radii 5 25] [--repeats 1] [--threads 1]

Two fields over the analytic plane + box + sphere scene, both with the octree grown from the same
scans (surface samples, as the trainer allocates):

* ``neural``: the default model (V-cycle decoder 2x128, 3 levels x 8 features) trained for
  ``--train-steps`` steps per scan (Hessian term off, batch 4096: only a plausible surface is
  needed, and training is not what is timed);
* ``analytic``: the same octree, values from the scene's exact SDF instead of the decoder, which
  isolates the mesher's own cost (grid, masks, marching cubes, welding, component filter).

``Mesher.full_mesh`` is timed with the default mesher settings (0.1 m grid, 32-cell blocks);
"cells" counts every grid cell of the meshed blocks (blocks x block_cells^3), "queried" the grid
points inside allocated leaves that the field evaluated, and "query s" the part of the time spent in
``NeuralSDF.query``. ``Mesher.update`` is then timed around the middle scan origin for each
``--radii`` half-edge (the default ``mesher.local_radius`` is 25 m), on the warm cache; "assembly s"
is the share of it that re-welds the whole cached map (it grows with the map, not with the box).

Prints Markdown tables and writes DIR/mesher.json.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT)]

import numpy as np  # noqa: E402
import torch  # noqa: E402

from hessianforge_ros.simulation import analytic as scenes
from hessianforge_ros import atomic  # noqa: E402
from hessianforge_ros.config import config_from_flat  # noqa: E402
from hessianforge_ros.device import describe_device, pick_device  # noqa: E402
from hessianforge_ros.field import NeuralSDF  # noqa: E402
from hessianforge_ros.mesher import Mesher  # noqa: E402
from hessianforge_ros.ingest import scan_leaves  # noqa: E402
from hessianforge_ros.mapper import Mapper  # noqa: E402
from hessianforge_ros.sampling import SURFACE, sample_scan  # noqa: E402


class AnalyticSDF(NeuralSDF):
    """The octree of a NeuralSDF with the scene's exact signed distance in place of the decoder."""

    def forward(self, points):
        values = scenes.sdf(points.detach().cpu().numpy().astype(np.float64))
        return torch.as_tensor(values, dtype=torch.float32, device=points.device), \
            self.octree.inside(points)


class QueryTimer:
    """Wraps ``field.query`` to count the points and time spent in it."""

    def __init__(self, field: NeuralSDF):
        self.inner, self.seconds, self.points, self.inside = field.query, 0.0, 0, 0
        field.query = self

    def __call__(self, points, chunk=262144):
        start = time.perf_counter()
        sdf, inside = self.inner(points, chunk=chunk)
        if sdf.device.type == "cuda":
            torch.cuda.synchronize()
        self.seconds += time.perf_counter() - start
        self.points += int(points.shape[0])
        self.inside += int(inside.sum())
        return sdf, inside

    def reset(self):
        self.seconds, self.points, self.inside = 0.0, 0, 0


def origins(n: int) -> list[np.ndarray]:
    xs = np.linspace(-6.0, 6.0, n) if n > 1 else np.zeros(1)
    return [np.array([x, -1.0, 1.5]) for x in xs]


def build_fields(kinds, n_scans, max_range, train_steps, device) -> dict:
    cfg = config_from_flat({"trainer.batch_size": 4096, "loss.hessian_mode": "off",
                            "trainer.torch_threads": 0, "trainer.device": str(device.type)})
    rng = np.random.default_rng(0)
    scans = [(o, *scenes.scan(o, noise=0.02, rng=rng, max_range=max_range)) for o in origins(n_scans)]
    fields, info = {}, {}
    if "neural" in kinds:
        start = time.perf_counter()
        mapper = Mapper(cfg, use_odometry=False)
        for origin, noisy, _ in scans:
            mapper.integrate(noisy, origin, steps=train_steps)
        fields["neural"] = mapper.snapshot()
        info["train_s"] = time.perf_counter() - start
        info["train_steps"] = mapper.stats.steps
    if "analytic" in kinds:
        field = AnalyticSDF(cfg.octree, cfg.decoder, device)
        rng = np.random.default_rng(0)
        for origin, _, exact in scans:
            samples = sample_scan(exact, origin, cfg.sampling, rng).to(device)
            surface = samples.points[samples.kind == SURFACE]
            field.octree.allocate(surface)
            field.octree.add_support(surface)  # as training counts its samples
            field.octree.mark_hits(torch.from_numpy(exact.astype(np.float32)))  # as ingestion marks hits
            _, seen = scan_leaves(exact, origin, cfg.octree.leaf_size, cfg.sampling.surface_sigma,
                                  cfg.mesher.free_side_depth, 0.0)
            field.octree.add_seen_leaves(torch.from_numpy(seen).to(device), unique=True)
        fields["analytic"] = field
    return fields, info


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_full(field, mesher: Mesher, timer: QueryTimer, repeats: int, device) -> dict:
    blocks = mesher.blocks(field)
    mesher.mesh_blocks(field, blocks[:1])  # warm-up (first calls into torch and skimage)
    runs = []
    for _ in range(repeats):
        timer.reset()
        sync(device)
        start = time.perf_counter()
        mesh = mesher.full_mesh(field)
        runs.append((time.perf_counter() - start, timer.seconds, timer.points, timer.inside))
    seconds, query_s, points, inside = sorted(runs)[len(runs) // 2]
    cells = len(blocks) * mesher.cells ** 3
    err = np.abs(scenes.sdf(mesh.vertices)) if len(mesh.vertices) else np.zeros(1)
    return {"blocks": len(blocks), "cells": cells, "grid_points": points, "queried": inside,
            "seconds": seconds, "query_s": query_s, "s_per_mcell": seconds / (cells / 1e6),
            "faces": len(mesh.faces), "vertices": len(mesh.vertices),
            "mean_abs_sdf_m": float(err.mean())}


def time_update(field, mesher: Mesher, timer: QueryTimer, center, radius: float) -> dict:
    mesher.cfg.local_radius = radius
    blocks = mesher.blocks(field, center - radius, center + radius)
    timer.reset()
    start = time.perf_counter()
    meshed, _ = mesher.update(field, center)
    seconds = time.perf_counter() - start
    start = time.perf_counter()
    mesher.assemble()  # the whole map's mesh, which the node's updates no longer make
    assemble_s = time.perf_counter() - start
    cells = len(blocks) * mesher.cells ** 3
    return {"radius_m": radius, "blocks": len(blocks), "cells": cells, "queried": timer.inside,
            "seconds": seconds, "query_s": timer.seconds, "assemble_s": assemble_s,
            "s_per_mcell": seconds / (cells / 1e6) if cells else float("nan"),
            "faces": sum(len(f) for _, f in meshed.values())}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench"), help="output folder")
    parser.add_argument("--fields", nargs="+", default=["neural", "analytic"],
                        choices=["neural", "analytic"])
    parser.add_argument("--scans", type=int, default=4, help="scans along x in [-6, 6] m")
    parser.add_argument("--max-range", type=float, default=20.0, help="LiDAR range of the scans (m)")
    parser.add_argument("--train-steps", type=int, default=15, help="training steps per scan")
    parser.add_argument("--radii", type=float, nargs="+", default=[5.0, 25.0],
                        help="half-edges of the update boxes (m)")
    parser.add_argument("--repeats", type=int, default=1, help="full meshes timed (median)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op CPU threads")
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    args = parser.parse_args(argv)

    if args.threads:
        torch.set_num_threads(args.threads)
    device = pick_device(args.device)
    print(describe_device(device), flush=True)

    fields, info = build_fields(args.fields, args.scans, args.max_range, args.train_steps, device)
    if "train_s" in info:
        print(f"trained the neural field: {info['train_steps']} steps in {info['train_s']:.0f} s",
              flush=True)
    center = origins(args.scans)[args.scans // 2]
    full, updates = [], []
    for kind, field in fields.items():
        timer = QueryTimer(field)
        mesher = Mesher(config_from_flat({}).mesher)
        row = {"field": kind, "leaves": field.octree.num_leaves(),
               **time_full(field, mesher, timer, args.repeats, device)}
        full.append(row)
        print(f"  {kind}: full mesh {row['seconds']:.2f} s", flush=True)
        for radius in args.radii:
            updates.append({"field": kind, **time_update(field, mesher, timer, center, radius)})

    res = config_from_flat({}).mesher
    print(f"\n### Full mesh ({device_name}; grid {res.resolution} m, blocks of {res.block_cells}^3 "
          f"cells; {args.scans} scans, range {args.max_range:g} m)\n")
    print("| field | leaves | blocks | cells (M) | queried points (M) | s | query s | s per M cells "
          "| faces | mean abs SDF at vertices (cm) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in full:
        print(f"| {r['field']} | {r['leaves']} | {r['blocks']} | {r['cells'] / 1e6:.2f} | "
              f"{r['queried'] / 1e6:.3f} | {r['seconds']:.2f} | {r['query_s']:.2f} | "
              f"{r['s_per_mcell']:.3f} | {r['faces']} | {100 * r['mean_abs_sdf_m']:.2f} |")
    print(f"\n### Local update around ({', '.join(f'{c:g}' for c in center)}) m, warm cache\n")
    print("| field | half-edge m | blocks re-meshed | cells (M) | s | query s | assembly s "
          "| s per M cells | faces |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in updates:
        print(f"| {r['field']} | {r['radius_m']:g} | {r['blocks']} | {r['cells'] / 1e6:.2f} | "
              f"{r['seconds']:.2f} | {r['query_s']:.2f} | {r['assemble_s']:.2f} | "
              f"{r['s_per_mcell']:.3f} | {r['faces']} |")
    print("\n(assembly: welding and filtering the whole cached mesh, part of every update)")

    payload = {"device": str(device), "device_name": device_name, "torch": torch.__version__,
               "threads": torch.get_num_threads(),
               "mesher": {"resolution": res.resolution, "block_cells": res.block_cells,
                          "chunk_points": res.chunk_points},
               "scene": {"scans": args.scans, "max_range_m": args.max_range,
                         "train_steps_per_scan": args.train_steps, **info},
               "full_mesh": full, "update": updates}
    atomic.write_text(args.out / "mesher.json", json.dumps(payload, indent=2) + "\n")
    print(f"\nwrote {args.out / 'mesher.json'}")


if __name__ == "__main__":
    main()

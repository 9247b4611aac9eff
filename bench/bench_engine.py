"""Cost of the Hessian (biharmonic) term per training step, and the feature octree's speed and size.

    PYTHONPATH=. python bench/bench_engine.py [--out DIR] [--batch-sizes 4096 16384 65536]
        [--modes off hybrid autograd] [--hessian-fraction 0.0625 | --hessian-samples N]
        [--steps 3] [--warmup 1] [--step-budget 20] [--slow] [--threads 1]

Training steps. For every batch size and ``loss.hessian_mode`` (off, hybrid, autograd) a fresh
Python process builds the default model (V-cycle decoder, 2 hidden layers of 128, 3 levels of 8
features), feeds it two scans of the analytic plane + box + sphere scene and times ``Trainer.step``:
``--warmup`` untimed steps, then up to ``--steps`` timed ones (at least 2, fewer than ``--steps``
when one step exceeds ``--step-budget`` / ``--steps`` seconds); the median is reported. The Hessian
term gets ``loss.hessian_samples`` = ``--hessian-fraction`` of the batch (default 1/16, the default
config's 512 of 8192), or a fixed ``--hessian-samples``. Full autograd at batch 65536 takes minutes
per step on a CPU, so there it runs only with ``--slow``.

Peak memory. On CUDA: ``torch.cuda.max_memory_allocated`` during the steps minus the memory
allocated before them. On the CPU: the growth of the process's maximum resident set size
(``getrusage`` ``ru_maxrss``) from just before the first step to after the last; each
configuration has its own process, so one configuration's high-water mark cannot hide another's.

Octree. Throughput of ``FeatureOctree.interpolate`` (no gradients) on ``--query-points`` random
points inside the leaves allocated from the scene's scans, and bytes of ``memory_bytes()`` per m^2
of surface for planar patches of known area at the default leaf size 0.2 m: flat and tilted,
allocated from points on the plane only ("surface") or from a +-0.3 m band around it, as the
trainer's surface samples do ("band"). ``used`` leaves out the spare rows of the feature matrices.

Prints Markdown tables and writes DIR/engine.json.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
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
from hessianforge_ros.octree import FeatureOctree  # noqa: E402
from hessianforge_ros.sampling import SURFACE, sample_scan  # noqa: E402

SCAN_ORIGINS = [np.array([-2.0, -1.0, 1.5]), np.array([2.0, -1.0, 1.5])]
SLOW_BATCH = 65536  # full autograd from this batch size on runs on the CPU only with --slow


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def max_rss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux reports KiB


# ---------------------------------------------------------------------------- training steps
def step_worker(spec: dict) -> dict:
    """Run in a fresh process: build a trainer, time its steps, measure peak memory."""
    from hessianforge_ros.mapper import Mapper

    cfg = config_from_flat({"trainer.batch_size": spec["batch"], "loss.hessian_mode": spec["mode"],
                            "loss.hessian_samples": spec["hessian_samples"],
                            "trainer.torch_threads": spec["threads"],
                            "trainer.device": spec["device"]})
    mapper = Mapper(cfg, use_odometry=False)
    device = mapper.device
    rng = np.random.default_rng(0)
    for origin in SCAN_ORIGINS:
        noisy, _ = scenes.scan(origin, noise=0.02, rng=rng, max_range=20.0)
        mapper.ingest(noisy, origin)
    sync(device)
    rss_before = max_rss_bytes()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
        allocated_before = torch.cuda.memory_allocated()

    def timed_step() -> float:
        sync(device)
        start = time.perf_counter()
        losses = mapper.step()
        sync(device)
        if spec["mode"] != "off" and "hessian" not in losses:
            raise RuntimeError("the Hessian term was not computed (no admissible samples)")
        return time.perf_counter() - start

    warm = [timed_step() for _ in range(spec["warmup"])]
    times = []
    while len(times) < spec["steps"]:
        times.append(timed_step())
        if len(times) >= 2 and sum(times) * (1 + 1 / len(times)) > spec["budget"]:
            break  # one more step would overrun the budget
    out = {**spec, "device": str(device), "step_ms": [1e3 * t for t in times],
           "median_ms": 1e3 * float(np.median(times)), "warmup_ms": [1e3 * t for t in warm]}
    if device.type == "cuda":
        out["peak_bytes"] = int(torch.cuda.max_memory_allocated() - allocated_before)
        out["memory_method"] = "torch.cuda.max_memory_allocated - memory_allocated before the steps"
    else:
        out["peak_bytes"] = int(max_rss_bytes() - rss_before)
        out["max_rss_bytes"] = max_rss_bytes()
        out["memory_method"] = "ru_maxrss growth over the steps (fresh process)"
    return out


def run_step_config(spec: dict) -> dict:
    """One configuration in its own Python process (clean peak-memory accounting)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in [env.get("PYTHONPATH")] if p])
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)],
                          capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"worker for {spec} failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------- octree
def scene_octree(device: torch.device) -> FeatureOctree:
    """The default octree grown over the surface samples of a few scans of the analytic scene."""
    cfg = config_from_flat({})
    tree = FeatureOctree(cfg.octree, device)
    gen = torch.Generator().manual_seed(0)
    for x in (-6.0, -2.0, 2.0, 6.0):
        origin = np.array([x, -1.0, 1.5])
        _, exact = scenes.scan(origin, max_range=20.0)
        samples = sample_scan(torch.from_numpy(exact).to(device),
                              torch.tensor(origin, dtype=torch.float32, device=device),
                              cfg.sampling, gen)
        tree.allocate(samples.points[samples.kind == SURFACE])
    return tree


@torch.no_grad()
def octree_throughput(device: torch.device, n_points: int, chunk: int, repeats: int) -> dict:
    tree = scene_octree(device)
    gen = torch.Generator().manual_seed(1)
    leaves = tree.leaf_coords()
    pick = torch.randint(leaves.shape[0], (n_points,), generator=gen).to(device)
    inner = 0.001 + 0.998 * torch.rand(n_points, 3, generator=gen)  # clear of leaf faces
    points = ((leaves[pick].float() + inner.to(device))
              * tree.leaf_size).contiguous()
    assert bool(tree.inside(points).all())

    def once() -> float:
        sync(device)
        start = time.perf_counter()
        for s in range(0, n_points, chunk):
            tree.interpolate(points[s:s + chunk])
        sync(device)
        return time.perf_counter() - start

    tree.interpolate(points[:chunk])  # warm-up
    seconds = float(np.median([once() for _ in range(repeats)]))
    return {"points": n_points, "chunk": chunk, "leaves": tree.num_leaves(), "levels": tree.levels,
            "feature_dim": tree.dim, "seconds": seconds, "points_per_s": n_points / seconds}


def used_bytes(tree: FeatureOctree) -> int:
    """memory_bytes() without the feature matrices' spare (not yet allocated) rows."""
    tables = tree.leaves.nbytes() + sum(t.nbytes() for t in tree.corners)
    return tables + sum(tree.counts) * tree.dim * 4


def plane_memory(side: float, spacing: float, tilt_deg: float, band: float) -> dict:
    """Allocate a side x side m planar patch (tilted about the x and y axes by ``tilt_deg``)."""
    cfg = config_from_flat({})
    tree = FeatureOctree(cfg.octree)
    u = np.arange(0.0, side, spacing) + 0.5 * spacing
    a, b = (g.ravel() for g in np.meshgrid(u, u, indexing="ij"))
    t = np.deg2rad(tilt_deg)
    e1 = np.array([np.cos(t), 0.0, np.sin(t)])
    e2 = np.array([0.0, np.cos(t), np.sin(t)])
    e2 -= e1 * (e1 @ e2)
    e2 /= np.linalg.norm(e2)
    normal = np.cross(e1, e2)
    offsets = [0.0] if band == 0 else np.arange(-band, band + 1e-9, 0.1)  # leaf/2 apart
    origin = np.array([0.037, 0.041, 0.053])  # off the leaf grid
    for o in offsets:
        pts = origin + a[:, None] * e1 + b[:, None] * e2 + o * normal
        tree.allocate(torch.from_numpy(pts.astype(np.float32)))
    area = (len(u) * spacing) ** 2
    return {"tilt_deg": tilt_deg, "band_m": band, "area_m2": area, "leaves": tree.num_leaves(),
            "memory_bytes": tree.memory_bytes(), "used_bytes": used_bytes(tree),
            "bytes_per_m2": tree.memory_bytes() / area, "used_bytes_per_m2": used_bytes(tree) / area,
            "leaf_size": tree.leaf_size}


# ---------------------------------------------------------------------------- report
def step_table(rows: list[dict], skipped: list[dict]) -> str:
    off = {r["batch"]: r["median_ms"] for r in rows if r["mode"] == "off"}
    lines = ["| batch | Hessian mode | Hessian samples | ms/step (median) | steps timed | "
             "Hessian overhead ms | x off | peak memory MiB |",
             "|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        base = off.get(r["batch"])
        over = f"{r['median_ms'] - base:.0f}" if base is not None and r["mode"] != "off" else "-"
        ratio = f"{r['median_ms'] / base:.2f}" if base else "-"
        lines.append(f"| {r['batch']} | {r['mode']} | {r['hessian_samples'] if r['mode'] != 'off' else '-'}"
                     f" | {r['median_ms']:.0f} | {len(r['step_ms'])} | {over} | {ratio} | "
                     f"{r['peak_bytes'] / 2**20:.0f} |")
    for s in skipped:
        lines.append(f"| {s['batch']} | {s['mode']} | {s['hessian_samples']} | skipped on the CPU "
                     f"(minutes per step; run with --slow) | | | | |")
    return "\n".join(lines)


def comparison_lines(rows: list[dict]) -> list[str]:
    by = {(r["mode"], r["batch"]): r["median_ms"] for r in rows}
    out = []
    for batch in sorted({r["batch"] for r in rows}):
        if ("hybrid", batch) in by and ("autograd", batch) in by:
            h, a = by[("hybrid", batch)], by[("autograd", batch)]
            line = f"batch {batch}: hybrid {h:.0f} ms vs autograd {a:.0f} ms per step ({h / a:.2f}x)"
            if ("off", batch) in by:
                o = by[("off", batch)]
                line += (f"; Hessian term alone: hybrid {h - o:.0f} ms vs autograd {a - o:.0f} ms "
                         f"({(h - o) / max(a - o, 1e-9):.2f}x)")
            out.append(line)
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench"), help="output folder")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[4096, 16384, 65536])
    parser.add_argument("--modes", nargs="+", default=["off", "hybrid", "autograd"],
                        choices=["off", "hybrid", "autograd"])
    parser.add_argument("--hessian-fraction", type=float, default=1 / 16,
                        help="loss.hessian_samples as a fraction of the batch")
    parser.add_argument("--hessian-samples", type=int, default=None,
                        help="a fixed loss.hessian_samples instead of a fraction")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per configuration (most)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed steps first")
    parser.add_argument("--step-budget", type=float, default=20.0,
                        help="seconds of timed steps per configuration before stopping at 2 steps")
    parser.add_argument("--slow", action="store_true",
                        help="also run full autograd at batch 65536 on the CPU")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op CPU threads")
    parser.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    parser.add_argument("--query-points", type=int, default=1_000_000)
    parser.add_argument("--query-chunk", type=int, default=131072,
                        help="points per interpolate call (bounds the (N,L,8,H) corner tensor)")
    parser.add_argument("--query-repeats", type=int, default=1, help="timed passes (median)")
    parser.add_argument("--plane-side", type=float, default=40.0, help="edge of the planar patches (m)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        print(json.dumps(step_worker(json.loads(args.worker))))
        return

    if args.threads:
        torch.set_num_threads(args.threads)
    device = pick_device(args.device)
    print(describe_device(device) + "\n", flush=True)

    rows, skipped = [], []
    for batch in args.batch_sizes:
        for mode in args.modes:
            hs = args.hessian_samples or max(1, int(round(batch * args.hessian_fraction)))
            spec = {"batch": batch, "mode": mode, "hessian_samples": hs, "threads": args.threads,
                    "device": args.device, "steps": max(2, args.steps), "warmup": args.warmup,
                    "budget": args.step_budget}
            if device.type == "cpu" and mode == "autograd" and batch >= SLOW_BATCH and not args.slow:
                skipped.append(spec)
                continue
            start = time.perf_counter()
            row = run_step_config(spec)
            rows.append(row)
            print(f"  batch {batch:>6} {mode:>8}: {row['median_ms']:9.1f} ms/step, peak "
                  f"{row['peak_bytes'] / 2**20:7.1f} MiB  ({time.perf_counter() - start:.0f} s)",
                  flush=True)

    query = octree_throughput(device, args.query_points, args.query_chunk, args.query_repeats)
    planes = [plane_memory(args.plane_side, 0.05, tilt, band)
              for tilt in (0.0, 30.0) for band in (0.0, 0.3)]

    hs_note = (f"fixed {args.hessian_samples}" if args.hessian_samples
               else f"{args.hessian_fraction:g} of the batch")
    mem_note = ("torch.cuda.max_memory_allocated over the steps" if device.type == "cuda"
                else "growth of ru_maxrss over the steps, one fresh process per row")
    print(f"\n### Training step ({device_name}; V-cycle 2x128, 3 levels x 8 features; Hessian "
          f"samples {hs_note}; peak memory: {mem_note})\n")
    print(step_table(rows, skipped))
    print()
    for line in comparison_lines(rows):
        print(f"- {line}")
    print(f"\n### Octree interpolate ({device_name})\n")
    print("| points | chunk | leaves | s | points/s |\n|---:|---:|---:|---:|---:|")
    print(f"| {query['points']} | {query['chunk']} | {query['leaves']} | {query['seconds']:.3f} | "
          f"{query['points_per_s']:.3g} |")
    print(f"\n### Octree memory per m^2 of surface (leaf {planes[0]['leaf_size']} m, 3 levels x 8 "
          f"features, float32)\n")
    print("| plane | allocated from | area m^2 | leaves | bytes/m^2 (memory_bytes) | bytes/m^2 (used) |")
    print("|---|---|---:|---:|---:|---:|")
    for p in planes:
        src = "surface points" if p["band_m"] == 0 else f"+-{p['band_m']} m band"
        print(f"| tilted {p['tilt_deg']:g} deg | {src} | {p['area_m2']:.0f} | {p['leaves']} | "
              f"{p['bytes_per_m2']:.0f} | {p['used_bytes_per_m2']:.0f} |")

    payload = {"device": str(device), "device_name": device_name, "torch": torch.__version__,
               "threads": torch.get_num_threads(),
               "model": "vcycle decoder, 2 hidden layers x 128, latent 16, 3 levels x 8 features",
               "hessian_samples": hs_note, "memory_method": mem_note,
               "train_steps": rows, "skipped": skipped, "comparison": comparison_lines(rows),
               "octree_interpolate": query, "octree_memory": planes}
    atomic.write_text(args.out / "engine.json", json.dumps(payload, indent=2) + "\n")
    print(f"\nwrote {args.out / 'engine.json'}")


if __name__ == "__main__":
    main()

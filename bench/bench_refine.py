"""Time the test-time mesh refinement per iteration on noisy terrain grids of given face counts.

    python bench/bench_refine.py [--out DIR] [--sizes 100000 1000000] [--iterations 3]

For each size, device (the CPU, and CUDA when torch sees a GPU) and mode (plain, and
feature-preserving), the refinement runs once with 1 and once with 1 + N iterations; the
difference over N is the time per iteration, and what the 1-iteration run took beyond one
iteration is the set-up (transfer to the device, edge topology, the first Laplacian, the copy
back). Prints a table and writes DIR/refine.json.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from hessianforge_ros import atomic
from hessianforge_ros.config import RefineConfig
from hessianforge_ros.refine import refine_mesh


def terrain(faces: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A square grid of about ``faces`` triangles, 5 cm cells, gently rolling with 1 cm noise.

    Returns ``(V, 3)`` float64 vertices (m) and ``(F, 3)`` int64 faces.
    """
    n = int(round(np.sqrt(faces / 2))) + 1
    u = np.arange(n) * 0.05
    x, y = np.meshgrid(u, u, indexing="ij")
    z = 0.2 * np.sin(x / 3.0) * np.cos(y / 2.0)
    z += np.random.default_rng(seed).normal(0.0, 0.01, z.shape)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    return np.c_[x.ravel(), y.ravel(), z.ravel()], np.r_[np.c_[a, b, c], np.c_[a, c, d]]


def timed_run(vertices: np.ndarray, faces: np.ndarray, cfg: RefineConfig) -> float:
    """Wall time (s) of one refinement, input and output on the host."""
    start = time.perf_counter()
    refine_mesh(vertices, faces, cfg)
    return time.perf_counter() - start


def measure(vertices, faces, device: str, features: bool, iterations: int) -> dict:
    """Set-up and per-iteration time (s) of one device and mode."""
    def cfg(n):
        return RefineConfig(iterations=n, tolerance=0.0, feature_preserving=features,
                            device=device)

    one = timed_run(vertices, faces, cfg(1))
    more = timed_run(vertices, faces, cfg(1 + iterations))
    per_iteration = (more - one) / iterations
    return {"device": device, "mode": "features" if features else "plain", "faces": len(faces),
            "vertices": len(vertices), "setup_s": max(one - per_iteration, 0.0),
            "per_iteration_s": per_iteration}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench"), help="output folder")
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000],
                        help="face counts of the test meshes")
    parser.add_argument("--iterations", type=int, default=3, help="iterations timed per run")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op CPU threads (0 leaves torch's default)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    if "cuda" in devices:  # first use pays for the CUDA context and kernel loading
        refine_mesh(*terrain(2_000), RefineConfig(iterations=2, device="cuda"))

    rows = []
    print(f"{'device':>6} {'mode':>8} {'faces':>9} {'vertices':>9} {'setup s':>8} "
          f"{'ms/iter':>9}")
    for size in args.sizes:
        vertices, faces = terrain(size)
        for device in devices:
            for features in (False, True):
                row = measure(vertices, faces, device, features, args.iterations)
                rows.append(row)
                print(f"{row['device']:>6} {row['mode']:>8} {row['faces']:>9} "
                      f"{row['vertices']:>9} {row['setup_s']:>8.3f} "
                      f"{1e3 * row['per_iteration_s']:>9.1f}", flush=True)

    payload = {"torch": torch.__version__, "threads": torch.get_num_threads(),
               "iterations_timed": args.iterations,
               "cuda_device": torch.cuda.get_device_name() if "cuda" in devices else None,
               "results": rows}
    atomic.write_text(args.out / "refine.json", json.dumps(payload, indent=2) + "\n")
    print(f"wrote {args.out / 'refine.json'}")


if __name__ == "__main__":
    main()

"""Does swapping regions to disk and back cost mesh quality?

    python bench/bench_submaps.py [--km 1] [--steps 4] [--out DIR]

Run it in the built environment. The street of ``bench_memory.py`` is driven out and back (the
way back re-enters every region swapped out on the way out) with ground-truth poses (so that
odometry drift does not mix in), mapped twice with the same settings (the ``cpu`` profile,
``--steps`` a scan): once with ``submaps.keep_radius`` at its least (the sensor's reach plus half
a region: as many swaps as the drive allows), once with the whole map in memory. Both meshes are
scored against the street's exact mesh where the scans observed it (``metrics.observed_part``),
F-score at 10 cm; with the peak resident memory and the time of each run (each its own process).

Writes DIR/submaps.json and DIR/submaps.md (atomically) and prints the table.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench_memory import drive, rss_mb  # noqa: E402
from hessianforge_ros import atomic, metrics  # noqa: E402
from hessianforge_ros.config import config_from_flat  # noqa: E402
from hessianforge_ros.profiles import PROFILES  # noqa: E402
from hessianforge_ros.simulation import make_scene  # noqa: E402
from hessianforge_ros.simulation.street import StreetConfig  # noqa: E402

ROWS = {"swapped": {"submaps.keep_radius": 1.0}, "in memory": {"submaps.keep_radius": 0.0}}


def run_one(name: str, km: float, steps: int, seed: int, out: Path) -> dict:
    """One mapping run (in this process): its mesh to OUT/NAME.ply, figures to OUT/NAME.json."""
    from hessianforge_ros.pipeline import map_sequence

    _, count, sweep = drive(km, seed)
    cfg = config_from_flat({**PROFILES["cpu"], "trainer.steps_per_scan": steps, "trainer.final_steps": 0,
                            **ROWS[name]})
    hits = []

    def keep_hits(mapper, s):
        if int(round(s.stamp * 10)) % 5 == 0:  # every 5th scan, every 8th hit: the observed part
            hits.append(s.points[::8] @ s.gt_pose[:3, :3].T + s.gt_pose[:3, 3])

    started = time.perf_counter()
    result = map_sequence(cfg, (sweep(k) for k in range(count)), total=count, poses="gt",
                          final_steps=0, on_scan=keep_hits, source="bench drive")
    seconds = time.perf_counter() - started
    atomic.export_mesh(result.mesh, out / f"{name}.ply")
    np.save(out / "hits.npy", np.concatenate(hits))
    figures = {"seconds": seconds, "peak_rss_mb": rss_mb(os.getpid(), "VmHWM"),
               "scans": count, **result.mapper.regions()}
    atomic.write_text(out / f"{name}.json", json.dumps(figures))
    return figures


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--km", type=float, default=1.0, help="length of the drive, out and back (km)")
    parser.add_argument("--steps", type=int, default=4, help="training steps a scan")
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path("out/bench_submaps"))
    parser.add_argument("--one", choices=list(ROWS), help=argparse.SUPPRESS)  # a run of its own
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.one:
        run_one(args.one, args.km, args.steps, args.seed, args.out)
        return 0
    for name in ROWS:
        print(f"{name}: mapping ...", flush=True)
        subprocess.run([sys.executable, __file__, "--one", name, "--km", str(args.km), "--steps",
                        str(args.steps), "--seed", str(args.seed), "--out", str(args.out)], check=True)
    street = make_scene("street", StreetConfig(length=500.0 * args.km + 60.0, seed=args.seed,
                                               pole_spacing=(4.0, 8.0), tree_spacing=(4.0, 8.0),
                                               car_gap=(0.5, 3.0), building_length=(4.0, 8.0)))
    gt = metrics.observed_part(street, np.load(args.out / "hits.npy"), samples=4_000_000)
    ecfg = metrics.EvalConfig(threshold=0.1, samples=4_000_000)
    rows = {}
    for name in ROWS:
        m = metrics.evaluate_mesh(metrics.load_mesh(args.out / f"{name}.ply"), gt, ecfg)
        rows[name] = {**json.loads((args.out / f"{name}.json").read_text()), **m.to_dict()}
    lines = [f"# Sub-maps on a {args.km:g} km drive out and back (ground-truth poses, cpu profile, "
             f"{args.steps} steps a scan)", "",
             "| map | regions swapped out / in | acc. cm | comp. cm | prec. % | rec. % | F % | peak MB | s |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in rows.items():
        lines.append(f"| {name} | {r['swaps_out']} / {r['swaps_in']} | {r['accuracy_cm']:.2f} | "
                     f"{r['completeness_cm']:.2f} | {r['precision']:.1f} | {r['recall']:.1f} | "
                     f"{r['f_score']:.1f} | {r['peak_rss_mb']:.0f} | {r['seconds']:.0f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    atomic.write_text(args.out / "submaps.md", text)
    atomic.write_text(args.out / "submaps.json", json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Reconstruction quality of the mapper's ablations and of classical baselines on one simulated scene.

    python bench/bench_quality.py --out out/bench [--scene street|square|hills] [--frames 100] [--seed 0] [--noise 0.02]
                                  [--beams 64] [--columns 2048] [--steps N] [--params FILE]
                                  [--cpu-small] [--set KEY=VALUE ...] [--rows plain vcycle hessian refine tsdf poisson]
                                  [--reuse ROW ...] [--jobs N]

One seeded scene (``--scene``: the street, a wide square, a hilly road; ``simulate --scene``) is
simulated into OUT/sim (kept when it exists with the same settings). Every
learned row runs the offline mapper (``tools/map.py``) with ground-truth poses, each row in a process
of its own (``--jobs`` of them at once):

1. ``plain``   one plain MLP decoder, no Hessian loss, no refinement
2. ``vcycle``  multi-scale V-cycle decoder, no Hessian loss, no refinement
3. ``hessian`` + the hybrid Hessian (biharmonic) loss
4. ``refine``  + the test-time mesh refinement (the full method)

and two classical baselines:

5. ``tsdf``    ray-based TSDF fusion at the mesher's voxel size, written with numpy in this file
               (projective truncated SDF along each LiDAR ray, weighted averages in a sparse voxel
               hash, marching cubes from scikit-image), i.e. VDBFusion's integration of LiDAR
               rays; Open3D's TSDF integrator takes pinhole depth images only, which would mean
               re-projecting each 360 degree scan into virtual cameras (and resampling its rays)
6. ``poisson`` screened Poisson reconstruction, only when ``import open3d`` works, with inputs of
               its own whatever the mapper's settings (``quality.baselines.POISSON``)

Every mesh is scored against OUT/sim/gt_mesh.ply with ``metrics.evaluate_mesh`` (F-score threshold
0.1 m) inside the region that all predictions cover (``metrics.common_region``), so that parts of
the street no scan saw do not dominate completeness, ``--jobs`` meshes at once in worker processes.
The ground truth there leaves out what lies inside the scene's solids (``metrics.inside_solids``:
the ground under cars and buildings, a car's body under its cabin), which no ray reaches.
Smoothness is the mean absolute curvature of the mesh at vertices where the ground truth is planar.
Off GT is the area of each whole mesh, in the region or not, farther than 0.1 m from the ground
truth: surface where there is none, which the region's precision sees only inside the region.
The whole mesh is also scored as a user gets it, against no other method's cover: its precision
(the share of it within 0.1 m of the ground truth, wherever it lies: 100 % less Off GT's share)
and its recall of the *observed* ground truth (inside the 0.25 m voxels that hold a hit of the
scans, the hidden part left out), and the F of the two (``F whole``).
Writes OUT/quality.md, OUT/quality.json and OUT/quality.png (meshes side by side, coloured by
their distance to the ground truth).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import trimesh
from scipy.spatial import cKDTree

from hessianforge_ros import atomic, metrics
from hessianforge_ros.params_file import parse_assignments
from hessianforge_ros.profiles import load_settings
from quality.baselines import TSDF_NOTE
from quality.report import comparisons, fmt, json_safe, markdown, surface_table, table
from quality.rows import (CPU_SMALL, ORDER, ROWS, PeakRSS, load_row_mesh, make_rows, overrides,
                          previous_rows, refine_row, run_settings, simulate)
from quality.scoring import (evaluate_rows, observed_region, observed_rows, off_surface, region_samples,
                             surface_points, harmonic_f)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("out/bench"), help="output folder")
    p.add_argument("--scene", choices=["street", "square", "hills"], default="street",
                   help="the simulated scene (simulate --scene)")
    p.add_argument("--frames", type=int, default=100, help="scans of the simulated scene")
    p.add_argument("--seed", type=int, default=0, help="street and noise seed")
    p.add_argument("--noise", type=float, default=0.02, help="range noise std (m)")
    p.add_argument("--beams", type=int, default=64, help="LiDAR beams")
    p.add_argument("--columns", type=int, default=2048, help="firings per revolution")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps per scan (default: params)")
    p.add_argument("--params", type=Path, default=Path("params/default.yaml"), help="params YAML")
    p.add_argument("--cpu-small", action="store_true",
                   help="narrow MLPs, few rays and small batches (quick checks on a CPU): "
                        + " ".join(CPU_SMALL))
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a setting over the params file, for every row that reads it (repeatable; "
                        "e.g. octree.interpolation=smootherstep, trainer.seed=1)")
    p.add_argument("--rows", nargs="+", default=ORDER, metavar="ROW",
                   help=f"subset of rows, by name or number 1-6: {' '.join(ORDER)}")
    p.add_argument("--reuse", nargs="*", default=[], metavar="ROW",
                   help="rows (names or numbers) whose mesh, time and memory are taken from the "
                        "previous run in --out instead of being recomputed (e.g. keep the baselines "
                        "while changing the method); needs the same simulation settings")
    p.add_argument("--jobs", type=int, default=1,
                   help="rows computed (then evaluated) at once, each in its own process (one "
                        "core each at trainer.torch_threads 1); row times then include the sharing")
    p.add_argument("--eval-samples", type=int, default=1_000_000,
                   help="points sampled on each mesh and on the ground truth for the metrics")
    return p.parse_args(argv)


def _select_rows(items) -> list[str]:
    chosen = set()
    for item in items:
        for part in str(item).split(","):
            part = part.strip()
            if not part:
                continue
            if part.isdigit() and 1 <= int(part) <= len(ORDER):
                chosen.add(ORDER[int(part) - 1])
            elif part in ROWS:
                chosen.add(part)
            else:
                raise SystemExit(f"--rows: unknown row {part!r}; choose from {ORDER} or 1-{len(ORDER)}")
    return [n for n in ORDER if n in chosen]


def main(argv=None) -> int:
    args = parse_args(argv)
    names = _select_rows(args.rows)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    sim_dir = out / "sim"
    t_start = time.perf_counter()
    t0 = time.perf_counter()
    simulated = simulate(sim_dir, args)
    sim_s = time.perf_counter() - t0

    cfg, _ = load_settings(args.params, overrides=parse_assignments(overrides(args)))  # as map reads it
    gt = metrics.load_mesh(sim_dir / "gt_mesh.ply")
    print(f"TSDF row: {TSDF_NOTE}")

    reuse = [n for n in (_select_rows(args.reuse) if args.reuse else []) if n in names]
    previous = previous_rows(out, reuse, simulated, run_settings(args, cfg))
    rows = {n: {"name": n, "label": ROWS[n], "index": ORDER.index(n) + 1} for n in names}
    for name in previous:
        rows[name].update({k: previous[name].get(k) for k in ("time_s", "peak_mb", "rss_start_mb", "info", "faces")},
                          reused=True)
        print(f"row {name}: reused from the previous run ({rows[name]['faces']} faces)")
    if "poisson" in names and "poisson" not in previous:
        try:
            import open3d  # noqa: F401
        except ImportError as exc:
            rows["poisson"].update(skipped=True, reason=f"open3d cannot be imported ({exc}); it is "
                                                        "in requirements-bench.txt, which make bench-quality installs")
            print(f"row poisson: skipped: {rows['poisson']['reason']}")
    # row 4 refines row 3's mesh; without row 3 in this run it trains its own field
    alone = "hessian" not in names
    todo = [n for n in names if n not in previous and not rows[n].get("skipped")
            and (n != "refine" or alone)]
    for name, result in make_rows(todo, sim_dir, out, args, cfg).items():
        rows[name].update(result)
    meshes: dict[str, trimesh.Trimesh] = {}
    for name in names:
        row = rows[name]
        if name == "refine" and name not in todo and name not in previous:
            if "hessian" not in meshes:
                row.update(skipped=True, reason="row 3, whose mesh it refines, has no mesh")
                continue
            print(f"\n=== row {row['index']}: {row['label']} ===", flush=True)
            t0 = time.perf_counter()
            with PeakRSS() as mem:
                mesh, info = refine_row(meshes["hessian"], cfg, out / "rows" / name, rows["hessian"])
            row.update(time_s=time.perf_counter() - t0, peak_mb=mem.peak_mb, info=info,
                       faces=int(len(mesh.faces)))
        elif row.get("skipped"):
            continue
        else:
            mesh = load_row_mesh(out / "rows" / name)
        if len(mesh.faces) == 0:
            row.update(skipped=True, reason="empty mesh")
            print(f"row {name}: empty mesh")
            continue
        meshes[name] = mesh

    if not meshes:
        print("no mesh to evaluate", file=sys.stderr)
        return 1

    # common region over the predictions
    t0 = time.perf_counter()
    samples = {n: metrics.coverage_samples(m) for n, m in meshes.items()}
    region = metrics.common_region(list(samples.values()))
    print(f"\ncommon region: {len(region.codes)} voxels of {region.voxel} m "
          f"(~{len(region.codes) * region.voxel**2:.0f} m^2 of surface)")
    ecfg = metrics.EvalConfig(threshold=0.1, samples=args.eval_samples, gt_samples=args.eval_samples)
    gt_points, hidden_pct = region_samples(gt, region, ecfg.down_sample, seed=ecfg.seed + 1)
    print(f"ground truth: {len(gt_points)} points sampled inside the region ({hidden_pct:.1f} % of "
          "them, inside the scene's solids, left out)", flush=True)
    gt_tree = cKDTree(gt_points)  # for the error figure, built once
    panels = []
    surfaces = surface_points(sim_dir)
    for name, result in evaluate_rows(meshes, gt, gt_points, region, ecfg, args, surfaces).items():
        row = rows[name]
        if "reason" in result:
            row.update(skipped=True, reason=f"evaluation failed: {result['reason']}")
            print(f"row {name}: {row['reason']}")
            continue
        row.update(result)
        pts = samples[name][region.contains(samples[name])]
        err, _ = gt_tree.query(pts, k=1, workers=-1)
        panels.append((row["label"], pts, err))
    scored = {n: meshes[n] for n in meshes if not rows[n].get("skipped")}
    for name, result in (off_surface(scored, gt, ecfg) if scored else {}).items():
        rows[name].update(result)
    observed = observed_region(sim_dir, args.frames)
    print(f"observed region: {len(observed.codes)} voxels holding a hit "
          f"(~{len(observed.codes) * observed.voxel**2:.0f} m^2 of surface)", flush=True)
    seen, observed_hidden_pct = observed_rows(scored, gt, observed, ecfg, args) if scored else ({}, 0.0)
    for name, result in seen.items():
        row = rows[name]
        row.update(result, whole_precision=100.0 - row["off_gt_pct"])
        row["whole_f"] = harmonic_f(row["whole_precision"], row["observed_recall"])
        row["observed_f"] = harmonic_f(row["observed_precision"], row["observed_recall"])
    eval_s = time.perf_counter() - t0

    ordered = [rows[n] for n in names]
    text = table(ordered)
    comps = comparisons({n: r for n, r in rows.items() if not r.get("skipped")})
    lines = []
    for c in comps:
        lines.append(f"- {c['what']}: {fmt(c['before'], 4)} -> {fmt(c['after'], 4)}: {c['verdict']}")
    for r in ordered:
        health = (r.get("info") or {}).get("training")
        if health:
            lines.append(f"- row {r['index']} ({r['label']}) training, from scan {health['from_scan']}: "
                         f"largest per-scan BCE {health['bce_max']:.3f} (scan {health['bce_max_scan']}), "
                         f"largest gradient norm before clipping {fmt(health['grad_norm_max'], 3)}")
    lines += [f"- row {r['index']} ({r['label']}): peak GPU memory {r['info']['peak_gpu_mb']:.0f} MB "
              "(the table's column is resident memory)"
              for r in ordered if (r.get("info") or {}).get("peak_gpu_mb") is not None]
    skipped = [f"- row {r['index']} ({r['label']}) skipped: {r['reason']}" for r in ordered if r.get("skipped")]
    skipped += [f"- row {r['index']} ({r['label']}): mesh, time and memory reused from an earlier run "
                "(`--reuse`)" for r in ordered if r.get("reused")]
    total_s = time.perf_counter() - t_start

    surface_text = surface_table(ordered)
    print("\n" + text)
    if surface_text:
        print("\nper kind of surface (share of the GT points), accuracy cm / recall %:\n" + surface_text)
    print("\n".join(lines))
    for s in skipped:
        print(s)
    print(f"\nsimulation {sim_s:.1f} s ({'new' if simulated else 'kept'}), evaluation {eval_s:.1f} s, "
          f"total {total_s:.1f} s")

    settings = {"frames": args.frames, "seed": args.seed, "noise_m": args.noise, "beams": args.beams,
                "columns": args.columns, **run_settings(args, cfg),
                "cpu_small_overrides": CPU_SMALL if args.cpu_small else [], "eval": ecfg.to_dict(),
                "common_region_voxel_m": region.voxel, "common_region_voxels": int(len(region.codes)),
                "gt_hidden_pct": hidden_pct, "observed_region_voxels": int(len(observed.codes)),
                "observed_gt_hidden_pct": observed_hidden_pct}
    md = markdown(args, cfg.mesher.resolution, region, hidden_pct, ecfg, text, lines + skipped, surface_text,
                  (sim_s, eval_s, total_s))
    result = {"settings": settings, "rows": [json_safe(r) for r in ordered],
              "comparisons": json_safe(comps),
              "timing": {"simulation_s": sim_s, "evaluation_s": eval_s, "total_s": total_s}}
    atomic.write_text(out / "quality.md", md)
    atomic.write_text(out / "quality.json", json.dumps(json_safe(result), indent=2) + "\n")
    if panels:
        metrics.render_meshes_side_by_side(panels, out / "quality.png", max_error=0.1,
                                           title="distance to ground truth (common region)")
    print(f"wrote {out / 'quality.md'}, {out / 'quality.json'}" + (f", {out / 'quality.png'}" if panels else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())

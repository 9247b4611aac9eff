"""Does the Hessian term buy accuracy beyond seed spread? The V-cycle row against the + Hessian row of
``bench_quality`` over training seeds, for each corner interpolation.

    python bench/bench_prior.py [--scene street|square|hills] [--seeds 0 1 2]
                                [--variants trilinear smoothstep smootherstep bspline2 bspline3]
                                [--params FILE]
                                [--frames 100] [--columns 1024] [--set KEY=VALUE ...] [--out DIR]

Run it in the built environment. One scene is simulated into OUT/sim (``bench_quality``'s
simulation, kept when it exists with the same settings); then, for each variant and each seed
(``trainer.seed``: the network's initialisation and every draw of the training), ``bench_quality``
runs its rows 2 (V-cycle decoder, no Hessian term) and 3 (+ the Hessian term) into
OUT/VARIANT/sSEED, both scored inside the region the two meshes cover. A run whose quality.json
exists is read back instead of being made again. The variants:

- ``trilinear``: the paper's corner weights (the octree's default);
- ``smoothstep``: 3t^2 - 2t^3 per axis, C1 across node faces (the Laplacian still jumps there, so
  the biharmonic's stencils stay inside one leaf, ``loss.fd_within_cell``);
- ``smootherstep``: 6t^5 - 15t^4 + 10t^3, C2 (the Laplacian is continuous across faces, so the
  stencils may cross them: ``loss.fd_within_cell=false``);
- ``bspline2``: a quadratic B-spline over the 3 node centres around a point per axis (27 features
  a point and level), C1 with a slope across faces (stencils inside one leaf);
- ``bspline3``: a cubic B-spline over 4 corners per axis (64), C2 (stencils may cross faces).

The Hessian row *gains beyond seed spread* when it lowers Chamfer-L1 on every seed and its mean gain
exceeds the V-cycle row's seed-to-seed standard deviation. Writes OUT/prior.md, OUT/prior.json and
OUT/prior.png (Chamfer-L1 of both rows per variant, one dot per seed).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from hessianforge_ros import atomic  # noqa: E402

VARIANTS = {
    "trilinear": ["octree.interpolation=trilinear"],
    "smoothstep": ["octree.interpolation=smoothstep"],
    "smootherstep": ["octree.interpolation=smootherstep", "loss.fd_within_cell=false"],
    "bspline2": ["octree.interpolation=bspline2"],
    "bspline3": ["octree.interpolation=bspline3", "loss.fd_within_cell=false"],
}
ROWS = ("vcycle", "hessian")
METRICS = ("chamfer_l1_m", "accuracy_cm", "completeness_cm", "f_score", "smoothness")


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scene", choices=["street", "square", "hills"], default="street")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="trainer.seed values")
    p.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    p.add_argument("--params", type=Path, default=Path("params/demo.yaml"), help="params YAML")
    p.add_argument("--frames", type=int, default=100)
    p.add_argument("--columns", type=int, default=1024)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a setting for every run, over the params file and the variant's")
    p.add_argument("--jobs", type=int, default=2, help="bench_quality --jobs")
    p.add_argument("--out", type=Path, default=Path("out/bench_prior"))
    return p.parse_args(argv)


def run_dir(out: Path, variant: str, seed: int) -> Path:
    return out / variant / f"s{seed}"


def run_sets(args, variant: str, seed: int) -> list[str]:
    """The KEY=VALUE settings of one variant and seed (over the params file)."""
    return VARIANTS[variant] + args.set + [f"trainer.seed={seed}"]


def quality_argv(args, variant: str, seed: int) -> list[str]:
    """``bench_quality``'s command line for one variant and seed."""
    argv = ["--scene", args.scene, "--frames", str(args.frames), "--columns", str(args.columns),
            "--params", str(args.params), "--jobs", str(args.jobs), "--rows", *ROWS,
            "--out", str(run_dir(args.out, variant, seed))]
    for item in run_sets(args, variant, seed):
        argv += ["--set", item]
    return argv


def read_rows(path: Path, args, variant: str, seed: int) -> dict[str, dict]:
    """{row name: its metrics} of one bench_quality run's quality.json; refused (SystemExit) when
    that run resolved other settings than this variant and seed do."""
    from hessianforge_ros.params_file import parse_assignments
    from hessianforge_ros.profiles import load_settings
    from quality.rows import resolved
    result = json.loads(path.read_text())
    cfg, _ = load_settings(args.params, overrides=parse_assignments(run_sets(args, variant, seed)))
    settings = result["settings"]
    wanted = {"frames": args.frames, "columns": args.columns, "config": resolved(cfg)}
    differ = [k for k, v in wanted.items() if settings.get(k) != v]
    if differ:
        raise SystemExit(f"{path}: made with other settings ({', '.join(differ)}); remove its folder "
                         "to make it again")
    return {r["name"]: {m: r.get(m) for m in METRICS} for r in result["rows"]
            if r["name"] in ROWS and not r.get("skipped")}


def spread(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for one value)."""
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else 0.0)


def summarise(runs: dict[str, dict[int, dict]]) -> dict[str, dict]:
    """Per variant: each metric's mean and std per row over the seeds, the paired Chamfer-L1
    differences (hessian - vcycle, m) and the verdict."""
    summary = {}
    for variant, by_seed in runs.items():
        seeds = sorted(s for s, rows in by_seed.items() if set(ROWS) <= set(rows))
        if not seeds:
            continue
        entry = {"seeds": seeds, "rows": {}}
        for row in ROWS:
            entry["rows"][row] = {m: spread([by_seed[s][row][m] for s in seeds]) for m in METRICS}
        diffs = [by_seed[s]["hessian"]["chamfer_l1_m"] - by_seed[s]["vcycle"]["chamfer_l1_m"] for s in seeds]
        gain, _ = spread([-d for d in diffs])
        noise = entry["rows"]["vcycle"]["chamfer_l1_m"][1]
        entry.update(chamfer_differences=diffs, mean_gain=gain, vcycle_seed_std=noise,
                     beyond_spread=len(seeds) > 1 and all(d < 0 for d in diffs) and gain > noise)
        summary[variant] = entry
    return summary


def markdown(args, summary: dict) -> str:
    def pm(pair, scale=1.0, digits=4):
        mean, std = pair
        return f"{scale * mean:.{digits}f} ± {scale * std:.{digits}f}"

    lines = [f"# The Hessian term over seeds: {args.scene}", "",
             f"`bench/bench_prior.py --scene {args.scene}`: {args.frames} scans (64 x {args.columns}), "
             f"params `{args.params}`" + "".join(f", `--set {s}`" for s in args.set)
             + "; rows 2 (V-cycle) and 3 (+ Hessian) of bench_quality, mean ± std over the seeds.", "",
             "| interpolation | seeds | row | C-L1 m | acc. cm | comp. cm | F % | smooth. 1/m |",
             "|---|---:|---|---:|---:|---:|---:|---:|"]
    for variant, entry in summary.items():
        for row in ROWS:
            r = entry["rows"][row]
            lines.append(f"| {variant} | {len(entry['seeds'])} | {row} | {pm(r['chamfer_l1_m'])} | "
                         f"{pm(r['accuracy_cm'], 1, 2)} | {pm(r['completeness_cm'], 1, 2)} | "
                         f"{pm(r['f_score'], 1, 1)} | {pm(r['smoothness'], 1, 2)} |")
    lines += ["", "| interpolation | C-L1 hessian - vcycle per seed (m) | mean gain (m) | V-cycle seed std (m) "
              "| gain beyond seed spread |", "|---|---|---:|---:|---|"]
    for variant, entry in summary.items():
        diffs = ", ".join(f"{d:+.4f}" for d in entry["chamfer_differences"])
        lines.append(f"| {variant} | {diffs} | {entry['mean_gain']:.4f} | {entry['vcycle_seed_std']:.4f} | "
                     f"{'yes' if entry['beyond_spread'] else 'no'} |")
    return "\n".join(lines) + "\n"


def render(runs: dict, summary: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(summary), 3.6))
    for i, (variant, entry) in enumerate(summary.items()):
        for j, (row, colour) in enumerate(zip(ROWS, ("tab:blue", "tab:orange"))):
            x = i + (j - 0.5) * 0.3
            values = [runs[variant][s][row]["chamfer_l1_m"] for s in entry["seeds"]]
            ax.scatter([x] * len(values), values, color=colour, s=18, label=row if i == 0 else None)
            ax.hlines(statistics.fmean(values), x - 0.1, x + 0.1, color=colour)
    ax.set_xticks(range(len(summary)), list(summary))
    ax.set_ylabel("Chamfer-L1 (m)")
    ax.set_title(f"{path.parent.name}: V-cycle vs + Hessian,\none dot per seed", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    atomic.save_png(fig, path, dpi=120)


def main(argv=None) -> int:
    import bench_quality
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    runs: dict[str, dict[int, dict]] = {}
    for variant in args.variants:
        for seed in args.seeds:
            folder = run_dir(args.out, variant, seed)
            if not (folder / "quality.json").exists():
                folder.mkdir(parents=True, exist_ok=True)
                if not (folder / "sim").exists():  # one simulation for every run
                    (args.out / "sim").mkdir(exist_ok=True)
                    (folder / "sim").symlink_to(Path("..") / ".." / "sim", target_is_directory=True)
                print(f"=== {variant}, seed {seed} ===", flush=True)
                if bench_quality.main(quality_argv(args, variant, seed)) != 0:
                    print(f"{variant}, seed {seed}: bench_quality failed", file=sys.stderr)
                    continue
            runs.setdefault(variant, {})[seed] = read_rows(folder / "quality.json", args, variant, seed)
    summary = summarise(runs)
    if not summary:
        print("no run finished", file=sys.stderr)
        return 1
    text = markdown(args, summary)
    print("\n" + text)
    atomic.write_text(args.out / "prior.md", text)
    atomic.write_text(args.out / "prior.json", json.dumps({"summary": summary, "runs": runs}, indent=2) + "\n")
    render(runs, summary, args.out / "prior.png")
    print(f"wrote {args.out / 'prior.md'}, {args.out / 'prior.json'}, {args.out / 'prior.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The report: the tables, the comparisons with their verdicts, and JSON-safe values.
"""
from __future__ import annotations

import math
import numbers

import numpy as np

from .rows import ABLATION, AIM_F_MARGIN, BASELINE_SETTINGS, ROWS


COLUMNS = [("accuracy_cm", "Acc. (cm)", 2), ("completeness_cm", "Comp. (cm)", 2),
           ("chamfer_l1_m", "Chamfer-L1 (m)", 4), ("precision", "Prec. (%)", 1),
           ("recall", "Rec. (%)", 1), ("f_score", "F (%)", 1),
           ("smoothness", "Smooth. (1/m)", 3), ("off_gt_m2", "Off GT (m²)", 0),
           ("whole_precision", "Whole prec. (%)", 1), ("observed_recall", "Obs. rec. (%)", 1),
           ("whole_f", "F whole (%)", 1), ("observed_f", "F obs. (%)", 1), ("time_s", "Time (s)", 1),
           ("peak_mb", "Peak mem (MB)", 0)]


def finite(value) -> bool:
    return isinstance(value, numbers.Real) and math.isfinite(value)


def fmt(value, digits):
    if not finite(value):
        return "n/a"
    return f"{value:.{digits}f}"


def table(rows: list[dict]) -> str:
    head = "| # | Method | " + " | ".join(c[1] for c in COLUMNS) + " |"
    sep = "|---|---|" + "---:|" * len(COLUMNS)
    lines = [head, sep]
    for r in rows:
        if r.get("skipped"):
            lines.append(f"| {r['index']} | {r['label']} | " + " | ".join("skipped" for _ in COLUMNS) + " |")
            continue
        lines.append(f"| {r['index']} | {r['label']} | "
                     + " | ".join(fmt(r.get(key), d) for key, _, d in COLUMNS) + " |")
    return "\n".join(lines)


def surface_table(rows: list[dict]) -> str:
    """Accuracy (cm) / recall (%) of each row on each kind of surface (rows scored per surface)."""
    scored = [r for r in rows if r.get("by_surface")]
    if not scored:
        return ""
    share = {k: v["gt_share"] for k, v in scored[0]["by_surface"].items()}
    kinds = list(share)
    lines = ["| # | Method | " + " | ".join(f"{k} ({100 * share[k]:.1f} %)" for k in kinds) + " |",
             "|---|---|" + "---:|" * len(kinds)]
    for r in scored:
        cells = [f"{fmt(s['accuracy_cm'], 2)} / {fmt(s['recall'], 1)}" if (s := r["by_surface"].get(k)) else "n/a"
                 for k in kinds]
        lines.append(f"| {r['index']} | {r['label']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def comparisons(rows: dict[str, dict]) -> list[dict]:
    """The issue's targets, each {what, before, after, met, verdict}: every ablation row lowers
    Chamfer-L1; the full method's F-score is at least the TSDF's, and aims at AIM_F_MARGIN points
    above the best baseline's, in the common region and as F whole; its flat ground is smoother than every baseline's. ``rows`` holds
    the rows that were made (not skipped)."""
    out = []

    def add(what, before, after, met, words=("improved", "did NOT improve")):
        out.append({"what": what, "before": before, "after": after, "met": bool(met),
                    "verdict": words[0] if met else words[1]})

    done = [n for n in ABLATION if n in rows]
    for prev, cur in zip(done, done[1:]):
        a, b = rows[prev]["chamfer_l1_m"], rows[cur]["chamfer_l1_m"]
        add(f"{ROWS[cur]} vs {ROWS[prev]}: Chamfer-L1", a, b, b < a)
    baselines = [n for n in BASELINE_SETTINGS if n in rows]
    if "refine" not in rows or not baselines:
        return out
    full = rows["refine"]
    if "tsdf" in rows:
        add("full method vs TSDF: F-score", rows["tsdf"]["f_score"], full["f_score"],
            full["f_score"] >= rows["tsdf"]["f_score"], ("met", "NOT met"))
    for key, name in (("f_score", "F-score"), ("whole_f", "F whole"), ("observed_f", "F obs.")):
        judged = [n for n in baselines if finite(rows[n].get(key))]
        if judged and finite(full.get(key)):
            best = max(judged, key=lambda n: rows[n][key])
            add(f"full method vs the best baseline ({ROWS[best]}): {name}, aim +{AIM_F_MARGIN:g} points",
                rows[best][key], full[key], full[key] >= rows[best][key] + AIM_F_MARGIN, ("aim met", "aim NOT met"))
    curved = [n for n in baselines if finite(rows[n].get("smoothness"))]
    if curved and finite(full.get("smoothness")):
        smoothest = min(curved, key=lambda n: rows[n]["smoothness"])
        add(f"full method vs the smoothest baseline ({ROWS[smoothest]}): flat-ground curvature (1/m)",
            rows[smoothest]["smoothness"], full["smoothness"], full["smoothness"] < rows[smoothest]["smoothness"],
            ("smoother: met", "NOT smoother"))
    return out


def json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        return json_safe(value.item())
    return value


def markdown(args, resolution: float, region, hidden_pct: float, ecfg, text: str, notes: list[str],
             surface_text: str, seconds: tuple[float, float, float]) -> str:
    """quality.md: the run's settings and protocol in prose, the table, the verdicts and notes
    (``notes``, one Markdown item each), the per-surface table; ``resolution`` (m) is the mesher's,
    ``hidden_pct`` the share of the region's ground truth left out as inside the scene's solids,
    ``seconds`` the simulation's, the evaluation's and the whole run's."""
    sim_s, eval_s, total_s = seconds
    scene = {"street": "street", "square": "square", "hills": "hilly road"}[args.scene]
    lines = [f"# Reconstruction quality on a simulated {scene}", "",
             f"{scene.capitalize()}, seed {args.seed}, {args.frames} scans ({args.beams} beams x {args.columns} columns), "
             f"{100 * args.noise:.0f} cm range noise, ground-truth poses, params `{args.params}`"
             + (", `--cpu-small`" if args.cpu_small else "")
             + "".join(f", `--set {item}`" for item in args.set)
             + (f", {args.steps} steps per scan" if args.steps is not None else "") + ".",
             "", "Metrics against the ground-truth mesh inside the region every prediction covers "
             f"({len(region.codes)} voxels of {region.voxel} m), less the ground truth inside the scene's "
             f"solids, which no ray reaches ({hidden_pct:.1f} % of it: surface one part of the scene has "
             f"inside another, such as the ground under a car); F-score threshold {ecfg.threshold} m. "
             "Smoothness: mean absolute mean curvature at mesh vertices where the ground truth is planar "
             "(lower is smoother). Off GT: the area of the whole mesh, inside the region or not, that lies "
             f"farther than {ecfg.threshold} m from the ground truth (surface where there is none). "
             "Whole prec.: the share of the whole mesh within the threshold of the ground truth; Obs. rec.: "
             "its recall of the ground truth inside the 0.25 m voxels that hold a hit of the scans (the "
             "region the scans observed, the same for every row, hidden ground truth left out); F whole: "
             "the F-score of the two, the mesh as a user gets it; F obs.: the F-score of its precision "
             "inside the observed region with that recall (surface beyond the region not counted). "
             "Time: wall time of the row; peak memory: peak resident memory of "
             "the row's own process" + (f" ({args.jobs} rows ran at once, sharing the CPU)" if args.jobs > 1 else "")
             + ".", "",
             "Row 5 is a ray-based projective TSDF written with numpy on the LiDAR rays at the "
             f"mesher's voxel size ({resolution} m, truncation 3 voxels), meshed with "
             "scikit-image marching cubes: VDBFusion's way of fusing LiDAR rays (Open3D's TSDF "
             "integrator takes pinhole depth images only, so each scan would have to be re-projected "
             "into virtual cameras).", "",
             text, "", *notes, "",
             *(["Per kind of surface (its share of the ground-truth points): accuracy (cm) / recall (%). "
                 "A prediction point counts for the kind of surface nearest to it.", "", surface_text, ""]
               if surface_text else []),
             f"Simulation {sim_s:.1f} s, evaluation {eval_s:.1f} s, total {total_s:.1f} s.", ""]
    return "\n".join(lines)

"""``evaluate``: score a predicted mesh against a ground-truth mesh or point cloud.

Prints one JSON line: the metrics of :mod:`hessianforge_ros.metrics` (accuracy and completeness in
cm, Chamfer distances in m, precision, recall and F-score in %), the mean absolute curvature of the
prediction where the ground truth is flat (1/m), the input files and every setting.

Several methods on one region: ``--common-with`` the other methods' meshes keeps only the part of
the scene that every one of them (the prediction included) covers, with
:func:`hessianforge_ros.metrics.common_region`. The region depends only on the set of meshes, so
running the command once per method with the same set scores them all on the same surface.

Exit codes: 0 success, 2 bad arguments or unusable input (the message names the file).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from pathlib import Path

from hessianforge_ros import metrics

_DEFAULTS = metrics.EvalConfig()


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    parser = argparse.ArgumentParser(
        prog="evaluate",
        description="Score a predicted mesh against a ground truth with the SHINE-Mapping / "
                    "PIN-SLAM protocol: sample the prediction, crop it to the ground truth's "
                    "bounds, voxel down-sample both, compare nearest-neighbour distances both "
                    "ways. Prints one JSON line.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("pred", type=Path, help="predicted triangle mesh (.ply, .obj, ...)")
    parser.add_argument("gt", type=Path,
                        help="ground truth: a triangle mesh, or a point cloud (.ply, .pcd)")
    parser.add_argument("--threshold", type=float, default=_DEFAULTS.threshold,
                        help="F-score distance threshold in m (0.2 for Newer College)")
    parser.add_argument("--samples", type=int, default=_DEFAULTS.samples,
                        help="points sampled on the prediction; use at least area / voxel^2")
    parser.add_argument("--gt-samples", type=int, default=_DEFAULTS.gt_samples,
                        help="points sampled on the ground truth when it is a mesh")
    parser.add_argument("--voxel", type=float, default=_DEFAULTS.down_sample,
                        help="down-sampling voxel in m (0: off)")
    parser.add_argument("--truncation-acc", type=float, default=_DEFAULTS.truncation_acc,
                        help="prediction points this far (m) from the ground truth are left out of "
                             "accuracy and precision")
    parser.add_argument("--truncation-com", type=float, default=_DEFAULTS.truncation_com,
                        help="ground-truth-to-prediction distances are clamped at this (m) in "
                             "completeness")
    parser.add_argument("--seed", type=int, default=_DEFAULTS.seed, help="sampling seed")
    parser.add_argument("--common-with", type=Path, nargs="+", default=[], metavar="MESH",
                        help="the other compared methods' meshes: score only the region that all of "
                             "them and the prediction cover")
    parser.add_argument("--region-voxel", type=float, default=0.25,
                        help="voxel (m) of the --common-with region")
    parser.add_argument("--no-crop", action="store_true",
                        help="keep the prediction outside the ground truth's bounding box")
    parser.add_argument("--plot", type=Path, metavar="PNG",
                        help="also write a top-down view of the prediction coloured by its "
                             "distance to the ground truth (scale 0 to the threshold)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        cfg = metrics.EvalConfig(threshold=args.threshold, samples=args.samples,
                                 gt_samples=args.gt_samples, down_sample=args.voxel,
                                 truncation_acc=args.truncation_acc,
                                 truncation_com=args.truncation_com,
                                 crop=not args.no_crop, seed=args.seed)
        if args.common_with and not args.region_voxel > 0:
            raise ValueError(f"--region-voxel must be > 0, got {args.region_voxel}")
    except ValueError as exc:
        parser.error(str(exc))

    try:
        pred = metrics.load_mesh(args.pred)
        gt = metrics.load_reference(args.gt)
        others = [metrics.load_mesh(path) for path in args.common_with]
    except metrics.EvalInputError as exc:
        print(f"evaluate: error: {exc}", file=sys.stderr)
        return 2
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            region = None
            if others:
                region = metrics.common_region(
                    [metrics.coverage_samples(m, args.region_voxel) for m in [pred, *others]],
                    voxel=args.region_voxel)
            pred_points, gt_points = metrics.prepare_points(pred, gt, cfg, region)
    except ValueError as exc:
        print(f"evaluate: error: {args.pred} against {args.gt}: {exc}", file=sys.stderr)
        return 2
    for warning in caught:
        print(f"evaluate: warning: {args.pred}: {warning.message}", file=sys.stderr)

    d_pred, d_gt = metrics.nearest_distances(pred_points, gt_points)
    result = metrics.metrics_from_distances(d_pred, d_gt, cfg)
    flat = metrics.flat_region_mask(pred.vertices, gt, seed=cfg.seed)
    curvature = metrics.mean_abs_curvature(pred, flat)

    record = {"pred": str(args.pred), "gt": str(args.gt), **result.to_dict(),
              "mean_abs_curvature_flat_inv_m": curvature if math.isfinite(curvature) else None,
              "n_flat_vertices": int(flat.sum()), "settings": cfg.to_dict()}
    if region is not None:
        record.update(common_with=[str(path) for path in args.common_with],
                      common_region_voxel_m=region.voxel, common_region_voxels=int(len(region.codes)))
    if args.plot is not None:
        title = (f"{args.pred.name}: accuracy {result.accuracy_cm:.2f} cm, "
                 f"F-score {result.f_score:.1f} %")
        try:
            metrics.render_error_png(pred_points, d_pred, args.plot, title, cfg.threshold)
        except OSError as exc:
            print(f"evaluate: error: {args.plot}: cannot write the plot ({exc})", file=sys.stderr)
            return 2
        record["plot"] = str(args.plot)
    print(json.dumps(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())

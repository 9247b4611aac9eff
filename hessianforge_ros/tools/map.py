"""``map``: offline reconstruction of a KITTI-layout folder or a rosbag2 with the node's engine.

The folder's scans may be KITTI ``.bin`` files or ``.ply`` / ``.pcd`` point files (MaiCity, Newer
College): see :mod:`hessianforge_ros.datasets.kitti`.

Writes DIR/mesh.ply (refined, full resolution), DIR/poses.txt (KITTI 3x4 rows, LiDAR -> world),
with ``--save-map`` DIR/map.pt (the trained map, as the node's ``~/save_map`` writes it) and
DIR/run.json (timings; peak memory, resident and, when torch uses CUDA, the GPU's; settings; and per
scan the maximum of each loss term and of the gradient norm over its steps, then the same over the
final steps: a diverging run shows there).
With ``--poses odometry`` the scans are posed by KISS-ICP as in the node; when the input also has
ground-truth poses, the odometry frame (the first scan's pose) is anchored to the ground truth
interpolated at that pose's time, so mesh and poses land in the dataset's world frame (for evaluation).
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
from pathlib import Path


from .. import atomic
from ..config import ConfigError, describe, to_flat
from ..datasets.scans import open_scans
from ..params_file import parse_assignments


def parse_args(argv):
    p = argparse.ArgumentParser(
        prog="map", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Reconstruct a mesh offline from a KITTI-layout folder (velodyne/*.bin, times.txt, "
                    "poses.txt, calib.txt; or .ply / .pcd scans in velodyne/, ply/ or pcd/, as MaiCity "
                    "and Newer College ship them) or a rosbag2 of PointCloud2, with the same engine as "
                    "the node.",
        epilog="Outputs: DIR/mesh.ply, DIR/poses.txt (KITTI rows, LiDAR -> world), DIR/run.json, "
               "DIR/map.pt (--save-map).\n"
               "Parameters (set them in the --params YAML, ROS 2 parameter-file format):\n" + describe())
    p.add_argument("sequence", type=Path,
                   help="KITTI-layout sequence folder or rosbag2 (folder or .mcap/.db3)")
    p.add_argument("--params", type=Path,
                   help="params YAML (e.g. params/kitti.yaml), read as the node reads it: the device "
                        "profile that node.profile names beneath its values (auto: cpu without CUDA)")
    p.add_argument("--poses", choices=["gt", "odometry"], default="odometry",
                   help="ground-truth poses from the input, or KISS-ICP odometry (default)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--start", type=int, default=0, help="first scan index (default 0)")
    p.add_argument("--frames", type=int, default=None, help="number of scans (default: all)")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps per scan (default: params)")
    p.add_argument("--final-steps", type=int, default=None,
                   help="steps over the whole map after the last scan, learning rate decayed "
                        "(default: trainer.final_steps of the params)")
    p.add_argument("--topic", default=None, help="bag PointCloud2 topic (default: the only one)")
    p.add_argument("--gt-topic", default="/ground_truth", help="bag ground-truth Odometry topic")
    p.add_argument("--no-refine", action="store_true", help="skip the test-time mesh refinement")
    p.add_argument("--save-map", action="store_true",
                   help="also write DIR/map.pt, the trained map, as the node's ~/save_map does: "
                        "`mesh DIR/map.pt` meshes it again (other mesher.* / refine.* settings), "
                        "`mapper` goes on from it (node.map_file); with --poses odometry it is in "
                        "the odometry frame (the first scan's pose), not the ground truth's")
    p.add_argument("--threads", type=int, default=0,
                   help="torch threads for training (default: every core)")
    p.add_argument("--one-process", action="store_true",
                   help="prepare each scan in this process, between training (default with one core)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a parameter, e.g. --set trainer.steps_per_scan=10 (YAML value syntax)")
    return p.parse_args(argv)


def _peak_gpu_mb() -> float | None:
    """Peak GPU memory torch allocated in this process (MB), or None on a machine without CUDA."""
    import torch
    return torch.cuda.max_memory_allocated() / 2**20 if torch.cuda.is_available() else None


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        from ..profiles import load_settings
        cfg, profile = load_settings(args.params, overrides=parse_assignments(args.set))
    except ConfigError as exc:
        print(f"map: {exc}", file=sys.stderr)
        return 2
    if args.no_refine:
        cfg.refine.enabled = False
    if not args.sequence.exists():
        print(f"map: {args.sequence}: no such file or folder", file=sys.stderr)
        return 2
    from ..pipeline import map_sequence  # heavy imports (torch) after argument checks
    from ..runtime import available_cores
    cores = available_cores()
    pipelined = cores > 1 and not args.one_process
    # a batch run takes the machine (the params' trainer.torch_threads suit the node, beside
    # odometry and DDS): training every core, the front end, in a process of its own, preparing the
    # next scans meanwhile. It needs a tenth of a core here, so training does not leave it one:
    # 50 scans of the demo street, CPU profile, 2 cores: 87 s with one thread and one process,
    # 84 s pipelined with one thread, 70 s pipelined with two (the same mesh each time)
    cfg.trainer.torch_threads = args.threads or cores
    try:
        total, scans = open_scans(args.sequence, args.start, args.frames, args.topic, args.gt_topic)
        args.out.mkdir(parents=True, exist_ok=True)
        done = map_sequence(cfg, scans, total, args.poses, args.steps, args.final_steps, pipelined,
                            str(args.sequence), checkpoint=args.out / "map.pt" if args.save_map else None)
    except (ValueError, OSError, RuntimeError) as exc:
        print(f"map: {exc}", file=sys.stderr)
        return 2
    mapper, mesh = done.mapper, done.mesh
    atomic.export_mesh(mesh, args.out / "mesh.ply")
    mapper.save_poses(args.out / "poses.txt")
    run = {
        "sequence": str(args.sequence), "poses": args.poses, "scans": done.scans,
        "timing": done.timing, "steps": mapper.stats.steps,
        "steps_per_second": mapper.stats.steps_per_second(),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "peak_gpu_mb": _peak_gpu_mb(),
        "memory_mb": {part: size / 2**20 for part, size in mapper.memory().items()},
        "mesh": {"vertices": len(mesh.vertices), "faces": len(mesh.faces)},
        "scan_loss_max": done.scan_max,
        "final_loss_max": mapper.stats.scan_max,
        "profile": profile, "settings": to_flat(cfg),
    }
    atomic.write_text(args.out / "run.json", json.dumps(run, indent=2) + "\n")
    print(json.dumps({k: run[k] for k in ("scans", "steps", "profile", "timing", "mesh")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

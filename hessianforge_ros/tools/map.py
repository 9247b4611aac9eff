"""``map``: offline reconstruction of a KITTI-layout folder or a rosbag2 with the node's engine.

The folder's scans may be KITTI ``.bin`` files or ``.ply`` / ``.pcd`` point files (MaiCity, Newer
College): see :mod:`hessianforge_ros.datasets.kitti`.

Writes DIR/mesh.ply (refined, full resolution), DIR/poses.txt (KITTI 3x4 rows, LiDAR -> world) and
DIR/run.json (timings; peak memory, resident and, when torch uses CUDA, the GPU's; settings; and per
scan the maximum of each loss term and of the gradient norm over its steps, then the same over the
final steps: a diverging run shows there).
With ``--poses odometry`` the scans are posed by KISS-ICP as in the node; when the input also has
ground-truth poses, the odometry frame (the first scan's pose) is anchored to the ground truth
interpolated at that pose's time, so mesh and poses land in the dataset's world frame (for evaluation).
"""
from __future__ import annotations

import argparse
import collections
import itertools
import json
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from tqdm import tqdm

from .. import atomic
from ..config import ConfigError, describe, load_config, parse_assignments, to_flat
from ..datasets.kitti import KittiSequence, scan_folder
from ..trajectory import pose_at


@dataclass
class Scan:
    points: np.ndarray            # (N,3) sensor frame, m
    times: np.ndarray | None      # (N,) s or None
    stamp: float                  # s
    gt_pose: np.ndarray | None    # (4,4) T_world_lidar or None


def kitti_scans(path: Path, start: int, count: int | None) -> tuple[int, Iterator[Scan]]:
    seq = KittiSequence(path)
    stop = len(seq) if count is None else min(len(seq), start + count)

    def gen():
        for i in range(start, stop):
            f = seq[i]
            yield Scan(f.points, f.times, f.stamp, f.pose)
    return max(0, stop - start), gen()


def bag_scans(path: Path, topic: str | None, gt_topic: str, start: int, count: int | None):
    from ..datasets import rosbag
    info = rosbag.bag_info(path)
    gt = None
    if gt_topic in info.topics:
        stamps, poses = rosbag.read_odometry(path, gt_topic)
        gt = dict(zip(np.round(stamps, 6), poses))
    clouds = sum(n for name, (msgtype, n) in info.topics.items()
                 if msgtype == "sensor_msgs/msg/PointCloud2" and (topic is None or name == topic))
    total = max(0, min(clouds, start + count) if count is not None else clouds) - start

    def gen():
        for i, (stamp, cloud) in enumerate(rosbag.read_clouds(path, topic)):
            if i < start:
                continue
            if count is not None and i >= start + count:
                return
            pose = gt.get(round(stamp, 6)) if gt else None
            yield Scan(cloud.xyz, cloud.times, stamp, pose)
    return total, gen()


AHEAD = 2  # scans the front-end process prepares ahead of training


def _in_process(front, scans, given_pose):
    """(scan, pose time, pose, update, front-end seconds) of each scan, one after the other."""
    for scan in scans:
        started = time.perf_counter()
        pose_time, pose, update = front.process(scan.points, scan.times, scan.stamp, given_pose(scan))
        yield scan, pose_time, pose, update, time.perf_counter() - started


def _pipelined(front, scans, given_pose, source):
    """The same from a ``FrontEndProcess``: scan k+1 is prepared while scan k trains."""
    from ..workers import Failure, PoseResult, UpdateResult
    waiting, poses, ids = collections.deque(), {}, itertools.count()
    scans = iter(scans)

    def feed():
        scan = next(scans, None)
        if scan is not None:
            front.submit(next(ids), scan.points, scan.times, scan.stamp, 1.0, given_pose(scan))
            waiting.append(scan)
    for _ in range(AHEAD):
        feed()
    while waiting:
        item = front.results.get()
        if item is None:
            raise RuntimeError("the front-end process ended")
        if isinstance(item, PoseResult):
            poses[item.scan_id] = item
        elif isinstance(item, Failure):
            raise ValueError(f"{source}: scan {item.scan_id}: {item.reason}")
        elif isinstance(item, UpdateResult):
            scan, pose = waiting.popleft(), poses.pop(item.scan_id)
            feed()
            yield scan, pose.pose_time, pose.pose, item.update, sum(item.update.seconds.values())


def parse_args(argv):
    p = argparse.ArgumentParser(
        prog="map", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Reconstruct a mesh offline from a KITTI-layout folder (velodyne/*.bin, times.txt, "
                    "poses.txt, calib.txt; or .ply / .pcd scans in velodyne/, ply/ or pcd/, as MaiCity "
                    "and Newer College ship them) or a rosbag2 of PointCloud2, with the same engine as "
                    "the node.",
        epilog="Outputs: DIR/mesh.ply, DIR/poses.txt (KITTI rows, LiDAR -> world), DIR/run.json.\n"
               "Parameters (set them in the --params YAML, ROS 2 parameter-file format):\n" + describe())
    p.add_argument("sequence", type=Path,
                   help="KITTI-layout sequence folder or rosbag2 (folder or .mcap/.db3)")
    p.add_argument("--params", type=Path, help="params YAML (e.g. params/kitti.yaml); defaults otherwise")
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
        cfg = load_config(args.params, overrides=parse_assignments(args.set))
    except ConfigError as exc:
        print(f"map: {exc}", file=sys.stderr)
        return 2
    if args.no_refine:
        cfg.refine.enabled = False
    if not args.sequence.exists():
        print(f"map: {args.sequence}: no such file or folder", file=sys.stderr)
        return 2
    from ..mapper import Mapper  # heavy imports (torch) after argument checks
    from ..runtime import available_cores
    cores = available_cores()
    pipelined = cores > 1 and not args.one_process
    # a batch run takes the machine (the params' trainer.torch_threads suit the node, beside
    # odometry and DDS): training every core, the front end, in a process of its own, preparing the
    # next scans meanwhile. It needs a tenth of a core here, so training does not leave it one:
    # 50 scans of the demo street, CPU profile, 2 cores: 87 s with one thread and one process,
    # 84 s pipelined with one thread, 70 s pipelined with two (the same mesh each time)
    cfg.trainer.torch_threads = args.threads or cores
    is_kitti = scan_folder(args.sequence) is not None
    front = None
    try:
        total, scans = (kitti_scans(args.sequence, args.start, args.frames) if is_kitti else
                        bag_scans(args.sequence, args.topic, args.gt_topic, args.start, args.frames))
        use_odometry = args.poses == "odometry"
        if pipelined:
            from ..workers import FrontEndProcess
            front = FrontEndProcess(cfg, use_odometry)
            if not front.ready.wait(120.0) or not front.alive:
                raise RuntimeError("the front-end process did not start")
        mapper = Mapper(cfg, use_odometry=use_odometry, front=front)
        t0 = time.perf_counter()
        gt_track, n = [], 0
        scan_max: dict[str, list] = {}  # per loss term: its maximum over each scan's steps
        timing = {"front_end_s": 0.0, "training_s": 0.0}

        def given_pose(scan):
            if args.poses != "gt":
                return None
            if scan.gt_pose is None:
                raise ValueError(f"{args.sequence}: --poses gt but scan at {scan.stamp:.3f} s has no pose")
            return scan.gt_pose

        updates = (_pipelined(front, scans, given_pose, args.sequence) if pipelined
                   else _in_process(mapper.front, scans, given_pose))
        for scan, pose_time, pose, update, front_s in tqdm(updates, total=total, desc="map", unit="scan"):
            if scan.gt_pose is not None:
                gt_track.append((scan.stamp, scan.gt_pose))
            t2 = time.perf_counter()
            mapper.record_pose(pose_time, pose)
            mapper.apply(update)
            mapper.train(cfg.trainer.steps_per_scan if args.steps is None else args.steps)
            maxima = mapper.stats.scan_max
            for key in sorted(set(scan_max) | set(maxima)):
                scan_max.setdefault(key, [None] * n).append(maxima.get(key))
            timing["front_end_s"] += front_s
            timing["training_s"] += time.perf_counter() - t2
            n += 1
        if n == 0:
            raise ValueError(f"{args.sequence}: no scans read")
        t_final = time.perf_counter()
        mapper.consolidate(args.final_steps, progress=lambda steps: tqdm(
            steps, desc="final steps", unit="step", disable=len(steps) == 0))
        timing["final_s"] = time.perf_counter() - t_final
        t3 = time.perf_counter()
        mesh = mapper.full_mesh(refine=False)
        if args.poses == "odometry" and len(gt_track) == n:
            stamps, poses = zip(*gt_track)
            anchor = pose_at(np.array(stamps), np.stack(poses), mapper.poses[0][0])
            mesh.apply_transform(anchor)
            mapper.poses = [(s, anchor @ p) for s, p in mapper.poses]
        timing["meshing_s"] = time.perf_counter() - t3
        t4 = time.perf_counter()
        mesh = mapper.refine(mesh)
        timing["refine_s"] = time.perf_counter() - t4
        timing["total_s"] = time.perf_counter() - t0
    except (ValueError, OSError, RuntimeError) as exc:
        print(f"map: {exc}", file=sys.stderr)
        return 2
    finally:
        if front is not None:
            front.close()
    args.out.mkdir(parents=True, exist_ok=True)
    atomic.export_mesh(mesh, args.out / "mesh.ply")
    mapper.save_poses(args.out / "poses.txt")
    run = {
        "sequence": str(args.sequence), "poses": args.poses, "scans": n,
        "timing": timing, "steps": mapper.stats.steps,
        "steps_per_second": mapper.stats.steps_per_second(),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "peak_gpu_mb": _peak_gpu_mb(),
        "memory_mb": {part: size / 2**20 for part, size in mapper.memory().items()},
        "mesh": {"vertices": len(mesh.vertices), "faces": len(mesh.faces)},
        "scan_loss_max": scan_max,
        "final_loss_max": mapper.stats.scan_max,
        "settings": to_flat(cfg),
    }
    atomic.write_text(args.out / "run.json", json.dumps(run, indent=2) + "\n")
    print(json.dumps({k: run[k] for k in ("scans", "steps", "timing", "mesh")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

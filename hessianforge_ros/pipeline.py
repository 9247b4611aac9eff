"""The offline pipeline: every scan of a sequence through one ``Mapper``, then the final steps,
the mesh and its refinement (KISS-ICP's ``OdometryPipeline`` is the model). ``map`` and the
benchmarks run sequences through it; the node drives the same ``Mapper`` on a time budget.

With two cores or more the front end (odometry and each scan's preparation) runs in a process of
its own, preparing the next scans while the current one trains (``pipelined``); training takes the
cores the settings give it (``trainer.torch_threads``).
"""
from __future__ import annotations

import collections
import itertools
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
import trimesh
from tqdm import tqdm

from .config import MapperConfig
from .datasets.scans import Scan
from .mapper import Mapper
from .trajectory import pose_at

AHEAD = 2  # scans the front-end process prepares ahead of training


def _in_process(front, scans, given_pose):
    """(scan, pose time, pose, update, front-end seconds) of each scan, one after the other."""
    for scan in scans:
        started = time.perf_counter()
        pose_time, pose, update = front.process(scan.points, scan.times, scan.stamp, given_pose(scan))
        yield scan, pose_time, pose, update, time.perf_counter() - started


def _pipelined(front, scans, given_pose, source):
    """The same from a ``FrontEndProcess``: scan k+1 is prepared while scan k trains."""
    from .front_end_process import Failure, PoseResult, UpdateResult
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


@dataclass
class MappedSequence:
    """What ``map_sequence`` made: the mapper (poses in the output frame), the refined mesh, the
    scans mapped, seconds per stage and, per loss term, its maximum over each scan's steps."""
    mapper: Mapper
    mesh: trimesh.Trimesh
    scans: int
    timing: dict = field(default_factory=dict)
    scan_max: dict = field(default_factory=dict)


def map_sequence(cfg: MapperConfig, scans: Iterable[Scan], total: int | None = None,
                 poses: str = "odometry", steps: int | None = None, final_steps: int | None = None,
                 pipelined: bool = True, source: str = "", on_scan=None,
                 checkpoint: str | Path | None = None) -> MappedSequence:
    """Map ``scans`` (``total`` of them, for the progress bar) posed by KISS-ICP (``poses``
    "odometry") or by their ground truth ("gt"): ``steps`` optimiser steps a scan (default
    ``trainer.steps_per_scan``), then ``final_steps`` (default ``trainer.final_steps``). With
    odometry and a ground truth for every scan, the odometry frame is anchored to the ground
    truth at the first pose's time, so mesh and poses land in the dataset's frame. ``source``
    names the input in errors; ``on_scan(mapper, scan)``, if given, is called after each scan is
    mapped (benchmarks sample memory there). ``checkpoint``, a path, if given: the trained map is
    saved there after the final steps (``Mapper.save_checkpoint``; in the map's own frame, which
    with odometry is the first scan's, before the anchoring). Raises ValueError (no scan, a scan
    without its pose, a failed scan) or RuntimeError (the front-end process)."""
    use_odometry = poses == "odometry"
    front = None
    try:
        if pipelined:
            from .front_end_process import FrontEndProcess
            front = FrontEndProcess(cfg, use_odometry)
            if not front.ready.wait(120.0) or not front.alive:
                raise RuntimeError("the front-end process did not start")
        mapper = Mapper(cfg, use_odometry=use_odometry, front=front)
        t0 = time.perf_counter()
        gt_track, n = [], 0
        scan_max: dict[str, list] = {}
        timing = {"front_end_s": 0.0, "training_s": 0.0}

        def given_pose(scan):
            if poses != "gt":
                return None
            if scan.gt_pose is None:
                raise ValueError(f"{source}: poses from the ground truth, but the scan at "
                                 f"{scan.stamp:.3f} s has none")
            return scan.gt_pose

        updates = (_pipelined(front, scans, given_pose, source) if pipelined
                   else _in_process(mapper.front, scans, given_pose))
        for scan, pose_time, pose, update, front_s in tqdm(updates, total=total, desc="map", unit="scan"):
            if scan.gt_pose is not None:
                gt_track.append((scan.stamp, scan.gt_pose))
            t2 = time.perf_counter()
            mapper.record_pose(pose_time, pose)
            mapper.apply(update)
            mapper.train(cfg.trainer.steps_per_scan if steps is None else steps)
            maxima = mapper.stats.scan_max
            for key in sorted(set(scan_max) | set(maxima)):
                scan_max.setdefault(key, [None] * n).append(maxima.get(key))
            timing["front_end_s"] += front_s
            timing["training_s"] += time.perf_counter() - t2
            n += 1
            if on_scan is not None:
                on_scan(mapper, scan)
        if n == 0:
            raise ValueError(f"{source}: no scans read")
        t_final = time.perf_counter()
        mapper.consolidate(final_steps, progress=lambda todo: tqdm(
            todo, desc="final steps", unit="step", disable=len(todo) == 0))
        timing["final_s"] = time.perf_counter() - t_final
        if checkpoint is not None:
            t_save = time.perf_counter()
            mapper.save_checkpoint(checkpoint)  # the front end's state is asked of its process
            timing["checkpoint_s"] = time.perf_counter() - t_save
        t3 = time.perf_counter()
        mesh = mapper.full_mesh(refine=False, live=True)  # training is over
        if use_odometry and len(gt_track) == n:
            stamps, track = zip(*gt_track)
            anchor = pose_at(np.array(stamps), np.stack(track), mapper.poses[0][0])
            mesh.apply_transform(anchor)
            mapper.poses = [(s, anchor @ p) for s, p in mapper.poses]
        timing["meshing_s"] = time.perf_counter() - t3
        t4 = time.perf_counter()
        mesh = mapper.refine(mesh)
        timing["refine_s"] = time.perf_counter() - t4
        timing["total_s"] = time.perf_counter() - t0
    finally:
        if front is not None:
            front.close()
    return MappedSequence(mapper, mesh, n, timing, scan_max)

"""Throughput of the mapper node's pipeline, without ROS: odometry, training and meshing per scan.

    python bench/bench_node.py [--out DIR] [--scans N] [--params FILE] [--seed S]

Simulates a 64-beam x 2048-column LiDAR (about 120k points a scan, motion-distorted, with
per-point times) driving down an object-rich street at 8 m/s, 10 Hz, and feeds the scans to a
``Mapper`` with the default settings (or those of a ROS params file) the way the node does:
``register`` (KISS-ICP, deskewing) then ``integrate`` (``trainer.steps_per_scan`` steps).

Reports the odometry time per scan, the training steps per second, the scans fully processed per
second (register + integrate, one after the other, as the node does when it drops no scan), the
odometry drift against the simulated poses (from the second scan to the last), and the cost of
one local re-mesh and of its conversion to RViz markers (the node's mesh timer). Prints a table
and writes DIR/node.json (atomically).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from hessianforge_ros import atomic  # noqa: E402
from hessianforge_ros.config import ConfigError, MapperConfig, load_config, to_flat  # noqa: E402
from hessianforge_ros.datasets.lidar import LidarConfig, scan  # noqa: E402
from hessianforge_ros.datasets.scene import StreetConfig, make_street  # noqa: E402
from hessianforge_ros.mapper import Mapper  # noqa: E402
from hessianforge_ros.tools.simulate import Trajectory  # noqa: E402

TRAJECTORY = Trajectory()  # the sensor path, from rest (the simulated sweeps and the drift's truth)


def simulate(count: int, seed: int):
    """``count`` sweeps [(points (N,3) sensor frame, times (N,), T_world_sensor at the start)].

    Poles, trees and parked cars every few metres keep the motion along the street observable
    for KISS-ICP (on walls and ground alone it barely moves).
    """
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    lidar = LidarConfig(beams=64, columns=2048)
    travel = TRAJECTORY.speed * count / lidar.rate
    street = StreetConfig(length=2 * TRAJECTORY.start_x + travel, seed=seed,
                          pole_spacing=(4.0, 8.0), tree_spacing=(4.0, 8.0), car_gap=(0.5, 3.0),
                          building_length=(4.0, 8.0))
    intersector = RayMeshIntersector(make_street(street))
    rng = np.random.default_rng(seed)
    sweeps = []
    for k in range(count):
        start, end = TRAJECTORY.pose(k / lidar.rate), TRAJECTORY.pose((k + 1) / lidar.rate)
        sweep = scan(intersector, start, lidar, rng, pose_end=end)
        sweeps.append((sweep.points, sweep.times, start))
    return sweeps, lidar.rate


def run(cfg: MapperConfig, sweeps, rate: float) -> tuple[list[dict], dict]:
    """Feed the sweeps through a Mapper; per-scan rows and a summary."""
    mapper = Mapper(cfg)
    rows = []
    for k, (points, times, _) in enumerate(sweeps):
        steps_before = mapper.trainer.stats.steps
        started = time.perf_counter()
        pose, world = mapper.register(points, times, k / rate)
        registered = time.perf_counter()
        mapper.integrate(world, pose[:3, 3])
        done = time.perf_counter()
        rows.append({"scan": k, "points": int(len(points)), "odometry_ms": 1e3 * (registered - started),
                     "integrate_s": done - registered,
                     "steps": mapper.trainer.stats.steps - steps_before,
                     "total_s": done - started})
        print(f"{k:>4} {len(points):>8} {rows[-1]['odometry_ms']:>12.1f} "
              f"{rows[-1]['integrate_s']:>12.2f} {rows[-1]['steps']:>6} "
              f"{rows[-1]['total_s']:>9.2f}", flush=True)

    # Drift from the second scan on: the first has no motion estimate to deskew with, so its
    # frame (the map frame) is the distorted sweep itself. Each estimate is compared with the
    # true pose at the time it refers to (KISS-ICP deskews to the end of the sweep): against the
    # sweep-start poses, the 20-scan run from rest read 0.76 m of "drift" that was the extra
    # distance covered while accelerating (one sweep later at both ends).
    reference = min(1, len(sweeps) - 1)
    (t_ref, pose_ref), (t_last, pose_last) = mapper.poses[reference], mapper.poses[-1]
    truth = np.linalg.inv(TRAJECTORY.pose(t_ref)) @ TRAJECTORY.pose(t_last)
    estimate = np.linalg.inv(pose_ref) @ pose_last
    started = time.perf_counter()
    mesh = mapper.local_mesh()
    mesh_s = time.perf_counter() - started
    markers_s = None
    try:
        from msg_adapters.mesh_markers import mesh_to_markers
        started = time.perf_counter()
        mesh_to_markers(mesh.vertices, mesh.faces, cfg.node.map_frame, 0.0,
                        cfg.node.marker_max_triangles)
        markers_s = time.perf_counter() - started
    except ImportError:  # no ROS message packages here
        pass

    odometry = [r["odometry_ms"] for r in rows[1:]] or [rows[0]["odometry_ms"]]
    summary = {
        "scans": len(rows),
        "points_per_scan": float(np.mean([r["points"] for r in rows])),
        "odometry_ms_mean": float(np.mean(odometry)),
        "odometry_ms_max": float(np.max(odometry)),
        "training_steps_per_second": mapper.trainer.stats.steps_per_second(),
        "integrate_s_mean": float(np.mean([r["integrate_s"] for r in rows])),
        "scans_per_second": len(rows) / sum(r["total_s"] for r in rows),
        "odometry_drift_m": float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3])),
        "distance_travelled_m": float(np.linalg.norm(truth[:3, 3])),
        "local_mesh_s": mesh_s,
        "markers_s": markers_s,
        "mesh_vertices": int(len(mesh.vertices)),
        "mesh_faces": int(len(mesh.faces)),
        "memory_mb": mapper.trainer.memory_bytes() / 2**20,
        "device": str(mapper.trainer.device),
    }
    return rows, summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench"), help="output folder")
    parser.add_argument("--scans", type=int, default=5,
                        help="simulated scans (each costs trainer.steps_per_scan steps)")
    parser.add_argument("--params", type=Path, default=None,
                        help="ROS params YAML with the settings (default: the built-in defaults)")
    parser.add_argument("--seed", type=int, default=0, help="street layout and sensor noise seed")
    args = parser.parse_args(argv)
    if args.scans < 1:
        parser.error(f"--scans must be >= 1, got {args.scans}")
    try:
        cfg = load_config(args.params) if args.params else MapperConfig()
    except ConfigError as exc:
        print(f"bench_node: {exc}", file=sys.stderr)
        return 2

    started = time.perf_counter()
    sweeps, rate = simulate(args.scans, args.seed)
    print(f"simulated {args.scans} scans in {time.perf_counter() - started:.1f} s; settings: "
          f"{args.params or 'defaults'}, {cfg.trainer.steps_per_scan} steps per scan, "
          f"batch {cfg.trainer.batch_size}, torch threads {cfg.trainer.torch_threads or 'default'}")
    print(f"{'scan':>4} {'points':>8} {'odometry ms':>12} {'integrate s':>12} {'steps':>6} "
          f"{'total s':>9}")
    rows, summary = run(cfg, sweeps, rate)

    print()
    print(f"odometry            {summary['odometry_ms_mean']:8.1f} ms/scan (max "
          f"{summary['odometry_ms_max']:.1f}; the first scan, with no map yet, left out)")
    print(f"training            {summary['training_steps_per_second']:8.2f} steps/s")
    print(f"fully processed     {summary['scans_per_second']:8.3f} scans/s "
          f"(register + {cfg.trainer.steps_per_scan} steps)")
    print(f"odometry drift      {summary['odometry_drift_m']:8.2f} m over "
          f"{summary['distance_travelled_m']:.1f} m (scan 1 to the last)")
    markers = (f", markers {summary['markers_s']:.2f} s" if summary["markers_s"] is not None
               else "")
    print(f"local mesh          {summary['local_mesh_s']:8.2f} s ({summary['mesh_vertices']} "
          f"vertices, {summary['mesh_faces']} faces){markers}")

    payload = {"torch": torch.__version__, "torch_threads": torch.get_num_threads(),
               "params": str(args.params) if args.params else None, "seed": args.seed,
               "settings": to_flat(cfg), "summary": summary, "scans": rows}
    path = args.out / "node.json"
    atomic.write_text(path, json.dumps(payload, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

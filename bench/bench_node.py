"""Where the node's time goes, stage by stage, without ROS transport: one 124k-point scan's way into
the map, one training step's parts, and meshing, marker conversion and publishing.

    python bench/bench_node.py [--out DIR] [--scans N] [--params FILE] [--seed S] [--steps K]

Simulates a 64-beam x 2048-column LiDAR (about 124k points a scan, motion-distorted, with per-point
times) driving down an object-rich street at 8 m/s, 10 Hz, and takes the scans the way the node
does, each stage timed: decoding the PointCloud2 (``msg_adapters.point_cloud2.read_cloud``), the
front end (odometry; the scan's valid hits; leaves and seen-free marks; normals; samples) and writing
the update into the map (allocation, seen-free marks, support counts, replay insert). After every
scan it runs ``--steps`` training steps with the step profiled part by part (batch draw, octree
query, feature gather, decoder and Eikonal gradient, BCE and Eikonal losses, Hessian term, backward,
clipping and optimisers). Then one local re-mesh, its conversion to RViz markers and a publication
of them. Settings: the node's CPU profile (``node.profile: cpu``) unless ``--params``.

Each stage runs on one core here, one after the other; in the node the front end has a core of its
own and training the other. Prints a table and writes DIR/node.json (atomically).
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
from hessianforge_ros.profiles import PROFILES  # noqa: E402
from hessianforge_ros.config import ConfigError, MapperConfig, config_from_flat, to_flat  # noqa: E402
from hessianforge_ros.params_file import load_config  # noqa: E402
from hessianforge_ros.simulation.lidar import LidarConfig, scan  # noqa: E402
from hessianforge_ros.simulation import make_scene  # noqa: E402
from hessianforge_ros.simulation.street import StreetConfig  # noqa: E402
from hessianforge_ros.front_end import FrontEnd  # noqa: E402
from hessianforge_ros.mapper import Mapper  # noqa: E402
from hessianforge_ros.tiles import MeshTiles  # noqa: E402
from hessianforge_ros.runtime import keep_freed_memory  # noqa: E402
from hessianforge_ros.tools.simulate import Trajectory  # noqa: E402

TRAJECTORY = Trajectory()  # the sensor path, from rest (the simulated sweeps and the drift's truth)
UPDATE_SCANS = 10  # scans between two meshes along the drive (the last difference is the update measured)
FRONT_STAGES = ("decode", "odometry", "select", "leaves", "normals", "samples")
APPLY_STAGES = ("allocation", "seen_marks", "support", "replay_insert")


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
    intersector = RayMeshIntersector(make_scene("street", street))
    rng = np.random.default_rng(seed)
    sweeps = []
    for k in range(count):
        start, end = TRAJECTORY.pose(k / lidar.rate), TRAJECTORY.pose((k + 1) / lidar.rate)
        sweep = scan(intersector, start, lidar, rng, pose_end=end)
        sweeps.append((sweep.points, sweep.times, start))
    return sweeps, lidar.rate


def decoder():
    """``(xyz, times) -> (xyz, times)`` through a PointCloud2 message, or None without ROS."""
    try:
        from msg_adapters.point_cloud2 import read_cloud, to_point_cloud2
    except ImportError:
        return None

    def through(points, times, stamp):
        msg = to_point_cloud2(points, stamp, "lidar", times=times)
        started = time.perf_counter()
        cloud = read_cloud(msg)
        return cloud.xyz, cloud.times, time.perf_counter() - started
    return through


def run(cfg: MapperConfig, sweeps, rate: float, steps: int) -> tuple[list[dict], dict]:
    front = FrontEnd(cfg)
    mapper = Mapper(cfg, use_odometry=False, front=front)
    decode = decoder()
    rows, step_profiles = [], []
    tiles = MeshTiles.for_mesher(cfg.node.mesh_resolution or cfg.mesher.resolution)
    for k, (points, times, _) in enumerate(sweeps):
        row = {"scan": k, "points": int(len(points))}
        if decode is not None:
            points, times, row["decode"] = decode(points, times, k / rate)
        started = time.perf_counter()
        pose_time, pose, world = front.register(points, times, k / rate)
        row["odometry"] = time.perf_counter() - started
        mapper.record_pose(pose_time, pose)
        update = front.prepare(world, pose[:3, 3])
        mapper.apply(update)
        row.update({key: update.seconds[key] for key in ("select", "leaves", "normals", "samples", *APPLY_STAGES)})
        row["rays"] = update.rays
        for _ in range(steps):
            step_profiles.append(mapper.profiled_step())
        if (len(sweeps) - 1 - k) % UPDATE_SCANS == 0 and k < len(sweeps) - 1:
            # meshes along the drive, as the node makes them: the map's tiles accumulate
            tiles.update(*mapper.local_mesh(resolution=cfg.node.mesh_resolution))
        rows.append(row)
        print(f"{k:>4} {len(points):>8} " + " ".join(f"{1e3 * row.get(s, float('nan')):>9.1f}"
                                                     for s in (*FRONT_STAGES, *APPLY_STAGES)), flush=True)

    # Drift from the second scan on: the first has no motion estimate to deskew with, so its
    # frame (the map frame) is the distorted sweep itself. Each estimate is compared with the true
    # pose at the time it refers to (KISS-ICP deskews to the end of the sweep).
    reference = min(1, len(sweeps) - 1)
    (t_ref, pose_ref), (t_last, pose_last) = mapper.poses[reference], mapper.poses[-1]
    truth = np.linalg.inv(TRAJECTORY.pose(t_ref)) @ TRAJECTORY.pose(t_last)
    estimate = np.linalg.inv(pose_ref) @ pose_last
    started = time.perf_counter()
    blocks, gone = mapper.local_mesh(resolution=cfg.node.mesh_resolution)  # as the node publishes it
    mesh_s = time.perf_counter() - started
    markers_s = publish_s = update_bytes = whole_bytes = None
    changed, removed = tiles.update(blocks, gone)
    try:
        from rclpy.serialization import serialize_message

        from msg_adapters.mesh_markers import height_range, tiles_to_markers
        heights = height_range(tiles.sample_vertices(100_000))
        started = time.perf_counter()
        markers = tiles_to_markers(changed, removed, cfg.node.map_frame, 0.0, heights)
        markers_s = time.perf_counter() - started
        publish_s = publish_once(markers)
        update_bytes = len(serialize_message(markers))
        whole_bytes = len(serialize_message(tiles_to_markers(tiles.current, set(), cfg.node.map_frame,
                                                             0.0, heights)))
    except ImportError:  # no ROS message packages here
        pass

    later = rows[1:] or rows  # the first scan has no map to match yet
    stage_ms = {s: 1e3 * float(np.median([r[s] for r in later])) for s in (*FRONT_STAGES, *APPLY_STAGES)
                if s in later[0]}
    steady = step_profiles[len(step_profiles) // 5:] or step_profiles
    step_ms = {part: 1e3 * float(np.median([p.get(part, 0.0) for p in steady])) for part in steady[0]}
    summary = {
        "scans": len(rows),
        "points_per_scan": float(np.mean([r["points"] for r in rows])),
        "rays_per_scan": float(np.mean([r["rays"] for r in rows])),
        "stage_ms": stage_ms,
        "front_end_ms": sum(stage_ms.get(s, 0.0) for s in FRONT_STAGES),
        "apply_ms": sum(stage_ms[s] for s in APPLY_STAGES),
        "step_ms": step_ms,
        "training_steps_per_second": 1e3 / step_ms["total"] if step_ms else 0.0,
        "odometry_drift_m": float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3])),
        "distance_travelled_m": float(np.linalg.norm(truth[:3, 3])),
        "local_mesh_s": mesh_s, "markers_s": markers_s, "publish_s": publish_s,
        "mesh_update": {"scans": UPDATE_SCANS, "tiles_changed": len(changed), "tiles_removed": len(removed),
                        "tiles": len(tiles.current), "bytes": update_bytes, "whole_mesh_bytes": whole_bytes},
        "mesh_vertices": tiles.size()[0], "mesh_faces": tiles.size()[1],
        "memory_mb": {part: size / 2**20 for part, size in mapper.memory().items()},
        "device": str(mapper.device),
    }
    return rows, summary


def publish_once(markers) -> float | None:
    """Seconds to publish ``markers`` once on a fresh rclpy publisher (serialisation included)."""
    try:
        import rclpy
        from visualization_msgs.msg import MarkerArray
    except ImportError:
        return None
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("bench_node_publisher", context=context)
        publisher = node.create_publisher(MarkerArray, "bench_node/mesh", 1)
        started = time.perf_counter()
        publisher.publish(markers)
        return time.perf_counter() - started
    finally:
        rclpy.try_shutdown(context=context)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench"), help="output folder")
    parser.add_argument("--scans", type=int, default=20, help="simulated scans")
    parser.add_argument("--params", type=Path, default=None,
                        help="ROS params YAML with the settings (default: the node's CPU profile)")
    parser.add_argument("--steps", type=int, default=3, help="training steps profiled after each scan")
    parser.add_argument("--seed", type=int, default=0, help="street layout and sensor noise seed")
    args = parser.parse_args(argv)
    if args.scans < 1:
        parser.error(f"--scans must be >= 1, got {args.scans}")
    try:
        cfg = (load_config(args.params) if args.params else
               config_from_flat({**to_flat(MapperConfig()), **PROFILES["cpu"]}))
    except ConfigError as exc:
        print(f"bench_node: {exc}", file=sys.stderr)
        return 2
    keep_freed_memory()
    started = time.perf_counter()
    sweeps, rate = simulate(args.scans, args.seed)
    print(f"simulated {args.scans} scans in {time.perf_counter() - started:.1f} s; settings: "
          f"{args.params or 'the CPU profile'}, {cfg.sampling.rays_per_scan} rays a scan, batch "
          f"{cfg.trainer.batch_size}, torch threads {cfg.trainer.torch_threads or 'default'}")
    print(f"{'scan':>4} {'points':>8} " + " ".join(f"{s[:9]:>9}" for s in (*FRONT_STAGES, *APPLY_STAGES))
          + "   (ms)")
    rows, summary = run(cfg, sweeps, rate, args.steps)

    print("\none scan (median over scans 2..N, ms):")
    for stage, ms in summary["stage_ms"].items():
        print(f"  {stage:<28} {ms:8.1f}")
    print(f"  {'front end (decode..samples)':<28} {summary['front_end_ms']:8.1f}   target: under 100 ms")
    print(f"  {'into the map (under the lock)':<28} {summary['apply_ms']:8.1f}")
    print("\none training step (median, ms):")
    for part, ms in summary["step_ms"].items():
        print(f"  {part:<28} {ms:8.1f}")
    print(f"  = {summary['training_steps_per_second']:.1f} steps/s on one core")
    print(f"\nodometry drift      {summary['odometry_drift_m']:8.2f} m over "
          f"{summary['distance_travelled_m']:.1f} m (scan 1 to the last)")
    extra = "".join(f", {name} {summary[key] * 1e3:.0f} ms" for name, key in
                    (("markers", "markers_s"), ("publish", "publish_s")) if summary[key] is not None)
    print(f"local mesh          {summary['local_mesh_s']:8.2f} s ({summary['mesh_vertices']} "
          f"vertices, {summary['mesh_faces']} faces){extra}")
    update = summary["mesh_update"]
    if update["bytes"] is not None:
        print(f"mesh update         {update['bytes'] / 1e6:8.2f} MB: {update['tiles_changed']} of "
              f"{update['tiles']} tiles changed, {update['tiles_removed']} removed, in "
              f"{update['scans']} scans (the whole mesh: {update['whole_mesh_bytes'] / 1e6:.2f} MB)")

    payload = {"torch": torch.__version__, "torch_threads": torch.get_num_threads(),
               "params": str(args.params) if args.params else "profile:cpu", "seed": args.seed,
               "settings": to_flat(cfg), "summary": summary, "scans": rows}
    path = args.out / "node.json"
    atomic.write_text(path, json.dumps(payload, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

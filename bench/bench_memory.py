"""Memory on a long drive: does it grow with the surface mapped, or with the time driven?

    python bench/bench_memory.py [--km 4] [--laps 1] [--lidar-range 60] [--out DIR] [--skip-map] [--skip-node]
                                 [--params FILE]

Run it in the built environment. A simulated street is driven out and back (``--km`` in all, half
each way: the way back sees no new surface, so whatever grows on it grows with time), by a 32-beam
LiDAR at 10 Hz (hits to ``--lidar-range``, 60 m), 2 cm range noise, speed easing in and out at the
ends (up to ~13 m/s).

1. ``map``'s engine (``pipeline.map_sequence``, KISS-ICP poses, the front-end process) with cheap
   training: every 100 scans the resident memory of the process and its front end, and the bytes
   of each part (octree features, Adam's moments, replay buffer, hit map, mesh cache, poses), the
   regions in memory and on disk (``submaps``), with the km driven and the octree's leaves in
   memory; then the peak while the whole mesh is saved.
2. The installed node, fed the same scans live at 10 Hz over DDS, its mesh subscribed (so it
   meshes), ``--laps`` times over (a soak: the same street again and again, the map no longer
   growing): every 10 s its resident memory (node and front end), its thread count and its
   status line; stopped with SIGINT, it saves. Peaks (sampled every 0.25 s) are given while
   driving and while shutting down, of all resident memory and of the anonymous part (without
   the pages of mapped files: a checkpoint maps the region files it copies).

Prints both tables with the growth per km out and per km back, and writes DIR/memory.json,
DIR/memory.md and DIR/memory.png (atomically).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench_online import LIB, STATUS, Watcher, last_status, ros_env, stop_node, tree_rss_mb  # noqa: E402
from hessianforge_ros import atomic  # noqa: E402
from hessianforge_ros.params_file import load_config  # noqa: E402
from hessianforge_ros.profiles import PROFILES  # noqa: E402
from hessianforge_ros.datasets.scans import Scan  # noqa: E402
from hessianforge_ros.simulation.lidar import LidarConfig, scan  # noqa: E402
from hessianforge_ros.simulation import make_scene  # noqa: E402
from hessianforge_ros.simulation.street import StreetConfig  # noqa: E402
from hessianforge_ros.tools.simulate import Trajectory  # noqa: E402

LIDAR = LidarConfig(beams=32, columns=1024, max_range=60.0)
# cheap training (the point is memory): the node's CPU profile with few steps a scan
CHEAP = {**PROFILES["cpu"], "trainer.steps_per_scan": 2, "trainer.final_steps": 0, "node.profile": "cpu"}
MAP_SAMPLE_EVERY = 100  # scans
NODE_SAMPLE_S = 10.0


@dataclass
class OutAndBack(Trajectory):
    """Along +x for ``one_way`` m and back to the start (the sensor keeps facing +x), in
    ``duration`` s; the speed eases in and out at both ends (a cosine profile)."""
    one_way: float = 500.0
    duration: float = 240.0

    def distance(self, t: float) -> float:
        return 0.5 * self.one_way * (1.0 - np.cos(2.0 * np.pi * min(max(t, 0.0), self.duration) / self.duration))

    def driven(self, t: float) -> float:
        """Metres driven after ``t`` s (out, then back)."""
        half = 0.5 * self.duration
        return self.distance(t) if t <= half else 2.0 * self.one_way - self.distance(t)


def drive(km: float, seed: int, reach: float):
    """(trajectory, scan count, a function k -> Scan of sweep k) for a drive of ``km`` km by
    ``LIDAR`` with hits to ``reach`` (m)."""
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    one_way = 500.0 * km
    trajectory = OutAndBack(start_x=20.0, one_way=one_way, duration=one_way * 2.0 / (13.0 * 2 / np.pi))
    street = StreetConfig(length=one_way + 60.0, seed=seed, pole_spacing=(4.0, 8.0),
                          tree_spacing=(4.0, 8.0), car_gap=(0.5, 3.0), building_length=(4.0, 8.0))
    intersector = RayMeshIntersector(make_scene("street", street))
    lidar = replace(LIDAR, max_range=reach)
    count = int(trajectory.duration * LIDAR.rate)

    def sweep(k: int) -> Scan:
        rng = np.random.default_rng([seed, k])
        start, end = trajectory.pose(k / LIDAR.rate), trajectory.pose((k + 1) / LIDAR.rate)
        s = scan(intersector, start, lidar, rng, pose_end=end)
        return Scan(s.points, s.times, k / LIDAR.rate, start)

    return trajectory, count, sweep


def rss_field(pid: int, field: str) -> float:
    """A number of /proc/PID/status (kB for the memory fields)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return float(line.split()[1])
    return 0.0


def rss_mb(pid: int, field: str = "VmRSS") -> float:
    return rss_field(pid, field) / 1024.0


def growth(rows: list[dict], key: str, half_km: float) -> tuple[float, float]:
    """Slope of ``key`` (MB) per km on the way out and on the way back (least squares)."""
    out = [r for r in rows if r["km"] <= half_km]
    back = [r for r in rows if r["km"] > half_km]

    def slope(part):
        if len(part) < 2:
            return float("nan")
        return float(np.polyfit([r["km"] for r in part], [r[key] for r in part], 1)[0])

    return slope(out), slope(back)


def run_map(cfg, km: float, seed: int, reach: float, out: Path) -> dict:
    from hessianforge_ros.pipeline import map_sequence

    trajectory, count, sweep = drive(km, seed, reach)
    rows = []

    def sample(mapper, s: Scan):
        k = int(round(s.stamp * LIDAR.rate))
        if k % MAP_SAMPLE_EVERY and k != count - 1:
            return
        parts = {name: b / 2**20 for name, b in mapper.memory().items()}
        regions = mapper.regions()
        regions["disk_mb"] = regions.pop("disk_bytes") / 2**20
        own = rss_mb(os.getpid())
        rows.append({"scan": k, "km": trajectory.driven(s.stamp) / 1000.0,
                     "leaves": mapper.trainer.field.octree.num_leaves(),
                     "rss_mb": own, "peak_mb": rss_mb(os.getpid(), "VmHWM"),
                     "front_end_rss_mb": tree_rss_mb(os.getpid()) - own, **parts, **regions})
        atomic.write_text(out / "map_rows.json", json.dumps(rows))  # kept if the run dies

    started = time.perf_counter()
    result = map_sequence(cfg, (sweep(k) for k in range(count)), total=count, final_steps=0,
                          on_scan=sample, source="bench drive")
    drive_s = time.perf_counter() - started
    before_save = rows[-1]["peak_mb"]  # at the last scan, before the whole mesh
    t0 = time.perf_counter()
    atomic.export_mesh(result.mesh, out / "map_mesh.ply")
    return {"rows": rows, "scans": count, "drive_s": drive_s, "peak_rss_drive_mb": before_save,
            "region_edge": result.mapper.submaps.edge,
            "peak_rss_with_mesh_mb": rss_mb(os.getpid(), "VmHWM"), "mesh_faces": int(len(result.mesh.faces)),
            "save_s": time.perf_counter() - t0 + result.timing.get("meshing_s", 0.0)}


def run_node(settings: Path, km: float, seed: int, reach: float, out: Path, laps: int = 1) -> dict:
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from msg_adapters.point_cloud2 import to_point_cloud2

    trajectory, count, sweep = drive(km, seed, reach)
    print(f"node: simulating {count} scans ...", flush=True)
    clouds = [to_point_cloud2(s.points, 100.0 + s.stamp, "lidar", times=s.times)
              for s in (sweep(k) for k in range(count))]
    total = laps * count

    def km_at(k: int) -> float:
        return (k // count * 2.0 * trajectory.one_way + trajectory.driven(k % count / LIDAR.rate)) / 1000.0
    domain = random.randint(1, 100)
    env = ros_env(domain)
    log = open(out / "mapper.log", "w")
    node = subprocess.Popen([str(LIB / "mapper"), "--ros-args", "--params-file", str(settings),
                             "-p", f"node.output_dir:={out / 'node'}", "-p", "node.status_period:=5.0"],
                            stdout=log, stderr=subprocess.STDOUT, env=env)
    watcher = Watcher(domain)  # subscribes to the mesh, so the node meshes
    publisher = watcher.node.create_publisher(PointCloud2, "/points",
                                              QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT))
    from nav_msgs.msg import Odometry

    latest = {}  # the newest odometry: its position in the odometry frame (the first scan's)
    watcher.node.create_subscription(
        Odometry, "/mapper/odometry",
        lambda m: latest.update(stamp=m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec,
                                xyz=np.array([m.pose.pose.position.x, m.pose.pose.position.y,
                                              m.pose.pose.position.z])),
        QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    first = np.linalg.inv(trajectory.pose(0.0))

    def drift() -> float:
        """Metres between the newest odometry pose and the ground truth at its time."""
        if "stamp" not in latest:
            return float("nan")
        t = (latest["stamp"] - 100.0) % (count / LIDAR.rate)
        return float(np.linalg.norm(latest["xyz"] - (first @ trajectory.pose(t))[:3, 3]))
    rows, stop = [], threading.Event()
    published = [0]
    phase = ["drive"]
    peaks = {f"{p}_{f}": 0.0 for p in ("drive", "shutdown") for f in ("VmRSS", "RssAnon")}

    def peak_sampler():
        while node.poll() is None and not stop.is_set():
            for field in ("VmRSS", "RssAnon"):
                key = f"{phase[0]}_{field}"
                peaks[key] = max(peaks[key], tree_rss_mb(node.pid, field))
            time.sleep(0.25)

    def sampler():
        while not stop.wait(NODE_SAMPLE_S):
            k = published[0]
            found = STATUS.findall((out / "mapper.log").read_text(errors="replace"))
            status = found[-1] if found else ("0",) * 11
            rows.append({"scan": k, "km": km_at(k), "rss_mb": tree_rss_mb(node.pid),
                         "anon_mb": tree_rss_mb(node.pid, "RssAnon"),
                         "threads": int(rss_field(node.pid, "Threads")), "received": int(status[0]),
                         "ingested": int(status[1]), "dropped": int(status[3]), "steps": int(status[10]),
                         "drift_m": drift()})
            atomic.write_text(out / "node_rows.json", json.dumps(rows))  # kept if the run dies

    try:
        deadline = time.monotonic() + 180.0
        while publisher.get_subscription_count() == 0:
            if node.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the node did not subscribe:\n" + (out / "mapper.log").read_text()[-3000:])
            time.sleep(0.2)
        time.sleep(2.0)
        threading.Thread(target=sampler, daemon=True).start()
        threading.Thread(target=peak_sampler, daemon=True).start()
        t0 = time.monotonic()
        for k in range(total):
            cloud = clouds[k % count]
            cloud.header.stamp.sec, cloud.header.stamp.nanosec = 100 + k // 10, (k % 10) * 100_000_000
            due = t0 + k / LIDAR.rate
            time.sleep(max(0.0, due - time.monotonic()))
            publisher.publish(cloud)
            published[0] = k + 1
        drive_s = time.monotonic() - t0
        time.sleep(1.0)
        phase[0] = "shutdown"
        stop_s, _ = stop_node(node, 0.0, 600.0)
        stop.set()
    finally:
        stop.set()
        if node.poll() is None:
            node.kill()
        log.close()
        watcher.close()
    _, s = last_status(node, out / "mapper.log")
    return {"rows": rows, "scans": total, "laps": laps, "received": int(s[0]), "ingested": int(s[1]),
            "dropped": int(s[3]), "failed": int(s[5]), "drive_s": drive_s, "stop_to_exit_s": stop_s,
            "peak_mb": peaks}


def report(result: dict) -> str:
    km, half = result["km"], result["km"] / 2.0
    lines = [f"# Memory on a {km:g} km drive, out and back ({LIDAR.beams}-beam LiDAR at 10 Hz, "
             f"hits to {result['lidar']['max_range']:g} m)", ""]
    if "map" in result:
        m = result["map"]
        parts = ["rss_mb", "front_end_rss_mb", "octree", "adam", "replay", "hit_map", "mesh_cache", "poses",
                 "disk_mb"]
        lines += [f"`map` engine: {m['scans']} scans in {m['drive_s']:.0f} s; peak resident "
                  f"{m['peak_rss_drive_mb']:.0f} MB driving, {m['peak_rss_with_mesh_mb']:.0f} MB with the "
                  f"whole mesh ({m['mesh_faces']} faces) saved", "",
                  "| km | leaves | " + " | ".join(parts) + " |", "|" + "---:|" * (len(parts) + 2)]
        for r in m["rows"]:
            lines.append(f"| {r['km']:.2f} | {r['leaves']} | " + " | ".join(f"{r[p]:.1f}" for p in parts) + " |")
        last = m["rows"][-1] if m["rows"] else {}
        lines += ["", f"regions (of {m.get('region_edge', 0):.1f} m): {last.get('regions_resident', 0)} in memory, "
                      f"{last.get('regions_swapped', 0)} on disk at the end; {last.get('swaps_out', 0)} swapped "
                      f"out, {last.get('swaps_in', 0)} back in"]
        lines += ["", "| MB per km | out | back |", "|---|---:|---:|"]
        for p in parts + ["leaves"]:
            o, b = growth(m["rows"], p, half)
            lines.append(f"| {p} | {o:.1f} | {b:.1f} |")
        lines.append("")
    if "node" in result:
        n = result["node"]
        laps = n.get("laps", 1)
        o, b = growth(n["rows"], "rss_mb", half if laps == 1 else km)
        pk = n["peak_mb"]
        parts = ("out", "back") if laps == 1 else ("the first lap", "the later laps")
        lines += [f"node: {laps} lap(s), {n['received']} of {n['scans']} scans received, {n['ingested']} "
                  f"ingested, {n['dropped']} dropped; peak resident (node and front end) "
                  f"{pk['drive_VmRSS']:.0f} MB driving ({pk['drive_RssAnon']:.0f} MB anonymous), "
                  f"{pk['shutdown_VmRSS']:.0f} MB shutting down ({pk['shutdown_RssAnon']:.0f} MB anonymous); "
                  f"{o:.1f} MB per km {parts[0]}, {b:.1f} MB per km {parts[1]}; SIGINT -> exit "
                  f"{n['stop_to_exit_s']:.1f} s", ""]
        lines += ["| scan | km | resident MB | anonymous MB | threads | received | ingested | dropped | steps | drift m |",
                  "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        lines += [f"| {r['scan']} | {r['km']:.2f} | {r['rss_mb']:.0f} | {r.get('anon_mb', float('nan')):.0f} | "
                  f"{r['threads']} | {r['received']} | "
                  f"{r['ingested']} | {r['dropped']} | {r['steps']} | {r.get('drift_m', float('nan')):.2f} |"
                  for r in n["rows"]]
    return "\n".join(lines) + "\n"


def plot(result: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    if "map" in result:
        rows = result["map"]["rows"]
        x = [r["scan"] / LIDAR.rate for r in rows]
        for key in ("rss_mb", "octree", "adam", "replay", "hit_map", "mesh_cache"):
            ax.plot(x, [r[key] for r in rows], label=f"map: {key}")
    if "node" in result:
        rows = result["node"]["rows"]
        ax.plot([r["scan"] / LIDAR.rate for r in rows], [r["rss_mb"] for r in rows], "k--", label="node: resident")
    turn = result["map"]["scans"] / LIDAR.rate / 2 if "map" in result else None
    if turn:
        ax.axvline(turn, color="grey", lw=0.8)
        ax.text(turn, ax.get_ylim()[1] * 0.95, " turn back", color="grey")
    ax.set_xlabel("drive time (s)")
    ax.set_ylabel("MB")
    laps = result.get("node", {}).get("laps", 1)
    ax.set_title(f"Memory on a {result['km']:g} km drive, out and back" + (f", {laps} times" if laps > 1 else ""))
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    atomic.save_png(fig, path, dpi=110)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--km", type=float, default=4.0, help="length of the drive, out and back (km)")
    parser.add_argument("--laps", type=int, default=1, help="drives of the node over the same street (a soak)")
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--lidar-range", type=float, default=LIDAR.max_range,
                        help="the simulated LiDAR's reach (m); hits farther than sampling.max_range are dropped")
    parser.add_argument("--out", type=Path, default=Path("out/bench_memory"))
    parser.add_argument("--params", type=Path, default=None, help="settings (default: cheap training)")
    parser.add_argument("--skip-map", action="store_true")
    parser.add_argument("--skip-node", action="store_true")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    settings = args.params
    if settings is None:
        settings = args.out / "settings.yaml"
        settings.write_text(yaml.safe_dump({"/**": {"ros__parameters": CHEAP}}))
    result = {"km": args.km, "lidar": {"beams": LIDAR.beams, "columns": LIDAR.columns, "max_range": args.lidar_range}}
    if not args.skip_map:
        result["map"] = run_map(load_config(settings), args.km, args.seed, args.lidar_range, args.out)
    if not args.skip_node:
        result["node"] = run_node(settings, args.km, args.seed, args.lidar_range, args.out, args.laps)
    text = report(result)
    print(text)
    atomic.write_text(args.out / "memory.md", text)
    atomic.write_text(args.out / "memory.json", json.dumps(result, indent=1))
    plot(result, args.out / "memory.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The node online: a simulated street replayed in real time into the running node over DDS.

    python bench/bench_online.py [--out DIR] [--frames 100] [--seed 3] [--params FILE]

Run it in the built environment (``make bench-online``). It

1. simulates a street (the node benchmark's 124k-point LiDAR, 64 x 2048 at 10 Hz, motion-distorted,
   2 cm range noise) as a KITTI folder and a rosbag2;
2. starts the installed ``mapper`` with the node's profile for this device (or ``--params``),
   replays the bag at its recorded rate (10 Hz) with the ``replay`` tool, and subscribes to
   ``~/odometry`` and ``~/mesh`` as RViz would (so the node meshes), timing the delay from a scan's
   pose to the first mesh that includes it; it samples the resident memory of the node and its
   front-end process;
3. stops the node right after the last scan (SIGINT): it ingests what is in flight, runs its final
   steps within ``node.shutdown_timeout`` and saves mesh.ply (or map.pt where the mesh would not
   fit the timeout: the bench then meshes it with the ``mesh`` tool, as the node's log says);
4. maps the same scans offline with ``map`` and the same settings, odometry poses: once with as
   many training steps as the node took (its compute), once with unlimited time
   (``trainer.steps_per_scan`` steps a scan, then the final steps);
5. scores both meshes, in the ground truth's frame, against the ground truth the scans observed
   (sampled within 0.5 m of a hit: ``metrics.observed_part``), F-score at 10 cm.

Prints a table and writes DIR/online.json and DIR/online.md (atomically).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from hessianforge_ros import atomic, metrics  # noqa: E402
from hessianforge_ros.config import MapperConfig, config_from_flat, to_flat  # noqa: E402
from hessianforge_ros.params_file import load_config  # noqa: E402
from hessianforge_ros.profiles import PROFILES  # noqa: E402
from hessianforge_ros.datasets.kitti import KittiSequence  # noqa: E402
from hessianforge_ros.trajectory import pose_at  # noqa: E402

LIB = REPO / "install" / "hessianforge_ros" / "lib" / "hessianforge_ros"
STATUS = re.compile(r"status: scans (\d+) received, (\d+) ingested \((\d+) thinned\), (\d+) dropped, "
                    r"(\d+) malformed, (\d+) failed, (\d+) in flight \| front end (\d+) ms a scan, "
                    r"share ([\d.]+) \| training ([\d.]+) steps/s, (\d+) steps")
FINAL = re.compile(r"final steps: (\d+)/(\d+) in ([\d.]+) s")


def ros_env(domain: int) -> dict:
    env = dict(os.environ)
    env.update({"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(domain),
                "FASTRTPS_DEFAULT_PROFILES_FILE": str(REPO / "params" / "fastdds.xml"),
                "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp", "PYTHONUNBUFFERED": "1",
                "RCUTILS_COLORIZED_OUTPUT": "0"})
    return env


def tree_rss_mb(pid: int, field: str = "VmRSS") -> float:
    """Resident memory (MB) of a process and its children: all of it (``VmRSS``), or only its
    anonymous memory (``RssAnon``: without the pages of files it maps, which the kernel can drop)."""
    total = 0
    pids = [pid]
    try:
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
        pids += [int(c) for c in children]
    except OSError:
        pass
    for p in pids:
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith(field + ":"):
                    total += int(line.split()[1])
        except OSError:
            pass
    return total / 1024.0


def stop_node(node: subprocess.Popen, peak: float, timeout: float) -> tuple[float, float]:
    """SIGINT the node and wait for its exit: (seconds it took, the peak resident MB so far and
    during the shutdown); RuntimeError when it outlasts ``timeout`` s (it is killed)."""
    stop_at = time.monotonic()
    node.send_signal(signal.SIGINT)
    while node.poll() is None:
        peak = max(peak, tree_rss_mb(node.pid))
        time.sleep(0.25)
        if time.monotonic() - stop_at > timeout:
            node.kill()
            raise RuntimeError(f"the node did not exit within {timeout:.0f} s of SIGINT")
    return time.monotonic() - stop_at, peak


def last_status(node: subprocess.Popen, log: Path) -> tuple[str, tuple]:
    """(the node's log, the fields of its last status line); RuntimeError when it failed."""
    text = log.read_text()
    found = STATUS.findall(text)
    if node.returncode != 0 or not found:
        raise RuntimeError(f"the node failed (exit {node.returncode}):\n{text[-3000:]}")
    return text, found[-1]


class Watcher:
    """An rclpy node in this process: when each pose and each mesh arrived (wall time)."""

    def __init__(self, domain: int):
        import rclpy
        from nav_msgs.msg import Odometry
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from visualization_msgs.msg import MarkerArray

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node("bench_online_watcher", context=self.context)
        self.poses: dict[int, float] = {}  # pose stamp (ns) -> arrival
        self.meshes: list[tuple[int, float]] = []  # (mesh stamp ns, arrival)
        stamp_ns = lambda s: s.sec * 10**9 + s.nanosec  # noqa: E731
        self.node.create_subscription(
            Odometry, "/mapper/odometry",
            lambda m: self.poses.setdefault(stamp_ns(m.header.stamp), time.monotonic()),
            QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE))
        self.node.create_subscription(
            MarkerArray, "/mapper/mesh",
            lambda m: self.meshes.append((max((stamp_ns(k.header.stamp) for k in m.markers), default=0),
                                          time.monotonic())),
            QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL))
        from rclpy.executors import SingleThreadedExecutor
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def delays(self) -> list[float]:
        """Seconds from each pose's arrival to the first mesh that includes it."""
        out = []
        for stamp, arrived in sorted(self.poses.items()):
            later = [t for s, t in self.meshes if s >= stamp and t >= arrived]
            if later:
                out.append(min(later) - arrived)
        return out

    def close(self):
        import rclpy
        self._stop.set()
        self._thread.join(2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def run_online(seq: Path, settings: Path, out: Path, env: dict) -> dict:
    """The node on the replayed bag; its log's last status line, memory and delays."""
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("mesh.ply", "map.pt"):  # an earlier run's save would pass for this one's
        (out / stale).unlink(missing_ok=True)
    log = open(out / "mapper.log", "w")
    node = subprocess.Popen([str(LIB / "mapper"), "--ros-args", "--params-file", str(settings),
                             "-p", f"node.output_dir:={out}", "-p", "node.status_period:=1.0"],
                            stdout=log, stderr=subprocess.STDOUT, env=env)
    watcher = Watcher(int(env["ROS_DOMAIN_ID"]))
    peak = 0.0
    try:
        replay = subprocess.Popen([str(LIB / "replay"), str(seq / "bag"), "--topics", "/points",
                                   "--rate", "1.0", "--wait-for-subscribers", "--wait-timeout", "120"],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)
        started = None
        while replay.poll() is None:
            peak = max(peak, tree_rss_mb(node.pid))
            if started is None and watcher.poses:
                started = time.monotonic()
            time.sleep(0.25)
        replay_out = replay.stdout.read()
        if replay.returncode != 0:
            raise RuntimeError(f"replay failed:\n{replay_out}")
        drive_s = time.monotonic() - (started or time.monotonic())
        time.sleep(0.5)
        stop_s, peak = stop_node(node, peak, 300.0)
    finally:
        if node.poll() is None:
            node.kill()
        log.close()
        delays = watcher.delays()
        watcher.close()
    text, s = last_status(node, out / "mapper.log")
    final = FINAL.findall(text)
    saved = mesh_saved_map(out, env)
    return {"received": int(s[0]), "ingested": int(s[1]), "thinned": int(s[2]), "dropped": int(s[3]),
            "malformed": int(s[4]), "failed": int(s[5]), "front_end_ms": int(s[7]),
            "share_last": float(s[8]), "training_steps_per_s": float(s[9]), "steps_online": int(s[10]),
            "final_steps": int(final[-1][0]) if final else 0,
            "drive_s": drive_s, "stop_to_exit_s": stop_s, "peak_rss_mb": peak, "saved": saved,
            "pose_to_mesh_s": {"median": float(np.median(delays)) if delays else None,
                               "max": float(np.max(delays)) if delays else None,
                               "count": len(delays)}}


def mesh_saved_map(out: Path, env: dict) -> str:
    """What the node saved at shutdown. Where its whole mesh would not have fitted
    ``node.shutdown_timeout`` it saved map.pt instead (``node.shutdown_save``); that map is then
    meshed as its log says, with the ``mesh`` tool (refined, as ``~/save_mesh`` does), into
    ``out``/mesh.ply."""
    if (out / "mesh.ply").exists():
        return "mesh.ply"
    if not (out / "map.pt").exists():
        raise RuntimeError(f"the node saved neither mesh.ply nor map.pt in {out}")
    started = time.perf_counter()
    done = subprocess.run([str(LIB / "mesh"), str(out / "map.pt"), "--out", str(out / "mesh.ply")],
                          capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"mesh failed on the node's map.pt:\n{done.stderr[-3000:]}")
    return f"map.pt, meshed after the node's exit by the mesh tool in {time.perf_counter() - started:.0f} s"


def run_offline(seq: Path, settings: Path, out: Path, env: dict, overrides: list[str]) -> dict:
    """``map`` on the same scans and settings (odometry poses), with ``overrides`` (KEY=VALUE)."""
    started = time.perf_counter()
    done = subprocess.run([str(LIB / "map"), str(seq), "--params", str(settings), "--poses", "odometry",
                           "--out", str(out), *[x for o in overrides for x in ("--set", o)]],
                          capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"map failed:\n{done.stderr[-3000:]}")
    run = json.loads((out / "run.json").read_text())
    return {"time_s": time.perf_counter() - started, "steps": run["steps"], "peak_rss_mb": run["peak_rss_mb"]}


def anchor_of(seq: KittiSequence) -> np.ndarray:
    """T_world_odometry: the ground truth at the first pose's time (odometry deskews to the end of
    the first sweep)."""
    first = seq[0]
    t0 = seq.stamps[0] + (float(first.times.max()) if first.times is not None and len(first.times) else 0.0)
    return pose_at(seq.stamps, seq.poses, t0)


def hits_of(seq: KittiSequence, stride: int = 4) -> np.ndarray:
    """Every ``stride``-th hit of every scan, world frame (the ground truth's)."""
    parts = []
    for i in range(len(seq)):
        frame = seq[i]
        parts.append(frame.points[::stride] @ frame.pose[:3, :3].T + frame.pose[:3, 3])
    return np.concatenate(parts)


def score(mesh_path: Path, transform: np.ndarray | None, gt_points: np.ndarray) -> dict:
    mesh = metrics.load_mesh(mesh_path)
    if transform is not None:
        mesh.apply_transform(transform)
    m = metrics.evaluate_mesh(mesh, gt_points, metrics.EvalConfig(threshold=0.1, samples=2_000_000))
    return {**m.to_dict(), "faces": int(len(mesh.faces))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench_online"), help="output folder")
    parser.add_argument("--frames", type=int, default=100, help="simulated scans (10 per second)")
    parser.add_argument("--seed", type=int, default=3, help="street layout and sensor noise seed")
    parser.add_argument("--columns", type=int, default=2048, help="LiDAR firings per revolution")
    parser.add_argument("--params", type=Path, default=None,
                        help="ROS params YAML for both runs (default: the node's profile here)")
    parser.add_argument("--skip-offline", action="store_true", help="only the online run")
    args = parser.parse_args(argv)
    if not (LIB / "mapper").exists():
        print(f"bench_online: {LIB / 'mapper'} is missing: build first (make build)", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    seq_dir = args.out / "street"
    if not (seq_dir / "bag").exists():
        from hessianforge_ros.tools import simulate
        simulate.main(["--frames", str(args.frames), "--seed", str(args.seed), "--noise", "0.02",
                       "--columns", str(args.columns), "--distortion", "--out", str(seq_dir), "--bag"])
    import torch
    if args.params:
        cfg = load_config(args.params)
        profile = str(args.params)
    else:
        profile = "paper" if torch.cuda.is_available() else "cpu"
        cfg = config_from_flat({**to_flat(MapperConfig()), **PROFILES[profile]})
    settings = args.out / "settings.yaml"
    flat = {k: v for k, v in to_flat(cfg).items() if not k.startswith("node.")}
    atomic.write_text(settings, yaml.safe_dump({"/**": {"ros__parameters": flat}}))

    env = ros_env(random.randint(1, 100))
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID",
                                           "FASTRTPS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION")})
    print(f"online: replaying {args.frames} scans at 10 Hz into the node (settings: {profile})", flush=True)
    online = run_online(seq_dir, settings, args.out / "online", env)
    print(json.dumps(online), flush=True)
    offline = same_steps = None
    if not args.skip_offline:
        # the node's compute: its steps during the drive spread over the scans, the rest final
        per_scan = max(1, round(online["steps_online"] / max(1, online["ingested"])))
        final = max(0, online["steps_online"] + online["final_steps"] - per_scan * args.frames)
        print(f"offline: map with the same settings and the node's steps ({per_scan} a scan, "
              f"{final} final)", flush=True)
        same_steps = run_offline(seq_dir, settings, args.out / "offline_same_steps", env,
                                 [f"trainer.steps_per_scan={per_scan}", f"trainer.final_steps={final}"])
        print("offline: map with the same settings, unlimited time", flush=True)
        offline = run_offline(seq_dir, settings, args.out / "offline", env, [])

    seq = KittiSequence(seq_dir)
    gt = metrics.load_mesh(seq_dir / "gt_mesh.ply")
    gt_points = metrics.observed_part(gt, hits_of(seq))
    online["metrics"] = score(args.out / "online" / "mesh.ply", anchor_of(seq), gt_points)
    for run, folder in ((same_steps, "offline_same_steps"), (offline, "offline")):
        if run is not None:
            run["metrics"] = score(args.out / folder / "mesh.ply", None, gt_points)

    rows = [("online (node, 10 Hz)", online), ("offline (map, the node's steps)", same_steps),
            ("offline (map, unlimited time)", offline)]
    lines = ["| run | scans in / ingested / thinned / dropped | steps | steps/s | pose->mesh s | "
             "peak MB | acc. cm | comp. cm | C-L1 m | prec. % | rec. % | F % |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in rows:
        if r is None:
            continue
        m = r["metrics"]
        counts = (f"{r['received']} / {r['ingested']} / {r['thinned']} / {r['dropped']}"
                  if "received" in r else "all")
        steps = r["steps_online"] + r["final_steps"] if "steps_online" in r else r["steps"]
        rate = f"{r['training_steps_per_s']:.1f}" if "training_steps_per_s" in r else ""
        delay = (f"{r['pose_to_mesh_s']['median']:.1f} (max {r['pose_to_mesh_s']['max']:.1f})"
                 if r.get("pose_to_mesh_s", {}).get("median") is not None else "")
        lines.append(f"| {name} | {counts} | {steps} | {rate} | {delay} | {r['peak_rss_mb']:.0f} | "
                     f"{m['accuracy_cm']:.2f} | {m['completeness_cm']:.2f} | {m['chamfer_l1_m']:.4f} | "
                     f"{m['precision']:.1f} | {m['recall']:.1f} | {m['f_score']:.1f} |")
    if online["saved"] != "mesh.ply":
        lines.append(f"\nThe node saved {online['saved']}.")
    table = "\n".join(lines)
    print(table)
    atomic.write_text(args.out / "online.md", table + "\n")
    atomic.write_text(args.out / "online.json", json.dumps(
        {"frames": args.frames, "seed": args.seed, "columns": args.columns, "settings": flat,
         "profile": profile, "online": online, "offline_same_steps": same_steps, "offline": offline,
         "observed_gt_points": int(len(gt_points))}, indent=2) + "\n")
    print(f"wrote {args.out / 'online.json'} and {args.out / 'online.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Simulate a LiDAR drive through a procedural scene and write it as a KITTI sequence with ground truth.

Scenes (``--scene``): ``street`` (buildings, cars, poles and trees along a road), ``square`` (a
wide parking lot ringed by far facades: :mod:`hessianforge_ros.simulation.square`) and ``hills``
(a rolling road between banks, with retaining walls, guard rails and vegetation; the sensor
follows the terrain: :mod:`hessianforge_ros.simulation.hills`).

Output folder::

    velodyne/NNNNNN.bin        float32 x y z intensity, sensor frame (m)
    velodyne_times/NNNNNN.bin  float32 per-point time (s) relative to the scan stamp (all 0
                               without --distortion: the sweep is then taken from one pose)
    times.txt                  scan stamps (s), 1 / rate apart, the first at 0
    poses.txt, calib.txt       T_world_lidar at each scan start (Tr = identity, so camera = LiDAR poses)
    gt_mesh.ply                the scene's surface, in the same world frame as poses.txt
    scene.json                 every setting used, seed included

Poses are in the street's world frame (not relative to the first scan), so gt_mesh.ply and the poses
line up without any alignment.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm
from trimesh.ray.ray_pyembree import RayMeshIntersector

from hessianforge_ros.atomic import export_mesh, write_text
from hessianforge_ros.params_file import parse_assignments
from hessianforge_ros.datasets.kitti import Frame, write_kitti_sequence
from hessianforge_ros.simulation.lidar import LidarConfig, scan
from hessianforge_ros.simulation import SCENES, make_scene
from hessianforge_ros.simulation.hills import HillsConfig, ground_height, ground_slope
from hessianforge_ros.simulation.street import StreetConfig


@dataclass
class Trajectory:
    """The sensor path: along +x, pulling away from rest to ``speed`` over ``ramp`` seconds, with a
    gentle lateral sway and small yaw changes (as a car drives; also what odometry expects: a sensor
    that starts at full speed gives KISS-ICP a first undeskewed scan to match against).

    Lengths in metres, times in seconds, angles in radians.
    """

    start_x: float = 20.0
    speed: float = 8.0  # m/s once up to speed
    ramp: float = 1.5  # s of constant acceleration from rest
    height: float = 1.73  # sensor above the road
    sway_amplitude: float = 0.4  # lateral offset from y = 0
    sway_wavelength: float = 48.0  # m of travel per sway period
    yaw_amplitude: float = 0.02  # on top of the path heading
    yaw_period: float = 4.3

    def distance(self, t: float) -> float:
        """Metres travelled after ``t`` seconds."""
        if t < self.ramp:
            return 0.5 * self.speed / self.ramp * t * t
        return self.speed * (t - 0.5 * self.ramp)

    def pose(self, t: float) -> np.ndarray:
        """T_world_sensor (4, 4) at time ``t`` (s) since the start."""
        d = self.distance(t)
        k = 2.0 * np.pi / self.sway_wavelength
        heading = np.arctan(self.sway_amplitude * k * np.cos(k * d))
        yaw = heading + self.yaw_amplitude * np.sin(2.0 * np.pi * t / self.yaw_period)
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
        pose[:3, 3] = [self.start_x + d, self.sway_amplitude * np.sin(k * d), self.height]
        return pose


@dataclass
class TerrainTrajectory(Trajectory):
    """A ``Trajectory`` that keeps ``height`` above a terrain and pitches with its slope along
    the road (``hills``)."""

    terrain: HillsConfig | None = None

    def pose(self, t: float) -> np.ndarray:
        pose = super().pose(t)
        x, y = pose[0, 3], pose[1, 3]
        pose[2, 3] = float(ground_height(self.terrain, x, y)) + self.height
        pitch = Rotation.from_euler("y", -np.arctan(ground_slope(self.terrain, x))).as_matrix()
        pose[:3, :3] = pose[:3, :3] @ pitch
        return pose


def _frames(mesh, trajectory: Trajectory, lidar_cfg: LidarConfig, count: int, distortion: bool,
            rng: np.random.Generator) -> Iterator[Frame]:
    """Scan ``count`` sweeps along the trajectory; each frame's pose is the pose at its scan start.

    Without ``distortion`` the whole sweep is taken from the start pose, so every point's time is
    the stamp (0): firing times there would tell odometry to deskew a sweep that has no motion in it
    (KISS-ICP on the 100-scan street: 0.34 m off after 73 m with them, 0.06 m without).
    """
    intersector = RayMeshIntersector(mesh)
    for k in range(count):
        start = trajectory.pose(k / lidar_cfg.rate)
        end = trajectory.pose((k + 1) / lidar_cfg.rate) if distortion else None
        sweep = scan(intersector, start, lidar_cfg, rng, pose_end=end)
        times = sweep.times if distortion else np.zeros_like(sweep.times)
        yield Frame(points=sweep.points, intensity=sweep.intensity, times=times,
                    stamp=k / lidar_cfg.rate, pose=start, index=k)


def _street_settings(items: list[str]) -> dict:
    """``--street KEY=VALUE`` items -> StreetConfig keyword arguments (lists become ranges)."""
    settable = {f.name for f in dataclasses.fields(StreetConfig)} - {"length", "seed"}
    settings = parse_assignments(items, "--street")
    for key in settings:
        if key not in settable:
            raise ValueError(f"--street {key}: not a street setting (one of {', '.join(sorted(settable))}; "
                             "the length follows from --frames and --speed, the seed is --seed)")
    return {k: tuple(v) if isinstance(v, list) else v for k, v in settings.items()}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="simulate",
        description="Drive a simulated spinning LiDAR through a seeded procedural scene and write the scans "
                    "as a KITTI odometry sequence, with the ground-truth mesh (gt_mesh.ply) and the "
                    "settings (scene.json).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="output folder (created; an earlier sequence there is replaced)")
    parser.add_argument("--scene", choices=list(SCENES), default="street", help="what is driven through")
    parser.add_argument("--frames", type=int, default=50, help="number of scans")
    parser.add_argument("--seed", type=int, default=0, help="seed of the street layout and of the sensor noise")
    sensor = LidarConfig()  # the defaults: a Velodyne HDL-64E at 10 Hz
    parser.add_argument("--noise", type=float, default=sensor.range_noise,
                        help="std of the range noise along each ray (m)")
    parser.add_argument("--beams", type=int, default=sensor.beams,
                        help="vertical beams, evenly spaced from --fov-up to --fov-down")
    parser.add_argument("--fov-up", type=float, default=sensor.fov_up, help="elevation of the top beam (deg)")
    parser.add_argument("--fov-down", type=float, default=sensor.fov_down,
                        help="elevation of the bottom beam (deg)")
    parser.add_argument("--columns", type=int, default=sensor.columns, help="firings per revolution")
    parser.add_argument("--rate", type=float, default=sensor.rate,
                        help="revolutions (scans) per second (Hz)")
    parser.add_argument("--speed", type=float, default=8.0, help="driving speed (m/s)")
    parser.add_argument("--dropout", type=float, default=sensor.dropout,
                        help="probability that a return is lost")
    parser.add_argument("--min-range", type=float, default=sensor.min_range, help="minimum range (m)")
    parser.add_argument("--max-range", type=float, default=sensor.max_range, help="maximum range (m)")
    parser.add_argument("--street", action="append", default=[], metavar="KEY=VALUE",
                        help="a street layout setting of simulation.street.StreetConfig, e.g. road_width=8 or "
                             "'building_height=[10, 30]' (a range lo, hi), YAML value syntax; repeatable")
    parser.add_argument("--distortion", action="store_true",
                        help="move the sensor during each sweep (points in the sensor frame at their capture time)")
    parser.add_argument("--bag", action="store_true",
                        help="also write a ROS 2 bag of the sequence into the output folder")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit code."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.frames < 1 or args.speed < 0:
        parser.error(f"--frames must be >= 1 and --speed >= 0, got {args.frames} and {args.speed}")
    try:
        lidar_cfg = LidarConfig(beams=args.beams, fov_up=args.fov_up, fov_down=args.fov_down,
                                columns=args.columns, rate=args.rate, range_noise=args.noise,
                                dropout=args.dropout, min_range=args.min_range, max_range=args.max_range)
    except ValueError as error:
        parser.error(str(error))
    trajectory = Trajectory(speed=args.speed)
    travel = args.speed * args.frames / lidar_cfg.rate
    if args.street and args.scene != "street":
        parser.error(f"--street settings apply to --scene street, not {args.scene}")
    layout, _ = SCENES[args.scene]
    try:
        street_cfg = layout(length=2.0 * trajectory.start_x + travel, seed=args.seed,
                            **_street_settings(args.street))
    except ValueError as error:
        parser.error(str(error))
    if args.scene == "hills":
        trajectory = TerrainTrajectory(speed=args.speed, terrain=street_cfg)

    out_dir: Path = args.out
    out_dir.mkdir(parents=True, exist_ok=True)
    mesh = make_scene(args.scene, street_cfg)
    rng = np.random.default_rng([args.seed, 1])
    frames = _frames(mesh, trajectory, lidar_cfg, args.frames, args.distortion, rng)
    write_kitti_sequence(out_dir, tqdm(frames, total=args.frames, desc="simulate", unit="scan"))

    export_mesh(mesh, out_dir / "gt_mesh.ply")
    scene = {
        "seed": args.seed,
        "frames": args.frames,
        "distortion": args.distortion,
        "scene": args.scene,
        args.scene: dataclasses.asdict(street_cfg),
        "lidar": dataclasses.asdict(lidar_cfg),
        "trajectory": {k: v for k, v in dataclasses.asdict(trajectory).items() if k != "terrain"},
    }
    write_text(out_dir / "scene.json", json.dumps(scene, indent=2) + "\n")
    if args.bag:
        from hessianforge_ros.datasets.rosbag import write_bag
        write_bag(out_dir)
    print(f"simulate: wrote {args.frames} scans, gt_mesh.ply ({len(mesh.faces)} faces) and scene.json to {out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

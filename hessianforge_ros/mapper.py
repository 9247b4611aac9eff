"""The ROS-free mapping pipeline: odometry -> incremental SDF training -> meshing -> refinement.

The node and the offline ``map`` tool both drive a ``Mapper``; the node only adds threads, timers,
topics and services. ``register`` is cheap (odometry) and runs on every scan; ``integrate`` is the
expensive training and may run in another thread; meshing works on a frozen snapshot of the field,
so it never blocks training for long.
"""
from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import torch
import trimesh

from . import atomic
from .config import MapperConfig, config_from_flat, to_flat
from .datasets.kitti import write_poses_kitti
from .device import pick_device
from .field import NeuralSDF
from .mesher import Mesher
from .odometry import Odometry
from .refine import refine_mesh
from .trainer import Trainer


def transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4,4) pose to (N,3) points."""
    return points @ pose[:3, :3].T + pose[:3, 3]


class Mapper:
    def __init__(self, cfg: MapperConfig, use_odometry: bool = True, field: NeuralSDF | None = None):
        self.cfg = cfg
        self.trainer = Trainer(cfg, field)
        self.mesher = Mesher(cfg.mesher)
        self.odometry = Odometry(cfg.odometry) if use_odometry else None
        self.poses: list[tuple[float, np.ndarray]] = []  # (stamp s, T_world_lidar)
        self._mesh_lock = threading.Lock()

    # ------------------------------------------------------------------ per scan
    def register(self, points: np.ndarray, times: np.ndarray | None = None, stamp: float = 0.0,
                 pose: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Pose a scan: KISS-ICP unless a known ``pose`` (4,4) T_world_lidar is given.

        Args: points (N,3) sensor frame (m); times (N,) per-point s relative to stamp, or None;
        stamp (s). A given pose refers to the stamp; an odometry pose to the time KISS-ICP deskewed
        to (the end of the sweep), which is what ``poses`` records.
        Returns: pose (4,4) and the scan's (deskewed) points in the world frame (M,3).
        """
        pose_time = float(stamp)
        if pose is None:
            if self.odometry is None:
                raise ValueError("this mapper has no odometry: give each scan a pose")
            pose, points, offset = self.odometry.register(points, times)
            pose_time += offset
        pose = np.asarray(pose, dtype=np.float64)
        self.poses.append((pose_time, pose))
        return pose, transform(pose, np.asarray(points, dtype=np.float64)).astype(np.float32)

    def integrate(self, world_points: np.ndarray, origin: np.ndarray, steps: int | None = None) -> dict:
        """Train on one posed scan (world points (N,3), sensor origin (3,)); returns the last losses."""
        return self.trainer.train_scan(world_points, origin, steps)

    def process(self, points, times=None, stamp: float = 0.0, pose=None, steps: int | None = None):
        """register + integrate in one call (the offline path). Returns the pose."""
        pose, world = self.register(points, times, stamp, pose)
        self.integrate(world, pose[:3, 3], steps)
        return pose

    # ------------------------------------------------------------------ meshes
    def refine(self, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        if not self.cfg.refine.enabled or len(mesh.faces) == 0:
            return mesh
        verts, _ = refine_mesh(mesh.vertices, mesh.faces, self.cfg.refine)
        return trimesh.Trimesh(verts, mesh.faces, process=False)

    def local_mesh(self, refine: bool = True) -> trimesh.Trimesh:
        """Re-mesh around the latest sensor position, merged with the cached rest of the map."""
        center = self.poses[-1][1][:3, 3] if self.poses else np.zeros(3)
        snapshot = self.trainer.snapshot()
        with self._mesh_lock:
            mesh = self.mesher.update(snapshot, center)
        return self.refine(mesh) if refine else mesh

    def full_mesh(self, refine: bool = True) -> trimesh.Trimesh:
        """The whole map at full resolution (also refreshes the local cache)."""
        snapshot = self.trainer.snapshot()
        with self._mesh_lock:
            mesh = self.mesher.full_mesh(snapshot)
        return self.refine(mesh) if refine else mesh

    # ------------------------------------------------------------------ files
    def save_mesh(self, path: str | Path, refine: bool = True) -> trimesh.Trimesh:
        mesh = self.full_mesh(refine)
        atomic.export_mesh(mesh, path)
        return mesh

    def save_poses(self, path: str | Path) -> None:
        """KITTI-style 3x4 rows, LiDAR -> world, one per registered scan."""
        write_poses_kitti(path, np.stack([p for _, p in self.poses]) if self.poses else np.zeros((0, 4, 4)))

    def save_checkpoint(self, path: str | Path) -> None:
        """Octree, decoder, training state (replay buffer, Adam's moments, generators, hit map),
        poses and settings, for continuing later as if never stopped (torch.save)."""
        with self.trainer.lock:
            state = {"config": to_flat(self.cfg), "field": self.trainer.field.state(),
                     "trainer": self.trainer.state(),
                     "poses": [(s, p.tolist()) for s, p in self.poses]}
        with atomic.atomic_path(path) as tmp:
            torch.save(state, tmp)

    @classmethod
    def from_checkpoint(cls, path: str | Path, cfg: MapperConfig | None = None,
                        use_odometry: bool = True) -> "Mapper":
        """Continue from a checkpoint. Octree and decoder sizes come from the checkpoint; odometry
        restarts at the last saved pose (the robot is assumed to resume where mapping stopped)."""
        try:
            state = torch.load(path, map_location="cpu", weights_only=False)
            saved = config_from_flat(state["config"])
        except (OSError, RuntimeError, KeyError, EOFError) as exc:
            raise ValueError(f"{path}: not a readable hessianforge_ros checkpoint ({exc})") from exc
        cfg = cfg or saved
        cfg.octree, cfg.decoder = saved.octree, saved.decoder
        field = NeuralSDF.from_state(state["field"], pick_device(cfg.trainer.device))
        mapper = cls(cfg, use_odometry, field)
        if "trainer" in state:
            mapper.trainer.load_state(state["trainer"])
        else:  # saved before the training state was: Adam starts afresh, the hit map empty
            mapper.trainer.replay.load_state(state["replay"])
        mapper.poses = [(s, np.array(p)) for s, p in state["poses"]]
        if mapper.odometry is not None and mapper.poses:
            mapper.odometry.icp.last_pose = mapper.poses[-1][1].copy()
        return mapper

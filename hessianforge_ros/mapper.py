"""The ROS-free mapping pipeline: odometry -> ingestion -> SDF training -> meshing -> refinement.

The node and the offline ``map`` tool both drive a ``Mapper``, and nothing else of the engine:

* ``register`` poses a scan (KISS-ICP, or a given pose), on every scan;
* ``ingest`` adds a posed scan to the map (allocation, seen-free marks, normals, samples into the
  replay buffer); ``prepare`` / ``apply`` are its two halves. Registration and ``prepare`` are the
  ``front`` (``front_end.FrontEnd``), free of the field: the node runs them in a process of its
  own (``front_end_process.FrontEndProcess``) and hands the results to ``record_pose`` and ``apply``;
* ``train`` runs optimiser steps on the replay buffer, ``consolidate`` the final ones;
* ``local_mesh`` (a box around the sensor, by block) / ``full_mesh`` mesh a frozen snapshot of
  the field, so meshing never blocks training for long; ``save_*`` / ``from_checkpoint`` write
  and read files.

The offline path (``process``) ingests each scan and then runs ``trainer.steps_per_scan`` steps; the
node ingests every scan as it comes and trains continuously on a time budget.
"""
from __future__ import annotations

import dataclasses
import pickle
import threading
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from . import atomic
from .config import ConfigError, MapperConfig, config_from_flat, to_flat
from .datasets.kitti import write_poses_kitti
from .device import pick_device
from .field import NeuralSDF
from .front_end import FrontEnd
from .ingest import ScanUpdate
from .mesher import Mesher, by_block
from .refine import refine_mesh
from .sampling import SURFACE
from .submaps import RegionalField, Submaps
from .trainer import Trainer


# numpy's array pickling, allowed when loading maps: it rebuilds arrays of these dtypes, nothing else
_NUMPY_ARRAYS = [getattr(np, "_core", getattr(np, "core", None)).multiarray._reconstruct, np.ndarray, np.dtype,
                 *(type(np.dtype(t)) for t in (np.float64, np.float32, np.int64, np.int32, np.bool_, np.uint8))]


def _tensors(state):
    """``state`` with its numpy arrays as tensors (checkpoints hold tensors and plain data)."""
    if isinstance(state, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(state))
    if isinstance(state, dict):
        return {k: _tensors(v) for k, v in state.items()}
    return state


def _arrays(state):
    """The inverse of ``_tensors`` for the scan side's state (numpy arrays)."""
    if isinstance(state, torch.Tensor):
        return state.numpy()
    if isinstance(state, dict):
        return {k: _arrays(v) for k, v in state.items()}
    return state


def _check_free_side(recorded: MapperConfig, asked: MapperConfig) -> None:
    """Raise ConfigError when ``asked`` meshes or continues a map made under ``recorded`` with a
    deeper free-side rule than its leaves were marked for: that rule would drop surface that was
    seen."""
    made, wanted = recorded.mesher.free_side_depth, asked.mesher.free_side_depth
    if wanted > made:
        raise ConfigError(f"mesher.free_side_depth: {wanted:g} m is more than the {made:g} m "
                          f"this map was made with; its leaves are marked seen free only that "
                          f"far before each hit (it may be lowered, or 0 to turn the rule off)")


class EmptyMesh(ValueError):
    """A mesh save found no surface in the field (too early: no zero crossing yet); nothing was
    written, so an earlier file at the path is kept."""


class Mapper:
    def __init__(self, cfg: MapperConfig, use_odometry: bool = True, field: NeuralSDF | None = None,
                 front=None):
        """``front``: the scan side (``FrontEnd``-like: ``state``, ``load_state``, ``resume_at``,
        ``memory_bytes``); default a ``FrontEnd`` in this process, with KISS-ICP if ``use_odometry``."""
        self.cfg = cfg
        self.trainer = Trainer(cfg, field)
        self.front = front if front is not None else FrontEnd(cfg, use_odometry)
        self.mesher = Mesher(cfg.mesher)
        self.submaps = Submaps(cfg)
        self._display: Mesher | None = None  # a coarser mesher for the node's live mesh
        self.poses: list[tuple[float, np.ndarray]] = []  # (stamp s, T_world_lidar)
        self._mesh_lock = threading.Lock()

    @property
    def lock(self) -> threading.RLock:
        """Held by every change of the field and buffer (training steps, ``apply``, snapshots)."""
        return self.trainer.lock

    @property
    def device(self) -> torch.device:
        return self.trainer.device

    # ------------------------------------------------------------------ per scan
    def register(self, points: np.ndarray, times: np.ndarray | None = None, stamp: float = 0.0,
                 pose: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Pose a scan (``FrontEnd.register``) and record the pose. Returns the pose (4,4) and the
        scan's points in the world frame (M,3)."""
        pose_time, pose, world = self.front.register(points, times, stamp, pose)
        self.record_pose(pose_time, pose)
        return pose, world

    def record_pose(self, pose_time: float, pose: np.ndarray) -> None:
        """Add a scan's pose (T_world_lidar (4,4) at ``pose_time`` s) to the trajectory."""
        self.poses.append((float(pose_time), np.asarray(pose, dtype=np.float64)))

    def prepare(self, world_points: np.ndarray, origin: np.ndarray, share: float = 1.0) -> ScanUpdate:
        """The first half of ``ingest``: everything computed from the scan, without the lock."""
        return self.front.prepare(world_points, origin, share)

    def apply(self, update: ScanUpdate) -> int:
        """The second half of ``ingest``: allocate the update's leaves, mark their hit cells and
        the leaves seen free, count the surface samples in their leaves and queue the samples
        inside the map for training (under the lock). Returns the samples that joined the replay buffer."""
        octree = self.trainer.field.octree
        device = octree.device_
        seconds = update.seconds
        with self.lock:
            t_in = time.perf_counter()
            self.submaps.follow(self.trainer, update)
            t0 = time.perf_counter()
            octree.allocate_leaves(torch.from_numpy(update.leaves).to(device), unique=True)
            octree.add_hits(torch.from_numpy(update.hit_leaves), torch.from_numpy(update.hit_words))
            t1 = time.perf_counter()
            octree.add_seen_leaves(torch.from_numpy(update.seen).to(device), unique=True)
            t2 = time.perf_counter()
            samples = update.samples.to(device)
            samples = samples.select(octree.add_support(samples.points, samples.kind == SURFACE))
            t3 = time.perf_counter()
            self.trainer.replay.add(samples)
            self.trainer.scan_added(len(samples))
            t4 = time.perf_counter()
        seconds.update(regions=t0 - t_in, allocation=t1 - t0, seen_marks=t2 - t1, support=t3 - t2, replay_insert=t4 - t3)
        seconds["apply"] = t4 - t_in
        return len(samples)

    def ingest(self, world_points: np.ndarray, origin: np.ndarray, share: float = 1.0) -> ScanUpdate:
        """Add a posed scan (world points (N,3), sensor origin (3,)) to the map; ``share`` of its
        rays (thinning). Returns the update, with its stage times."""
        update = self.prepare(world_points, origin, share)
        self.apply(update)
        return update

    def train(self, steps: int) -> dict[str, float]:
        """``steps`` optimiser steps on the replay buffer; the last step's losses."""
        return self.trainer.train(steps)

    def step(self) -> dict[str, float]:
        """One optimiser step (empty when there is nothing to train on)."""
        return self.trainer.step()

    def profiled_step(self) -> dict[str, float]:
        """One optimiser step, timed: seconds per part of it (``Trainer`` marks them) and in all."""
        self.trainer.profile = {}
        started = time.perf_counter()
        try:
            self.trainer.step()
            profile = self.trainer.profile
            profile["total"] = time.perf_counter() - started
            return profile
        finally:
            self.trainer.profile = None

    def consolidate(self, steps: int | None = None, progress=None,
                    deadline: float | None = None, start: int = 0) -> dict[str, float]:
        """Final steps over the whole map at a decaying learning rate (``Trainer.consolidate``)."""
        return self.trainer.consolidate(steps, progress, deadline, start)

    def final_step(self, i: int, steps: int) -> dict[str, float]:
        """Final step ``i`` of ``steps`` on its own (``Trainer.final_step``): the node takes them
        one at a time while no scan comes."""
        return self.trainer.final_step(i, steps)

    def integrate(self, world_points: np.ndarray, origin: np.ndarray, steps: int | None = None) -> dict:
        """Ingest one posed scan, then ``steps`` (default trainer.steps_per_scan) optimiser steps;
        returns the last losses (the offline schedule)."""
        self.ingest(world_points, origin)
        return self.train(self.cfg.trainer.steps_per_scan if steps is None else steps)

    def process(self, points, times=None, stamp: float = 0.0, pose=None, steps: int | None = None):
        """register + integrate in one call (the offline path). Returns the pose."""
        pose, world = self.register(points, times, stamp, pose)
        self.integrate(world, pose[:3, 3], steps)
        return pose

    # ------------------------------------------------------------------ state
    @property
    def stats(self):
        """Training statistics (``trainer.TrainStats``: scans, steps, seconds, last losses)."""
        return self.trainer.stats

    def memory(self) -> dict[str, int]:
        """Bytes held per part: octree, Adam's moments, replay buffer, hit map, mesh cache, poses."""
        with self.lock:
            parts = self.trainer.memory_bytes()
        parts["hit_map"] = self.front.memory_bytes()
        parts["mesh_cache"] = self.mesher.memory_bytes()
        parts["poses"] = len(self.poses) * (16 + 1) * 8
        return parts

    def has_map(self) -> bool:
        """Whether anything was ingested (now or in the checkpoint this map continues)."""
        return self.trainer.field.octree.num_leaves() > 0 or bool(self.submaps.swapped)

    def regions(self) -> dict[str, int]:
        """Regions in memory and on disk, swaps so far (and failed: ``submaps.last_error`` says
        why), and the bytes of the swapped ones' files."""
        with self.lock:
            return {**self.submaps.stats(), "disk_bytes": self.submaps.disk_bytes()}

    def _whole(self, field):
        """``field`` with the swapped regions (call under the lock): what a whole mesh is made of."""
        return RegionalField(field, self.submaps.swapped, self.submaps.shift) if self.submaps.swapped else field

    def resume_pose(self) -> np.ndarray | None:
        """The last pose (4,4), where a continued map's odometry starts; None before any scan."""
        return self.poses[-1][1].copy() if self.poses else None

    # ------------------------------------------------------------------ meshes
    def set_output(self, overrides: dict) -> None:
        """Change settings of the mesher and the refinement (``mesher.*``, ``refine.*`` keys);
        others raise ConfigError (they shape the map)."""
        other = [key for key in overrides if key.split(".")[0] not in ("mesher", "refine")]
        if other:
            raise ConfigError(f"{', '.join(other)}: only mesher.* and refine.* settings apply to a "
                              f"saved map's mesh")
        if overrides:
            cfg = config_from_flat({**to_flat(self.cfg), **overrides})
            _check_free_side(self.cfg, cfg)
            self.cfg = cfg
            with self._mesh_lock:
                self.mesher, self._display = Mesher(self.cfg.mesher), None

    def refine(self, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        if not self.cfg.refine.enabled or len(mesh.faces) == 0:
            return mesh
        verts, _ = refine_mesh(mesh.vertices, mesh.faces, self.cfg.refine)
        return trimesh.Trimesh(verts, mesh.faces, process=False)

    def local_mesh(self, refine: bool = True, resolution: float = 0.0) -> tuple[dict, set]:
        """Re-mesh the box around the latest sensor position (from a snapshot of that box only:
        the cost grows with the box, not with the map). Returns ({block key: (vertices (V,3) m,
        faces (F,3))} of the box's blocks, refined together with the ring of cached blocks around
        them; the keys of the box's blocks that no longer hold a mesh). ``resolution`` (m), when
        set, is that of a separate display mesher (a grid twice as coarse costs an eighth of the
        field queries), not of the saved mesh."""
        center = self.poses[-1][1][:3, 3] if self.poses else np.zeros(3)
        with self._mesh_lock:
            mesher = self.mesher
            if resolution > 0 and resolution != self.cfg.mesher.resolution:
                if self._display is None or self._display.res != resolution:
                    self._display = Mesher(dataclasses.replace(self.cfg.mesher, resolution=resolution))
                mesher = self._display
            reach = mesher.cfg.local_radius + mesher.block_size + self.trainer.field.octree.leaf_size
            snapshot = self.snapshot(center - reach, center + reach)
            meshed, gone = mesher.update(snapshot, center)
            keys = sorted(meshed)
            mesh, owner = mesher.assemble(keys + mesher.neighbours(keys))
        if refine:
            mesh = self.refine(mesh)
        kept = owner < len(keys)  # the ring only steadies the refinement at the box's border
        blocks = by_block(mesh.vertices, mesh.faces[kept], owner[kept], keys)
        return blocks, gone | (set(keys) - set(blocks))

    def full_mesh(self, refine: bool = True, live: bool = False, progress=None) -> trimesh.Trimesh:
        """The whole map at full resolution (also refreshes the local cache). ``live``: mesh the
        field itself, under the training lock, rather than a frozen copy of it (for when training
        is over: a copy of a large map's octree is gigabytes). ``progress(done, total)`` is
        called as blocks are meshed."""
        with self._mesh_lock:
            if live:
                with self.lock:
                    mesh = self.mesher.full_mesh(self._whole(self.trainer.field), progress)
            else:
                with self.lock:
                    field = self._whole(self.snapshot())
                mesh = self.mesher.full_mesh(field, progress)
        return self.refine(mesh) if refine else mesh

    def snapshot(self, lo=None, hi=None):
        """A frozen copy of the field (``NeuralSDF``), taken between two steps; with a box
        [lo, hi] (3,) m, of the leaves overlapping it only."""
        return self.trainer.snapshot(lo, hi)

    def mesh_seconds(self, live: bool = False) -> float:
        """About how long ``save_mesh`` would take now (s), from a sample of blocks meshed
        (``live`` as for ``full_mesh``)."""
        with self._mesh_lock:
            if live:
                with self.lock:
                    return self.mesher.estimate_seconds(self._whole(self.trainer.field))
            with self.lock:
                field = self._whole(self.snapshot())
            return self.mesher.estimate_seconds(field)

    # ------------------------------------------------------------------ files
    def save_mesh(self, path: str | Path, refine: bool = True, live: bool = False,
                  progress=None) -> trimesh.Trimesh:
        """``full_mesh`` written atomically to ``path``; returns it. Raises EmptyMesh, writing
        nothing, when the field has no surface yet (an empty file would replace an earlier mesh)."""
        mesh = self.full_mesh(refine, live, progress)
        if len(mesh.faces) == 0:
            raise EmptyMesh(f"the field has no surface yet ({len(self.poses)} scans mapped, "
                            f"{self.trainer.stats.steps} steps trained): {path} not written")
        atomic.export_mesh(mesh, path)
        return mesh

    def save_poses(self, path: str | Path) -> None:
        """KITTI-style 3x4 rows, LiDAR -> world, one per registered scan."""
        write_poses_kitti(path, np.stack([p for _, p in self.poses]) if self.poses else np.zeros((0, 4, 4)))

    def save_checkpoint(self, path: str | Path) -> None:
        """Octree, decoder, training state (replay buffer, Adam's moments, generators), ingestion
        state (generator, hit map with its normals), poses and settings, for continuing later as
        if never stopped (torch.save of tensors and plain data: loading it runs no code)."""
        with self.lock:
            state = {"config": to_flat(self.cfg), "field": self.trainer.field.state(),
                     "trainer": self.trainer.state(), "ingest": _tensors(self.front.state()),
                     "poses": [(s, p.tolist()) for s, p in self.poses], "submaps": self.submaps.state()}
        atomic.write_with(path, lambda handle: torch.save(state, handle))

    @classmethod
    def from_checkpoint(cls, path: str | Path, cfg: MapperConfig | None = None,
                        use_odometry: bool = True, front=None) -> "Mapper":
        """Continue from a checkpoint. Octree and decoder sizes come from the checkpoint; odometry
        restarts at the last saved pose (the robot is assumed to resume where mapping stopped).
        ``front`` as for ``Mapper``. A file that is not such a map raises ValueError naming it;
        ``cfg`` with a free-side rule deeper than the map was made with, ConfigError."""
        try:
            # tensors and plain data only: a map file from elsewhere cannot run code here
            # (numpy arrays, as maps saved before their hit map was stored as tensors hold, are
            # plain data too)
            with torch.serialization.safe_globals(_NUMPY_ARRAYS):
                state = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except pickle.UnpicklingError as exc:
            found = [line.strip() for line in str(exc).splitlines() if "Unsupported global" in line]
            if not found:  # not a pickle at all
                raise ValueError(f"{path}: not a readable hessianforge_ros checkpoint "
                                 f"({str(exc).splitlines()[0][:200]})") from None
            raise ValueError(f"{path}: refused: it holds more than tensors and plain data (a file "
                             f"that could run code when loaded), so it is no map this package "
                             f"wrote ({found[0][:200]})") from None
        except (OSError, RuntimeError, EOFError) as exc:
            raise ValueError(f"{path}: not a readable hessianforge_ros checkpoint ({exc})") from exc
        try:
            return cls._restore(state, cfg, use_odometry, front)
        except ConfigError:  # the caller's settings, not the file
            raise
        except (KeyError, IndexError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
            raise ValueError(f"{path}: not a map this package can continue "
                             f"({type(exc).__name__}: {exc})") from exc

    @classmethod
    def _restore(cls, state: dict, cfg: MapperConfig | None, use_odometry: bool, front) -> "Mapper":
        try:
            saved = config_from_flat(state["config"])
        except ConfigError as exc:
            raise ValueError(f"its settings: {exc}") from None
        poses = [(float(s), np.array(p, dtype=np.float64)) for s, p in state["poses"]]
        if any(p.shape != (4, 4) or not np.isfinite(p).all() for _, p in poses):
            raise ValueError("a saved pose is not a finite 4 x 4 matrix")
        if cfg is None:
            cfg = saved
        else:  # new scans are marked as deep as cfg says, the saved ones only as deep as before
            _check_free_side(saved, cfg)
        cfg.octree, cfg.decoder = saved.octree, saved.decoder
        field = NeuralSDF.from_state(state["field"], pick_device(cfg.trainer.device))
        mapper = cls(cfg, use_odometry, field, front)
        regions = state.get("submaps")
        if regions:  # the regions keep the size they were cut with
            mapper.submaps = Submaps(cfg, shift=int(regions["shift"]))
            mapper.submaps.load_state(regions)
        mapper.submaps.track(field.octree)
        trainer_state = state.get("trainer")
        if trainer_state is not None:
            mapper.trainer.load_state(trainer_state)
        else:  # saved before the training state was: Adam starts afresh, the hit map empty
            mapper.trainer.replay.load_state(state["replay"])
        # maps saved before ingestion had a state of its own kept the hit map with the trainer's
        ingest = state.get("ingest") or {"hit_map": (trainer_state or {}).get("hit_map")}
        mapper.front.load_state(_arrays(ingest))
        mapper.poses = poses
        if mapper.poses:
            mapper.front.resume_at(mapper.poses[-1][1])
        return mapper

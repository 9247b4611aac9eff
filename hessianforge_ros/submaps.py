"""Regions of the map swapped to disk while the sensor is far from them, loaded back when a scan
reaches them: memory grows with the surface near the robot, not with the whole drive.

A region is a cube of ``leaf_size * 2**shift`` metres (``submaps.region_size`` rounded up to such
a power of two), so that the Morton code of a region is that of its leaves shifted right by
``3 * shift`` bits and a region's leaves are one contiguous run of the octree's sorted codes.

Swapping a region out (under the training lock, between two steps) writes its leaves, their
corners' features (corners shared with leaves of other regions included) and Adam's moments, its
seen-free marks and the decoder of the moment, as tensors, to one file; then frees them (the
octree renumbers its rows, Adam follows) and drops the replay samples inside it. A scan whose
leaves or seen marks fall in a swapped region loads it back first: its corners the map lacks
take the file's features and moments, the corners it shares with the rest (trained since) keep
theirs. Regions farther than ``keep_radius`` from the sensor (at least the sensor's reach plus
half a region: a region is never swapped out by the scan that would load it back) go out, all at
once when they hold a quarter of the leaves in memory (each swap copies the map in memory once).

The whole map's mesh is taken through :class:`RegionalField`: points in a swapped region are
answered by that region's own field (its features with the decoder it was swapped out with, the
field as it was trained), loaded a few regions at a time.
"""
from __future__ import annotations

import collections
import math
import pickle
import shutil
import tempfile
import weakref
from pathlib import Path

import numpy as np
import torch

from . import atomic, morton
from .config import MapperConfig
from .field import NeuralSDF
from .runtime import release_freed_memory

CACHED_REGIONS = 8  # swapped regions a RegionalField holds loaded at once
RETRY_SCANS = 100  # scans after a failed swap before swapping is tried again
SWAP_SHARE = 0.25  # regions are swapped out once those far away hold this share of the leaves in memory


def load_region(path: Path, mmap: bool = False) -> dict:
    """A region file's state (tensors and plain data only)."""
    return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)


class Submaps:
    """Which regions are in memory and which on disk, and the swaps between them."""

    def __init__(self, cfg: MapperConfig, shift: int | None = None):
        sc = cfg.submaps
        self.enabled = sc.keep_radius > 0
        self.leaf = float(cfg.octree.leaf_size)
        self.shift = (int(shift) if shift is not None
                      else max(0, math.ceil(math.log2(sc.region_size / self.leaf) - 1e-9)))
        self.edge = self.leaf * (1 << self.shift)  # m
        self.radius = max(sc.keep_radius, cfg.sampling.max_range + 0.5 * self.edge)
        self._folder_setting = sc.folder
        self._folder: Path | None = None
        self.swapped: dict[int, Path] = {}  # region key -> its file
        self.resident: set[int] = set()  # regions holding leaves in memory
        self.swaps_out = self.swaps_in = 0
        self.samples_dropped = 0  # replay samples of regions swapped out
        self.errors, self.last_error = 0, ""  # swaps that failed, and why the last one did
        self._scans, self._retry_at = 0, 0

    # ------------------------------------------------------------------ geometry
    def keys(self, leaf_codes) -> np.ndarray:
        """Distinct region keys (K,) of leaf Morton codes (M,) (numpy or tensor)."""
        codes = leaf_codes.cpu().numpy() if isinstance(leaf_codes, torch.Tensor) else np.asarray(leaf_codes)
        return morton.sorted_unique(codes.astype(np.int64) >> (3 * self.shift))

    def code_range(self, key: int) -> tuple[int, int]:
        """The leaf codes [lo, hi) of region ``key``."""
        return key << (3 * self.shift), (key + 1) << (3 * self.shift)

    def boxes(self, keys) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper corners (K,3) m of regions ``keys`` (K,)."""
        cell = morton.decode_array(np.asarray(keys, dtype=np.int64).reshape(-1)) + morton.OFFSET
        lo = ((cell << self.shift) - morton.OFFSET) * self.leaf
        return lo, lo + self.edge

    def far(self, origin: np.ndarray) -> list[int]:
        """Resident regions whose box lies farther than ``radius`` from ``origin`` (3,) m."""
        if not self.resident:
            return []
        keys = np.fromiter(self.resident, dtype=np.int64)
        lo, hi = self.boxes(keys)
        gap = np.maximum(np.maximum(lo - origin, origin - hi), 0.0)
        return [int(k) for k in keys[np.linalg.norm(gap, axis=1) > self.radius]]

    # ------------------------------------------------------------------ files
    @property
    def folder(self) -> Path:
        if self._folder is None:
            if self._folder_setting:
                self._folder = Path(self._folder_setting).expanduser()
                self._folder.mkdir(parents=True, exist_ok=True)
            else:
                self._folder = Path(tempfile.mkdtemp(prefix="hessianforge-regions-"))
                weakref.finalize(self, shutil.rmtree, str(self._folder), True)
        return self._folder

    def disk_bytes(self) -> int:
        return sum(p.stat().st_size for p in self.swapped.values() if p.exists())

    def write(self, key: int, state: dict) -> None:
        path = self.folder / f"region-{key}.pt"
        atomic.write_with(path, lambda handle: torch.save(state, handle))
        self.swapped[key] = path

    # ------------------------------------------------------------------ swaps
    def follow(self, trainer, update) -> None:
        """Before ``update`` (``ingest.ScanUpdate``) is applied: load the swapped regions it
        reaches, then swap out those left farther than ``radius`` (call under the lock)."""
        if not self.enabled:
            return
        swaps = self.swaps_in + self.swaps_out
        self._follow(trainer, update)
        if self.swaps_in + self.swaps_out > swaps:  # the regions' arrays came and went in pieces
            release_freed_memory()

    def _follow(self, trainer, update) -> None:
        reached = np.union1d(self.keys(update.leaves), self.keys(update.seen))
        for key in reached:
            if int(key) in self.swapped:
                try:
                    self.swap_in(trainer, int(key))
                except (OSError, RuntimeError, ValueError, KeyError, EOFError, pickle.UnpicklingError) as exc:
                    # mapping goes on without it
                    self._failed(f"region {int(key)} could not be loaded back from "
                                 f"{self.swapped.pop(int(key))} and is lost: {type(exc).__name__}: {exc}")
        self.resident.update(int(k) for k in reached)
        self._scans += 1
        if update.origin is not None and self._scans >= self._retry_at:
            far = self.far(np.asarray(update.origin, dtype=np.float64))
            if far and self._worth_it(trainer.field.octree, far):
                try:
                    self.swap_out(trainer, far)
                except OSError as exc:  # kept in memory; tried again RETRY_SCANS later
                    self._retry_at = self._scans + RETRY_SCANS
                    self._failed(f"regions could not be written to {self.folder_name()}, they stay in "
                                 f"memory: {exc}")

    def _worth_it(self, octree, keys: list[int]) -> bool:
        """Whether regions ``keys`` hold at least SWAP_SHARE of the leaves in memory: a swap
        renumbers (copies) all the map in memory, so it waits until it frees a good share of
        it (amortised, like a doubling array's growth)."""
        codes = octree.leaves.keys
        held = sum(_in_range(codes, codes, *self.code_range(key)).numel() for key in keys)
        return held >= SWAP_SHARE * max(1, codes.numel())

    def _failed(self, message: str) -> None:
        self.errors += 1
        self.last_error = message

    def folder_name(self) -> str:
        return str(self._folder or self._folder_setting or "a temporary folder")

    def swap_out(self, trainer, keys: list[int]) -> None:
        """Write regions ``keys`` to disk, one file each, and free them from the octree, Adam and
        the replay buffer (one renumbering for all: it copies the map's feature matrices). When
        a file cannot be written, raises OSError and every region stays in memory."""
        octree = trainer.field.octree
        adam = trainer.feature_optimizer
        decoder = {k: v.detach().clone() for k, v in trainer.field.decoder.state_dict().items()}
        all_ids, all_seen, written = [], [], []
        try:
            for key in keys:
                lo, hi = self.code_range(key)
                ids = _in_range(octree.leaves.keys, octree.leaves.values, lo, hi)
                seen = _in_range(octree.seen.keys, octree.seen.keys, lo, hi)
                part, sources = octree.part_state(ids, seen)
                self.write(key, {"field": {"octree": part, "decoder": decoder,
                                           "decoder_cfg": trainer.field.decoder_cfg.__dict__.copy()},
                                 "adam": [adam.rows(level, rows, octree.features[level])
                                          for level, rows in enumerate(sources)]})
                written.append(key)
                all_ids.append(ids)
                all_seen.append(seen)
        except OSError:
            for key in written:
                del self.swapped[key]
            raise
        before = list(octree.features)
        for level, rows in enumerate(octree.drop(torch.cat(all_ids), torch.cat(all_seen))):
            adam.keep(level, rows, before[level])
        gone = torch.tensor(sorted(keys), dtype=torch.int64)
        shift = 3 * self.shift
        self.samples_dropped += trainer.replay.drop_cells(
            lambda centres: torch.isin(octree.leaf_codes(centres) >> shift, gone))
        self.resident.difference_update(keys)
        self.swaps_out += len(keys)

    def swap_in(self, trainer, key: int) -> None:
        """Load region ``key`` back into the octree and Adam (the file stays until overwritten)."""
        state = load_region(self.swapped[key])
        del self.swapped[key]
        octree = trainer.field.octree
        adam = trainer.feature_optimizer
        for level, (rows, src) in enumerate(octree.merge(state["field"]["octree"])):
            moments = state["adam"][level]
            if moments is not None and rows.numel():
                adam.set_rows(level, rows, (moments[0][src], moments[1][src]), octree.features[level])
        self.resident.add(key)
        self.swaps_in += 1

    def track(self, octree) -> None:
        """Count the regions of ``octree``'s leaves and seen marks as resident (a restored map)."""
        if len(octree.leaves):
            self.resident.update(int(k) for k in self.keys(octree.leaves.keys))
        if len(octree.seen):
            self.resident.update(int(k) for k in self.keys(octree.seen.keys))

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict:
        """The swapped regions for a checkpoint (mapped from their files, not read into memory)."""
        return {"shift": self.shift,
                "regions": {key: load_region(path, mmap=True) for key, path in self.swapped.items()}}

    def load_state(self, state: dict | None) -> None:
        """Take the swapped regions of a checkpoint (written to this map's folder)."""
        if not state:
            return
        if int(state["shift"]) != self.shift:
            raise ValueError(f"regions of shift {state['shift']} given to submaps of shift {self.shift}")
        for key, region in state["regions"].items():
            self.write(int(key), region)

    def stats(self) -> dict[str, int]:
        return {"regions_resident": len(self.resident), "regions_swapped": len(self.swapped),
                "swaps_out": self.swaps_out, "swaps_in": self.swaps_in, "swap_errors": self.errors}


def _in_range(keys: torch.Tensor, values: torch.Tensor, lo: int, hi: int) -> torch.Tensor:
    """The ``values`` of the sorted ``keys`` in [lo, hi)."""
    bounds = torch.searchsorted(keys, torch.tensor([lo, hi], dtype=keys.dtype, device=keys.device))
    return values[int(bounds[0]):int(bounds[1])]


class RegionalField:
    """A field (for :class:`mesher.Mesher`) over the resident map and swapped regions: each point
    is answered by the field of its region, swapped ones loaded on demand (``CACHED_REGIONS`` at
    a time). Offers what the mesher asks of a field: ``octree`` (itself: ``leaf_size``,
    ``leaf_coord_parts``, ``leaf_state``, ``seen_free``, ``hit_cells_at``) and ``query``."""

    def __init__(self, live: NeuralSDF, swapped: dict[int, Path], shift: int):
        self.live, self.swapped, self.shift = live, dict(swapped), shift
        self.leaf_size = live.octree.leaf_size
        self.octree = self
        self._loaded: collections.OrderedDict[int, NeuralSDF] = collections.OrderedDict()

    def _field(self, key: int) -> NeuralSDF:
        if key not in self.swapped:
            return self.live
        if key not in self._loaded:
            if len(self._loaded) >= CACHED_REGIONS:
                self._loaded.popitem(last=False)
            self._loaded[key] = NeuralSDF.from_state(load_region(self.swapped[key])["field"],
                                                     self.live.device_).requires_grad_(False)
        self._loaded.move_to_end(key)
        return self._loaded[key]

    def _by_region(self, points: torch.Tensor):
        """(N,3) -> [(field, indices (K,))] grouping the points by the field that answers them."""
        keys = (self.live.octree.leaf_codes(points) >> (3 * self.shift)).cpu().numpy()
        groups = {}
        swapped = np.isin(keys, np.fromiter(self.swapped, dtype=np.int64, count=len(self.swapped)))
        live = np.flatnonzero(~swapped)
        if live.size:
            groups[None] = live
        for key in morton.sorted_unique(keys[swapped]):
            groups[int(key)] = np.flatnonzero(keys == key)
        return [(self.live if key is None else self._field(key), torch.from_numpy(idx))
                for key, idx in groups.items()]

    def leaf_coord_parts(self, size: int = 1 << 20):
        """(M_i,3) int64 coordinates of the leaves of every region, resident or swapped, a part at
        a time (the resident map in parts of at most ``size``, then each swapped region)."""
        yield from self.live.octree.leaf_coord_parts(size)
        for path in self.swapped.values():
            yield morton.decode(load_region(path, mmap=True)["field"]["octree"]["leaves"].clone())

    def leaf_state(self, points: torch.Tensor):
        inside = torch.zeros(points.shape[0], dtype=torch.bool)
        support = torch.zeros(points.shape[0], dtype=torch.int64)
        for field, idx in self._by_region(points):
            a, b = field.octree.leaf_state(points[idx])
            inside[idx], support[idx] = a.cpu(), b.cpu()
        return inside, support

    def seen_free(self, points: torch.Tensor):
        seen = torch.zeros(points.shape[0], dtype=torch.bool)
        for field, idx in self._by_region(points):
            seen[idx] = field.octree.seen_free(points[idx]).cpu()
        return seen

    def hit_cells_at(self, codes: torch.Tensor) -> torch.Tensor:
        """As ``FeatureOctree.hit_cells_at``, in its order (by the leaves' place in ``codes``,
        distinct): the mesher's hit rule breaks ties between equally near cells by that order,
        so that a map meshes alike with regions swapped out or not."""
        centres = ((morton.decode(codes).double() + 0.5) * self.leaf_size).float()
        groups = self._by_region(centres)
        parts = [field.octree.hit_cells_at(codes[idx]) for field, idx in groups]
        if not parts:
            return torch.zeros(0, 3, dtype=torch.float64)
        cells = torch.cat(parts)
        if len(groups) > 1:
            leaf = morton.encode(torch.floor(cells / self.leaf_size).long())
            order = torch.argsort(codes)
            place = order[torch.searchsorted(codes[order], leaf)]
            cells = cells[torch.argsort(place, stable=True)]
        return cells

    def query(self, points: torch.Tensor, chunk: int = 262144):
        sdf = torch.full((points.shape[0],), float("nan"))
        inside = torch.zeros(points.shape[0], dtype=torch.bool)
        for field, idx in self._by_region(points):
            s, i = field.query(points[idx], chunk)
            sdf[idx], inside[idx] = s.cpu(), i.cpu()
        return sdf, inside

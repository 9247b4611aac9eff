"""Ingesting a posed scan: all that a scan adds to the map before training can learn from it.

``Ingestor.prepare`` works on the scan alone (and the hit map it owns), so it can run beside
training, even in another process; ``Mapper.apply`` then writes the result into the field and the
replay buffer under the training lock, in milliseconds:

* allocation: the leaves within +-2 sigma of every hit along its ray, and around every hit one
  mesher grid step along each axis (a marching-cubes cell across a leaf face needs the leaf
  beyond; along a grazing ray the band hardly leaves the surface);
* hit cells: the quarter-leaf cells of each leaf that hold a hit (``hit_cells.hit_bits``), for the
  mesher's rule that keeps surface only near measured points;
* seen-free marks: the leaves the last ``mesher.free_side_depth`` metres of every ray cross (none
  at the default 0: the mesher's free-side rule is off);
* normals: the incidence cosine of each ray drawn for training (``normals.ScanNormals``);
* samples: surface and free-space samples along the drawn rays (``sampling``), counted in their
  leaves' support, into the replay buffer where they fall inside the map.

Leaves are found by walking rays cell by cell (``raycast.ray_cells``). Rays whose hits share a small
cube run within its edge of each other and cross the same leaves but for slivers, so one ray per
cube is walked (``scan_leaves``).

A ``share`` below 1 thins the scan, the node's way to keep up when ingestion falls behind, instead
of dropping scans: only that share of its hits is walked (for the leaves, the seen-free marks and
the normals' neighbourhoods), while as many rays as ever are drawn for training, from the hits
walked. The rays drawn are what the map's coverage needs and cost little (their samples 1 ms a
scan); walking the hits costs the most. On a 100-scan street with 222 training steps, a share of
0.2 cost 39 ms a scan in these stages and scored F 54.5 % (recall 43.0 %); thinning the rays
drawn as well (the node's first rule) cost 41 ms and scored F 39.1 % (recall 26.1 %); every hit
and ray, F 57.2 %.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .config import MapperConfig
from .normals import ScanNormals
from .hit_cells import hit_bits
from .raycast import first_per_cube, moved_keys, ray_cells
from .voxels import CellKeys, column_bounds
from .sampling import FreshStrata, Samples, pick_rays, sample_rays, valid_rays

@dataclass
class ScanUpdate:
    """What one scan adds: leaves to allocate and leaves seen free (sorted distinct Morton codes),
    training samples (CPU tensors), and counts and stage times for the profile."""
    leaves: np.ndarray
    seen: np.ndarray
    samples: Samples
    hits: int  # valid hits ingested
    rays: int  # rays drawn for training
    hit_leaves: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (M,) Morton codes
    hit_words: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (M,) their hit cells
    share: float = 1.0  # of the scan's rays ingested (below 1: thinned)
    origin: np.ndarray | None = None  # (3,) the sensor's position (m)
    seconds: dict[str, float] = field(default_factory=dict)


def scan_leaves(traced: np.ndarray, origin: np.ndarray, leaf: float, sigma: float, depth: float,
                margin: float) -> tuple[np.ndarray, np.ndarray]:
    """The leaves a scan allocates and those it sees free, as sorted distinct Morton codes.

    Args: traced (N,3) the scan's valid hits, one per quarter-leaf cube (``first_per_cube``),
    world frame (m); origin (3,) sensor position (m); leaf edge (m);
    sigma: the surface samples' spread (m), the band is +-2 sigma along each ray; depth (m) of the
    free stretch before each hit marked seen (0: none); margin (m): each hit is also moved this far
    along each axis for allocation.

    The band walks one ray per quarter-leaf cube of hits, the seen stretch one per half-leaf cube
    (a 64-beam street scan: 81k and 37k of 125k rays). Against walking every ray, one scan's band
    lacked 0.17 % of the leaves and its seen marks 0.7 % (at quarter-leaf cubes 0.09 %); the scans
    that follow see the same surfaces from a little further on and mark the rest.
    """
    empty = np.zeros(0, dtype=np.int64)
    if len(traced) == 0:
        return empty, empty
    two_sigma = 2.0 * sigma
    traced = np.asarray(traced, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    # a box of cells holding every cell touched: the hits' box widened by the longest stretch
    reach = max(depth, two_sigma, margin) + leaf
    lo, hi = column_bounds(traced)
    layout = CellKeys(np.floor((np.minimum(lo, origin) - reach) / leaf).astype(np.int64),
                      np.floor((np.maximum(hi, origin) + reach) / leaf).astype(np.int64))
    # the traced hits moved by +-margin along each axis (where the margin is a multiple of the
    # quarter leaf, the moved points of every hit in a traced cube share their leaves)
    alloc = np.concatenate([ray_cells(traced, origin, two_sigma, two_sigma, leaf, layout),
                            moved_keys(traced, margin, leaf, layout)])
    seen = empty
    if depth > 0:  # the first hit of a half-leaf cube is the first of its quarter-leaf cubes' firsts
        seen = ray_cells(traced[first_per_cube(traced, 0.5 * leaf)], origin, depth, 0.0, leaf, layout)
    return layout.morton(alloc), layout.morton(seen)


class Ingestor:
    def __init__(self, cfg: MapperConfig):
        self.cfg = cfg
        sc = cfg.sampling
        self.leaf = cfg.octree.leaf_size
        self.margin = cfg.mesher.resolution
        self.depth = cfg.mesher.free_side_depth
        self.rng = np.random.default_rng(cfg.trainer.seed)
        self.strata = (FreshStrata(sc.ray_stratum, 2.0 * sc.max_range)
                       if sc.fresh_first and sc.ray_stratum > 0 else None)
        self.normals = ScanNormals.from_config(sc) if sc.labels == "plane" else None

    # ------------------------------------------------------------------ the scan alone
    def prepare(self, points_world: np.ndarray, origin: np.ndarray, share: float = 1.0) -> ScanUpdate:
        """Leaves, marks and samples of a posed scan: points_world (N,3) m, origin (3,) m; ``share``
        in (0, 1] of the scan's hits walked (thinning); ``sampling.rays_per_scan`` rays are drawn
        from them whatever the share."""
        clock = _Clock()
        sc = self.cfg.sampling
        points = np.asarray(points_world, dtype=np.float32)
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        hits = points[valid_rays(points, origin, sc)]
        if share < 1.0:
            hits = hits[pick_rays(len(hits), max(1, int(round(share * len(hits)))), self.rng)]
        traced = hits[first_per_cube(hits, 0.25 * self.leaf)]
        clock.tick("select")
        leaves, seen = scan_leaves(traced, origin, self.leaf, sc.surface_sigma, self.depth, self.margin)
        hit_leaves, hit_words = (t.numpy() for t in hit_bits(traced, self.leaf))
        clock.tick("leaves")
        wanted = sc.rays_per_scan
        if sc.ray_stratum > 0:  # one hit per cube drawn first: rays spread over the surface seen
            pool = traced[first_per_cube(traced, sc.ray_stratum)]
            pick = (self.strata.pick(pool, wanted, origin, self.rng) if self.strata is not None
                    else pick_rays(len(pool), wanted, self.rng))
            drawn = pool[pick]
        else:
            drawn = hits[pick_rays(len(hits), wanted, self.rng)]
        incidence = self.normals.cosines(drawn, origin, traced) if self.normals is not None else None
        clock.tick("normals")
        samples = sample_rays(drawn, origin, sc, self.rng, incidence)
        clock.tick("samples")
        return ScanUpdate(leaves, seen, samples, len(hits), len(drawn), hit_leaves, hit_words, share, origin,
                          clock.seconds)

    def memory_bytes(self) -> int:
        """Bytes of the hit map (points, keys, normal estimates), its KD-tree's points and the
        cubes rays were drawn from."""
        strata = 0 if self.strata is None else self.strata.codes.nbytes
        if self.normals is None:
            return strata
        m = self.normals.map
        total = sum(a.nbytes for a in (m.points, m.keys, m.normals, m.normal_valid, m.normal_range))
        return strata + total + (0 if self.normals._support is None else 2 * self.normals._support[0].nbytes)

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict:
        """The random generator and the hit map with its normal estimates (numpy arrays)."""
        out = {"rng": self.rng.bit_generator.state}
        if self.strata is not None:
            out["fresh_strata"] = self.strata.codes.copy()
        if self.normals is not None:
            m = self.normals.map
            out.update(hit_map=m.points.copy(), hit_map_normals=m.normals.copy(),
                       hit_map_normal_valid=m.normal_valid.copy(),
                       hit_map_normal_range=m.normal_range.copy(),
                       support=None if self.normals._support is None else self.normals._support[0].copy(),
                       support_age=self.normals._support_age)
        return out

    def load_state(self, state: dict) -> None:
        """Restore :meth:`state`; a map saved before normals were kept (points only) re-estimates them."""
        if "rng" in state:
            self.rng.bit_generator.state = state["rng"]
        if self.strata is not None and state.get("fresh_strata") is not None:
            self.strata.codes = np.asarray(state["fresh_strata"], dtype=np.int64)
        if self.normals is None or state.get("hit_map") is None:
            return
        self.normals.restore(state)


class _Clock:
    """Seconds per named stage, each from the end of the one before."""

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self._last = time.perf_counter()

    def tick(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - self._last
        self._last = now

"""The leaves a scan's rays cross, in numpy: ray deduplication, an exact voxel walk, packed keys.

Ingestion marks, for every ray, the leaves within +-2 sigma of its hit (allocation) and those on
the last metre before it (seen free). Sampling points a quarter leaf apart along each ray and
encoding every one (the first version) cost 0.4 s a scan; here each ray is walked cell by cell
(Amanatides and Woo's traversal, compiled by numba: 5 ms for 81k rays, where the same walk in
numpy vector operations took 17 ms and its set-up as much again), which yields every leaf a
segment crosses exactly once and misses none. The walk's cells are deduplicated as integer keys
packed relative to the scan's bounding box and sorted by numpy; Morton codes are made only for the
distinct leaves.
"""
from __future__ import annotations

import numba
import numpy as np

from .voxels import CellKeys, column_bounds

FAR = 1e30  # metres to a face the ray never crosses


RECENT = 1 << 18  # keys the kernels remember (2 MB), to skip the repeats of neighbouring rays: the sorts
# that follow then order 2-3x fewer keys (a street scan's leaves: 27 -> 20 ms against 4096)


@numba.njit(cache=True, nogil=True)
def _fresh(key, recent):  # pragma: no cover (compiled)
    """False when ``key`` is in the small direct-mapped table of recent keys (then it was written
    already); else remember it and return True."""
    slot = (key * 0x9E3779B1) & (recent.shape[0] - 1)
    if recent[slot] == key:
        return False
    recent[slot] = key
    return True


@numba.njit(cache=True, nogil=True)
def _tagged_cubes(points, edge, low, shifts, bits, out):  # pragma: no cover (compiled)
    for i in range(points.shape[0]):
        key = 0
        for a in range(3):
            key |= (int(np.floor(points[i, a] / edge)) - low[a]) << shifts[a]
        out[i] = (key << bits) | i


def first_per_cube(points: np.ndarray, edge: float) -> np.ndarray:
    """Indices (M,), ascending, of the first of ``points`` (N,3) in each cube of edge ``edge`` (m)."""
    n = points.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    points = np.ascontiguousarray(points, dtype=np.float64)
    lo, hi = column_bounds(points)
    layout = CellKeys(np.floor(lo / edge).astype(np.int64), np.floor(hi / edge).astype(np.int64))
    bits = max(1, int(n - 1).bit_length())
    if layout.total_bits + bits > 63:  # the cube keys and indices do not share one int64
        keys = layout.pack(np.floor(points / edge).astype(np.int64))
        return np.sort(np.unique(keys, return_index=True)[1])
    tagged = np.empty(n, dtype=np.int64)
    _tagged_cubes(points, float(edge), layout.low, np.array(layout.shifts, dtype=np.int64), bits, tagged)
    tagged.sort()  # by cube, then by index
    cube = tagged >> bits
    start = np.empty(n, dtype=bool)
    start[0] = True
    np.not_equal(cube[1:], cube[:-1], out=start[1:])
    return np.sort(tagged[start] & ((1 << bits) - 1))


@numba.njit(cache=True, nogil=True)
def _moved(points, margin, cell, low, shifts, out):  # pragma: no cover (compiled)
    recent = np.full(RECENT, -1, np.int64)
    n = 0
    for i in range(points.shape[0]):
        key = 0
        for a in range(3):
            key |= (int(np.floor(points[i, a] / cell)) - low[a]) << shifts[a]
        for a in range(3):
            own = int(np.floor(points[i, a] / cell))
            for sign in (-1.0, 1.0):
                step = int(np.floor((points[i, a] + sign * margin) / cell)) - own
                if step != 0 and _fresh(key + (step << shifts[a]), recent):
                    out[n] = key + (step << shifts[a])
                    n += 1
    return n


def moved_keys(points: np.ndarray, margin: float, cell: float, layout: CellKeys) -> np.ndarray:
    """The keys of the cells that ``points`` (N,3) m fall in when moved +-``margin`` (m) along each
    axis, where that leaves the point's own cell (up to 6 a point; repeats are mostly dropped)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    out = np.empty(6 * points.shape[0], dtype=np.int64)
    n = _moved(points, float(margin), float(cell), layout.low, np.array(layout.shifts, dtype=np.int64), out)
    return out[:n]


@numba.njit(cache=True, nogil=True)
def _walk(hits, origin, before, after, cell, low, shifts, out):  # pragma: no cover (compiled)
    recent = np.full(RECENT, -1, np.int64)
    n = 0
    for i in range(hits.shape[0]):
        dx, dy, dz = hits[i, 0] - origin[0], hits[i, 1] - origin[1], hits[i, 2] - origin[2]
        r = np.sqrt(dx * dx + dy * dy + dz * dz)
        dx, dy, dz = dx / r, dy / r, dz / r
        back = min(before, r)  # the segment starts this far ahead of the hit, not behind the sensor
        length = back + after
        gx = (hits[i, 0] - back * dx) / cell
        gy = (hits[i, 1] - back * dy) / cell
        gz = (hits[i, 2] - back * dz) / cell
        cx, cy, cz = np.floor(gx), np.floor(gy), np.floor(gz)
        # metres per cell along each axis, and to the first face crossed on it
        ix = cell / abs(dx) if dx != 0 else FAR
        iy = cell / abs(dy) if dy != 0 else FAR
        iz = cell / abs(dz) if dz != 0 else FAR
        tx = ((cx + 1 - gx) if dx >= 0 else (gx - cx)) * ix if dx != 0 else FAR
        ty = ((cy + 1 - gy) if dy >= 0 else (gy - cy)) * iy if dy != 0 else FAR
        tz = ((cz + 1 - gz) if dz >= 0 else (gz - cz)) * iz if dz != 0 else FAR
        key = ((int(cx) - low[0]) << shifts[0]) | ((int(cy) - low[1]) << shifts[1]) | (int(cz) - low[2])
        kx = (1 if dx >= 0 else -1) << shifts[0]
        ky = (1 if dy >= 0 else -1) << shifts[1]
        kz = 1 if dz >= 0 else -1
        while True:
            if _fresh(key, recent):
                out[n] = key
                n += 1
            if tx <= ty and tx <= tz:  # x before y before z on ties
                if tx >= length:
                    break
                key += kx
                tx += ix
            elif ty <= tz:
                if ty >= length:
                    break
                key += ky
                ty += iy
            else:
                if tz >= length:
                    break
                key += kz
                tz += iz
    return n


def ray_cells(hits: np.ndarray, origin: np.ndarray, before: float, after: float, cell: float,
              layout: CellKeys) -> np.ndarray:
    """The keys (``layout``) of the cells of edge ``cell`` (m) crossed by the rays from ``origin``
    (3,) m to ``hits`` (M,3) m, from ``before`` metres ahead of each hit (not behind the sensor) to
    ``after`` metres beyond it (Amanatides and Woo's traversal). Every cell crossed is there at
    least once; repeats are mostly dropped."""
    hits = np.ascontiguousarray(hits, dtype=np.float64)
    if hits.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    per_ray = 3 * int(np.ceil((before + after) / cell)) + 4  # cells a segment can cross
    out = np.empty(hits.shape[0] * per_ray, dtype=np.int64)
    n = _walk(hits, np.asarray(origin, dtype=np.float64).reshape(3), float(before), float(after),
              float(cell), layout.low, np.array(layout.shifts, dtype=np.int64), out)
    return out[:n]


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel here, on a few points, so that the
    first scan is not the one that pays for it (about a second)."""
    points = np.array([[1.0, 0.0, 0.0], [1.0, 0.05, 0.0], [2.0, 1.0, 0.5]])
    layout = CellKeys(np.array([-10, -10, -10]), np.array([10, 10, 10]))
    first_per_cube(points, 0.05)
    moved_keys(points, 0.1, 0.2, layout)
    ray_cells(points, np.zeros(3), 0.4, 0.2, 0.2, layout)

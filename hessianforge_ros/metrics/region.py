"""Where to score: voxel down-sampling and cropping of point sets, the region every compared method
covers (``common_region``), and the part of a ground truth that the scans observed.

Lengths are metres unless a name says otherwise (``_cm``); point arrays are float ``(N, 3)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..voxels import CellKeys, cells, column_bounds
from .reference import EvalInputError, sample_mesh


def _layout(keys: np.ndarray) -> CellKeys:
    """The box of the cells ``keys`` (N,3) int64, N > 0."""
    try:
        return CellKeys.around(keys)
    except ValueError:
        raise ValueError("the point set is too large for its voxel size") from None


def voxel_down_sample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Replace the points of each voxel by their mean.

    Args:
        points: ``(N, 3)`` points (m).
        voxel: voxel edge (m), > 0; voxels are aligned to the origin.

    Returns:
        ``(M, 3)`` float64 points, M <= N, one per occupied voxel, ordered by voxel.
    """
    if not voxel > 0:
        raise ValueError(f"voxel must be > 0, got {voxel}")
    points = np.asarray(points, dtype=np.float64)
    if len(points) == 0:
        return points.reshape(0, 3)
    keys = cells(points, voxel)
    _, inverse, counts = np.unique(_layout(keys).pack(keys), return_inverse=True, return_counts=True)
    origin = points[0]  # sums relative to one point keep full precision far from the origin
    sums = np.stack([np.bincount(inverse, weights=points[:, d] - origin[d]) for d in range(3)],
                    axis=1)
    return sums / counts[:, None] + origin


def crop_to_bounds(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The points inside the axis-aligned box ``[lo, hi]`` (bounds included).

    Args:
        points: ``(N, 3)`` points (m).
        lo, hi: ``(3,)`` box corners (m).

    Returns:
        ``(M, 3)`` points, in their original order.
    """
    points = np.asarray(points, dtype=np.float64)
    inside = np.all((points >= np.asarray(lo)) & (points <= np.asarray(hi)), axis=1)
    return points[inside]


@dataclass(frozen=True)
class VoxelRegion:
    """A set of occupied voxels of edge ``voxel`` (m), stored as sorted keys of a box of cells.

    Attributes:
        voxel: voxel edge (m).
        layout: the box the keys are packed in.
        codes: ``(K,)`` sorted int64 keys of the occupied voxels.
        margin: a point belongs to the region when it lies within this distance (m) of an
            occupied voxel (see :meth:`contains`).
    """

    voxel: float
    layout: CellKeys
    codes: np.ndarray
    margin: float = 0.05

    def __post_init__(self):
        if not 0 <= self.margin < self.voxel / 2:
            raise ValueError(f"margin must be in [0, voxel / 2), got {self.margin} for voxel {self.voxel}")

    def contains(self, points: np.ndarray, batch: int = 1_000_000) -> np.ndarray:
        """``(N,)`` bool: which of the ``(N, 3)`` points (m) lie within ``margin`` of an occupied voxel
        (``batch`` points at a time, so the temporaries stay at ~100 MB per million points)."""
        points = np.asarray(points).reshape(-1, 3)
        if len(points) > batch:
            return np.concatenate([self.contains(points[i:i + batch], batch)
                                   for i in range(0, len(points), batch)])
        index, keys = _voxels_near(points, self.voxel, self.margin)
        ok = self.layout.contains(keys)
        hit = np.zeros(len(keys), dtype=bool)
        query = self.layout.pack(keys[ok])
        at = np.minimum(np.searchsorted(self.codes, query), max(len(self.codes) - 1, 0))
        hit[ok] = self.codes[at] == query if len(self.codes) else False
        mask = np.zeros(len(points), dtype=bool)
        mask[index[hit]] = True
        return mask


_NEIGHBOURS = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)


def _voxels_near(points: np.ndarray, voxel: float, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Every (point, voxel) pair with the voxel within ``margin`` (m) of the point.

    Args:
        points: ``(N, 3)`` points (m).
        voxel: voxel edge (m), grid aligned to the origin.
        margin: distance (m), below half the voxel.

    Returns:
        ``(index (M,), keys (M, 3))``: point indices and integer voxel indices; each point's own
        voxel comes first, so ``M >= N``.
    """
    scaled = np.asarray(points, dtype=np.float64).reshape(-1, 3) / voxel
    own = np.floor(scaled).astype(np.int64)
    frac = (scaled - own) * voxel  # position inside the own voxel (m)
    index, keys = [np.arange(len(own))], [own]
    for offset in _NEIGHBOURS[np.any(_NEIGHBOURS != 0, axis=1)]:
        gap = np.where(offset < 0, frac, np.where(offset > 0, voxel - frac, 0.0))  # to its box
        near = np.flatnonzero(np.einsum("nd,nd->n", gap, gap) <= margin**2)
        index.append(near)
        keys.append(own[near] + offset)
    return np.concatenate(index), np.concatenate(keys)


def coverage_samples(mesh: trimesh.Trimesh, voxel: float = 0.25, seed: int = 0) -> np.ndarray:
    """Points sampled on ``mesh`` to find what it covers (:func:`common_region`'s input).

    About four points per voxel face of the region's ``voxel`` (m), i.e. 64 per m² at 0.25 m, at
    least 300 000 and at most 5 000 000; ``(N, 3)`` float64 (m), seeded.
    """
    count = min(max(300_000, 4.0 * mesh.area / voxel**2), 5_000_000)
    return sample_mesh(mesh, int(count), seed=seed)


def common_region(point_sets: Sequence[np.ndarray], voxel: float = 0.25,
                  margin: float = 0.05) -> VoxelRegion:
    """The voxels every point set reaches, e.g. samples of every compared prediction.

    Rule: a voxel of edge ``voxel`` belongs to the region when each set has at least one point in
    it or within ``margin`` of it; a point belongs to the region when it lies in, or within
    ``margin`` of, a region voxel. Evaluating every method and the GT inside the region compares
    them on the surface all of them reconstructed. The margin makes the rule indifferent to where
    a surface lies in the grid: a road on the face z = 0 between two voxel layers, predicted a
    centimetre below by one method and a centimetre above by another, is in the region with its
    GT points on the face; strict voxel membership would lose it, and score correct surface as
    false. Borders: the region ends at the voxel face past the last point of the shortest
    surface, plus one more voxel when that point lies within the margin of the face (so up to
    one voxel plus the margin beyond it). The default 0.25 m is coarse enough that two
    reconstructions of one surface a few centimetres apart share their voxels, and fine enough
    to exclude holes of a metre.

    Args:
        point_sets: one or more ``(N_i, 3)`` point arrays (m).
        voxel: voxel edge (m).
        margin: tolerance (m), in [0, voxel / 2); by default half the 10 cm F-score threshold,
            more than the few centimetres by which good reconstructions straddle a face.

    Returns:
        The region; it may be empty.
    """
    if not point_sets:
        raise ValueError("common_region needs at least one point set")
    if not voxel > 0:
        raise ValueError(f"voxel must be > 0, got {voxel}")
    empty = VoxelRegion(voxel, CellKeys(np.zeros(3, np.int64), np.zeros(3, np.int64)),
                        np.zeros(0, np.int64), margin)  # also validates the margin before any work
    keys = [_voxels_near(p, voxel, margin)[1] for p in point_sets]
    if any(len(k) == 0 for k in keys):
        return empty
    layout = _layout(np.concatenate([np.stack(column_bounds(k)) for k in keys]))
    codes = np.unique(layout.pack(keys[0]))
    for k in keys[1:]:
        codes = np.intersect1d(codes, layout.pack(k))
    return VoxelRegion(voxel, layout, codes, margin)


def observed_part(gt: trimesh.Trimesh, hits: np.ndarray, radius: float = 0.5,
                  samples: int = 2_000_000, seed: int = 0) -> np.ndarray:
    """The ground truth the scans observed: points (M,3) sampled uniformly on ``gt`` (``samples``
    of them) that lie within ``radius`` (m) of one of the scans' ``hits`` (N,3), world frame.

    Roofs, the backs of buildings and the street beyond the sensor's reach hold no hit; a mesh
    cannot be asked to recall them. The radius spans the gaps between a sweep's hits out at
    30-40 m (the rings and columns of a 64-beam sensor are 0.2-0.6 m apart there).
    """
    points = sample_mesh(gt, samples, seed)
    hits = np.asarray(hits, dtype=np.float64)
    hits = hits[np.isfinite(hits).all(axis=1)]
    if len(hits) == 0:
        raise EvalInputError("no finite hit: the scans observed nothing")
    d, _ = cKDTree(hits).query(points, distance_upper_bound=radius, workers=-1)
    return points[np.isfinite(d)]

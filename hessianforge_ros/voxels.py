"""Integer voxel cells of points and the int64 keys they are sorted, deduplicated and looked up by.

One packing for every module: ``cells`` gives the cell (i, j, k) = floor(p / edge) of each point;
``CellKeys`` packs cells inside a box into keys ordered like the cells (x, then y, then z), with as
many bits per axis as the box needs (one scan, one mesh, one set of points), or into the fixed box
``CellKeys.world()`` around the origin for maps that grow (the normals' hit map). The octree's
keys are Morton codes instead (``morton``: a node's children share its high bits).
"""
from __future__ import annotations

import numpy as np

from . import morton


def cells(points: np.ndarray, edge: float) -> np.ndarray:
    """(N,3) m -> (N,3) int64 cells of edge ``edge`` (m), aligned to the origin."""
    return np.floor(np.asarray(points, dtype=np.float64) / edge).astype(np.int64)


def column_bounds(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-column minimum and maximum (3,) of ``a`` (N,3), N > 0. One column at a time: numpy's
    ``min(axis=0)`` of an (N,3) array walks it row by row, 100x slower (1.5M rows: 29 ms)."""
    return (np.array([a[:, i].min() for i in range(a.shape[1])]),
            np.array([a[:, i].max() for i in range(a.shape[1])]))


class CellKeys:
    """Integer cell coordinates inside a box <-> int64 keys ordered like the cells (x, then y,
    then z), with as many bits per axis as the box needs (a 100 m box of 5 cm cubes: 11)."""

    def __init__(self, low: np.ndarray, high: np.ndarray):
        """Args: low, high (3,) int64: the box's lowest and highest cells."""
        self.low = np.asarray(low, dtype=np.int64)
        self.high = np.asarray(high, dtype=np.int64)
        self.bits = [max(1, int(span).bit_length()) for span in self.high - self.low]
        if sum(self.bits) > 62:
            raise ValueError(f"a box of {self.high - self.low + 1} cells does not fit int64 keys")

    @classmethod
    def world(cls, bits: int = 20) -> "CellKeys":
        """A fixed box of 2^bits cells per axis centred on the origin, for maps that grow (at 20
        bits and 0.1 m cells: +-52 km)."""
        half = 1 << (bits - 1)
        return cls(np.full(3, -half), np.full(3, half - 1))

    @classmethod
    def around(cls, ijk: np.ndarray) -> "CellKeys":
        """The box of cells (N,3) int64 (N > 0)."""
        lo, hi = column_bounds(ijk)
        return cls(lo, hi)

    @property
    def total_bits(self) -> int:
        return sum(self.bits)

    @property
    def shifts(self) -> tuple[int, int, int]:
        """Bit offset of each axis in a key: one cell along axis a adds 2^shifts[a]."""
        return self.bits[1] + self.bits[2], self.bits[2], 0

    def pack(self, ijk: np.ndarray) -> np.ndarray:
        """(..., 3) int64 cells inside the box -> (...) int64 keys."""
        s = self.shifts
        return (((ijk[..., 0] - self.low[0]) << s[0]) | ((ijk[..., 1] - self.low[1]) << s[1])
                | (ijk[..., 2] - self.low[2]))

    def contains(self, ijk: np.ndarray) -> np.ndarray:
        """(..., 3) int64 cells -> (...) bool: inside the box."""
        return np.all((ijk >= self.low) & (ijk <= self.high), axis=-1)

    def unpack(self, keys: np.ndarray) -> np.ndarray:
        """(K,) keys -> (K,3) int64 cells."""
        y_mask, z_mask = (1 << self.bits[1]) - 1, (1 << self.bits[2]) - 1
        return np.stack([keys >> (self.bits[1] + self.bits[2]), (keys >> self.bits[2]) & y_mask,
                         keys & z_mask], axis=-1) + self.low

    def morton(self, keys: np.ndarray) -> np.ndarray:
        """Sorted distinct Morton codes (K',) of the cells of ``keys`` (any order, repeats)."""
        return np.sort(morton.encode_array(self.unpack(morton.sorted_unique(keys))))

"""The node's mesh as tiles that keep their identity from one update to the next, and which changed.

The node re-meshes the box around the sensor and publishes the map's mesh as one marker per tile:
only the tiles whose triangles changed since the last publication (and removals), so the traffic
of an update grows with the area that changed, not with the map. A tile is one of the mesher's
blocks (a cube on a grid anchored at the origin, key (i, j, k)) and holds the triangles meshed in
it. Tile ids are small integers, given in the order blocks first appear and kept for the node's
lifetime.
"""
from __future__ import annotations

from typing import Iterable

import numpy as np
from scipy.spatial import cKDTree

GRID_SHARE = 0.25  # a tile is sent again once a vertex moved this share of the mesh grid

Block = tuple[int, int, int]


class MeshTiles:
    def __init__(self, tolerance: float = 0.0):
        """Args: tolerance (m): how far a tile's vertices may move before it counts as changed
        (0: any change)."""
        if tolerance < 0:
            raise ValueError(f"MeshTiles needs tolerance >= 0, got {tolerance}")
        self.tolerance = float(tolerance)
        self._ids: dict[Block, int] = {}
        self.current: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # what was sent, by tile

    def update(self, blocks: dict[Block, tuple[np.ndarray, np.ndarray]], gone: Iterable[Block] = ()
               ) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], set[int]]:
        """Take new meshes of some blocks ({key: (vertices (V,3) m, faces (F,3))}) and the keys
        of blocks that no longer hold a mesh: (the tiles that changed since they were last sent,
        by id; the ids of tiles removed). Tiles of other blocks stay as they are. A tile whose
        vertices all lie within ``tolerance`` of the sent ones and the other way round has not
        changed (training moves the whole field by fractions of a millimetre between two
        meshes) and keeps the sent version in ``current``."""
        changed = {}
        for key, new in blocks.items():
            tile = self._ids.setdefault(key, len(self._ids))
            sent = self.current.get(tile)
            if sent is None or not self._close(sent[0], new[0]):
                changed[tile] = self.current[tile] = new
        removed = set()
        for key in gone:
            tile = self._ids.get(key)
            if tile is not None and self.current.pop(tile, None) is not None:
                removed.add(tile)
        return changed, removed

    def size(self) -> tuple[int, int]:
        """(vertices, faces) of the tiles held (a vertex on a tile's border counts per tile)."""
        return (sum(len(v) for v, _ in self.current.values()),
                sum(len(f) for _, f in self.current.values()))

    def sample_vertices(self, count: int) -> np.ndarray:
        """About ``count`` of the tiles' vertices (K,3), spread over all of them (every n-th of
        each tile): enough for a colour scale without gathering the whole mesh."""
        total = self.size()[0]
        if total == 0:
            return np.zeros((0, 3))
        every = max(1, total // max(1, count))
        return np.concatenate([v[::every] for v, _ in self.current.values()])

    def _close(self, sent: np.ndarray, new: np.ndarray) -> bool:
        """Every vertex of each (V,3) set within ``tolerance`` of the other set."""
        if self.tolerance == 0:
            return sent.shape == new.shape and np.array_equal(sent, new)
        for a, b in ((sent, new), (new, sent)):
            if len(b) == 0:
                return len(a) == 0
            d, _ = cKDTree(b).query(a, distance_upper_bound=self.tolerance)
            if not np.isfinite(d).all():
                return False
        return True

    @classmethod
    def for_mesher(cls, grid: float) -> "MeshTiles":
        """Tiles of a mesher's blocks on a ``grid`` m grid, sent again once a vertex moved
        ``GRID_SHARE`` of the grid step."""
        return cls(GRID_SHARE * grid)

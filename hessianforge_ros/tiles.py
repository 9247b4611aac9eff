"""A mesh cut into tiles that keep their identity from one mesh to the next, and which changed.

The node re-meshes the box around the sensor and publishes the map's mesh as one marker per tile:
only the tiles whose triangles changed since the last publication (and removals), so the traffic
of an update grows with the area that changed, not with the map. A tile is a cube of ``edge``
metres on a grid anchored at the origin (the mesher's blocks); a triangle belongs to the tile
holding its centroid. Tile ids are small integers, given in the order tiles first appear and kept
for the node's lifetime.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .voxels import CellKeys, cells


GRID_SHARE = 0.25  # a tile is sent again once a vertex moved this share of the mesh grid


class MeshTiles:
    def __init__(self, edge: float, tolerance: float = 0.0):
        """Args: edge (m) of a tile; tolerance (m): how far a tile's vertices may move before it
        counts as changed (0: any change)."""
        if not edge > 0 or tolerance < 0:
            raise ValueError(f"MeshTiles needs edge > 0 and tolerance >= 0, got {edge}, {tolerance}")
        self.edge, self.tolerance = float(edge), float(tolerance)
        self._ids: dict[tuple[int, int, int], int] = {}
        self.current: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # what was sent, by tile

    def split(self, vertices: np.ndarray, faces: np.ndarray) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """{tile id: (vertices (V_t,3), faces (F_t,3) into them)} of a mesh (V,3) m, (F,3)."""
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        if len(faces) == 0:
            return {}
        tile_of_face = cells(vertices[faces].mean(axis=1), self.edge)
        layout = CellKeys.around(tile_of_face)
        keys = layout.pack(tile_of_face)
        order = np.argsort(keys, kind="stable")
        distinct, starts = np.unique(keys[order], return_index=True)
        out = {}
        for key, group in zip(layout.unpack(distinct), np.split(order, starts[1:])):
            used, local = np.unique(faces[group], return_inverse=True)
            cell = tuple(int(c) for c in key)
            tile = self._ids.setdefault(cell, len(self._ids))
            out[tile] = (vertices[used], local.reshape(-1, 3))
        return out

    def update(self, vertices: np.ndarray, faces: np.ndarray
               ) -> tuple[dict[int, tuple[np.ndarray, np.ndarray]], set[int]]:
        """Take the new mesh: (the tiles that changed since they were last sent, by id; the ids
        of tiles that no longer hold any triangle). A tile whose vertices all lie within
        ``tolerance`` of the sent ones and the other way round has not changed (training moves
        the whole field by fractions of a millimetre between two meshes) and keeps the sent
        version in ``current``."""
        tiles = self.split(vertices, faces)
        changed = {tile: new for tile, new in tiles.items()
                   if tile not in self.current or not self._close(self.current[tile][0], new[0])}
        removed = set(self.current) - set(tiles)
        self.current = {tile: changed.get(tile, self.current.get(tile)) for tile in tiles}
        return changed, removed

    def _close(self, sent: np.ndarray, new: np.ndarray) -> bool:
        """Every vertex of each (V,3) set within ``tolerance`` of the other set."""
        if self.tolerance == 0:
            return sent.shape == new.shape and np.array_equal(sent, new)
        for a, b in ((sent, new), (new, sent)):
            d, _ = cKDTree(b).query(a, distance_upper_bound=self.tolerance)
            if not np.isfinite(d).all():
                return False
        return True

    @classmethod
    def for_mesher(cls, block_cells: int, grid: float) -> "MeshTiles":
        """Tiles of a mesher's blocks (``block_cells`` cells of ``grid`` m), sent again once a
        vertex moved ``GRID_SHARE`` of the grid step."""
        return cls(block_cells * grid, GRID_SHARE * grid)

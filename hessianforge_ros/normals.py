"""Surface normals of a scan and the incidence angle of each ray, for tangent-plane labels.

The projective label r - t of a sample at t along a ray that hits at range r is the distance to the
hit along the ray; the distance to the surface is (r - t) * |cos a|, a the angle between the ray and
the surface normal, wherever the surface is planar over that distance. On ground seen at grazing
incidence (|cos a| ~ 0.1 at 15 m for a sensor 1.7 m up) projective labels call a sample 3 cm above
the ground "0.3 m free", which pushes the zero level set down where the ground is sparsely hit.

Normals come from a principal component analysis of each hit's k nearest neighbours in the scan
(scipy KD-tree; the 3x3 eigenproblems in closed form). A neighbourhood gives no normal when it is a
line (one ring of a spinning LiDAR far out on the ground: the rings are metres apart) or not a
plane (edges, foliage); those rays keep the projective label (cosine 1), an upper bound of the
distance.

Where the scan's own neighbourhood gives no normal, a ``HitMap`` of earlier scans' hits (one per
voxel, world frame) joins the neighbour search: ground that one scan sees as rings metres apart was
seen by earlier scans from elsewhere, and the union resolves its plane (simulated street, ground
hits 20-30 m out: a valid normal for 44 % from the scan alone, 84 % with the map).

The scan's hits are thinned to one per quarter-leaf cube first (the cloud the octree's rays are
walked from): a 124k-point scan leaves 79k, its KD-tree builds in half the time, and the wider
neighbourhoods near the sensor fit the ground better (flat ground of a street scan, 1 - |n_z|:
90th percentile 0.0010 against 0.0025 with every hit; 71 against 63 % of the rays resolved).

A surface's normal does not change from scan to scan, so :class:`ScanNormals` keeps each estimate
in the hit map's voxel, with the range it was made from, and estimates again only for rays into a
voxel never estimated or seen from at most half that range now (a closer look: a denser, more
accurate neighbourhood). Driving down a street, most of a scan's rays reuse an estimate.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .raycast import first_per_cube
from .voxels import CellKeys, cells

LINE_RATIO = 0.05  # middle / largest eigenvalue below this: the neighbourhood is a line
RESOLVED_RATIO = 9.0  # middle / smallest eigenvalue below this: the normal is not resolved (a noisy
# line's two short axes are both range noise: on one scan of the street this rule cut the 90th
# percentile of the cosine error on ground 10-20 m out from 0.026 to 0.006)
PLANE_RATIO = 0.05  # smallest / sum of eigenvalues above this: the neighbourhood is not a plane
REFRESH_RANGE = 0.5  # estimate again when a ray reaches a voxel from this share of the range or less
SUPPORT_REBUILD_SCANS = 10  # the hit map's KD-tree is rebuilt at most this many scans apart
PRUNE_SHARE = 0.1  # the hit map drops points beyond its radius when the sensor moved this share of it


def _tree(points: np.ndarray) -> cKDTree:
    # sliding-midpoint splits: built 1.6x faster than median splits (124k points: 16 against 25 ms)
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def _eigen(cov: np.ndarray):
    """Eigenvalues (M,3) ascending and the eigenvector (M,3) of the smallest, of symmetric (M,3,3)
    matrices, in closed form (Smith's trigonometric solution; 30x faster than batched eigh)."""
    a00, a11, a22 = cov[:, 0, 0], cov[:, 1, 1], cov[:, 2, 2]
    a01, a02, a12 = cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p2 = (a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1
    p = np.sqrt(p2 / 6.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        b00, b11, b22 = (a00 - q) / p, (a11 - q) / p, (a22 - q) / p
        b01, b02, b12 = a01 / p, a02 / p, a12 / p
        det = b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
        phi = np.arccos(np.clip(np.nan_to_num(det / 2.0), -1.0, 1.0)) / 3.0
    top = np.where(p > 0, q + 2.0 * p * np.cos(phi), q)
    low = np.where(p > 0, q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0), q)
    mid = 3.0 * q - top - low
    # the smallest eigenvalue's vector: the longest cross product of two rows of (A - low I)
    r0 = np.stack([a00 - low, a01, a02], axis=1)
    r1 = np.stack([a01, a11 - low, a12], axis=1)
    r2 = np.stack([a02, a12, a22 - low], axis=1)
    crosses = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)])  # (3,M,3)
    norms = np.linalg.norm(crosses, axis=2)
    best = np.argmax(norms, axis=0)
    rows = np.arange(cov.shape[0])
    vec = crosses[best, rows] / np.maximum(norms[best, rows], 1e-300)[:, None]
    return np.stack([low, mid, top], axis=1), vec


def _normals_of(neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PCA normals (M,3) and validity (M,) of neighbourhoods (M,k,3) m."""
    nb = neighbours - neighbours.mean(axis=1, keepdims=True)
    cov = np.matmul(nb.transpose(0, 2, 1), nb) / nb.shape[1]
    eigval, vec = _eigen(cov)
    eigval = np.maximum(eigval, 0.0)
    total = eigval.sum(axis=1) + 1e-12
    valid = ((eigval[:, 1] > LINE_RATIO * eigval[:, 2]) & (eigval[:, 1] > RESOLVED_RATIO * eigval[:, 0])
             & (eigval[:, 0] < PLANE_RATIO * total))
    return vec, valid


def pca_normals(points: np.ndarray, k: int, query: np.ndarray | None = None,
                tree: cKDTree | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals (M,3) and a validity mask (M,) bool at query points (M,3) m (None: the cloud
    itself), from the k nearest neighbours in a cloud points (N,3) m (``tree``: its KD-tree)."""
    query = points if query is None else query
    n = points.shape[0]
    if n < 3 or query.shape[0] == 0:
        return np.zeros((query.shape[0], 3)), np.zeros(query.shape[0], dtype=bool)
    k = min(k, n)
    _, idx = (tree or _tree(points)).query(query, k=k, workers=1)
    return _normals_of(points[idx.reshape(query.shape[0], k)])


def _merged_neighbours(query, k, first: tuple[np.ndarray, cKDTree], second: tuple[np.ndarray, cKDTree]):
    """The k nearest (M,k,3) to ``query`` (M,3) among two clouds, each (points, tree)."""
    found = []
    for points, tree in (first, second):
        kk = min(k, points.shape[0])
        d, i = tree.query(query, k=kk, workers=1)
        found.append((d.reshape(len(query), kk), points[i.reshape(len(query), kk)]))
    dist = np.concatenate([f[0] for f in found], axis=1)
    pts = np.concatenate([f[1] for f in found], axis=1)
    nearest = np.argsort(dist, axis=1)[:, :k]
    return np.take_along_axis(pts, nearest[..., None], axis=1)


def _cosines(query: np.ndarray, origin: np.ndarray, normals: np.ndarray, valid: np.ndarray,
             floor: float) -> np.ndarray:
    ray = query - np.asarray(origin, dtype=np.float64).reshape(1, 3)
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-12)
    c = np.abs(np.einsum("ni,ni->n", ray, normals))
    return np.where(valid, np.clip(c, floor, 1.0), 1.0)


def incidence_cosines(points: np.ndarray, origin: np.ndarray, k: int, floor: float,
                      index: np.ndarray | None = None, support: np.ndarray | None = None) -> np.ndarray:
    """|cos| of the angle between each hit's ray and its surface normal, in [floor, 1].

    Args: points (N,3) hits (m) and origin (3,) sensor position (m), in one frame; k neighbours per
    normal; floor: the smallest cosine returned (a ray exactly along the surface gives no label);
    index (M,) the hits to return cosines for (None: all), their neighbours taken from all points;
    support (K,3) further points (m, same frame; a ``HitMap``'s) that join the neighbour search for
    the hits whose neighbourhood in the scan gives no normal.
    Returns (M,) cosines; rays without a valid normal get 1 (the projective label).
    """
    points = np.asarray(points, dtype=np.float64)
    query = points if index is None else points[np.asarray(index)]
    cos = np.ones(query.shape[0])
    cloud = points[np.isfinite(points).all(axis=1)]
    finite = np.isfinite(query).all(axis=1)
    if not finite.any():
        return cos
    query = query[finite]
    normals, valid = pca_normals(cloud, k, query)
    if support is not None and len(support) and not valid.all() and len(cloud) >= 3:
        redo = np.flatnonzero(~valid)
        support = np.asarray(support, dtype=np.float64)
        normals[redo], valid[redo] = _normals_of(_merged_neighbours(
            query[redo], k, (cloud, _tree(cloud)), (support, _tree(support))))
    cos[np.flatnonzero(finite)] = _cosines(query, origin, normals, valid, floor)
    return cos


class HitMap:
    """Hits of earlier scans for the neighbour search, one point per cubic voxel (the first seen),
    kept within ``radius`` of the latest sensor position; each voxel also holds the normal
    estimated there (see :class:`ScanNormals`).

    Points and estimates are stored in insertion order (``points``, ``normals``, ``normal_valid``,
    ``normal_range``, rows of one table); ``keys`` holds the voxel keys sorted, with each one's row,
    so a scan's new voxels cost a merge of two integer arrays, not of the whole table.

    Args: voxel edge (m); radius (m).
    """

    _layout = CellKeys.world()
    _COLUMNS = (("points", (3,), np.float64, 0.0), ("normals", (3,), np.float32, 0.0),
                ("normal_valid", (), bool, False), ("normal_range", (), np.float32, np.inf),
                ("_key_of_row", (), np.int64, 0))

    def __init__(self, voxel: float, radius: float):
        if voxel <= 0.0 or radius <= 0.0:
            raise ValueError(f"HitMap needs a positive voxel and radius, got {voxel} and {radius}")
        self.voxel = float(voxel)
        self.radius = float(radius)
        self.rows = 0
        self._table = {name: np.full((0, *shape), fill, dtype=dtype) for name, shape, dtype, fill in self._COLUMNS}
        self.keys = np.zeros(0, dtype=np.int64)  # (M,) voxel keys, ascending
        self._rows = np.zeros(0, dtype=np.int64)  # (M,) the row of each of keys
        self._pruned_at: np.ndarray | None = None  # sensor position (3,) at the last pruning

    def __len__(self) -> int:
        return self.rows

    def __getattr__(self, name):  # the table's columns, rows in use only
        table = self.__dict__.get("_table")
        if table is not None and name in table:
            return table[name][: self.rows]
        raise AttributeError(name)

    def key(self, points: np.ndarray) -> np.ndarray:
        """(N,3) m -> (N,) int64 voxel keys."""
        ijk = cells(points, self.voxel)
        if not self._layout.contains(ijk).all():
            raise ValueError(f"hits beyond +-{-self._layout.low[0] * self.voxel:.0f} m of the "
                             "world origin do not fit the hit map's voxel keys")
        return self._layout.pack(ijk)

    def find(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K,) voxel keys -> (rows (K,) of the table, meaningful where found, found (K,) bool)."""
        if self.rows == 0:
            return np.zeros(keys.shape, dtype=np.int64), np.zeros(keys.shape, dtype=bool)
        pos = np.minimum(np.searchsorted(self.keys, keys), self.keys.size - 1)
        return self._rows[pos], self.keys[pos] == keys

    def add(self, points: np.ndarray, origin: np.ndarray, finite: bool = False) -> None:
        """Insert a scan's hits (N,3) m into voxels not yet taken (non-finite rows are skipped;
        ``finite``: there are none), then drop points farther than ``radius`` from origin (3,) m
        (once the sensor has moved PRUNE_SHARE of the radius since the last time: in between,
        the map only holds a few more points far out)."""
        points = np.asarray(points, dtype=np.float64)
        if not finite:
            points = points[np.isfinite(points).all(axis=1)]
        first = first_per_cube(points, self.voxel)  # one point per voxel, the first
        keys = self.key(points[first])
        new = ~self.find(keys)[1]
        self._append(keys[new], points[first[new]])
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        if self._pruned_at is None or np.linalg.norm(origin - self._pruned_at) > PRUNE_SHARE * self.radius:
            self._pruned_at = origin
            near = np.linalg.norm(self.points - origin, axis=1) <= self.radius
            if not near.all():
                self._keep(near)

    def _append(self, keys: np.ndarray, points: np.ndarray) -> None:
        """Add absent, distinct voxel ``keys`` (K,) with their points (K,3) (no estimates yet)."""
        m = keys.size
        if m == 0:
            return
        start, end = self.rows, self.rows + m
        for name, shape, dtype, fill in self._COLUMNS:
            column = self._table[name]
            if end > column.shape[0]:
                grown = np.full((max(2 * column.shape[0], end, 1024), *shape), fill, dtype=dtype)
                grown[:start] = column[:start]
                self._table[name] = column = grown
            column[start:end] = fill
        self._table["points"][start:end] = points
        self._table["_key_of_row"][start:end] = keys
        self.rows = end
        order = np.argsort(keys)
        at = np.searchsorted(self.keys, keys[order])
        self.keys = np.insert(self.keys, at, keys[order])
        self._rows = np.insert(self._rows, at, start + order)

    def _keep(self, mask: np.ndarray) -> None:
        """Keep the rows where ``mask`` (rows,) (order kept)."""
        kept = {name: self._table[name][: self.rows][mask] for name, _, _, _ in self._COLUMNS}
        self._table, self.rows = kept, int(mask.sum())
        order = np.argsort(kept["_key_of_row"])
        self.keys, self._rows = kept["_key_of_row"][order], order

    def load(self, points: np.ndarray) -> None:
        """Replace the map by ``points`` (M,3) m, e.g. a checkpoint's; of several points in one voxel
        the first is kept, the order kept (the next ``add`` applies the radius); no estimates."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        points = points[np.isfinite(points).all(axis=1)]
        self.__init__(self.voxel, self.radius)
        first = first_per_cube(points, self.voxel)
        self._append(self.key(points[first]), points[first])

    def set_normals(self, rows: np.ndarray, normals: np.ndarray, valid: np.ndarray,
                    ranges: np.ndarray) -> None:
        """Store the estimates of ``rows`` (K,): normals (K,3), valid (K,), ranges (K,) m."""
        self._table["normals"][rows] = normals
        self._table["normal_valid"][rows] = valid
        self._table["normal_range"][rows] = ranges


class ScanNormals:
    """Incidence cosines of a scan's rays; with a hit map (``voxel`` > 0), each voxel's normal is
    estimated a few times, not at every scan (see the module's notes), and the map resolves the
    normals a scan alone cannot.

    Args: k neighbours; floor: the smallest cosine; voxel (m) and radius (m) of the hit map.
    """

    def __init__(self, k: int, floor: float, voxel: float = 0.0, radius: float = 0.0):
        self.map = HitMap(voxel, radius) if voxel > 0 else None
        self.k, self.floor = k, floor
        self._support: tuple[np.ndarray, cKDTree] | None = None
        self._support_age = 0
        self.estimated = 0  # rays whose normal was estimated in the last call (the rest reused one)

    @classmethod
    def from_config(cls, sc) -> "ScanNormals":
        """The estimator training uses, from a ``SamplingConfig``: its neighbours and cosine floor,
        and a hit map of ``normal_map_voxel`` kept within ``max_range`` of the sensor."""
        return cls(sc.normal_neighbors, sc.min_incidence_cos, sc.normal_map_voxel, sc.max_range)

    def cosines(self, query: np.ndarray, origin: np.ndarray, cloud: np.ndarray) -> np.ndarray:
        """(R,) |cos| in [floor, 1] of the rays from ``origin`` (3,) to the hits ``query`` (R,3) m;
        neighbours come from ``cloud`` (C,3) m, the scan's valid hits (finite, in range), which
        then join the hit map."""
        query = np.asarray(query, dtype=np.float64)
        cloud = np.asarray(cloud, dtype=np.float64)
        origin = np.asarray(origin, dtype=np.float64).reshape(3)
        rng = np.linalg.norm(query - origin, axis=1)
        normals = np.zeros((len(query), 3))
        valid = np.zeros(len(query), dtype=bool)
        redo = np.ones(len(query), dtype=bool)
        if self.map is not None:
            keys = self.map.key(query)
            rows, found = self.map.find(keys)
            if len(self.map):
                normals[found] = self.map.normals[rows[found]]
                valid[found] = self.map.normal_valid[rows[found]]
                redo = ~found | (rng <= REFRESH_RANGE * self.map.normal_range[rows])
        todo = np.flatnonzero(redo)
        self.estimated = int(todo.size)
        if todo.size and cloud.shape[0] >= 3:
            scan = (cloud, _tree(cloud))
            normals[todo], valid[todo] = pca_normals(cloud, self.k, query[todo], scan[1])
            lost = todo[~valid[todo]]
            if lost.size and self.map is not None and len(self.map):
                normals[lost], valid[lost] = _normals_of(
                    _merged_neighbours(query[lost], self.k, scan, self._support_tree()))
        cos = _cosines(query, origin, normals, valid, self.floor)
        if self.map is not None:
            self.map.add(cloud, origin, finite=True)
            if todo.size:  # keep the new estimates in their voxels (every queried voxel exists now)
                at, _ = self.map.find(keys[todo])
                self.map.set_normals(at, normals[todo], valid[todo], rng[todo])
            self._support_age += 1
        return cos

    def restore(self, state: dict) -> None:
        """Load a checkpoint's hit map (``hit_map`` points; with ``hit_map_normals``,
        ``hit_map_normal_valid`` and ``hit_map_normal_range`` in the map's order, its estimates)
        and the hit map's KD-tree points and age (``support``, ``support_age``)."""
        self.map.load(state["hit_map"])
        if state.get("hit_map_normals") is not None and len(state["hit_map_normals"]) == len(self.map):
            self.map.set_normals(np.arange(len(self.map)), state["hit_map_normals"],
                                 state["hit_map_normal_valid"], state["hit_map_normal_range"])
        support = state.get("support")
        self._support = None if support is None else (support, _tree(support))
        self._support_age = int(state.get("support_age", 0))

    def _support_tree(self) -> tuple[np.ndarray, cKDTree]:
        """The hit map's points and KD-tree, rebuilt when older than SUPPORT_REBUILD_SCANS scans."""
        if self._support is None or self._support_age >= SUPPORT_REBUILD_SCANS:
            points = self.map.points.copy()
            self._support, self._support_age = (points, _tree(points)), 0
        return self._support

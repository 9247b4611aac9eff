"""Masked, chunked SDF grid -> marching cubes -> cleaned world-frame triangle mesh.

Space is cut into cubic blocks of ``block_cells`` grid cells (edge ``block_cells * resolution`` m) on a
global grid anchored at the origin, so neighbouring blocks share their boundary samples exactly. Only
blocks overlapping allocated leaf nodes are meshed, and inside a block only *observed* cells keep their
triangles: every leaf the cell overlaps is allocated, and training samples fell in it
(``min_leaf_samples``; leaves exist wherever a scan measured surface, but the field is only fitted
where samples were drawn) or the triangle lies within ``unfitted_reach`` of a hit (an unfitted
leaf beside fitted ones takes its field from them, right next to the points it holds, a guess
farther out). Such a leaf is meshed up to its faces: a cell's corners on a face of
the mapped region take the field's value from the allocated side (the field is continuous across
faces). No surface is invented in unknown or unfitted space, nor behind observed surfaces: a cell
also needs a free-side corner (u > 0) in a leaf seen free, one that the last ``free_side_depth``
metres of some ray crossed before its hit (deep behind a surface, where only behind-surface samples
reach, the field may turn positive again and would give a second, inverted surface). Last, a
triangle is kept only near measured points: each of its vertices close to a quarter-leaf cell
that held a hit (``octree.hit_cells_at``). Far out a ring of hits fits leaves metres wide on either
side of it, and there the field is least constrained. How close depends on how densely that cell's
surroundings were hit (``hit_reach``): ``hit_distance_dense`` where every cell around is set (surface
the scans covered, so surface farther out is the field's guess), up to ``hit_distance`` between the
sparse rings of far or grazing surface.

``Mesher`` caches each block's mesh: ``update`` re-meshes only the blocks near the sensor (the node's
cheap path: its cost grows with the box, not with the map), ``full_mesh`` re-meshes everything (the
save service); ``assemble`` welds cached blocks into one mesh.
"""
from __future__ import annotations

import time

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from .config import MesherConfig
from .field import NeuralSDF
from . import morton
from .morton import sorted_unique
from .voxels import CellKeys

OUTSIDE_VALUE = 1.0  # SDF stand-in (m) at unobserved grid points; their cells are dropped anyway
_CORNERS = [(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]
FACE_STEP = 1e-3  # of a grid cell: how far a point on a leaf's face is moved to read the leaf beside


def _any_corner(mask: np.ndarray) -> np.ndarray:
    """(G,n,n,n) per grid point -> (G,n-1,n-1,n-1) per cell: some corner set."""
    c = mask.shape[1] - 1
    out = np.zeros((mask.shape[0], c, c, c), dtype=bool)
    for dx, dy, dz in _CORNERS:
        out |= mask[:, dx:dx + c, dy:dy + c, dz:dz + c]
    return out


def cell_probes(res: float, leaf: float) -> np.ndarray:
    """(P,3) offsets (m) from a grid cell's centre to points inside every leaf the cell overlaps:
    the centre alone when the leaf edge is a whole multiple of the cell's ``res`` (each cell then
    lies in one leaf: leaves and grid share the origin), else the cell's 8 corners drawn in by
    ``FACE_STEP`` of the cell (which covers every leaf when ``res <= leaf``)."""
    ratio = leaf / res
    if abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1:
        return np.zeros((1, 3))
    return (np.array(_CORNERS, dtype=float) - 0.5) * res * (1.0 - FACE_STEP)


def cell_state(field: NeuralSDF, low: np.ndarray, res: float, min_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Of grid cells with lower corners ``low`` (N,3) m and edge ``res`` m: (N,) bool every leaf
    they overlap is allocated, (N,) bool every one also counted ``min_samples`` training samples."""
    probes = cell_probes(res, field.octree.leaf_size)
    points = (low[None, :, :] + 0.5 * res + probes[:, None, :]).reshape(-1, 3).astype(np.float32)
    inside, support = field.octree.leaf_state(torch.from_numpy(points))
    inside = inside.cpu().numpy().reshape(len(probes), -1)
    fitted = inside & (support.cpu().numpy().reshape(len(probes), -1) >= min_samples)
    return inside.all(axis=0), fitted.all(axis=0)


def query_closed(field: NeuralSDF, points: torch.Tensor, res: float, chunk: int) -> np.ndarray:
    """(N,) float32 SDF at ``points`` (N,3) m, NaN where no allocated leaf touches the point. A
    point on the face, edge or corner of an unallocated leaf is read from the first allocated leaf
    it borders, by moving it ``FACE_STEP * res`` m (``res``: the grid's cell edge) into that leaf
    (the field is continuous across faces: the value differs from the face's by that step times
    |grad u| at most)."""
    sdf, inside = (t.cpu().numpy() for t in field.query(points, chunk=chunk))
    missing = np.flatnonzero(~inside)
    if missing.size:
        moves = (torch.tensor(_CORNERS, dtype=points.dtype) * 2.0 - 1.0) * (FACE_STEP * res)  # (8,3)
        moved = points[torch.from_numpy(missing)][None, :, :] + moves[:, None, :]  # (8,M,3)
        allocated = field.octree.leaf_state(moved.reshape(-1, 3))[0].cpu().numpy().reshape(8, -1)
        found = allocated.any(axis=0)
        first = allocated.argmax(axis=0)[found]
        sdf[missing[found]] = field.query(moved[first, np.flatnonzero(found)], chunk=chunk)[0].cpu().numpy()
    return sdf


def _corners_of(cells: np.ndarray) -> np.ndarray:
    """(G,c,c,c) per cell -> (G,c+1,c+1,c+1) per grid point: a corner of some set cell."""
    c = cells.shape[1]
    out = np.zeros((cells.shape[0], c + 1, c + 1, c + 1), dtype=bool)
    for dx, dy, dz in _CORNERS:
        out[:, dx:dx + c, dy:dy + c, dz:dz + c] |= cells
    return out


def _empty():
    return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)


def by_block(vertices: np.ndarray, faces: np.ndarray, owner: np.ndarray, keys) -> dict:
    """A mesh (V,3) m, (F,3) cut back into blocks: {keys[i]: (vertices (V_i,3), faces (F_i,3))}
    for the faces whose ``owner`` (F,) is i (blocks without faces omitted)."""
    order = np.argsort(owner, kind="stable")
    present, starts = np.unique(owner[order], return_index=True)
    out = {}
    for i, group in zip(present, np.split(order, starts[1:])):
        used, local = np.unique(faces[group], return_inverse=True)
        out[keys[i]] = (vertices[used], local.reshape(-1, 3))
    return out


def hit_cells_near(field: NeuralSDF, points: np.ndarray, distance: float) -> np.ndarray:
    """(P,3) float64 centres (m) of the hit cells of the leaves within ``distance`` m (rounded up
    to whole leaves) of the leaves of ``points`` (N,3) m: every hit cell within ``distance`` of a
    point, and some farther."""
    w = field.octree.leaf_size
    r = int(np.ceil(distance / w))
    own = morton.decode_array(np.unique(morton.encode_array(np.floor(points / w).astype(np.int64))))
    steps = np.arange(-r, r + 1)
    offsets = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), -1).reshape(-1, 3)
    codes = np.unique(morton.encode_array((own[:, None, :] + offsets).reshape(-1, 3)))
    return field.octree.hit_cells_at(torch.from_numpy(codes)).numpy()


def hit_reach(tree: cKDTree, cells: np.ndarray, cfg: MesherConfig) -> np.ndarray:
    """(C,) m: how far from each of the hit cells' centres ``cells`` (C,3) m surface is kept: the
    radius that holds ``cfg.hit_neighbours`` other hit cells of ``tree`` around it, clipped to
    [``hit_distance_dense``, ``hit_distance``]. Where a surface was hit densely (near, facing the
    sensor) every quarter-leaf cell is set and the reach is the lower bound; between the rings of
    far or grazing surface, metres of sparse hits, it grows to the upper one."""
    k = cfg.hit_neighbours + 1  # the cell itself is its own nearest
    radius = tree.query(cells, k=k, distance_upper_bound=cfg.hit_distance)[0][:, -1]
    return np.clip(radius, cfg.hit_distance_dense, cfg.hit_distance)  # inf: fewer within reach


class Mesher:
    def __init__(self, cfg: MesherConfig):
        self.cfg = cfg
        self.res = float(cfg.resolution)
        self.cells = int(cfg.block_cells)
        self.block_size = self.cells * self.res
        self.cache: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}

    def memory_bytes(self) -> int:
        """Bytes of the cached block meshes."""
        return sum(v.nbytes + f.nbytes for v, f in self.cache.values())

    # ------------------------------------------------------------------ blocks
    def blocks(self, field: NeuralSDF, lo=None, hi=None) -> np.ndarray:
        """(K,3) int block coordinates overlapping allocated leaves, optionally inside the box [lo, hi] (m)."""
        w = field.octree.leaf_size
        found = []
        for leaves in field.octree.leaf_coord_parts():  # in parts: a large map's spans are GBs
            leaves = leaves.cpu().numpy()
            if lo is not None and leaves.shape[0]:  # only the leaves of blocks that can touch the box
                reach = self.block_size
                near = np.all(((leaves + 1) * w >= np.asarray(lo) - reach)
                              & (leaves * w <= np.asarray(hi) + reach), axis=1)
                leaves = leaves[near]
            if leaves.shape[0]:
                found.append(self._distinct(self._spans(leaves, w)))
        if not found:
            return np.zeros((0, 3), dtype=np.int64)
        blocks = self._distinct(np.concatenate(found))
        if lo is not None:
            b_lo = blocks * self.block_size
            b_hi = b_lo + self.block_size
            keep = np.all((b_hi >= np.asarray(lo)) & (b_lo <= np.asarray(hi)), axis=1)
            blocks = blocks[keep]
        return blocks

    def _spans(self, leaves: np.ndarray, w: float) -> np.ndarray:
        """(8M,3) the blocks each of the leaves (M,3) of edge ``w`` m overlaps (repeats kept)."""
        first = np.floor(leaves * w / self.block_size).astype(np.int64)
        last = np.floor(((leaves + 1) * w - 1e-9) / self.block_size).astype(np.int64)
        spans = [first]
        for axis_mask in range(1, 8):  # a leaf may straddle block borders on each axis
            pick = np.array([(axis_mask >> a) & 1 for a in range(3)], dtype=bool)
            spans.append(np.where(pick, last, first))
        return np.concatenate(spans)

    @staticmethod
    def _distinct(blocks: np.ndarray) -> np.ndarray:
        """The distinct rows of (K,3) int blocks, by sorting packed keys (np.unique(axis=0) took
        0.7 s for a street's leaves)."""
        layout = CellKeys.around(blocks)
        return layout.unpack(sorted_unique(layout.pack(blocks)))

    def _grid(self, block: np.ndarray) -> np.ndarray:
        """((cells+1)^3, 3) float32 grid points of a block (m), in C order of (i, j, k)."""
        n = self.cells + 1
        idx = np.stack(np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij"), -1)
        return ((idx.reshape(-1, 3) + block * self.cells) * self.res).astype(np.float32)

    # ------------------------------------------------------------------ meshing
    def mesh_blocks(self, field: NeuralSDF, blocks: np.ndarray, progress=None) -> dict:
        """Mesh the given blocks -> {block key: (vertices (V,3) m, faces (F,3))} (empty blocks omitted).

        The masks come first, from octree lookups (one per cell, and the seen marks at the fitted
        cells' corners); the field is evaluated only at the corners of candidate cells (fitted, a corner in
        a leaf seen free), the only cells whose triangles are kept. ``progress(done, total)``, if
        given, is called after each group of blocks.
        """
        out = {}
        n, c = self.cells + 1, self.cells
        per_group = max(1, self.cfg.chunk_points // (n**3))
        for g in range(0, len(blocks), per_group):
            group = blocks[g:g + per_group]
            grid = torch.from_numpy(np.concatenate([self._grid(b) for b in group]))
            shape = (len(group), n, n, n)
            lows = grid.numpy().reshape(shape + (3,))[:, :c, :c, :c].reshape(-1, 3)
            allocated, fitted = (m.reshape(len(group), c, c, c) for m in
                                 cell_state(field, lows, self.res, self.cfg.min_leaf_samples))
            meshable = allocated if self.cfg.unfitted_reach > 0 else fitted
            seen = np.ones(shape, dtype=bool)
            if self.cfg.free_side_depth > 0:  # looked up at the meshable cells' corners only
                at = np.flatnonzero(_corners_of(meshable))
                seen = np.zeros(shape, dtype=bool)
                seen.flat[at] = field.octree.seen_free(grid[torch.from_numpy(at)]).cpu().numpy()
            candidate = meshable & _any_corner(seen)  # (G,c,c,c)
            needed = _corners_of(candidate)
            at = np.flatnonzero(needed)
            sdf = np.full(needed.size, OUTSIDE_VALUE, dtype=np.float32)
            if at.size:
                sdf[at] = query_closed(field, grid[torch.from_numpy(at)], self.res, self.cfg.chunk_points)
            unread = np.isnan(sdf).reshape(shape)  # float rounding far from the origin: drop the cells
            if unread.any():
                candidate &= ~_any_corner(unread)
                sdf[np.isnan(sdf)] = OUTSIDE_VALUE
            sdf = sdf.reshape(shape)
            for b, values, need, cand, free, fit in zip(group, sdf, needed, candidate, seen & (sdf > 0), fitted):
                mesh = self._mesh_block(b, values, need, cand, free, fit)
                if mesh is not None and (self.cfg.hit_distance > 0 or not mesh[2].all()):
                    mesh = self._near_hits(field, *mesh)
                if mesh is not None:
                    out[tuple(int(v) for v in b)] = mesh[:2]
            if progress is not None:
                progress(g + len(group), len(blocks))
        return out

    def _near_hits(self, field: NeuralSDF, verts: np.ndarray, faces: np.ndarray, fitted: np.ndarray):
        """A block's mesh (V,3) m, (F,3), with (F,) bool its faces in fitted cells, without the
        triangles that have a vertex farther from the nearest hit cell's centre than that cell's
        reach (``hit_reach``; all kept when ``hit_distance`` is 0) or, in an unfitted cell, than
        ``unfitted_reach``; None when none is left."""
        cfg = self.cfg
        far = max(cfg.hit_distance, cfg.unfitted_reach)
        centres = hit_cells_near(field, verts, far)
        if len(centres) == 0:
            return None
        d, nearest = cKDTree(centres).query(verts, k=1, distance_upper_bound=far)
        near = d <= cfg.hit_distance if cfg.hit_distance > 0 else np.ones(len(verts), dtype=bool)
        loose = np.flatnonzero(near & (d > cfg.hit_distance_dense))
        if cfg.hit_distance > 0 and cfg.hit_neighbours and loose.size:
            cells, inverse = np.unique(nearest[loose], return_inverse=True)
            around = cKDTree(hit_cells_near(field, centres[cells], cfg.hit_distance))
            near[loose] = d[loose] <= hit_reach(around, centres[cells], cfg)[inverse]
        close = d <= cfg.unfitted_reach
        keep = near[faces].all(axis=1) & (fitted | close[faces].all(axis=1))
        faces = faces[keep]
        if faces.shape[0] == 0:
            return None
        used, faces = np.unique(faces, return_inverse=True)
        return verts[used], faces.reshape(-1, 3), fitted[keep]

    def _mesh_block(self, block, values: np.ndarray, needed: np.ndarray, candidate: np.ndarray,
                    free: np.ndarray, fitted: np.ndarray):
        """Mesh one block: SDF ``values`` (n,n,n), evaluated where ``needed`` (the corners of the
        ``candidate`` cells (c,c,c)), free-side samples (u > 0) in leaves seen free ``free``
        (n,n,n), the cells in fitted leaves ``fitted`` (c,c,c): (vertices (V,3) m, faces (F,3),
        (F,) bool the faces in fitted cells), or None when nothing is kept. A candidate cell keeps
        its triangles when one of its corners is free."""
        c = self.cells
        observed = candidate & _any_corner(free[None])[0]
        if not observed.any():
            return None
        evaluated = values[needed]
        if evaluated.min() > 0 or evaluated.max() < 0:  # no zero crossing among observed samples
            return None
        verts, faces, _, _ = marching_cubes(values, level=0.0, gradient_direction="descent")
        # Each triangle lies in one cell; keep those whose cell was observed.
        cell = np.clip(np.floor(verts[faces].mean(axis=1)).astype(np.int64), 0, c - 1)
        kept = observed[cell[:, 0], cell[:, 1], cell[:, 2]]
        faces, cell = faces[kept], cell[kept]
        if faces.shape[0] == 0:
            return None
        used, faces = np.unique(faces, return_inverse=True)
        origin = np.asarray(block) * c
        return ((verts[used] + origin) * self.res, faces.reshape(-1, 3),
                fitted[cell[:, 0], cell[:, 1], cell[:, 2]])

    def estimate_seconds(self, field: NeuralSDF, sample: int = 16) -> float:
        """Seconds a full mesh of ``field`` would take: the pace of meshing ``sample`` of its
        blocks (spread over the map, not cached), times all its blocks."""
        blocks = self.blocks(field)
        if len(blocks) == 0:
            return 0.0
        pick = blocks[np.linspace(0, len(blocks) - 1, min(sample, len(blocks))).astype(np.int64)]
        started = time.perf_counter()
        self.mesh_blocks(field, pick)
        return (time.perf_counter() - started) / len(pick) * len(blocks)

    # ------------------------------------------------------------------ assembly
    def assemble(self, keys=None) -> tuple[trimesh.Trimesh, np.ndarray]:
        """The cached meshes of the blocks ``keys`` (every cached block when None) as one welded
        mesh, small components dropped; and (F,) int per face, the position in ``keys`` (or in
        the cache's order) of the block it came from."""
        keys = list(self.cache) if keys is None else [k for k in keys if k in self.cache]
        parts = [self.cache[k] for k in keys]
        if not parts:
            return trimesh.Trimesh(*_empty(), process=False), np.zeros(0, dtype=np.int64)
        offsets = np.cumsum([0] + [p[0].shape[0] for p in parts[:-1]])
        verts = np.concatenate([p[0] for p in parts])
        faces = np.concatenate([p[1] + o for p, o in zip(parts, offsets)])
        owner = np.repeat(np.arange(len(parts)), [len(p[1]) for p in parts])
        # Vertices on shared block faces come from the same grid samples: weld them in grid units.
        key = np.round(verts / self.res * 1024.0).astype(np.int64)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        verts, faces = verts[first], inverse.reshape(-1)[faces]
        keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
        faces, owner = faces[keep], owner[keep]
        mesh = trimesh.Trimesh(verts, faces, process=False)
        if self.cfg.min_component_faces > 0 and len(faces):
            labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(faces))
            big = np.bincount(labels)[labels] >= self.cfg.min_component_faces
            mesh.update_faces(big)
            mesh.remove_unreferenced_vertices()
            owner = owner[big]
        return mesh, owner

    def full_mesh(self, field: NeuralSDF, progress=None) -> trimesh.Trimesh:
        """Re-mesh every allocated block (refreshes the cache) and return the whole map's mesh
        (``progress`` as for ``mesh_blocks``)."""
        self.cache = {}  # not two whole caches at once
        blocks = self.blocks(field)
        # in Morton order, so that consecutive groups lie close (a field of swapped regions loads
        # each a few times, not once per group)
        order = np.argsort(morton.encode_array(blocks), kind="stable")
        self.cache = self.mesh_blocks(field, blocks[order], progress)
        return self.assemble()[0]

    def update(self, field: NeuralSDF, center) -> tuple[dict, set]:
        """Re-mesh the blocks within ``local_radius`` of ``center`` (3,) m, keep the rest cached.
        Returns (the box's block meshes, as ``mesh_blocks``; the keys of the box's blocks that
        held a mesh and hold none now). ``field`` need only hold the leaves within
        ``local_radius`` plus a block of ``center``."""
        r = self.cfg.local_radius
        center = np.asarray(center, dtype=float)
        blocks = self.blocks(field, center - r, center + r)
        before = {k for k in self.cache if self._in_box(k, center - r, center + r)}
        for key in before:
            del self.cache[key]
        meshed = self.mesh_blocks(field, blocks)
        self.cache.update(meshed)
        return meshed, before - set(meshed)

    def neighbours(self, keys) -> list[tuple[int, int, int]]:
        """The cached blocks next to (26-neighbourhood) the blocks ``keys``, not among them."""
        inside = set(keys)
        ring = {(i + di, j + dj, k + dk) for i, j, k in inside
                for di in (-1, 0, 1) for dj in (-1, 0, 1) for dk in (-1, 0, 1)}
        return sorted(key for key in ring - inside if key in self.cache)

    def _in_box(self, key, lo, hi) -> bool:
        b_lo = np.asarray(key) * self.block_size
        return bool(np.all((b_lo + self.block_size >= lo) & (b_lo <= hi)))

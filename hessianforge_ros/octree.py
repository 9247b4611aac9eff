"""Sparse multi-level feature octree: Morton-keyed hash tables of learnable corner features.

Level ``n`` (0 = finest) is an axis-aligned grid of nodes of edge ``W * 2**n`` metres, all grids
anchored at the world origin, so a level-n node contains exactly 8 level-(n-1) children. Only nodes
that observed surface samples fall in are allocated. Each allocated node's 8 corners own a feature
vector of size H; corners are shared by neighbouring nodes of the same level. With B-spline
interpolation (``octree.interpolation``) a node draws on a wider lattice of its level: the 27
node centres around it (quadratic, C1) or the 64 corners of the 3 x 3 x 3 nodes around it (cubic,
C2); "corners" below means those lattice points.

Per level, the hash table is a sorted tensor of corner Morton codes with the row of each corner in a
growing feature matrix; a lookup is one vectorised ``searchsorted``. The finest level also keeps the
sorted codes of its allocated nodes (leaves): a query point is *inside* the map when its leaf is
allocated (then its enclosing coarser nodes are too, and all their corners exist). Every leaf has
an id (allocation order) and, under that id, the feature rows of its nodes' corners at every level,
so that a query is one ``searchsorted`` over the leaves and one gather. Each leaf also counts the
training samples that fell in it (its *support*): leaves are allocated wherever a scan measured
surface, but the field is only fitted where samples were drawn, and the mesher uses the count to
keep surface where there was data. Each leaf also marks which of its 4 x 4 x 4 quarter-leaf cells
held a hit (*hit cells*, one 64-bit word per leaf): the mesher keeps surface only near measured
points. A second set of leaf codes, not tied to allocation, holds every
leaf that the last stretch of some ray crossed before its hit (*seen free*): the mesher keeps a zero
crossing only where its free side was seen.

Tables grow by merging sorted runs (linear in the table size) and arrays by doubling, so adding a
scan costs time in proportion to what it adds and to one pass over the tables, never a re-sort.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from . import morton
from .sorted_keys import SortedKeys, grow
from .config import OctreeConfig
from .hit_cells import cell_centres, hit_bits
from .interpolation import corner_weights, lattice_offsets
from .jets import Jet


@dataclass
class Lookup:
    """Where query points (N,3) fall: ``rows`` (N,L,K) feature rows of their nodes' corners at
    each level, ``frac`` (N,L,3) their position inside those nodes in [0,1), ``inside`` (N,) bool.
    Rows of points outside the map are 0 (any row): callers must use ``inside``."""
    rows: torch.Tensor
    frac: torch.Tensor
    inside: torch.Tensor


class FeatureOctree(nn.Module):
    """Learnable corner features on the L finest levels of a sparse octree.

    Shapes: N query points; L levels; K corners a node (8, or 27 / 64 for B-splines); H feature
    size. Coordinates in metres, world frame.
    """

    def __init__(self, cfg: OctreeConfig, device: torch.device | str = "cpu"):
        super().__init__()
        self.cfg = cfg
        self.device_ = torch.device(device)
        self.leaf_size = float(cfg.leaf_size)
        self.levels = int(cfg.levels)
        self.dim = int(cfg.feature_dim)
        self.offsets = lattice_offsets(cfg.interpolation).to(self.device_)  # (K,3)
        self.stencil_size = int(self.offsets.shape[0])  # K
        self.corners = [SortedKeys(self.device_) for _ in range(self.levels)]
        self.leaves = SortedKeys(self.device_)  # values: leaf ids
        self.seen = SortedKeys(self.device_)  # leaves seen free, allocated or not (values unused)
        # per leaf id, doubling capacity: training samples counted, corner rows (L,K) at each level
        self._support = torch.zeros(0, dtype=torch.int64, device=self.device_)
        self._hits = torch.zeros(0, dtype=torch.int64, device=self.device_)  # bit 16x+4y+z: cell (x,y,z) hit
        self._leaf_rows = torch.zeros(0, self.levels, self.stencil_size, dtype=torch.int32, device=self.device_)
        self.counts = [0] * self.levels
        # Feature rows grow by doubling; rows at and beyond counts[n] are unused and never get gradients.
        self.features = nn.ParameterList(
            [nn.Parameter(torch.zeros(0, self.dim, device=self.device_)) for _ in range(self.levels)])

    # ------------------------------------------------------------------ geometry
    @property
    def ray_step(self) -> float:
        """Largest gap (m) between the points that allocate or mark leaves along a ray: a quarter
        leaf, so a ray misses only the leaves it clips at a corner (under 0.5 % of those it crosses)."""
        return 0.25 * self.leaf_size

    def node_size(self, level: int) -> float:
        """Edge of a level-``level`` node (m)."""
        return self.leaf_size * (1 << level)

    def _cell(self, points: torch.Tensor, level: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(N,3) metres -> integer node coordinates (N,3) int64 and position inside it (N,3) in [0,1)."""
        g = points / self.node_size(level)
        base = torch.floor(g)
        return base.to(torch.int64), g - base

    def leaf_codes(self, points: torch.Tensor) -> torch.Tensor:
        """(N,3) metres -> (N,) Morton codes of the leaves holding them (float32, as allocated)."""
        leaf_ijk, _ = self._cell(points.detach().to(self.device_, torch.float32), 0)
        return morton.encode(leaf_ijk)

    def _lattice_codes(self, leaf_ijk: torch.Tensor, level: int) -> torch.Tensor:
        """(M*K,) Morton codes of the level-``level`` lattice points that leaves ``leaf_ijk`` (M,3)
        draw on, K per leaf in ``lattice_offsets`` order."""
        return morton.encode(((leaf_ijk >> level)[:, None, :] + self.offsets).reshape(-1, 3))

    # ------------------------------------------------------------------ allocation
    def allocate(self, points: torch.Tensor) -> None:
        """Allocate every node (at every level) containing one of ``points`` (N,3)."""
        self.allocate_leaves(self.leaf_codes(points))

    def allocate_leaves(self, codes: torch.Tensor, unique: bool = False) -> None:
        """Allocate the leaves of Morton ``codes`` (M,) and their nodes at every level (``unique``:
        the codes are sorted and distinct already). A feature matrix that runs out of rows is
        replaced by one of twice the capacity (optimisers follow: ``row_adam``)."""
        new_leaves = self.leaves.missing(codes.to(self.device_), unique)
        m = int(new_leaves.numel())
        if m == 0:
            return
        first_id = len(self.leaves)
        self.leaves.insert(new_leaves, torch.arange(first_id, first_id + m, device=self.device_))
        self._support = grow(self._support, first_id + m)
        self._hits = grow(self._hits, first_id + m)
        self._leaf_rows = grow(self._leaf_rows, first_id + m)
        # an allocated leaf has its nodes and their corners at every level: only new leaves add any
        leaf_ijk = morton.decode(new_leaves)
        for level in range(self.levels):
            corner_codes = self._lattice_codes(leaf_ijk, level)
            table = self.corners[level]
            rows, found = table.find(corner_codes)
            new = morton.unique(corner_codes[~found])
            if new.numel():
                start = self.counts[level]
                table.insert(new, torch.arange(start, start + new.numel(), device=self.device_))
                # the rows of the corners just made: their places among the new codes
                rows[~found] = start + torch.searchsorted(new, corner_codes[~found])
                self.counts[level] += new.numel()
                old = self.features[level]
                if self.counts[level] > old.shape[0]:
                    self.features[level] = nn.Parameter(grow(old.detach(), self.counts[level]))
                with torch.no_grad():
                    self.features[level][start:self.counts[level]] = torch.randn(
                        new.numel(), self.dim, device=self.device_).to(old.dtype) * self.cfg.feature_init_std
            self._leaf_rows[first_id:first_id + m, level] = rows.view(m, self.stencil_size).to(torch.int32)

    def add_support(self, points: torch.Tensor, counted: torch.Tensor | None = None) -> torch.Tensor:
        """Count each of ``points`` (N,3) (or those where ``counted`` (N,) bool) in the support of
        its leaf; points outside the map are ignored. Returns (N,) bool: the point is inside."""
        ids, found = self.leaves.find(self.leaf_codes(points))
        take = found if counted is None else found & counted
        self._support.index_add_(0, ids[take], torch.ones_like(ids[take]))
        return found

    def add_hits(self, codes: torch.Tensor, bits: torch.Tensor) -> None:
        """Mark hit cells: leaves of distinct Morton ``codes`` (M,) OR their words with ``bits``
        (M,) int64 (``hit_bits``); leaves not allocated are ignored."""
        ids, found = self.leaves.find(codes.to(self.device_))
        self._hits[ids[found]] |= bits.to(self.device_)[found]

    def mark_hits(self, points: torch.Tensor) -> None:
        """Mark the hit cells of ``points`` (N,3) m (see ``hit_cells.hit_bits``)."""
        self.add_hits(*hit_bits(points.detach().cpu().numpy(), self.leaf_size))

    def hit_cells_at(self, codes: torch.Tensor) -> torch.Tensor:
        """(P,3) float64 centres (m) of the hit cells of those of the leaves of Morton ``codes``
        (K,) that are allocated."""
        ids, found = self.leaves.find(codes.to(self.device_))
        return cell_centres(codes.cpu()[found.cpu()], self._hits[ids[found]], self.leaf_size)

    def add_seen(self, points: torch.Tensor) -> None:
        """Mark the leaves holding ``points`` (N,3), free space a ray crossed, as seen free."""
        self.add_seen_leaves(self.leaf_codes(points))

    def add_seen_leaves(self, codes: torch.Tensor, unique: bool = False) -> None:
        """Mark the leaves of Morton ``codes`` (M,) seen free (``unique``: sorted and distinct)."""
        new = self.seen.missing(codes.to(self.device_), unique)
        if new.numel():
            self.seen.insert(new, torch.zeros_like(new))

    # ------------------------------------------------------------------ queries
    def seen_free(self, points: torch.Tensor) -> torch.Tensor:
        """(N,3) -> (N,) bool: the point's leaf was seen free (see ``add_seen``)."""
        return self.seen.find(self.leaf_codes(points))[1]

    def support(self, points: torch.Tensor) -> torch.Tensor:
        """(N,3) -> (N,) int64: training samples counted in the point's leaf (0 outside the map)."""
        ids, found = self.leaves.find(self.leaf_codes(points))
        return torch.where(found, self._support[ids], torch.zeros_like(ids))

    def leaf_state(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N,3) -> what the mesher asks of each point's leaf, in one lookup: allocated (N,) bool,
        training samples counted (N,) int64 (0 outside the map)."""
        ids, inside = self.leaves.find(self.leaf_codes(points))
        support = torch.where(inside, self._support[ids], torch.zeros_like(ids)) if len(self.leaves) else ids
        return inside, support

    def inside(self, points: torch.Tensor) -> torch.Tensor:
        """(N,3) -> (N,) bool: the point's leaf node is allocated."""
        return self.leaves.find(self.leaf_codes(points))[1]

    def locate(self, points: torch.Tensor) -> Lookup:
        """The corner rows and in-node positions of ``points`` (N,3) at every level (no gradient)."""
        x = points.detach().to(self.device_)
        ids, inside = self.leaves.find(self.leaf_codes(x))
        rows = self._leaf_rows[ids].long() if len(self.leaves) else torch.zeros(
            x.shape[0], self.levels, self.stencil_size, dtype=torch.int64, device=self.device_)
        frac = torch.stack([self._cell(x, level)[1] for level in range(self.levels)], dim=1)
        return Lookup(rows, frac, inside)

    def corner_features(self, lookup: Lookup) -> list[torch.Tensor]:
        """Per level, the features (N,K,H) of the looked-up corners (differentiable in them)."""
        n = lookup.rows.shape[0]
        return [self.features[level][lookup.rows[:, level].reshape(-1)].view(n, self.stencil_size, self.dim)
                for level in range(self.levels)]

    def weights(self, frac: torch.Tensor, level: int, order: int = 0):
        """Corner weights (N,K) of positions ``frac`` (N,3) in level-``level`` nodes and, up to
        ``order``, their derivatives in metres (``interpolation.corner_weights``)."""
        return corner_weights(self.cfg.interpolation, frac, self.node_size(level), order)

    def interpolate_jets(self, lookup: Lookup, corner_features: list[torch.Tensor], order: int,
                         rows: int | None = None) -> list[Jet]:
        """Per level, the interpolated features as a :class:`Jet` (values (N,H); derivatives along
        x, y, z up to ``order`` for the first ``rows`` points, default all)."""
        n = lookup.rows.shape[0]
        m = n if rows is None else rows
        jets = []
        for level, feats in enumerate(corner_features):
            w, dw, d2w = self.weights(lookup.frac[:, level], level, order)
            value = torch.bmm(w[:, None, :], feats)[:, 0]
            fm = feats[:m]
            d1 = (torch.bmm(dw[:, :m].permute(1, 0, 2), fm).permute(1, 0, 2) if order >= 1 else None)
            d2 = (torch.bmm(d2w[:, :m].permute(1, 0, 2), fm).permute(1, 0, 2)
                  if order >= 2 and d2w is not None else None)
            jets.append(Jet(value, d1, d2, order))
        return jets

    def query(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Corner features and interpolation weights of each point at each level.

        Args: points (N,3) metres (may require grad: the weights are differentiable in it).
        Returns: features (N,L,K,H), weights (N,L,K), inside (N,) bool. Points outside allocated
        leaves get zero features; callers must use ``inside`` rather than trust those values.
        """
        lookup = self.locate(points)
        mask = lookup.inside[:, None, None].to(points.dtype)
        feats = [f * mask for f in self.corner_features(lookup)]
        weights = []
        for level in range(self.levels):
            _, frac = self._cell(points, level)  # differentiable in points
            weights.append(self.weights(frac, level)[0])
        return torch.stack(feats, dim=1), torch.stack(weights, dim=1), lookup.inside

    def interpolate(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N,3) -> per-level interpolated features (N,L,H) and inside mask (N,)."""
        feats, weights, inside = self.query(points)
        return (feats * weights[..., None]).sum(dim=2), inside

    # ------------------------------------------------------------------ bookkeeping
    def leaf_coords(self) -> torch.Tensor:
        """(M,3) int64 integer coordinates of the allocated leaf nodes (node i spans [i, i+1) * W)."""
        return morton.decode(self.leaves.keys)

    def leaf_coord_parts(self, size: int = 1 << 20):
        """``leaf_coords`` in parts of at most ``size`` leaves (what a large map's whole mesh
        walks without an (M,3) array and its copies)."""
        keys = self.leaves.keys
        for start in range(0, keys.numel(), size):
            yield morton.decode(keys[start:start + size])

    def num_leaves(self) -> int:
        return len(self.leaves)

    def memory_bytes(self) -> int:
        """Bytes held: feature matrices (with their spare capacity), hash tables and per-leaf arrays."""
        total = self.leaves.nbytes() + self.seen.nbytes() + sum(t.nbytes() for t in self.corners)
        total += (self._support.numel() + self._hits.numel()) * 8 + self._leaf_rows.numel() * 4
        return total + sum(p.numel() * p.element_size() for p in self.features)

    def state(self) -> dict:
        """Plain tensors describing the octree (for checkpoints), leaves in code order."""
        ids = self.leaves.values
        return {
            "cfg": self.cfg.__dict__.copy(),
            "leaves": self.leaves.keys.clone(),
            "leaf_support": self._support[ids].clone(),
            "leaf_hits": self._hits[ids].clone(),
            "seen_leaves": self.seen.keys.clone(),
            "corner_keys": [t.keys.clone() for t in self.corners],
            "corner_rows": [t.values.clone() for t in self.corners],
            "features": [p.detach()[: n].clone() for p, n in zip(self.features, self.counts)],
        }

    @classmethod
    def from_state(cls, state: dict, device: torch.device | str = "cpu") -> "FeatureOctree":
        tree = cls(OctreeConfig(**state["cfg"]), device)
        keys = state["leaves"].to(tree.device_)
        m = int(keys.numel())
        tree.leaves.replace(keys, torch.arange(m, device=tree.device_))  # ids in code order
        # maps saved before leaves counted their samples were allocated from samples only
        support = state.get("leaf_support")
        tree._support = support.to(tree.device_).clone() if support is not None else torch.ones_like(keys)
        # maps saved before leaves marked their hit cells: every cell counts as hit (mesh as before)
        hits = state.get("leaf_hits")
        tree._hits = hits.to(tree.device_).clone() if hits is not None else torch.full_like(keys, -1)
        # in maps saved before leaves were marked seen free, every allocated leaf counts as seen:
        # the mesher's free-side rule then keeps the surface it kept before
        seen = state.get("seen_leaves", state["leaves"])
        seen = seen.to(tree.device_)
        tree.seen.replace(seen, torch.zeros_like(seen))
        leaf_ijk = morton.decode(keys)
        tree._leaf_rows = torch.zeros(m, tree.levels, tree.stencil_size, dtype=torch.int32, device=tree.device_)
        for level in range(tree.levels):
            tree.corners[level].replace(state["corner_keys"][level].to(tree.device_),
                                        state["corner_rows"][level].to(tree.device_))
            feats = state["features"][level].to(tree.device_)
            tree.features[level] = nn.Parameter(feats.clone())
            tree.counts[level] = feats.shape[0]
            rows = tree.corners[level].find(tree._lattice_codes(leaf_ijk, level))[0]
            tree._leaf_rows[:, level] = rows.view(m, tree.stencil_size).to(torch.int32)
        return tree

    # ------------------------------------------------------------------ parts of the map
    def part_state(self, ids: torch.Tensor, seen: torch.Tensor) -> tuple[dict, list[torch.Tensor]]:
        """The leaves ``ids`` (K,) as an octree of their own (a ``state``: their corners' features
        copied, shared corners included) with the seen-free codes ``seen`` (S,); and per level
        the rows (C_n,) of this octree that its corner rows came from."""
        codes, order = torch.sort(self.leaves.keys[self._id_positions(ids)])
        ids = ids[order] if ids.numel() else ids
        out = {"cfg": self.cfg.__dict__.copy(), "leaves": codes, "leaf_support": self._support[ids].clone(),
               "leaf_hits": self._hits[ids].clone(), "seen_leaves": seen.clone(),
               "corner_keys": [], "corner_rows": [], "features": []}
        sources = []
        for level, table in enumerate(self.corners):
            rows = morton.unique(self._leaf_rows[ids, level].reshape(-1).long())
            keys = table.keys[self._row_positions(level, rows)]
            by_key = torch.argsort(keys)
            out["corner_keys"].append(keys[by_key])
            out["corner_rows"].append(by_key)  # the part's row j holds this octree's rows[j]
            out["features"].append(self.features[level].detach()[rows].clone())
            sources.append(rows)
        return out, sources

    def part(self, lo, hi) -> "FeatureOctree":
        """An independent octree (features without gradients) of the leaves overlapping the box
        [lo, hi] (3,) m and the seen-free marks there: inside those leaves it answers as this one
        does, for a fraction of a copy of the map (meshing a box around the sensor)."""
        w = self.leaf_size
        lo = torch.as_tensor(lo, dtype=torch.float64, device=self.device_)
        hi = torch.as_tensor(hi, dtype=torch.float64, device=self.device_)

        def near(codes: torch.Tensor) -> torch.Tensor:
            ijk = morton.decode(codes).double()
            return (((ijk + 1) * w >= lo) & (ijk * w <= hi)).all(dim=1)
        ids = self.leaves.values[near(self.leaves.keys)]
        state, _ = self.part_state(ids, self.seen.keys[near(self.seen.keys)])
        twin = FeatureOctree.from_state(state, self.device_)
        for p in twin.features:
            p.requires_grad_(False)
        return twin

    def drop(self, ids: torch.Tensor, seen: torch.Tensor) -> list[torch.Tensor]:
        """Free the leaves ``ids`` (K,), the corners no other leaf uses and the seen-free codes
        ``seen`` (S,). Leaf ids and feature rows are renumbered in their order; returns per level
        the old rows (ascending) kept, row i of the new matrix being old row ``kept[i]``."""
        n = len(self.leaves)
        gone = torch.zeros(n, dtype=torch.bool, device=self.device_)
        gone[ids] = True
        keys, values = self.leaves.keys, self.leaves.values
        new_id = torch.cumsum(~gone, 0) - 1
        stays = ~gone[values]
        self.leaves.replace(keys[stays], new_id[values[stays]])
        kept_ids = torch.nonzero(~gone).squeeze(1)
        self._support = self._support[kept_ids].clone()
        self._hits = self._hits[kept_ids].clone()
        leaf_rows = self._leaf_rows[kept_ids].long()
        kept_rows = []
        for level, table in enumerate(self.corners):
            used = torch.zeros(self.counts[level], dtype=torch.bool, device=self.device_)
            used[leaf_rows[:, level].reshape(-1)] = True
            new_row = torch.cumsum(used, 0) - 1
            t_keys, t_rows = table.keys, table.values
            live = used[t_rows]
            table.replace(t_keys[live], new_row[t_rows[live]])
            leaf_rows[:, level] = new_row[leaf_rows[:, level]]
            rows = torch.nonzero(used).squeeze(1)
            self.features[level] = nn.Parameter(self.features[level].detach()[rows].clone())
            self.counts[level] = int(rows.numel())
            kept_rows.append(rows)
        self._leaf_rows = leaf_rows.to(torch.int32)
        if seen.numel():
            s_keys = self.seen.keys
            stay = ~torch.isin(s_keys, seen.to(self.device_))
            self.seen.replace(s_keys[stay], torch.zeros_like(s_keys[stay]))
        return kept_rows

    def merge(self, part: dict) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Take back a part (``part_state``): its leaves allocated, their support added, its
        seen-free codes marked; corners this octree lacked get the part's features, those it
        has keep theirs (hit cells are joined). Returns per level (rows here, rows of the part) of the corners set."""
        keys = part["leaves"].to(self.device_)
        lacked = [~table.find(k.to(self.device_))[1] for table, k in zip(self.corners, part["corner_keys"])]
        self.allocate_leaves(keys, unique=True)
        ids = self.leaves.find(keys)[0]
        self._support.index_add_(0, ids, part["leaf_support"].to(self.device_))
        if "leaf_hits" in part:
            self._hits[ids] |= part["leaf_hits"].to(self.device_)
        else:  # a part saved before leaves marked their hit cells
            self._hits[ids] = -1
        self.add_seen_leaves(part["seen_leaves"].to(self.device_), unique=True)
        out = []
        with torch.no_grad():
            for level, (table, missing) in enumerate(zip(self.corners, lacked)):
                src = part["corner_rows"][level].to(self.device_)[missing]
                rows = table.find(part["corner_keys"][level].to(self.device_)[missing])[0]
                self.features[level][rows] = part["features"][level].to(self.device_)[src].to(
                    self.features[level].dtype)
                out.append((rows, src))
        return out

    def _id_positions(self, ids: torch.Tensor) -> torch.Tensor:
        """Positions in ``leaves.keys`` of the leaves ``ids``."""
        where = torch.empty(len(self.leaves), dtype=torch.int64, device=self.device_)
        where[self.leaves.values] = torch.arange(len(self.leaves), device=self.device_)
        return where[ids]

    def _row_positions(self, level: int, rows: torch.Tensor) -> torch.Tensor:
        """Positions in ``corners[level].keys`` of the corners of feature ``rows``."""
        table = self.corners[level]
        where = torch.empty(self.counts[level], dtype=torch.int64, device=self.device_)
        where[table.values] = torch.arange(len(table), device=self.device_)
        return where[rows]

    def copy(self) -> "FeatureOctree":
        """An independent copy (features without gradients), cheaper than a state round trip."""
        twin = FeatureOctree(self.cfg, self.device_)
        for name in ("leaves", "seen"):
            src, dst = getattr(self, name), getattr(twin, name)
            dst.replace(src.keys.clone(), src.values.clone())
        for src, dst in zip(self.corners, twin.corners):
            dst.replace(src.keys.clone(), src.values.clone())
        n = len(self.leaves)
        twin._support = self._support[:n].clone()
        twin._hits = self._hits[:n].clone()
        twin._leaf_rows = self._leaf_rows[:n].clone()
        twin.counts = list(self.counts)
        for level, (p, count) in enumerate(zip(self.features, self.counts)):
            twin.features[level] = nn.Parameter(p.detach()[:count].clone(), requires_grad=False)
        return twin

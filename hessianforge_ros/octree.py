"""Sparse multi-level feature octree: Morton-keyed hash tables of learnable corner features.

Level ``n`` (0 = finest) is an axis-aligned grid of nodes of edge ``W * 2**n`` metres, all grids
anchored at the world origin, so a level-n node contains exactly 8 level-(n-1) children. Only nodes
that observed surface samples fall in are allocated. Each allocated node's 8 corners own a feature
vector of size H; corners are shared by neighbouring nodes of the same level.

Per level, the hash table is a sorted tensor of corner Morton codes with the row of each corner in a
growing feature matrix; a lookup is one vectorised ``searchsorted``. The finest level also keeps the
sorted codes of its allocated nodes: a query point is *inside* the map when its leaf node is allocated
(then its enclosing coarser nodes are too, and all their corners exist). Each leaf also counts the
training samples that fell in it (its *support*): leaves are allocated wherever a scan measured
surface, but the field is only fitted where samples were drawn, and the mesher uses the count to
keep surface where there was data. A second set of leaf codes, not tied to allocation, holds every
leaf that the last stretch of some ray crossed before its hit (*seen free*): the mesher keeps a zero
crossing only where its free side was seen.
"""
from __future__ import annotations

import torch
from torch import nn

from . import morton
from .config import OctreeConfig

# The 8 corner offsets of a node, in (x, y, z) bit order: corner c has offset ((c>>0)&1, (c>>1)&1, (c>>2)&1).
CORNERS = torch.tensor([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=torch.int64)


class SortedKeys:
    """A set of int64 keys kept sorted, with one int64 value per key (a tiny vectorised hash map)."""

    def __init__(self, device: torch.device):
        self.keys = torch.empty(0, dtype=torch.int64, device=device)
        self.values = torch.empty(0, dtype=torch.int64, device=device)

    def __len__(self) -> int:
        return int(self.keys.numel())

    def locate(self, query: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(M,) keys -> (positions (M,) in ``keys``, meaningful where found, found (M,) bool)."""
        if len(self) == 0:
            zeros = torch.zeros_like(query)
            return zeros, torch.zeros(query.shape, dtype=torch.bool, device=query.device)
        pos = torch.searchsorted(self.keys, query).clamp_(max=len(self) - 1)
        return pos, self.keys[pos] == query

    def find(self, query: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(M,) keys -> (values (M,) with 0 where absent, found (M,) bool)."""
        pos, found = self.locate(query)
        if len(self) == 0:
            return pos, found
        return torch.where(found, self.values[pos], torch.zeros_like(query)), found

    def add(self, query: torch.Tensor) -> None:
        """Add 1 to the value of each present key of ``query`` (M,), once per occurrence."""
        pos, found = self.locate(query)
        self.values.index_add_(0, pos[found], torch.ones_like(pos[found]))

    def missing(self, candidates: torch.Tensor) -> torch.Tensor:
        """Unique candidates not yet in the set, sorted."""
        candidates = torch.unique(candidates)
        return candidates[~self.find(candidates)[1]]

    def insert(self, new_keys: torch.Tensor, new_values: torch.Tensor) -> None:
        """Add keys known to be absent (see ``missing``)."""
        keys = torch.cat([self.keys, new_keys])
        order = torch.argsort(keys)
        self.keys = keys[order]
        self.values = torch.cat([self.values, new_values])[order]

    def nbytes(self) -> int:
        return self.keys.numel() * 8 + self.values.numel() * 8


class FeatureOctree(nn.Module):
    """Learnable corner features on the L finest levels of a sparse octree.

    Shapes: N query points; L levels; H feature size. Coordinates in metres, world frame.
    """

    def __init__(self, cfg: OctreeConfig, device: torch.device | str = "cpu"):
        super().__init__()
        self.cfg = cfg
        self.device_ = torch.device(device)
        self.leaf_size = float(cfg.leaf_size)
        self.levels = int(cfg.levels)
        self.dim = int(cfg.feature_dim)
        self.corners = [SortedKeys(self.device_) for _ in range(self.levels)]
        self.leaves = SortedKeys(self.device_)
        self.seen = SortedKeys(self.device_)  # leaves seen free, allocated or not (values unused)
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

    def _distinct_leaves(self, points: torch.Tensor) -> torch.Tensor:
        """(N,3) metres -> (M,3) int64 leaf coordinates of the points, a point in the same leaf as
        the one before it skipped: points in a row along a ray mostly share a leaf, and the Morton
        encoding that follows is the costly part."""
        ijk, _ = self._cell(points.detach().to(self.device_, torch.float32), 0)
        step = torch.ones(ijk.shape[0], dtype=torch.bool, device=ijk.device)
        step[1:] = (ijk[1:] != ijk[:-1]).any(dim=1)
        return ijk[step]

    def _leaf_codes(self, points: torch.Tensor) -> torch.Tensor:
        """(N,3) metres -> (N,) Morton codes of the leaves holding them (float32, as allocated)."""
        leaf_ijk, _ = self._cell(points.detach().to(self.device_, torch.float32), 0)
        return morton.encode(leaf_ijk)

    # ------------------------------------------------------------------ allocation
    def allocate(self, points: torch.Tensor) -> dict[int, tuple[torch.Parameter, torch.Parameter]]:
        """Allocate every node (at every level) containing one of ``points`` (N,3).

        Returns ``{level: (old_parameter, new_parameter)}`` for the levels whose feature matrix was
        replaced by a larger one, so an optimiser can carry its state over (see ``trainer``).
        """
        replaced = {}
        new_leaves = self.leaves.missing(morton.encode(self._distinct_leaves(points)))
        if new_leaves.numel() == 0:
            return replaced
        self.leaves.insert(new_leaves, torch.zeros_like(new_leaves))
        # an allocated leaf has its nodes and their corners at every level: only new leaves add any
        leaf_ijk = morton.decode(new_leaves)
        for level in range(self.levels):
            ijk = leaf_ijk >> level  # floor division by 2**level, also for negative coordinates
            nodes = morton.decode(torch.unique(morton.encode(ijk)))
            corner_codes = morton.encode((nodes[:, None, :] + CORNERS.to(self.device_)).reshape(-1, 3))
            new = self.corners[level].missing(corner_codes)
            if new.numel() == 0:
                continue
            start = self.counts[level]
            rows = torch.arange(start, start + new.numel(), device=self.device_)
            self.corners[level].insert(new, rows)
            self.counts[level] += new.numel()
            old = self.features[level]
            if self.counts[level] > old.shape[0]:
                capacity = max(2 * old.shape[0], self.counts[level], 1024)
                grown = torch.zeros(capacity, self.dim, device=self.device_)
                grown[: old.shape[0]] = old.detach()
                fresh = nn.Parameter(grown)
                self.features[level] = fresh
                replaced[level] = (old, fresh)
            with torch.no_grad():
                self.features[level][rows] = torch.randn(
                    new.numel(), self.dim, device=self.device_) * self.cfg.feature_init_std
        return replaced

    def add_support(self, points: torch.Tensor) -> None:
        """Count each of ``points`` (N,3) in the support of its leaf (points outside are ignored)."""
        self.leaves.add(self._leaf_codes(points))

    def add_seen(self, points: torch.Tensor) -> None:
        """Mark the leaves holding ``points`` (N,3), free space a ray crossed, as seen free."""
        new = self.seen.missing(morton.encode(self._distinct_leaves(points)))
        if new.numel():
            self.seen.insert(new, torch.zeros_like(new))

    # ------------------------------------------------------------------ queries
    def seen_free(self, points: torch.Tensor) -> torch.Tensor:
        """(N,3) -> (N,) bool: the point's leaf was seen free (see ``add_seen``)."""
        return self.seen.find(self._leaf_codes(points))[1]

    def support(self, points: torch.Tensor) -> torch.Tensor:
        """(N,3) -> (N,) int64: training samples counted in the point's leaf (0 outside the map)."""
        return self.leaves.find(self._leaf_codes(points))[0]

    def inside(self, points: torch.Tensor) -> torch.Tensor:
        """(N,3) -> (N,) bool: the point's leaf node is allocated."""
        return self.leaves.find(self._leaf_codes(points))[1]

    def _weights(self, frac: torch.Tensor) -> torch.Tensor:
        """(N,3) position in the node -> (N,8) corner weights (trilinear, or smoothstep-eased)."""
        if self.cfg.interpolation == "smoothstep":
            frac = frac * frac * (3.0 - 2.0 * frac)
        c = CORNERS.to(frac.device, frac.dtype)  # (8,3)
        per_axis = torch.where(c.bool(), frac[:, None, :], 1.0 - frac[:, None, :])  # (N,8,3)
        return per_axis.prod(dim=-1)

    def query(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Corner features and interpolation weights of each point at each level.

        Args: points (N,3) metres (may require grad: the weights are differentiable in it).
        Returns: features (N,L,8,H), weights (N,L,8), inside (N,) bool. Points outside allocated
        leaves get zero features; callers must use ``inside`` rather than trust those values.
        """
        feats, weights = [], []
        inside = self.inside(points)
        for level in range(self.levels):
            ijk, frac = self._cell(points, level)
            codes = morton.encode((ijk[:, None, :] + CORNERS.to(ijk.device)).reshape(-1, 3))
            rows, found = self.corners[level].find(codes)
            f = self.features[level][rows] * found[:, None].to(points.dtype)
            feats.append(f.reshape(-1, 8, self.dim))
            weights.append(self._weights(frac))
        return torch.stack(feats, dim=1), torch.stack(weights, dim=1), inside

    def interpolate(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N,3) -> per-level interpolated features (N,L,H) and inside mask (N,)."""
        feats, weights, inside = self.query(points)
        return (feats * weights[..., None]).sum(dim=2), inside

    # ------------------------------------------------------------------ bookkeeping
    def leaf_coords(self) -> torch.Tensor:
        """(M,3) int64 integer coordinates of the allocated leaf nodes (node i spans [i, i+1) * W)."""
        return morton.decode(self.leaves.keys)

    def num_leaves(self) -> int:
        return len(self.leaves)

    def memory_bytes(self) -> int:
        """Bytes held: feature matrices (with their spare capacity) and all hash tables."""
        total = self.leaves.nbytes() + self.seen.nbytes() + sum(t.nbytes() for t in self.corners)
        return total + sum(p.numel() * p.element_size() for p in self.features)

    def state(self) -> dict:
        """Plain tensors describing the octree (for checkpoints and snapshots)."""
        return {
            "cfg": self.cfg.__dict__.copy(),
            "leaves": self.leaves.keys.clone(),
            "leaf_support": self.leaves.values.clone(),
            "seen_leaves": self.seen.keys.clone(),
            "corner_keys": [t.keys.clone() for t in self.corners],
            "corner_rows": [t.values.clone() for t in self.corners],
            "features": [p.detach()[: n].clone() for p, n in zip(self.features, self.counts)],
        }

    @classmethod
    def from_state(cls, state: dict, device: torch.device | str = "cpu") -> "FeatureOctree":
        tree = cls(OctreeConfig(**state["cfg"]), device)
        tree.leaves.keys = state["leaves"].to(tree.device_)
        # maps saved before leaves counted their samples were allocated from samples only
        support = state.get("leaf_support")
        tree.leaves.values = (support.to(tree.device_) if support is not None
                              else torch.ones_like(tree.leaves.keys))
        # in maps saved before leaves were marked seen free, every allocated leaf counts as seen:
        # the mesher's free-side rule then keeps the surface it kept before
        seen = state.get("seen_leaves", state["leaves"])
        tree.seen.keys = seen.to(tree.device_)
        tree.seen.values = torch.zeros_like(tree.seen.keys)
        for level in range(tree.levels):
            tree.corners[level].keys = state["corner_keys"][level].to(tree.device_)
            tree.corners[level].values = state["corner_rows"][level].to(tree.device_)
            feats = state["features"][level].to(tree.device_)
            tree.features[level] = nn.Parameter(feats.clone())
            tree.counts[level] = feats.shape[0]
        return tree

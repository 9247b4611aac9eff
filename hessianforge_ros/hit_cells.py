"""Hit cells: the 4 x 4 x 4 quarter-leaf cells of a leaf that held a hit, one 64-bit word per leaf
(bit 16x + 4y + z for cell (x, y, z), each in 0..3). The octree keeps a word per leaf; the mesher
keeps surface only near the centres of the cells set.
"""
from __future__ import annotations

import numpy as np
import torch

from . import morton


def hit_bits(points, leaf: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Hit cells of ``points`` (N,3) m for leaves of edge ``leaf`` m: (sorted distinct leaf Morton
    codes (M,) int64, their words (M,) int64 with the bit of each cell that holds a point)."""
    g = np.asarray(points, dtype=np.float64).reshape(-1, 3) / leaf
    g = g[np.isfinite(g).all(axis=1)]
    ijk = np.floor(g).astype(np.int64)
    sub = np.clip(np.floor((g - ijk) * 4.0).astype(np.int64), 0, 3)
    codes = morton.encode_array(ijk)
    bits = np.left_shift(np.int64(1), sub[:, 0] * 16 + sub[:, 1] * 4 + sub[:, 2])
    order = np.argsort(codes, kind="stable")
    codes, bits = codes[order], bits[order]
    if codes.size == 0:
        return torch.zeros(0, dtype=torch.int64), torch.zeros(0, dtype=torch.int64)
    starts = np.flatnonzero(np.r_[True, codes[1:] != codes[:-1]])
    return torch.from_numpy(codes[starts]), torch.from_numpy(np.bitwise_or.reduceat(bits, starts))


def cell_centres(codes: torch.Tensor, words: torch.Tensor, leaf: float) -> torch.Tensor:
    """(P,3) float64 centres (m) of the cells set in ``words`` (K,) int64 of the leaves of Morton
    ``codes`` (K,), leaves of edge ``leaf`` m."""
    ijk = morton.decode(codes.cpu())
    which, bit = torch.nonzero((words.cpu()[:, None] >> torch.arange(64)) & 1, as_tuple=True)
    sub = torch.stack([bit // 16, (bit // 4) % 4, bit % 4], -1)
    return (ijk[which].double() + (sub.double() + 0.5) / 4.0) * leaf

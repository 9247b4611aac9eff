"""Morton (Z-order) codes of 3-D integer coordinates, vectorised in torch int64.

Each axis gets 21 bits, so a code fits a non-negative int64. Signed coordinates are shifted by
``OFFSET`` = 2^20 first: the representable range is [-2^20, 2^20) per axis, i.e. +-105 km at a
0.1 m leaf size.
"""
from __future__ import annotations

import torch

BITS = 21
OFFSET = 1 << (BITS - 1)
LOW, HIGH = -OFFSET, OFFSET - 1

_SPREAD = (  # (shift, mask) steps that put bit k of a 21-bit integer at bit 3k
    (32, 0x1F00000000FFFF),
    (16, 0x1F0000FF0000FF),
    (8, 0x100F00F00F00F00F),
    (4, 0x10C30C30C30C30C3),
    (2, 0x1249249249249249),
)


def _spread(v: torch.Tensor) -> torch.Tensor:
    v = v & 0x1FFFFF
    for shift, mask in _SPREAD:
        v = (v | (v << shift)) & mask
    return v


def _compact(v: torch.Tensor) -> torch.Tensor:
    """Inverse of ``_spread``: gather bits 0, 3, 6, ... back into a 21-bit integer."""
    masks = [m for _, m in reversed(_SPREAD)] + [0x1FFFFF]
    v = v & masks[0]
    for (shift, _), mask in zip(reversed(_SPREAD), masks[1:]):
        v = (v ^ (v >> shift)) & mask
    return v


def encode(ijk: torch.Tensor) -> torch.Tensor:
    """(..., 3) int64 signed coordinates in [LOW, HIGH] -> (...) int64 Morton codes."""
    if ijk.dtype != torch.int64:
        raise TypeError(f"Morton coordinates must be int64, got {ijk.dtype}")
    if ijk.numel() and (int(ijk.min()) < LOW or int(ijk.max()) > HIGH):
        raise ValueError(f"coordinates outside the Morton range [{LOW}, {HIGH}]: "
                         f"min {int(ijk.min())}, max {int(ijk.max())}")
    u = ijk + OFFSET
    return _spread(u[..., 0]) | (_spread(u[..., 1]) << 1) | (_spread(u[..., 2]) << 2)


def decode(code: torch.Tensor) -> torch.Tensor:
    """(...) int64 Morton codes -> (..., 3) int64 signed coordinates."""
    xyz = torch.stack([_compact(code), _compact(code >> 1), _compact(code >> 2)], dim=-1)
    return xyz - OFFSET

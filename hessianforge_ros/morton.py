"""Morton (Z-order) codes of 3-D integer coordinates, vectorised, and sorted distinct keys.

Each axis gets 21 bits, so a code fits a non-negative int64. Signed coordinates are shifted by
``OFFSET`` = 2^20 first: the representable range is [-2^20, 2^20) per axis, i.e. +-105 km at a
0.1 m leaf size.

Tensors on the CPU are coded through numpy, whose integer shifts and masks ran 4x faster than
torch's on one core (200k codes: 5.7 against 20 ms); other devices use torch.
"""
from __future__ import annotations

import numpy as np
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


def _spread(v):
    v = v & 0x1FFFFF
    for shift, mask in _SPREAD:
        v = (v | (v << shift)) & mask
    return v


def _compact(v):
    """Inverse of ``_spread``: gather bits 0, 3, 6, ... back into a 21-bit integer."""
    masks = [m for _, m in reversed(_SPREAD)] + [0x1FFFFF]
    v = v & masks[0]
    for (shift, _), mask in zip(reversed(_SPREAD), masks[1:]):
        v = (v ^ (v >> shift)) & mask
    return v


def encode_array(ijk: np.ndarray) -> np.ndarray:
    """(..., 3) int64 signed coordinates in [LOW, HIGH] -> (...) int64 Morton codes (numpy)."""
    if ijk.dtype != np.int64:
        raise TypeError(f"Morton coordinates must be int64, got {ijk.dtype}")
    if ijk.size and (int(ijk.min()) < LOW or int(ijk.max()) > HIGH):
        raise ValueError(f"coordinates outside the Morton range [{LOW}, {HIGH}]: "
                         f"min {int(ijk.min())}, max {int(ijk.max())}")
    u = ijk + OFFSET
    return _spread(u[..., 0]) | (_spread(u[..., 1]) << 1) | (_spread(u[..., 2]) << 2)


def decode_array(code: np.ndarray) -> np.ndarray:
    """(...) int64 Morton codes -> (..., 3) int64 signed coordinates (numpy)."""
    return np.stack([_compact(code), _compact(code >> 1), _compact(code >> 2)], axis=-1) - OFFSET


def encode(ijk: torch.Tensor) -> torch.Tensor:
    """(..., 3) int64 signed coordinates in [LOW, HIGH] -> (...) int64 Morton codes."""
    if ijk.dtype != torch.int64:
        raise TypeError(f"Morton coordinates must be int64, got {ijk.dtype}")
    if ijk.device.type == "cpu":
        return torch.from_numpy(encode_array(ijk.numpy()))
    if ijk.numel() and (int(ijk.min()) < LOW or int(ijk.max()) > HIGH):
        raise ValueError(f"coordinates outside the Morton range [{LOW}, {HIGH}]: "
                         f"min {int(ijk.min())}, max {int(ijk.max())}")
    u = ijk + OFFSET
    return _spread(u[..., 0]) | (_spread(u[..., 1]) << 1) | (_spread(u[..., 2]) << 2)


def decode(code: torch.Tensor) -> torch.Tensor:
    """(...) int64 Morton codes -> (..., 3) int64 signed coordinates."""
    if code.device.type == "cpu":
        return torch.from_numpy(decode_array(code.numpy()))
    xyz = torch.stack([_compact(code), _compact(code >> 1), _compact(code >> 2)], dim=-1)
    return xyz - OFFSET


def unique(keys: torch.Tensor) -> torch.Tensor:
    """The distinct values of an int64 tensor, ascending (CPU tensors by :func:`sorted_unique`)."""
    if keys.device.type == "cpu":
        return torch.from_numpy(sorted_unique(keys.numpy()))
    return torch.unique(keys)


def sorted_unique(keys: np.ndarray) -> np.ndarray:
    """The distinct values of int64 ``keys`` (K,), ascending (numpy's sort: 700k keys in 5 ms
    on one core, where ``torch.unique`` took 58 ms)."""
    if keys.size == 0:
        return keys.astype(np.int64)
    s = np.sort(keys)
    first = np.empty(s.shape, dtype=bool)
    first[0] = True
    np.not_equal(s[1:], s[:-1], out=first[1:])
    return s[first]

"""Sorted int64 keys with an int64 value each (a small vectorised hash map) and a doubling
array, the building blocks of the octree's tables and the replay buffer's.
"""
from __future__ import annotations

import numpy as np
import torch

from . import morton


def grow(array: torch.Tensor, size: int) -> torch.Tensor:
    """``array`` (C, ...) with at least ``size`` rows: itself, or a copy of doubled capacity."""
    if size <= array.shape[0]:
        return array
    grown = torch.zeros((max(2 * array.shape[0], size, 1024), *array.shape[1:]), dtype=array.dtype,
                        device=array.device)
    grown[: array.shape[0]] = array
    return grown


MERGE_SHARE = 1 / 16  # the recent run of a SortedKeys is merged once it is this share of the main run
MIN_MERGE = 1 << 16  # ... and holds at least this many keys


def _merged(keys, values, new_keys, new_values):
    """Two sorted runs of distinct keys (with their values) as one sorted run."""
    if new_keys.numel() == 0:
        return keys, values
    if new_keys.device.type == "cpu":  # numpy's insert: a merge of 5k into 150k in 0.5 ms, not 1.3
        pos = np.searchsorted(keys.numpy(), new_keys.numpy())
        return (torch.from_numpy(np.insert(keys.numpy(), pos, new_keys.numpy())),
                torch.from_numpy(np.insert(values.numpy(), pos, new_values.numpy())))
    # new key j lands after the j new keys before it and the old keys below it
    n, m = keys.numel(), new_keys.numel()
    at = torch.searchsorted(keys, new_keys) + torch.arange(m, device=new_keys.device)
    old = torch.ones(n + m, dtype=torch.bool, device=new_keys.device)
    old[at] = False
    merged_keys = torch.empty(n + m, dtype=torch.int64, device=new_keys.device)
    merged_values = torch.empty_like(merged_keys)
    merged_keys[at], merged_values[at] = new_keys, new_values
    merged_keys[old], merged_values[old] = keys, values
    return merged_keys, merged_values


def _find_in(keys, values, query):
    if keys.numel() == 0:
        return torch.zeros_like(query), torch.zeros(query.shape, dtype=torch.bool, device=query.device)
    pos = torch.searchsorted(keys, query).clamp_(max=keys.numel() - 1)
    found = keys[pos] == query
    return torch.where(found, values[pos], torch.zeros_like(query)), found


class SortedKeys:
    """A set of int64 keys kept sorted, with one int64 value per key (a tiny vectorised hash map).

    It is held as two sorted runs: the main one and a recent one that inserted keys join; the
    recent run is merged into the main one once it holds ``MERGE_SHARE`` as many keys. A merge
    copies the whole table, so inserting costs amortised time in proportion to what is inserted
    and to the small recent run, not to the table (a map of millions of leaves copied them all at
    every scan). ``keys`` and ``values`` give the merged table.
    """

    def __init__(self, device: torch.device):
        empty = torch.empty(0, dtype=torch.int64, device=device)
        self._keys, self._values = empty, empty
        self._new_keys, self._new_values = empty, empty

    def __len__(self) -> int:
        return int(self._keys.numel() + self._new_keys.numel())

    def _merge(self) -> None:
        if self._new_keys.numel():
            self._keys, self._values = _merged(self._keys, self._values, self._new_keys, self._new_values)
            self._new_keys = self._new_values = self._new_keys[:0]

    @property
    def keys(self) -> torch.Tensor:
        """(N,) the keys, ascending."""
        self._merge()
        return self._keys

    @property
    def values(self) -> torch.Tensor:
        """(N,) the value of each key."""
        self._merge()
        return self._values

    def replace(self, keys: torch.Tensor, values: torch.Tensor) -> None:
        """Make the table ``keys`` (N,) ascending and distinct, with ``values`` (N,)."""
        self._keys, self._values = keys, values
        self._new_keys = self._new_values = keys[:0]

    def find(self, query: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(M,) keys -> (values (M,) with 0 where absent, found (M,) bool)."""
        values, found = _find_in(self._keys, self._values, query)
        if self._new_keys.numel():
            recent, in_recent = _find_in(self._new_keys, self._new_values, query)
            values, found = torch.where(in_recent, recent, values), found | in_recent
        return values, found

    def missing(self, candidates: torch.Tensor, unique: bool = False) -> torch.Tensor:
        """The candidates not yet in the set, sorted and without repeats (``unique``: the
        candidates are sorted and distinct already)."""
        if not unique:
            candidates = morton.unique(candidates)
        return candidates[~self.find(candidates)[1]]

    def insert(self, new_keys: torch.Tensor, new_values: torch.Tensor) -> None:
        """Add keys known to be absent (see ``missing``), sorted, with their values."""
        if new_keys.numel() == 0:
            return
        self._new_keys, self._new_values = _merged(self._new_keys, self._new_values, new_keys, new_values)
        if self._new_keys.numel() >= max(MIN_MERGE, MERGE_SHARE * self._keys.numel()):
            self._merge()

    def nbytes(self) -> int:
        return len(self) * 16

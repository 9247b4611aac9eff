"""Bounded, spatially balanced replay buffer of past training samples.

Samples are binned into cubic cells (``cell_size``). Each cell keeps at most ``max_per_cell`` samples
(its oldest are evicted first), so densely revisited places cannot crowd out the rest of the map;
when the whole buffer exceeds its memory cap, the oldest samples overall are evicted. Drawing a batch
is uniform over the kept samples, which is then close to uniform over the mapped space; the newest
samples can also be drawn on their own (:meth:`ReplayBuffer.draw` with ``recent``).

Rows are stored in insertion order. Each row carries its cell's id (ids are given in the order
cells are first seen) and its rank among every sample ever put in that cell; a table by id holds
how many that is. A row is alive while fewer than ``max_per_cell`` newer samples share its cell, so
adding a scan costs time in proportion to the scan, not to the buffer: evicted rows are skipped
when batches are drawn and removed in one linear pass (a gather, no search) once they make up a
quarter of the rows, or when the memory cap is reached; that pass then also drops the oldest down
to 90 % of the cap, so that a full buffer is compacted once every tenth of its size added, not at
every scan.
"""
from __future__ import annotations

import torch

from . import morton
from .config import ReplayConfig
from .sorted_keys import SortedKeys, grow
from .sampling import Samples

# bytes per sample: points 3*4, label 4, kind 1, cell id 8, rank in its cell 8
BYTES_PER_SAMPLE = 12 + 4 + 1 + 8 + 8
DEAD_SHARE = 0.25  # evicted rows are removed once they are this share of the rows
KEPT_WHEN_FULL = 0.9  # share of the cap a compaction at the cap keeps (the newest)
EVICTED = -(1 << 62)  # the rank of a row evicted with its cell's part of the map (never alive)


class ReplayBuffer:
    def __init__(self, cfg: ReplayConfig, device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.device = torch.device(device)
        self.capacity = max(1, int(cfg.memory_mb * 2**20 // BYTES_PER_SAMPLE))
        self._points = torch.empty(0, 3, device=self.device)
        self._labels = torch.empty(0, device=self.device)
        self._kind = torch.empty(0, dtype=torch.uint8, device=self.device)
        self._cell_ids = torch.empty(0, dtype=torch.int64, device=self.device)
        self._rank = torch.empty(0, dtype=torch.int64, device=self.device)
        self.rows = 0  # rows in use, alive or evicted
        self.dead = 0  # evicted rows among them
        self.cell_ids = SortedKeys(self.device)  # cell code -> cell id
        self._codes = torch.empty(0, dtype=torch.int64, device=self.device)  # by id: the cell's code
        self._totals = torch.empty(0, dtype=torch.int64, device=self.device)  # by id: samples ever put in it
        self.cells = 0  # cells seen
        self.inserted = 0  # samples ever added
        self.compactions = 0

    def __len__(self) -> int:
        """Samples kept (alive)."""
        return self.rows - self.dead

    def memory_bytes(self) -> int:
        return (self._points.shape[0] * BYTES_PER_SAMPLE + self.cell_ids.nbytes()
                + 8 * (self._codes.numel() + self._totals.numel()))

    def _cell_of(self, points: torch.Tensor) -> torch.Tensor:
        return morton.encode(torch.floor(points / self.cfg.cell_size).to(torch.int64))

    def add(self, new: Samples) -> None:
        """Append samples (moved to the buffer's device); evict to honour both caps."""
        m = len(new)
        if m == 0:
            return
        cells = self._cell_of(new.points.detach().to(self.device))
        uniq, inverse, counts = torch.unique(cells, return_inverse=True, return_counts=True)
        self._add_cells(self.cell_ids.missing(uniq, unique=True))
        ids = self.cell_ids.find(uniq)[0]
        before = self._totals[ids]
        # rank of each new sample inside its cell: the cell's count so far + its order in the scan
        order = torch.argsort(inverse, stable=True)
        group_start = torch.cumsum(counts, 0) - counts
        within = torch.empty(m, dtype=torch.int64, device=self.device)
        within[order] = torch.arange(m, device=self.device) - group_start.repeat_interleave(counts)
        rank = before[inverse] + within
        after = before + counts
        self._totals[ids] = after
        cap = self.cfg.max_per_cell
        self.dead += int(((after - cap).clamp(min=0) - (before - cap).clamp(min=0)).sum())
        end = self.rows + m
        self._points = grow(self._points, end)
        self._labels = grow(self._labels, end)
        self._kind = grow(self._kind, end)
        self._cell_ids = grow(self._cell_ids, end)
        self._rank = grow(self._rank, end)
        self._points[self.rows:end] = new.points.detach().to(self.device)
        self._labels[self.rows:end] = new.labels.detach().to(self.device)
        self._kind[self.rows:end] = new.kind.to(self.device)
        self._cell_ids[self.rows:end] = ids[inverse]
        self._rank[self.rows:end] = rank
        self.rows = end
        self.inserted += m
        if self.dead > DEAD_SHARE * self.rows or len(self) > self.capacity:
            self.compact()

    def _add_cells(self, codes: torch.Tensor, totals: torch.Tensor | None = None) -> None:
        """Give the sorted, absent cell ``codes`` (M,) the next ids, with ``totals`` (default 0)."""
        m = int(codes.numel())
        if m == 0:
            return
        ids = torch.arange(self.cells, self.cells + m, device=self.device)
        self.cell_ids.insert(codes, ids)
        self._codes = grow(self._codes, self.cells + m)
        self._totals = grow(self._totals, self.cells + m)
        self._codes[ids] = codes
        self._totals[ids] = 0 if totals is None else totals
        self.cells += m

    def _alive(self, index: torch.Tensor) -> torch.Tensor:
        """(K,) row indices -> (K,) bool: fewer than max_per_cell newer samples share the row's cell."""
        return self._rank[index] >= self._totals[self._cell_ids[index]] - self.cfg.max_per_cell

    def compact(self) -> None:
        """Remove evicted rows, and at the memory cap the oldest, down to ``KEPT_WHEN_FULL`` of it
        (one linear pass)."""
        keep = torch.nonzero(self._alive(torch.arange(self.rows, device=self.device))).squeeze(1)
        if keep.numel() > self.capacity:  # rows are in insertion order: the oldest come first
            keep = keep[-max(1, int(KEPT_WHEN_FULL * self.capacity)):]
        self.compactions += 1
        self._points, self._labels = self._points[keep], self._labels[keep]
        self._kind, self._cell_ids, self._rank = self._kind[keep], self._cell_ids[keep], self._rank[keep]
        # the totals stay: the rows kept have the newest ranks of their cells, and the next samples
        # of a cell rank after all it ever held
        self.rows, self.dead = int(keep.numel()), 0

    def drop_cells(self, where) -> int:
        """Evict every row of the cells whose centre ``where`` (callable: (C,3) m -> (C,) bool)
        picks (their part of the map was freed; a cell astride the border goes with its centre);
        returns how many alive rows went. Rows are marked evicted, not moved: the next compaction
        removes them."""
        centres = (morton.decode(self._codes[: self.cells]).to(torch.float32) + 0.5) * self.cfg.cell_size
        rows = torch.nonzero(where(centres)[self._cell_ids[: self.rows]]).squeeze(1)
        rows = rows[self._alive(rows)]
        self._rank[rows] = EVICTED
        self.dead += int(rows.numel())
        if self.dead > DEAD_SHARE * self.rows:
            self.compact()
        return int(rows.numel())

    def draw(self, n: int, generator: torch.Generator | None = None, recent: int = 0) -> Samples:
        """n samples drawn uniformly with replacement from those kept (empty when none are), or
        from the last ``recent`` rows added when ``recent`` > 0."""
        if len(self) == 0 or n <= 0:
            return self._select(torch.empty(0, dtype=torch.int64, device=self.device))
        low = max(0, self.rows - recent) if recent > 0 else 0
        # evicted rows are at most DEAD_SHARE of all: twice the candidates hold n alive ones
        # but with a vanishing probability; then the batch is drawn from the alive rows alone
        draws = 2 * n if self.dead else n
        cand = torch.randint(low, self.rows, (draws,), generator=generator, device="cpu").to(self.device)
        if self.dead:
            cand = cand[self._alive(cand)]
            if cand.numel() < n:
                alive = low + torch.nonzero(self._alive(torch.arange(low, self.rows, device=self.device))).squeeze(1)
                if alive.numel() == 0:
                    return self._select(alive)
                pick = torch.randint(alive.numel(), (n,), generator=generator, device="cpu")
                cand = alive[pick.to(self.device)]
        return self._select(cand[:n])

    def _select(self, index: torch.Tensor) -> Samples:
        return Samples(self._points[index], self._labels[index], self._kind[index])

    def state(self) -> dict:
        """The kept samples in insertion order, each with its cell and age (insertion count)."""
        self.compact()
        n = self.rows
        return {"points": self._points[:n].clone(), "labels": self._labels[:n].clone(),
                "kind": self._kind[:n].clone(), "cells": self._codes[self._cell_ids[:n]],
                "age": torch.arange(self.inserted - n, self.inserted, device=self.device),
                "inserted": self.inserted}

    def load_state(self, state: dict) -> None:
        """Restore :meth:`state` (also of buffers that kept their rows ordered by cell)."""
        order = torch.argsort(state["age"].to(self.device))
        self._points = state["points"].to(self.device)[order]
        self._labels = state["labels"].to(self.device)[order]
        self._kind = state["kind"].to(self.device)[order]
        codes = state["cells"].to(self.device)[order]
        self.rows, self.dead = int(order.numel()), 0
        self.inserted = int(state["inserted"])
        # ranks inside each cell in insertion order; every restored sample is alive
        uniq, inverse, counts = torch.unique(codes, return_inverse=True, return_counts=True)
        by_cell = torch.argsort(inverse, stable=True)
        self._rank = torch.empty(self.rows, dtype=torch.int64, device=self.device)
        self._rank[by_cell] = (torch.arange(self.rows, device=self.device)
                               - (torch.cumsum(counts, 0) - counts).repeat_interleave(counts))
        self.cell_ids = SortedKeys(self.device)
        self._codes = torch.empty(0, dtype=torch.int64, device=self.device)
        self._totals = torch.empty(0, dtype=torch.int64, device=self.device)
        self.cells = 0
        self._add_cells(uniq, counts)  # ids in code order
        self._cell_ids = inverse

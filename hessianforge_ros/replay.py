"""Bounded, spatially balanced replay buffer of past training samples.

Samples are binned into cubic cells (``cell_size``). Each cell keeps at most ``max_per_cell`` samples
(its oldest are evicted first), so densely revisited places cannot crowd out the rest of the map;
when the whole buffer exceeds its memory cap, the oldest samples overall are evicted. Drawing a batch
is uniform over the kept samples, which is then close to uniform over the mapped space.
"""
from __future__ import annotations

import torch

from . import morton
from .config import ReplayConfig
from .sampling import Samples

# bytes per sample: points 3*4, label 4, kind 1, cell 8, age 8
BYTES_PER_SAMPLE = 12 + 4 + 1 + 8 + 8


class ReplayBuffer:
    def __init__(self, cfg: ReplayConfig, device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.device = torch.device(device)
        self.capacity = max(1, int(cfg.memory_mb * 2**20 // BYTES_PER_SAMPLE))
        self.samples = Samples(torch.empty(0, 3, device=self.device), torch.empty(0, device=self.device),
                               torch.empty(0, dtype=torch.uint8, device=self.device))
        self.cells = torch.empty(0, dtype=torch.int64, device=self.device)
        self.age = torch.empty(0, dtype=torch.int64, device=self.device)  # insertion counter
        self.inserted = 0

    def __len__(self) -> int:
        return len(self.samples)

    def memory_bytes(self) -> int:
        return len(self) * BYTES_PER_SAMPLE

    def add(self, new: Samples) -> None:
        """Insert samples (moved to the buffer's device), then evict to honour both caps."""
        new = Samples(new.points.detach().to(self.device), new.labels.detach().to(self.device),
                      new.kind.to(self.device))
        cells = morton.encode(torch.floor(new.points / self.cfg.cell_size).to(torch.int64))
        age = torch.arange(self.inserted, self.inserted + len(new), device=self.device)
        self.inserted += len(new)
        samples = Samples.cat([self.samples, new])
        cells = torch.cat([self.cells, cells])
        age = torch.cat([self.age, age])
        keep = self._keep(cells, age)
        self.samples, self.cells, self.age = samples.select(keep), cells[keep], age[keep]

    def _keep(self, cells: torch.Tensor, age: torch.Tensor) -> torch.Tensor:
        """Indices to keep: the newest max_per_cell of each cell, then the newest `capacity` overall."""
        # Sort by cell, newest first inside a cell (age is unique, so a stable two-pass sort works).
        order = torch.argsort(age, descending=True)
        order = order[torch.argsort(cells[order], stable=True)]
        sorted_cells = cells[order]
        start = torch.ones_like(sorted_cells, dtype=torch.bool)
        start[1:] = sorted_cells[1:] != sorted_cells[:-1]
        idx = torch.arange(sorted_cells.numel(), device=cells.device)
        group_start = torch.cummax(torch.where(start, idx, torch.zeros_like(idx)), dim=0).values
        keep = order[(idx - group_start) < self.cfg.max_per_cell]
        if keep.numel() > self.capacity:
            keep = keep[torch.argsort(age[keep], descending=True)[: self.capacity]]
        return keep

    def draw(self, n: int, generator: torch.Generator | None = None) -> Samples:
        """n samples drawn uniformly with replacement (empty when the buffer is empty)."""
        if len(self) == 0 or n <= 0:
            return self.samples.select(torch.empty(0, dtype=torch.int64, device=self.device))
        idx = torch.randint(len(self), (n,), generator=generator, device="cpu").to(self.device)
        return self.samples.select(idx)

    def state(self) -> dict:
        return {"points": self.samples.points, "labels": self.samples.labels, "kind": self.samples.kind,
                "cells": self.cells, "age": self.age, "inserted": self.inserted}

    def load_state(self, state: dict) -> None:
        self.samples = Samples(state["points"].to(self.device), state["labels"].to(self.device),
                               state["kind"].to(self.device))
        self.cells, self.age = state["cells"].to(self.device), state["age"].to(self.device)
        self.inserted = int(state["inserted"])

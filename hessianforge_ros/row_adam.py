"""Adam on the rows of the octree's feature matrices that a step touched ("lazy" Adam).

A batch reaches the corner features of a few thousand nodes out of the map's millions. Dense Adam
would update every row at every step (its cost and that of the dense gradient grow with the map,
not with the batch: 10 of 143 ms a step after five scans, and growing) and would keep moving rows
that no sample has seen for many steps on their stale momentum. Here the step gathers the rows it
uses (:meth:`RowAdam.gather`), the losses are differentiated with respect to those copies only, and
:meth:`RowAdam.step` updates those rows and their moments; rows not touched keep their values and
moments. Bias correction uses the optimiser's global step count, as for the dense parameters.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .morton import sorted_unique


@dataclass
class Gathered:
    """The distinct rows (U,) of one level that a step uses, their copies (U,H) to differentiate,
    and for every use the position (K,) of its row among them."""
    rows: torch.Tensor
    values: torch.Tensor
    inverse: torch.Tensor


class RowAdam:
    def __init__(self, levels: int, lr: float, betas=(0.9, 0.999), eps: float = 1e-8):
        self.lr, self.betas, self.eps = lr, betas, eps
        self.steps = 0
        self.exp_avg: list[torch.Tensor | None] = [None] * levels
        self.exp_avg_sq: list[torch.Tensor | None] = [None] * levels

    @staticmethod
    def gather(features: torch.Tensor, rows: torch.Tensor) -> Gathered:
        """Copies (leaf tensors that require grad) of the distinct ``rows`` (K,) of ``features``."""
        if rows.device.type == "cpu":  # numpy's sort: 3 levels of 20k rows in 0.6 instead of 2.3 ms
            r = rows.numpy()
            uniq = sorted_unique(r)
            uniq, inverse = torch.from_numpy(uniq), torch.from_numpy(np.searchsorted(uniq, r))
        else:
            uniq, inverse = torch.unique(rows, return_inverse=True)
        return Gathered(uniq, features.detach()[uniq].requires_grad_(True), inverse)

    def _moments(self, level: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The moments of ``level``, shaped like its feature matrix ``like`` (padded with zeros
        when the matrix grew)."""
        for moments in (self.exp_avg, self.exp_avg_sq):
            old = moments[level]
            if old is None or old.shape[0] < like.shape[0]:
                grown = torch.zeros_like(like.detach())
                if old is not None:
                    grown[: old.shape[0]] = old
                moments[level] = grown
        return self.exp_avg[level], self.exp_avg_sq[level]

    @torch.no_grad()
    def step(self, features: list[torch.Tensor], gathered: list[Gathered],
             grads: list[torch.Tensor | None]) -> None:
        """One Adam step on the gathered rows of each level's ``features`` with their ``grads`` (U,H)."""
        self.steps += 1
        b1, b2 = self.betas
        c1, c2 = 1.0 - b1 ** self.steps, 1.0 - b2 ** self.steps
        for level, (p, g, grad) in enumerate(zip(features, gathered, grads)):
            if grad is None:
                continue
            m, v = self._moments(level, p)
            m_rows = m[g.rows].mul_(b1).add_(grad, alpha=1.0 - b1)
            v_rows = v[g.rows].mul_(b2).addcmul_(grad, grad, value=1.0 - b2)
            m[g.rows], v[g.rows] = m_rows, v_rows
            p[g.rows] = g.values - self.lr * (m_rows / c1) / ((v_rows / c2).sqrt() + self.eps)

    def rows(self, level: int, rows: torch.Tensor, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Copies of the moments (first, second) of ``rows`` (K,) of ``level``, whose feature
        matrix is ``like`` (None before any step)."""
        if self.exp_avg[level] is None:
            return None
        m, v = self._moments(level, like)
        return m[rows].clone(), v[rows].clone()

    def keep(self, level: int, rows: torch.Tensor, like: torch.Tensor) -> None:
        """Keep only the moments of ``rows`` (K,) of ``level``, renumbered in their order (the
        octree freed the others: ``FeatureOctree.drop``); ``like``: the level's feature matrix
        before the drop (rows allocated since the last step have no moments yet)."""
        if self.exp_avg[level] is not None:
            m, v = self._moments(level, like)
            self.exp_avg[level], self.exp_avg_sq[level] = m[rows].clone(), v[rows].clone()

    def set_rows(self, level: int, rows: torch.Tensor, moments: tuple[torch.Tensor, torch.Tensor],
                 like: torch.Tensor) -> None:
        """Set the moments of ``rows`` (K,) of ``level``, whose feature matrix is ``like``."""
        m, v = self._moments(level, like)
        m[rows], v[rows] = moments[0].to(m.device), moments[1].to(v.device)

    def state(self, counts: list[int]) -> list[dict | None]:
        """Per level, the moments of the ``counts`` rows in use and the step count (the layout of
        ``torch.optim.Adam``'s state, which checkpoints have always held)."""
        out = []
        for level, n in enumerate(counts):
            if self.exp_avg[level] is None or self.steps == 0:
                out.append(None)
                continue
            out.append({"step": torch.tensor(float(self.steps)),
                        "exp_avg": self.exp_avg[level][:n].clone(),
                        "exp_avg_sq": self.exp_avg_sq[level][:n].clone()})
        return out

    def load_state(self, saved: list[dict | None], features: list[torch.Tensor]) -> None:
        """Restore :meth:`state` for feature matrices ``features``; raises ValueError on a shape
        that does not fit."""
        for level, (entry, p) in enumerate(zip(saved, features)):
            if not entry:
                continue
            self.steps = max(self.steps, int(float(entry["step"])))
            for key, target in (("exp_avg", self.exp_avg), ("exp_avg_sq", self.exp_avg_sq)):
                value = entry[key].to(p.device)
                if value.shape[0] > p.shape[0] or value.shape[1:] != p.shape[1:]:
                    raise ValueError(f"saved {key} of shape {tuple(value.shape)} does not fit a "
                                     f"parameter of shape {tuple(p.shape)}")
                target[level] = value
            self._moments(level, p)  # padded to the matrix's capacity

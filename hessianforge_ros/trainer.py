"""Optimisation of the neural SDF on the replay buffer: one step at a time, for as long as it is run.

Every step draws a batch from the replay buffer: a share ``trainer.replay_fraction`` uniformly from
everything kept, so old regions are not forgotten, the rest from the samples of the newest
``trainer.recent_scans`` scans. Scans reach the buffer through :mod:`ingest`, which also grows the
octree; the trainer only optimises. Decoder weights follow Adam; the octree's corner features follow
Adam on the rows each step touches (:mod:`row_adam`), whose moments grow with the feature matrices.

One step, with N batch points, M of them near the surface, S Hessian points:
* octree lookup of the batch and of the Hessian stencil (one search over the leaves each);
* the rows they touch gathered once; the field and its derivatives by forward mode (:mod:`jets`):
  values for N points, gradients for M (Eikonal), Laplacians for 7S (hybrid biharmonic);
* one first-order backward pass per term group (data, Hessian), the Hessian's share bounded;
* clipping, then the two optimisers.

Thread safety: every mutation and step holds ``lock``; ``snapshot()`` takes it briefly to copy the
field, so a mesher thread can work on a consistent copy while training goes on.

Checkpoints: ``state`` / ``load_state`` carry everything besides the field that the next step
depends on, so a restored trainer continues as this one would.
"""
from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass, field

import torch

from .config import MapperConfig
from .device import pick_device
from .field import NeuralSDF
from .losses import (bce_loss, eikonal_loss, fd_laplacian, hessian_energy, stencil_in_one_cell,
                     stencil_inside, stencil_points)
from .replay_buffer import ReplayBuffer
from .row_adam import Gathered, RowAdam
from .runtime import denormals_flushed
from .sampling import SURFACE, Samples


@dataclass
class TrainStats:
    scans: int = 0
    steps: int = 0
    train_seconds: float = 0.0
    last_grad_norm: float = 0.0  # total gradient norm of the last step, before clipping
    hessian_grad_scale: float = 1.0  # factor applied to the Hessian term's gradient in the last step
    last_losses: dict = field(default_factory=dict)
    scan_max: dict = field(default_factory=dict)  # per term (and grad_norm): maximum since the last scan was added

    def record(self, losses: dict[str, float]) -> None:
        """Fold one step's losses and gradient norm into ``scan_max``."""
        for key, value in {**losses, "grad_norm": self.last_grad_norm}.items():
            self.scan_max[key] = max(self.scan_max.get(key, value), value)

    def steps_per_second(self) -> float:
        return self.steps / self.train_seconds if self.train_seconds > 0 else 0.0


@dataclass
class StepGraph:
    """One batch's weighted loss terms (keys bce, eikonal, hessian, total) and the feature rows
    they were computed from; ``params`` lists what the terms are differentiated with respect to."""
    terms: dict[str, torch.Tensor]
    gathered: list[Gathered]
    decoder_params: list[torch.nn.Parameter]

    @property
    def params(self) -> list[torch.Tensor]:
        return self.decoder_params + [g.values for g in self.gathered]


def spread(n: int, k: int, device=None) -> torch.Tensor:
    """Indices (min(n, k),) of k rows spread evenly over n, first and last included.

    The Hessian term's points are taken this way from the batch's near-surface samples, which
    are ordered [newest scans | replay]: the first k would give the term only the newest scan
    during online training, and the map it already holds would go unregularised."""
    if n <= k:
        return torch.arange(n, device=device)
    return torch.linspace(0, n - 1, k, device=device).round().long()


class Trainer:
    def __init__(self, cfg: MapperConfig, field_: NeuralSDF | None = None):
        self.cfg = cfg
        self.device = pick_device(cfg.trainer.device)
        if cfg.trainer.torch_threads > 0:
            torch.set_num_threads(cfg.trainer.torch_threads)
        torch.manual_seed(cfg.trainer.seed)
        self.generator = torch.Generator().manual_seed(cfg.trainer.seed)
        self.field = field_ if field_ is not None else NeuralSDF(cfg.octree, cfg.decoder, self.device)
        self.replay = ReplayBuffer(cfg.replay, self.device)
        self.optimizer = torch.optim.Adam(self.field.decoder.parameters(), lr=cfg.trainer.learning_rate,
                                          weight_decay=cfg.trainer.decoder_weight_decay)
        self.feature_optimizer = RowAdam(self.field.octree.levels, cfg.trainer.learning_rate)
        self.recent: collections.deque[int] = collections.deque(maxlen=cfg.trainer.recent_scans)
        self.stats = TrainStats()
        self.lock = threading.RLock()
        self.profile: dict[str, float] | None = None  # when a dict: seconds per part of each step

    # ------------------------------------------------------------------ data
    def scan_added(self, samples: int) -> None:
        """Count a scan whose ``samples`` just joined the replay buffer (call under ``lock``)."""
        self.recent.append(samples)
        self.stats.scans += 1
        self.stats.scan_max = {}

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict:
        """What besides the field a trainer needs to go on as this one would (for checkpoints):
        the replay buffer, Adam's moments (feature rows up to the octree's counts, not the spare
        capacity; then the decoder's), the batch generator, torch's global generator (new
        feature rows are drawn from it; ``__init__`` seeds it) and the newest scans' sample
        counts. Plain tensors and numbers."""
        with self.lock:
            adam = self.feature_optimizer.state(self.field.octree.counts)
            for p in self.field.decoder.parameters():
                moments = self.optimizer.state.get(p)
                adam.append({key: value.clone() for key, value in moments.items()} if moments else None)
            return {"replay": self.replay.state(), "adam": adam,
                    "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
                    "recent": list(self.recent)}

    def load_state(self, state: dict) -> None:
        """Restore what :meth:`state` saved, into a trainer built on the saved field.

        Raises ValueError if the optimiser's parameters do not match the saved ones.
        """
        features = list(self.field.octree.features)
        decoder = list(self.field.decoder.parameters())
        if len(state["adam"]) != len(features) + len(decoder):
            raise ValueError(f"optimiser state for {len(state['adam'])} parameters, this field has "
                             f"{len(features) + len(decoder)}")
        with self.lock:
            self.replay.load_state(state["replay"])
            self.feature_optimizer.load_state(state["adam"][: len(features)], features)
            for p, saved in zip(decoder, state["adam"][len(features):]):
                if not saved:
                    continue
                if saved["exp_avg"].shape != p.shape:
                    raise ValueError(f"saved exp_avg of shape {tuple(saved['exp_avg'].shape)} does not "
                                     f"fit a parameter of shape {tuple(p.shape)}")
                self.optimizer.state[p] = {key: value.clone().to(p.device) if key != "step" else value.clone()
                                           for key, value in saved.items()}
            self.generator.set_state(state["generator"])
            torch.set_rng_state(state["torch_rng"])
            self.recent.clear()
            self.recent.extend(state.get("recent", []))

    # ------------------------------------------------------------------ optimisation
    def _batch(self, replay_only: bool = False) -> Samples:
        """A batch of the newest scans' samples then samples of the whole buffer."""
        b = self.cfg.trainer.batch_size
        window = sum(self.recent)
        if window == 0:  # restored from a checkpoint, no scan since
            return self.replay.draw(b, self.generator)
        share = 1.0 if replay_only else self.cfg.trainer.replay_fraction
        n_replay = int(round(b * share))
        return Samples.cat([self.replay.draw(b - n_replay, self.generator, recent=window),
                            self.replay.draw(n_replay, self.generator)])

    def _tick(self, part: str, since: float) -> float:
        """Add the time since ``since`` to ``profile[part]`` (when profiling); returns now."""
        now = time.perf_counter()
        if self.profile is not None:
            self.profile[part] = self.profile.get(part, 0.0) + now - since
        return now

    def forward(self, batch: Samples) -> StepGraph:
        """The weighted loss terms of one batch, on gathered copies of the feature rows it uses."""
        lc = self.cfg.loss
        octree = self.field.octree
        t = time.perf_counter()
        lookup = octree.locate(batch.points)
        near = lookup.inside & (batch.labels.abs() < lc.eikonal_band)
        eikonal = lc.eikonal_weight > 0
        # the Eikonal rows first: up to eikonal_samples near-surface rows spread over the batch
        # ([newest | replay], as the Hessian's points), then the rest, each part in batch order
        near_rows = torch.nonzero(near).squeeze(1)
        picked = near_rows[spread(near_rows.numel(), lc.eikonal_samples, near_rows.device)]
        rest = torch.ones_like(near)
        rest[picked] = False
        order = torch.cat([picked, torch.nonzero(rest).squeeze(1)])
        m = int(picked.numel())
        lookup = type(lookup)(lookup.rows[order], lookup.frac[order], lookup.inside[order])
        labels = batch.labels[order]

        hessian = lc.hessian_mode != "off" and lc.hessian_weight > 0
        surface_near = near_rows[batch.kind[near_rows] == SURFACE]  # in batch order
        xs = batch.points[surface_near] if hessian else batch.points[:0]
        if hessian:
            keep = (stencil_in_one_cell(xs, octree.leaf_size, lc.fd_step) if lc.fd_within_cell
                    else stencil_inside(octree.inside, xs, lc.fd_step))
            xs = xs[keep]
            xs = xs[spread(xs.shape[0], lc.hessian_samples, xs.device)]
        hessian = hessian and xs.shape[0] > 0
        xh = stencil_points(xs, lc.fd_step) if lc.hessian_mode == "hybrid" else xs
        lookup_h = octree.locate(xh)
        t = self._tick("octree query", t)

        n, nh = order.numel(), xh.shape[0]
        gathered, feats, feats_h = [], [], []
        k = octree.stencil_size
        for level in range(octree.levels):
            rows = torch.cat([lookup.rows[:, level].reshape(-1), lookup_h.rows[:, level].reshape(-1)])
            g = RowAdam.gather(octree.features[level], rows)
            # two gathers, not one split: the data and Hessian graphs stay apart for their
            # separate backward passes
            feats.append(g.values[g.inverse[: n * k]].view(n, k, octree.dim))
            feats_h.append(g.values[g.inverse[n * k:]].view(nh, k, octree.dim))
            gathered.append(g)
        t = self._tick("feature gather", t)

        sdf, grad, _ = self.field.derivatives(lookup, feats, order=1 if eikonal else 0, rows=m)
        t = self._tick("decoder and Eikonal gradient", t)
        inside = lookup.inside
        terms = {"bce": lc.bce_weight * bce_loss(sdf[inside], labels[inside], lc.sigmoid_scale)}
        if eikonal and m:
            terms["eikonal"] = lc.eikonal_weight * eikonal_loss(grad)
        t = self._tick("BCE and Eikonal losses", t)
        if hessian:
            if lc.hessian_mode == "hybrid":
                _, _, lap = self.field.derivatives(lookup_h, feats_h, order=2)
                energy = (fd_laplacian(lap, lc.fd_step) ** 2).mean()
            else:  # reference: the fourth derivatives by nested reverse-mode autograd
                energy = hessian_energy(lambda x: self.field.evaluate(x, lookup_h, feats_h), xs,
                                        "autograd", lc.fd_step)
            terms["hessian"] = lc.hessian_weight * energy
            self._tick("Hessian term", t)
        terms["total"] = sum(terms.values())
        return StepGraph(terms, gathered, list(self.field.decoder.parameters()))

    def step(self, replay_only: bool = False) -> dict[str, float]:
        """One optimiser step on a batch of the newest scans and the buffer (or the buffer alone);
        returns the loss terms as floats (empty when there is nothing to train on)."""
        with self.lock, denormals_flushed():
            if len(self.replay) == 0:
                return {}
            t0 = time.perf_counter()
            batch = self._batch(replay_only)
            self._tick("batch draw", t0)
            graph = self.forward(batch)
            t = time.perf_counter()
            grads = self._gradients(graph)
            t = self._tick("backward", t)
            grads = self._clipped(grads)
            k = len(graph.decoder_params)
            for p, g in zip(graph.decoder_params, grads[:k]):
                p.grad = g
            self.optimizer.step()
            self.feature_optimizer.step(list(self.field.octree.features), graph.gathered, grads[k:])
            self._tick("clipping and optimisers", t)
            self.stats.steps += 1
            self.stats.train_seconds += time.perf_counter() - t0
            self.stats.last_losses = {k: float(v.detach()) for k, v in graph.terms.items()}
            self.stats.record(self.stats.last_losses)
            return self.stats.last_losses

    def _clipped(self, grads: list[torch.Tensor | None]) -> list[torch.Tensor | None]:
        """``grads`` scaled to a total norm of at most ``trainer.max_grad_norm`` (0: as they are);
        the norm before clipping goes to ``stats.last_grad_norm``.

        Adam is scale-free: one spike of 1e10 would move every weight by ~3 lr and swamp its
        second moments for ~1000 steps; clipping bounds the spike's weight."""
        self.stats.last_grad_norm = float(torch.nn.utils.get_total_norm([g for g in grads if g is not None]))
        limit = self.cfg.trainer.max_grad_norm
        if limit <= 0 or self.stats.last_grad_norm <= limit:
            return grads
        factor = limit / (self.stats.last_grad_norm + 1e-6)
        return [None if g is None else g * factor for g in grads]

    def _gradients(self, graph: StepGraph) -> list[torch.Tensor | None]:
        """Gradients of the total loss for ``graph.params``, the Hessian term's share bounded.

        The biharmonic residual reaches the decoder's weights through fourth derivatives; its
        gradient there is a fifth to a third of the data terms' in steady state, and Adam follows
        it at full step size, so the decoder drifts until the residual grows, which grows the
        gradient (measured: BCE 0.53 -> 1e3 within two scans). Scaling the term's gradient to at
        most ``trainer.hessian_grad_ratio`` times the data terms' norm stopped that runaway. It
        bounds the term's norm, not Adam's per-coordinate steps, so weaker episodes still occur
        on long runs (docs, known limits).
        """
        terms, params = graph.terms, graph.params
        ratio = self.cfg.trainer.hessian_grad_ratio
        if "hessian" not in terms or ratio <= 0:
            self.stats.hessian_grad_scale = 1.0
            return list(torch.autograd.grad(terms["total"], params, allow_unused=True))
        data = sum(v for k, v in terms.items() if k not in ("hessian", "total"))
        g_data = torch.autograd.grad(data, params, allow_unused=True)
        g_hess = torch.autograd.grad(terms["hessian"], params, allow_unused=True)
        n_data, n_hess = (torch.nn.utils.get_total_norm([g for g in grads if g is not None])
                          for grads in (g_data, g_hess))
        scale = float(torch.clamp(ratio * n_data / (n_hess + 1e-30), max=1.0))
        self.stats.hessian_grad_scale = scale
        return [gd if gh is None else (scale * gh if gd is None else gd + scale * gh)
                for gd, gh in zip(g_data, g_hess)]

    def train(self, steps: int) -> dict[str, float]:
        """``steps`` optimiser steps; the last step's losses."""
        losses: dict[str, float] = {}
        for _ in range(steps):
            losses = self.step() or losses
        return losses

    def set_learning_rate(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.feature_optimizer.lr = lr

    def consolidate(self, steps: int | None = None, progress=None,
                    deadline: float | None = None, start: int = 0) -> dict[str, float]:
        """Final steps over the whole map once the scans are in (offline mapping, node shutdown).

        While scans arrive, Adam runs at a constant learning rate and part of every batch comes
        from the newest scans, so the field keeps a step-to-step jitter and is tuned to the last
        place seen. These ``steps`` (default: trainer.final_steps) draw batches from the replay
        buffer alone and decay the learning rate by a cosine to ``final_lr_factor`` of its value,
        which averages that jitter out; the learning rate is restored afterwards, so mapping can
        go on. ``progress``, if given, wraps the step range (e.g. tqdm); ``deadline`` (a
        ``time.monotonic()`` value) ends them early; ``start``: the steps before it were taken
        already (:meth:`final_step`, one at a time), so the schedule goes on from there.
        ``stats.scan_max`` then holds the final steps' maxima, as it holds a scan's. Returns the
        last step's losses.
        """
        steps = self.cfg.trainer.final_steps if steps is None else steps
        losses: dict[str, float] = {}
        with self.lock:
            self.stats.scan_max = {}
        for i in (progress or iter)(range(start, steps)):
            if deadline is not None and time.monotonic() >= deadline:
                break
            losses = self.final_step(i, steps)
        return losses

    def final_step(self, i: int, steps: int) -> dict[str, float]:
        """Step ``i`` (from 0) of ``steps`` final steps: a batch of the replay buffer alone at the
        learning rate the cosine gives step ``i`` (``trainer.final_lr_factor`` of it at the last);
        the learning rate is restored after it. Returns its losses (empty: nothing to train on)."""
        lr0, end = self.cfg.trainer.learning_rate, self.cfg.trainer.final_lr_factor
        cosine = 0.5 * (1.0 + math.cos(math.pi * i / max(1, steps - 1)))
        with self.lock:
            self.set_learning_rate(lr0 * (end + (1.0 - end) * cosine))
            try:
                return self.step(replay_only=True)
            finally:
                self.set_learning_rate(lr0)

    # ------------------------------------------------------------------ outputs
    def snapshot(self, lo=None, hi=None) -> NeuralSDF:
        """A frozen copy of the current field (consistent: taken between two steps); with a box
        [lo, hi] (3,) m, of the leaves overlapping it only."""
        with self.lock:
            return self.field.frozen_copy(lo, hi)

    def memory_bytes(self) -> dict[str, int]:
        """Bytes held per part: octree (features and tables), Adam's moments, replay buffer."""
        moments = sum(t.numel() * t.element_size() for ts in (self.feature_optimizer.exp_avg,
                                                              self.feature_optimizer.exp_avg_sq)
                      for t in ts if t is not None)
        return {"octree": self.field.octree.memory_bytes(), "adam": moments,
                "replay": self.replay.memory_bytes()}

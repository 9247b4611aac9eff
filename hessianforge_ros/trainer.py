"""Incremental optimisation of the neural SDF, one posed scan at a time.

Each scan is sampled along its rays, the octree grows to cover its surface samples, and the samples
join a replay buffer; every optimiser step then mixes samples of the newest scan with samples
replayed from the whole map, so old regions are not forgotten. One Adam optimiser lives across all
scans: when the octree's feature matrices grow, their moment estimates are carried over.

Thread safety: every mutation and step holds ``lock``; ``snapshot()`` takes it briefly to copy the
field, so a mesher thread can work on a consistent copy while training goes on.

Checkpoints: ``state`` / ``load_state`` carry everything besides the field that the next step
depends on, so a restored trainer continues as this one would.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .config import MapperConfig
from .device import pick_device
from .field import NeuralSDF
from .losses import (bce_loss, eikonal_loss, gradient, hessian_energy, stencil_in_one_cell,
                     stencil_inside)
from .normals import HitMap, incidence_cosines
from .replay import ReplayBuffer
from .sampling import SURFACE, Samples, approach, pick_rays, sample_rays, surface_band, valid_rays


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


def as_tensor(a, device: torch.device) -> torch.Tensor:
    """numpy or torch array -> float32 tensor on ``device``."""
    t = torch.from_numpy(np.asarray(a, dtype=np.float32)) if not isinstance(a, torch.Tensor) else a
    return t.to(device, torch.float32)


def spread(n: int, k: int, device=None) -> torch.Tensor:
    """Indices (min(n, k),) of k rows spread evenly over n, first and last included.

    The Hessian term's points are taken this way from the batch's near-surface samples, which
    are ordered [current scan | replay]: the first k would give the term only the newest scan
    during online training, and the map it already holds would go unregularised."""
    if n <= k:
        return torch.arange(n, device=device)
    return torch.linspace(0, n - 1, k, device=device).round().long()


def _grown(moment: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``moment``'s rows on top of zeros shaped like ``like`` (a feature matrix that grew)."""
    grown = torch.zeros_like(like)
    grown[: moment.shape[0]] = moment
    return grown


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
        self.optimizer = torch.optim.Adam([
            {"params": list(self.field.octree.features.parameters()), "weight_decay": 0.0},
            {"params": list(self.field.decoder.parameters()),
             "weight_decay": cfg.trainer.decoder_weight_decay},
        ], lr=cfg.trainer.learning_rate)
        sc = cfg.sampling
        self.hit_map = (HitMap(sc.normal_map_voxel, sc.max_range)
                        if sc.labels == "plane" and sc.normal_map_voxel > 0 else None)
        self.current: Samples | None = None
        self.stats = TrainStats()
        self.lock = threading.RLock()

    # ------------------------------------------------------------------ data
    def add_scan(self, points_world, origin) -> int:
        """Sample a posed scan, grow the octree over it, queue its samples. Returns the sample count.

        Args: points_world (N,3) hits in the world frame (m); origin (3,) sensor position (m).
        """
        pts = as_tensor(points_world, self.device)
        org = as_tensor(origin, self.device).reshape(3)
        sc = self.cfg.sampling
        rays = pick_rays(pts, org, sc, self.generator)
        incidence = None
        if sc.labels == "plane":  # normals from the whole scan and the hit map, for the drawn rays only
            pts_np, org_np = pts.cpu().numpy(), org.cpu().numpy()
            support = None if self.hit_map is None else self.hit_map.points
            incidence = as_tensor(incidence_cosines(
                pts_np, org_np, sc.normal_neighbors, sc.min_incidence_cos, rays.cpu().numpy(),
                support), self.device)
            if self.hit_map is not None:  # in-range hits only (not the vehicle's own returns)
                self.hit_map.add(pts_np[valid_rays(pts, org, sc).cpu().numpy()], org_np)
        samples = sample_rays(pts[rays], org, sc, self.generator, incidence)
        # the mesher's cells reach one grid step from the surface: their leaves must exist
        band = surface_band(pts, org, sc, self.field.octree.ray_step, self.cfg.mesher.resolution)
        surface = samples.points[samples.kind == SURFACE]
        depth = self.cfg.mesher.free_side_depth
        seen = approach(pts, org, sc, depth, self.field.octree.ray_step) if depth > 0 else None
        with self.lock:
            replaced = self.field.octree.allocate(torch.cat([band, surface]))
            self._carry_optimizer_state(replaced)
            self.field.octree.add_support(surface)
            if seen is not None:
                self.field.octree.add_seen(seen)
            samples = samples.select(self.field.octree.inside(samples.points))
            self.current = samples
            self.replay.add(samples)
            self.stats.scans += 1
            self.stats.scan_max = {}
        return len(samples)

    def _carry_optimizer_state(self, replaced: dict) -> None:
        """Point the optimiser at grown feature matrices, padding Adam's moments with zeros."""
        params = self.optimizer.param_groups[0]["params"]
        for old, new in replaced.values():
            params[[i for i, p in enumerate(params) if p is old][0]] = new
            state = self.optimizer.state.pop(old, None)
            if state:
                for key in ("exp_avg", "exp_avg_sq"):
                    state[key] = _grown(state[key], new)
                self.optimizer.state[new] = state

    def _parameters(self) -> list[torch.nn.Parameter]:
        return [p for group in self.optimizer.param_groups for p in group["params"]]

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict:
        """What besides the field a trainer needs to go on as this one would (for checkpoints):
        the replay buffer, Adam's moments (feature rows up to the octree's counts, not the spare
        capacity), the sample generator, torch's global generator (new feature rows are drawn
        from it; ``__init__`` seeds it) and the hit map's points. Plain tensors and arrays."""
        with self.lock:
            features, decoder = (group["params"] for group in self.optimizer.param_groups)
            rows = list(self.field.octree.counts) + [None] * len(decoder)  # feature rows in use
            adam = []
            for p, n in zip(features + decoder, rows):
                moments = self.optimizer.state.get(p)
                adam.append({key: value[:n].clone() if key != "step" else value.clone()
                             for key, value in moments.items()} if moments else None)
            return {"replay": self.replay.state(), "adam": adam,
                    "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
                    "hit_map": None if self.hit_map is None else self.hit_map.points.copy()}

    def load_state(self, state: dict) -> None:
        """Restore what :meth:`state` saved, into a trainer built on the saved field.

        Raises ValueError if the optimiser's parameters do not match the saved ones.
        """
        params = self._parameters()
        if len(state["adam"]) != len(params):
            raise ValueError(f"optimiser state for {len(state['adam'])} parameters, this field has {len(params)}")
        with self.lock:
            self.replay.load_state(state["replay"])
            for p, saved in zip(params, state["adam"]):
                if not saved:
                    continue
                moments = {"step": saved["step"].clone()}
                for key in ("exp_avg", "exp_avg_sq"):
                    value = saved[key].to(p.device)
                    if value.shape[0] > p.shape[0] or value.shape[1:] != p.shape[1:]:
                        raise ValueError(f"saved {key} of shape {tuple(value.shape)} does not fit a "
                                         f"parameter of shape {tuple(p.shape)}")
                    moments[key] = _grown(value, p)
                self.optimizer.state[p] = moments
            self.generator.set_state(state["generator"])
            torch.set_rng_state(state["torch_rng"])
            if self.hit_map is not None and state["hit_map"] is not None:
                self.hit_map.load(state["hit_map"])

    # ------------------------------------------------------------------ optimisation
    def _batch(self, replay_only: bool = False) -> Samples:
        b = self.cfg.trainer.batch_size
        cur = self.current
        if cur is None or len(cur) == 0:  # restored from a checkpoint, no scan since
            return self.replay.draw(b, self.generator)
        share = 1.0 if replay_only else self.cfg.trainer.replay_fraction
        n_replay = int(round(b * share)) if len(self.replay) else 0
        idx = torch.randint(len(cur), (b - n_replay,), generator=self.generator).to(self.device)
        return Samples.cat([cur.select(idx), self.replay.draw(n_replay, self.generator)])

    def losses(self, batch: Samples) -> dict[str, torch.Tensor]:
        """The weighted loss terms of one batch (keys bce, eikonal, hessian, total)."""
        lc = self.cfg.loss
        need_grad = lc.eikonal_weight > 0
        x = batch.points.detach().requires_grad_(need_grad)
        sdf, inside = self.field(x)
        terms = {"bce": lc.bce_weight * bce_loss(sdf[inside], batch.labels[inside], lc.sigmoid_scale)}
        near = inside & (batch.labels.abs() < lc.eikonal_band)
        if need_grad and near.any():
            terms["eikonal"] = lc.eikonal_weight * eikonal_loss(gradient(sdf, x)[near])
        if lc.hessian_mode != "off" and lc.hessian_weight > 0:
            xs = batch.points[near & (batch.kind == SURFACE)]
            if lc.fd_within_cell:
                xs = xs[stencil_in_one_cell(xs, self.field.octree.leaf_size, lc.fd_step)]
            else:
                xs = xs[stencil_inside(self.field.octree.inside, xs, lc.fd_step)]
            xs = xs[spread(xs.shape[0], lc.hessian_samples, xs.device)]
            if xs.shape[0]:
                terms["hessian"] = lc.hessian_weight * hessian_energy(
                    self.field.sdf, xs, lc.hessian_mode, lc.fd_step)
        terms["total"] = sum(terms.values())
        return terms

    def step(self, replay_only: bool = False) -> dict[str, float]:
        """One optimiser step on a mixed batch (or one drawn from the replay buffer alone);
        returns the loss terms as floats."""
        with self.lock:
            if (self.current is None or len(self.current) == 0) and len(self.replay) == 0:
                return {}
            t0 = time.perf_counter()
            terms = self.losses(self._batch(replay_only))
            self.optimizer.zero_grad(set_to_none=True)
            self._backward(terms)
            if self.cfg.trainer.max_grad_norm > 0:
                # Adam is scale-free: one spike of 1e10 would move every weight by ~3 lr and
                # swamp its second moments for ~1000 steps; clipping bounds the spike's weight
                self.stats.last_grad_norm = float(torch.nn.utils.clip_grad_norm_(
                    self._parameters(), self.cfg.trainer.max_grad_norm))
            self.optimizer.step()
            self.stats.steps += 1
            self.stats.train_seconds += time.perf_counter() - t0
            self.stats.last_losses = {k: float(v.detach()) for k, v in terms.items()}
            self.stats.record(self.stats.last_losses)
            return self.stats.last_losses

    def _backward(self, terms: dict[str, torch.Tensor]) -> None:
        """Gradients of the total loss into .grad, the Hessian term's share bounded.

        The biharmonic residual reaches the decoder's weights through fourth derivatives; its
        gradient there is a fifth to a third of the data terms' in steady state, and Adam follows
        it at full step size, so the decoder drifts until the residual grows, which grows the
        gradient (measured: BCE 0.53 -> 1e3 within two scans). Scaling the term's gradient to at
        most ``trainer.hessian_grad_ratio`` times the data terms' norm stopped that runaway. It
        bounds the term's norm, not Adam's per-coordinate steps, so weaker episodes still occur
        on long runs (README, known limits).
        """
        ratio = self.cfg.trainer.hessian_grad_ratio
        if "hessian" not in terms or ratio <= 0:
            terms["total"].backward()
            self.stats.hessian_grad_scale = 1.0
            return
        params = self._parameters()
        data = sum(v for k, v in terms.items() if k not in ("hessian", "total"))
        g_data = torch.autograd.grad(data, params, allow_unused=True)
        g_hess = torch.autograd.grad(terms["hessian"], params, allow_unused=True)
        n_data, n_hess = (torch.nn.utils.get_total_norm([g for g in grads if g is not None])
                          for grads in (g_data, g_hess))
        scale = float(torch.clamp(ratio * n_data / (n_hess + 1e-30), max=1.0))
        self.stats.hessian_grad_scale = scale
        for p, gd, gh in zip(params, g_data, g_hess):
            if gd is None and gh is None:
                continue
            g = torch.zeros_like(p) if gd is None else gd
            p.grad = g if gh is None else g + scale * gh

    def train_scan(self, points_world, origin, steps: int | None = None) -> dict[str, float]:
        """add_scan, then ``steps`` (default: trainer.steps_per_scan) optimiser steps."""
        self.add_scan(points_world, origin)
        losses = {}
        for _ in range(self.cfg.trainer.steps_per_scan if steps is None else steps):
            losses = self.step()
        return losses

    def consolidate(self, steps: int | None = None, progress=None) -> dict[str, float]:
        """Final steps over the whole map once the scans are in (offline mapping).

        While scans arrive, Adam runs at a constant learning rate and half of every batch comes from
        the newest scan, so the field keeps a step-to-step jitter and is tuned to the last place
        seen. These ``steps`` (default: trainer.final_steps) draw batches from the replay buffer
        alone and decay the learning rate by a cosine to ``final_lr_factor`` of its value, which
        averages that jitter out; the learning rate is restored afterwards, so mapping can go on.
        ``progress``, if given, wraps the step range (e.g. tqdm). ``stats.scan_max`` then holds
        the final steps' maxima, as it holds a scan's. Returns the last step's losses.
        """
        steps = self.cfg.trainer.final_steps if steps is None else steps
        lr0, end = self.cfg.trainer.learning_rate, self.cfg.trainer.final_lr_factor
        losses: dict[str, float] = {}
        with self.lock:
            self.stats.scan_max = {}
        try:
            for i in (progress or iter)(range(steps)):
                cosine = 0.5 * (1.0 + math.cos(math.pi * i / max(1, steps - 1)))
                for group in self.optimizer.param_groups:
                    group["lr"] = lr0 * (end + (1.0 - end) * cosine)
                losses = self.step(replay_only=True)
        finally:
            for group in self.optimizer.param_groups:
                group["lr"] = lr0
        return losses

    # ------------------------------------------------------------------ outputs
    def snapshot(self) -> NeuralSDF:
        """A frozen copy of the current field (consistent: taken between two steps)."""
        with self.lock:
            return self.field.frozen_copy()

    def memory_bytes(self) -> int:
        return self.field.octree.memory_bytes() + self.replay.memory_bytes()

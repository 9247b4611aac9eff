"""The neural signed distance field: feature octree + decoder, u(x) in metres.

Sign convention (the one place it is stated): u > 0 in front of the surface, on the sensor's side
(free space), u < 0 behind it; the surface is u = 0.
"""
from __future__ import annotations

import torch
from torch import nn

from .config import DecoderConfig, OctreeConfig
from .decoder import make_decoder
from .octree import FeatureOctree, Lookup
from .runtime import denormals_flushed


class NeuralSDF(nn.Module):
    def __init__(self, octree_cfg: OctreeConfig, decoder_cfg: DecoderConfig,
                 device: torch.device | str = "cpu"):
        super().__init__()
        self.octree = FeatureOctree(octree_cfg, device)
        self.decoder = make_decoder(decoder_cfg, octree_cfg.levels, octree_cfg.feature_dim).to(device)
        self.decoder_cfg = decoder_cfg
        self.device_ = torch.device(device)

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N,3) metres -> (sdf (N,) metres, inside (N,) bool). Outside points' sdf is meaningless."""
        feats, inside = self.octree.interpolate(points)
        return self.decoder(feats), inside

    def derivatives(self, lookup: Lookup, corner_features: list[torch.Tensor] | None = None,
                    order: int = 1, rows: int | None = None):
        """The field at looked-up points with its spatial derivatives, by forward mode (``jets``).

        Args: lookup of N points (``octree.locate``); corner_features: per level (N,K,H), default
        the octree's own (pass a gathered subset to train only the rows used); order 1: the
        gradient, 2: also the Laplacian, of the first ``rows`` points (default all N).
        Returns sdf (N,) m, gradient (M,3), Laplacian (M,) 1/m (None below ``order``).
        """
        feats = self.octree.corner_features(lookup) if corner_features is None else corner_features
        u = self.decoder.forward_jet(self.octree.interpolate_jets(lookup, feats, order, rows))
        grad = u.d1[..., 0].T if order >= 1 else None
        lap = u.d2[..., 0].sum(dim=0) if order >= 2 else None
        return u.value[:, 0], grad, lap

    def evaluate(self, points: torch.Tensor, lookup: Lookup, corner_features: list[torch.Tensor]
                 ) -> torch.Tensor:
        """(N,) sdf at ``points`` (N,3) looked up in ``lookup``, from given per-level corner
        features (N,K,H), differentiable in the points (for nested reverse-mode derivatives)."""
        levels = []
        for level, feats in enumerate(corner_features):
            frac = points / self.octree.node_size(level)
            frac = frac - torch.floor(frac.detach())
            w = self.octree.weights(frac, level)[0]
            levels.append(torch.einsum("nc,nch->nh", w, feats))
        return self.decoder(torch.stack(levels, dim=1))

    def sdf(self, points: torch.Tensor) -> torch.Tensor:
        """(N,3) -> (N,) signed distance only (the form the losses differentiate)."""
        return self(points)[0]

    @torch.no_grad()
    def query(self, points: torch.Tensor, chunk: int = 262144) -> tuple[torch.Tensor, torch.Tensor]:
        """Gradient-free evaluation of any number of points in chunks of bounded memory.

        Returns sdf (N,) metres, NaN outside the mapped region, and inside (N,) bool. The decoder
        only runs on inside points.
        """
        points = points.to(self.device_, torch.float32)
        inside = self.octree.inside(points)
        sdf = torch.full((points.shape[0],), float("nan"), device=self.device_)
        idx = torch.nonzero(inside).flatten()
        with denormals_flushed():
            for start in range(0, idx.numel(), chunk):
                part = idx[start:start + chunk]
                sdf[part] = self(points[part])[0]
        return sdf, inside

    def frozen_copy(self, lo=None, hi=None) -> "NeuralSDF":
        """An independent copy without gradients, for meshing while training goes on; with a box
        [lo, hi] (3,) m, of the leaves overlapping it only (``FeatureOctree.part``)."""
        twin = NeuralSDF(self.octree.cfg, self.decoder_cfg, self.device_)
        twin.octree = self.octree.copy() if lo is None else self.octree.part(lo, hi)
        twin.decoder.load_state_dict(self.decoder.state_dict())
        return twin.requires_grad_(False)

    def state(self) -> dict:
        return {"octree": self.octree.state(), "decoder": self.decoder.state_dict(),
                "decoder_cfg": self.decoder_cfg.__dict__.copy()}

    @classmethod
    def from_state(cls, state: dict, device: torch.device | str = "cpu") -> "NeuralSDF":
        tree = FeatureOctree.from_state(state["octree"], device)
        field = cls(tree.cfg, DecoderConfig(**state["decoder_cfg"]), device)
        field.octree = tree
        field.decoder.load_state_dict(state["decoder"])
        return field

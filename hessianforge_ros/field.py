"""The neural signed distance field: feature octree + decoder, u(x) in metres.

Sign convention (the one place it is stated): u > 0 in front of the surface, on the sensor's side
(free space), u < 0 behind it; the surface is u = 0.
"""
from __future__ import annotations

import torch
from torch import nn

from .config import DecoderConfig, OctreeConfig
from .decoder import make_decoder
from .octree import FeatureOctree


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
        for start in range(0, idx.numel(), chunk):
            part = idx[start:start + chunk]
            sdf[part] = self(points[part])[0]
        return sdf, inside

    def frozen_copy(self) -> "NeuralSDF":
        """An independent copy without gradients, for meshing while training goes on."""
        twin = NeuralSDF.from_state(self.state(), self.device_)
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

"""Decoders from interpolated octree features to a signed distance (m).

``VCycleDecoder`` follows the paper's multigrid V-cycle: a downward (restriction) pass from the
finest level to the coarsest, then an upward (prolongation) pass back, one MLP per level and pass
(2L MLPs). With f_l (N,H) the level-l features and d, u the messages (N,C):

    down:  d_0 = D_0(f_0),                 d_l = D_l([f_l, d_{l-1}])       l = 1..L-1
    up:    u_{L-1} = U_{L-1}(d_{L-1}),     u_l = U_l([d_l, u_{l+1}])       l = L-2..0
    sdf = u_0 (U_0 outputs one value)

Work per point is O(L) MLP evaluations over each level's fixed 8-corner neighbourhood (already
reduced by trilinear interpolation). ``PlainDecoder`` is the SHINE-style ablation: one MLP on the
sum of the level features.

Activations are smooth (the Hessian loss needs non-zero second and fourth derivatives; ReLU has none).
Both decoders run on :class:`~hessianforge_ros.jets.Jet` inputs, which carry derivatives along x, y,
z through the layers (forward mode) for the Eikonal and Laplacian terms; plain tensors go the same way.
"""
from __future__ import annotations

import torch
from torch import nn

from .config import DecoderConfig
from .jets import Jet


def _activation(cfg: DecoderConfig) -> nn.Module:
    if cfg.activation == "softplus":
        return nn.Softplus(beta=cfg.softplus_beta)
    return {"silu": nn.SiLU, "tanh": nn.Tanh}[cfg.activation]()


def mlp(cfg: DecoderConfig, n_in: int, n_out: int) -> nn.Sequential:
    """``n_in`` -> hidden_layers x hidden_dim (smooth activation) -> ``n_out`` (linear)."""
    layers: list[nn.Module] = []
    width = n_in
    for _ in range(cfg.hidden_layers):
        layers += [nn.Linear(width, cfg.hidden_dim), _activation(cfg)]
        width = cfg.hidden_dim
    layers.append(nn.Linear(width, n_out))
    for layer in layers:
        if isinstance(layer, nn.Linear):
            # variance-preserving init: messages from the coarse levels pass through up to 2L-1
            # MLPs on their way to the output and would fade away under torch's default init
            nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
            nn.init.zeros_(layer.bias)
    return nn.Sequential(*layers)


class _Decoder(nn.Module):
    """(N,L,H) level features -> (N,) signed distance, by way of :meth:`forward_jet`."""

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.forward_jet([Jet(features[:, l]) for l in range(features.shape[1])]).value[:, 0]

    def forward_jet(self, levels: list[Jet]) -> Jet:
        """Per-level feature jets (H wide) -> the signed distance's jet (1 wide)."""
        raise NotImplementedError


class VCycleDecoder(_Decoder):
    """(N,L,H) level features -> (N,) signed distance; 2L MLPs."""

    def __init__(self, cfg: DecoderConfig, levels: int, feature_dim: int):
        super().__init__()
        c = cfg.latent_dim
        self.levels = levels
        self.down = nn.ModuleList(
            [mlp(cfg, feature_dim + (c if l else 0), c) for l in range(levels)])
        self.up = nn.ModuleList(
            [mlp(cfg, c + (c if l < levels - 1 else 0), 1 if l == 0 else c) for l in range(levels)])

    def forward_jet(self, levels: list[Jet]) -> Jet:
        d = []
        for l in range(self.levels):
            x = levels[l] if l == 0 else Jet.cat([levels[l], d[-1]])
            d.append(x.through(self.down[l]))
        u = d[-1].through(self.up[-1])
        for l in range(self.levels - 2, -1, -1):
            u = Jet.cat([d[l], u]).through(self.up[l])
        return u


class PlainDecoder(_Decoder):
    """(N,L,H) -> (N,): one MLP on the features summed over levels (the ablation baseline)."""

    def __init__(self, cfg: DecoderConfig, levels: int, feature_dim: int):
        super().__init__()
        self.net = mlp(cfg, feature_dim, 1)

    def forward_jet(self, levels: list[Jet]) -> Jet:
        total = levels[0]
        for jet in levels[1:]:
            total = total + jet
        return total.through(self.net)


def make_decoder(cfg: DecoderConfig, levels: int, feature_dim: int) -> nn.Module:
    cls = VCycleDecoder if cfg.kind == "vcycle" else PlainDecoder
    return cls(cfg, levels, feature_dim)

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
"""
from __future__ import annotations

from torch import nn
import torch

from .config import DecoderConfig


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


class VCycleDecoder(nn.Module):
    """(N,L,H) level features -> (N,) signed distance; 2L MLPs."""

    def __init__(self, cfg: DecoderConfig, levels: int, feature_dim: int):
        super().__init__()
        c = cfg.latent_dim
        self.levels = levels
        self.down = nn.ModuleList(
            [mlp(cfg, feature_dim + (c if l else 0), c) for l in range(levels)])
        self.up = nn.ModuleList(
            [mlp(cfg, c + (c if l < levels - 1 else 0), 1 if l == 0 else c) for l in range(levels)])

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        d = []
        for l in range(self.levels):
            x = features[:, l] if l == 0 else torch.cat([features[:, l], d[-1]], dim=-1)
            d.append(self.down[l](x))
        u = self.up[-1](d[-1])
        for l in range(self.levels - 2, -1, -1):
            u = self.up[l](torch.cat([d[l], u], dim=-1))
        return u[:, 0]


class PlainDecoder(nn.Module):
    """(N,L,H) -> (N,): one MLP on the features summed over levels (the ablation baseline)."""

    def __init__(self, cfg: DecoderConfig, levels: int, feature_dim: int):
        super().__init__()
        self.net = mlp(cfg, feature_dim, 1)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features.sum(dim=1))[:, 0]


def make_decoder(cfg: DecoderConfig, levels: int, feature_dim: int) -> nn.Module:
    cls = VCycleDecoder if cfg.kind == "vcycle" else PlainDecoder
    return cls(cfg, levels, feature_dim)

"""Forward-mode (Taylor) derivatives through the decoder: values with their first and pure second
derivatives along the three axes, for the Laplacian of the field without nested backward passes.

A :class:`Jet` holds a batch of N values (N,D) and, for its first M rows, their derivatives along K
directions (here x, y, z): first (K,M,D) and pure second (K,M,D), d^2/dt^2 along each direction.
Through a linear layer every part is multiplied by the weights (the bias reaches the values
only); through an elementwise function g:

    y = g(z),   y' = g'(z) z',   y'' = g'(z) z'' + g''(z) z'^2

so the Laplacian of the network's output is the sum of its pure second derivatives along x, y, z
(mixed derivatives are never needed). Everything stays an ordinary autograd graph: a loss on the
Laplacian needs one first-order backward pass to reach the parameters, where reverse mode needs a
backward pass through three nested ones. A second derivative that is zero (a trilinear input) is
carried as None and costs nothing until a nonlinearity makes it non-zero.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class Jet:
    """Values (N,D); first and pure second derivatives (K,M,D) of the first M rows, or None."""

    def __init__(self, value: torch.Tensor, d1: torch.Tensor | None = None,
                 d2: torch.Tensor | None = None, order: int | None = None):
        self.value, self.d1, self.d2 = value, d1, d2
        self.order = order if order is not None else (0 if d1 is None else 1 if d2 is None else 2)

    @property
    def rows(self) -> int:
        """M, the rows that carry derivatives."""
        return 0 if self.d1 is None else self.d1.shape[1]

    def linear(self, layer: nn.Linear) -> "Jet":
        w = layer.weight.T
        value = torch.addmm(layer.bias, self.value, w) if layer.bias is not None else self.value @ w
        return Jet(value, None if self.d1 is None else self.d1 @ w,
                   None if self.d2 is None else self.d2 @ w, self.order)

    def map(self, g: torch.Tensor, g1: torch.Tensor | None, g2: torch.Tensor | None) -> "Jet":
        """Through an elementwise function with values ``g`` (N,D) and derivatives g', g'' at the
        first M rows (M,D)."""
        if self.order == 0:
            return Jet(g, order=0)
        d1 = g1 * self.d1
        if self.order == 1:
            return Jet(g, d1, order=1)
        d2 = g2 * self.d1 * self.d1
        if self.d2 is not None:
            d2 = d2 + g1 * self.d2
        return Jet(g, d1, d2, order=2)

    def activation(self, module: nn.Module) -> "Jet":
        z = self.value
        if self.order == 0:
            return Jet(module(z), order=0)
        zm = z[: self.rows]
        second = self.order == 2
        if isinstance(module, nn.Softplus):
            s = torch.sigmoid(module.beta * zm)
            return self.map(F.softplus(z, module.beta, module.threshold), s,
                            module.beta * s * (1.0 - s) if second else None)
        if isinstance(module, nn.SiLU):
            s = torch.sigmoid(zm)
            return self.map(F.silu(z), s * (1.0 + zm * (1.0 - s)),
                            s * (1.0 - s) * (2.0 + zm * (1.0 - 2.0 * s)) if second else None)
        if isinstance(module, nn.Tanh):
            t = torch.tanh(zm)
            return self.map(torch.tanh(z), 1.0 - t * t, -2.0 * t * (1.0 - t * t) if second else None)
        raise TypeError(f"no jet rule for {type(module).__name__}")

    def through(self, net: nn.Sequential) -> "Jet":
        """Through a stack of Linear layers and activations."""
        jet = self
        for layer in net:
            jet = jet.linear(layer) if isinstance(layer, nn.Linear) else jet.activation(layer)
        return jet

    @staticmethod
    def cat(jets: list["Jet"]) -> "Jet":
        """Concatenate along the feature dimension (jets of one batch layout)."""
        order = max(j.order for j in jets)

        def part(name):
            parts = [getattr(j, name) for j in jets]
            if all(p is None for p in parts):
                return None
            ref = next(p for p in parts if p is not None)
            return torch.cat([p if p is not None else ref.new_zeros(*ref.shape[:-1], getattr(j, "value").shape[-1])
                              for p, j in zip(parts, jets)], dim=-1)
        return Jet(torch.cat([j.value for j in jets], dim=-1), part("d1"), part("d2"), order)

    def __add__(self, other: "Jet") -> "Jet":
        def add(a, b):
            return b if a is None else a if b is None else a + b
        return Jet(self.value + other.value, add(self.d1, other.d1), add(self.d2, other.d2),
                   max(self.order, other.order))

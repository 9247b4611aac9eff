"""Training losses, in metric units: occupancy BCE, Eikonal, and the biharmonic (Hessian) energy.

Default weights (``LossConfig``) and why:
* lambda1 = 1 (BCE): the data term; sigmoid(u / 0.05 m) saturates 0.15 m from the surface, so far
  free-space labels (clipped projective distances) cannot bias the zero level set.
* lambda2 = 0.1 (Eikonal): |grad u| = 1 near the surface keeps u a metric distance (so meshing at
  u = 0 and the Hessian term see a proper SDF) without fighting the BCE fit.
* lambda3 = 1e-6 (biharmonic): |lap^2 u| has units 1/m^3; surface noise of amplitude a and
  wavelength w gives about a*(2*pi/w)^4, i.e. ~10^3 for 2 cm noise at 0.4 m, so the squared
  residual is ~10^6 where the field is rough: 1e-6 brings it to the BCE's order of magnitude there
  and leaves smooth regions (planes: lap u = 0; spheres: lap u = 2/r is harmonic) unpenalised.

The biharmonic operator lap^2 u = sum_ij d^4 u / dx_i^2 dx_j^2 is computed two ways:
* ``hybrid`` (the paper's): lap u by autograd (second order), then a central finite-difference
  Laplacian of lap u in space with metric step h: sum_i (L(x+h e_i) - 2 L(x) + L(x-h e_i)) / h^2.
* ``autograd`` (reference): autograd applied twice more to lap u, for tests and cost comparison.

What the term can see (measured: docs/experiment_log.md): features interpolated trilinearly are harmonic
inside every cell (linear in each coordinate, so d^2 f / dx_i^2 = 0), and the autograd Laplacian of
u = g(f(x)) is sum_i (df/dx_i)^T g''(f) (df/dx_i), g'' the decoder's Hessian. It reads the decoder's curvature, not the corner-to-corner
feature variation that makes the zero set bumpy (that roughness sits in gradient jumps on cell
faces, which pointwise autograd never evaluates). Lowering the energy therefore means straightening
the decoder or shrinking |df/dx|, i.e. flattening the field, which is what large weights do.
A 25-point finite-difference biharmonic of u across cells does see the bumps, but measured worse
still on the street (it also constrains the free field 0.2 m off the surface).
"""
from __future__ import annotations

from typing import Callable

import torch
import torch.nn.functional as F

Field = Callable[[torch.Tensor], torch.Tensor]  # (N,3) metres -> (N,) metres

AXES = torch.eye(3)


def bce_loss(pred: torch.Tensor, label: torch.Tensor, sigma: float) -> torch.Tensor:
    """BCE between sigmoid(pred / sigma) and sigmoid(label / sigma); pred, label (N,) metres."""
    return F.binary_cross_entropy_with_logits(pred / sigma, torch.sigmoid(label / sigma))


def gradient(u: torch.Tensor, x: torch.Tensor, create_graph: bool = True) -> torch.Tensor:
    """du/dx (N,3) of a per-point field u (N,) at x (N,3) (x.requires_grad must be True)."""
    return torch.autograd.grad(u.sum(), x, create_graph=create_graph)[0]


def eikonal_loss(grad: torch.Tensor) -> torch.Tensor:
    """mean (|grad u| - 1)^2 over (N,3) gradients."""
    return ((torch.linalg.norm(grad, dim=-1) - 1.0) ** 2).mean()


def laplacian(field: Field, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """u (N,) and lap u (N,) 1/m at x (N,3), by autograd, differentiable (create_graph)."""
    x = x if x.requires_grad else x.detach().requires_grad_(True)
    u = field(x)
    return u, _divergence(gradient(u, x), x)


def _divergence(vec: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """sum_i d vec_i / d x_i (N,) for a per-point vector field vec (N,3) of x (N,3)."""
    return sum(torch.autograd.grad(vec[:, i].sum(), x, create_graph=True)[0][:, i] for i in range(3))


def stencil_points(x: torch.Tensor, h: float) -> torch.Tensor:
    """(7N,3) the 7-point stencils {x, x + h e_i, x - h e_i} of x (N,3), in that block order."""
    offsets = torch.cat([torch.zeros(1, 3), AXES * h, -AXES * h]).to(x)  # (7,3)
    return (x.detach()[None, :, :] + offsets[:, None, :]).reshape(-1, 3)


def fd_laplacian(values: torch.Tensor, h: float) -> torch.Tensor:
    """(N,) central-difference Laplacian from values (7N,) at :func:`stencil_points`."""
    v = values.reshape(7, -1)
    return (v[1:4] + v[4:7] - 2.0 * v[0]).sum(dim=0) / (h * h)


def biharmonic(field: Field, x: torch.Tensor, mode: str = "hybrid", h: float = 0.05) -> torch.Tensor:
    """lap^2 u (N,) in 1/m^3 at x (N,3); differentiable w.r.t. the field's parameters.

    ``hybrid``: lap u by autograd on the 7-point stencil {x, x +- h e_i}, then its finite-difference
    Laplacian. ``autograd``: the Laplacian of lap u by autograd (fourth order). (The trainer takes
    lap u of its neural field by forward mode instead, the same values: ``NeuralSDF.derivatives``.)
    """
    if mode == "autograd":
        xg = x.detach().requires_grad_(True)
        _, lap = laplacian(field, xg)
        return _divergence(gradient(lap, xg), xg)
    if mode != "hybrid":
        raise ValueError(f"unknown biharmonic mode {mode!r} (hybrid or autograd)")
    _, lap = laplacian(field, stencil_points(x, h))
    return fd_laplacian(lap, h)


def stencil_inside(inside: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, h: float) -> torch.Tensor:
    """(N,) bool: every point of x's 7-point stencil (step h) lies in the mapped region."""
    return inside(stencil_points(x, h)).reshape(7, -1).all(dim=0)


def stencil_in_one_cell(x: torch.Tensor, cell: float, h: float) -> torch.Tensor:
    """(N,) bool: x's stencil (step h) stays inside one grid cell of edge ``cell`` (and so inside one
    cell of every coarser, aligned level). There the field is smooth and the finite difference
    converges to the true biharmonic; across cell faces trilinear features make lap u jump, and the
    difference quotient jump/h^2 would dominate the energy (minimised by flattening the whole field)."""
    frac = torch.remainder(x.detach() / cell, 1.0) * cell
    return ((frac > h) & (frac < cell - h)).all(dim=-1)


def hessian_energy(field: Field, x: torch.Tensor, mode: str, h: float) -> torch.Tensor:
    """mean (lap^2 u)^2 over the points x (N,3): the L2 Hessian energy as a biharmonic residual."""
    return (biharmonic(field, x, mode, h) ** 2).mean()

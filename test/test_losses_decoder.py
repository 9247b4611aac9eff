"""Biharmonic operator (hybrid vs autograd vs analytic), BCE/Eikonal, decoder structure."""

import pytest
import torch

from hessianforge_ros import morton
from hessianforge_ros.config import DecoderConfig, OctreeConfig
from hessianforge_ros.decoder import PlainDecoder, VCycleDecoder, make_decoder
from hessianforge_ros.field import NeuralSDF
from hessianforge_ros.losses import (bce_loss, biharmonic, eikonal_loss, gradient, hessian_energy,
                                     laplacian)


def poly(x):
    # lap^2 = 24 (x^4) + 8 (x^2 y^2) + 0 (z^3) + 24 (z^4 / ... ) -> analytic below
    return x[:, 0] ** 4 + x[:, 0] ** 2 * x[:, 1] ** 2 + x[:, 2] ** 3 + 0.5 * x[:, 1] ** 2 * x[:, 2] ** 2


POLY_BILAP = 24.0 + 8.0 + 0.5 * 8.0


def test_biharmonic_hybrid_and_autograd_match_the_analytic_value_on_a_polynomial():
    x = torch.rand(64, 3, dtype=torch.float64) * 2 - 1
    hybrid = biharmonic(poly, x, "hybrid", h=0.05)
    full = biharmonic(poly, x, "autograd")
    # lap u is quadratic here, so the central difference is exact up to rounding
    assert torch.allclose(full, torch.full_like(full, POLY_BILAP), atol=1e-8)
    assert torch.allclose(hybrid, torch.full_like(hybrid, POLY_BILAP), atol=1e-6)


def test_hybrid_biharmonic_is_blind_to_trilinear_roughness():
    # A field of interpolated features through a linear map is piecewise trilinear, hence harmonic
    # inside every cell: however rough its corner values, autograd's Laplacian and so the hybrid
    # biharmonic read zero (the limitation losses.py documents). A rough field built the same way
    # must still be rough, or the test proves nothing: its values at cell centres deviate from the
    # plane by the noise.
    torch.manual_seed(1)
    tree = NeuralSDF(OctreeConfig(leaf_size=0.5, levels=1, feature_dim=1),
                     DecoderConfig(kind="plain", hidden_dim=4)).double().octree
    tree.allocate((torch.rand(2000, 3) * 4).float())
    table = tree.corners[0]
    corners = torch.empty(tree.counts[0], 3, dtype=torch.float64)
    corners[table.values] = morton.decode(table.keys).double() * tree.leaf_size
    noise = 0.05 * torch.randn(len(corners), dtype=torch.float64)
    tree.features[0].data = (corners[:, 2] - 2.0 + noise)[:, None]
    u = lambda x: tree.interpolate(x)[0][:, 0, 0]
    x = torch.rand(64, 3, dtype=torch.float64) * 2 + 1
    assert biharmonic(u, x, "hybrid", h=0.2).detach().abs().max() < 1e-8
    centres = (torch.floor(x / 0.5) + 0.5) * 0.5
    assert (u(centres).detach() - (centres[:, 2] - 2.0)).abs().mean() > 0.01


def test_biharmonic_hybrid_agrees_with_autograd_on_a_network_field():
    torch.manual_seed(0)
    cfg = DecoderConfig(hidden_dim=32, latent_dim=8)
    field = NeuralSDF(OctreeConfig(leaf_size=0.5, levels=2, feature_dim=4, feature_init_std=0.3), cfg)
    field = field.double()
    pts = torch.rand(400, 3, dtype=torch.float64) * 4
    field.octree.allocate(pts.float())
    for p in field.octree.features:  # allocate() writes float32; keep the field in float64
        p.data = p.data.double()
    # Trilinear features are only C0 across cell faces, where lap u jumps; autograd sees only the
    # inside of a cell, the finite difference sees the jump. Compare where the widest stencil stays
    # inside one cell at every level: there the central difference must converge to autograd.
    frac = torch.remainder(pts / 0.5, 1.0)
    x = pts[((frac > 0.2) & (frac < 0.8)).all(dim=1)][:32]
    assert len(x) >= 8
    full = biharmonic(field.sdf, x, "autograd").detach()
    rel = []
    for h in (0.04, 0.02, 0.01):
        hyb = biharmonic(field.sdf, x, "hybrid", h=h).detach()
        rel.append(float((hyb - full).norm() / full.norm()))
    assert rel[2] < rel[1] < rel[0], rel
    assert rel[2] < 0.02, rel


def test_laplacian_of_a_sphere_sdf_is_two_over_r():
    c = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    f = lambda x: torch.linalg.norm(x - c, dim=-1) - 1.0
    x = c + torch.tensor([[2.0, 0.0, 0.0], [0.0, 3.0, 0.0]], dtype=torch.float64)
    _, lap = laplacian(f, x)
    assert torch.allclose(lap, torch.tensor([1.0, 2.0 / 3.0], dtype=torch.float64))
    # 2/r is harmonic: the biharmonic residual of a sphere SDF vanishes away from its centre
    assert biharmonic(f, x, "autograd").abs().max() < 1e-9
    assert hessian_energy(f, x, "hybrid", 0.01) < 1e-6


def test_bce_and_eikonal_values():
    pred = torch.tensor([0.0, 0.1]); label = torch.tensor([0.0, 0.1])
    target = torch.sigmoid(label / 0.05)
    expected = -(target * torch.log(target) + (1 - target) * torch.log(1 - target)).mean()
    assert torch.isclose(bce_loss(pred, label, 0.05), expected, atol=1e-6)
    x = torch.rand(10, 3, requires_grad=True)
    u = 2.0 * x[:, 0]
    assert torch.isclose(eikonal_loss(gradient(u, x)), torch.tensor(1.0))


def test_unknown_biharmonic_mode_is_an_error():
    with pytest.raises(ValueError, match="unknown biharmonic mode"):
        biharmonic(poly, torch.rand(2, 3), "fd")


@pytest.mark.parametrize("levels,dim", [(1, 8), (3, 8), (3, 5), (4, 16)])
def test_vcycle_has_2l_mlps_of_the_configured_width(levels, dim):
    cfg = DecoderConfig(hidden_dim=128, hidden_layers=2, latent_dim=16)
    dec = make_decoder(cfg, levels, dim)
    assert isinstance(dec, VCycleDecoder)
    mlps = list(dec.down) + list(dec.up)
    assert len(mlps) == 2 * levels
    for m in mlps:
        linears = [l for l in m if isinstance(l, torch.nn.Linear)]
        assert len(linears) == 3 and [l.out_features for l in linears[:2]] == [128, 128]
    assert dec.down[0][0].in_features == dim
    out = dec(torch.randn(7, levels, dim))
    assert out.shape == (7,)


def test_plain_decoder_for_the_ablation():
    dec = make_decoder(DecoderConfig(kind="plain", hidden_dim=64), 3, 8)
    assert isinstance(dec, PlainDecoder)
    assert dec(torch.randn(5, 3, 8)).shape == (5,)


def test_vcycle_output_depends_on_every_level():
    torch.manual_seed(0)
    dec = make_decoder(DecoderConfig(hidden_dim=32, latent_dim=8), 3, 8)
    f = torch.randn(200, 3, 8) * 0.1
    base = dec(f)
    effect = []
    for level in range(3):
        g = f.clone(); g[:, level] += 0.1
        effect.append(float((dec(g) - base).abs().mean().detach()))
    # coarse levels reach the output through more MLPs: their influence must not vanish at init
    assert min(effect[1:]) > 0.05 * effect[0], effect

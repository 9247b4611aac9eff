"""Corner interpolation (octree.interpolation): forward-mode derivatives against autograd, and how
smooth each kind is across node faces."""

import pytest
import torch

from hessianforge_ros.config import DecoderConfig, OctreeConfig
from hessianforge_ros.field import NeuralSDF
from hessianforge_ros.losses import gradient, laplacian

KINDS = ["trilinear", "smoothstep", "smootherstep"]


def random_field(kind: str, levels: int = 2) -> NeuralSDF:
    """A float64 field of random features over [0, 4)^3 m, leaves of 0.5 m."""
    torch.manual_seed(0)
    field = NeuralSDF(OctreeConfig(leaf_size=0.5, levels=levels, feature_dim=4, feature_init_std=0.3,
                                   interpolation=kind),
                      DecoderConfig(hidden_dim=16, latent_dim=8)).double()
    field.octree.allocate((torch.rand(4000, 3) * 4).float())
    for p in field.octree.features:  # allocate() writes float32
        p.data = p.data.double()
    return field


@pytest.mark.parametrize("kind", KINDS)
def test_forward_mode_derivatives_match_autograd(kind):
    field = random_field(kind)
    x = torch.rand(200, 3, dtype=torch.float64) * 3 + 0.5
    u, grad, lap = field.derivatives(field.octree.locate(x), order=2)
    xg = x.clone().requires_grad_(True)
    u_ref, lap_ref = laplacian(field.sdf, xg)
    grad_ref = gradient(field.sdf(xg), xg)
    assert torch.allclose(u, u_ref, atol=1e-10)
    assert torch.allclose(grad, grad_ref, atol=1e-8)
    assert torch.allclose(lap, lap_ref, atol=1e-6 * float(lap_ref.detach().abs().max()))
    # a trilinear field's features are harmonic in each cell; the eased ones are not, so their
    # Laplacian reads the corner values as well as the decoder's curvature
    assert lap_ref.detach().abs().max() > 0
    assert kind == "trilinear" or lap_ref.detach().abs().mean() > 1e-3


def laplacian_jump(kind: str) -> tuple[float, float]:
    """Largest |lap u| step across the leaf faces x = 1, 1.5, 2, 2.5 m (1e-6 m either side) and the
    largest |lap u| itself, over 50 points on each face."""
    field = random_field(kind, levels=1)
    torch.manual_seed(1)
    yz = torch.rand(50, 2, dtype=torch.float64) * 3 + 0.5
    jumps, sizes = [], []
    for face in (1.0, 1.5, 2.0, 2.5):
        sides = [torch.cat([torch.full((50, 1), face + d, dtype=torch.float64), yz], dim=1)
                 for d in (-1e-6, 1e-6)]
        with torch.no_grad():
            left, right = (field.derivatives(field.octree.locate(p), order=2)[2] for p in sides)
        jumps.append(float((left - right).abs().max()))
        sizes.append(float(torch.maximum(left.abs(), right.abs()).max()))
    return max(jumps), max(sizes)


def test_only_smootherstep_keeps_the_laplacian_continuous_across_faces():
    for kind in ("trilinear", "smoothstep"):
        jump, size = laplacian_jump(kind)
        assert jump > 0.05 * size, (kind, jump, size)
    jump, size = laplacian_jump("smootherstep")
    assert size > 0 and jump < 1e-3 * size, (jump, size)

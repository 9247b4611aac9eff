"""Corner interpolation (octree.interpolation): forward-mode derivatives against autograd, how
smooth each kind is across node faces, which reproduce a linear field, and the wider B-spline
lattices through a checkpoint."""

import pytest
import torch

from hessianforge_ros import morton
from hessianforge_ros.config import DecoderConfig, OctreeConfig
from hessianforge_ros.field import NeuralSDF
from hessianforge_ros.losses import gradient, laplacian
from hessianforge_ros.interpolation import AXIS_OFFSETS

KINDS = ["trilinear", "smoothstep", "smootherstep", "bspline2", "bspline3"]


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


def test_only_the_c2_kinds_keep_the_laplacian_continuous_across_faces():
    for kind in ("trilinear", "smoothstep", "bspline2"):
        jump, size = laplacian_jump(kind)
        assert jump > 0.05 * size, (kind, jump, size)
    for kind in ("smootherstep", "bspline3"):
        jump, size = laplacian_jump(kind)
        assert size > 0 and jump < 1e-3 * size, (kind, jump, size)


def lattice_positions(field: NeuralSDF, level: int) -> torch.Tensor:
    """(C,3) float64 m: where each feature row's lattice point lies (corners; centres for bspline2)."""
    octree = field.octree
    table = octree.corners[level]
    ijk = torch.zeros(octree.counts[level], 3, dtype=torch.int64)
    ijk[table.values] = morton.decode(table.keys)
    shift = 0.5 if octree.cfg.interpolation == "bspline2" else 0.0
    return (ijk.double() + shift) * octree.node_size(level)


@pytest.mark.parametrize("kind", KINDS)
def test_which_kinds_reproduce_a_linear_field_across_faces(kind):
    # features that are a linear function of where their lattice point lies: trilinear weights and
    # the B-splines give that linear function back everywhere; the eased weights flatten it at
    # every node face (zero slope there), the flaw measured in docs/smoothness_prior.md
    field = random_field(kind)
    slope = torch.tensor([0.3, -0.7, 1.1], dtype=torch.float64)
    for level, p in enumerate(field.octree.features):
        p.data[: field.octree.counts[level]] = (lattice_positions(field, level) @ slope)[:, None].expand(-1, 4)
    torch.manual_seed(2)
    x = torch.rand(300, 3, dtype=torch.float64) * 3 + 0.5
    x[:100, 0] = 1.5  # on a leaf face
    feats, inside = field.octree.interpolate(x)
    assert inside.all()
    error = (feats[..., 0] - (x @ slope)[:, None]).abs().max()
    if kind in ("smoothstep", "smootherstep"):
        assert error > 0.01, (kind, error)
    else:
        assert error < 1e-9, (kind, error)


@pytest.mark.parametrize("kind", ["bspline2", "bspline3"])
def test_a_b_spline_octree_answers_the_same_through_a_checkpoint_and_a_part(kind):
    field = random_field(kind)
    k = len(AXIS_OFFSETS[kind]) ** 3
    assert field.octree.stencil_size == k and field.octree._leaf_rows.shape[1:] == (2, k)
    x = torch.rand(500, 3, dtype=torch.float64) * 3 + 0.5
    with torch.no_grad():
        u = field.sdf(x)
        # (a field is built in float32: the float64 decoder is loaded again once it is float64)
        again = NeuralSDF.from_state(field.state()).double()
        again.decoder.load_state_dict(field.decoder.state_dict())
        assert torch.equal(again.sdf(x), u)
        box = field.frozen_copy([1.0, 1.0, 1.0], [2.5, 2.5, 2.5]).double()
        box.decoder.load_state_dict(field.decoder.state_dict())
        inner = x[((x > 1.0) & (x < 2.5)).all(dim=1)]
        assert len(inner) > 20 and torch.equal(box.sdf(inner), field.sdf(inner))

"""Corner interpolation of the feature octree (``octree.interpolation``): which lattice points of a
level weigh on a point inside one of its nodes, and with what weights and derivatives.

A point at position ``t`` in [0,1)^3 inside node ``i`` of edge ``size`` m reads the lattice points
``i + offset`` (``AXIS_OFFSETS``, per axis). The weights are products of one 1-D factor per axis:

- ``trilinear``: 1 - t and t at the node's 2 corners; C0 across faces, harmonic inside a node;
- ``smoothstep`` / ``smootherstep``: the same with an eased t (3t^2 - 2t^3, C1; 6t^5 - 15t^4 +
  10t^3, C2); zero slope at both faces, so they cannot reproduce a linear field;
- ``bspline2``: the uniform quadratic B-spline over the 3 node centres around the point (C1);
- ``bspline3``: the uniform cubic B-spline over 4 corners (C2).

The B-splines reproduce linear fields and keep the slope across faces.
"""
from __future__ import annotations

import torch

# Per interpolation, the lattice points along one axis that weigh on a point in node i: i + offset.
# The lattice is the nodes' corners (corner j at j * size), for bspline2 the nodes' centres (j + 0.5).
AXIS_OFFSETS = {"trilinear": (0, 1), "smoothstep": (0, 1), "smootherstep": (0, 1),
                "bspline2": (-1, 0, 1), "bspline3": (-1, 0, 1, 2)}


def lattice_offsets(interpolation: str) -> torch.Tensor:
    """(K,3) int64 offsets from a node's index to the K = k^3 lattice points that weigh on the
    points inside it, x varying fastest (for 2 per axis, offset c is ((c>>0)&1, (c>>1)&1, (c>>2)&1))."""
    axis = AXIS_OFFSETS[interpolation]
    return torch.tensor([[x, y, z] for z in axis for y in axis for x in axis], dtype=torch.int64)


def axis_factors(kind: str, frac: torch.Tensor, order: int, size: float):
    """The 1-D interpolation factors (N,3,k) of each axis's k lattice points (``AXIS_OFFSETS``)
    at positions ``frac`` (N,3), and their first and second derivatives in metres (None above
    ``order``, and the second None where it is zero)."""
    t = frac[..., None]
    if kind.startswith("bspline"):  # uniform B-splines: C1 (quadratic), C2 (cubic) across faces
        u = 1.0 - t
        if kind == "bspline2":
            value = [0.5 * u * u, 0.5 + t * u, 0.5 * t * t]
            slope = [-u, 1.0 - 2.0 * t, t]
            curve = [torch.ones_like(t), torch.full_like(t, -2.0), torch.ones_like(t)]
        else:
            tt = t * t
            value = [u * u * u / 6.0, (4.0 - 6.0 * tt + 3.0 * tt * t) / 6.0,
                     (1.0 + 3.0 * t + 3.0 * tt - 3.0 * tt * t) / 6.0, tt * t / 6.0]
            slope = [-0.5 * u * u, t * (1.5 * t - 2.0), 0.5 + t - 1.5 * tt, 0.5 * tt]
            curve = [u, 3.0 * t - 2.0, 1.0 - 3.0 * t, t]
        d1 = torch.cat(slope, dim=-1) / size if order >= 1 else None
        d2 = torch.cat(curve, dim=-1) / size ** 2 if order >= 2 else None
        return torch.cat(value, dim=-1), d1, d2
    if kind == "trilinear":  # linear per axis, no second derivative
        value = torch.cat([1.0 - t, t], dim=-1)
        d1 = (torch.tensor([-1.0, 1.0], dtype=frac.dtype, device=frac.device) / size).expand_as(value) \
            if order >= 1 else None
        return value, d1, None
    if kind == "smoothstep":  # s(t) = 3t^2 - 2t^3: C1 across node faces
        s, slope, curve = t * t * (3.0 - 2.0 * t), 6.0 * t * (1.0 - t), 6.0 - 12.0 * t
    else:  # smootherstep, s(t) = 6t^5 - 15t^4 + 10t^3: C2 across node faces (s'' = 0 there)
        s = t * t * t * (t * (6.0 * t - 15.0) + 10.0)
        slope, curve = 30.0 * (t * (1.0 - t)) ** 2, 60.0 * t * (1.0 - t) * (1.0 - 2.0 * t)
    d1 = torch.cat([-slope, slope], dim=-1) / size if order >= 1 else None
    d2 = torch.cat([-curve, curve], dim=-1) / size ** 2 if order >= 2 else None
    return torch.cat([1.0 - s, s], dim=-1), d1, d2


def _corners(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Per-axis factors (N,k) each -> their products at the K = k^3 corners (N,K), in
    ``lattice_offsets`` order (x varies fastest)."""
    return (z[:, :, None, None] * y[:, None, :, None] * x[:, None, None, :]).reshape(x.shape[0], -1)


def corner_weights(kind: str, frac: torch.Tensor, size: float, order: int = 0):
    """Corner weights (N,K) of positions ``frac`` (N,3) in nodes of edge ``size`` m and, up to
    ``order``, their derivatives along each axis in metres: first (3,N,K), pure second
    (3,N,K) (d^2/dx_i^2; None for trilinear weights, which have none)."""
    value, d1, d2 = axis_factors(kind, frac, order, size)
    v = value.unbind(1)
    w = _corners(*v)

    def along(d):  # the derivative along each axis: that axis's factor replaced
        if d is None:
            return None
        g = d.unbind(1)
        return torch.stack([_corners(g[0], v[1], v[2]), _corners(v[0], g[1], v[2]),
                            _corners(v[0], v[1], g[2])])
    return w, along(d1) if order >= 1 else None, along(d2) if order >= 2 else None

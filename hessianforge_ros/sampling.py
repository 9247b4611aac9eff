"""Training samples and their signed-distance labels from one posed scan.

For a ray from the sensor origin o to a hit p at range r (unit direction d), a sample at distance t
along the ray, o + t*d, gets the projective signed distance label r - t (metres), or with
``labels: plane`` the distance to the hit's tangent plane (r - t) * |cos a| (a: the ray's incidence
angle, see ``normals``), clipped to +-truncation: positive between sensor and surface, negative
behind it (see ``field``).

* surface samples: t = r + s*eps, eps ~ N(0, 1) clipped to +-3, i.e. a band around the hit, with
  s = sigma, or for tangent-plane labels s = sigma / |cos a| (at most ``max_band_stretch`` sigma);
* free-space samples: t ~ U(0, r - 3*s), between the sensor and the surface band.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from . import morton
from .config import SamplingConfig

SURFACE, FREE = 0, 1


@dataclass
class Samples:
    """Sample positions (M,3) m, labels (M,) m, kind (M,) uint8 (SURFACE or FREE)."""
    points: torch.Tensor
    labels: torch.Tensor
    kind: torch.Tensor

    def __len__(self) -> int:
        return int(self.labels.numel())

    def select(self, index: torch.Tensor) -> "Samples":
        return Samples(self.points[index], self.labels[index], self.kind[index])

    @staticmethod
    def cat(parts: list["Samples"]) -> "Samples":
        return Samples(torch.cat([p.points for p in parts]), torch.cat([p.labels for p in parts]),
                       torch.cat([p.kind for p in parts]))


def valid_rays(points: torch.Tensor, origin: torch.Tensor, cfg: SamplingConfig) -> torch.Tensor:
    """(N,3) world hits, (3,) origin -> (N,) bool: finite and within [min_range, max_range]."""
    r = torch.linalg.norm(points - origin, dim=-1)
    return torch.isfinite(r) & (r >= cfg.min_range) & (r <= cfg.max_range)


def _valid_hits(points: torch.Tensor, origin: torch.Tensor, cfg: SamplingConfig):
    """The valid hits (N',3), their unit ray directions (N',3) and ranges (N',) (m)."""
    hits = points[valid_rays(points, origin, cfg)]
    r = torch.linalg.norm(hits - origin, dim=-1, keepdim=True)
    return hits, (hits - origin) / r, r[:, 0]


def one_per_voxel(points: torch.Tensor, voxel: float) -> torch.Tensor:
    """Indices (M,), ascending, of the first of ``points`` (N,3) in each cube of edge ``voxel`` (m)."""
    n = points.shape[0]
    if n == 0:
        return torch.zeros(0, dtype=torch.long, device=points.device)
    key = torch.floor(points / voxel).long()
    key -= key.min(dim=0).values  # a scan spans far fewer voxels than Morton codes hold per axis
    _, inverse = torch.unique(morton.encode(key), return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), n, dtype=torch.long, device=points.device)
    first.scatter_reduce_(0, inverse, torch.arange(n, device=points.device), "amin")
    return first.sort().values


def surface_band(points: torch.Tensor, origin: torch.Tensor, cfg: SamplingConfig,
                 spacing: float, margin: float = 0.0) -> torch.Tensor:
    """Points along every valid ray within +-2 sigma of its hit, and each hit moved +-margin along
    each axis: where the scan puts surface.

    The octree is allocated over these, not only over the training samples, so that every
    measured hit (not just the ``rays_per_scan`` drawn for training) gets feature nodes on both
    sides of the surface and the mesher finds the whole observed surface. Along a grazing ray the
    band hardly leaves the surface (+-2 cm vertically for a 0.2 m band at 5 degrees), so a
    surface lying just under a leaf face would have no leaf beyond it, and the marching-cubes cells
    across that face (one grid step, ``margin``, from the surface) could not be meshed: on the
    street's 15 cm high sidewalks, 5 cm under the faces at z = 0.2 m, that left rows of holes.

    Args: points (N,3) world hits (m); origin (3,) sensor position (m); spacing (m): the largest
    gap between band points along a ray (``FeatureOctree.ray_step``, a quarter leaf: a ray then
    misses only leaves it clips at a corner, under 0.5 % of the band); margin (m): 0 for the ray
    band alone.
    Returns: (N' * S, 3) world points (m), N' the valid hits, S >= 5 points per ray (+6 with a margin).
    """
    hits, d, _ = _valid_hits(points, origin, cfg)
    steps = max(5, math.ceil(4.0 * cfg.surface_sigma / spacing) + 1)
    t = torch.linspace(-2.0, 2.0, steps, device=points.device) * cfg.surface_sigma  # (S,)
    band = hits[:, None, :] + d[:, None, :] * t[None, :, None]  # (N',S,3)
    if margin > 0.0:
        axes = torch.eye(3, dtype=hits.dtype, device=hits.device) * margin
        band = torch.cat([band, hits[:, None, :] + torch.cat([axes, -axes])[None]], dim=1)
    return band.reshape(-1, 3)


def approach(points: torch.Tensor, origin: torch.Tensor, cfg: SamplingConfig, depth: float,
             spacing: float) -> torch.Tensor:
    """Points on the last ``depth`` metres of every valid ray before its hit, the hit included:
    free space the scan saw just in front of the surface (the mesher's free-side rule, config
    ``mesher.free_side_depth``).

    Rays whose hits share a cube of edge ``spacing`` run within ``spacing`` of each other and cross
    the same leaves but for slivers, so only the first of them is traced (a 64-beam street scan:
    a third of the rays skipped, under 0.1 % of the leaves a full trace marks missed).

    Args: points (N,3) world hits (m); origin (3,) sensor position (m); depth (m); spacing (m): the
    largest gap between points along a ray (``FeatureOctree.ray_step``, as for ``surface_band``).
    Returns: (M * S, 3) world points (m), M <= N' rays traced of the N' valid hits,
    S = ceil(depth / spacing) + 1.
    """
    hits, d, r = _valid_hits(points, origin, cfg)
    traced = one_per_voxel(hits, spacing)
    hits, d, r = hits[traced], d[traced], r[traced]
    t = torch.linspace(0.0, depth, math.ceil(depth / spacing) + 1, device=points.device)  # (S,)
    t = torch.minimum(t[None, :], r[:, None])  # (M,S): never behind the sensor
    return (hits[:, None, :] - d[:, None, :] * t[..., None]).reshape(-1, 3)


def pick_rays(points: torch.Tensor, origin: torch.Tensor, cfg: SamplingConfig,
              generator: torch.Generator | None = None) -> torch.Tensor:
    """Indices (R,) into points (N,3) of the rays drawn for training: every valid ray, or a random
    ``cfg.rays_per_scan`` of them (a scan of at most that many is kept whole and in order)."""
    keep = torch.nonzero(valid_rays(points, origin, cfg)).squeeze(1)
    if keep.numel() > cfg.rays_per_scan:
        pick = torch.randperm(keep.numel(), generator=generator, device="cpu")[: cfg.rays_per_scan]
        keep = keep[pick.to(points.device)]
    return keep


def sample_scan(points: torch.Tensor, origin: torch.Tensor, cfg: SamplingConfig,
                generator: torch.Generator | None = None,
                incidence: torch.Tensor | None = None) -> Samples:
    """Draw surface and free-space samples along up to ``cfg.rays_per_scan`` rays of a scan.

    Args: points (N,3) world-frame hits (m); origin (3,) sensor position in the world (m);
    incidence (N,) |cos| of each ray's incidence angle, which scales its labels (None: 1, the
    projective label).
    """
    rays = pick_rays(points, origin, cfg, generator)
    return sample_rays(points[rays], origin, cfg, generator,
                       None if incidence is None else incidence.to(points.device)[rays])


def sample_rays(hits: torch.Tensor, origin: torch.Tensor, cfg: SamplingConfig,
                generator: torch.Generator | None = None,
                incidence: torch.Tensor | None = None) -> Samples:
    """Surface and free-space samples along the rays to hits (R,3) (m, world frame, drawn by
    ``pick_rays``); incidence (R,) |cos| per ray, or None (projective labels)."""
    dev = hits.device
    ray = hits - origin
    r = torch.linalg.norm(ray, dim=-1, keepdim=True)  # (R,1)
    d = ray / r
    sigma = cfg.surface_sigma

    def rand(*shape, normal=False):
        fn = torch.randn if normal else torch.rand
        return fn(*shape, generator=generator, device="cpu").to(dev)

    # with tangent-plane labels, a sample sigma along a grazing ray is only sigma*|cos| off the
    # surface: stretch the band so the samples behind the hit still pin the field's inside
    # (measured: without, a second zero crossing formed 5-20 cm under the road)
    spread = (sigma if incidence is None
              else sigma * (1.0 / incidence).clamp(max=cfg.max_band_stretch)[:, None])
    eps = rand(hits.shape[0], cfg.surface_samples, normal=True).clamp_(-3.0, 3.0)
    t_surf = r + spread * eps
    free_end = (r - 3.0 * spread).clamp(min=0.0)
    t_free = rand(hits.shape[0], cfg.free_samples) * free_end
    t = torch.cat([t_surf, t_free], dim=1)  # (R,S)
    kind = torch.cat([torch.full_like(t_surf, SURFACE), torch.full_like(t_free, FREE)], dim=1)
    pts = origin + d[:, None, :] * t[..., None]
    labels = r - t if incidence is None else (r - t) * incidence[:, None]
    labels = labels.clamp(-cfg.truncation, cfg.truncation)
    return Samples(pts.reshape(-1, 3), labels.reshape(-1), kind.reshape(-1).to(torch.uint8))

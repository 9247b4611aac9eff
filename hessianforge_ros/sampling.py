"""Training samples and their signed-distance labels from one posed scan (numpy in, torch out).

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

from dataclasses import dataclass

import numpy as np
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

    def to(self, device: torch.device) -> "Samples":
        return Samples(self.points.to(device), self.labels.to(device), self.kind.to(device))

    @staticmethod
    def cat(parts: list["Samples"]) -> "Samples":
        return Samples(torch.cat([p.points for p in parts]), torch.cat([p.labels for p in parts]),
                       torch.cat([p.kind for p in parts]))


def valid_rays(points: np.ndarray, origin: np.ndarray, cfg: SamplingConfig) -> np.ndarray:
    """(N,3) world hits, (3,) origin -> (N,) bool: finite and within [min_range, max_range]."""
    d = points - np.asarray(origin, dtype=points.dtype).reshape(1, 3)
    with np.errstate(invalid="ignore"):
        r2 = np.einsum("ij,ij->i", d, d)  # 3x faster than norm(axis=1) on (N,3)
        return np.isfinite(r2) & (r2 >= cfg.min_range ** 2) & (r2 <= cfg.max_range ** 2)


def pick_rays(count: int, wanted: int, rng: np.random.Generator) -> np.ndarray:
    """Indices (R,) of ``wanted`` of ``count`` rays drawn without repeats, in order (all when
    there are no more than that)."""
    if count <= wanted:
        return np.arange(count)
    return np.sort(rng.choice(count, wanted, replace=False))


class FreshStrata:
    """The cubes of edge ``edge`` m that rays were drawn from so far (sorted Morton codes): a
    scan's rays go first to those of its cubes that no scan drew from yet (surface seen briefly,
    far or grazing, gets its samples the one time it is seen), then at random to the others.
    Codes farther than ``forget`` m from the sensor are dropped now and then, so that the memory
    follows the map around the sensor; cubes seen again after that count as fresh."""

    PRUNE_EVERY = 100  # scans

    def __init__(self, edge: float, forget: float):
        self.edge, self.forget = float(edge), float(forget)
        self.codes = np.zeros(0, dtype=np.int64)
        self._scans = 0

    def pick(self, pool: np.ndarray, wanted: int, origin: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Indices (R,), ascending, of ``wanted`` of ``pool`` (P,3) m (one hit per cube) to draw."""
        cube = morton.encode_array(np.floor(pool / self.edge).astype(np.int64))
        at = np.minimum(np.searchsorted(self.codes, cube), max(0, len(self.codes) - 1))
        fresh = np.flatnonzero(self.codes[at] != cube) if len(self.codes) else np.arange(len(pool))
        if len(fresh) >= wanted:
            pick = fresh[pick_rays(len(fresh), wanted, rng)]
        else:
            rest = np.setdiff1d(np.arange(len(pool)), fresh, assume_unique=True)
            pick = np.sort(np.concatenate([fresh, rest[pick_rays(len(rest), wanted - len(fresh), rng)]]))
        self.codes = np.union1d(self.codes, cube[pick])
        self._scans += 1
        if self._scans % self.PRUNE_EVERY == 0:
            centres = (morton.decode_array(self.codes) + 0.5) * self.edge
            self.codes = self.codes[np.linalg.norm(centres - origin, axis=1) <= self.forget]
        return pick


def sample_rays(hits: np.ndarray, origin: np.ndarray, cfg: SamplingConfig, rng: np.random.Generator,
                incidence: np.ndarray | None = None) -> Samples:
    """Surface and free-space samples along the rays to hits (R,3) (m, world frame); incidence
    (R,) |cos| per ray, or None (projective labels). Float32 tensors on the CPU."""
    hits = np.asarray(hits, dtype=np.float32)
    origin = np.asarray(origin, dtype=np.float32).reshape(1, 3)
    ray = hits - origin
    r = np.linalg.norm(ray, axis=1, keepdims=True)  # (R,1)
    d = ray / r
    sigma = np.float32(cfg.surface_sigma)
    # with tangent-plane labels, a sample sigma along a grazing ray is only sigma*|cos| off the
    # surface: stretch the band so the samples behind the hit still pin the field's inside
    # (measured: without, a second zero crossing formed 5-20 cm under the road)
    if incidence is None:
        spread = np.full((hits.shape[0], 1), sigma, dtype=np.float32)
    else:
        inc = np.asarray(incidence, dtype=np.float32)[:, None]
        spread = sigma * np.minimum(1.0 / inc, np.float32(cfg.max_band_stretch))
    eps = np.clip(rng.standard_normal((hits.shape[0], cfg.surface_samples), dtype=np.float32), -3.0, 3.0)
    t_surf = r + spread * eps
    free_end = np.maximum(r - 3.0 * spread, 0.0)
    t_free = rng.random((hits.shape[0], cfg.free_samples), dtype=np.float32) * free_end
    t = np.concatenate([t_surf, t_free], axis=1)  # (R,S)
    kind = np.concatenate([np.full(t_surf.shape, SURFACE, np.uint8), np.full(t_free.shape, FREE, np.uint8)], 1)
    pts = origin + d[:, None, :] * t[..., None]
    labels = r - t if incidence is None else (r - t) * inc
    labels = np.clip(labels, -cfg.truncation, cfg.truncation)
    return Samples(torch.from_numpy(pts.reshape(-1, 3)), torch.from_numpy(labels.reshape(-1)),
                   torch.from_numpy(kind.reshape(-1)))


def sample_scan(points: np.ndarray, origin: np.ndarray, cfg: SamplingConfig, rng: np.random.Generator,
                incidence: np.ndarray | None = None) -> Samples:
    """Samples along up to ``cfg.rays_per_scan`` of the scan's valid rays (points (N,3) m, world
    frame; incidence (N,) |cos| per point, or None)."""
    points = np.asarray(points)
    valid = np.flatnonzero(valid_rays(points, origin, cfg))
    rays = valid[pick_rays(valid.size, cfg.rays_per_scan, rng)]
    return sample_rays(points[rays], origin, cfg, rng, None if incidence is None else np.asarray(incidence)[rays])

"""A seeded hilly country road: slopes, banks, retaining walls, guard rails and vegetation.

World frame, metres, z up. The terrain is a height field :func:`ground_height` over x in [0,
``length``], y in [-``half_width``, ``half_width``]: rolling along the road (two sines) and rising
into banks on both sides of it. The road (``road_width``) runs along y = 0 on the terrain; the
sensor follows it (``HillTrajectory``). Along it: retaining walls at the foot of the banks in
stretches, guard rails (thin posts every 2 m and a thin rail) on others, trees (trunks and crowns)
and bushes scattered on the banks. Parts are seen from outside; faces resting on the ground are
left out, and every part is sunk a little into the terrain so none floats on a slope.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from .street import Range, _without_bottoms


@dataclass
class HillsConfig:
    length: float = 200.0
    half_width: float = 45.0
    road_width: float = 7.0
    hill_amplitude: tuple = (4.0, 1.5)  # m, of the two sines along the road
    hill_wavelength: tuple = (160.0, 47.0)  # m
    bank_slope: float = 0.35  # rise per metre beyond the road's shoulder
    bank_curve: float = 0.004  # 1/m: the banks steepen away from the road
    wall_height: Range = (1.5, 3.0)
    wall_share: float = 0.35  # share of each side's length with a retaining wall
    rail_share: float = 0.35  # ... with a guard rail
    trees: int = 70
    bushes: int = 90
    seed: int = 0

    def __post_init__(self):
        if self.length <= 0 or self.half_width < 2 * self.road_width:
            raise ValueError(f"hills: length must be > 0 and half_width >= 2 road widths, got "
                             f"{self.length}, {self.half_width}")


def ground_height(cfg: HillsConfig, x, y):
    """Terrain height (m) at x, y (arrays or floats, m)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    along = sum(a * np.sin(2 * np.pi * x / w + k) for k, (a, w) in enumerate(zip(cfg.hill_amplitude, cfg.hill_wavelength)))
    beyond = np.maximum(np.abs(y) - (cfg.road_width / 2 + 1.0), 0.0)
    return along + cfg.bank_slope * beyond + cfg.bank_curve * beyond ** 2


def ground_slope(cfg: HillsConfig, x: float) -> float:
    """d(height)/dx along the road's centre line."""
    return float(sum(a * 2 * np.pi / w * np.cos(2 * np.pi * x / w + k)
                     for k, (a, w) in enumerate(zip(cfg.hill_amplitude, cfg.hill_wavelength))))


def _terrain(cfg: HillsConfig, step: float = 0.5) -> trimesh.Trimesh:
    xs = np.arange(-10.0, cfg.length + 10.0 + 1e-9, step)
    ys = np.arange(-cfg.half_width, cfg.half_width + 1e-9, step)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    vertices = np.column_stack([gx.ravel(), gy.ravel(), ground_height(cfg, gx, gy).ravel()])
    n = len(ys)
    i, j = np.meshgrid(np.arange(len(xs) - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    faces = np.concatenate([np.column_stack([a, a + n, a + n + 1]), np.column_stack([a, a + n + 1, a + 1])])
    return trimesh.Trimesh(vertices, faces, process=True)


def _stretches(rng: np.random.Generator, length: float, share: float, piece: Range = (12.0, 30.0)):
    """Disjoint (x0, x1) pieces covering about ``share`` of [0, length]."""
    out, x = [], rng.uniform(0.0, 10.0)
    while x < length:
        run = rng.uniform(*piece)
        if rng.uniform() < share:
            out.append((x, min(x + run, length)))
        x += run
    return out


def _walls(cfg: HillsConfig, rng: np.random.Generator, side: int) -> list[trimesh.Trimesh]:
    """Retaining walls 0.4 m thick at the road's shoulder, in 3 m segments that follow the road."""
    y0 = side * (cfg.road_width / 2 + 1.0)
    parts = []
    for x0, x1 in _stretches(rng, cfg.length, cfg.wall_share):
        height = rng.uniform(*cfg.wall_height)
        for xa in np.arange(x0, x1, 3.0):
            xb = min(xa + 3.0, x1)
            base = float(min(ground_height(cfg, xa, y0), ground_height(cfg, xb, y0))) - 0.3
            top = float(max(ground_height(cfg, xa, y0), ground_height(cfg, xb, y0))) + height
            ya, yb = sorted((y0, y0 + side * 0.4))
            parts.append(_without_bottoms(trimesh.creation.box(bounds=[[xa, ya, base], [xb, yb, top]])))
    return parts


def _rails(cfg: HillsConfig, rng: np.random.Generator, side: int) -> list[trimesh.Trimesh]:
    """Guard rails: 0.1 m posts every 2 m, 0.9 m high, and a rail 0.05 x 0.3 m along their tops."""
    y = side * (cfg.road_width / 2 + 0.5)
    parts = []
    for x0, x1 in _stretches(rng, cfg.length, cfg.rail_share):
        for x in np.arange(x0, x1, 2.0):
            z = float(ground_height(cfg, x, y))
            parts.append(_without_bottoms(trimesh.creation.box(bounds=[[x - 0.05, y - 0.05, z - 0.2],
                                                                        [x + 0.05, y + 0.05, z + 0.9]])))
            xb = min(x + 2.0, x1)
            zb = float(ground_height(cfg, xb, y))
            rail = trimesh.creation.box(extents=[np.hypot(xb - x, zb - z), 0.05, 0.3])
            pitch = np.arctan2(zb - z, xb - x)
            rail.apply_transform(trimesh.transformations.rotation_matrix(-pitch, [0, 1, 0]))
            rail.apply_translation([(x + xb) / 2, y + side * 0.08, (z + zb) / 2 + 0.7])
            parts.append(rail)
    return parts


def _vegetation(cfg: HillsConfig, rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """Trees (a trunk into a crown) and bushes (a sphere half sunk) on the banks."""
    parts = []
    for count, tree in ((cfg.trees, True), (cfg.bushes, False)):
        for _ in range(count):
            x = rng.uniform(0.0, cfg.length)
            y = rng.choice([-1, 1]) * rng.uniform(cfg.road_width / 2 + 3.0, cfg.half_width - 3.0)
            z = float(ground_height(cfg, x, y))
            if tree:
                crown_r, trunk_h = rng.uniform(1.5, 3.0), rng.uniform(2.0, 4.0)
                crown_z = z + trunk_h + 0.7 * crown_r
                trunk = trimesh.creation.cylinder(radius=rng.uniform(0.12, 0.3), height=crown_z - z + 0.5, sections=12,
                                                  transform=trimesh.transformations.translation_matrix(
                                                      [x, y, (z - 0.5 + crown_z) / 2]))
                crown = trimesh.creation.icosphere(subdivisions=2, radius=crown_r)
                crown.apply_translation([x, y, crown_z])
                parts += [_without_bottoms(trunk), crown]
            else:
                bush = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(0.5, 1.2))
                bush.apply_translation([x, y, z])
                parts.append(bush)
    return parts


def hills_parts(cfg: HillsConfig) -> dict[str, trimesh.Trimesh]:
    """The road by kind: 'ground', 'walls', 'rails', 'vegetation' (each one mesh, world frame)."""
    rng = np.random.default_rng(cfg.seed)
    walls, rails = [], []
    for side in (1, -1):
        walls += _walls(cfg, rng, side)
        rails += _rails(cfg, rng, side)
    parts = {"ground": _terrain(cfg)}
    for name, meshes in (("walls", walls), ("rails", rails), ("vegetation", _vegetation(cfg, rng))):
        if meshes:
            parts[name] = trimesh.util.concatenate(meshes)
    return parts


"""A seeded wide square: a parking lot ringed by far facades.

World frame, metres, z up, ground at z = 0. The square spans x in [0, ``length``] and y in
[-``half_width``, ``half_width``]; the sensor drives along y = 0. Buildings stand along all four
edges behind a margin (their facades 25-45 m from the path: seen at grazing angles, through the
gaps between parked cars), rows of parked cars fill the lot on both sides of the drive, lamp posts
stand on a grid between the rows, and low walls (planters) and bollards are scattered over it.
Parts are seen from outside; faces resting on the ground are left out (``street._without_bottoms``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from .street import Range, _without_bottoms


@dataclass
class SquareConfig:
    length: float = 200.0  # along +x
    half_width: float = 55.0  # from the path to the outer edge of the lot, each side
    building_depth: Range = (10.0, 20.0)
    building_length: Range = (8.0, 30.0)
    building_height: Range = (8.0, 30.0)
    building_gap: Range = (2.0, 12.0)
    car_rows: tuple = (7.0, 12.5, 21.0, 26.5)  # |y| of the parking rows (m)
    car_gap: Range = (0.3, 6.0)
    lamp_spacing: float = 25.0  # a lamp grid between the rows
    walls: int = 24  # low walls (planters) scattered over the lot
    bollards: int = 60
    seed: int = 0

    def __post_init__(self):
        if self.length <= 0 or self.half_width < 35.0:
            raise ValueError(f"square: length must be > 0 and half_width >= 35 m, got {self.length}, "
                             f"{self.half_width}")


def _box(lo, hi) -> trimesh.Trimesh:
    return _without_bottoms(trimesh.creation.box(bounds=[lo, hi]))


def _ground(cfg: SquareConfig) -> trimesh.Trimesh:
    """The lot as one sheet (a 2 m grid, so that every triangle is small), normals up."""
    xs = np.arange(-10.0, cfg.length + 10.0 + 1e-9, 2.0)
    ys = np.arange(-cfg.half_width - 10.0, cfg.half_width + 10.0 + 1e-9, 2.0)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    vertices = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    n = len(ys)
    i, j = np.meshgrid(np.arange(len(xs) - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    faces = np.concatenate([np.column_stack([a, a + n, a + n + 1]), np.column_stack([a, a + n + 1, a + 1])])
    return trimesh.Trimesh(vertices, faces, process=True)


def _buildings(cfg: SquareConfig, rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """Blocks along the two long edges and the two ends of the lot."""
    parts = []
    for side in (1, -1):  # the long edges
        x = rng.uniform(-5.0, 5.0)
        while x < cfg.length:
            length, depth = rng.uniform(*cfg.building_length), rng.uniform(*cfg.building_depth)
            near = cfg.half_width - rng.uniform(0.0, 12.0)
            y0, y1 = sorted((side * near, side * (near + depth)))
            parts.append(_box([x, y0, 0.0], [min(x + length, cfg.length), y1, rng.uniform(*cfg.building_height)]))
            x += length + rng.uniform(*cfg.building_gap)
    for end in (0.0, cfg.length):  # the short edges
        y = -cfg.half_width + rng.uniform(0.0, 5.0)
        while y < cfg.half_width:
            width, depth = rng.uniform(*cfg.building_length), rng.uniform(*cfg.building_depth)
            x0, x1 = (end - 8.0 - depth, end - 8.0) if end == 0.0 else (end + 8.0, end + 8.0 + depth)
            parts.append(_box([x0, y, 0.0], [x1, min(y + width, cfg.half_width), rng.uniform(*cfg.building_height)]))
            y += width + rng.uniform(*cfg.building_gap)
    return parts


def _cars(cfg: SquareConfig, rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """Cars parked side by side (across the rows), body and cabin boxes."""
    parts = []
    for row in cfg.car_rows:
        for side in (1, -1):
            x = rng.uniform(0.0, 4.0)
            while x + 2.0 < cfg.length:
                length, height = rng.uniform(3.9, 4.8), rng.uniform(0.75, 0.95)
                yc = side * row
                body = _box([x, yc - length / 2, 0.0], [x + 1.8, yc + length / 2, height])
                cabin = _box([x + 0.1, yc - 0.25 * length, height], [x + 1.7, yc + 0.2 * length, height + 0.55])
                parts += [body, cabin]
                x += 1.8 + rng.uniform(*cfg.car_gap)
    return parts


def _street_furniture(cfg: SquareConfig, rng: np.random.Generator) -> list[trimesh.Trimesh]:
    """Lamp posts on a grid between the rows, low walls and bollards scattered."""
    parts = []
    for x in np.arange(cfg.lamp_spacing / 2, cfg.length, cfg.lamp_spacing):
        for y in (-17.0, 17.0, -32.0, 32.0):
            pole = trimesh.creation.cylinder(radius=0.1, height=7.0, sections=12,
                                             transform=trimesh.transformations.translation_matrix([x, y, 3.5]))
            parts.append(_without_bottoms(pole))
    for _ in range(cfg.walls):
        x, y = rng.uniform(5.0, cfg.length - 5.0), rng.choice([-1, 1]) * rng.uniform(30.0, cfg.half_width - 14.0)
        along = rng.uniform(3.0, 10.0)
        parts.append(_box([x, y, 0.0], [x + along, y + 0.4, rng.uniform(0.5, 1.1)]))
    for _ in range(cfg.bollards):
        x, y = rng.uniform(0.0, cfg.length), rng.choice([-1, 1]) * rng.uniform(3.0, 5.0)
        bollard = trimesh.creation.cylinder(radius=0.08, height=0.9, sections=10,
                                            transform=trimesh.transformations.translation_matrix([x, y, 0.45]))
        parts.append(_without_bottoms(bollard))
    return parts


def square_parts(cfg: SquareConfig) -> dict[str, trimesh.Trimesh]:
    """The square by kind: 'ground', 'buildings', 'cars', 'furniture' (each one mesh, world frame)."""
    rng = np.random.default_rng(cfg.seed)
    return {"ground": _ground(cfg), "buildings": trimesh.util.concatenate(_buildings(cfg, rng)),
            "cars": trimesh.util.concatenate(_cars(cfg, rng)),
            "furniture": trimesh.util.concatenate(_street_furniture(cfg, rng))}


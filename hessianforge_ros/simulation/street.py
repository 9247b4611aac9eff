"""Seeded procedural street scenes with exact ground-truth surfaces.

World frame, metres, z up. The road runs along +x from x = 0 to ``length`` and is centred on y = 0
at z = 0; raised sidewalks (curbs) flank it, buildings line both sides behind the sidewalks, poles
and trees stand on the sidewalks and cars are parked along the road edges. The LiDAR drives along
y = 0 at about 1.73 m.

Every part is a surface seen from outside: normals point out of solids (and up, or towards the road,
on the ground). Faces that rest on the ground or on another part (bottoms) are left out. What is
still hidden lies inside solids, where no sensor sees it: the ground sheet under the buildings and
the tops of the tree trunks, which end inside their crowns.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import trimesh

Range = tuple[float, float]


@dataclass
class StreetConfig:
    """Street layout. Lengths in metres; a ``Range`` (lo, hi) is drawn uniformly per object.

    Buildings fill both sides along the whole length, so their count follows from ``length``,
    ``building_length`` and ``building_gap``; poles, trees and parked cars follow from their spacings.
    """

    length: float = 120.0  # road length along +x
    road_width: float = 10.0  # curb to curb
    sidewalk_width: float = 4.0  # curb to the building line
    curb_height: float = 0.15  # sidewalk height above the road
    # Short buildings, dense poles, trees and cars: long uniform facades leave scan matching
    # unconstrained along the road (KISS-ICP then under-estimates the motion).
    building_length: Range = (4.0, 10.0)  # footprint along the street
    building_depth: Range = (8.0, 16.0)  # footprint across the street
    building_height: Range = (6.0, 24.0)
    building_gap: Range = (0.5, 6.0)  # between neighbouring buildings
    building_setback: Range = (0.5, 2.5)  # behind the building line
    pole_spacing: Range = (4.0, 10.0)
    pole_height: Range = (5.0, 8.0)
    pole_radius: float = 0.12
    tree_spacing: Range = (4.0, 10.0)
    trunk_height: Range = (1.8, 3.0)
    trunk_radius: Range = (0.12, 0.25)
    crown_radius: Range = (1.2, 1.9)
    car_length: Range = (3.8, 4.8)
    car_gap: Range = (0.5, 4.0)  # bumper to bumper between parked cars
    seed: int = 0

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "seed":
                continue
            values = tuple(value) if isinstance(value, (tuple, list)) else (value,)
            if len(values) not in (1, 2) or any(not np.isfinite(v) or v < 0 for v in values):
                raise ValueError(f"street.{f.name}: must be non-negative and finite, got {value}")
            if len(values) == 2 and values[0] > values[1]:
                raise ValueError(f"street.{f.name}: range (lo, hi) needs lo <= hi, got {value}")
            if len(values) == 2:
                setattr(self, f.name, (float(values[0]), float(values[1])))
        if self.length <= 0 or self.road_width < 3.0:
            raise ValueError(f"street: length must be > 0 and road_width >= 3 m, got {self.length}, {self.road_width}")
        if self.crown_radius[1] > self.sidewalk_width / 2 + self.building_setback[0]:
            raise ValueError("street.crown_radius: crowns wider than half the sidewalk plus the setback would "
                             "cut into the buildings")


def _without_bottoms(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Drop the downward faces of a part that rests on the ground (or on another part)."""
    keep = mesh.face_normals[:, 2] > -0.5
    return trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=True)


def _ground(cfg: StreetConfig, half_extent: float) -> trimesh.Trimesh:
    """Road, curbs and sidewalks as one open sheet extruded along x, from y = -half_extent to +half_extent."""
    w, h = cfg.road_width / 2, cfg.curb_height
    profile = np.array([(-half_extent, h), (-w, h), (-w, 0.0), (w, 0.0), (w, h), (half_extent, h)])
    n = len(profile)
    vertices = np.concatenate([np.column_stack([np.full(n, x), profile]) for x in (0.0, cfg.length)])
    j = np.arange(n - 1)
    # vertex j at x = 0 is j, at x = length is n + j; this winding gives normal e_x x (profile tangent)
    faces = np.concatenate([np.column_stack([j, n + j, n + j + 1]), np.column_stack([j, n + j + 1, j + 1])])
    return trimesh.Trimesh(vertices, faces, process=True)


def _spaced(rng: np.random.Generator, spacing: Range, start: float, stop: float) -> list[float]:
    """Positions from ``start`` to ``stop`` with gaps drawn from ``spacing`` (first at a random phase)."""
    positions, x = [], start + rng.uniform(0.0, spacing[1])
    while x < stop:
        positions.append(x)
        x += rng.uniform(*spacing)
    return positions


def _buildings(cfg: StreetConfig, rng: np.random.Generator, side: int) -> list[trimesh.Trimesh]:
    """Boxes along one side (side = +1 for y > 0, -1 for y < 0)."""
    line = cfg.road_width / 2 + cfg.sidewalk_width
    parts, x = [], rng.uniform(-5.0, 0.0)
    while x < cfg.length:
        length = rng.uniform(*cfg.building_length)
        near = line + rng.uniform(*cfg.building_setback)
        far = near + rng.uniform(*cfg.building_depth)
        y0, y1 = sorted((side * near, side * far))
        x0, x1 = max(x, 0.0), min(x + length, cfg.length)
        if x1 - x0 > 2.0:
            bounds = [[x0, y0, cfg.curb_height], [x1, y1, cfg.curb_height + rng.uniform(*cfg.building_height)]]
            parts.append(_without_bottoms(trimesh.creation.box(bounds=bounds)))
        x += length + rng.uniform(*cfg.building_gap)
    return parts


def _sidewalk_objects(cfg: StreetConfig, rng: np.random.Generator, side: int) -> tuple[list, list]:
    """Poles near the curb and trees mid-sidewalk on one side; a pole too close to a tree is left out."""
    curb = cfg.road_width / 2
    trees, tree_xs = [], _spaced(rng, cfg.tree_spacing, 2.0, cfg.length - 2.0)
    for x in tree_xs:
        trunk_h, trunk_r, crown_r = (rng.uniform(*r) for r in (cfg.trunk_height, cfg.trunk_radius, cfg.crown_radius))
        y = side * (curb + cfg.sidewalk_width / 2)
        crown_z = cfg.curb_height + trunk_h + 0.7 * crown_r
        trunk = trimesh.creation.cylinder(
            radius=trunk_r, height=crown_z - cfg.curb_height, sections=12,
            transform=trimesh.transformations.translation_matrix([x, y, (cfg.curb_height + crown_z) / 2]),
        )
        crown = trimesh.creation.icosphere(subdivisions=2, radius=crown_r)
        crown.apply_translation([x, y, crown_z])
        trees += [_without_bottoms(trunk), crown]
    poles = []
    clearance = cfg.crown_radius[1] + 0.5
    for x in _spaced(rng, cfg.pole_spacing, 2.0, cfg.length - 2.0):
        if tree_xs and np.min(np.abs(np.asarray(tree_xs) - x)) < clearance:
            continue
        height = rng.uniform(*cfg.pole_height)
        pole = trimesh.creation.cylinder(
            radius=cfg.pole_radius, height=height, sections=12,
            transform=trimesh.transformations.translation_matrix(
                [x, side * (curb + 0.5), cfg.curb_height + height / 2]),
        )
        poles.append(_without_bottoms(pole))
    return poles, trees


def _cars(cfg: StreetConfig, rng: np.random.Generator, side: int) -> list[trimesh.Trimesh]:
    """Parked cars along one road edge: a body box with a narrower cabin box on top."""
    y = side * (cfg.road_width / 2 - 1.1)
    parts, x = [], rng.uniform(0.0, cfg.car_gap[1])
    while True:
        length = rng.uniform(*cfg.car_length)
        if x + length > cfg.length:
            return parts
        body_h, cabin_h = rng.uniform(0.75, 0.95), rng.uniform(0.45, 0.6)
        cabin_x0 = x + rng.uniform(0.2, 0.35) * length
        body = trimesh.creation.box(bounds=[[x, y - 0.9, 0.0], [x + length, y + 0.9, body_h]])
        cabin = trimesh.creation.box(
            bounds=[[cabin_x0, y - 0.8, body_h], [cabin_x0 + 0.5 * length, y + 0.8, body_h + cabin_h]])
        parts += [_without_bottoms(body), _without_bottoms(cabin)]
        x += length + rng.uniform(*cfg.car_gap)


def street_parts(cfg: StreetConfig) -> dict[str, trimesh.Trimesh]:
    """The street by kind: 'ground', 'buildings', 'poles', 'trees', 'cars' (each one mesh, world frame)."""
    rng = np.random.default_rng(cfg.seed)
    half_extent = cfg.road_width / 2 + cfg.sidewalk_width + cfg.building_setback[1] + cfg.building_depth[1] + 1.0
    kinds: dict[str, list[trimesh.Trimesh]] = {"buildings": [], "poles": [], "trees": [], "cars": []}
    for side in (1, -1):
        kinds["buildings"] += _buildings(cfg, rng, side)
        poles, trees = _sidewalk_objects(cfg, rng, side)
        kinds["poles"] += poles
        kinds["trees"] += trees
        kinds["cars"] += _cars(cfg, rng, side)
    parts = {"ground": _ground(cfg, half_extent)}
    parts.update({kind: trimesh.util.concatenate(meshes) for kind, meshes in kinds.items() if meshes})
    return parts


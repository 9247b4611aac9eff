"""Simulated data: a procedural street (``street``), a wide square (``square``) and a hilly road
(``hills``), a spinning LiDAR ray cast against them (``lidar``), and a small analytic scene with an
exact SDF for the engine's tests and benchmarks (``analytic``). The dataset readers are in
``datasets``."""
from __future__ import annotations

import trimesh

from .hills import HillsConfig, hills_parts
from .square import SquareConfig, square_parts
from .street import StreetConfig, street_parts

# name -> (layout config, the scene by kind of surface: {kind: mesh})
SCENES = {"street": (StreetConfig, street_parts),
          "square": (SquareConfig, square_parts),
          "hills": (HillsConfig, hills_parts)}


def make_scene(name: str, cfg) -> trimesh.Trimesh:
    """The whole scene ``name`` (a key of SCENES) laid out by ``cfg`` as one triangle mesh (world
    frame, metres, z up)."""
    return trimesh.util.concatenate(list(SCENES[name][1](cfg).values()))

"""Simulated data: a procedural street (``street``), a wide square (``square``) and a hilly road
(``hills``), a spinning LiDAR ray cast against them (``lidar``), and a small analytic scene with an
exact SDF for the engine's tests and benchmarks (``analytic``). The dataset readers are in
``datasets``."""
from __future__ import annotations

from .hills import HillsConfig, hills_parts, make_hills
from .square import SquareConfig, make_square, square_parts
from .street import StreetConfig, make_street, street_parts

# name -> (layout config, the whole scene as one mesh, the scene by kind of surface)
SCENES = {"street": (StreetConfig, make_street, street_parts),
          "square": (SquareConfig, make_square, square_parts),
          "hills": (HillsConfig, make_hills, hills_parts)}

"""Simulated data: a procedural street (``street``), a spinning LiDAR ray cast against it
(``lidar``), and a small analytic scene with an exact SDF for the engine's tests and benchmarks
(``analytic``). The dataset readers are in ``datasets``."""

"""Typed settings for every part of the mapper, with defaults and validation.

Each section is a dataclass; every field carries its allowed range or choices in its metadata, so
that a bad value fails at load time with a message naming the key (``octree.leaf_size``) and what is
allowed. Lengths are metres, times seconds, angles degrees. Settings arrive flat, as
``{"section.key": value}`` (:func:`config_from_flat`); :mod:`.params_file` reads them from ROS 2
params files and command lines.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping


class ConfigError(ValueError):
    """A configuration key is unknown, of the wrong type, or out of range."""


def _f(default, help: str, *, min=None, max=None, min_exclusive=False, choices=None):
    """A dataclass field with validation metadata."""
    meta = {"help": help, "min": min, "max": max, "min_exclusive": min_exclusive, "choices": choices}
    return field(default=default, metadata=meta)


@dataclass
class OctreeConfig:
    leaf_size: float = _f(0.2, "edge of the finest feature node W (m)", min=0.0, min_exclusive=True)
    levels: int = _f(3, "feature levels L; level n has node size W*2^n", min=1, max=8)
    feature_dim: int = _f(8, "learnable feature size H per corner", min=1, max=256)
    interpolation: str = _f("trilinear", "corner weights along each axis: trilinear (C0 across node "
                            "faces), smoothstep (3t^2 - 2t^3, C1), smootherstep (6t^5 - 15t^4 + 10t^3, C2: "
                            "the Laplacian is continuous across faces); the eased two have no slope across "
                            "faces and measured worse (docs/smoothness_prior.md); bspline2 (quadratic "
                            "B-spline over 3 node centres per axis, C1) and bspline3 (cubic over 4 corners, C2) "
                            "keep the slope across faces, for 27 and 64 corner features a point and level",
                            choices=["trilinear", "smoothstep", "smootherstep", "bspline2", "bspline3"])
    feature_init_std: float = _f(1e-4, "std of the random initial corner features", min=0.0)


@dataclass
class DecoderConfig:
    kind: str = _f("vcycle", "multigrid V-cycle decoder, or one plain MLP (ablation)",
                   choices=["vcycle", "plain"])
    hidden_dim: int = _f(128, "width of every hidden layer", min=1, max=4096)
    hidden_layers: int = _f(2, "hidden layers per MLP", min=1, max=16)
    latent_dim: int = _f(16, "size of the messages passed between V-cycle levels", min=1, max=1024)
    activation: str = _f("softplus", "smooth activation (second derivatives must exist)",
                         choices=["softplus", "silu", "tanh"])
    softplus_beta: float = _f(10.0, "softplus sharpness (1/m scale of the kink)", min=0.0,
                              min_exclusive=True)


@dataclass
class SamplingConfig:
    rays_per_scan: int = _f(20000, "rays drawn from each scan for training", min=1)
    ray_stratum: float = _f(0.0, "rays are drawn from one hit per cube of this edge (m), so that they "
                            "spread over the surface seen rather than crowd near the sensor; 0: "
                            "drawn from all hits", min=0.0)
    fresh_first: bool = _f(True, "with ray_stratum: rays go first to the cubes no scan drew from yet "
                           "(surface seen briefly gets samples), then at random to the others")
    surface_samples: int = _f(4, "samples per ray around the hit", min=0, max=64)
    free_samples: int = _f(2, "samples per ray between sensor and hit", min=0, max=64)
    surface_sigma: float = _f(0.1, "std of the surface samples along the ray (m)", min=0.0,
                              min_exclusive=True)
    truncation: float = _f(0.5, "signed-distance labels are clipped to +-truncation (m)", min=0.0,
                           min_exclusive=True)
    labels: str = _f("plane", "ray: projective distance to the hit along the ray; plane: distance "
                     "to the hit's tangent plane (projective times |cos incidence|, normals by PCA "
                     "of the scan's nearest neighbours)", choices=["ray", "plane"])
    normal_neighbors: int = _f(32, "neighbours per PCA normal (labels: plane)", min=3, max=256)
    normal_map_voxel: float = _f(0.1, "labels: plane: voxel (m) of the map of earlier scans' hits "
                                 "that joins the neighbour search where the scan gives no normal "
                                 "(far ground, seen as sparse rings); 0: the scan alone", min=0.0)
    min_incidence_cos: float = _f(0.05, "smallest |cos incidence| applied to a label (labels: plane)",
                                  min=0.0, max=1.0, min_exclusive=True)
    max_band_stretch: float = _f(3.0, "labels: plane: surface samples spread sigma/|cos| along the "
                                 "ray, so they reach sigma off the surface, at most this many sigma",
                                 min=1.0)
    min_range: float = _f(1.5, "hits closer than this are ignored (m)", min=0.0)
    # 80 m, not 60: on the simulated hills the nearest hit of 9.6 % of the observed surface was
    # measured from farther than 60 m (docs/scenes.md)
    max_range: float = _f(80.0, "hits farther than this are ignored (m)", min=0.0, min_exclusive=True)


@dataclass
class LossConfig:
    bce_weight: float = _f(1.0, "lambda1: occupancy BCE", min=0.0)
    sigmoid_scale: float = _f(0.05, "sigma of sigmoid(u/sigma) in the BCE (m)", min=0.0,
                              min_exclusive=True)
    eikonal_weight: float = _f(0.1, "lambda2: (|grad u| - 1)^2 on near-surface samples", min=0.0)
    eikonal_band: float = _f(0.3, "|label| below which a sample is near-surface (m)", min=0.0,
                             min_exclusive=True)
    eikonal_samples: int = _f(512, "near-surface samples per step given the Eikonal term", min=1)
    hessian_weight: float = _f(1e-6, "lambda3: biharmonic energy |lap^2 u|^2 (m^6 scale)", min=0.0)
    hessian_mode: str = _f("hybrid", "off | hybrid (autograd Laplacian + finite-difference "
                           "Laplacian of it) | autograd (reference, 4th order by autograd)",
                           choices=["off", "hybrid", "autograd"])
    hessian_samples: int = _f(512, "near-surface samples per step given the Hessian term", min=1)
    fd_step: float = _f(0.05, "finite-difference step h of the hybrid biharmonic (m)", min=0.0,
                        min_exclusive=True)
    fd_within_cell: bool = _f(True, "only use samples whose stencil stays inside one leaf cell "
                              "(across cell faces the Laplacian of a trilinear or smoothstep field jumps; "
                              "a smootherstep field's does not)")


@dataclass
class ReplayConfig:
    memory_mb: float = _f(256.0, "cap on the replay buffer's memory (MiB)", min=0.0, min_exclusive=True)
    cell_size: float = _f(2.0, "edge of the balancing cells (m)", min=0.0, min_exclusive=True)
    max_per_cell: int = _f(4096, "samples kept per cell; older ones are evicted first", min=1)


@dataclass
class TrainerConfig:
    steps_per_scan: int = _f(20, "optimiser steps run for each new scan", min=0)
    batch_size: int = _f(8192, "samples per step", min=1)
    replay_fraction: float = _f(0.5, "share of each batch drawn from the whole replay buffer; the rest "
                                "comes from the samples of the newest scans", min=0.0, max=1.0)
    recent_scans: int = _f(1, "scans counted as newest for the rest of each batch", min=1)
    learning_rate: float = _f(0.01, "Adam learning rate for features and decoder", min=0.0,
                              min_exclusive=True)
    decoder_weight_decay: float = _f(0.0, "L2 decay on decoder weights", min=0.0)
    hessian_grad_ratio: float = _f(0.02, "the Hessian term's gradient is scaled down, when needed, to at most "
                                         "this fraction of the data terms' gradient norm (0: off)", min=0.0)
    max_grad_norm: float = _f(10.0, "clip the gradient's total norm to this before each step (0: off)", min=0.0)
    final_steps: int = _f(0, "optimiser steps over the whole replay buffer after the last scan, the "
                             "learning rate decayed by a cosine (map: at the end; the node: while no "
                             "scan comes, and those left before its shutdown save)", min=0)
    final_lr_factor: float = _f(0.05, "learning rate at the end of the final steps, as a fraction of "
                                      "learning_rate", min=0.0, max=1.0)
    device: str = _f("auto", "auto picks CUDA when present", choices=["auto", "cpu", "cuda"])
    torch_threads: int = _f(1, "torch intra-op threads (0 leaves torch's default)", min=0)
    seed: int = _f(0, "random seed", min=0)


@dataclass
class MesherConfig:
    resolution: float = _f(0.1, "marching-cubes grid step (m); leaves are also allocated this far from "
                           "each hit",
                           min=0.0, min_exclusive=True)
    block_cells: int = _f(32, "cells per edge of a meshing block", min=2, max=512)
    chunk_points: int = _f(262144, "SDF points per query chunk (bounds memory)", min=1)
    min_component_faces: int = _f(50, "connected components with fewer faces are dropped", min=0)
    min_leaf_samples: int = _f(1, "a cell is meshed only when every leaf it overlaps counted at "
                                  "least this many training samples (0: any allocated leaf)", min=0)
    free_side_depth: float = _f(0.0, "a cell's triangles are kept only when one of its corners on the free "
                                "side (u > 0) lies in a leaf that the last this-many metres (m) of some "
                                "ray crossed before its hit (0: off; the hit rule removes the ghost "
                                "layers it was made for)", min=0.0)
    hit_distance: float = _f(0.3, "a triangle is kept only when each of its vertices lies within this "
                             "distance (m) of the centre of a quarter-leaf cell that held a hit, less "
                             "where hits are dense (hit_neighbours; 0: off)", min=0.0)
    hit_distance_dense: float = _f(0.1, "the distance (m) that hit_distance shrinks to around a hit cell "
                                   "with hit_neighbours other hit cells within it", min=0.0)
    hit_neighbours: int = _f(16, "a vertex may lie as far from its nearest hit cell as the radius that "
                             "holds this many other hit cells around it, clipped to [hit_distance_dense, "
                             "hit_distance] (0: hit_distance everywhere)", min=0)
    unfitted_reach: float = _f(0.1, "allocated leaves with fewer than min_leaf_samples training samples "
                               "are meshed too, but only where each vertex lies within this distance "
                               "(m) of a hit cell's centre: there the field, carried over from the "
                               "fitted leaves beside, meets measured points (0: not meshed)", min=0.0)
    local_radius: float = _f(25.0, "half-edge of the box re-meshed around the sensor (m)", min=0.0,
                             min_exclusive=True)


@dataclass
class RefineConfig:
    enabled: bool = _f(True, "apply the test-time refinement")
    iterations: int = _f(3, "refinement iterations", min=0)
    step: float = _f(0.5, "eta in v <- v + eta*exp(-|Lv|)*(vbar - v)", min=0.0, max=1.0)
    gate_scale: float = _f(20.0, "k in the gate exp(-k|Lv|) (1/m)", min=0.0)
    tolerance: float = _f(1e-6, "stop when the mean vertex move drops below this (m)", min=0.0)
    feature_preserving: bool = _f(False, "vertices on sharp edges move only along them; corners stay fixed")
    feature_angle: float = _f(45.0, "dihedral angle marking a sharp edge, and turn angle marking a corner (deg)", min=0.0, max=180.0)
    device: str = _f("auto", "auto picks CUDA when present", choices=["auto", "cpu", "cuda"])


@dataclass
class SubmapConfig:
    keep_radius: float = _f(150.0, "regions of the map farther than this from the sensor are written to "
                            "disk and freed; a scan that reaches one loads it back (m; at least "
                            "sampling.max_range + region_size / 2; 0: the whole map stays in memory)", min=0.0)
    region_size: float = _f(50.0, "edge of the cubic regions the map is swapped by, rounded up to the "
                            "leaf size times a power of two (m)", min=0.0,
                            min_exclusive=True)
    folder: str = _f("", "where swapped regions are written (empty: a temporary folder, removed "
                     "when the map is closed)")


@dataclass
class OdometryConfig:
    max_range: float = _f(100.0, "KISS-ICP max range (m)", min=0.0, min_exclusive=True)
    min_range: float = _f(0.0, "KISS-ICP min range (m)", min=0.0)
    voxel_size: float = _f(0.0, "KISS-ICP voxel size (m); 0 derives it from max_range", min=0.0)
    deskew: bool = _f(True, "motion-compensate with per-point times when the cloud has them")
    threads: int = _f(1, "KISS-ICP registration threads (0: all cores)", min=0)


@dataclass
class NodeConfig:
    input_topic: str = _f("points", "PointCloud2 input topic (remappable)")
    map_frame: str = _f("map", "frame of the mesh and path (map -> odom is the identity: no loop closure)")
    odom_frame: str = _f("odom", "frame of the odometry: the base's at the first scan")
    base_frame: str = _f("", "the robot's body frame, child of the odometry (empty: the sensor's, "
                         "each cloud's header.frame_id)")
    sensor_frame: str = _f("lidar", "frame of clouds whose header names none")
    base_to_sensor: tuple = _f((0.0, 0.0, 0.0, 0.0, 0.0, 0.0), "the sensor's mount on the base when "
                               "they differ: x y z (m) roll pitch yaw (degrees, about fixed x y z)")
    publish_tf: bool = _f(True, "publish odom -> base on /tf for every pose, and base -> sensor on "
                          "/tf_static when they differ")
    publish_map_to_odom: bool = _f(True, "publish the identity map -> odom on /tf_static (off where "
                                   "a localiser publishes it)")
    path_spacing: float = _f(0.5, "poses on ~/path at least this far apart (m; 0: every pose)", min=0.0)
    path_period: float = _f(1.0, "seconds between ~/path publications, at least", min=0.0)
    position_covariance: float = _f(0.1, "variance of each position coordinate of ~/odometry (m^2); "
                                    "its twist's from two poses' (m^2/s^2)", min=0.0)
    orientation_covariance: float = _f(0.1, "variance of each rotation angle of ~/odometry (rad^2); "
                                       "its twist's from two poses' (rad^2/s^2)", min=0.0)
    profile: str = _f("auto", "defaults sized for the device: cpu (a few cores), paper (the paper's "
                      "sizes, for a GPU), auto (paper with CUDA, else cpu)",
                      choices=["auto", "cpu", "paper"])
    max_in_flight: int = _f(8, "scans the front end may hold; a scan arriving beyond that is dropped "
                            "(counted)", min=1)
    min_share: float = _f(0.1, "smallest share of a scan's hits walked when the front end falls "
                          "behind (thinning)", min=0.0, max=1.0, min_exclusive=True)
    shutdown_timeout: float = _f(15.0, "seconds from a stop signal to the saved map (a save that alone "
                                 "takes longer still finishes)", min=0.0)
    mesh_period: float = _f(2.0, "seconds between mesh publications, at least (meshing takes at most "
                            "a quarter of the time)", min=0.0, min_exclusive=True)
    mesh_resolution: float = _f(0.0, "grid step (m) of the published mesh (0: mesher.resolution, the saved "
                                "mesh's)", min=0.0)
    status_period: float = _f(5.0, "seconds between status log lines", min=0.0, min_exclusive=True)
    output_dir: str = _f("out", "where save_mesh / save_map / shutdown write files")
    map_file: str = _f("", "checkpoint to continue mapping from (empty: start fresh)")
    save_on_shutdown: bool = _f(True, "save mesh and poses on SIGINT/SIGTERM")
    shutdown_save: str = _f("auto", "what the shutdown saves beside poses: mesh (mesh.ply, however long "
                            "it takes), map (map.pt, to mesh later with the mesh tool), auto (the mesh "
                            "when it fits shutdown_timeout, else the map)", choices=["auto", "mesh", "map"])


@dataclass
class MapperConfig:
    """All settings, one section per part."""
    octree: OctreeConfig = field(default_factory=OctreeConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    mesher: MesherConfig = field(default_factory=MesherConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    submaps: SubmapConfig = field(default_factory=SubmapConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    node: NodeConfig = field(default_factory=NodeConfig)

    def __post_init__(self):
        if self.sampling.min_range >= self.sampling.max_range:
            raise ConfigError(f"sampling.min_range ({self.sampling.min_range}) must be below "
                              f"sampling.max_range ({self.sampling.max_range})")
        m = self.mesher
        if m.hit_neighbours and m.hit_distance_dense > m.hit_distance > 0:
            raise ConfigError(f"mesher.hit_distance_dense ({m.hit_distance_dense}) must not exceed "
                              f"mesher.hit_distance ({m.hit_distance})")


def _as_float(key: str, value: Any) -> float:
    if isinstance(value, str):  # YAML 1.1 reads 1e-5 (no dot) as a string
        try:
            value = float(value)
        except ValueError:
            raise ConfigError(f"{key}: expected a number, got {value!r}") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{key}: expected a number, got {value!r}")
    return float(value)


def _check_value(key: str, f: dataclasses.Field, value: Any) -> Any:
    meta, typ = f.metadata, f.type
    if typ == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if typ == "tuple":  # a fixed number of floats (the default's)
        size = len(f.default)
        try:
            values = tuple(_as_float(key, v) for v in value)
        except (TypeError, ConfigError):
            values = None
        if (values is None or len(values) != size or isinstance(value, (str, bytes, dict))
                or not all(math.isfinite(v) for v in values)):
            raise ConfigError(f"{key}: expected a list of {size} finite numbers, got {value!r}")
        return values
    if typ == "str":
        if value is False and meta["choices"] and "off" in meta["choices"]:
            value = "off"  # YAML 1.1 reads an unquoted `off` as false
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        if meta["choices"] and value not in meta["choices"]:
            raise ConfigError(f"{key}: {value!r} is not one of {meta['choices']}")
        return value
    if typ == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
    elif typ == "float":
        value = _as_float(key, value)
    lo, hi = meta["min"], meta["max"]
    if lo is not None and (value < lo or (meta["min_exclusive"] and value == lo)):
        raise ConfigError(f"{key}: {value!r} is out of range, must be {'>' if meta['min_exclusive'] else '>='} {lo}"
                          + (f" and <= {hi}" if hi is not None else ""))
    if hi is not None and value > hi:
        raise ConfigError(f"{key}: {value!r} is out of range, must be <= {hi}")
    return value


def _sections() -> dict[str, type]:
    return {f.name: f.default_factory for f in dataclasses.fields(MapperConfig)}


def config_from_flat(values: Mapping[str, Any]) -> MapperConfig:
    """Build a validated config from ``{"section.key": value}``; missing keys keep their defaults."""
    sections = _sections()
    chosen: dict[str, dict[str, Any]] = {name: {} for name in sections}
    for key, value in values.items():
        section, _, name = key.partition(".")
        if section not in sections:
            raise ConfigError(f"{key}: unknown section {section!r}; known: {sorted(sections)}")
        fields = {f.name: f for f in dataclasses.fields(sections[section])}
        if name not in fields:
            raise ConfigError(f"{key}: unknown key; {section} has {sorted(fields)}")
        chosen[section][name] = _check_value(key, fields[name], value)
    return MapperConfig(**{name: cls(**chosen[name]) for name, cls in sections.items()})


def to_flat(cfg: MapperConfig) -> dict[str, Any]:
    """The config as ``{"section.key": value}`` (the node declares these as ROS parameters)."""
    return {f"{section}.{key}": value for section, values in dataclasses.asdict(cfg).items()
            for key, value in values.items()}


@dataclass(frozen=True)
class SettingSpec:
    """What a setting accepts: its type ("bool", "int", "float", "str", "tuple": a fixed number
    of floats), meaning, bounds (None:
    open; ``min_exclusive``: the minimum itself is refused) and choices."""
    type: str
    help: str
    min: float | None
    max: float | None
    min_exclusive: bool
    choices: list[str] | None


def setting_specs() -> dict[str, SettingSpec]:
    """``{"section.key": SettingSpec}`` of every setting."""
    return {f"{section}.{f.name}": SettingSpec(f.type, f.metadata["help"], f.metadata["min"],
                                               f.metadata["max"], f.metadata["min_exclusive"],
                                               f.metadata["choices"])
            for section, cls in _sections().items() for f in dataclasses.fields(cls)}


def check_setting(key: str, value: Any) -> Any:
    """``value`` validated (and converted: an integer for a float setting) for the setting ``key``;
    ConfigError naming the key otherwise."""
    section, _, name = key.partition(".")
    sections = _sections()
    fields = {f.name: f for f in dataclasses.fields(sections[section])} if section in sections else {}
    if name not in fields:
        raise ConfigError(f"{key}: unknown setting")
    return _check_value(key, fields[name], value)


def describe() -> str:
    """Every key with its default and help text (for --help epilogues and docs)."""
    lines = []
    for section, cls in _sections().items():
        for f in dataclasses.fields(cls):
            lines.append(f"  {section}.{f.name} = {f.default!r}  # {f.metadata['help']}")
    return "\n".join(lines)

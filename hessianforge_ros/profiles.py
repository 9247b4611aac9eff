"""Device profiles: the settings ``node.profile`` gives the node beneath the user's own."""
from __future__ import annotations

from typing import Any

from .config import ConfigError, MapperConfig, check_setting, config_from_flat
from .params_file import read_params

# Settings each device profile (node.profile) gives the node, beneath the user's own.
PROFILES: dict[str, dict[str, Any]] = {
    # the paper's sizes: the defaults above (a GPU trains them at a 10 Hz scan rate)
    "paper": {},
    # two CPU cores, one for the front end (odometry, ingestion), one for training: narrower MLPs
    # and small batches (a step in about 75 ms); rays drawn one per leaf-sized cube of hits, so
    # that they spread over all the surface seen (on the demo street, 2000 rays a scan: F 49.8 ->
    # 64.0 %, recall 33.9 -> 49.1 %), 4000 of them (F 72.7 %; far more samples than training
    # consumes at 10 Hz, 24k a scan against ~2.5k a step, which is what coverage needs); normals
    # cached per leaf-sized voxel, which those rays revisit scan after scan
    # (normals 50 -> 30 ms a scan, F 72.4 %); with sampling.fresh_first (the default), the cubes
    # no scan drew from go first (60 scans of the 64-beam street, bench_coverage: recall 48.3 ->
    # 55.4 %, the TSDF's 53.1 %; precision 97.7 -> 97.0 %); a smaller box re-meshed, less often (a local mesh
    # of the default 25 m box took 8.8 s; beside training and ingestion, meshing slows both);
    # 2000 final steps, which the node runs while no scan comes (about 4 min of a core; against
    # 400, the full method's F on the street / square / hills quality benches 98.2 / 96.6 / 99.0
    # -> 98.5 / 97.3 / 99.2 %, accuracy 1.68 / 2.06 / 1.39 -> 1.50 / 1.89 / 1.28 cm)
    "cpu": {"decoder.hidden_dim": 64, "decoder.latent_dim": 16, "trainer.batch_size": 2048,
            "loss.hessian_samples": 64, "sampling.rays_per_scan": 4000, "sampling.ray_stratum": 0.2,
            "sampling.normal_map_voxel": 0.2, "mesher.local_radius": 15.0,
            "trainer.steps_per_scan": 8, "trainer.final_steps": 2000, "trainer.torch_threads": 1,
            "node.mesh_period": 5.0},
}


def resolve_profile(name: str, cuda: bool) -> str:
    """``node.profile`` -> the profile used: ``auto`` is paper with CUDA, cpu without."""
    if name == "auto":
        return "paper" if cuda else "cpu"
    if name not in PROFILES:
        raise ConfigError(f"node.profile: {name!r} is not one of {['auto', *PROFILES]}")
    return name


def load_settings(path, overrides=None, node_name: str = "mapper") -> tuple[MapperConfig, str]:
    """A params file and overrides resolved as the node resolves them, for the offline tools:
    every setting's default, over it the device profile ``node.profile`` names (auto: paper
    with CUDA, cpu without), over that the file's and the overrides' values; so that one params
    file maps alike live and offline. Returns (the settings, the profile used)."""
    from .device import pick_device

    values = {**read_params(path, node_name), **(overrides or {})}
    where = f"{path}: " if path is not None else ""
    try:
        wanted = check_setting("node.profile", values.get("node.profile", "auto"))
        device = check_setting("trainer.device", values.get("trainer.device", "auto"))
        profile = resolve_profile(wanted, pick_device(device).type == "cuda")
        return config_from_flat({**PROFILES[profile], **values}), profile
    except ConfigError as exc:
        raise ConfigError(f"{where}{exc}") from None

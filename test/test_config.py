"""Typed settings: defaults, params-YAML layouts, and errors that name the key."""
from pathlib import Path

import pytest

from hessianforge_ros.config import ConfigError, MapperConfig, config_from_flat, describe, to_flat
from hessianforge_ros.params_file import load_config, parse_assignments

PARAMS = Path(__file__).resolve().parents[1] / "params"


def write(tmp_path, text):
    path = tmp_path / "p.yaml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("name", sorted(p.name for p in PARAMS.glob("*.yaml")))
def test_shipped_params_files_load(name):
    assert isinstance(load_config(PARAMS / name), MapperConfig)


def test_defaults_round_trip_through_flat_names():
    cfg = MapperConfig()
    assert config_from_flat(to_flat(cfg)) == cfg
    assert "octree.leaf_size" in describe()


def test_nested_and_dotted_keys_with_wildcard_then_node_entry(tmp_path):
    path = write(tmp_path, """
/**:
  ros__parameters:
    octree: {leaf_size: 0.3}
    trainer.steps_per_scan: 7
mapper:
  ros__parameters:
    octree: {levels: 2}
    trainer.steps_per_scan: 9
""")
    cfg = load_config(path)
    assert (cfg.octree.leaf_size, cfg.octree.levels, cfg.trainer.steps_per_scan) == (0.3, 2, 9)


def test_yaml_quirks_are_read_as_meant(tmp_path):
    cfg = load_config(write(tmp_path, "/**:\n  ros__parameters:\n    loss: {hessian_mode: off, hessian_weight: 1e-5}\n"))
    assert cfg.loss.hessian_mode == "off" and cfg.loss.hessian_weight == 1e-5


@pytest.mark.parametrize("body,message", [
    ("octree: {leaf_sise: 0.2}", "octree.leaf_sise: unknown key"),
    ("octre: {leaf_size: 0.2}", "octre.leaf_size: unknown section"),
    ("octree: {leaf_size: -1.0}", "octree.leaf_size: -1.0 is out of range, must be > 0"),
    ("octree: {levels: 2.5}", "octree.levels: expected an integer"),
    ("octree: {levels: 9}", "octree.levels: 9 is out of range, must be <= 8"),
    ("decoder: {kind: mlp}", "decoder.kind: 'mlp' is not one of"),
    ("refine: {enabled: 1}", "refine.enabled: expected true or false"),
    ("trainer: {learning_rate: fast}", "trainer.learning_rate: expected a number, got 'fast'"),
    ("sampling: {min_range: 90.0}", "sampling.min_range (90.0) must be below sampling.max_range"),
    ("node: {base_to_sensor: [0, 0, 1]}", "node.base_to_sensor: expected a list of 6 finite numbers"),
    ("node: {base_to_sensor: [0, 0, 1, 0, 0, .nan]}", "node.base_to_sensor: expected a list of 6 finite"),
    ("node: {base_to_sensor: base_link}", "node.base_to_sensor: expected a list of 6 finite numbers"),
])
def test_bad_values_fail_naming_the_key_and_what_is_allowed(tmp_path, body, message):
    path = write(tmp_path, "/**:\n  ros__parameters:\n    " + body + "\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert message in str(err.value) and str(path) in str(err.value)


def test_a_list_setting_takes_integers_as_the_floats_they_mean(tmp_path):
    cfg = load_config(write(tmp_path, "/**:\n  ros__parameters:\n    node.base_to_sensor: [0, 0, 1, 0, 0.5, 90]\n"))
    assert cfg.node.base_to_sensor == (0.0, 0.0, 1.0, 0.0, 0.5, 90.0)
    assert all(isinstance(v, float) for v in cfg.node.base_to_sensor)


def test_files_without_parameters_for_this_node_are_rejected(tmp_path):
    with pytest.raises(ConfigError, match="no entry for node 'mapper'"):
        load_config(write(tmp_path, "other_node:\n  ros__parameters: {}\n"))
    with pytest.raises(ConfigError, match="cannot read params file"):
        load_config(tmp_path / "missing.yaml")


def test_command_line_assignments_take_yaml_values_and_name_a_bad_item():
    assert parse_assignments(["a.b=10", "c='off'", "d=[1, 2]", "e = x=y"]) == {
        "a.b": 10, "c": "off", "d": [1, 2], "e": "x=y"}
    for item in ("novalue", "=3"):
        with pytest.raises(ConfigError, match=f"--street '{item}': expected KEY=VALUE"):
            parse_assignments([item], "--street")
    with pytest.raises(ConfigError, match="not YAML"):
        parse_assignments(["k=[1, 2"])


def test_offline_tools_read_params_as_the_node_does_with_the_device_profile_beneath(tmp_path):
    from hessianforge_ros.profiles import PROFILES, load_settings

    cpu = PROFILES["cpu"]
    path = write(tmp_path, """
/**:
  ros__parameters:
    node:
      profile: cpu
    trainer:
      steps_per_scan: 3
""")
    cfg, profile = load_settings(path, overrides={"sampling.rays_per_scan": 123})
    assert profile == "cpu"
    assert cfg.decoder.hidden_dim == cpu["decoder.hidden_dim"] != MapperConfig().decoder.hidden_dim
    assert cfg.sampling.ray_stratum == cpu["sampling.ray_stratum"]
    assert cfg.trainer.steps_per_scan == 3 and cfg.sampling.rays_per_scan == 123  # the file's, the override's
    paper, profile = load_settings(path, overrides={"node.profile": "paper"})
    assert profile == "paper" and paper.decoder.hidden_dim == MapperConfig().decoder.hidden_dim
    offline, profile = load_settings(PARAMS / "offline_cpu.yaml")  # its figures: the paper's defaults beneath
    assert profile == "paper" and offline == load_config(PARAMS / "offline_cpu.yaml")
    with pytest.raises(ConfigError, match="node.profile"):
        load_settings(path, overrides={"node.profile": "fast"})

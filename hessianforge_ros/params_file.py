"""Settings as text: ROS 2 params files and command-line ``KEY=VALUE`` items, read into the flat
``{"section.key": value}`` form that :func:`.config.config_from_flat` checks.

Files use the ROS 2 parameter-file layout, so the same YAML feeds the node and the offline tools::

    /**:                      # or the node name, e.g. ``mapper:``
      ros__parameters:
        octree:
          leaf_size: 0.2
        trainer.steps_per_scan: 20   # dotted names work too
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import yaml

from .config import ConfigError, MapperConfig, config_from_flat


def parse_assignments(items: list[str], option: str = "--set") -> dict[str, Any]:
    """Command-line ``KEY=VALUE`` items -> {key: value}, each value in YAML syntax (``10``,
    ``'off'``, ``[1, 2]``). A malformed item raises :class:`ConfigError` naming ``option``."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{option} {item!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise ConfigError(f"{option} {item!r}: the value is not YAML ({exc})") from None
    return out


def flatten(tree: Mapping[str, Any], prefix: str = "", _within: tuple = ()) -> dict[str, Any]:
    """``{"a": {"b": 1}, "c.d": 2}`` -> ``{"a.b": 1, "c.d": 2}``; a mapping that contains itself
    (a YAML alias) raises ConfigError."""
    out: dict[str, Any] = {}
    within = (*_within, id(tree))
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            if id(value) in within:
                raise ConfigError(f"{name}: the mapping contains itself (a YAML alias of its parent)")
            out.update(flatten(value, name + ".", within))
        else:
            out[name] = value
    return out


def load_config(path: str | Path | None, node_name: str = "mapper",
                overrides: Mapping[str, Any] | None = None) -> MapperConfig:
    """Read a ROS 2 params YAML (``/**`` entries first, then ``node_name``'s), apply overrides
    (every other setting at its default; ``profiles.load_settings`` puts the device profile
    beneath them, as the node does)."""
    values = {**read_params(path, node_name), **(overrides or {})}
    try:
        return config_from_flat(values)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}" if path is not None else str(exc)) from None


def read_params(path: str | Path | None, node_name: str = "mapper") -> dict[str, Any]:
    """The flat settings a ROS 2 params YAML gives (``/**`` entries first, then ``node_name``'s),
    not yet checked; {} without a file."""
    values: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        try:
            doc = yaml.safe_load(path.read_text()) or {}
        except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
            raise ConfigError(f"{path}: cannot read params file: {exc}") from exc
        if not isinstance(doc, Mapping):
            raise ConfigError(f"{path}: expected a mapping of node names to ros__parameters")
        known = ("/**", node_name, "/" + node_name, "/**/" + node_name)
        for entry in known:
            if entry in doc:
                body = doc[entry]
                if not isinstance(body, Mapping) or "ros__parameters" not in body:
                    raise ConfigError(f"{path}: entry {entry!r} has no ros__parameters mapping")
                params = body["ros__parameters"] or {}
                if not isinstance(params, Mapping):
                    raise ConfigError(f"{path}: {entry}.ros__parameters must be a mapping")
                try:
                    values.update(flatten(params))
                except ConfigError as exc:
                    raise ConfigError(f"{path}: {exc}") from None
        others = [k for k in doc if k not in known]
        if others and not any(k in doc for k in known):
            raise ConfigError(f"{path}: no entry for node {node_name!r} or '/**' (found {others})")
    return values

"""The mapper's settings as ROS parameters: each declared with its meaning, type and range from the
typed settings (``config.setting_specs``), read-only unless it acts at once (``LIVE_SETTINGS``)."""
from __future__ import annotations

import math

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType

from .config import SettingSpec

# Parameters every rclpy node may carry; they are not mapper settings.
ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")
ROS_OWN_PREFIXES = ("qos_overrides.",)

# settings that act at once when set at run time (the rest are read at start and read-only)
LIVE_SETTINGS = frozenset({
    "node.mesh_period", "node.mesh_resolution", "node.min_share", "node.shutdown_timeout",
    "node.save_on_shutdown", "node.shutdown_save", "node.position_covariance", "node.orientation_covariance", "node.publish_tf",
    "node.path_period", "node.path_spacing",
    "trainer.steps_per_scan", "trainer.final_steps", "refine.enabled", "refine.iterations",
    "refine.step", "refine.gate_scale", "refine.tolerance", "refine.feature_preserving",
    "refine.feature_angle"})
_TYPES = {"bool": ParameterType.PARAMETER_BOOL, "int": ParameterType.PARAMETER_INTEGER,
          "float": ParameterType.PARAMETER_DOUBLE, "str": ParameterType.PARAMETER_STRING,
          "tuple": ParameterType.PARAMETER_DOUBLE_ARRAY}


def descriptor(key: str, spec: SettingSpec) -> ParameterDescriptor:
    """The ROS parameter descriptor of a setting: its meaning, type, range, choices, and whether
    it can be set at run time."""
    d = ParameterDescriptor(description=spec.help, type=_TYPES[spec.type], read_only=key not in LIVE_SETTINGS)
    notes = []
    if spec.choices:
        notes.append(f"one of {', '.join(spec.choices)}")
    if spec.min_exclusive:
        notes.append(f"above {spec.min}")
    if spec.type == "float" and (spec.min is not None or spec.max is not None):
        d.floating_point_range = [FloatingPointRange(
            from_value=float(spec.min) if spec.min is not None else -math.inf,
            to_value=float(spec.max) if spec.max is not None else math.inf, step=0.0)]
    elif spec.type == "int" and (spec.min is not None or spec.max is not None):
        d.integer_range = [IntegerRange(from_value=int(spec.min) if spec.min is not None else -2**63,
                                        to_value=int(spec.max) if spec.max is not None else 2**63 - 1,
                                        step=0)]
    d.additional_constraints = "; ".join(notes)
    return d


def is_ros_parameter(name: str) -> bool:
    """Parameters rclpy itself declares or reads (not mapper settings)."""
    return name in ROS_OWN_PARAMETERS or name.startswith(ROS_OWN_PREFIXES)

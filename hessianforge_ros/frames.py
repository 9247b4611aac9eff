"""The node's coordinate frames, as REP-105 names them, and the map's poses expressed in them.

The map's own frame ("world") is the sensor's frame at the first scan: the mapper's poses are
T_world_sensor. A robot's TF tree wants the body instead::

    map --(identity: no loop closure)--> odom --(one per scan)--> base --(static)--> sensor

with ``odom`` the base's frame at the first scan. With the mount E = T_base_sensor,

    T_odom_world = E,    T_odom_base = E @ T_world_sensor @ inv(E).

When the base is the sensor (the default: no base frame named) E is the identity and the map's
frame is ``odom``. Lengths are metres, angles degrees.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


def mount_matrix(xyz_rpy) -> np.ndarray:
    """(x, y, z, roll, pitch, yaw): metres and degrees, the rotations about the fixed x, y, z axes
    in that order (ROS's convention) -> (4, 4) float64 transform."""
    values = np.asarray(xyz_rpy, dtype=np.float64).reshape(-1)
    if values.shape != (6,) or not np.isfinite(values).all():
        raise ValueError(f"a mount is 6 finite numbers (x y z in m, roll pitch yaw in degrees), got {xyz_rpy!r}")
    transform = np.eye(4)
    transform[:3, :3] = Rotation.from_euler("xyz", values[3:], degrees=True).as_matrix()
    transform[:3, 3] = values[:3]
    return transform


@dataclass(frozen=True)
class Frames:
    """Frame names of the node's outputs and the sensor's mount on the base."""
    map: str
    odom: str
    base: str
    sensor: str
    mount: np.ndarray  # (4, 4) T_base_sensor; the identity when base == sensor

    @classmethod
    def for_sensor(cls, sensor: str, map_frame: str, odom_frame: str, base_frame: str,
                   base_to_sensor) -> "Frames":
        """The frames once the sensor's frame is known (a cloud's ``header.frame_id``): the base
        is ``base_frame``, or the sensor itself when that is empty (then the mount is ignored)."""
        names = {"map frame": map_frame, "odom frame": odom_frame, "sensor frame": sensor}
        for what, name in names.items():
            if not name:
                raise ValueError(f"the {what} is empty")
        base = base_frame or sensor
        if len({map_frame, odom_frame, base}) < 3:
            raise ValueError(f"map, odom and base frames must differ, got {map_frame!r}, "
                             f"{odom_frame!r}, {base!r}")
        mount = np.eye(4) if base == sensor else mount_matrix(base_to_sensor)
        return cls(map_frame, odom_frame, base, sensor, mount)

    @property
    def has_mount(self) -> bool:
        """Whether base and sensor are different frames (a static base -> sensor transform)."""
        return self.base != self.sensor

    def base_pose(self, sensor_pose) -> np.ndarray:
        """(4, 4) T_world_sensor (the map's pose of a scan) -> (4, 4) T_odom_base."""
        return self.mount @ np.asarray(sensor_pose, dtype=np.float64) @ np.linalg.inv(self.mount)

    def to_odom(self, points) -> np.ndarray:
        """(N, 3) points in the map's frame (m) -> (N, 3) float64 in ``odom`` (and ``map``)."""
        points = np.asarray(points, dtype=np.float64)
        if self.base == self.sensor:
            return points
        return points @ self.mount[:3, :3].T + self.mount[:3, 3]

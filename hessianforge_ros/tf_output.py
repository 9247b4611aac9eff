"""The node's frames on TF (REP-105): ``map -> odom`` (identity, /tf_static), ``odom -> base`` for
every pose (/tf) and ``base -> sensor`` (/tf_static) when the base is not the sensor.

The frames themselves (names, the mount, the poses in them) are :mod:`hessianforge_ros.frames`;
this holds the two publishers. The sensor's frame is the first cloud's ``header.frame_id``
(``node.sensor_frame`` when it names none). Without ``tf2_msgs`` in the environment nothing is
published on TF and the node says so at start.
"""
from __future__ import annotations

import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from msg_adapters.poses import matrix_to_transform, time_to_seconds

from .config import NodeConfig
from .frames import Frames

try:
    from tf2_msgs.msg import TFMessage
except ImportError:  # a ROS 2 without tf2_msgs: `make build` builds it into the environment
    TFMessage = None

# tf2_ros's broadcaster profiles: /tf keeps 100 messages, /tf_static latches its last one (which
# must hold every static transform of the node)
TF_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.VOLATILE)
TF_STATIC_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)
NO_TF = ("tf2_msgs is not installed here: no transforms are published (`make build` builds it into "
         "the environment; a full ROS 2 install has it)")


def frames_for(ncfg: NodeConfig, sensor: str) -> Frames:
    """The node's frames with ``sensor`` as the sensor's frame (ValueError naming a bad frame)."""
    return Frames.for_sensor(sensor or ncfg.sensor_frame, ncfg.map_frame, ncfg.odom_frame,
                             ncfg.base_frame, ncfg.base_to_sensor)


class TfOutput:
    """Frames and transforms of the ``mapper`` node; ``ncfg`` is read at each pose, so that a
    live change of ``node.publish_tf`` acts at once."""

    def __init__(self, node, ncfg: NodeConfig):
        self.node, self.ncfg = node, ncfg
        self.frames = frames_for(ncfg, "")  # ValueError; the sensor's name is provisional
        self.sensor_known = False
        self.available = TFMessage is not None
        self._static = []
        if not self.available:
            self._tf_pub = self._static_pub = None
            return
        self._tf_pub = node.create_publisher(TFMessage, "/tf", TF_QOS)
        self._static_pub = node.create_publisher(TFMessage, "/tf_static", TF_STATIC_QOS)
        if ncfg.publish_map_to_odom:
            self._add_static(np.eye(4), self.frames.map, self.frames.odom)

    def _add_static(self, transform, parent: str, child: str) -> None:
        stamp = time_to_seconds(self.node.get_clock().now().to_msg())
        self._static.append(matrix_to_transform(transform, stamp, parent, child))
        self._static_pub.publish(TFMessage(transforms=list(self._static)))

    def sensor_seen(self, frame_id: str) -> str | None:
        """A cloud's frame: the first one fixes the sensor frame (and publishes the mount);
        returns a warning when a later cloud names another frame (it is mapped as the sensor's)."""
        sensor = frame_id or self.ncfg.sensor_frame
        if self.sensor_known:
            if sensor != self.frames.sensor:
                return (f"a cloud in frame '{sensor}': the map's sensor frame is '{self.frames.sensor}' "
                        "(the first cloud's); it is mapped as if it were")
            return None
        self.frames = frames_for(self.ncfg, sensor)  # ValueError: the sensor's is an output frame
        self.sensor_known = True
        if self.available and self.frames.has_mount and self.ncfg.publish_tf:
            self._add_static(self.frames.mount, self.frames.base, self.frames.sensor)
        return None

    def publish_pose(self, base_pose, stamp) -> None:
        """``odom -> base`` at ``stamp`` (builtin_interfaces/Time) on /tf, when publishing TF."""
        if not (self.available and self.ncfg.publish_tf):
            return
        msg = matrix_to_transform(base_pose, 0.0, self.frames.odom, self.frames.base)
        msg.header.stamp = stamp
        self._tf_pub.publish(TFMessage(transforms=[msg]))

    def describe(self) -> str:
        """One line for the start-up log."""
        if not self.available:
            return NO_TF
        f, n = self.frames, self.ncfg
        base = f.base if n.base_frame else "the sensor's frame (each cloud's)"
        tf = [f"{f.map} -> {f.odom} (identity, /tf_static)"] if n.publish_map_to_odom else []
        if n.publish_tf:
            tf.append(f"{f.odom} -> {base} per scan (/tf)")
            if n.base_frame:
                tf.append(f"{f.base} -> sensor (/tf_static, node.base_to_sensor)")
        return f"TF: {', '.join(tf) if tf else 'none (node.publish_tf and node.publish_map_to_odom off)'}"

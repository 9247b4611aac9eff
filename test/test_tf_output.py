"""The node's TF output without a running ROS graph: a stand-in node records what is published."""
import numpy as np
import pytest
from builtin_interfaces.msg import Time

from hessianforge_ros import tf_output
from hessianforge_ros.config import NodeConfig
from hessianforge_ros.frames import mount_matrix
from hessianforge_ros.tf_output import NO_TF, TfOutput
from msg_adapters.poses import transform_to_matrix


class Recorder:
    def __init__(self):
        self.messages = []

    def publish(self, msg):
        self.messages.append(msg)


class StandInNode:
    """What TfOutput uses of an rclpy node: publishers by topic and a clock."""

    def __init__(self):
        self.topics = {}

    def create_publisher(self, kind, topic, qos):
        return self.topics.setdefault(topic, Recorder())

    def get_clock(self):
        class Clock:
            def now(self):
                class Stamp:
                    def to_msg(self):
                        return Time(sec=5)
                return Stamp()
        return Clock()


def edges(message):
    return {(t.header.frame_id, t.child_frame_id): transform_to_matrix(t) for t in message.transforms}


def test_static_transforms_grow_into_one_latched_message_and_poses_go_to_tf():
    node = StandInNode()
    mount = (0.2, 0.0, 1.0, 0.0, 0.0, 45.0)
    out = TfOutput(node, NodeConfig(base_frame="base_link", base_to_sensor=mount))
    static = node.topics["/tf_static"].messages
    assert len(static) == 1 and set(edges(static[-1])) == {("map", "odom")}
    assert out.sensor_seen("os_sensor") is None
    latest = edges(static[-1])  # the latched message holds every static transform
    assert set(latest) == {("map", "odom"), ("base_link", "os_sensor")}
    np.testing.assert_allclose(latest[("base_link", "os_sensor")], mount_matrix(mount), atol=1e-12)
    np.testing.assert_allclose(latest[("map", "odom")], np.eye(4))
    warning = out.sensor_seen("other_lidar")
    assert "other_lidar" in warning and "os_sensor" in warning
    assert len(static) == 2  # no new static transform for a stray cloud

    pose = mount_matrix([1.0, 2.0, 0.0, 0.0, 0.0, 30.0])
    out.publish_pose(pose, Time(sec=7, nanosec=5))
    (sent,) = node.topics["/tf"].messages[-1].transforms
    assert (sent.header.frame_id, sent.child_frame_id, sent.header.stamp.sec) == ("odom", "base_link", 7)
    np.testing.assert_allclose(transform_to_matrix(sent), pose, atol=1e-12)
    out.ncfg.publish_tf = False  # a live `ros2 param set` acts at the next pose
    out.publish_pose(pose, Time(sec=8))
    assert len(node.topics["/tf"].messages) == 1


def test_the_sensor_as_base_publishes_no_mount_and_a_cloud_in_an_output_frame_is_refused():
    node = StandInNode()
    out = TfOutput(node, NodeConfig(publish_map_to_odom=False))
    assert "/tf_static" not in node.topics or not node.topics["/tf_static"].messages
    with pytest.raises(ValueError, match="must differ"):
        out.sensor_seen("odom")
    assert out.sensor_seen("") is None  # no frame named: node.sensor_frame
    assert (out.frames.base, out.frames.sensor, out.frames.has_mount) == ("lidar", "lidar", False)
    assert not node.topics["/tf_static"].messages


def test_without_tf2_msgs_nothing_is_published_and_the_node_says_why(monkeypatch):
    monkeypatch.setattr(tf_output, "TFMessage", None)
    node = StandInNode()
    out = TfOutput(node, NodeConfig())
    assert not out.available and out.describe() == NO_TF and not node.topics
    assert out.sensor_seen("lidar") is None
    out.publish_pose(np.eye(4), Time())
    assert not node.topics

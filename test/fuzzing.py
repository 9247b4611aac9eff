"""Hypothesis strategies for malformed and hostile input, shared by the fuzz tests and the node test
(which replays a sample of them over DDS).

A fuzzed PointCloud2 is a plain namespace with the attributes ``read_cloud`` reads, every number in
the range of its ROS type (so that each one also fits an rclpy message): either built from
scratch (random fields, sizes and bytes) or a well-formed cloud of hostile values (NaN, inf, huge,
zero) that is then damaged (truncated, resized, re-typed, byte order flipped).
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from hypothesis import HealthCheck, Phase, given, settings, strategies as st

from msg_adapters.point_cloud2 import make_cloud_fields

FIELD_NAMES = ["x", "y", "z", "intensity", "i", "t", "time", "timestamp", "offset_time", "ring",
               "line", "reflectivity", ""]
HOSTILE_FLOATS = [0.0, -0.0, np.nan, np.inf, -np.inf, 1e38, -1e38, 3.4e38, 1e-45, 1e12, 5.0, -5.0]


def _header(draw):
    stamp = SimpleNamespace(sec=draw(st.integers(-2**31, 2**31 - 1)),
                            nanosec=draw(st.integers(0, 999_999_999)))
    return SimpleNamespace(stamp=stamp, frame_id=draw(st.sampled_from(["lidar", "", "os_sensor"])))


@st.composite
def raw_clouds(draw):
    """Random fields, sizes and bytes: mostly nonsense."""
    fields = [SimpleNamespace(name=draw(st.sampled_from(FIELD_NAMES)), offset=draw(st.integers(0, 40)),
                              datatype=draw(st.integers(0, 10)), count=draw(st.integers(0, 3)))
              for _ in range(draw(st.integers(0, 8)))]
    height, width = draw(st.integers(0, 4)), draw(st.integers(0, 16))
    point_step = draw(st.integers(0, 48))
    row_step = draw(st.one_of(st.just(width * point_step), st.integers(0, 800)))
    size = draw(st.one_of(st.just(height * row_step), st.integers(0, 4000)))
    data = draw(st.binary(min_size=size, max_size=size))
    return SimpleNamespace(header=_header(draw), height=height, width=width, fields=fields,
                           is_bigendian=draw(st.booleans()), point_step=point_step, row_step=row_step,
                           data=data, is_dense=draw(st.booleans()))


@st.composite
def damaged_clouds(draw):
    """A well-formed cloud of hostile values, then (mostly) one kind of damage."""
    n = draw(st.integers(0, 60))
    values = st.one_of(st.sampled_from(HOSTILE_FLOATS), st.floats(-200.0, 200.0, width=32))
    xyz = np.array(draw(st.lists(st.tuples(values, values, values), min_size=n, max_size=n)),
                   dtype=np.float32).reshape(n, 3)
    times = (np.array(draw(st.lists(st.sampled_from([0.0, 0.05, np.nan, np.inf, -1e12, 1e15, 1.7e9]),
                                    min_size=n, max_size=n)), dtype=np.float32)
             if draw(st.booleans()) else None)
    ring = np.array(draw(st.lists(st.integers(0, 65535), min_size=n, max_size=n)), np.uint16) \
        if draw(st.booleans()) else None
    field_tuples, point_step, data = make_cloud_fields(xyz, None, times, ring)
    fields = [SimpleNamespace(name=name, offset=offset, datatype=datatype, count=count)
              for name, offset, datatype, count in field_tuples]
    msg = SimpleNamespace(header=_header(draw), height=1, width=n, fields=fields, is_bigendian=False,
                          point_step=point_step, row_step=point_step * n, data=data, is_dense=False)
    damage = draw(st.sampled_from(["none", "truncate", "organise", "steps", "retype", "endian",
                                   "drop_field", "duplicate_field", "offset"]))
    if damage == "truncate":
        msg.data = data[:draw(st.integers(0, max(len(data) - 1, 0)))]
    elif damage == "organise":  # an organised cloud, sizes right or not
        height = draw(st.integers(1, 6))
        msg.height, msg.width = height, draw(st.one_of(st.just(n // height), st.integers(0, 40)))
        msg.row_step = point_step * msg.width
    elif damage == "steps":
        msg.point_step = draw(st.integers(0, 40))
        msg.row_step = draw(st.integers(0, 2000))
    elif damage == "retype" and fields:
        draw(st.sampled_from(fields)).datatype = draw(st.integers(0, 10))
    elif damage == "endian":
        msg.is_bigendian = True
    elif damage == "drop_field" and fields:
        fields.remove(draw(st.sampled_from(fields)))
    elif damage == "duplicate_field" and fields:
        fields.append(SimpleNamespace(**vars(draw(st.sampled_from(fields)))))
    elif damage == "offset" and fields:
        draw(st.sampled_from(fields)).offset = draw(st.integers(0, 64))
    return msg


def fuzzed_clouds():
    return st.one_of(raw_clouds(), damaged_clouds())


def sample(strategy, count: int) -> list:
    """``count`` values of ``strategy``, the same ones at every run (for tests that replay them)."""
    out = []

    @settings(max_examples=count, database=None, derandomize=True, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck), deadline=None)
    @given(strategy)
    def collect(value):
        out.append(value)

    collect()
    return out[:count]


def to_rclpy(msg):
    """A fuzzed cloud as an rclpy sensor_msgs/PointCloud2."""
    from sensor_msgs.msg import PointCloud2, PointField

    out = PointCloud2(height=msg.height, width=msg.width, is_bigendian=msg.is_bigendian,
                      point_step=msg.point_step, row_step=msg.row_step, data=bytes(msg.data),
                      is_dense=bool(msg.is_dense))
    out.header.stamp.sec, out.header.stamp.nanosec = msg.header.stamp.sec, msg.header.stamp.nanosec
    out.header.frame_id = msg.header.frame_id
    out.fields = [PointField(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
                  for f in msg.fields]
    return out

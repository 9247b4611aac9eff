"""PointCloud2 decoding/encoding: round trips, sensor layouts, byte layouts, malformed messages."""
from types import SimpleNamespace

import numpy as np
import pytest

from msg_adapters.point_cloud2 import CloudError, make_cloud_fields, read_cloud, to_point_cloud2

STAMP_SEC, STAMP_NSEC = 1_700_000_000, 250_000_000
STAMP = STAMP_SEC + STAMP_NSEC * 1e-9
DATATYPE = {("i", 1): 1, ("u", 1): 2, ("i", 2): 3, ("u", 2): 4, ("i", 4): 5, ("u", 4): 6,
            ("f", 4): 7, ("f", 8): 8}


def cloud_msg(records, row_pad=0, fill=0xFF, **overrides):
    """A duck-typed PointCloud2 over a structured array of shape (H, W) (or (W,)).

    ``row_pad`` bytes of ``fill`` are appended to each row; structured-dtype padding between fields
    is also set to ``fill`` so that reading it would show.
    """
    records = np.atleast_2d(records)
    height, width = records.shape
    point_step = records.dtype.itemsize
    raw = np.full((height, width * point_step + row_pad), fill, dtype=np.uint8)
    flat = raw[:, :width * point_step].reshape(height, width, point_step)
    for name, (sub, offset) in records.dtype.fields.items():
        column = np.ascontiguousarray(records[name]).view(np.uint8)
        flat[:, :, offset:offset + sub.itemsize] = column.reshape(height, width, sub.itemsize)
    fields = [SimpleNamespace(name=name, offset=offset, count=1,
                              datatype=DATATYPE[(sub.kind, sub.itemsize)])
              for name, (sub, offset) in records.dtype.fields.items()]
    msg = SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=STAMP_SEC, nanosec=STAMP_NSEC),
                               frame_id="lidar"),
        height=height, width=width, fields=fields, point_step=point_step,
        row_step=width * point_step + row_pad, data=raw.tobytes(),
        is_bigendian=records.dtype[0].byteorder == ">", is_dense=False)
    for key, value in overrides.items():
        setattr(msg, key, value)
    return msg


def layout(specs, itemsize=None):
    """Structured dtype from [(name, format, offset)], with an optional padded itemsize."""
    names, formats, offsets = zip(*specs)
    spec = {"names": names, "formats": formats, "offsets": offsets}
    if itemsize:
        spec["itemsize"] = itemsize
    return np.dtype(spec)


def random_xyz(rng, n):
    return rng.uniform(-50, 50, size=(n, 3)).astype(np.float32)


def fill(dtype, xyz, **columns):
    rec = np.zeros(len(xyz), dtype=dtype)
    rec["x"], rec["y"], rec["z"] = xyz.T
    for name, values in columns.items():
        rec[name] = values
    return rec


def test_round_trip_rclpy_message():
    rng = np.random.default_rng(0)
    xyz = random_xyz(rng, 500)
    intensity = rng.uniform(0, 255, 500)
    times = np.linspace(0.0, 0.1, 500)
    ring = rng.integers(0, 128, 500)
    msg = to_point_cloud2(xyz, STAMP, "velo", intensity=intensity, times=times, ring=ring)
    assert (msg.height, msg.width, msg.row_step) == (1, 500, 500 * msg.point_step)
    assert msg.is_dense and not msg.is_bigendian
    assert msg.header.stamp.sec == STAMP_SEC and msg.header.stamp.nanosec == STAMP_NSEC
    cloud = read_cloud(msg)
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_allclose(cloud.intensity, intensity, rtol=1e-6)
    np.testing.assert_allclose(cloud.times, times, atol=1e-8)
    np.testing.assert_array_equal(cloud.ring, ring)
    assert cloud.ring.dtype == np.uint16 and cloud.times.dtype == np.float64
    assert cloud.stamp == pytest.approx(STAMP, abs=1e-6)
    assert (cloud.frame_id, cloud.dropped) == ("velo", 0)


def test_make_cloud_fields_layout_and_shape_errors():
    fields, step, data = make_cloud_fields(np.zeros((3, 3)), times=np.zeros(3))
    assert fields == [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("time", 12, 7, 1)]
    assert step == 16 and len(data) == 48
    _, step, _ = make_cloud_fields(np.zeros((3, 3)), ring=np.zeros(3))
    assert step == 16  # 14 bytes rounded up to a multiple of 4
    with pytest.raises(ValueError, match="xyz"):
        make_cloud_fields(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="intensity"):
        make_cloud_fields(np.zeros((3, 3)), intensity=np.zeros(4))


def test_rosbags_message_is_read():
    from rosbags.typesys import Stores, get_typestore

    types = get_typestore(Stores.ROS2_JAZZY).types
    xyz = random_xyz(np.random.default_rng(1), 40)
    fields, step, data = make_cloud_fields(xyz, intensity=np.arange(40.0))
    header = types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](sec=STAMP_SEC, nanosec=STAMP_NSEC),
        frame_id="os_sensor")
    msg = types["sensor_msgs/msg/PointCloud2"](
        header=header, height=1, width=40,
        fields=[types["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=c)
                for n, o, d, c in fields],
        is_bigendian=False, point_step=step, row_step=40 * step,
        data=np.frombuffer(data, dtype=np.uint8), is_dense=True)
    cloud = read_cloud(msg)
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_array_equal(cloud.intensity, np.arange(40.0))
    assert cloud.frame_id == "os_sensor" and cloud.times is None and cloud.ring is None


@pytest.mark.parametrize("fmt", ["<f4", "<f8"])
def test_xyz_only_float32_and_float64(fmt):
    xyz = random_xyz(np.random.default_rng(2), 100).astype(fmt)
    dtype = layout([("x", fmt, 0), ("y", fmt, np.dtype(fmt).itemsize),
                    ("z", fmt, 2 * np.dtype(fmt).itemsize)])
    cloud = read_cloud(cloud_msg(fill(dtype, xyz)))
    assert cloud.xyz.dtype == np.float32 and cloud.xyz.shape == (100, 3)
    np.testing.assert_array_equal(cloud.xyz, xyz.astype(np.float32))
    assert cloud.intensity is None and cloud.times is None and cloud.ring is None


def test_intensity_names():
    xyz = random_xyz(np.random.default_rng(3), 10)
    short = layout([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("i", "<u2", 12)])
    cloud = read_cloud(cloud_msg(fill(short, xyz, i=np.arange(10))))
    np.testing.assert_array_equal(cloud.intensity, np.arange(10, dtype=np.float32))
    only_reflectivity = layout([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8),
                                ("reflectivity", "<u2", 12)])
    assert read_cloud(cloud_msg(fill(only_reflectivity, xyz))).intensity is None


RELATIVE = np.linspace(-0.01, 0.09, 64)  # s, also negative (end-of-scan stamping)
SHIFTED = RELATIVE + 0.01  # s, non-negative for unsigned fields
TIME_CASES = {  # id: (format, raw field values, expected relative seconds, tolerance s)
    "uint32_ns": ("<u4", np.round(SHIFTED * 1e9), SHIFTED, 1e-9),
    "int32_ns": ("<i4", np.round(RELATIVE * 1e9), RELATIVE, 1e-9),
    "uint16_ns": ("<u2", np.arange(64) * 1000, np.arange(64) * 1e-6, 1e-12),
    "float32_s": ("<f4", RELATIVE, RELATIVE, 1e-8),
    "float64_s": ("<f8", RELATIVE, RELATIVE, 1e-12),
    "float64_absolute_s": ("<f8", STAMP + RELATIVE, RELATIVE, 1e-6),
    "float64_absolute_ns": ("<f8", (STAMP + RELATIVE) * 1e9, RELATIVE, 1e-6),
}


@pytest.mark.parametrize("name", ["t", "time", "timestamp", "offset_time"])
@pytest.mark.parametrize("case", TIME_CASES.values(), ids=TIME_CASES.keys())
def test_time_fields(name, case):
    fmt, raw, expected, atol = case
    xyz = random_xyz(np.random.default_rng(4), len(RELATIVE))
    dtype = layout([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), (name, fmt, 16)], 24)
    cloud = read_cloud(cloud_msg(fill(dtype, xyz, **{name: raw})))
    np.testing.assert_allclose(cloud.times, expected, rtol=0, atol=atol)


def test_time_name_priority():
    xyz = random_xyz(np.random.default_rng(5), 4)
    dtype = layout([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("timestamp", "<f8", 12),
                    ("t", "<u4", 20)])
    cloud = read_cloud(cloud_msg(fill(dtype, xyz, timestamp=STAMP + 5.0, t=[1, 2, 3, 4])))
    np.testing.assert_allclose(cloud.times, [1e-9, 2e-9, 3e-9, 4e-9])


def test_big_endian():
    rng = np.random.default_rng(6)
    xyz = random_xyz(rng, 50)
    dtype = layout([("x", ">f8", 0), ("y", ">f8", 8), ("z", ">f8", 16), ("intensity", ">f4", 24),
                    ("t", ">u4", 28), ("ring", ">u2", 32)], 36)
    rec = fill(dtype, xyz, intensity=np.arange(50), t=np.arange(50) * 1000, ring=np.arange(50))
    msg = cloud_msg(rec)
    assert msg.is_bigendian
    cloud = read_cloud(msg)
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_array_equal(cloud.intensity, np.arange(50))
    np.testing.assert_allclose(cloud.times, np.arange(50) * 1e-6)
    np.testing.assert_array_equal(cloud.ring, np.arange(50))


def test_padded_point_step_row_step_organised():
    rng = np.random.default_rng(7)
    height, width = 5, 13
    xyz = random_xyz(rng, height * width)
    dtype = layout([("intensity", "<f4", 3), ("x", "<f4", 9), ("y", "<f4", 13), ("z", "<f4", 17)],
                   40)  # unaligned fields, padding before, between and after
    rec = fill(dtype, xyz, intensity=np.arange(height * width)).reshape(height, width)
    msg = cloud_msg(rec, row_pad=7)  # rows padded too, with 0xFF (NaN bit patterns)
    assert msg.row_step == width * 40 + 7 and len(msg.data) == height * msg.row_step
    cloud = read_cloud(msg)
    np.testing.assert_array_equal(cloud.xyz, xyz)  # row-major order kept
    np.testing.assert_array_equal(cloud.intensity, np.arange(height * width))
    assert cloud.dropped == 0


def test_invalid_points_dropped_and_counted():
    xyz = random_xyz(np.random.default_rng(8), 10)
    xyz[1, 0] = np.nan
    xyz[4, 2] = np.inf
    xyz[6] = 0.0
    dtype = layout([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "<f4", 12)])
    msg = cloud_msg(fill(dtype, xyz, intensity=np.arange(10)))
    cloud = read_cloud(msg)
    keep = [0, 2, 3, 5, 7, 8, 9]
    assert cloud.dropped == 3
    np.testing.assert_array_equal(cloud.xyz, xyz[keep])
    np.testing.assert_array_equal(cloud.intensity, keep)
    assert read_cloud(msg, drop_zero=False).dropped == 2


def test_velodyne_vlp16_layouts():
    """velodyne_pointcloud: x y z intensity float32, ring uint16, time float32 s (22 B or 32 B)."""
    rng = np.random.default_rng(9)
    n = 16 * 180
    xyz = random_xyz(rng, n)
    ring = np.tile(np.arange(16), n // 16)
    times = np.repeat(np.linspace(0.0, 0.0999, n // 16), 16)
    for step in (22, 32):
        dtype = layout([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8),
                        ("intensity", "<f4", 12), ("ring", "<u2", 16), ("time", "<f4", 18)], step)
        cloud = read_cloud(cloud_msg(fill(dtype, xyz, intensity=rng.uniform(0, 100, n),
                                          ring=ring, time=times)))
        np.testing.assert_array_equal(cloud.ring, ring)
        np.testing.assert_allclose(cloud.times, times, atol=1e-7)
        assert cloud.xyz.shape == (n, 3)


def test_ouster_os1_organised_2048x64():
    """ouster_ros point: x y z (+4 pad) intensity f4, t u4 ns, reflectivity u2, ring u2,
    ambient u2, range u4, point_step 48; no-return beams are written as zeros."""
    rng = np.random.default_rng(10)
    height, width = 64, 2048
    n = height * width
    dtype = layout([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8), ("intensity", "<f4", 16),
                    ("t", "<u4", 20), ("reflectivity", "<u2", 24), ("ring", "<u2", 26),
                    ("ambient", "<u2", 28), ("range", "<u4", 32)], 48)
    xyz = random_xyz(rng, n)
    no_return = rng.random(n) < 0.1
    xyz[no_return] = 0.0
    t = np.tile(np.arange(width, dtype=np.uint32) * 48_828, height)  # 100 ms sweep, ns
    ring = np.repeat(np.arange(height), width)
    rec = fill(dtype, xyz, intensity=rng.uniform(0, 1000, n), t=t, reflectivity=7, ring=ring,
               ambient=3, range=rng.integers(0, 100_000, n)).reshape(height, width)
    cloud = read_cloud(cloud_msg(rec))
    assert cloud.dropped == int(no_return.sum())
    np.testing.assert_array_equal(cloud.xyz, xyz[~no_return])
    np.testing.assert_allclose(cloud.times, t[~no_return] * 1e-9)
    np.testing.assert_array_equal(cloud.ring, ring[~no_return])
    assert cloud.times.max() < 0.1


def test_livox_absolute_timestamps():
    """livox_ros_driver2: x y z intensity f4, tag u1, line u1, timestamp f8 absolute (26 B)."""
    rng = np.random.default_rng(11)
    n = 1000
    xyz = random_xyz(rng, n)
    relative = np.sort(rng.uniform(0, 0.1, n))
    for absolute in ((STAMP + relative) * 1e9, STAMP + relative):  # ns, then s
        dtype = layout([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8),
                        ("intensity", "<f4", 12), ("tag", "u1", 16), ("line", "u1", 17),
                        ("timestamp", "<f8", 18)])
        assert dtype.itemsize == 26
        cloud = read_cloud(cloud_msg(fill(dtype, xyz, intensity=5, tag=16, line=np.arange(n) % 6,
                                          timestamp=absolute)))
        np.testing.assert_allclose(cloud.times, relative, atol=1e-6)
        np.testing.assert_array_equal(cloud.ring, np.arange(n) % 6)


XYZ = layout([("x", "<f4", 0), ("y", "<f4", 4), ("z", "<f4", 8)])


def good_msg(n=4):
    return cloud_msg(fill(XYZ, np.ones((n, 3), np.float32)))


def field(name, offset, datatype=7):
    return SimpleNamespace(name=name, offset=offset, datatype=datatype, count=1)


@pytest.mark.parametrize("overrides,message", [
    ({"fields": [field("y", 4), field("z", 8)]}, "missing field.*x"),
    ({"point_step": 8, "row_step": 32}, "'z' spans bytes 8..12 but point_step is 8"),
    ({"fields": [field("x", 0), field("y", 4), field("z", 8, 9)]}, "'z' has datatype 9"),
    ({"fields": [field("x", 0), field("y", 4), field("z", 8), field("t", 8, 0)]},
     "'t' has unknown datatype 0"),
    ({"fields": [field("x", 0), field("y", 4), field("z", 8), field("x", 0)]}, "'x' appears twice"),
    ({"width": 0, "row_step": 0, "data": b""}, "empty cloud"),
    ({"row_step": 40}, "row_step 40 < width 4 \\* point_step 12"),
    ({"data": bytes(47)}, "truncated: 47 bytes < height 1 \\* row_step 48"),
    ({"data": [0] * 48}, "not a byte buffer"),
])
def test_malformed_messages(overrides, message):
    msg = good_msg()
    for key, value in overrides.items():
        setattr(msg, key, value)
    with pytest.raises(CloudError, match=message):
        read_cloud(msg)


def test_all_nan_and_all_zero_clouds():
    nan = cloud_msg(fill(XYZ, np.full((5, 3), np.nan, np.float32)))
    with pytest.raises(CloudError, match="no valid point among 5"):
        read_cloud(nan)
    with pytest.raises(ValueError):  # CloudError is a ValueError
        read_cloud(cloud_msg(fill(XYZ, np.zeros((5, 3), np.float32))))


def test_numpy_layer_imports_and_decodes_without_ros():
    import subprocess
    import sys
    from pathlib import Path

    script = """
import sys
from types import SimpleNamespace as NS
for name in ("rclpy", "sensor_msgs", "builtin_interfaces", "geometry_msgs", "std_msgs",
             "visualization_msgs", "nav_msgs"):
    sys.modules[name] = None  # any import of a ROS package now fails
import msg_adapters.mesh_markers, msg_adapters.poses
from msg_adapters.point_cloud2 import make_cloud_fields, read_cloud
fields, step, data = make_cloud_fields([[1.0, 2.0, 3.0]])
msg = NS(header=NS(stamp=NS(sec=1, nanosec=0), frame_id="f"), height=1, width=1,
         fields=[NS(name=n, offset=o, datatype=d, count=c) for n, o, d, c in fields],
         is_bigendian=False, point_step=step, row_step=step, data=data)
assert read_cloud(msg).xyz.tolist() == [[1.0, 2.0, 3.0]]
"""
    root = Path(__file__).resolve().parents[1]
    result = subprocess.run([sys.executable, "-c", script], cwd=root, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr

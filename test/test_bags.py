"""ROS 2 bags: KITTI -> bag, ROS 1 -> ROS 2, reading back, damaged bags, the convert and replay tools."""
import contextlib
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.typesys import Stores, get_typestore

from hessianforge_ros.datasets.kitti import Frame, KittiSequence, write_kitti_sequence
from hessianforge_ros.datasets.rosbag import (BagError, bag_info, convert_ros1, read_bag,
                                              read_clouds, read_odometry, write_bag,
                                              write_kitti_bag)
from hessianforge_ros.tools import convert, replay, simulate
from msg_adapters.point_cloud2 import make_cloud_fields
from msg_adapters.poses import quaternion_to_matrix

REPO = Path(__file__).resolve().parents[1]
REAL_KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti00_frames0-5"
DOMAIN_ID = random.randint(1, 100)
DDS_ENV = {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": str(DOMAIN_ID),
           "FASTRTPS_DEFAULT_PROFILES_FILE": str(REPO / "params" / "fastdds.xml")}
STAMPS = [0.05, 0.1537359, 0.2573381]  # s, as in a KITTI times.txt
PC2, ODOM = "sensor_msgs/msg/PointCloud2", "nav_msgs/msg/Odometry"
JAZZY = get_typestore(Stores.ROS2_JAZZY)


def _random_pose(rng):
    pose = np.eye(4)
    pose[:3, :3] = quaternion_to_matrix(rng.normal(size=4))
    pose[:3, 3] = rng.uniform(-50.0, 50.0, 3)
    return pose


@pytest.fixture(scope="module")
def tiny_seq(tmp_path_factory):
    """A 3-scan KITTI folder with per-point times, poses and a non-identity calib."""
    rng = np.random.default_rng(11)
    frames = [Frame(points=rng.uniform(-40.0, 40.0, (n, 3)).astype(np.float32),
                    intensity=rng.uniform(0.0, 1.0, n).astype(np.float32),
                    times=rng.uniform(0.0, 0.1, n).astype(np.float32),
                    stamp=stamp, pose=_random_pose(rng), index=k)
              for k, (n, stamp) in enumerate(zip((200, 257, 311), STAMPS))]
    path = tmp_path_factory.mktemp("kitti") / "seq"
    write_kitti_sequence(path, frames, calib_tr=_random_pose(rng))
    return path


@pytest.fixture(scope="module")
def tiny_bag(tiny_seq, tmp_path_factory):
    bag = tmp_path_factory.mktemp("bags") / "tiny"
    write_kitti_bag(tiny_seq, bag)
    return bag


def _no_leftovers(parent: Path, name: str):
    return not (parent / name).exists() and not (parent / f".{name}.partial").exists()


@pytest.mark.parametrize("storage, suffix, topic, frame_id",
                         [("mcap", ".mcap", "/points", "lidar"),
                          ("sqlite3", ".db3", "/velodyne_points", "velo")])
def test_kitti_round_trip_is_exact(tiny_seq, tmp_path, storage, suffix, topic, frame_id):
    bag = tmp_path / "seq_bag"
    assert write_kitti_bag(tiny_seq, bag, topic=topic, frame_id=frame_id, storage=storage) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seq_bag"]
    assert (bag / f"seq_bag{suffix}").is_file()
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 8 and meta["storage_identifier"] == storage
    info = bag_info(bag)
    assert info.topics == {topic: (PC2, 3), "/ground_truth": (ODOM, 3)}
    assert info.start_ns == 50_000_000

    seq = KittiSequence(tiny_seq)
    records = list(read_bag(bag))
    for name, msgtype in ((topic, PC2), ("/ground_truth", ODOM)):
        assert [(m, ns) for t, m, ns, _ in records if t == name] == [
            (msgtype, round(s * 1e9)) for s in STAMPS]
    clouds = list(read_clouds(bag))
    assert len(clouds) == 3
    for (stamp, cloud), frame in zip(clouds, seq):
        np.testing.assert_array_equal(cloud.xyz, frame.points)
        np.testing.assert_array_equal(cloud.intensity, frame.intensity)
        np.testing.assert_array_equal(cloud.times, frame.times.astype(np.float64))
        assert abs(stamp - frame.stamp) < 1e-9 and cloud.stamp == stamp
        assert cloud.frame_id == frame_id and cloud.ring is None and cloud.dropped == 0
    stamps, poses = read_odometry(bag)
    np.testing.assert_allclose(stamps, STAMPS, rtol=0, atol=1e-9)
    np.testing.assert_allclose(poses, seq.poses, rtol=0, atol=1e-9)
    odometry = JAZZY.deserialize_cdr(next(r for r in records if r[1] == ODOM)[3], ODOM)
    assert odometry.header.frame_id == "map" and odometry.child_frame_id == frame_id


def test_bag_without_poses_or_times(tiny_seq, tmp_path):
    seq_dir = tmp_path / "seq"
    shutil.copytree(tiny_seq, seq_dir)
    (seq_dir / "poses.txt").unlink()
    shutil.rmtree(seq_dir / "velodyne_times")
    write_kitti_bag(seq_dir, tmp_path / "bag")
    assert bag_info(tmp_path / "bag").topics == {"/points": (PC2, 3)}
    assert all(cloud.times is None for _, cloud in read_clouds(tmp_path / "bag", "/points"))
    with pytest.raises(BagError, match="no topic /ground_truth"):
        read_odometry(tmp_path / "bag")
    with pytest.raises(BagError, match="holds sensor_msgs/msg/PointCloud2"):
        read_odometry(tmp_path / "bag", "/points")
    with pytest.raises(ValueError, match="must differ"):
        write_kitti_bag(seq_dir, tmp_path / "same", odom_topic="/points")
    with pytest.raises(ValueError, match="storage must be one of mcap, sqlite3"):
        write_kitti_bag(seq_dir, tmp_path / "zip", storage="zip")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "seq"]


def test_real_kitti_scans_convert(tmp_path, capsys):
    if not REAL_KITTI.is_dir():
        pytest.skip(f"the KITTI sample {REAL_KITTI} is not available")
    bag = tmp_path / "kitti00"
    assert convert.main(["kitti", str(REAL_KITTI), "--out", str(bag)]) == 0
    assert "wrote 6 scans" in capsys.readouterr().out
    seq = KittiSequence(REAL_KITTI)
    clouds = list(read_clouds(bag, drop_zero=False))
    assert [len(c.xyz) for _, c in clouds] == [
        f.stat().st_size // 16 for f in sorted((REAL_KITTI / "velodyne").glob("*.bin"))]
    np.testing.assert_array_equal(clouds[5][1].xyz, seq[5].points)
    stamps, poses = read_odometry(bag)
    np.testing.assert_allclose(stamps, seq.stamps, rtol=0, atol=1e-9)
    # KITTI's rotations are orthonormal to ~1e-7 only; the quaternion stores the nearest rotation.
    np.testing.assert_allclose(poses, seq.poses, rtol=0, atol=1e-6)


def _ros1_bag(path: Path):
    """A ROS 1 bag with two Ouster-like clouds and three IMU samples; returns what it holds."""
    store = get_typestore(Stores.ROS1_NOETIC)
    t = store.types
    rng = np.random.default_rng(5)
    clouds, imus = [], []
    with Ros1Writer(path) as writer:
        cloud_conn = writer.add_connection("/os_cloud_node/points", PC2, typestore=store)
        imu_conn = writer.add_connection("/os_cloud_node/imu", "sensor_msgs/msg/Imu", typestore=store)
        for k in range(3):
            stamp = (1583836591 + k, 123456789 * (k + 1) % 10**9)
            header = t["std_msgs/msg/Header"](
                seq=k, stamp=t["builtin_interfaces/msg/Time"](sec=stamp[0], nanosec=stamp[1]),
                frame_id="os_sensor")
            ns = stamp[0] * 10**9 + stamp[1]
            acc = rng.normal(size=3)
            vec = t["geometry_msgs/msg/Vector3"]
            imu = t["sensor_msgs/msg/Imu"](
                header=header, orientation=t["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.zeros(9), angular_velocity=vec(x=0.0, y=0.0, z=0.1),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=vec(x=acc[0], y=acc[1], z=acc[2]),
                linear_acceleration_covariance=np.zeros(9))
            writer.write(imu_conn, ns + 1000, store.serialize_ros1(imu, "sensor_msgs/msg/Imu"))
            imus.append((ns + 1000, stamp, acc))
            if k == 2:  # the recording ends with an IMU sample
                continue
            n = 64 * (k + 1)
            xyz = rng.uniform(-20.0, 20.0, (n, 3)).astype(np.float32)
            times = np.linspace(0.0, 0.1, n, dtype=np.float32)
            ring = np.arange(n, dtype=np.uint16) % 64
            fields, step, data = make_cloud_fields(xyz, np.full(n, 7.0), times, ring)
            msg = t[PC2](header=header, height=1, width=n,
                         fields=[t["sensor_msgs/msg/PointField"](name=a, offset=b, datatype=c, count=d)
                                 for a, b, c, d in fields],
                         is_bigendian=False, point_step=step, row_step=step * n,
                         data=np.frombuffer(data, dtype=np.uint8), is_dense=True)
            writer.write(cloud_conn, ns, store.serialize_ros1(msg, PC2))
            clouds.append((ns, stamp, xyz, times, ring))
    return clouds, imus


def test_ros1_bag_converts(tmp_path, capsys):
    clouds, imus = _ros1_bag(tmp_path / "ouster.bag")
    out = tmp_path / "ouster"
    assert convert.main(["ros1", str(tmp_path / "ouster.bag"), "--out", str(out),
                         "--storage", "sqlite3"]) == 0
    assert "wrote 5 messages" in capsys.readouterr().out
    assert bag_info(out).topics == {"/os_cloud_node/points": (PC2, 2),
                                    "/os_cloud_node/imu": ("sensor_msgs/msg/Imu", 3)}
    records = list(read_bag(out, ["/os_cloud_node/points"]))
    assert [ns for _, _, ns, _ in records] == [c[0] for c in clouds]
    for (stamp, cloud), (_, (sec, nsec), xyz, times, ring), record in zip(
            read_clouds(out), clouds, records, strict=True):
        np.testing.assert_array_equal(cloud.xyz, xyz)
        np.testing.assert_array_equal(cloud.times, times.astype(np.float64))
        np.testing.assert_array_equal(cloud.ring, ring)
        np.testing.assert_array_equal(cloud.intensity, 7.0)
        header = JAZZY.deserialize_cdr(record[3], PC2).header
        assert (header.stamp.sec, header.stamp.nanosec, header.frame_id) == (sec, nsec, "os_sensor")
        assert abs(stamp - (sec + nsec * 1e-9)) < 1e-6  # float64 s at a UNIX epoch
    imu_records = list(read_bag(out, ["/os_cloud_node/imu"]))
    for (_, _, ns, raw), (ns_expected, (sec, nsec), acc) in zip(imu_records, imus, strict=True):
        msg = JAZZY.deserialize_cdr(raw, "sensor_msgs/msg/Imu")
        assert ns == ns_expected and (msg.header.stamp.sec, msg.header.stamp.nanosec) == (sec, nsec)
        acceleration = msg.linear_acceleration
        np.testing.assert_array_equal([acceleration.x, acceleration.y, acceleration.z], acc)

    with pytest.raises(BagError, match="a ROS 1 bag; convert it first"):
        bag_info(tmp_path / "ouster.bag")
    only = tmp_path / "points_only"
    assert convert_ros1(tmp_path / "ouster.bag", only, topics=["/os_cloud_node/points"]) == 2
    assert list(bag_info(only).topics) == ["/os_cloud_node/points"]
    with pytest.raises(BagError, match="no topic /nope"):
        convert_ros1(tmp_path / "ouster.bag", tmp_path / "none", topics=["/nope"])
    assert _no_leftovers(tmp_path, "none")


def _copy(bag: Path, dest: Path) -> Path:
    shutil.copytree(bag, dest)
    return dest


def _damage(file: Path, how: str):
    size = file.stat().st_size
    with file.open("r+b") as handle:
        if how == "truncate":
            handle.truncate(size // 2)
        else:
            handle.seek(0 if how == "head" else size // 2)
            handle.write(b"\xff" * 64)


@pytest.mark.parametrize("storage, suffix, how", [
    ("mcap", ".mcap", "truncate"), ("mcap", ".mcap", "head"),
    ("sqlite3", ".db3", "truncate"), ("sqlite3", ".db3", "middle")])
def test_damaged_bag_names_its_file(tiny_seq, tmp_path, storage, suffix, how):
    bag = tmp_path / "bag"
    write_kitti_bag(tiny_seq, bag, storage=storage)
    _damage(bag / f"bag{suffix}", how)
    for read in (lambda: list(read_clouds(bag, "/points")), lambda: list(read_bag(bag)),
                 lambda: read_odometry(bag)):
        with pytest.raises(BagError) as error:
            read()
        assert str(bag) in str(error.value) and f"bag{suffix}" in str(error.value)


def test_missing_messages_are_reported(tiny_seq, tmp_path):
    """A storage file holding fewer messages than metadata.yaml records is a truncated bag."""
    full, short_seq = tmp_path / "full", tmp_path / "short_seq"
    write_kitti_bag(tiny_seq, full, storage="sqlite3")
    shutil.copytree(tiny_seq, short_seq)
    for folder in ("velodyne", "velodyne_times"):
        (short_seq / folder / "000002.bin").unlink()
    for name in ("times.txt", "poses.txt"):
        lines = (short_seq / name).read_text().splitlines()
        (short_seq / name).write_text("\n".join(lines[:2]) + "\n")
    write_kitti_bag(short_seq, tmp_path / "short", storage="sqlite3")
    shutil.copy(tmp_path / "short" / "short.db3", full / "full.db3")
    with pytest.raises(BagError, match=r"full\.db3.*only 4 of the 6 messages"):
        list(read_bag(full))
    with pytest.raises(BagError, match="does not exist"):
        bag_info(tmp_path / "absent")


def test_convert_failures_leave_nothing(tiny_seq, tmp_path, capsys):
    broken = tmp_path / "broken_seq"
    shutil.copytree(tiny_seq, broken)
    bad_times = broken / "velodyne_times" / "000002.bin"
    bad_times.write_bytes(bad_times.read_bytes()[:-4])  # fails after two scans are written
    assert convert.main(["kitti", str(broken), "--out", str(tmp_path / "out")]) == 2
    assert str(bad_times) in capsys.readouterr().err
    assert _no_leftovers(tmp_path, "out")

    _ros1_bag(tmp_path / "cut.bag")
    _damage(tmp_path / "cut.bag", "truncate")
    assert convert.main(["ros1", str(tmp_path / "cut.bag"), "--out", str(tmp_path / "out")]) == 2
    assert str(tmp_path / "cut.bag") in capsys.readouterr().err
    assert _no_leftovers(tmp_path, "out")
    assert convert.main(["ros1", str(tiny_seq), "--out", str(tmp_path / "out")]) == 2
    assert "not a ROS 1 bag" in capsys.readouterr().err
    assert _no_leftovers(tmp_path, "out")

    existing = tmp_path / "existing"
    write_kitti_bag(tiny_seq, existing, topic="/old")
    assert convert.main(["kitti", str(tiny_seq), "--out", str(existing)]) == 2
    assert "exists" in capsys.readouterr().err and "/old" in bag_info(existing).topics
    assert convert.main(["kitti", str(tiny_seq), "--out", str(existing), "--overwrite"]) == 0
    assert "/points" in bag_info(existing).topics
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken_seq", "cut.bag", "existing"]


def test_simulate_writes_a_bag(tmp_path):
    out = tmp_path / "sim"
    argv = ["--frames", "2", "--beams", "8", "--columns", "64", "--out", str(out), "--bag"]
    assert simulate.main(argv) == 0
    assert simulate.main(argv) == 0  # the earlier bag is replaced
    assert write_bag(out) == out / "bag"
    seq = KittiSequence(out)
    clouds = list(read_clouds(out / "bag"))
    assert [len(c.xyz) for _, c in clouds] == [len(f.points) for f in seq]
    np.testing.assert_allclose(read_odometry(out / "bag")[1], seq.poses, rtol=0, atol=1e-9)
    assert sorted(p.name for p in out.iterdir() if p.name.startswith(".")) == []


def test_help_exits_zero(capsys):
    for main, argv, expected in ((convert.main, ["--help"], ["kitti", "ros1"]),
                                 (convert.main, ["kitti", "--help"], ["--storage", "times.txt"]),
                                 (convert.main, ["ros1", "--help"], ["--topics"]),
                                 (replay.main, ["--help"], ["--wait-for-subscribers", "--remap"])):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 0
        text = capsys.readouterr().out
        assert all(word in text for word in expected), (argv, text)


@pytest.fixture
def ros_node(monkeypatch):
    """An rclpy node on this run's domain, in its own context; yields (node, executor)."""
    for key, value in DDS_ENV.items():
        monkeypatch.setenv(key, value)
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    context = Context()
    rclpy.init(args=[], context=context, domain_id=DOMAIN_ID)
    node = rclpy.create_node("bag_test_listener", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()


@contextlib.contextmanager
def _replay(args):
    """The replay tool in a subprocess; killed on the way out if it is still running."""
    env = {**os.environ, **DDS_ENV, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "hessianforge_ros.tools.replay", *map(str, args)],
                            env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def _spin_until(executor, done, proc, timeout):
    deadline = time.monotonic() + timeout
    while not done() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
        if proc.poll() is not None and not done():
            executor.spin_once(timeout_sec=0.5)  # let the last messages in, then give up
            break


@pytest.mark.ros
def test_replay_reaches_a_subscriber(tiny_bag, ros_node):
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    node, executor = ros_node
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    received = {"/replayed": [], "/ground_truth": []}
    node.create_subscription(PointCloud2, "/replayed", received["/replayed"].append, qos, raw=True)
    node.create_subscription(Odometry, "/ground_truth", received["/ground_truth"].append, qos, raw=True)
    expected = {"/replayed": [], "/ground_truth": []}
    for topic, _, _, raw in read_bag(tiny_bag):
        expected["/replayed" if topic == "/points" else topic].append(raw)

    with _replay([tiny_bag, "--wait-for-subscribers", "--wait-timeout", "20", "--rate", "2",
                  "--remap", "/points:=/replayed", "--qos", "reliable"]) as proc:
        _spin_until(executor, lambda: sum(map(len, received.values())) >= 6, proc, 30.0)
        out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err
    # DDS may pad the serialized bytes to a 4-byte multiple, so compare the decoded messages.
    for topic, msgtype in (("/replayed", PointCloud2), ("/ground_truth", Odometry)):
        assert len(received[topic]) == len(expected[topic]) == 3
        for got, want in zip(received[topic], expected[topic]):
            assert deserialize_message(got, msgtype) == deserialize_message(want, msgtype)
    assert "published 6 messages" in out and "/points -> /replayed: 3" in out
    assert "/ground_truth: 3" in out


@pytest.mark.ros
def test_replay_clock_follows_the_bag_time(tiny_bag, ros_node):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import PointCloud2

    node, executor = ros_node
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    clocks, clouds = [], []
    node.create_subscription(Clock, "/clock", clocks.append, qos)
    node.create_subscription(PointCloud2, "/points", clouds.append, qos)
    stamps = [timestamp for topic, _, timestamp, _ in read_bag(tiny_bag) if topic == "/points"]
    with _replay([tiny_bag, "--wait-for-subscribers", "--wait-timeout", "20", "--topics", "/points",
                  "--clock", "50"]) as proc:
        _spin_until(executor, lambda: len(clouds) >= 3, proc, 30.0)
        out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err
    executor.spin_once(timeout_sec=0.5)
    times = [c.clock.sec * 10**9 + c.clock.nanosec for c in clocks]
    assert set(stamps) <= set(times)  # the clock at every message's time
    assert times == sorted(times) and len(times) > len(stamps)  # and in between, never back
    assert min(times) >= stamps[0] and max(times) <= stamps[-1]


@pytest.mark.ros
def test_replay_loops_until_interrupted(tiny_bag, ros_node):
    from nav_msgs.msg import Odometry
    from rclpy.qos import qos_profile_sensor_data
    from rclpy.serialization import deserialize_message

    node, executor = ros_node
    received = []
    node.create_subscription(Odometry, "/ground_truth", received.append, qos_profile_sensor_data,
                             raw=True)
    odometry = [raw for _, _, _, raw in read_bag(tiny_bag, ["/ground_truth"])]
    with _replay([tiny_bag, "--wait-for-subscribers", "--wait-timeout", "20", "--loop",
                  "--topics", "/ground_truth", "--start", "0.1", "--duration", "0.25",
                  "--qos", "sensor"]) as proc:
        _spin_until(executor, lambda: len(received) >= 5, proc, 30.0)
        assert proc.poll() is None, proc.communicate()[1]
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err
    assert len(received) >= 5  # scan 0 precedes --start; DDS may pad the bytes (see above)
    assert {deserialize_message(raw, Odometry).header.stamp.nanosec for raw in received} == {
        deserialize_message(raw, Odometry).header.stamp.nanosec for raw in odometry[1:]}
    published = int(out.split("published ")[1].split()[0])
    assert published >= len(received) and f"/ground_truth: {published}" in out
    assert "Traceback" not in err

"""REP-105 frames of the node's outputs: the sensor's mount and the map's poses in odom."""
import numpy as np
import pytest

from hessianforge_ros.frames import Frames, mount_matrix


def frames(base="base_link", mount=(0.5, -0.2, 1.5, 0.0, -10.0, 90.0), sensor="lidar"):
    return Frames.for_sensor(sensor, "map", "odom", base, mount)


def pose(yaw_deg, xyz):
    return mount_matrix([*xyz, 0.0, 0.0, yaw_deg])


def test_mount_follows_ros_fixed_axis_roll_pitch_yaw_in_degrees():
    yaw = mount_matrix([1, 2, 3, 0, 0, 90])
    np.testing.assert_allclose(yaw[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # x turns into y
    np.testing.assert_allclose(yaw[:3, 3], [1, 2, 3])
    roll, pitch, yaw = 10.0, 20.0, 30.0
    r = np.radians
    rx = mount_matrix([0, 0, 0, roll, 0, 0])[:3, :3]
    ry = mount_matrix([0, 0, 0, 0, pitch, 0])[:3, :3]
    rz = mount_matrix([0, 0, 0, 0, 0, yaw])[:3, :3]
    np.testing.assert_allclose(mount_matrix([0, 0, 0, roll, pitch, yaw])[:3, :3], rz @ ry @ rx, atol=1e-12)
    np.testing.assert_allclose(rx[1:, 1:], [[np.cos(r(roll)), -np.sin(r(roll))],
                                            [np.sin(r(roll)), np.cos(r(roll))]], atol=1e-12)
    for bad in ([0, 0, 0], [0, 0, 0, 0, 0, np.inf]):
        with pytest.raises(ValueError, match="6 finite numbers"):
            mount_matrix(bad)


def test_without_a_base_frame_the_sensor_is_the_base_and_the_map_is_odom():
    f = Frames.for_sensor("velodyne", "map", "odom", "", (9.0, 9.0, 9.0, 0.0, 0.0, 45.0))
    assert (f.base, f.sensor, f.has_mount) == ("velodyne", "velodyne", False)
    p = pose(30.0, [4.0, 1.0, 0.2])
    np.testing.assert_array_equal(f.base_pose(p), p)
    points = np.random.default_rng(0).normal(size=(5, 3))
    np.testing.assert_array_equal(f.to_odom(points), points)


def test_base_poses_and_map_points_agree_with_the_sensor_seen_from_odom():
    f = frames()
    assert f.has_mount
    rng = np.random.default_rng(1)
    for _ in range(10):
        sensor_in_world = pose(rng.uniform(-180, 180), rng.uniform(-20, 20, 3))
        base_in_odom = f.base_pose(sensor_in_world)
        # the sensor, reached through the TF chain odom -> base -> sensor, is where the map's
        # pose puts it once the map's frame is placed in odom
        world_in_odom = f.mount  # the map's frame is the sensor's at the first scan
        np.testing.assert_allclose(base_in_odom @ f.mount, world_in_odom @ sensor_in_world, atol=1e-9)
        # a point seen by the sensor lands at the same place in odom both ways
        local = rng.normal(size=3)
        in_world = sensor_in_world[:3, :3] @ local + sensor_in_world[:3, 3]
        chained = base_in_odom @ f.mount @ np.append(local, 1.0)
        np.testing.assert_allclose(f.to_odom(in_world[None])[0], chained[:3], atol=1e-9)
    # the base starts at odom's origin
    np.testing.assert_allclose(f.base_pose(np.eye(4)), np.eye(4), atol=1e-12)


def test_a_base_named_like_the_sensor_has_no_mount_and_clashing_frames_are_refused():
    assert not frames(base="lidar").has_mount
    with pytest.raises(ValueError, match="must differ"):
        frames(base="odom")
    with pytest.raises(ValueError, match="must differ"):
        Frames.for_sensor("map", "map", "odom", "", (0.0,) * 6)  # a cloud in the map frame
    with pytest.raises(ValueError, match="sensor frame is empty"):
        frames(sensor="")

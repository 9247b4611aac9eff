"""Pose, quaternion and stamp conversions."""
import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path

from msg_adapters.poses import (append_to_path, body_velocity, matrix_to_odometry, matrix_to_pose,
                                matrix_to_pose_stamped, matrix_to_quaternion, matrix_to_transform,
                                pose_to_matrix, quaternion_to_matrix, rotation_vector,
                                seconds_to_time, time_to_seconds, transform_to_matrix)


def random_rotations(rng, n):
    """Uniform random rotations, plus the near-singular cases of quaternion extraction."""
    q = rng.normal(size=(n, 4))
    rotations = [quaternion_to_matrix(v) for v in q]
    for axis in np.eye(3):  # 180 degrees about each axis, and about a diagonal
        rotations.append(2 * np.outer(axis, axis) - np.eye(3))
    d = np.ones(3) / np.sqrt(3)
    rotations += [2 * np.outer(d, d) - np.eye(3), np.eye(3)]
    return rotations


def random_pose(rng, rotation):
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = rng.uniform(-100, 100, 3)
    return t


def test_rotation_matrix_is_orthonormal():
    rng = np.random.default_rng(0)
    for r in random_rotations(rng, 50):
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-12)


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for r in random_rotations(rng, 200):
        q = matrix_to_quaternion(r)
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12) and q[3] >= 0
        np.testing.assert_allclose(quaternion_to_matrix(q), r, atol=1e-9)


def test_quaternion_convention_and_sign():
    # 90 degrees about z, (x, y, z, w) order.
    s = np.sqrt(0.5)
    np.testing.assert_allclose(quaternion_to_matrix([0, 0, s, s]),
                               [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    q = np.array([0.1, -0.2, 0.3, -0.9])
    q /= np.linalg.norm(q)
    np.testing.assert_allclose(matrix_to_quaternion(quaternion_to_matrix(q)), -q, atol=1e-12)
    np.testing.assert_allclose(quaternion_to_matrix(5 * q), quaternion_to_matrix(q), atol=1e-15)


def test_invalid_inputs():
    with pytest.raises(ValueError, match="norm"):
        quaternion_to_matrix([0, 0, 0, 0])
    with pytest.raises(ValueError, match="not a rotation"):
        matrix_to_quaternion(2 * np.eye(3))
    with pytest.raises(ValueError, match="not a rotation"):
        matrix_to_quaternion(np.diag([1.0, 1.0, -1.0]))  # a reflection
    with pytest.raises(ValueError, match="shape"):
        matrix_to_pose(np.eye(3))


def test_pose_messages_round_trip():
    rng = np.random.default_rng(2)
    for r in random_rotations(rng, 30):
        t = random_pose(rng, r)
        np.testing.assert_allclose(pose_to_matrix(matrix_to_pose(t)), t, atol=1e-9)
        stamped = matrix_to_pose_stamped(t, 12.5, "map")
        assert isinstance(stamped, PoseStamped) and stamped.header.frame_id == "map"
        np.testing.assert_allclose(pose_to_matrix(stamped), t, atol=1e-9)


def test_odometry_fields():
    rng = np.random.default_rng(3)
    t = random_pose(rng, random_rotations(rng, 1)[0])
    odom = matrix_to_odometry(t, 1_700_000_000.5, "odom", "base_link")
    assert (odom.header.frame_id, odom.child_frame_id) == ("odom", "base_link")
    assert (odom.header.stamp.sec, odom.header.stamp.nanosec) == (1_700_000_000, 500_000_000)
    np.testing.assert_allclose(pose_to_matrix(odom), t, atol=1e-9)
    twist = odom.twist.twist
    assert [twist.linear.x, twist.linear.y, twist.linear.z, twist.angular.z] == [0, 0, 0, 0]
    moving = matrix_to_odometry(t, 0.0, "odom", "base_link", linear=[1, 2, 3], angular=[0, 0, 0.5])
    assert (moving.twist.twist.linear.y, moving.twist.twist.angular.z) == (2.0, 0.5)


def test_transform_stamped_round_trips_and_names_its_frames():
    rng = np.random.default_rng(5)
    for rotation in random_rotations(rng, 20):
        t = random_pose(rng, rotation)
        msg = matrix_to_transform(t, 12.25, "odom", "base_link")
        assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
        assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (12, 250_000_000)
        np.testing.assert_allclose(transform_to_matrix(msg), t, atol=1e-9)
        np.testing.assert_allclose(transform_to_matrix(msg.transform), t, atol=1e-9)


def test_odometry_covariances_fill_the_diagonals():
    odom = matrix_to_odometry(np.eye(4), 0.0, "odom", "base_link", pose_covariance=[1, 2, 3, 4, 5, 6],
                              twist_covariance=[0.5] * 6)
    pose = np.array(odom.pose.covariance).reshape(6, 6)
    np.testing.assert_array_equal(pose, np.diag([1, 2, 3, 4, 5, 6]))
    np.testing.assert_array_equal(np.array(odom.twist.covariance).reshape(6, 6), 0.5 * np.eye(6))


@pytest.mark.parametrize("angle", [0.0, 1e-7, 0.3, 2.5, np.pi - 1e-9, np.pi])
def test_rotation_vector_inverts_the_axis_angle_rotation(angle):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k  # Rodrigues
    got = rotation_vector(r)
    if angle > np.pi - 1e-6:  # a half turn about -axis is the same rotation
        got = got if got @ axis > 0 else -got
    np.testing.assert_allclose(got, angle * axis, atol=1e-6)


def test_body_velocity_of_a_car_turning_left():
    # 1 m forward (x) in 0.1 s while yawing 0.05 rad left: 10 m/s forward, 0.5 rad/s about z,
    # in the car's frame wherever the car is
    rng = np.random.default_rng(1)
    start = random_pose(rng, random_rotations(rng, 1)[0])
    step = np.eye(4)
    step[:3, :3] = quaternion_to_matrix([0.0, 0.0, np.sin(0.025), np.cos(0.025)])
    step[0, 3] = 1.0
    linear, angular = body_velocity(start, start @ step, 0.1)
    np.testing.assert_allclose(angular, [0.0, 0.0, 0.5], atol=1e-9)
    np.testing.assert_allclose(linear, step[:3, :3].T @ [10.0, 0.0, 0.0], atol=1e-9)


def test_path_keeps_poses_at_least_the_spacing_apart():
    path = Path()
    path.header.frame_id = "map"
    for k in range(9):
        t = np.eye(4)
        t[0, 3] = 0.3 * k  # 0.3 m a pose
        assert append_to_path(path, t, 10.0 + k, min_spacing=0.5) == (k in (0, 2, 4, 6, 8))
    assert [round(p.pose.position.x, 6) for p in path.poses] == [0.0, 0.6, 1.2, 1.8, 2.4]
    assert all(p.header.frame_id == "map" for p in path.poses)
    assert time_to_seconds(path.header.stamp) == pytest.approx(18.0)
    assert time_to_seconds(path.poses[-1].header.stamp) == pytest.approx(18.0)
    assert append_to_path(path, np.eye(4), 19.0)  # no spacing: every pose
    assert len(path.poses) == 6


@pytest.mark.parametrize("seconds,sec,nanosec", [
    (0.0, 0, 0),
    (1.5, 1, 500_000_000),
    (1_700_000_000.123456, 1_700_000_000, 123_456_000),
    (2.9999999999, 3, 0),  # rounds up into the next second
    (-0.25, -1, 750_000_000),
])
def test_stamps(seconds, sec, nanosec):
    stamp = seconds_to_time(seconds)
    assert stamp.sec == sec and abs(stamp.nanosec - nanosec) <= 1000
    assert 0 <= stamp.nanosec < 1_000_000_000
    assert time_to_seconds(stamp) == pytest.approx(seconds, abs=1e-6)

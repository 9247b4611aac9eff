"""4x4 poses <-> geometry_msgs / nav_msgs messages, quaternions, and stamps.

A pose is a (4, 4) float64 homogeneous matrix ``T_parent_child``: it maps points from the child
frame into the parent frame (``p_parent = T @ p_child``); translation in metres. Quaternions are
(x, y, z, w), the ROS field order; :func:`matrix_to_quaternion` always returns w >= 0.

Readers are duck-typed (rclpy and rosbags messages both work); builders return rclpy messages and
import their classes only when called, so this module imports without ROS.
"""
from __future__ import annotations

import math

import numpy as np

ROTATION_TOLERANCE = 1e-4  # max |R^T R - I| entry, and |det R - 1|, accepted as a rotation


def quaternion_to_matrix(q) -> np.ndarray:
    """(4,) quaternion (x, y, z, w), any non-zero norm (normalised here) -> (3, 3) rotation."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"quaternion must have shape (4,), got {q.shape}")
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"quaternion {q.tolist()} has no usable norm")
    x, y, z, w = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(rotation) -> np.ndarray:
    """(3, 3) rotation matrix -> (4,) unit quaternion (x, y, z, w) with w >= 0.

    Uses the largest of the four squared components (Shepperd's method), so it stays accurate
    near 180-degree rotations. Raises ``ValueError`` if the matrix is not a rotation within
    ``ROTATION_TOLERANCE``.
    """
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3):
        raise ValueError(f"rotation must have shape (3, 3), got {r.shape}")
    if not (np.isfinite(r).all()
            and np.abs(r.T @ r - np.eye(3)).max() < ROTATION_TOLERANCE
            and abs(np.linalg.det(r) - 1.0) < ROTATION_TOLERANCE):
        raise ValueError(f"not a rotation matrix: {r.tolist()}")
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    # 4 * (w^2, x^2, y^2, z^2), from the trace and the diagonal.
    squares = np.array([1 + trace, 1 + 2 * r[0, 0] - trace, 1 + 2 * r[1, 1] - trace,
                        1 + 2 * r[2, 2] - trace])
    k = int(np.argmax(squares))
    s = 2.0 * math.sqrt(squares[k])  # 4 * |largest component|
    if k == 0:
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    elif k == 1:
        q = [s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif k == 2:
        q = [(r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def time_to_seconds(stamp) -> float:
    """builtin_interfaces/Time (anything with ``sec`` and ``nanosec``) -> seconds (float)."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def split_seconds(seconds: float) -> tuple[int, int]:
    """Seconds (float, may be negative) -> ``(sec, nanosec)`` of a ROS time, without ROS.

    Rounds to the nearest nanosecond; ``nanosec`` is always in 0..999999999.
    """
    sec = math.floor(seconds)
    nanosec = round((seconds - sec) * 1e9)
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return int(sec), int(nanosec)


def seconds_to_time(seconds: float):
    """Seconds (float, may be negative) -> rclpy ``builtin_interfaces.msg.Time`` (:func:`split_seconds`)."""
    from builtin_interfaces.msg import Time

    sec, nanosec = split_seconds(seconds)
    return Time(sec=sec, nanosec=nanosec)


def pose_to_matrix(msg) -> np.ndarray:
    """Pose, PoseStamped, PoseWithCovariance(Stamped) or Odometry -> (4, 4) float64 T_parent_child.

    Wrappers are unwrapped through their ``pose`` attribute down to the Pose.
    """
    while not hasattr(msg, "position"):
        if not hasattr(msg, "pose"):
            raise ValueError(f"{type(msg).__name__} holds no pose")
        msg = msg.pose
    p, o = msg.position, msg.orientation
    transform = np.eye(4)
    transform[:3, :3] = quaternion_to_matrix([o.x, o.y, o.z, o.w])
    transform[:3, 3] = [p.x, p.y, p.z]
    return transform


def matrix_to_pose(transform):
    """(4, 4) T_parent_child -> rclpy ``geometry_msgs.msg.Pose``."""
    from geometry_msgs.msg import Point, Pose, Quaternion

    t = np.asarray(transform, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"pose must have shape (4, 4), got {t.shape}")
    if not np.isfinite(t[:3, 3]).all():
        raise ValueError(f"pose translation is not finite: {t[:3, 3].tolist()}")
    x, y, z, w = matrix_to_quaternion(t[:3, :3]).tolist()
    px, py, pz = t[:3, 3].tolist()
    return Pose(position=Point(x=px, y=py, z=pz), orientation=Quaternion(x=x, y=y, z=z, w=w))


def matrix_to_pose_stamped(transform, stamp: float, frame_id: str):
    """(4, 4) T_frame_child, stamp (s), parent ``frame_id`` -> rclpy ``PoseStamped``."""
    from geometry_msgs.msg import PoseStamped

    msg = PoseStamped(pose=matrix_to_pose(transform))
    msg.header.stamp = seconds_to_time(stamp)
    msg.header.frame_id = frame_id
    return msg


def matrix_to_transform(transform, stamp: float, frame_id: str, child_frame_id: str):
    """(4, 4) T_frame_child -> rclpy ``geometry_msgs.msg.TransformStamped`` (a TF edge from
    ``frame_id`` to ``child_frame_id``), stamp in seconds."""
    from geometry_msgs.msg import Quaternion, TransformStamped, Vector3

    pose = matrix_to_pose(transform)
    msg = TransformStamped(child_frame_id=child_frame_id)
    msg.header.stamp = seconds_to_time(stamp)
    msg.header.frame_id = frame_id
    p, o = pose.position, pose.orientation
    msg.transform.translation = Vector3(x=p.x, y=p.y, z=p.z)
    msg.transform.rotation = Quaternion(x=o.x, y=o.y, z=o.z, w=o.w)
    return msg


def transform_to_matrix(msg) -> np.ndarray:
    """``geometry_msgs`` TransformStamped or Transform -> (4, 4) float64 T_parent_child."""
    t = getattr(msg, "transform", msg)
    q, v = t.rotation, t.translation
    transform = np.eye(4)
    transform[:3, :3] = quaternion_to_matrix([q.x, q.y, q.z, q.w])
    transform[:3, 3] = [v.x, v.y, v.z]
    return transform


def rotation_vector(rotation) -> np.ndarray:
    """(3, 3) rotation matrix -> (3,) axis times angle (rad), angle in [0, pi]."""
    r = np.asarray(rotation, dtype=np.float64)
    skew = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    angle = float(np.arctan2(0.5 * np.linalg.norm(skew), 0.5 * (np.trace(r) - 1.0)))
    if angle < 1e-9:
        return 0.5 * skew  # sin(angle) ~ angle
    if np.pi - angle > 1e-6:
        return skew * (angle / (2.0 * np.sin(angle)))
    # near a half turn the skew part vanishes: the axis from the symmetric part
    axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
    k = int(np.argmax(axis))
    axis[np.arange(3) != k] = (r[k, np.arange(3) != k] + r[np.arange(3) != k, k]) / (4.0 * axis[k])
    return axis / np.linalg.norm(axis) * angle


def body_velocity(previous, current, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear (3,) m/s and angular (3,) rad/s velocity of a frame moving from the (4, 4) pose
    ``previous`` to ``current`` in ``seconds`` (> 0), both expressed in the current frame (the
    twist of nav_msgs/Odometry)."""
    previous = np.asarray(previous, dtype=np.float64)
    current = np.asarray(current, dtype=np.float64)
    turn = previous[:3, :3].T @ current[:3, :3]  # its axis is the same in both frames
    linear = current[:3, :3].T @ (current[:3, 3] - previous[:3, 3]) / seconds
    return linear, rotation_vector(turn) / seconds


def matrix_to_odometry(transform, stamp: float, frame_id: str, child_frame_id: str,
                       linear=None, angular=None, pose_covariance=None, twist_covariance=None):
    """(4, 4) T_frame_child -> rclpy ``nav_msgs.msg.Odometry``.

    Args:
        transform: (4, 4) pose of ``child_frame_id`` in ``frame_id``.
        stamp: header stamp (s).
        frame_id: parent (odometry / map) frame.
        child_frame_id: moving frame (the sensor or body).
        linear: (3,) linear velocity (m/s) in the child frame, or None for zero.
        angular: (3,) angular velocity (rad/s) in the child frame, or None for zero.
        pose_covariance, twist_covariance: (6,) variances of x, y, z (m^2, m^2/s^2) and of the
            rotations about them (rad^2, rad^2/s^2), the diagonal of the message's 6 x 6
            matrices; None leaves a matrix zero (unknown).
    """
    from nav_msgs.msg import Odometry

    msg = Odometry(child_frame_id=child_frame_id)
    msg.header.stamp = seconds_to_time(stamp)
    msg.header.frame_id = frame_id
    msg.pose.pose = matrix_to_pose(transform)
    for vector, values in ((msg.twist.twist.linear, linear), (msg.twist.twist.angular, angular)):
        if values is not None:
            vector.x, vector.y, vector.z = np.asarray(values, dtype=np.float64).reshape(3).tolist()
    for target, variances in ((msg.pose, pose_covariance), (msg.twist, twist_covariance)):
        if variances is not None:
            target.covariance = np.diag(np.asarray(variances, dtype=np.float64).reshape(6)).reshape(36).tolist()
    return msg


def append_to_path(path, transform, stamp: float, min_spacing: float = 0.0) -> bool:
    """Append a pose to an rclpy ``nav_msgs.msg.Path`` in place, unless it lies within
    ``min_spacing`` (m) of the path's last pose (a path that grows with the distance driven, not
    with time). Returns whether it was appended; the header stamp becomes ``stamp`` either way.

    Args:
        path: the Path; its ``header.frame_id`` is the parent frame of ``transform``.
        transform: (4, 4) pose to append.
        stamp: stamp (s) of the new pose.
    """
    t = np.asarray(transform, dtype=np.float64)
    path.header.stamp = seconds_to_time(stamp)
    if path.poses and min_spacing > 0.0:
        last = path.poses[-1].pose.position
        if np.linalg.norm(t[:3, 3] - [last.x, last.y, last.z]) < min_spacing:
            return False
    path.poses.append(matrix_to_pose_stamped(t, stamp, path.header.frame_id))
    return True

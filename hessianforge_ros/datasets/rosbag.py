"""ROS 2 bags (rosbag2) of LiDAR scans: written from KITTI sequences, converted from ROS 1, read back.

Everything here goes through the ``rosbags`` library, so no ROS installation is needed. Messages
use the ROS 2 Jazzy type definitions and CDR serialization; bags are written in rosbag2 metadata
version 8, the version ROS 2 Jazzy itself writes.

Storage
-------
``mcap`` (the default, one ``NAME.mcap`` file) or ``sqlite3`` (one ``NAME.db3`` file), each inside
the bag folder ``NAME/`` next to ``metadata.yaml``. Reading also accepts a bare ``.mcap`` or
``.db3`` file.

Bags of a KITTI sequence
------------------------
* ``topic`` (default ``/points``): one sensor_msgs/msg/PointCloud2 per scan, height 1, fields
  ``x y z intensity`` (FLOAT32; metres, reflectance) and, when the sequence has
  ``velodyne_times/``, ``time`` (FLOAT32 seconds relative to the header stamp).
* ``odom_topic`` (default ``/ground_truth``), only when the sequence has ``poses.txt``: one
  nav_msgs/msg/Odometry per scan, the LiDAR pose ``T_map_lidar`` (metres, unit quaternion) with
  header frame ``map_frame`` and child frame ``frame_id``; twist and covariances zero.

Stamp convention: the header stamp of scan ``i`` is the value of line ``i`` of ``times.txt``
(seconds) taken as is, with no epoch added, rounded to the nanosecond; the bag record time of
both messages of the scan is the same instant (ns). KITTI's times start at 0, so these bags begin
at 1970-01-01T00:00:00 UTC. Stamps must lie in 0 .. 2**31 - 1 s.

Output
------
A bag is built in the hidden folder ``.NAME.partial`` next to its destination and renamed into
place only once complete; any failure (or an interrupt) removes it, so no partial bag is ever
left behind.

Errors
------
Reading problems (missing, truncated or corrupted files, undecodable messages) raise
:class:`BagError`, whose message names the bag and its storage file. Bags written by rosbags carry
no chunk checksums, so flipped bytes inside a message payload of such a bag go unnoticed unless
they break the message's structure; structural damage and truncation are always caught.
"""
from __future__ import annotations

import os
import shutil
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
from rosbags.convert.converter import create_connections_converters
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from tqdm import tqdm

from hessianforge_ros.datasets.kitti import KittiSequence
from msg_adapters.point_cloud2 import Cloud, CloudError, make_cloud_fields, read_cloud
from msg_adapters.poses import matrix_to_quaternion, pose_to_matrix, time_to_seconds

STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
STORAGE_SUFFIXES = (".mcap", ".db3")
BAG_VERSION = 8  # rosbag2 metadata version written by ROS 2 Jazzy
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_TYPES = (ODOMETRY, "geometry_msgs/msg/PoseStamped",
              "geometry_msgs/msg/PoseWithCovarianceStamped")
MAX_STAMP_NS = (2**31 - 1) * 10**9  # builtin_interfaces/Time.sec is an int32

_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
_T = _TYPESTORE.types


class BagError(ValueError):
    """A bag is missing, unreadable, truncated or corrupted, or lacks what was asked of it."""


@dataclass
class BagInfo:
    """Summary of a rosbag2.

    Attributes:
        path: the bag (folder or storage file).
        start_ns: record time of the earliest message (ns since the epoch).
        duration_ns: time from the earliest to the latest message (ns).
        topics: topic name -> (message type, message count).
    """

    path: Path
    start_ns: int
    duration_ns: int
    topics: dict[str, tuple[str, int]]


def _where(path: Path) -> str:
    """The bag path for messages, with its storage file's name when a folder holds exactly one."""
    if path.is_dir():
        files = sorted(f.name for f in path.iterdir() if f.suffix in STORAGE_SUFFIXES)
        if len(files) == 1:
            return f"{path} ({files[0]})"
    return str(path)


@contextmanager
def _reader(bag) -> Iterator[Reader]:
    """An open rosbags Reader of ``bag``; any failure while it is in use becomes a BagError."""
    path = Path(bag)
    if path.suffix == ".bag" and path.is_file():
        raise BagError(f"{path}: a ROS 1 bag; convert it first (convert ros1 {path} --out BAG)")
    try:
        with Reader(path) as reader:
            yield reader
    except BagError:
        raise
    except Exception as error:  # rosbags raises ReaderError, but also OSError, sqlite3 and decode errors
        raise BagError(f"{_where(path)}: not a readable rosbag2 ({error})") from error


def _stamp_ns(seconds: float, source: Path) -> int:
    """A stamp (s) as whole nanoseconds; ``source`` names the file it came from in errors."""
    ns = round(float(seconds) * 1e9)
    if not 0 <= ns <= MAX_STAMP_NS:
        raise ValueError(f"{source}: stamp {seconds} s is outside 0 .. 2**31 - 1 s")
    return ns


def _header(stamp_ns: int, frame_id: str):
    """A rosbags std_msgs/Header at ``stamp_ns`` (ns since the epoch)."""
    sec, nanosec = divmod(stamp_ns, 10**9)
    return _T["std_msgs/msg/Header"](
        stamp=_T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id=frame_id)


def _cloud_message(frame, stamp_ns: int, frame_id: str):
    """A rosbags PointCloud2 of a KITTI frame (x y z intensity [time], FLOAT32)."""
    fields, point_step, data = make_cloud_fields(frame.points, frame.intensity, frame.times)
    width = len(frame.points)
    return _T[POINT_CLOUD2](
        header=_header(stamp_ns, frame_id), height=1, width=width,
        fields=[_T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=c)
                for n, o, d, c in fields],
        is_bigendian=False, point_step=point_step, row_step=point_step * width,
        data=np.frombuffer(data, dtype=np.uint8),
        is_dense=bool(np.isfinite(frame.points).all()))


def _odometry_message(pose: np.ndarray, stamp_ns: int, map_frame: str, child_frame: str):
    """A rosbags Odometry holding T_map_child (4, 4); twist and covariances zero."""
    x, y, z, w = matrix_to_quaternion(pose[:3, :3]).tolist()
    px, py, pz = np.asarray(pose[:3, 3], dtype=np.float64).tolist()
    zero = _T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    return _T[ODOMETRY](
        header=_header(stamp_ns, map_frame), child_frame_id=child_frame,
        pose=_T["geometry_msgs/msg/PoseWithCovariance"](
            pose=_T["geometry_msgs/msg/Pose"](
                position=_T["geometry_msgs/msg/Point"](x=px, y=py, z=pz),
                orientation=_T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)),
            covariance=np.zeros(36)),
        twist=_T["geometry_msgs/msg/TwistWithCovariance"](
            twist=_T["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
            covariance=np.zeros(36)))


def _storage_plugin(storage: str) -> StoragePlugin:
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {', '.join(STORAGES)}, got {storage!r}")
    return STORAGES[storage]


@contextmanager
def _staged(out_bag, overwrite: bool) -> Iterator[Path]:
    """Yield the path to write a bag folder at; it is moved to ``out_bag`` when the block succeeds.

    The bag is built as ``.NAME.partial/NAME`` next to ``out_bag`` (so its storage file already has
    its final name); on any exception the staging folder is removed and ``out_bag`` is untouched.
    An existing ``out_bag`` raises FileExistsError unless ``overwrite``.
    """
    out = Path(out_bag)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: exists already (remove it first, or overwrite it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.parent / f".{out.name}.partial"
    _remove(stage)
    stage.mkdir()
    try:
        yield stage / out.name
        if out.exists():
            old = out.parent / f".{out.name}.old"
            _remove(old)
            os.replace(out, old)
            os.replace(stage / out.name, out)
            _remove(old)
        else:
            os.replace(stage / out.name, out)
    finally:
        _remove(stage)


def _remove(path: Path) -> None:
    """Delete a folder tree or a file, if there is one."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def write_kitti_bag(seq_dir, out_bag, topic: str = "/points", frame_id: str = "lidar",
                    odom_topic: str = "/ground_truth", map_frame: str = "map",
                    storage: str = "mcap", overwrite: bool = False) -> int:
    """Write a KITTI odometry sequence folder as a rosbag2 (layout in the module docstring).

    Args:
        seq_dir: the sequence folder (see :mod:`hessianforge_ros.datasets.kitti`).
        out_bag: the bag folder to create.
        topic: PointCloud2 topic.
        frame_id: header frame of the clouds, child frame of the odometry.
        odom_topic: Odometry topic of the ground-truth LiDAR poses (written when poses exist).
        map_frame: header frame of the odometry.
        storage: ``"mcap"`` or ``"sqlite3"``.
        overwrite: replace an existing ``out_bag`` (only once the new bag is complete).

    Returns:
        The number of scans written.

    Raises:
        KittiFormatError: a file of the sequence is missing or malformed.
        ValueError: bad ``storage``, or a stamp outside 0 .. 2**31 - 1 s.
        FileExistsError: ``out_bag`` exists and ``overwrite`` is False.
    """
    plugin = _storage_plugin(storage)
    if topic == odom_topic:
        raise ValueError(f"the cloud and odometry topics must differ, both are {topic}")
    seq = KittiSequence(seq_dir)
    stamps_ns = [_stamp_ns(s, seq.path / "times.txt") for s in seq.stamps]
    with _staged(out_bag, overwrite) as path, \
            Writer(path, version=BAG_VERSION, storage_plugin=plugin) as writer:
        clouds = writer.add_connection(topic, POINT_CLOUD2, typestore=_TYPESTORE)
        odometry = (writer.add_connection(odom_topic, ODOMETRY, typestore=_TYPESTORE)
                    if seq.poses is not None else None)
        for frame, ns in zip(tqdm(seq, desc="bag", unit="scan"), stamps_ns):
            writer.write(clouds, ns, _TYPESTORE.serialize_cdr(
                _cloud_message(frame, ns, frame_id), POINT_CLOUD2))
            if odometry is not None:
                writer.write(odometry, ns, _TYPESTORE.serialize_cdr(
                    _odometry_message(frame.pose, ns, map_frame, frame_id), ODOMETRY))
    return len(seq)


def write_bag(out_dir) -> Path:
    """Write the KITTI sequence in ``out_dir`` as the mcap bag ``out_dir/bag`` (default topics).

    An earlier ``out_dir/bag`` is replaced once the new one is complete. Returns the bag path.
    """
    out_bag = Path(out_dir) / "bag"
    write_kitti_bag(out_dir, out_bag, overwrite=True)
    return out_bag


def convert_ros1(in_bags, out_bag, topics: Sequence[str] | None = None, storage: str = "mcap",
                 overwrite: bool = False) -> int:
    """Convert ROS 1 bag(s) into one rosbag2 with ROS 2 Jazzy message types.

    Standard types are mapped onto their ROS 2 definitions (e.g. ``std_msgs/Header`` loses
    ``seq``); types unknown to ROS 2 Jazzy keep the definition stored in the ROS 1 bag. Record
    times (ns), topics and message contents are kept.

    Args:
        in_bags: one ``.bag`` path, or several (a recording split into parts), merged by time.
        out_bag: the bag folder to create.
        topics: only these topics (all when None); a topic missing from the input raises.
        storage: ``"mcap"`` or ``"sqlite3"``.
        overwrite: replace an existing ``out_bag`` (only once the new bag is complete).

    Returns:
        The number of messages written.

    Raises:
        BagError: an input is not a readable ROS 1 bag, or lacks a requested topic.
        ValueError: bad ``storage``.
        FileExistsError: ``out_bag`` exists and ``overwrite`` is False.
    """
    plugin = _storage_plugin(storage)
    paths = [Path(in_bags)] if isinstance(in_bags, (str, os.PathLike)) else [Path(p) for p in in_bags]
    if not paths:
        raise ValueError("no ROS 1 bag given")
    for path in paths:
        if path.suffix != ".bag" or not path.is_file():
            raise BagError(f"{path}: not a ROS 1 bag file (expected an existing NAME.bag)")
    where = ", ".join(str(p) for p in paths)
    written = 0
    with _staged(out_bag, overwrite) as out:
        try:
            with AnyReader(paths) as reader, \
                    Writer(out, version=BAG_VERSION, storage_plugin=plugin) as writer:
                connections = reader.connections
                if topics is not None:
                    missing = sorted(set(topics) - {c.topic for c in connections})
                    if missing:
                        raise BagError(f"{where}: no topic {', '.join(missing)} (topics: "
                                       f"{', '.join(sorted({c.topic for c in connections}))})")
                    connections = [c for c in connections if c.topic in topics]
                targets, converters = create_connections_converters(
                    connections, get_typestore(Stores.ROS2_JAZZY), reader, writer)
                total = sum(c.msgcount for c in connections)
                for connection, timestamp, raw in tqdm(reader.messages(connections=connections),
                                                       total=total, desc="convert", unit="msg"):
                    writer.write(targets[(connection.id, connection.owner)], timestamp,
                                 converters[connection.msgtype](raw))
                    written += 1
        except BagError:
            raise
        except Exception as error:  # rosbags raises its own errors, but also OSError and decode errors
            raise BagError(f"{where}: cannot convert the ROS 1 bag ({error})") from error
    return written


def bag_info(bag) -> BagInfo:
    """Topics, message types, counts and time span of a rosbag2 (folder, ``.mcap`` or ``.db3``).

    Raises:
        BagError: unreadable bag, or a topic recorded with several message types.
    """
    with _reader(bag) as reader:
        topics = {}
        for name, info in reader.topics.items():
            if info.msgtype is None:
                types = sorted({c.msgtype for c in info.connections})
                raise BagError(f"{_where(Path(bag))}: topic {name} has several message types "
                               f"({', '.join(types)})")
            topics[name] = (info.msgtype, info.msgcount)
        return BagInfo(path=Path(bag), start_ns=reader.start_time if topics else 0,
                       duration_ns=reader.duration if topics else 0, topics=topics)


def read_bag(bag, topics: Iterable[str] | None = None, start_ns: int | None = None,
             stop_ns: int | None = None) -> Iterator[tuple[str, str, int, bytes]]:
    """Yield ``(topic, msgtype, timestamp_ns, cdr_bytes)`` for the messages of a rosbag2, by time.

    Args:
        bag: bag folder, or a bare ``.mcap`` / ``.db3`` file.
        topics: only these topics (all when None); one missing from the bag raises.
        start_ns: only messages recorded at or after this time (ns since the epoch).
        stop_ns: only messages recorded before this time (ns since the epoch).

    ``timestamp_ns`` is the record time; ``cdr_bytes`` the serialized message as stored
    (CDR with its 4-byte encapsulation header, as rclpy publishes and receives raw messages).

    Raises:
        BagError: unreadable, truncated or corrupted bag (also part-way through), or an unknown
            topic. When every message of the selection was asked for, a message count below the
            bag's own count is reported as truncation.
    """
    path = Path(bag)
    with _reader(path) as reader:
        connections = reader.connections
        if topics is not None:
            wanted = set(topics)
            missing = sorted(wanted - {c.topic for c in connections})
            if missing:
                raise BagError(f"{_where(path)}: no topic {', '.join(missing)} (topics: "
                               f"{', '.join(sorted({c.topic for c in connections}))})")
            connections = [c for c in connections if c.topic in wanted]
        if not connections:
            return
        count = 0
        for connection, timestamp, raw in reader.messages(connections, start_ns, stop_ns):
            count += 1
            yield connection.topic, connection.msgtype, timestamp, bytes(raw)
        expected = sum(c.msgcount for c in connections)
        if start_ns is None and stop_ns is None and count < expected:
            raise BagError(f"{_where(path)}: only {count} of the {expected} messages recorded "
                           f"could be read (truncated?)")


def _deserialize(path: Path, topic: str, msgtype: str, timestamp: int, raw: bytes):
    """Decode CDR bytes with the Jazzy types; a failure is a BagError naming the message."""
    try:
        return _TYPESTORE.deserialize_cdr(raw, msgtype)
    except Exception as error:  # a corrupted payload fails in many ways inside the decoder
        raise BagError(f"{_where(path)}: {topic} message at {timestamp} ns is corrupted "
                       f"({error})") from error


def _single_topic(path: Path, topic: str | None, msgtypes: Sequence[str]) -> str:
    """``topic`` after checking its type, or the bag's only topic of one of ``msgtypes``."""
    topics = bag_info(path).topics
    if topic is not None:
        if topic not in topics:
            raise BagError(f"{_where(path)}: no topic {topic} (topics: {', '.join(sorted(topics))})")
        if topics[topic][0] not in msgtypes:
            raise BagError(f"{_where(path)}: topic {topic} holds {topics[topic][0]}, "
                           f"expected {' or '.join(msgtypes)}")
        return topic
    candidates = sorted(name for name, (msgtype, _) in topics.items() if msgtype in msgtypes)
    if not candidates:
        raise BagError(f"{_where(path)}: no {' or '.join(msgtypes)} topic "
                       f"(topics: {', '.join(sorted(topics)) or 'none'})")
    if len(candidates) > 1:
        raise BagError(f"{_where(path)}: several {' or '.join(msgtypes)} topics "
                       f"({', '.join(candidates)}); name the one to read")
    return candidates[0]


def read_clouds(bag, topic: str | None = None, drop_zero: bool = True) -> Iterator[tuple[float, Cloud]]:
    """Yield ``(stamp_s, cloud)`` for each PointCloud2 on ``topic`` of a rosbag2, by record time.

    Args:
        bag: bag folder, or a bare ``.mcap`` / ``.db3`` file.
        topic: the PointCloud2 topic; None for the bag's only one.
        drop_zero: also drop points at exactly (0, 0, 0) (see :func:`read_cloud`).

    ``stamp_s`` is the header stamp (s), the same as ``cloud.stamp``; record times are in
    :func:`read_bag`.

    Raises:
        BagError: as :func:`read_bag`, a topic that is missing, ambiguous or of another type, or a
            cloud that cannot be decoded (including one without a valid point).
    """
    path = Path(bag)
    topic = _single_topic(path, topic, (POINT_CLOUD2,))
    for name, msgtype, timestamp, raw in read_bag(path, [topic]):
        msg = _deserialize(path, name, msgtype, timestamp, raw)
        try:
            cloud = read_cloud(msg, drop_zero=drop_zero)
        except CloudError as error:
            raise BagError(f"{_where(path)}: {name} cloud at {timestamp} ns: {error}") from error
        yield cloud.stamp, cloud


def read_odometry(bag, topic: str = "/ground_truth") -> tuple[np.ndarray, np.ndarray]:
    """Read the poses on ``topic`` (Odometry, PoseStamped or PoseWithCovarianceStamped).

    Returns:
        ``(stamps, poses)``: (M,) float64 header stamps (s) and (M, 4, 4) float64
        ``T_frame_child`` poses (metres), in record-time order.

    Raises:
        BagError: as :func:`read_bag`, a missing topic or one of another type, or a message that
            does not decode into a pose.
    """
    path = Path(bag)
    _single_topic(path, topic, POSE_TYPES)
    stamps, poses = [], []
    for name, msgtype, timestamp, raw in read_bag(path, [topic]):
        msg = _deserialize(path, name, msgtype, timestamp, raw)
        try:
            poses.append(pose_to_matrix(msg))
        except ValueError as error:
            raise BagError(f"{_where(path)}: {name} pose at {timestamp} ns: {error}") from error
        stamps.append(time_to_seconds(msg.header.stamp))
    return np.asarray(stamps, dtype=np.float64), np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)

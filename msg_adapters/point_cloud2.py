"""sensor_msgs/PointCloud2 <-> numpy, for rclpy messages and rosbags messages alike.

Decoding (:func:`read_cloud`) is duck-typed: it needs only the attributes ``header.stamp.sec``,
``header.stamp.nanosec``, ``header.frame_id``, ``height``, ``width``, ``fields`` (each with
``name``, ``offset``, ``datatype``, ``count``), ``is_bigendian``, ``point_step``, ``row_step``
and ``data`` (any byte buffer: ``bytes``, rclpy's ``array.array('B')``, rosbags' uint8 array).
The points are read through one numpy structured-dtype view over the buffer, so padding inside a
point (``point_step``) and at the end of each row (``row_step``) costs nothing.

Encoding is split in two: :func:`make_cloud_fields` returns plain field tuples and bytes (usable to
fill a rosbags dataclass), and :func:`to_point_cloud2` wraps them in an rclpy message. ROS message
classes are imported only inside the functions that build them, so this module imports without ROS.

Fields read
-----------
* ``x``, ``y``, ``z`` (metres): FLOAT32 or FLOAT64, required.
* intensity: the first of ``intensity``, ``i`` present; any numeric type. (``reflectivity`` is a
  different quantity and is not used as intensity.)
* per-point time: the first of ``t``, ``time``, ``timestamp``, ``offset_time`` present.
* ring: the first of ``ring``, ``line`` (Livox's laser line number) present; any integer type.

Other fields are ignored, whatever their type.

Per-point time rule
-------------------
The time field is turned into float64 seconds relative to the header stamp in three steps:

1. Unit by datatype: integer datatypes (INT8 ... UINT32) are nanoseconds; float datatypes
   (FLOAT32, FLOAT64) are seconds. Covers Ouster ``t`` (uint32 ns), Livox ``offset_time``
   (uint32 ns), Velodyne ``time`` (float32 s), Hesai/Robosense ``timestamp`` (float64 s).
2. Float values whose median magnitude exceeds 1e12 cannot be seconds (that is ~31,700 years) and
   are taken as nanoseconds instead (livox_ros_driver2 writes ``timestamp`` as float64 ns).
3. If the median of the result exceeds 1e8 s (1973 as a UNIX time; no scan lasts three years),
   the times are absolute and the header stamp is subtracted.

Relative times may be negative (drivers that stamp the end of the scan).

Invalid points
--------------
A point is dropped when any of x, y, z is NaN or +-Inf, when its per-point time is, or (with
``drop_zero``, the default) when x = y = z = 0 exactly, which organised drivers (Ouster, ...)
write for beams without a return.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .poses import seconds_to_time, time_to_seconds

# sensor_msgs/PointField datatype constants -> numpy type codes (byte order added per message).
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
UINT16, FLOAT32, FLOAT64 = 4, 7, 8
FLOAT_TYPES = (FLOAT32, FLOAT64)

INTENSITY_NAMES = ("intensity", "i")
TIME_NAMES = ("t", "time", "timestamp", "offset_time")
RING_NAMES = ("ring", "line")

NANOSECOND_FLOAT_MEDIAN = 1e12  # s; a float time median above this is read as nanoseconds
ABSOLUTE_TIME_MEDIAN = 1e8  # s; a time median above this is a UNIX time, made relative


class CloudError(ValueError):
    """A PointCloud2 message is malformed, empty, or has no valid point."""


@dataclass
class Cloud:
    """Valid points of one PointCloud2, in the message's frame.

    Attributes:
        xyz: (N, 3) float32 point coordinates (m).
        intensity: (N,) float32 intensity in the sensor's own units, or None.
        times: (N,) float64 per-point time (s) relative to ``stamp``, or None.
        ring: (N,) uint16 laser ring / line index, or None.
        stamp: header stamp (s since the epoch of the message clock).
        frame_id: header frame id.
        dropped: number of invalid points removed (see module docstring).
    """

    xyz: np.ndarray
    intensity: np.ndarray | None
    times: np.ndarray | None
    ring: np.ndarray | None
    stamp: float
    frame_id: str
    dropped: int


def _field_table(msg) -> dict[str, tuple[int, int, int]]:
    """Map each field name to (offset, datatype, count); a repeated name raises."""
    table: dict[str, tuple[int, int, int]] = {}
    for f in msg.fields:
        if f.name in table:
            raise CloudError(f"field '{f.name}' appears twice")
        table[f.name] = (int(f.offset), int(f.datatype), int(f.count))
    return table


def _first_present(table, names) -> str | None:
    return next((n for n in names if n in table), None)


def _view(msg, table, wanted: list[str]) -> np.ndarray:
    """(height, width) structured array view of the fields ``wanted`` over ``msg.data``."""
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    if height * width == 0:
        raise CloudError(f"empty cloud (height {height}, width {width})")
    order = ">" if msg.is_bigendian else "<"
    formats = []
    for name in wanted:
        offset, datatype, count = table[name]
        if datatype not in DATATYPES:
            raise CloudError(f"field '{name}' has unknown datatype {datatype} (expected 1..8)")
        # Only the first element of an array field is read; count 0 is taken as 1.
        end = offset + np.dtype(DATATYPES[datatype]).itemsize * max(count, 1)
        if offset < 0 or end > point_step:
            raise CloudError(
                f"field '{name}' spans bytes {offset}..{end} but point_step is {point_step}")
        formats.append(order + DATATYPES[datatype])
    if row_step < width * point_step:
        raise CloudError(
            f"row_step {row_step} < width {width} * point_step {point_step}")
    try:
        buf = np.frombuffer(msg.data, dtype=np.uint8)
    except TypeError as exc:
        raise CloudError(f"data is not a byte buffer ({type(msg.data).__name__})") from exc
    if buf.size < height * row_step:
        raise CloudError(
            f"data truncated: {buf.size} bytes < height {height} * row_step {row_step}")
    dtype = np.dtype({"names": wanted, "formats": formats,
                      "offsets": [table[n][0] for n in wanted], "itemsize": point_step})
    return np.ndarray((height, width), dtype=dtype, buffer=buf, strides=(row_step, point_step))


def _relative_seconds(raw: np.ndarray, datatype: int, stamp_msg) -> np.ndarray:
    """Apply the per-point time rule of the module docstring; returns float64 seconds."""
    times = raw.astype(np.float64)
    if datatype not in FLOAT_TYPES or np.median(np.abs(times)) > NANOSECOND_FLOAT_MEDIAN:
        times *= 1e-9
    if np.median(times) > ABSOLUTE_TIME_MEDIAN:
        # Subtract whole seconds first: keeps the float64 precision of the small remainder.
        times -= float(stamp_msg.sec)
        times -= float(stamp_msg.nanosec) * 1e-9
    return times


def read_cloud(msg, drop_zero: bool = True) -> Cloud:
    """Decode a PointCloud2 (rclpy or rosbags) into a :class:`Cloud` of its valid points.

    Args:
        msg: any object with the PointCloud2 attributes (see module docstring).
        drop_zero: also drop points at exactly (0, 0, 0), the no-return marker of organised
            drivers.

    Raises:
        CloudError: missing x/y/z, unknown datatype, a field past ``point_step``, ``row_step``
            too small, truncated data, zero points, or no valid point.
    """
    table = _field_table(msg)
    missing = [n for n in "xyz" if n not in table]
    if missing:
        raise CloudError(f"missing field(s) {', '.join(missing)} (fields: {sorted(table)})")
    for n in "xyz":
        if table[n][1] not in FLOAT_TYPES:
            raise CloudError(f"field '{n}' has datatype {table[n][1]}, expected FLOAT32 or FLOAT64")
    intensity_name = _first_present(table, INTENSITY_NAMES)
    time_name = _first_present(table, TIME_NAMES)
    ring_name = _first_present(table, RING_NAMES)
    extras = [n for n in (intensity_name, time_name, ring_name) if n is not None]
    points = _view(msg, table, ["x", "y", "z", *extras]).reshape(-1)

    xyz = np.empty((points.size, 3), dtype=np.float32)
    for k, n in enumerate("xyz"):
        xyz[:, k] = points[n]
    valid = np.isfinite(xyz).all(axis=1)
    if drop_zero:
        valid &= xyz.any(axis=1)
    if time_name is not None and table[time_name][1] in FLOAT_TYPES:
        valid &= np.isfinite(points[time_name])
    kept = int(np.count_nonzero(valid))
    if kept == 0:
        raise CloudError(f"no valid point among {points.size} (all NaN/Inf or zero)")
    columns = {n: points[n] for n in extras}
    if kept < points.size:
        xyz = xyz[valid]
        columns = {n: values[valid] for n, values in columns.items()}

    stamp_msg = msg.header.stamp
    return Cloud(
        xyz=xyz,
        intensity=columns[intensity_name].astype(np.float32) if intensity_name else None,
        times=(_relative_seconds(columns[time_name], table[time_name][1], stamp_msg)
               if time_name else None),
        ring=columns[ring_name].astype(np.uint16) if ring_name else None,
        stamp=time_to_seconds(stamp_msg), frame_id=str(msg.header.frame_id),
        dropped=points.size - kept)


def make_cloud_fields(xyz, intensity=None, times=None, ring=None):
    """Pack points into PointCloud2 pieces (little-endian, height 1).

    Layout, in this order, each present only when given: ``x``, ``y``, ``z``, ``intensity``
    (FLOAT32), ``time`` (FLOAT32 seconds relative to the header stamp, as Velodyne drivers write
    it), ``ring`` (UINT16); ``point_step`` is rounded up to a multiple of 4 bytes.

    Args:
        xyz: (N, 3) point coordinates (m).
        intensity: (N,) intensities, or None.
        times: (N,) per-point times (s) relative to the stamp, or None.
        ring: (N,) ring indices in 0..65535, or None.

    Returns:
        (fields, point_step, data): ``fields`` a list of (name, offset, datatype, count) tuples,
        ``point_step`` in bytes, ``data`` the N * point_step bytes.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must have shape (N, 3), got {xyz.shape}")
    n = xyz.shape[0]
    columns = [("x", xyz[:, 0], FLOAT32), ("y", xyz[:, 1], FLOAT32), ("z", xyz[:, 2], FLOAT32)]
    for name, values, datatype in (("intensity", intensity, FLOAT32), ("time", times, FLOAT32),
                                   ("ring", ring, UINT16)):
        if values is None:
            continue
        values = np.asarray(values)
        if values.shape != (n,):
            raise ValueError(f"{name} must have shape ({n},), got {values.shape}")
        columns.append((name, values, datatype))

    fields, offset = [], 0
    for name, _, datatype in columns:
        fields.append((name, offset, datatype, 1))
        offset += np.dtype(DATATYPES[datatype]).itemsize
    point_step = -(-offset // 4) * 4
    dtype = np.dtype({"names": [c[0] for c in columns],
                      "formats": ["<" + DATATYPES[c[2]] for c in columns],
                      "offsets": [f[1] for f in fields], "itemsize": point_step})
    packed = np.zeros(n, dtype=dtype)
    for name, values, _ in columns:
        packed[name] = values
    return fields, point_step, packed.tobytes()


def to_point_cloud2(xyz, stamp: float, frame_id: str, intensity=None, times=None, ring=None):
    """Build an rclpy ``sensor_msgs.msg.PointCloud2`` (height 1) from points.

    Args:
        xyz: (N, 3) point coordinates (m) in ``frame_id``.
        stamp: header stamp (s).
        frame_id: header frame id.
        intensity, times, ring: optional (N,) arrays, as in :func:`make_cloud_fields`.

    ``is_dense`` is True when every coordinate is finite.
    """
    from sensor_msgs.msg import PointCloud2, PointField

    fields, point_step, data = make_cloud_fields(xyz, intensity, times, ring)
    n = len(data) // point_step
    msg = PointCloud2()
    msg.header.stamp = seconds_to_time(stamp)
    msg.header.frame_id = frame_id
    msg.height, msg.width = 1, n
    msg.fields = [PointField(name=name, offset=offset, datatype=datatype, count=count)
                  for name, offset, datatype, count in fields]
    msg.is_bigendian = False
    msg.point_step, msg.row_step = point_step, point_step * n
    msg.data = data
    msg.is_dense = bool(np.isfinite(np.asarray(xyz)).all())
    return msg

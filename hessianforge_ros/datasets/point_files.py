"""One LiDAR scan per file: PLY and PCD point clouds, read with the node's PointCloud2 field rules.

MaiCity ships its scans as ``velodyne/NNNNN.ply`` and the Newer College examples used by SHINE-Mapping
and PIN-SLAM as ``pcd/*.pcd``, both beside KITTI-style ``poses.txt`` / ``calib.txt``. A file's vertex
(PLY) or point (PCD) table is a packed record per point, which is what a PointCloud2 carries, so
:func:`read_point_file` wraps the records as one and decodes them with
:func:`msg_adapters.point_cloud2.read_cloud`. Files and live messages therefore share one set of
rules: which field is the intensity (``intensity``, ``i``) or the per-point time (``t``, ``time``,
``timestamp``, ``offset_time``), the time's unit (integer types are nanoseconds, float types
seconds, e.g. Ouster's uint32 ``t``), absolute times made relative to the scan stamp, and points
dropped when a coordinate is NaN/Inf or all three are exactly zero (organised Ouster scans write
zeros where a beam had no return).

PLY: ascii, binary_little_endian and binary_big_endian, parsed by trimesh; faces, if any, are ignored.
PCD (the Point Cloud Library's format, version 0.7 and earlier): DATA ascii, binary and
binary_compressed (LZF, decompressed here). The PCD ``VIEWPOINT`` is not applied: scans are taken to
be in the sensor frame, as LiDAR drivers and dataset tools write them.
"""
from __future__ import annotations

import io
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from msg_adapters.point_cloud2 import DATATYPES, Cloud, read_cloud
from msg_adapters.poses import split_seconds

SUFFIXES = (".ply", ".pcd")
_DATATYPE_OF = {code: datatype for datatype, code in DATATYPES.items()}  # "f4" -> 7, ...
_PCD_TYPES = {"F": "f", "I": "i", "U": "u"}


class PointFileError(ValueError):
    """A point file is malformed, of an unsupported kind, or has no valid point."""


def read_point_file(path: str | Path, stamp: float = 0.0, points_only: bool = False) -> Cloud:
    """Read the valid points of one ``.ply`` or ``.pcd`` scan.

    Args:
        path: the file.
        stamp: the scan's time (s); absolute per-point times are made relative to it.
        points_only: read x, y, z alone, and keep points at exactly (0, 0, 0) (a ground-truth
            cloud rather than a scan: its other fields, whatever their type, are ignored).

    Returns:
        a :class:`msg_adapters.point_cloud2.Cloud`: xyz (N, 3) float32 (m), intensity (N,) or None,
        times (N,) float64 s relative to ``stamp`` or None, ring, and how many points were dropped.

    Raises:
        PointFileError: unknown suffix, malformed header or data, missing x/y/z, no valid point;
            the message starts with the file's path.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise PointFileError(f"{path}: unknown point file type (expected one of {', '.join(SUFFIXES)})")
    try:
        records = _ply_records(path) if suffix == ".ply" else _pcd_records(path)
        if points_only:
            missing = [n for n in "xyz" if n not in records.dtype.names]
            if missing:
                raise PointFileError(f"{path}: missing field(s) {', '.join(missing)}")
            records = records[["x", "y", "z"]]
        return read_cloud(_as_message(records, stamp), drop_zero=not points_only)
    except PointFileError:
        raise
    except (ValueError, TypeError) as exc:  # CloudError, or numpy refusing a garbled table
        raise PointFileError(f"{path}: {exc}") from None


def _as_message(records: np.ndarray, stamp: float) -> SimpleNamespace:
    """A PointCloud2-shaped view (little-endian, one row) of a 1-D structured array of points."""
    little = np.dtype([(name, records.dtype.fields[name][0].newbyteorder("<"))
                       for name in records.dtype.names])  # packed, in the records' field order
    fields = []
    for name in little.names:
        dtype, offset = little.fields[name][:2]
        code = _DATATYPE_OF.get(f"{dtype.base.kind}{dtype.base.itemsize}", 0)  # 0: a type PointCloud2 lacks
        fields.append(SimpleNamespace(name=name, offset=offset, datatype=code, count=_count(dtype)))
    data = np.ascontiguousarray(records.astype(little)).view(np.uint8).reshape(-1)
    sec, nanosec = split_seconds(stamp)
    header = SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec), frame_id="")
    return SimpleNamespace(header=header, height=1, width=len(records), fields=fields,
                           is_bigendian=False, point_step=little.itemsize,
                           row_step=little.itemsize * len(records), data=data)



def _count(field: np.dtype) -> int:
    """Values per point of a field's dtype: 1, or the length of a COUNT > 1 sub-array."""
    return max(1, int(np.prod(field.shape)))

def _ply_records(path: Path) -> np.ndarray:
    """The vertex table of a PLY file as a structured array (one record per point).

    trimesh parses the file and keeps every vertex property in ``metadata["_ply_raw"]``: a
    structured array for binary files, a dict of columns for ASCII ones.
    """
    import trimesh

    try:
        loaded = trimesh.load(path, file_type="ply", process=False)
    except Exception as exc:  # trimesh raises many types for a malformed file
        raise PointFileError(f"{path}: not a readable PLY file ({exc})") from None
    raw = getattr(loaded, "metadata", {}).get("_ply_raw", {}).get("vertex", {}).get("data")
    if isinstance(raw, dict):  # ASCII files: one (N, 1) array per property
        columns = {name: np.asarray(values).reshape(len(values), -1) for name, values in raw.items()}
        records = np.zeros(len(next(iter(columns.values()), [])),
                           dtype=[(n, c.dtype, c.shape[1:] if c.shape[1] > 1 else ())
                                  for n, c in columns.items()])
        for name, values in columns.items():
            records[name] = values.reshape(records[name].shape)
        return records
    if not isinstance(raw, np.ndarray) or raw.dtype.names is None:
        raise PointFileError(f"{path}: no vertex table")
    return raw.reshape(-1)


def _pcd_records(path: Path) -> np.ndarray:
    """The points of a PCD file as a structured array (one record per point)."""
    blob = path.read_bytes()
    header, offset = {}, 0
    while "DATA" not in header:
        end = blob.find(b"\n", offset)
        if end < 0:
            raise PointFileError(f"{path}: PCD header ends before its DATA line")
        line = blob[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if line and not line.startswith("#"):
            key, *values = line.split()
            header[key.upper()] = values
    try:
        names = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        kinds = header["TYPE"]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(names))]
        grid = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0]) if "WIDTH" in header else None
        points = int(header["POINTS"][0]) if "POINTS" in header else grid
        if points is None:
            raise KeyError("'POINTS' (and 'WIDTH')")
    except (KeyError, IndexError, ValueError) as exc:
        raise PointFileError(f"{path}: PCD header lacks or garbles {exc}") from None
    if grid is not None and grid != points:
        raise PointFileError(f"{path}: PCD header has POINTS {points} but WIDTH x HEIGHT {grid}")
    if not len(names) == len(sizes) == len(kinds) == len(counts):
        raise PointFileError(f"{path}: PCD header has {len(names)} FIELDS, {len(sizes)} SIZE, "
                             f"{len(kinds)} TYPE and {len(counts)} COUNT entries")
    if any(k.upper() not in _PCD_TYPES for k in kinds):
        raise PointFileError(f"{path}: PCD TYPE entries must be F, I or U, got {kinds}")
    # Padding fields are all named "_" (PCL's point types): give each its own name.
    names = [f"_{k}" if n == "_" else n for k, n in enumerate(names)]
    columns = [(n, f"<{_PCD_TYPES[k.upper()]}{s}", (c,) if c > 1 else ())
               for n, s, k, c in zip(names, sizes, kinds, counts)]
    dtype = np.dtype(columns)
    encoding = header["DATA"][0].lower() if header["DATA"] else ""
    body = blob[offset:]
    if encoding == "binary":
        if len(body) < points * dtype.itemsize:
            raise PointFileError(f"{path}: {len(body)} B of binary data for {points} points of "
                                 f"{dtype.itemsize} B")
        return np.frombuffer(body, dtype=dtype, count=points).copy()
    if encoding == "binary_compressed":
        return _pcd_compressed(path, body, dtype, points)
    if encoding == "ascii":
        return _pcd_ascii(path, body, dtype, points)
    raise PointFileError(f"{path}: PCD DATA must be ascii, binary or binary_compressed, got {encoding!r}")


def _pcd_ascii(path: Path, body: bytes, dtype: np.dtype, points: int) -> np.ndarray:
    """ASCII PCD rows (one point per line, every field's values in order) -> records."""
    width = sum(_count(dtype[n]) for n in dtype.names)
    try:
        table = np.loadtxt(io.BytesIO(body), dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise PointFileError(f"{path}: ASCII PCD data is not a table of numbers ({exc})") from None
    if table.size != points * width:
        raise PointFileError(f"{path}: {table.size} ASCII values for {points} points of {width}")
    table = table.reshape(points, width)
    records = np.zeros(points, dtype=dtype)
    column = 0
    for name in dtype.names:
        count = _count(dtype[name])
        records[name] = table[:, column:column + count].reshape(records[name].shape)
        column += count
    return records


def _pcd_compressed(path: Path, body: bytes, dtype: np.dtype, points: int) -> np.ndarray:
    """binary_compressed PCD: two uint32 sizes, then LZF data holding each field's column in turn."""
    if len(body) < 8:
        raise PointFileError(f"{path}: binary_compressed data lacks its two size words")
    packed, unpacked = (int(v) for v in np.frombuffer(body[:8], dtype="<u4"))
    if unpacked != points * dtype.itemsize:
        raise PointFileError(f"{path}: binary_compressed data unpacks to {unpacked} B, expected "
                             f"{points} points of {dtype.itemsize} B")
    if len(body) < 8 + packed:
        raise PointFileError(f"{path}: binary_compressed data truncated ({len(body) - 8} of {packed} B)")
    try:
        raw = lzf_decompress(body[8:8 + packed], unpacked)
    except ValueError as exc:
        raise PointFileError(f"{path}: {exc}") from None
    records = np.zeros(points, dtype=dtype)
    start = 0
    for name in dtype.names:
        field = dtype[name]
        column = np.frombuffer(raw, dtype=field.base, count=points * _count(field), offset=start)
        records[name] = column.reshape(records[name].shape)
        start += points * field.itemsize
    return records


def lzf_decompress(data: bytes, size: int) -> bytes:
    """Decompress an LZF stream (the format of liblzf, which PCL uses) of known output ``size``.

    The stream is a sequence of runs, each led by a control byte c: c < 32 copies the next c + 1
    bytes; otherwise the run repeats n + 2 bytes that start d + 1 bytes back in the output, with
    n = c >> 5 (n = 7 means 7 plus the next byte) and d = (c & 31) << 8 plus the byte after that.

    Raises:
        ValueError: the stream is corrupt (a run reads past its end, refers before the start, or
            the output is not ``size`` bytes).
    """
    out = bytearray(size)
    ip = op = 0
    n = len(data)
    while ip < n:
        ctrl = data[ip]
        ip += 1
        if ctrl < 32:
            length = ctrl + 1
            if ip + length > n or op + length > size:
                raise ValueError(f"corrupt LZF data: a literal run of {length} B at byte {ip - 1} overflows")
            out[op:op + length] = data[ip:ip + length]
            ip += length
            op += length
            continue
        length = ctrl >> 5
        if length == 7:
            if ip >= n:
                raise ValueError("corrupt LZF data: stream ends inside a run header")
            length += data[ip]
            ip += 1
        if ip >= n:
            raise ValueError("corrupt LZF data: stream ends inside a run header")
        ref = op - ((ctrl & 31) << 8) - data[ip] - 1
        ip += 1
        length += 2
        if ref < 0 or op + length > size:
            raise ValueError(f"corrupt LZF data: a back reference at byte {ip - 2} points outside the output")
        distance = op - ref
        if distance >= length:
            out[op:op + length] = out[ref:ref + length]
        else:  # overlapping: the last `distance` bytes repeat
            out[op:op + length] = (out[ref:op] * (length // distance + 1))[:length]
        op += length
    if op != size:
        raise ValueError(f"corrupt LZF data: {op} B decompressed, expected {size}")
    return bytes(out)

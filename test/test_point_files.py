"""PLY / PCD scan files and the sequence folders that hold them (MaiCity, Newer College layouts)."""
import numpy as np
import pytest

from hessianforge_ros.datasets.kitti import Frame, KittiFormatError, KittiSequence, write_kitti_sequence
from hessianforge_ros.datasets.point_files import PointFileError, lzf_decompress, read_point_file
from hessianforge_ros.datasets.scans import kitti_scans

# An Ouster-like point: float32 x y z intensity, uint32 t (ns from the scan start), one padding
# byte, uint16 ring, and a three-float field (COUNT 3) that is not read.
FIELDS = ["x", "y", "z", "intensity", "t", "_", "ring", "normal"]
DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("t", "<u4"),
                  ("_1", "u1"), ("ring", "<u2"), ("normal", "<f4", (3,))])


def _records(rng, n=40):
    records = np.zeros(n, dtype=DTYPE)
    for axis in "xyz":
        records[axis] = rng.normal(0.0, 10.0, n).astype(np.float32)
    records["intensity"] = rng.integers(0, 255, n)
    records["t"] = np.sort(rng.integers(0, 100_000_000, n))
    records["ring"] = rng.integers(0, 64, n)
    records["normal"] = rng.normal(size=(n, 3))
    records[3]["x"] = records[3]["y"] = records[3]["z"] = 0.0  # no return: dropped
    records[7]["y"] = np.nan  # dropped
    return records


def _expected(records):
    xyz = np.column_stack([records[a] for a in "xyz"])
    keep = np.isfinite(xyz).all(axis=1) & xyz.any(axis=1)
    return records[keep]


def _lzf_compress(data: bytes) -> bytes:
    """A greedy LZF encoder (longest earlier match of 3+ bytes within 8 KiB) for the tests."""
    out, literal, i = bytearray(), bytearray(), 0

    def flush():
        for k in range(0, len(literal), 32):
            chunk = literal[k:k + 32]
            out.append(len(chunk) - 1)
            out.extend(chunk)
        literal.clear()

    while i < len(data):
        best_len, best_off = 0, 0
        for j in range(max(0, i - 8192), i):
            length = 0
            while i + length < len(data) and length < 264 and data[j + length] == data[i + length]:
                length += 1
            if length > best_len:
                best_len, best_off = length, i - j - 1
        if best_len >= 3:
            flush()
            n = best_len - 2
            if n < 7:
                out.append((n << 5) | (best_off >> 8))
            else:
                out.append((7 << 5) | (best_off >> 8))
                out.append(n - 7)
            out.append(best_off & 255)
            i += best_len
        else:
            literal.append(data[i])
            i += 1
    flush()
    return bytes(out)


def _pcd_header(records, encoding):
    sizes = [records.dtype[n].base.itemsize for n in records.dtype.names]
    kinds = [records.dtype[n].base.kind.upper() for n in records.dtype.names]
    counts = [int(np.prod(records.dtype[n].shape)) or 1 for n in records.dtype.names]
    return ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
            f"FIELDS {' '.join(FIELDS)}\nSIZE {' '.join(map(str, sizes))}\n"
            f"TYPE {' '.join(kinds)}\nCOUNT {' '.join(map(str, counts))}\n"
            f"WIDTH {len(records)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(records)}\n"
            f"DATA {encoding}\n").encode()


def write_pcd(path, records, encoding):
    header = _pcd_header(records, encoding)
    if encoding == "binary":
        body = records.tobytes()
    elif encoding == "ascii":
        rows = []
        for r in records:
            values = [repr(float(r[n])) if records.dtype[n].kind == "f" else str(int(r[n]))
                      for n in ("x", "y", "z", "intensity", "t", "_1", "ring")]
            rows.append(" ".join(values + [repr(float(v)) for v in r["normal"]]))
        body = ("\n".join(rows) + "\n").encode()
    else:  # binary_compressed: each field's column in turn, then LZF
        columns = b"".join(np.ascontiguousarray(records[n]).tobytes() for n in records.dtype.names)
        packed = _lzf_compress(columns)
        body = np.array([len(packed), len(columns)], dtype="<u4").tobytes() + packed
    path.write_bytes(header + body)


def write_ply(path, records, encoding):
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(encoding)
    names = ("x", "y", "z", "intensity", "t", "ring")
    kinds = {"x": "float", "y": "float", "z": "float", "intensity": "float", "t": "uint", "ring": "ushort"}
    header = (f"ply\nformat {encoding} 1.0\ncomment a LiDAR scan\nelement vertex {len(records)}\n"
              + "".join(f"property {kinds[n]} {n}\n" for n in names) + "end_header\n").encode()
    if order is None:
        body = "".join(" ".join(repr(float(r[n])) if kinds[n] == "float" else str(int(r[n])) for n in names)
                       + "\n" for r in records).encode()
    else:
        table = np.zeros(len(records), dtype=[(n, order + records.dtype[n].str[1:]) for n in names])
        for n in names:
            table[n] = records[n]
        body = table.tobytes()
    path.write_bytes(header + body)


def _check(cloud, expected, stamp_offset=0.0):
    np.testing.assert_array_equal(cloud.xyz, np.column_stack([expected[a] for a in "xyz"]))
    np.testing.assert_array_equal(cloud.intensity, expected["intensity"])
    np.testing.assert_allclose(cloud.times, expected["t"] * 1e-9 - stamp_offset, atol=1e-9)
    np.testing.assert_array_equal(cloud.ring, expected["ring"])
    assert cloud.dropped == 2


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_files_of_every_encoding_give_the_same_points_times_and_rings(tmp_path, encoding):
    records = _records(np.random.default_rng(0))
    write_pcd(tmp_path / "scan.pcd", records, encoding)
    _check(read_point_file(tmp_path / "scan.pcd"), _expected(records))


@pytest.mark.parametrize("encoding", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_files_of_every_encoding_give_the_same_points_times_and_rings(tmp_path, encoding):
    records = _records(np.random.default_rng(1))
    write_ply(tmp_path / "scan.ply", records, encoding)
    _check(read_point_file(tmp_path / "scan.ply"), _expected(records))


def test_absolute_point_times_are_made_relative_to_the_scan_stamp(tmp_path):
    records = _records(np.random.default_rng(2))
    stamp = 1_583_836_591.182590976
    points = np.zeros(len(records), dtype=[(n, "<f8" if n == "t" else records.dtype[n].base.str)
                                           for n in ("x", "y", "z", "t")])
    for n in "xyz":
        points[n] = records[n]
    points["t"] = stamp + records["t"] * 1e-9  # float64 UNIX seconds, as some drivers write
    header = ("VERSION 0.7\nFIELDS x y z t\nSIZE 4 4 4 8\nTYPE F F F F\nCOUNT 1 1 1 1\n"
              f"WIDTH {len(points)}\nHEIGHT 1\nPOINTS {len(points)}\nDATA binary\n").encode()
    (tmp_path / "abs.pcd").write_bytes(header + points.tobytes())
    cloud = read_point_file(tmp_path / "abs.pcd", stamp=stamp)
    np.testing.assert_allclose(cloud.times, _expected(records)["t"] * 1e-9, atol=1e-6)
    assert cloud.intensity is None


def test_lzf_follows_the_liblzf_format():
    # literal "abc"; a 5-byte copy from 3 back (overlapping: "abcab"); a 12-byte copy from 1 back
    # (n = 7 + 3 extension); literal "Z".
    stream = bytes([2]) + b"abc" + bytes([(3 << 5) | 0, 2]) + bytes([(7 << 5) | 0, 3, 0]) + bytes([0]) + b"Z"
    assert lzf_decompress(stream, 3 + 5 + 12 + 1) == b"abc" + b"abcab" + b"b" * 12 + b"Z"
    data = bytes(np.random.default_rng(3).integers(0, 4, 3000, dtype=np.uint8)) * 3
    assert lzf_decompress(_lzf_compress(data), len(data)) == data
    for corrupt, size, what in [(bytes([5]) + b"ab", 6, "literal run"),
                                (bytes([(1 << 5), 9]), 3, "back reference"),
                                (bytes([0]) + b"a", 2, "1 B decompressed")]:
        with pytest.raises(ValueError, match=what):
            lzf_decompress(corrupt, size)


# x, y, z columns (float32) of 24 points (i % 4, i // 4 % 3, 1.5), compressed by liblzf (the
# body of a binary_compressed PCD written by Open3D): an encoder other than the test's own.
LIBLZF_STREAM = bytes.fromhex(
    "010000400001803f20050040200220034000e0470fe00300405be003034077e00403e00600e0032b400be004"
    "2b20af00c020bbe04f0301c03f")


def test_lzf_decodes_a_stream_liblzf_wrote():
    points = np.array([[i % 4, (i // 4) % 3, 1.5] for i in range(24)], dtype=np.float32)
    columns = b"".join(np.ascontiguousarray(points[:, k]).tobytes() for k in range(3))
    assert lzf_decompress(LIBLZF_STREAM, len(columns)) == columns


def test_bad_point_files_are_named_with_what_is_wrong(tmp_path):
    records = _records(np.random.default_rng(4))
    cases = {
        "no_fields.pcd": (b"VERSION 0.7\nSIZE 4\nTYPE F\nPOINTS 1\nDATA ascii\n1\n", "lacks or garbles 'FIELDS'"),
        "short.pcd": (_pcd_header(records, "binary") + records.tobytes()[:-5], "B of binary data for 40 points"),
        "odd.pcd": (_pcd_header(records, "zip"), "DATA must be ascii, binary or binary_compressed"),
        "nodata.pcd": (b"VERSION 0.7\nFIELDS x y z\n", "header ends before its DATA line"),
        "noxyz.pcd": (b"FIELDS a b c\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "missing field"),
        "garbled.ply": (b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\n", "PLY"),
        "scan.xyz": (b"1 2 3\n", "unknown point file type"),
        "twice.pcd": (b"FIELDS x y z x\nSIZE 4 4 4 4\nTYPE F F F F\nPOINTS 1\nDATA ascii\n1 2 3 4\n",
                      "occurs more than once"),
        "size3.pcd": (b"FIELDS x y z\nSIZE 4 4 3\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "f3"),
        "grid.pcd": (b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 3\nHEIGHT 1\nPOINTS 2\nDATA ascii\n",
                     "POINTS 2 but WIDTH x HEIGHT 3"),
    }
    for name, (content, message) in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(PointFileError, match=message) as raised:
            read_point_file(tmp_path / name)
        assert name in str(raised.value)


def _sequence_frames(rng, count=3):
    return [Frame(points=rng.normal(0.0, 15.0, (60, 3)).astype(np.float32),
                  intensity=rng.random(60).astype(np.float32), times=None, stamp=0.1 * k,
                  pose=np.eye(4) + np.pad(rng.normal(0, 1, (3, 1)), ((0, 1), (3, 0))), index=k)
            for k in range(count)]


def test_a_maicity_like_sequence_of_ply_scans_reads_as_its_bin_twin(tmp_path):
    """velodyne/NNNNN.ply beside poses.txt / calib.txt: the same frames as the .bin sequence."""
    rng = np.random.default_rng(5)
    tr = np.eye(4)
    tr[:3, 3] = [0.3, -0.1, 0.2]
    bins, plys = tmp_path / "bin", tmp_path / "ply"
    write_kitti_sequence(bins, _sequence_frames(rng), calib_tr=tr)
    (plys / "velodyne").mkdir(parents=True)
    for name in ("poses.txt", "calib.txt", "times.txt"):
        (plys / name).write_bytes((bins / name).read_bytes())
    for k, frame in enumerate(KittiSequence(bins)):
        records = np.zeros(len(frame.points), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                                     ("intensity", "<f4"), ("t", "<u4"), ("ring", "<u2")])
        for axis, column in zip("xyz", frame.points.T):
            records[axis] = column
        records["intensity"] = frame.intensity
        write_ply(plys / "velodyne" / f"{k:05d}.ply", records, "binary_little_endian")
    twin, seq = KittiSequence(bins), KittiSequence(plys)
    assert len(seq) == 3 and seq.suffix == ".ply" and seq.indices == [0, 1, 2]
    for a, b in zip(twin, seq):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.intensity, b.intensity)
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-12)
        assert a.stamp == b.stamp and np.all(b.times == 0.0)
    total, scans = kitti_scans(plys, 1, None)  # what `map` reads
    assert total == 2 and [len(s.points) for s in scans] == [60, 60]


def test_a_newer_college_like_pcd_folder_takes_its_stamps_and_order_from_the_names(tmp_path):
    """pcd/cloud_<s>_<ns>.pcd without times.txt: stamps from the names, scans in time order."""
    rng = np.random.default_rng(6)
    (tmp_path / "pcd").mkdir()
    names = ["cloud_1583836599_900000000", "cloud_1583836600_000000000", "cloud_1583836600_100000000"]
    for name in reversed(names):  # written out of order
        write_pcd(tmp_path / "pcd" / f"{name}.pcd", _records(rng), "binary")
    poses = np.tile(np.eye(4)[:3].reshape(1, 12), (3, 1))
    np.savetxt(tmp_path / "poses.txt", poses)
    seq = KittiSequence(tmp_path)
    np.testing.assert_allclose(seq.stamps, [1583836599.9, 1583836600.0, 1583836600.1], atol=1e-6)
    frame = seq[2]
    assert frame.points.shape == (38, 3) and frame.times.dtype == np.float32
    assert 0.0 <= frame.times.min() and frame.times.max() < 0.1  # Ouster t: ns from the scan start

    for name in ("scan_9.pcd", "scan_10.pcd"):  # numbers compare as numbers; no stamps in the names
        write_pcd(tmp_path / "pcd" / name, _records(rng), "ascii")
    for name in names:
        (tmp_path / "pcd" / f"{name}.pcd").unlink()
    (tmp_path / "poses.txt").unlink()
    seq = KittiSequence(tmp_path)
    assert [f.name for f in seq.scan_files] == ["scan_9.pcd", "scan_10.pcd"]
    np.testing.assert_allclose(seq.stamps, [0.0, 0.1])


def test_scan_folders_of_mixed_or_bad_files_are_refused_with_their_names(tmp_path):
    rng = np.random.default_rng(7)
    (tmp_path / "pcd").mkdir()
    write_pcd(tmp_path / "pcd" / "000000.pcd", _records(rng), "binary")
    (tmp_path / "pcd" / "000001.ply").write_bytes(b"not a ply")
    with pytest.raises(KittiFormatError, match=r"pcd: scans of several kinds \(\.pcd, \.ply\)"):
        KittiSequence(tmp_path)
    (tmp_path / "pcd" / "000001.ply").rename(tmp_path / "pcd" / "000001.pcd")
    seq = KittiSequence(tmp_path)
    assert len(seq[0].points) == 38
    with pytest.raises(KittiFormatError, match=r"000001\.pcd: PCD header ends"):
        seq[1]
    with pytest.raises(KittiFormatError, match="velodyne/, ply/, pcd/"):
        KittiSequence(tmp_path / "elsewhere")


def test_a_pcd_header_may_separate_its_words_with_tabs(tmp_path):
    records = _records(np.random.default_rng(9))
    header = _pcd_header(records, "binary").replace(b" ", b"\t")
    (tmp_path / "tabs.pcd").write_bytes(header + records.tobytes())
    _check(read_point_file(tmp_path / "tabs.pcd"), _expected(records))


def test_a_ground_truth_cloud_keeps_every_point_and_ignores_fields_scans_would_read(tmp_path):
    """points_only: a uint64 time (which PointCloud2 cannot carry) is no obstacle, and a true
    point at the origin stays."""
    table = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("timestamp", "<u8")])
    table["x"] = [0.0, 1.0, 2.0]
    table["timestamp"] = 1_583_836_591_000_000_000
    header = (b"VERSION 0.7\nFIELDS x y z timestamp\nSIZE 4 4 4 8\nTYPE F F F U\nWIDTH 3\nHEIGHT 1\n"
              b"POINTS 3\nDATA binary\n")
    (tmp_path / "gt.pcd").write_bytes(header + table.tobytes())
    cloud = read_point_file(tmp_path / "gt.pcd", points_only=True)
    assert len(cloud.xyz) == 3 and cloud.times is None and cloud.dropped == 0
    with pytest.raises(PointFileError, match="gt.pcd: .*datatype"):
        read_point_file(tmp_path / "gt.pcd")  # as a scan, the time field's type is refused


def test_absolute_point_times_need_scan_stamps(tmp_path):
    """Without times.txt or stamps in the names, absolute per-point times cannot be made relative:
    the reader says so instead of handing on times of 1.6e9 s."""
    (tmp_path / "pcd").mkdir()
    rng = np.random.default_rng(10)
    for k in range(2):
        points = np.zeros(20, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<f8")])
        points["x"], points["y"], points["z"] = rng.normal(0, 5, (3, 20))
        points["t"] = 1_583_836_591.0 + 0.1 * k + np.linspace(0, 0.09, 20)
        header = (b"FIELDS x y z t\nSIZE 4 4 4 8\nTYPE F F F F\nPOINTS 20\nDATA binary\n")
        (tmp_path / "pcd" / f"{k:06d}.pcd").write_bytes(header + points.tobytes())
    with pytest.raises(KittiFormatError, match=r"000000\.pcd: its per-point times are absolute.*times\.txt"):
        KittiSequence(tmp_path)[0]
    (tmp_path / "times.txt").write_text("1583836591.0\n1583836591.1\n")
    np.testing.assert_allclose(KittiSequence(tmp_path)[1].times, np.linspace(0, 0.09, 20), atol=1e-6)


def test_names_give_stamps_only_when_they_are_unix_times_that_increase(tmp_path):
    (tmp_path / "pcd").mkdir()
    rng = np.random.default_rng(11)
    for name in ("seq01_000000123", "seq01_000000124", "._seq01_000000125"):  # the last: macOS litter
        write_pcd(tmp_path / "pcd" / f"{name}.pcd", _records(rng), "binary")
    seq = KittiSequence(tmp_path)
    assert len(seq) == 2 and not seq.stamps_given
    np.testing.assert_allclose(seq.stamps, [0.0, 0.1])
    for name in ("a1", "a01"):  # equal as numbers: ordered by name, whatever the listing
        write_pcd(tmp_path / "pcd" / f"{name}.pcd", _records(rng), "binary")
    assert [f.stem for f in KittiSequence(tmp_path).scan_files][:2] == ["a01", "a1"]

"""Property-based fuzzing of everything that reads outside input: PointCloud2 decoding, params
files, rosbag2 files. Each case must end in a result or the module's own error naming the
problem: no other exception, no hang."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings, strategies as st

from fuzzing import fuzzed_clouds
from hessianforge_ros.config import ConfigError, MapperConfig, to_flat
from hessianforge_ros.params_file import load_config
from hessianforge_ros.datasets.rosbag import BagError, read_bag, read_clouds, read_odometry
from msg_adapters.point_cloud2 import CloudError, read_cloud

FUZZ = settings(max_examples=300, deadline=2000, suppress_health_check=[HealthCheck.too_slow])


# ------------------------------------------------------------------------------- PointCloud2


@FUZZ
@given(fuzzed_clouds())
def test_a_fuzzed_point_cloud2_decodes_to_valid_points_or_names_its_problem(msg):
    try:
        cloud = read_cloud(msg)
    except CloudError as error:
        assert str(error)
        return
    n = len(cloud.xyz)
    assert n >= 1 and cloud.xyz.shape == (n, 3) and cloud.xyz.dtype == np.float32
    assert np.isfinite(cloud.xyz).all() and cloud.xyz.any(axis=1).all()
    for column in (cloud.intensity, cloud.times, cloud.ring):
        assert column is None or column.shape == (n,)
    assert cloud.times is None or np.isfinite(cloud.times).all()
    assert cloud.dropped == msg.height * msg.width - n
    assert np.isfinite(cloud.stamp)


# ------------------------------------------------------------------------------- params files

_KEYS = sorted(to_flat(MapperConfig()))
_VALUES = st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12), st.floats(allow_nan=True),
                    st.text(max_size=8), st.sampled_from(["off", "cpu", "smoothstep", "1e-5", "[1, 2]"]),
                    st.lists(st.floats(-10, 10), max_size=7))


def _tree():
    """A params document: known and unknown keys, nested or dotted, of any value."""
    key = st.one_of(st.sampled_from(_KEYS), st.text(max_size=12), st.sampled_from(["octree", "node", "/**"]))
    body = st.recursive(_VALUES, lambda inner: st.dictionaries(key, inner, max_size=4), max_leaves=12)
    entry = st.sampled_from(["/**", "mapper", "/mapper", "other"])
    params = st.one_of(st.dictionaries(key, body, max_size=6), body)
    return st.dictionaries(entry, st.one_of(st.fixed_dictionaries({"ros__parameters": params}), body),
                           max_size=3)


def _load(tmp_path: Path, content: bytes):
    path = tmp_path / "params.yaml"
    path.write_bytes(content)
    try:
        assert isinstance(load_config(path), MapperConfig)
    except ConfigError as error:
        assert str(path) in str(error)


@FUZZ
@given(st.one_of(st.text(max_size=300).map(str.encode), st.binary(max_size=300)))
def test_any_params_text_loads_or_names_the_file(tmp_path_factory, content):
    _load(tmp_path_factory.mktemp("params"), content)


@FUZZ
@given(_tree())
def test_any_params_document_loads_or_names_the_key(tmp_path_factory, tree):
    _load(tmp_path_factory.mktemp("params"), yaml.safe_dump(tree).encode())


@pytest.mark.parametrize("text", [
    "/**: &a\n  ros__parameters: {node: *a}\n",  # a document that contains itself
    "/**:\n  ros__parameters: &p {octree: *p}\n",
    "\xff\xfe/**: {}".encode("latin-1").decode("latin-1"),
])
def test_self_referencing_or_undecodable_params_are_refused(tmp_path, text):
    path = tmp_path / "params.yaml"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(ConfigError, match=str(path)):
        load_config(path)


# ------------------------------------------------------------------------------- rosbag2


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    """A 6-scan bag of a simulated street in both storages: {storage: (bag, storage file)}."""
    out = {}
    for storage, suffix in (("mcap", ".mcap"), ("sqlite3", ".db3")):
        bag = tmp_path_factory.mktemp(storage) / "bag"
        _small_bag(bag, storage)
        out[storage] = (bag, bag / f"bag{suffix}")
    return out


def _small_bag(bag: Path, storage: str) -> None:
    from hessianforge_ros.datasets.kitti import Frame, write_kitti_sequence
    from hessianforge_ros.datasets.rosbag import write_kitti_bag

    rng = np.random.default_rng(3)
    frames = [Frame(points=rng.uniform(-20, 20, (150, 3)).astype(np.float32),
                    intensity=rng.uniform(0, 1, 150).astype(np.float32), times=None,
                    stamp=0.1 * k, pose=np.eye(4), index=k) for k in range(6)]
    seq = bag.parent / "seq"
    write_kitti_sequence(seq, frames)
    write_kitti_bag(seq, bag, storage=storage)


def _read_everything(bag: Path):
    """Every reader on the bag: results, or BagError naming it."""
    for read in (lambda: list(read_clouds(bag, "/points")), lambda: list(read_bag(bag)),
                 lambda: read_odometry(bag), lambda: list(read_clouds(bag))):
        try:
            read()
        except BagError as error:
            assert str(bag) in str(error)


@settings(max_examples=120, deadline=5000, suppress_health_check=list(HealthCheck))
@given(storage=st.sampled_from(["mcap", "sqlite3"]), data=st.data())
def test_a_damaged_bag_reads_or_names_its_file(bags, tmp_path_factory, storage, data):
    source, storage_file = bags[storage]
    bag = tmp_path_factory.mktemp("damaged") / "bag"
    shutil.copytree(source, bag)
    target = bag / (storage_file.name if data.draw(st.integers(0, 9)) else "metadata.yaml")
    content = bytearray(target.read_bytes())
    how = data.draw(st.sampled_from(["truncate", "overwrite", "flip"]))
    if how == "truncate":
        del content[data.draw(st.integers(0, len(content) - 1)):]
    else:
        for _ in range(data.draw(st.integers(1, 8))):
            start = data.draw(st.integers(0, len(content) - 1))
            span = data.draw(st.binary(min_size=1, max_size=64)) if how == "overwrite" else \
                bytes(b ^ 0xFF for b in content[start:start + data.draw(st.integers(1, 16))])
            content[start:start + len(span)] = span
    target.write_bytes(bytes(content))
    _read_everything(bag)


def test_wrong_types_and_empty_topics_are_named(bags, tmp_path):
    bag, _ = bags["mcap"]
    with pytest.raises(BagError, match="holds nav_msgs/msg/Odometry"):
        list(read_clouds(bag, "/ground_truth"))
    with pytest.raises(BagError, match="no topic /nothing"):
        list(read_clouds(bag, "/nothing"))
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    empty = tmp_path / "empty"
    with Writer(empty, version=8) as writer:  # a cloud topic without a message
        writer.add_connection("/points", "sensor_msgs/msg/PointCloud2",
                              typestore=get_typestore(Stores.ROS2_JAZZY))
    assert list(read_clouds(empty, "/points")) == []

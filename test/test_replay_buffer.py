"""The replay buffer: its caps (per cell, memory), which samples it keeps, its state, and that a
full buffer is not compacted at every scan."""
import numpy as np
import torch

from hessianforge_ros.config import ReplayConfig
from hessianforge_ros.replay_buffer import BYTES_PER_SAMPLE, KEPT_WHEN_FULL, ReplayBuffer
from hessianforge_ros.sampling import Samples


def scan_samples(rng, n, centre, spread=3.0, tag=0.0):
    """``n`` samples around ``centre`` (m); labels carry ``tag`` so that tests can tell scans apart."""
    points = torch.from_numpy(rng.normal(centre, spread, (n, 3)).astype(np.float32))
    return Samples(points, torch.full((n,), float(tag)), torch.zeros(n, dtype=torch.uint8))


def test_each_cell_keeps_its_newest_samples_and_draws_see_only_those():
    buffer = ReplayBuffer(ReplayConfig(memory_mb=64.0, cell_size=100.0, max_per_cell=50))
    rng = np.random.default_rng(0)
    for k in range(10):  # one cell (100 m), 20 samples a scan
        buffer.add(scan_samples(rng, 20, [10.0, 10.0, 10.0], spread=1.0, tag=k))
    assert len(buffer) == 50
    drawn = buffer.draw(500, torch.Generator().manual_seed(1))
    assert set(drawn.labels.tolist()) <= {7.0, 8.0, 9.0}  # the newest 50: scans 7.5 .. 9
    assert 9.0 in drawn.labels.tolist()
    recent = buffer.draw(100, torch.Generator().manual_seed(2), recent=20)
    assert set(recent.labels.tolist()) == {9.0}


def test_the_memory_cap_evicts_the_oldest_and_a_full_buffer_compacts_rarely():
    cap_mb = 1.0
    buffer = ReplayBuffer(ReplayConfig(memory_mb=cap_mb, cell_size=1.0, max_per_cell=10**6))
    capacity = int(cap_mb * 2**20 // BYTES_PER_SAMPLE)
    rng = np.random.default_rng(3)
    per_scan = 2000
    scans = 6 * capacity // per_scan  # six times what fits
    compactions_when_full = None
    for k in range(scans):
        buffer.add(scan_samples(rng, per_scan, [0.3 * k, 0.0, 0.0], tag=k))
        assert len(buffer) <= capacity
        if compactions_when_full is None and buffer.compactions:
            compactions_when_full = (k, buffer.compactions)
    first_full, _ = compactions_when_full
    # once full, a compaction frees a tenth of the cap: one every capacity / 10 samples, not every scan
    later = buffer.compactions - 1
    assert later <= (scans - first_full) * per_scan / ((1 - KEPT_WHEN_FULL) * capacity) + 1
    assert later < (scans - first_full) / 2
    kept = buffer.draw(20_000, torch.Generator().manual_seed(4)).labels
    oldest_kept = scans - capacity // per_scan - 1
    assert kept.min().item() >= oldest_kept - 1 and kept.max().item() == scans - 1


def test_state_round_trip_keeps_samples_ranks_and_caps():
    cfg = ReplayConfig(memory_mb=64.0, cell_size=2.0, max_per_cell=30)
    buffer = ReplayBuffer(cfg)
    rng = np.random.default_rng(5)
    for k in range(12):
        buffer.add(scan_samples(rng, 200, [k * 1.0, 0.0, 0.0], tag=k))
    restored = ReplayBuffer(cfg)
    restored.load_state(buffer.state())
    assert len(restored) == len(buffer) and restored.inserted == buffer.inserted
    a, b = buffer.state(), restored.state()
    for key in ("points", "labels", "cells", "age"):
        torch.testing.assert_close(a[key], b[key])
    # both evict alike from here on
    more = scan_samples(rng, 500, [3.0, 0.0, 0.0], tag=99)
    buffer.add(more)
    restored.add(more)
    assert len(buffer) == len(restored)
    torch.testing.assert_close(buffer.state()["labels"], restored.state()["labels"])

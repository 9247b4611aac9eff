"""Process and thread settings: denormal flushing stays inside the field's own work."""
import numpy as np
import pytest
import torch

from hessianforge_ros.config import MapperConfig
from hessianforge_ros.field import NeuralSDF
from hessianforge_ros.runtime import denormals_flushed

TINY = 1e-40  # a subnormal float32


def flushed() -> bool:
    return float(torch.tensor([TINY], dtype=torch.float32) * 1.0) == 0.0


@pytest.fixture(autouse=True)
def needs_flushing():
    if not torch.set_flush_denormal(False):
        pytest.skip("this CPU cannot flush denormals")


def test_denormals_are_flushed_inside_the_context_only_and_nesting_keeps_it():
    assert not flushed()
    with denormals_flushed():
        assert flushed()
        with denormals_flushed():
            assert flushed()
        assert flushed()  # the inner exit leaves the outer context's setting
    assert not flushed()


def test_a_field_query_leaves_the_thread_as_it_found_it():
    # left flushed, the thread's later numerics broke: scipy's KD-tree ran out of stack
    cfg = MapperConfig()
    field = NeuralSDF(cfg.octree, cfg.decoder)
    points = torch.rand(100, 3) * 2.0
    field.octree.allocate(points)
    field.query(points)
    assert not flushed()
    assert np.float32(TINY) * np.float32(1.0) != 0.0

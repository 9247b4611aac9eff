import pytest
import torch

from hessianforge_ros.device import describe_device, pick_device


def test_auto_picks_cuda_only_when_torch_sees_it():
    assert pick_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="the error is for machines without CUDA")
def test_asking_for_cuda_without_it_names_the_problem():
    with pytest.raises(RuntimeError, match="no CUDA device"):
        pick_device("cuda")


def test_the_device_line_names_device_torch_and_threads():
    line = describe_device(torch.device("cpu"))
    assert line.startswith("device: cpu (cpu)")
    assert torch.__version__ in line
    assert f"{torch.get_num_threads()} CPU thread(s)" in line

"""Choosing the torch device: CUDA when present, the CPU otherwise."""
from __future__ import annotations

import torch


def pick_device(name: str = "auto") -> torch.device:
    """``auto`` -> ``cuda`` when a GPU is visible, else ``cpu``; ``cuda`` without a GPU is an error."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device 'cuda' was asked for but torch sees no CUDA device")
    return torch.device(name)


def describe_device(device: torch.device) -> str:
    """One line naming the device, the torch version and the CPU threads, for benchmark logs."""
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    return f"device: {device} ({name}), torch {torch.__version__}, {torch.get_num_threads()} CPU thread(s)"

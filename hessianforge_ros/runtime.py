"""Process and thread settings that the engine's speed depends on (CPU): memory reuse, denormals.

* ``keep_freed_memory``: glibc hands large blocks (over 128 kB) back to the kernel when they are
  freed, so every large temporary array of the next scan or step is fresh memory, faulted in page
  by page (about 4 us a page here: 1 ns a byte). Raising the thresholds keeps freed blocks for
  reuse: a scan's ray walk took 25 instead of 36 ms. The process then stays at its peak footprint
  (which is what a robot must budget for anyway).
* ``available_cores``: the cores this process may run on (its CPU affinity, not the machine's).
* ``denormals_flushed``: the decoder's softplus and its derivatives underflow to subnormal floats
  far from the surface, and the CPU computes those up to 10x slower (softplus of one 2048 x 64
  batch: 2.3 ms instead of 0.3 ms). Inside this context they are flushed to zero (values below
  1e-38 change). The setting is per thread and is undone on leaving: left on, it broke numerical
  code that later ran in the same thread (scipy's KD-tree crashed the process, out of stack).
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import threading

import torch

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_local = threading.local()


def keep_freed_memory() -> bool:
    """Keep freed memory in the process for reuse (glibc ``mallopt``); False where not glibc."""
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    # 32 MiB is glibc's largest mmap threshold; blocks above it still come from the kernel
    return bool(mallopt(_M_MMAP_THRESHOLD, 32 << 20) and mallopt(_M_TRIM_THRESHOLD, 1 << 30)
                and mallopt(_M_TOP_PAD, 64 << 20))


def release_freed_memory() -> bool:
    """Hand the freed memory of every malloc arena back to the kernel (glibc ``malloc_trim``);
    False where not glibc. For after a burst of allocations that will not come again soon."""
    try:
        return bool(ctypes.CDLL(None).malloc_trim(0))
    except (OSError, AttributeError):
        return False


def available_cores() -> int:
    """Cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@contextlib.contextmanager
def denormals_flushed():
    """Subnormal floats flushed to zero in the calling thread while inside (nests)."""
    depth = getattr(_local, "depth", 0)
    if depth == 0:
        torch.set_flush_denormal(True)
    _local.depth = depth + 1
    try:
        yield
    finally:
        _local.depth = depth
        if depth == 0:
            torch.set_flush_denormal(False)

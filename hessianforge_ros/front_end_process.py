"""The front end in a process of its own: scans in through shared memory, poses and map updates
out, in scan order.

On two cores the scan side and training each need one: the front end (KISS-ICP and preparing a
scan's update, about 60-90 ms a 124k-point scan) and training (a step every 70-80 ms). As threads
of one process they stole each other's interpreter lock: measured at 10 Hz, the front end's time
per scan doubled and training fell from 13 to 7 steps/s. So the front end runs in a process of its
own (``FrontEndProcess``); the node's process keeps the field, trains, meshes and answers services.
"""
from __future__ import annotations

import multiprocessing
import os
import queue
import threading
import time
from dataclasses import dataclass

from .config import MapperConfig, config_from_flat, to_flat


class ScanSlots:
    """A ring of shared-memory blocks that carry scans to the front-end process.

    Pickled through the pipe, a 2.5 MB scan went out in 64 kB writes, and between two of them the
    sending thread waited for the interpreter lock that training holds (up to the 5 ms switch
    interval each): 100-200 ms a scan, a backlog at 10 Hz. A block is written with one copy and
    only its name travels. Slot ``scan_id % count`` is written again only once ``count`` newer
    scans were submitted, by when that scan is long read (the node holds fewer in flight).
    """

    def __init__(self, count: int):
        self.count = count
        self._blocks: list = [None] * count

    def write(self, scan_id: int, points, times) -> tuple[str, int, bool]:
        """Copy points (N,3) and times (N,) or None into a slot: (block name, N, has times)."""
        from multiprocessing import shared_memory

        import numpy as np
        points = np.ascontiguousarray(points, dtype=np.float32)
        n = points.shape[0]
        need = max(1, n * 16)  # x y z and a time, float32
        k = scan_id % self.count
        block = self._blocks[k]
        if block is None or block.size < need:
            if block is not None:
                block.close()
                block.unlink()
            block = self._blocks[k] = shared_memory.SharedMemory(create=True, size=int(need * 1.5))
        view = np.ndarray((n, 4), dtype=np.float32, buffer=block.buf)
        view[:, :3] = points
        if times is not None:
            view[:, 3] = times
        return block.name, n, times is not None

    @staticmethod
    def read(name: str, n: int, has_times: bool, cache: dict):
        """(points (N,3), times (N,) or None), copied out of the block ``name`` (attachments are
        kept in ``cache``)."""
        from multiprocessing import shared_memory

        import numpy as np
        block = cache.get(name)
        if block is None:
            block = cache[name] = shared_memory.SharedMemory(name=name)
        data = np.ndarray((n, 4), dtype=np.float32, buffer=block.buf).copy()
        return data[:, :3], (data[:, 3].astype(np.float64) if has_times else None)

    def close(self) -> None:
        for block in self._blocks:
            if block is not None:
                block.close()
                block.unlink()
        self._blocks = [None] * self.count


# Thread pools of the numerical libraries, one thread each in the front end: it has one core, and a
# pool of two waited on its straggler while training held the other core (numpy's OpenBLAS in the
# 3x3 transform of every scan). Set in the environment the process starts with, as the pools read
# it when the libraries load.
SINGLE_THREADED = {name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                                          "NUMBA_NUM_THREADS")}


def _serve(conn, settings: dict, use_odometry: bool) -> None:  # pragma: no cover (child process)
    """The front-end process: scans in, poses and updates out, in order; also state requests."""
    import numpy as np
    import torch

    from .front_end import FrontEnd
    from .raycast import warm_up
    from .runtime import keep_freed_memory

    torch.set_num_threads(1)
    keep_freed_memory()
    front = FrontEnd(config_from_flat(settings), use_odometry)
    warm_up()
    conn.send(("ready",))
    attached: dict = {}
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        kind = message[0]
        try:
            if kind == "scan":
                _, scan_id, block, n, has_times, stamp, share, given = message
                points, times = ScanSlots.read(block, n, has_times, attached)
                started = time.perf_counter()
                pose_time, pose, world = front.register(points, times, stamp, given)
                odometry_s = time.perf_counter() - started
                if not np.isfinite(pose).all():
                    raise ValueError("the estimated pose is not finite")
                if len(world) == 0:
                    raise ValueError("no point within the odometry range")
                conn.send(("pose", scan_id, pose_time, pose, odometry_s))
                update = front.prepare(world, pose[:3, 3], share)
                update.seconds["odometry"] = odometry_s
                conn.send(("update", scan_id, update, front.memory_bytes()))
            elif kind == "state":
                conn.send(("reply", front.state()))
            elif kind == "load":
                front.load_state(message[1])
                if message[2] is not None:
                    front.resume_at(message[2])
                conn.send(("reply", None))
        except Exception as exc:  # a bad scan must not end the front end
            text = f"{type(exc).__name__}: {exc}"
            conn.send(("failed", message[1], text) if kind == "scan" else ("reply", RuntimeError(text)))


@dataclass
class PoseResult:
    scan_id: int
    pose_time: float  # s
    pose: object  # (4,4) T_world_lidar
    seconds: float  # odometry time


@dataclass
class UpdateResult:
    scan_id: int
    update: object  # ingest.ScanUpdate


@dataclass
class Failure:
    scan_id: int
    reason: str


class FrontEndProcess:
    """A ``front_end.FrontEnd`` in a child process (spawned: no state of this one is inherited).

    ``submit`` never blocks: a sender thread writes the scan to the pipe (a write blocks while
    the process is busy with the scan before: in the scan callback that held up the executor, and
    the DDS reader's queue overflowed, 14 of 100 clouds lost at 10 Hz). A reader thread turns
    what comes back into ``PoseResult``, ``UpdateResult`` and ``Failure`` items on ``results``, in
    scan order. ``state``, ``load_state`` and ``resume_at`` are answered after the scans submitted
    before them. ``in_flight`` counts the scans submitted and not yet done (updated or failed).
    """

    def __init__(self, cfg: MapperConfig, use_odometry: bool = True):
        self._slots = ScanSlots(cfg.node.max_in_flight + 2)
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._process = ctx.Process(target=_serve, args=(child, to_flat(cfg), use_odometry),
                                    name="front end", daemon=True)
        saved = {name: os.environ.get(name) for name in SINGLE_THREADED}
        os.environ.update(SINGLE_THREADED)
        try:
            self._process.start()  # the child inherits this environment
        finally:
            for name, value in saved.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value
        child.close()
        self.results: queue.Queue = queue.Queue()
        self._replies: queue.Queue = queue.Queue()
        self._outbox: queue.Queue = queue.Queue()
        self._count_lock = threading.Lock()
        self.in_flight = 0
        self._memory = 0
        self._final_state: dict | None = None
        self.alive = True
        self.ready = threading.Event()  # set once the process has started and compiled its kernels
        self._reader = threading.Thread(target=self._read, name="front end reader", daemon=True)
        self._reader.start()
        self._sender = threading.Thread(target=self._write, name="front end sender", daemon=True)
        self._sender.start()

    def _write(self) -> None:
        while True:
            message = self._outbox.get()
            try:
                self._conn.send(message)
            except (OSError, ValueError):  # the process is gone: the reader reports it
                return
            if message is None:
                return

    def _read(self) -> None:
        while True:
            try:
                message = self._conn.recv()
            except (EOFError, OSError):
                self.alive = False
                self.ready.set()  # nobody waits for a process that is gone
                self._replies.put(RuntimeError("the front-end process ended"))
                self.results.put(None)
                return
            kind = message[0]
            if kind == "pose":
                self.results.put(PoseResult(*message[1:]))
            elif kind == "update":
                self._memory = message[3]
                self._done()
                self.results.put(UpdateResult(message[1], message[2]))
            elif kind == "failed":
                self._done()
                self.results.put(Failure(message[1], message[2]))
            elif kind == "reply":
                self._replies.put(message[1])
            elif kind == "ready":
                self.ready.set()

    def _done(self) -> None:
        with self._count_lock:
            self.in_flight -= 1

    def _send(self, message) -> None:
        if not self.alive:
            raise RuntimeError("the front-end process is not running")
        self._outbox.put(message)

    def submit(self, scan_id: int, points, times, stamp: float, share: float = 1.0, pose=None) -> None:
        """Queue a scan (points (N,3) sensor frame, per-point times (N,) or None, stamp s; a known
        pose (4,4) instead of odometry)."""
        with self._count_lock:
            self.in_flight += 1
        try:
            self._send(("scan", scan_id, *self._slots.write(scan_id, points, times), stamp, share, pose))
        except Exception:
            self._done()
            raise

    def _call(self, message, timeout: float):
        self._send(message)
        try:
            reply = self._replies.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutError(f"the front end did not answer within {timeout:.0f} s") from None
        if isinstance(reply, Exception):
            raise reply
        return reply

    def state(self, timeout: float = 60.0) -> dict:
        """The front end's state for a checkpoint (after the scans submitted so far; once closed,
        the state it had then, when ``close`` kept it)."""
        if not self.alive and self._final_state is not None:
            return self._final_state
        return self._call(("state",), timeout)

    def load_state(self, state: dict, timeout: float = 60.0) -> None:
        self._call(("load", state, None), timeout)

    def resume_at(self, pose, timeout: float = 60.0) -> None:
        self._call(("load", {}, pose), timeout)

    def memory_bytes(self) -> int:
        """The front end's memory as of its last update (its hit map)."""
        return self._memory

    def close(self, timeout: float = 5.0, keep_state: bool = False) -> None:
        """Stop the process (it finishes the scan at hand); killed after ``timeout`` s.
        ``keep_state``: ask for its state first (within ``timeout``), for a checkpoint after."""
        if self.alive and keep_state:
            try:
                self._final_state = self.state(timeout)
            except (RuntimeError, TimeoutError, OSError):
                pass  # a checkpoint then fails, naming the front end
        if self.alive:
            self._outbox.put(None)
        self._process.join(timeout)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(1.0)
        self.alive = False
        self._slots.close()

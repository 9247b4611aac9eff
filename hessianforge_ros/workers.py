"""The node's plumbing in its own process, free of ROS: the pacing of thinning, the training and
meshing threads, and throttled warnings (the front end's process: ``front_end_process``)."""
from __future__ import annotations

import collections
import os
import threading
import time

WARN_PERIOD_S = 5.0  # one warning per kind of problem per this many seconds


class Throttle:
    """Lets one message of each kind through per ``period`` seconds and counts the rest."""

    def __init__(self, period: float = WARN_PERIOD_S, clock=time.monotonic):
        self.period = period
        self._clock = clock
        self._last: dict[str, float] = {}
        self._held: collections.Counter = collections.Counter()
        self._lock = threading.Lock()

    def admit(self, kind: str) -> tuple[bool, int]:
        """(emit now?, messages of this kind held back since the last one emitted)."""
        now = self._clock()
        with self._lock:
            last = self._last.get(kind)
            if last is not None and now - last < self.period:
                self._held[kind] += 1
                return False, 0
            self._last[kind] = now
            return True, self._held.pop(kind, 0)


class Pacer:
    """The share of a scan's hits to walk (``Ingestor.prepare``), so that the front end keeps up with the sensor.

    After each scan the front end's busy time is compared with the time between scans: above
    ``target`` of it the share shrinks, below it grows back, halfway to the share that would meet
    the target each scan (never above 1 or below ``min_share``); a scan that arrives while
    ``BACKLOG`` are still in flight cuts it by 30 % at once.
    """

    BACKLOG = 3

    def __init__(self, target: float = 0.85, min_share: float = 0.1):
        self.target, self.min_share = target, min_share
        self.share = 1.0
        self._period: float | None = None
        self._last_arrival: float | None = None
        self._lock = threading.Lock()

    def arrived(self, in_flight: int, now: float | None = None) -> float:
        """A scan arrived (``in_flight`` scans still with the front end): the share to ingest it at."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if self._last_arrival is not None:
                gap = now - self._last_arrival
                self._period = gap if self._period is None else 0.8 * self._period + 0.2 * gap
            self._last_arrival = now
            if in_flight >= self.BACKLOG:
                self.share = max(self.min_share, 0.7 * self.share)
            return self.share

    def finished(self, seconds: float) -> None:
        """The front end spent ``seconds`` on a scan at the current share."""
        with self._lock:
            if self._period is None or self._period <= 0:
                return
            load = seconds / self._period
            factor = (self.target / max(load, 1e-6)) ** 0.5  # halfway there each scan
            self.share = min(1.0, max(self.min_share, self.share * min(factor, 1.25)))


# ---------------------------------------------------------------------------------- training


BACKGROUND_NICENESS = 10  # training and meshing yield the CPU to the front end, DDS and services
# seconds the training thread sleeps after each step, so that a thread waiting for the map's lock
# (the status line, the live mesh, the save service) gets it: a Python lock is not handed over in
# turn, and the thread that released it took it back first, step after step, for seconds
# (test_the_map_stays_reachable_while_the_worker_trains); about 1 % of a step
HANDOFF_S = 0.001


def _yield_to_others() -> None:
    """Lower the calling thread's scheduling priority (Linux: per thread), so that training and
    meshing take the CPU that the front end, DDS and the node's callbacks leave: measured with a
    replayed bag at 10 Hz on 2 cores, the front end otherwise lost half its core and a backlog of
    scans grew."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), BACKGROUND_NICENESS)
    except (AttributeError, OSError):  # not Linux, or not permitted: train at the same priority
        pass


class TrainingWorker(threading.Thread):
    """The one thread that changes the map: it writes each scan's update into it (``add``), and
    runs optimiser steps on the replay buffer, continuously while scans come in and after they
    stop until it has run ``steps_per_scan`` steps for every scan ingested (the offline schedule's
    total). Then, while no scan comes, it settles the map with ``final_steps`` final steps (the
    replay buffer alone, learning rate decayed: ``Mapper.final_step``), which ``map`` runs after
    the last scan; a scan that arrives ends them, and the next pause starts them over. Then it
    rests until the next scan. ``final_done``: those run since the last scan.

    Updates are applied between two steps, so they never wait for the training lock: written by
    another thread, they waited for it behind step after step (the lock is not fair), and at
    10 Hz two thirds of a drive's scans were still unapplied when it ended.
    """

    def __init__(self, mapper, steps_per_scan: int, on_error, on_applied=None, max_pending: int = 32,
                 final_steps: int = 0):
        super().__init__(name="training", daemon=True)
        self.mapper = mapper
        self.steps_per_scan = steps_per_scan
        self.final_steps = final_steps
        self.final_done = 0  # final steps taken since the last scan joined the map
        self.on_error = on_error  # called with the exception of a failed step or update
        self.on_applied = on_applied  # called with each update once it is in the map
        self.steps = 0
        self.failed = 0
        self.max_pending = max_pending  # updates queued at most: beyond, the oldest is discarded
        self.discarded = 0
        self._budget = 0
        self._updates: collections.deque = collections.deque()
        self._wake = threading.Event()
        self._halt = threading.Event()

    def add(self, update) -> bool:
        """Queue a scan's update (``ingest.ScanUpdate``) for the map. Returns False when the
        queue was full and its oldest update was discarded to make room (memory stays bounded
        when applying falls behind)."""
        kept = True
        if len(self._updates) >= self.max_pending:
            self._updates.popleft()
            self.discarded += 1
            kept = False
        self._updates.append(update)
        self._wake.set()
        return kept

    def scans_added(self, count: int = 1) -> None:
        """``count`` scans joined the map: that many more scans' worth of steps."""
        self._budget += count * self.steps_per_scan
        self.final_done = 0
        self._wake.set()

    @property
    def pending(self) -> int:
        """Updates waiting to be applied."""
        return len(self._updates)

    def _apply_pending(self) -> None:
        while self._updates:
            update = self._updates.popleft()
            try:
                self.mapper.apply(update)
            except Exception as exc:  # a bad update must not end training
                self.on_error(exc)
                continue
            self.scans_added()
            if self.on_applied is not None:
                self.on_applied(update)

    def run(self) -> None:
        _yield_to_others()
        while not self._halt.is_set():
            self._apply_pending()
            if self._budget > 0:
                self._train()
            elif self.final_done < self.final_steps and self.steps > 0:
                self._settle()
            else:
                self._wake.wait(0.5)
                self._wake.clear()
                continue
            time.sleep(HANDOFF_S)  # the map's lock to whoever waits for it
        self._apply_pending()  # what came before the stop still joins the map

    def _train(self) -> None:
        """One step of the scans' budget."""
        try:
            if not self.mapper.step():
                self._budget = 0  # nothing to train on yet
                return
            self.steps += 1
            self._budget -= 1
        except Exception as exc:  # a failed step must not end training
            self.failed += 1
            self.on_error(exc)
            self._budget = max(0, self._budget - 1)

    def _settle(self) -> None:
        """One final step while no scan comes (counted in ``steps`` too)."""
        i = self.final_done
        self.final_done += 1  # a failing step is not retried either
        try:
            if self.mapper.final_step(i, self.final_steps):
                self.steps += 1
        except Exception as exc:
            self.failed += 1
            self.on_error(exc)

    def stop(self, timeout: float | None = None) -> bool:
        """Stop after the step at hand (updates queued before are applied). True when stopped."""
        self._halt.set()
        self._wake.set()
        self.join(timeout)
        return not self.is_alive()


# ---------------------------------------------------------------------------------- meshing


class MeshWorker(threading.Thread):
    """Runs ``work()`` (re-mesh and publish) every ``period`` seconds, at the priority training
    has, and never for more than ``duty`` of the time: after a meshing of ``s`` seconds the next
    starts ``max(period, s / duty)`` after the last began.

    On a ROS timer (an executor thread at normal priority), meshing beside the niced training
    thread took its core: at 10 Hz on 2 cores, training ran 17 steps in 6 s while a local mesh
    ran. At one priority the two share the core; the duty bound keeps a slow mesh (a large box,
    a fine grid on a CPU) from taking more than its share of training's time.
    """

    def __init__(self, work, period: float, on_error, duty: float = 0.25, clock=time.monotonic):
        super().__init__(name="meshing", daemon=True)
        if period <= 0 or not 0 < duty <= 1:
            raise ValueError(f"MeshWorker needs period > 0 and duty in (0, 1], got {period}, {duty}")
        self.work, self.period, self.duty = work, period, duty
        self.on_error = on_error  # called with the exception of a failed meshing
        self.clock = clock
        self.last_seconds = 0.0  # how long the latest meshing took
        self._halt = threading.Event()
        self._busy = threading.Lock()

    def next_wait(self) -> float:
        """Seconds from the start of the latest meshing to the start of the next."""
        return max(self.period, self.last_seconds / self.duty)

    def run(self) -> None:
        _yield_to_others()
        while not self._halt.wait(max(0.0, self.next_wait() - self.last_seconds)):
            started = self.clock()
            with self._busy:
                if self._halt.is_set():
                    break
                try:
                    self.work()
                except Exception as exc:  # a failed meshing must not end meshing
                    self.on_error(exc)
            self.last_seconds = self.clock() - started

    def stop(self, timeout: float | None = None) -> bool:
        """No meshing after this; waits (up to ``timeout``) for one in progress. True when idle."""
        self._halt.set()
        if not self._busy.acquire(timeout=-1 if timeout is None else timeout):
            return False
        self._busy.release()
        return True

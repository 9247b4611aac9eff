"""The node's plumbing without ROS: throttled warnings, thinning, the training and meshing
threads, the front-end process."""
import os
import threading
import time

import numpy as np
import pytest

from hessianforge_ros.simulation import analytic as scenes
from hessianforge_ros.config import config_from_flat
from hessianforge_ros.front_end_process import Failure, FrontEndProcess, UpdateResult
from hessianforge_ros.workers import BACKGROUND_NICENESS, MeshWorker, Pacer, Throttle, TrainingWorker


def test_throttle_admits_one_message_per_kind_and_period():
    now = [0.0]
    throttle = Throttle(period=5.0, clock=lambda: now[0])
    assert throttle.admit("malformed") == (True, 0)
    assert throttle.admit("malformed") == (False, 0)
    assert throttle.admit("odometry") == (True, 0)  # kinds are independent
    now[0] = 4.0
    assert throttle.admit("malformed") == (False, 0)
    now[0] = 5.5
    assert throttle.admit("malformed") == (True, 2)  # two held back in between


def test_pacer_thins_a_slow_front_end_and_recovers_when_it_keeps_up():
    pacer, t = Pacer(target=0.8, min_share=0.1), 0.0
    for _ in range(20):  # scans every 0.1 s; the front end needs 0.16 s at full share
        pacer.arrived(in_flight=1, now=t)
        pacer.finished(0.05 + 0.11 * pacer.share)
        t += 0.1
    assert 0.2 < pacer.share < 0.35  # 0.05 + 0.11 s = 0.08 s at a share of 0.27
    for _ in range(30):  # the front end got fast
        pacer.arrived(in_flight=0, now=t)
        pacer.finished(0.02)
        t += 0.1
    assert pacer.share == 1.0
    for _ in range(20):  # a backlog: always three scans in flight
        pacer.arrived(in_flight=3, now=t)
        t += 0.1
    assert pacer.share == 0.1  # never below the floor


class _FakeMapper:
    def __init__(self, fail_every=0):
        self.steps, self.fail_every, self.data = 0, fail_every, True

    def step(self):
        if not self.data:
            return {}
        self.steps += 1
        time.sleep(0.001)
        if self.fail_every and self.steps % self.fail_every == 0:
            raise RuntimeError(f"bad step {self.steps}")
        return {"total": 1.0}


class _SettlingMapper(_FakeMapper):
    def __init__(self):
        super().__init__()
        self.final = []  # (i, steps) of each final step taken

    def final_step(self, i, steps):
        self.final.append((i, steps))
        time.sleep(0.001)
        return {"total": 1.0}


def _wait(condition, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def test_training_worker_runs_the_steps_scans_earn_then_rests():
    mapper, errors = _FakeMapper(fail_every=4), []
    worker = TrainingWorker(mapper, steps_per_scan=3, on_error=errors.append)
    worker.start()
    try:
        worker.scans_added(2)
        assert _wait(lambda: mapper.steps == 6)
        time.sleep(0.1)
        assert mapper.steps == 6  # the budget, then it rests
        assert worker.steps == 5 and worker.failed == 1 and "bad step 4" in str(errors[0])
        worker.scans_added()
        assert _wait(lambda: mapper.steps == 9)
    finally:
        assert worker.stop(timeout=10.0)


def test_training_worker_settles_the_map_while_no_scan_comes_and_a_scan_ends_it():
    mapper = _SettlingMapper()
    worker = TrainingWorker(mapper, steps_per_scan=3, on_error=print, final_steps=20)
    worker.start()
    try:
        worker.scans_added()
        assert _wait(lambda: worker.final_done == 20)
        time.sleep(0.1)
        assert mapper.steps == 3  # the scan's budget first, then the final steps, then rest
        assert mapper.final == [(i, 20) for i in range(20)] and worker.steps == 23
        # a scan in the middle of the next pause's final steps ends them; the pause after it
        # starts them over from the first
        mapper.final.clear()
        worker.final_steps = 10**6
        worker.scans_added()
        assert _wait(lambda: len(mapper.final) > 5)
        worker.scans_added()
        assert _wait(lambda: mapper.steps == 9)
        assert _wait(lambda: [i for i, _ in mapper.final].count(0) == 2)
    finally:
        assert worker.stop(timeout=10.0)


@pytest.mark.parametrize("phase", ["scans' steps", "final steps"])
def test_the_map_stays_reachable_while_the_worker_trains(phase):
    # The node's status line, its live mesh and the save service take the map's lock between two
    # steps. A Python lock is not handed over in turn: the training thread that released it took
    # it back before a waiter woke, and while the map settled they waited seconds. Count the
    # steps run from asking for the lock to getting it: about one when it changes hands between
    # steps. Without the worker's pause after each step the final steps gave a median of 17-19
    # (the scans' steps happened to hand it over; they are held to the same bound).
    from hessianforge_ros.mapper import Mapper
    cfg = config_from_flat({"decoder.hidden_dim": 16, "decoder.latent_dim": 4, "trainer.batch_size": 512,
                            "sampling.rays_per_scan": 2000, "loss.hessian_samples": 16,
                            "trainer.torch_threads": 1})
    mapper, rng = Mapper(cfg, use_odometry=False), np.random.default_rng(0)
    for origin in ([0.0, 0.0, 1.5], [1.0, 0.0, 1.5]):
        o = np.array(origin)
        mapper.ingest(scenes.scan(o, noise=0.01, rng=rng, max_range=12.0)[0], o)
    settle = phase == "final steps"
    worker = TrainingWorker(mapper, steps_per_scan=1 if settle else 10**6, on_error=print,
                            final_steps=10**6 if settle else 0)
    worker.start()
    try:
        worker.scans_added()
        assert _wait(lambda: worker.steps > 3 and (worker.final_done > 0) == settle)
        passed = []
        for _ in range(15):
            before = worker.steps
            with mapper.lock:
                passed.append(worker.steps - before)
            time.sleep(0.02)
        assert np.median(passed) <= 2, passed
    finally:
        assert worker.stop(timeout=10.0)


def test_training_worker_waits_while_there_is_nothing_to_train_on():
    mapper = _FakeMapper()
    mapper.data = False
    worker = TrainingWorker(mapper, steps_per_scan=5, on_error=print)
    worker.start()
    try:
        worker.scans_added()
        time.sleep(0.2)
        assert mapper.steps == 0 and worker.steps == 0
        mapper.data = True
        worker.scans_added()
        assert _wait(lambda: worker.steps == 5)
    finally:
        assert worker.stop(timeout=10.0)


def test_training_worker_queue_is_bounded_and_discards_the_oldest():
    applied = []

    class Applying(_FakeMapper):
        def apply(self, update):
            applied.append(update)

    worker = TrainingWorker(Applying(), steps_per_scan=0, on_error=print, max_pending=3)
    assert [worker.add(k) for k in range(5)] == [True, True, True, False, False]
    assert worker.pending == 3 and worker.discarded == 2
    worker.start()
    try:
        assert _wait(lambda: applied == [2, 3, 4])  # the newest three, in order
    finally:
        assert worker.stop(timeout=10.0)


def test_mesh_worker_keeps_its_period_and_its_duty_and_survives_a_failure():
    starts, errors, niceness = [], [], []
    work_s = [0.01]

    def work():
        starts.append(time.monotonic())
        niceness.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
        time.sleep(work_s[0])
        if len(starts) == 2:
            raise RuntimeError("no field")

    worker = MeshWorker(work, period=0.05, on_error=errors.append, duty=0.25)
    worker.start()
    try:
        assert _wait(lambda: len(starts) >= 5)
        assert len(errors) == 1 and "no field" in str(errors[0])  # and meshing went on
        gaps = np.diff(starts)
        assert gaps.min() > 0.045  # the period while meshing is quick
        work_s[0] = 0.1  # now slow: 0.1 s of meshing is followed by 0.3 s of rest
        count = len(starts)
        assert _wait(lambda: len(starts) >= count + 4)
        assert np.diff(starts[count:]).min() > 0.38
        assert min(niceness) >= BACKGROUND_NICENESS  # beneath the front end, as training
    finally:
        assert worker.stop(timeout=10.0)
    count = len(starts)
    time.sleep(0.5)
    assert len(starts) == count  # stopped for good


def test_mesh_worker_stop_waits_for_the_meshing_in_progress():
    inside, done = threading.Event(), []

    def work():
        inside.set()
        time.sleep(0.3)
        done.append(True)

    worker = MeshWorker(work, period=0.01, on_error=print)
    worker.start()
    assert inside.wait(10.0)
    assert worker.stop(timeout=10.0) and done == [True]


def _results(front, count, timeout=120.0):
    items, deadline = [], time.monotonic() + timeout
    while len(items) < count:
        item = front.results.get(timeout=max(0.1, deadline - time.monotonic()))
        assert item is not None, "the front-end process ended"
        items.append(item)
    return items


def test_front_end_process_poses_and_prepares_scans_in_order_and_survives_a_bad_one():
    cfg = config_from_flat({"sampling.rays_per_scan": 500, "odometry.max_range": 30.0})
    rng = np.random.default_rng(0)
    origins = [np.array([x, -1.0, 1.5]) for x in (-2.0, -1.8, -1.6)]
    scans = [scenes.scan(o, noise=0.01, rng=rng, max_range=12.0)[0] - o for o in origins]
    front = FrontEndProcess(cfg)
    try:
        assert front.ready.wait(120.0) and front.alive
        front.submit(0, scans[0].astype(np.float32), None, 0.0)
        front.submit(1, np.full((10, 3), np.nan, np.float32), None, 0.1)  # nothing usable
        front.submit(2, scans[1].astype(np.float32), None, 0.2, share=0.5)
        items = _results(front, 5)
        kinds = [(type(i).__name__, i.scan_id) for i in items]
        assert kinds == [("PoseResult", 0), ("UpdateResult", 0), ("Failure", 1),
                         ("PoseResult", 2), ("UpdateResult", 2)], kinds
        assert isinstance(items[2], Failure) and items[2].reason
        np.testing.assert_allclose(items[0].pose, np.eye(4), atol=1e-9)  # the first scan's frame
        updates = [i.update for i in items if isinstance(i, UpdateResult)]
        assert updates[0].share == 1.0 and updates[1].share == 0.5
        assert len(updates[0].leaves) > 100 and len(updates[0].samples) > 0
        assert updates[1].rays == 500  # as many rays drawn from half the hits
        assert front.in_flight == 0
        state = front.state()
        assert len(state["hit_map"]) > 0
        assert front.memory_bytes() > 0
    finally:
        front.close()
    assert not front.alive


def test_shutdown_runs_only_the_final_steps_the_pause_before_left():
    from types import SimpleNamespace

    from hessianforge_ros.config import MapperConfig
    from hessianforge_ros.node_files import MapFiles

    class Log:
        def __init__(self):
            self.lines = []

        def info(self, text):
            self.lines.append(text)
        warning = error = info

    class Mapper:
        def __init__(self):
            self.starts = []

        def consolidate(self, progress=None, deadline=None, start=0):
            self.starts.append(start)
            for _ in progress(range(start, cfg.trainer.final_steps)):
                pass
            return {"total": 0.5}

    cfg = MapperConfig()
    cfg.trainer.final_steps = 10
    log = Log()
    node = SimpleNamespace(cfg=cfg, ingested=3, mapper=Mapper(), training=SimpleNamespace(final_done=4),
                           get_logger=lambda: log)
    MapFiles.final_steps(node, deadline=time.monotonic() + 60.0)
    assert node.mapper.starts == [4]  # the schedule goes on where the pause left it
    assert "6 over the whole map before saving (4 of 10 ran while no scan came)" in log.lines[0]
    assert "final steps: 10/10" in log.lines[-1]
    node.training.final_done = 10  # the map settled while the robot stood still: nothing to run
    MapFiles.final_steps(node, deadline=time.monotonic() + 60.0)
    assert node.mapper.starts == [4] and "all 10 ran while no scan came" in log.lines[-1]

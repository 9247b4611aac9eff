"""The installed mapper under hostile input and failing disks, over DDS (loopback, a random domain).

One run is fed good scans mixed with a sample of fuzzed PointCloud2 messages and saves into a
small file system of its own (a tmpfs, mounted for the test where the machine allows it): full
(ENOSPC), then read-only (EROFS), then with its output folder removed. A failed save answers
success=false with the reason and leaves the old files whole; two saves at once both answer; the
node keeps mapping and answering; the shutdown save writes what fits and exits 1; stop signals
during the closing wait for the save.
"""
from __future__ import annotations

import re
import shutil
import signal
import subprocess
import time

import numpy as np
import pytest

from fuzzing import fuzzed_clouds, sample, to_rclpy
from conftest import fill_disk, remount
from test_node import (DISCOVERY_SETTLE, SMALL_SETTINGS, MapperRun, _scans, _status, _steps, _street,
                       executable, prefix, ros_env)  # noqa: F401  (prefix: a fixture)

FUZZED = 40
ROOM = 64 * 1024  # at most this much left free on the "full" disk at shutdown: poses.txt fits, a mesh or a map does not


@pytest.mark.ros
def test_fuzzed_clouds_and_failing_disks_leave_the_node_mapping_and_the_old_files_whole(
        prefix, tmp_path, monkeypatch, disk):
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_srvs.srv import Trigger

    from hessianforge_ros.metrics import load_mesh
    from msg_adapters.point_cloud2 import to_point_cloud2

    mesh, trajectory, lidar = _street()
    scans = _scans(mesh, trajectory, lidar)
    out_dir = disk / "out"
    out_dir.mkdir()
    old = {name: f"the {name} of an earlier run\n".encode() for name in ("mesh.ply", "map.pt")}
    for name, content in old.items():
        (out_dir / name).write_bytes(content)
    fill_disk(disk, 0)  # nothing fits, however small the mesh of the first scans is
    settings = {**SMALL_SETTINGS, "node.output_dir": str(out_dir), "trainer.final_steps": 20}
    fuzzed = [to_rclpy(msg) for msg in sample(fuzzed_clouds(), FUZZED)]
    with MapperRun(prefix, tmp_path, monkeypatch, settings, remap=["points:=/sim/points"]) as run:
        node = run.node
        publisher = node.create_publisher(PointCloud2, "/sim/points",
                                          QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
        run.spin_until(lambda: publisher.get_subscription_count() > 0, 90.0, "the mapper to subscribe")
        settle = time.monotonic() + DISCOVERY_SETTLE
        run.spin_until(lambda: time.monotonic() >= settle, 10.0, "discovery")

        def publish(msg, period=0.2):
            publisher.publish(msg)
            due = time.monotonic() + period
            run.spin_until(lambda: time.monotonic() >= due, 10.0, "the next publication")

        def good(k):
            sweep, _ = scans[k]
            return to_point_cloud2(sweep.points, 100.0 + k / lidar.rate, "lidar", times=sweep.times)

        def counts():
            return _status(run.log) or (0,) * 7

        publish(good(0))
        for k, msg in enumerate(fuzzed):  # a good scan after every tenth
            publish(msg, 0.05)
            if k % 10 == 9:
                publish(good(1 + k // 10))
        sent = 1 + FUZZED + FUZZED // 10
        # the subscription's sensor-data QoS (best effort, the last 5 kept) loses some of the
        # clouds sent at 20 Hz when the node's executor falls behind (3-10 of 45 in some runs of
        # one VM, none in others): what is pinned is that every cloud received is counted once,
        # as ingested, dropped, malformed or failed, once no more arrive
        seen = {"count": -1, "since": time.monotonic()}

        def settled():
            c = counts()
            if c[0] != seen["count"]:
                seen.update(count=c[0], since=time.monotonic())
            return c[0] > 0 and (c[0] == sent or time.monotonic() - seen["since"] > 3.0) and \
                sum(c[i] for i in (1, 3, 4, 5)) == c[0]
        run.spin_until(settled, 120.0, lambda: f"the {sent} clouds to be received and processed ({counts()})")
        received, ingested, _, dropped, malformed, failed, _ = counts()
        assert received >= sent // 2 and ingested >= FUZZED // 10 and malformed >= FUZZED // 2, counts()

        clients = {name: node.create_client(Trigger, f"/mapper/{name}") for name in ("save_mesh", "save_map")}
        for client in clients.values():
            run.spin_until(client.service_is_ready, 60.0, f"the service {client.srv_name}")

        def both_at_once():
            futures = [client.call_async(Trigger.Request()) for client in clients.values()]
            run.spin_until(lambda: all(f.done() for f in futures), 120.0, "both saves to answer")
            return [f.result() for f in futures]

        def unchanged():
            for name, content in old.items():
                assert (out_dir / name).read_bytes() == content, name
            assert not [p for p in out_dir.iterdir() if ".partial" in p.name], list(out_dir.iterdir())

        # a full disk: refused with the reason, the old files whole, nothing half-written left
        # (once the training thread went through the scans: before, the field may have no
        # surface yet, and a mesh save is refused for that instead)
        run.spin_until(lambda: counts()[6] == 0, 120.0, lambda: f"no scan in flight ({counts()})")
        trained = SMALL_SETTINGS["trainer.steps_per_scan"] * counts()[1]
        run.spin_until(lambda: _steps(run.log) >= trained, 120.0,
                       lambda: f"{trained} training steps ({_steps(run.log)} so far)")
        for answer in both_at_once():
            assert not answer.success and "No space left on device" in answer.message, answer.message
        unchanged()
        # read-only
        remount(disk, "ro")
        try:
            for answer in both_at_once():
                assert not answer.success and "Read-only file system" in answer.message, answer.message
        finally:
            remount(disk, "rw")
        unchanged()

        # still mapping, still answering
        publish(good(6))
        publish(good(7))
        run.spin_until(lambda: counts()[1] >= ingested + 2, 60.0, lambda: f"two more scans ({counts()})")
        # the training thread through every scan (on a loaded machine it lags: its mesh is empty)
        run.spin_until(lambda: counts()[6] == 0, 120.0, lambda: f"no scan in flight ({counts()})")

        # room again, and the output folder gone: it is made anew
        (disk / "filler").unlink()
        shutil.rmtree(out_dir)
        for answer in both_at_once():
            assert answer.success, answer.message
        saved = load_mesh(out_dir / "mesh.ply")
        assert len(saved.faces) > 100
        saved_bytes = (out_dir / "mesh.ply").read_bytes()

        # shutdown on a full disk: the save is tried, poses.txt fits, exit 1; the signals sent
        # while closing wait for the save (the room is below the mesh already saved: a loaded
        # machine trains less, and its mesh is smaller)
        fill_disk(disk, min(ROOM, len(saved_bytes) // 2))
        run.proc.send_signal(signal.SIGINT)
        run.spin_until(lambda: "shutting down" in run.text(), 30.0, "the shutdown to start")
        for _ in range(3):
            time.sleep(0.05)
            run.proc.send_signal(signal.SIGTERM)
        code = run.proc.wait(timeout=120)
        text = run.text()
    assert code == 1, text
    assert "final save failed: OSError: [Errno 28] No space left on device" in text, text
    assert "stop signal(s) held back while closing" in text, text
    assert (out_dir / "mesh.ply").read_bytes() == saved_bytes
    assert len(np.loadtxt(out_dir / "poses.txt", ndmin=2)) >= ingested + 2


def _reliable_publisher(run):
    """A reliable PointCloud2 publisher on /sim/points, once the mapper subscribed and discovery
    settled."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    publisher = run.node.create_publisher(PointCloud2, "/sim/points",
                                          QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE))
    run.spin_until(lambda: publisher.get_subscription_count() > 0, 90.0, "the mapper to subscribe")
    settle = time.monotonic() + DISCOVERY_SETTLE
    run.spin_until(lambda: time.monotonic() >= settle, 10.0, "discovery")
    return publisher


@pytest.mark.ros
def test_a_stop_signal_leads_to_a_saved_map_within_the_shutdown_timeout_whatever_is_queued(
        prefix, tmp_path, monkeypatch):
    from msg_adapters.point_cloud2 import to_point_cloud2

    mesh, trajectory, lidar = _street()
    scans = _scans(mesh, trajectory, lidar)
    out_dir = tmp_path / "out"
    timeout = 4.0
    # far more training asked for than there is time: every scan queues work, and the final
    # steps alone would take hours
    settings = {**SMALL_SETTINGS, "node.output_dir": str(out_dir), "node.shutdown_timeout": timeout,
                "trainer.steps_per_scan": 500, "trainer.final_steps": 10**6}
    with MapperRun(prefix, tmp_path, monkeypatch, settings, remap=["points:=/sim/points"]) as run:
        publisher = _reliable_publisher(run)
        for k, (sweep, _) in enumerate(scans):  # at 10 Hz, then the signal at once
            publisher.publish(to_point_cloud2(sweep.points, 100.0 + k / lidar.rate, "lidar", times=sweep.times))
            due = time.monotonic() + 1.0 / lidar.rate
            run.spin_until(lambda: time.monotonic() >= due, 10.0, "the next publication")
        run.spin_until(lambda: (_status(run.log) or (0,))[0] >= 1, 30.0, "a status line")
        signalled = time.monotonic()
        run.proc.send_signal(signal.SIGINT)
        code = run.proc.wait(timeout=120)
        elapsed = time.monotonic() - signalled
        text = run.text()
    assert code == 0, text
    # the mesh, or the map where the mesh would not have fitted the timeout (said in the log)
    saved = "mesh.ply" if "saving the map instead" not in text else "map.pt"
    assert (out_dir / saved).is_file() and (out_dir / "poses.txt").is_file(), text
    save_s = float(re.search(r"the save takes about (\d+) s", text).group(1))
    # the bound: the timeout, or the save alone where that is longer (estimated to the second),
    # plus the process's own exit (ROS, the front-end process)
    assert elapsed < max(timeout, save_s + 1.0) + 10.0, (elapsed, text)


@pytest.mark.ros
def test_a_map_saved_at_shutdown_instead_of_its_mesh_is_meshed_by_the_mesh_tool(prefix, tmp_path, monkeypatch):
    from hessianforge_ros.metrics import load_mesh
    from msg_adapters.point_cloud2 import to_point_cloud2

    mesh, trajectory, lidar = _street()
    scans = _scans(mesh, trajectory, lidar)[:6]
    out_dir = tmp_path / "out"
    settings = {**SMALL_SETTINGS, "node.output_dir": str(out_dir), "node.shutdown_save": "map"}
    with MapperRun(prefix, tmp_path, monkeypatch, settings, remap=["points:=/sim/points"]) as run:
        publisher = _reliable_publisher(run)
        for k, (sweep, _) in enumerate(scans):
            publisher.publish(to_point_cloud2(sweep.points, 100.0 + k / lidar.rate, "lidar", times=sweep.times))
            due = time.monotonic() + 0.3
            run.spin_until(lambda: time.monotonic() >= due, 10.0, "the next publication")
        run.spin_until(lambda: (_status(run.log) or (0, 0))[1] >= 3, 60.0, "three scans ingested")
        run.proc.send_signal(signal.SIGINT)
        code = run.proc.wait(timeout=120)
        text = run.text()
    assert code == 0, text
    assert (out_dir / "map.pt").is_file() and (out_dir / "poses.txt").is_file(), text
    assert not (out_dir / "mesh.ply").exists(), text
    result = subprocess.run([str(executable(prefix, "mesh")), str(out_dir / "map.pt"), "--out",
                             str(out_dir / "mesh.ply"), "--set", "refine.iterations=1"],
                            capture_output=True, text=True, timeout=300,
                            env=ros_env(np.random.randint(1, 100), tmp_path / "log"))
    assert result.returncode == 0, result.stdout + result.stderr
    assert len(load_mesh(out_dir / "mesh.ply").faces) > 1000, result.stdout
    # a setting that shapes the map is refused, naming it
    result = subprocess.run([str(executable(prefix, "mesh")), str(out_dir / "map.pt"), "--out",
                             str(tmp_path / "other.ply"), "--set", "octree.leaf_size=0.1"],
                            capture_output=True, text=True, timeout=300,
                            env=ros_env(np.random.randint(1, 100), tmp_path / "log"))
    assert result.returncode == 2 and "octree.leaf_size: only mesher.* and refine.*" in result.stderr


@pytest.mark.ros
@pytest.mark.parametrize("content", [b"", b"not a map at all", None])
def test_a_map_file_that_is_not_a_map_stops_the_node_with_status_1(prefix, tmp_path, content):
    path = tmp_path / "map.pt"
    if content is not None:
        path.write_bytes(content)
    params = tmp_path / "params.yaml"
    params.write_text(f"/**:\n  ros__parameters:\n    node.map_file: {str(path)!r}\n")
    result = subprocess.run([str(executable(prefix, "mapper")), "--ros-args", "--params-file", str(params)],
                            capture_output=True, text=True, timeout=180,
                            env=ros_env(np.random.randint(1, 100), tmp_path / "log"))
    assert result.returncode == 1, result.stdout + result.stderr
    assert f"{path}: not a readable hessianforge_ros checkpoint" in result.stdout + result.stderr

"""The ``mapper`` node: its queue and training thread in-process, then the installed executable
end to end over DDS (loopback only, a random domain per run).

The end-to-end test drives a simulated 32-beam LiDAR down a short street, publishes the scans in
the sensor frame (with per-point times and motion distortion) mixed with malformed clouds, and
checks the odometry, the mesh markers, the save_mesh service against the street's ground truth,
save_map, a clean SIGINT shutdown that leaves mesh.ply and poses.txt behind, and continuing from
the saved checkpoint. Smaller tests: every installed executable answers --help, a bad setting
stops the node at start naming the key, SIGTERM before any scan exits 0 without writing files.
"""
from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest


REPO = Path(__file__).resolve().parent.parent
INSTALL = REPO / "install" / "hessianforge_ros"
PACKAGE = "hessianforge_ros"
EXECUTABLES = ("mapper", "simulate", "convert", "replay", "map", "evaluate", "mesh")
STATUS = re.compile(r"status: scans (\d+) received, (\d+) ingested \((\d+) thinned\), (\d+) dropped, "
                    r"(\d+) malformed, (\d+) failed, (\d+) in flight")
STEPS = re.compile(r"\| training [\d.]+ steps/s, (\d+) steps")

# CPU-small mapping settings, so that the end-to-end test takes about a minute on 2 shared cores
# (the biharmonic term would make every step about 5 times dearer; the engine tests cover it).
SMALL_SETTINGS = {
    "loss.hessian_mode": "off",
    "decoder.hidden_dim": 32,
    "trainer.batch_size": 2048,
    "trainer.steps_per_scan": 5,
    "sampling.rays_per_scan": 4000,
    "mesher.resolution": 0.2,
    "odometry.max_range": 50.0,
    "node.profile": "cpu",
    "node.mesh_period": 2.0,
    "node.status_period": 1.0,
}
SCANS = 12
PUBLISH_PERIOD = 0.2  # s (5 Hz)
DISCOVERY_SETTLE = 2.0  # s between the first match and the first scan


# ---------------------------------------------------------------------------------- installed


def _site_packages() -> list[str]:
    return [str(p) for p in sorted((INSTALL / "lib").glob("python3*/site-packages"))]


def _ament_prefix_path() -> str:
    parts = [str(INSTALL), sys.prefix, os.environ.get("AMENT_PREFIX_PATH", "")]
    return os.pathsep.join(dict.fromkeys(p for p in parts if p))


def ros_env(domain_id: int, log_dir: Path) -> dict[str, str]:
    """Environment of a ROS process: loopback-only Fast DDS on ``domain_id``, the install on the
    paths that ``source install/setup.bash`` would set."""
    env = dict(os.environ)
    python_path = _site_packages() + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env.update({
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "ROS_DOMAIN_ID": str(domain_id),
        "FASTRTPS_DEFAULT_PROFILES_FILE": str(REPO / "params" / "fastdds.xml"),
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
        "AMENT_PREFIX_PATH": _ament_prefix_path(),
        "PYTHONPATH": os.pathsep.join(dict.fromkeys(python_path)),
        "PYTHONUNBUFFERED": "1",
        "RCUTILS_COLORIZED_OUTPUT": "0",
        "ROS_LOG_DIR": str(log_dir),
    })
    return env


@pytest.fixture
def prefix(monkeypatch) -> Path:
    """The install prefix of the package, found the way ``ros2 run`` finds it."""
    if not (INSTALL / "share" / "ament_index" / "resource_index" / "packages" / PACKAGE).exists():
        pytest.skip("install/ is missing: build the package first (make build; make test does it)")
    from ament_index_python.packages import get_package_prefix

    monkeypatch.setenv("AMENT_PREFIX_PATH", _ament_prefix_path())
    return Path(get_package_prefix(PACKAGE))


def executable(prefix: Path, name: str) -> Path:
    path = prefix / "lib" / PACKAGE / name
    assert path.is_file() and os.access(path, os.X_OK), f"{path} is not an installed executable"
    return path


@pytest.mark.ros
@pytest.mark.parametrize("name", EXECUTABLES)
def test_installed_executable_help(prefix, tmp_path, name):
    result = subprocess.run([str(executable(prefix, name)), "--help"], capture_output=True,
                            text=True, timeout=120, env=ros_env(random.randint(1, 100), tmp_path))
    assert result.returncode == 0, f"{name} --help failed:\n{result.stdout}\n{result.stderr}"
    assert result.stdout.strip(), f"{name} --help printed nothing"
    if name == "mapper":
        assert "--params-file" in result.stdout and "octree.leaf_size = 0.2" in result.stdout


def _write_params(path: Path, settings: dict) -> Path:
    lines = ["/**:", "  ros__parameters:"]
    for key, value in settings.items():
        text = ("true" if value else "false") if isinstance(value, bool) else (
            json.dumps(value) if isinstance(value, str) else repr(value))
        lines.append(f"    {key}: {text}")
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.ros
def test_bad_setting_fails_at_start_naming_the_key(prefix, tmp_path):
    params = _write_params(tmp_path / "bad.yaml", {"octree.leaf_size": -1.0})
    result = subprocess.run(
        [str(executable(prefix, "mapper")), "--ros-args", "--params-file", str(params)],
        capture_output=True, text=True, timeout=120,
        env=ros_env(random.randint(1, 100), tmp_path / "log"))
    assert result.returncode == 2, result.stdout + result.stderr
    assert "octree.leaf_size" in result.stderr and "out of range" in result.stderr


# ---------------------------------------------------------------------------------- end to end


def _street():
    """(ground-truth street mesh, trajectory, lidar settings) of a short, object-rich street.

    Poles, trees and parked cars every few metres give KISS-ICP something to hold on to along
    the road (walls and ground alone leave the motion along the street unobservable).
    """
    from hessianforge_ros.simulation.lidar import LidarConfig
    from hessianforge_ros.simulation import make_scene
    from hessianforge_ros.simulation.street import StreetConfig
    from hessianforge_ros.tools.simulate import Trajectory

    trajectory = Trajectory(start_x=10.0, speed=4.0, ramp=0.0)
    lidar = LidarConfig(beams=32, columns=512, max_range=50.0)
    travel = trajectory.speed * SCANS / lidar.rate
    street = StreetConfig(length=2 * trajectory.start_x + travel, seed=1, pole_spacing=(4.0, 8.0),
                          tree_spacing=(4.0, 8.0), car_gap=(0.5, 3.0), building_length=(4.0, 8.0))
    return make_scene("street", street), trajectory, lidar


def _scans(mesh, trajectory, lidar):
    """Distorted sweeps in the sensor frame: [(scan, T_world_sensor at its start)]."""
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    from hessianforge_ros.simulation.lidar import scan

    intersector, rng = RayMeshIntersector(mesh), np.random.default_rng(7)
    out = []
    for k in range(SCANS):
        start, end = trajectory.pose(k / lidar.rate), trajectory.pose((k + 1) / lidar.rate)
        out.append((scan(intersector, start, lidar, rng, pose_end=end), start))
    return out


def _malformed_clouds(good, stamp: float, frame: str) -> list:
    """Five broken PointCloud2 messages, each a different problem."""
    from msg_adapters.point_cloud2 import to_point_cloud2

    def copy():
        return to_point_cloud2(good.points, stamp, frame, times=good.times)

    no_x = copy()
    no_x.fields = [f for f in no_x.fields if f.name != "x"]
    short_step = copy()
    short_step.point_step = 8  # x, y, z alone need 12 bytes
    short_step.row_step = 8 * short_step.width
    all_nan = to_point_cloud2(np.full((500, 3), np.nan, np.float32), stamp, frame)
    empty = to_point_cloud2(np.zeros((0, 3), np.float32), stamp, frame)
    truncated = copy()
    truncated.data = bytes(truncated.data)[: len(truncated.data) // 2]
    return [no_x, short_step, all_nan, empty, truncated]


def has_triangles(arrays) -> bool:
    """Whether any of the MarkerArrays holds a TRIANGLE_LIST marker with a triangle."""
    from visualization_msgs.msg import Marker

    return any(m.type == Marker.TRIANGLE_LIST and m.action == Marker.ADD and len(m.points) >= 3
               for array in arrays for m in array.markers)


def _status(log: Path):
    """The counters of the last status line in the log, or None."""
    found = STATUS.findall(log.read_text(errors="replace")) if log.exists() else []
    return tuple(int(v) for v in found[-1]) if found else None


def _steps(log: Path) -> int:
    """The training steps of the last status line in the log (0 before the first)."""
    found = STEPS.findall(log.read_text(errors="replace")) if log.exists() else []
    return int(found[-1]) if found else 0


class MapperRun:
    """The installed mapper as a subprocess (its log in a file) and an in-process rclpy driver node
    on the same random domain; everything started is stopped on exit."""

    def __init__(self, prefix: Path, tmp_path: Path, monkeypatch, settings: dict, remap=(),
                 name: str = "mapper"):
        self.domain_id = random.randint(1, 100)
        self.env = ros_env(self.domain_id, tmp_path / "ros_log")
        for key in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID",
                    "FASTRTPS_DEFAULT_PROFILES_FILE", "RMW_IMPLEMENTATION", "ROS_LOG_DIR"):
            monkeypatch.setenv(key, self.env[key])
        self.params = _write_params(tmp_path / f"{name}.yaml", settings)
        self.command = [str(executable(prefix, "mapper")), "--ros-args", "--params-file",
                        str(self.params), *(a for r in remap for a in ("-r", r))]
        self.cwd = tmp_path
        self.log = tmp_path / f"{name}.log"
        self.proc = self.context = self.node = self._log_file = None

    def __enter__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        try:
            self._log_file = open(self.log, "w")
            self.proc = subprocess.Popen(self.command, stdout=self._log_file,
                                         stderr=subprocess.STDOUT, env=self.env, cwd=self.cwd)
            self.context = rclpy.Context()
            rclpy.init(context=self.context, domain_id=self.domain_id,
                       signal_handler_options=SignalHandlerOptions.NO)
            self.node = rclpy.create_node("mapper_test_driver", context=self.context)
            self.executor = SingleThreadedExecutor(context=self.context)
            self.executor.add_node(self.node)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc):
        import rclpy

        try:
            if self.proc is not None and self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait(timeout=30)
        finally:
            if self.node is not None:
                self.node.destroy_node()
            if self.context is not None:
                rclpy.try_shutdown(context=self.context)
            if self._log_file is not None:
                self._log_file.close()

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def spin_until(self, condition, timeout: float, what) -> None:
        """Spin the driver node until ``condition()``; fails when the mapper dies or on timeout.
        ``what`` (a string, or a function giving one) describes the wait in the failure."""
        deadline = time.monotonic() + timeout
        while not condition():
            describe = what() if callable(what) else what
            assert self.proc.poll() is None, (
                f"mapper exited ({self.proc.returncode}) while waiting for {describe}:\n"
                + self.text())
            assert time.monotonic() < deadline, (
                f"timed out waiting for {describe}:\n" + self.text())
            self.executor.spin_once(timeout_sec=0.05)

    def call(self, client, timeout: float = 120.0):
        from std_srvs.srv import Trigger

        self.spin_until(client.service_is_ready, 90.0, f"the service {client.srv_name}")
        future = client.call_async(Trigger.Request())
        self.spin_until(future.done, timeout, f"the answer of {client.srv_name}")
        return future.result()

    def stop(self, signum: int, timeout: float = 120.0) -> int:
        """Send ``signum``; the exit status."""
        assert self.proc.poll() is None, "mapper died early:\n" + self.text()
        self.proc.send_signal(signum)
        return self.proc.wait(timeout=timeout)


@pytest.mark.ros
def test_parameters_carry_their_description_and_range_and_the_live_ones_can_be_set(prefix, tmp_path, monkeypatch):
    from rcl_interfaces.msg import Parameter as ParameterMsg, ParameterType, ParameterValue
    from rcl_interfaces.srv import DescribeParameters, SetParameters

    # an integer for a float setting in the params file is taken as the float it means
    with MapperRun(prefix, tmp_path, monkeypatch, {**SMALL_SETTINGS, "node.mesh_period": 3}) as run:
        describe = run.node.create_client(DescribeParameters, "/mapper/describe_parameters")
        run.spin_until(describe.service_is_ready, 90.0, "the parameter services")
        names = ["node.mesh_period", "octree.leaf_size", "trainer.steps_per_scan", "octree.levels",
                 "node.base_to_sensor", "node.publish_tf"]
        future = describe.call_async(DescribeParameters.Request(names=names))
        run.spin_until(future.done, 30.0, "the descriptors")
        found = {d.name: d for d in future.result().descriptors}
        period, leaf, steps, levels, mount, publish_tf = (found[n] for n in names)
        assert mount.type == ParameterType.PARAMETER_DOUBLE_ARRAY and mount.read_only
        assert publish_tf.type == ParameterType.PARAMETER_BOOL and not publish_tf.read_only
        assert period.type == ParameterType.PARAMETER_DOUBLE and not period.read_only
        assert "mesh publications" in period.description
        assert period.floating_point_range[0].from_value == 0.0
        assert leaf.read_only and leaf.description and "above 0.0" in leaf.additional_constraints
        assert steps.type == ParameterType.PARAMETER_INTEGER and not steps.read_only
        assert (levels.integer_range[0].from_value, levels.integer_range[0].to_value) == (1, 8)

        set_params = run.node.create_client(SetParameters, "/mapper/set_parameters")

        def set_value(name, value):
            kind = (ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
                    if isinstance(value, float) else
                    ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value))
            future = set_params.call_async(SetParameters.Request(parameters=[ParameterMsg(name=name, value=kind)]))
            run.spin_until(future.done, 30.0, f"setting {name}")
            return future.result().results[0]

        assert set_value("node.mesh_period", 4.5).successful
        assert set_value("trainer.steps_per_scan", 2).successful
        refused = set_value("octree.leaf_size", 0.3)
        assert not refused.successful and "read-only" in refused.reason
        assert not set_value("node.mesh_period", -1.0).successful  # out of its range
        assert not set_value("node.mesh_period", 0.0).successful  # the minimum is excluded
        run.spin_until(lambda: "node.mesh_period set to 4.5" in run.text(), 10.0, "the log of the set")


@pytest.mark.ros
def test_sigterm_before_any_scan_exits_cleanly_and_writes_nothing(prefix, tmp_path, monkeypatch):
    from std_srvs.srv import Trigger

    out_dir = tmp_path / "out"
    with MapperRun(prefix, tmp_path, monkeypatch,
                   {**SMALL_SETTINGS, "node.output_dir": str(out_dir)}) as run:
        answer = run.call(run.node.create_client(Trigger, "/mapper/save_mesh"))
        assert not answer.success and "nothing mapped" in answer.message
        assert run.stop(signal.SIGTERM) == 0, run.text()
    assert "nothing mapped: no files written" in run.text()
    assert not (out_dir / "mesh.ply").exists() and not (out_dir / "poses.txt").exists()


@pytest.mark.ros
def test_mapper_node_end_to_end(prefix, tmp_path, monkeypatch):
    from nav_msgs.msg import Odometry
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from std_srvs.srv import Trigger
    from visualization_msgs.msg import MarkerArray

    from hessianforge_ros.metrics import EvalConfig, evaluate_mesh, load_mesh
    from tf2_msgs.msg import TFMessage

    from hessianforge_ros.frames import mount_matrix
    from msg_adapters.point_cloud2 import to_point_cloud2
    from msg_adapters.poses import pose_to_matrix, transform_to_matrix

    mesh, trajectory, lidar = _street()
    scans = _scans(mesh, trajectory, lidar)
    out_dir = tmp_path / "out"
    # more final steps than the test waits for: the second signal has to cut them short; the
    # sensor mounted on a base, turned a quarter turn
    mount = [0.4, 0.0, 1.2, 0.0, 0.0, 90.0]
    # and room for what the test checks, whatever the machine's load: in the front end for every
    # cloud published (a front end behind the sensor once held 8), in the shutdown timeout for the
    # mesh (a loaded machine's estimate went past the 15 s default, and the node rightly saved
    # map.pt instead)
    settings = {**SMALL_SETTINGS, "node.output_dir": str(out_dir), "trainer.final_steps": 10**6,
                "node.base_frame": "base_link", "node.base_to_sensor": mount, "node.path_spacing": 0.0,
                "node.max_in_flight": 32, "node.shutdown_timeout": 60.0}
    base_to_sensor = mount_matrix(mount)
    with MapperRun(prefix, tmp_path, monkeypatch, settings, remap=["points:=/sim/points"]) as run:
        node = run.node
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        publisher = node.create_publisher(PointCloud2, "/sim/points", reliable)
        odometry, meshes, tf, tf_static = [], [], [], []
        node.create_subscription(Odometry, "/mapper/odometry", odometry.append,
                                 QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
        node.create_subscription(MarkerArray, "/mapper/mesh", meshes.append, latched)
        node.create_subscription(TFMessage, "/tf", tf.append,
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        node.create_subscription(TFMessage, "/tf_static", tf_static.append, latched)
        run.spin_until(lambda: publisher.get_subscription_count() > 0
                       and len(node.get_publishers_info_by_topic("/mapper/odometry")) > 0,
                       90.0, "the mapper to subscribe")
        # The subscription is best effort: a sample that arrives before the mapper's side of the
        # discovery has finished is dropped, so give discovery a moment to complete both ways.
        settle = time.monotonic() + DISCOVERY_SETTLE
        run.spin_until(lambda: time.monotonic() >= settle, 10.0, "discovery")

        # Good scans at 5 Hz, with the five malformed clouds in between.
        frame, base = "lidar", 100.0
        broken = _malformed_clouds(scans[0][0], base, frame)
        bad_after = {2: 0, 4: 1, 6: 2, 8: 3, 9: 4}  # good scan index -> malformed cloud
        order = []
        for k in range(SCANS):
            order.append(("good", k))
            if k in bad_after:
                order.append(("bad", bad_after[k]))
        assert order[-1] == ("good", SCANS - 1) and order[-3][0] == "bad"
        for kind, index in order:
            if kind == "good":
                sweep, _ = scans[index]
                msg = to_point_cloud2(sweep.points, base + index / lidar.rate, frame,
                                      intensity=sweep.intensity, times=sweep.times,
                                      ring=sweep.ring)
            else:
                msg = broken[index]
            publisher.publish(msg)
            next_time = time.monotonic() + PUBLISH_PERIOD
            run.spin_until(lambda: time.monotonic() >= next_time, 10.0, "the next publication")

        def settled():
            status = _status(run.log)
            if status is None:
                return False
            received, ingested, thinned, dropped, malformed, failed, in_flight = status
            return received == len(order) and ingested + dropped + malformed + failed == received

        run.spin_until(settled, 150.0, lambda: (
            f"all {len(order)} clouds to be received and processed (odometry of the scans "
            f"{[round(o.header.stamp.sec + o.header.stamp.nanosec * 1e-9 - base, 1) for o in odometry]})"))
        received, ingested, thinned, dropped, malformed, failed, in_flight = _status(run.log)
        assert (ingested, malformed, failed, dropped) == (SCANS, len(broken), 0, 0), _status(run.log)
        text = run.text()
        assert "malformed PointCloud2 skipped" in text and "missing field(s) x" in text

        # Every good scan got a pose, also those after the malformed clouds, and KISS-ICP
        # followed the motion (about 4.4 m along the street).
        run.spin_until(lambda: len(odometry) >= SCANS, 30.0, "odometry of every scan")
        assert len(odometry) == SCANS
        last = odometry[-1]
        # KISS-ICP deskews to the end of the sweep: the pose is stamped with that time
        end_of_sweep = 101.1 + float(scans[-1][0].times.max())
        assert abs(last.header.stamp.sec + last.header.stamp.nanosec * 1e-9 - end_of_sweep) < 1e-6
        assert last.header.frame_id == "odom" and last.child_frame_id == "base_link"
        # the map's frame = the first scan's end-of-sweep sensor pose; the last pose is also
        # end-of-sweep; odometry gives the base's
        sweep_end = [trajectory.pose(k / lidar.rate + float(scans[k][0].times.max())) for k in (0, SCANS - 1)]
        truth = np.linalg.inv(sweep_end[0]) @ sweep_end[1]
        base_in_odom = pose_to_matrix(last)
        estimate = np.linalg.inv(base_to_sensor) @ base_in_odom @ base_to_sensor

        # TF, received by this (second) process: odom -> base_link for every pose, the same as
        # the odometry; map -> odom (identity) and base_link -> lidar (the mount) latched
        run.spin_until(lambda: len(tf) >= SCANS, 30.0, lambda: f"/tf for every pose ({len(tf)} so far)")
        edges = [t for message in tf for t in message.transforms]
        assert {(t.header.frame_id, t.child_frame_id) for t in edges} == {("odom", "base_link")}
        assert edges[-1].header.stamp == last.header.stamp
        np.testing.assert_allclose(transform_to_matrix(edges[-1]), base_in_odom, atol=1e-9)
        run.spin_until(lambda: tf_static and len(tf_static[-1].transforms) == 2, 30.0, "/tf_static")
        static = {(t.header.frame_id, t.child_frame_id): transform_to_matrix(t) for t in tf_static[-1].transforms}
        np.testing.assert_allclose(static[("map", "odom")], np.eye(4), atol=1e-12)
        np.testing.assert_allclose(static[("base_link", "lidar")], base_to_sensor, atol=1e-9)
        assert np.linalg.norm(truth[:3, 3]) > 4.0
        assert np.linalg.norm(estimate[:3, 3] - truth[:3, 3]) < 0.5, (estimate, truth)
        # the twist from consecutive poses is the street's speed; covariances from the settings
        speed = np.linalg.norm(truth[:3, 3]) / ((SCANS - 1) / lidar.rate)
        v = last.twist.twist.linear
        assert abs(np.linalg.norm([v.x, v.y, v.z]) - speed) < 0.3 * speed, (v, speed)
        np.testing.assert_allclose(np.diag(np.reshape(last.pose.covariance, (6, 6))), [0.1] * 6)
        assert min(np.diag(np.reshape(last.twist.covariance, (6, 6)))) > 0

        run.spin_until(lambda: has_triangles(meshes), 60.0, "a mesh MarkerArray with triangles")
        # the markers are in map (= odom): on the street once it is placed there
        from scipy.spatial import cKDTree

        street_in_odom = mesh.copy()
        street_in_odom.apply_transform(base_to_sensor @ np.linalg.inv(sweep_end[0]))
        marker_points = np.array([[p.x, p.y, p.z] for array in meshes for m in array.markers
                                  if m.header.frame_id == "map" for p in m.points])
        assert len(marker_points) > 100
        distances, _ = cKDTree(street_in_odom.sample(100_000)).query(marker_points)
        assert np.median(distances) < 0.2, np.median(distances)

        # save_mesh: the full map, checked against the street in the map's own frame (the first
        # scan's sensor frame).
        answer = run.call(node.create_client(Trigger, "/mapper/save_mesh"))
        assert answer.success, answer.message
        saved = Path(answer.message)
        assert saved == out_dir / "mesh.ply" and saved.is_file()
        predicted = load_mesh(saved)
        assert len(predicted.faces) > 100
        truth_mesh = mesh.copy()
        truth_mesh.apply_transform(np.linalg.inv(sweep_end[0]))
        metrics = evaluate_mesh(predicted, truth_mesh,
                                EvalConfig(threshold=0.2, samples=200_000, gt_samples=300_000))
        assert metrics.precision > 50.0 and metrics.accuracy_cm < 20.0, metrics

        answer = run.call(node.create_client(Trigger, "/mapper/save_map"))
        assert answer.success and (out_dir / "map.pt").is_file(), answer.message

        # SIGINT: the final steps start; a second SIGINT cuts them short, and the exit is still
        # clean and writes mesh.ply and poses.txt once more.
        saved.unlink()
        run.proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 60.0
        while not re.search(r"final steps: \d+/1000000", run.text()):
            assert run.proc.poll() is None, "mapper exited during the final steps:\n" + run.text()
            assert time.monotonic() < deadline, "no final-step progress logged:\n" + run.text()
            time.sleep(0.2)
        code = run.stop(signal.SIGINT)
        text = run.text()
        assert code == 0, text
    # the training thread may have taken some of them while no scan came: the rest run now
    assert re.search(r"final steps: \d+ over the whole map before saving", text), text
    assert re.search(r"final steps interrupted after \d+/1000000: saving the field as it is", text), text
    assert (out_dir / "mesh.ply").is_file() and (out_dir / "poses.txt").is_file(), text
    poses = np.loadtxt(out_dir / "poses.txt", ndmin=2)
    assert poses.shape == (SCANS, 12)
    np.testing.assert_allclose(poses[-1].reshape(3, 4), estimate[:3], atol=1e-6)

    # Continuing from the checkpoint: the restored map is meshed and its path republished.
    settings = {**settings, "node.map_file": str(out_dir / "map.pt"),
                "node.output_dir": str(tmp_path / "continued")}
    with MapperRun(prefix, tmp_path, monkeypatch, settings, name="continued") as run:
        from nav_msgs.msg import Path as PathMsg

        paths, restored = [], []
        run.node.create_subscription(PathMsg, "/mapper/path", paths.append, latched)
        run.node.create_subscription(MarkerArray, "/mapper/mesh", restored.append, latched)
        run.spin_until(lambda: paths and has_triangles(restored), 90.0,
                       "the restored path and mesh")
        assert len(paths[-1].poses) == SCANS
        assert run.stop(signal.SIGTERM) == 0, run.text()
    assert "continuing the map of" in run.text()
    assert "final steps" not in run.text()  # nothing new was integrated: nothing to settle
    assert (tmp_path / "continued" / "mesh.ply").is_file()

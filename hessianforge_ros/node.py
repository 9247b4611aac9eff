"""The ``mapper`` ROS 2 node: PointCloud2 scans in; odometry, path and mesh markers out.

A thin shell around :class:`hessianforge_ros.mapper.Mapper`; all the mapping happens there.

Topics (``~`` is the node name, ``/mapper`` by default):

* subscribes ``node.input_topic`` (default ``points``, relative, so ``-r points:=/x`` works),
  sensor_msgs/PointCloud2, sensor-data QoS (best effort; reliable publishers match it too);
* publishes ``~/odometry`` (nav_msgs/Odometry, one per scan, frame ``node.map_frame``, child
  ``node.sensor_frame``, zero twist and covariances), ``~/path`` (nav_msgs/Path of every pose so
  far) and ``~/mesh`` (visualization_msgs/MarkerArray of TRIANGLE_LIST chunks with stable ids;
  vanished chunks are deleted). Path and mesh are transient-local, so a late RViz gets the last one.

Services (std_srvs/Trigger): ``~/save_mesh`` writes ``node.output_dir``/mesh.ply (whole map at full
resolution, refined, written atomically) and answers with its path; ``~/save_map`` writes the
checkpoint map.pt and poses.txt there (continue later with ``node.map_file``). Both answer
``success=false`` with the reason when nothing is mapped yet or writing fails.

Threads: the scan callback decodes, registers (KISS-ICP) and publishes the pose, then hands the
posed scan to a bounded queue (``node.queue_size``; when full, the OLDEST waiting scan is dropped
and counted) and returns: it never waits for training. One training thread integrates the queued
scans (``trainer.steps_per_scan`` steps each). When the queue is empty it keeps refining the field
with extra steps, but at most ``trainer.steps_per_scan`` per scan integrated so far, so an idle
node stops using the CPU soon after the data stops. The mesh timer (``node.mesh_period``) re-meshes
around the sensor when the field changed; a tick that comes while the previous meshing still runs
is skipped. Scan callback, mesh timer, status timer and services are in separate callback groups
of a multi-threaded executor, so services are answered while the timer meshes.

Bad input never stops the node: a malformed PointCloud2 (missing fields, inconsistent sizes,
truncated data, no valid point) is counted and skipped with a throttled warning naming the
problem; odometry or training errors are counted and logged the same way.

Every ``node.status_period`` seconds one status line is logged::

    status: scans 17 received, 11 trained, 0 dropped, 5 malformed, 0 failed, 1 queued | training 2.4 steps/s, 96 steps | memory 3.1 MB (octree 0.9 MB) | mesh 2565 vertices, 3539 faces

``received`` counts every PointCloud2 that arrived, so received = trained + dropped + malformed +
failed + queued (+ the one being integrated). ``failed`` are odometry failures, scans with no point
in the odometry range, and training failures.

SIGINT / SIGTERM end the spin loop; the scans still queued are integrated, then (with
``node.save_on_shutdown`` and something mapped) ``trainer.final_steps`` steps over the whole map
settle the field (progress logged every ``node.status_period``; default 0 steps), mesh.ply and
poses.txt are written once and the process exits with status 0. A second signal cuts the final
steps short (the save still happens); one during the save aborts it. Exit status 1 means a runtime
failure (unreadable ``node.map_file``, the final save failed), 2 a bad setting or argument.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import signal
import sys
import threading
import time
from pathlib import Path

from .config import ConfigError, MapperConfig, config_from_flat, describe, to_flat

NODE_NAME = "mapper"
ROS_USAGE = ("ros2 run hessianforge_ros mapper --ros-args --params-file params/kitti.yaml "
             "-r points:=/velodyne_points")
WARN_PERIOD_S = 5.0  # one warning per kind of problem per this many seconds
EXECUTOR_THREADS = 4  # scan callback, mesh timer, status timer, services
SPIN_TIMEOUT_S = 0.25  # the spin loop checks for a shutdown signal this often
IDLE_POLL_S = 0.5  # the training thread's wait for a scan when it has nothing else to do
# Parameters every rclpy node may carry; they are not mapper settings.
ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")
ROS_OWN_PREFIXES = ("qos_overrides.",)


class NothingMapped(RuntimeError):
    """A save was asked for before any scan was integrated."""


# ---------------------------------------------------------------------------------- plumbing


class ScanQueue:
    """Bounded FIFO of posed scans between the scan callback and the training thread.

    ``put`` never blocks: when the queue is full the oldest waiting scan is dropped (and counted),
    so training always works on the newest data and odometry never waits for it.
    """

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"queue capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self.dropped = 0
        self._items: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self._closed = False

    def put(self, item) -> bool:
        """Append ``item``; returns True when the oldest waiting item was dropped to make room."""
        with self._cond:
            dropped = len(self._items) >= self.capacity
            if dropped:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cond.notify()
        return dropped

    def get(self, timeout: float = 0.0):
        """The oldest item, waiting up to ``timeout`` s for one; None when there is none (at once
        when the queue is closed and empty)."""
        with self._cond:
            if not self._items and not self._closed and timeout > 0:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    def close(self) -> None:
        """Wake the consumer; items already queued can still be taken."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)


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


class TrainingWorker(threading.Thread):
    """Integrates queued scans; refines with extra steps, within a budget, while the queue is empty."""

    def __init__(self, mapper, queue: ScanQueue, steps_per_scan: int, on_error):
        super().__init__(name="training", daemon=True)
        self.mapper = mapper
        self.queue = queue
        self.steps_per_scan = steps_per_scan
        self.on_error = on_error  # called with the exception of a failed integration / step
        self.trained = 0
        self.failed = 0
        self.idle_steps = 0
        self._idle_budget = 0

    def run(self) -> None:
        while True:
            refine_now = self._idle_budget > 0 and not self.queue.closed
            item = self.queue.get(timeout=0.0 if refine_now else IDLE_POLL_S)
            if item is None:
                if self.queue.closed:
                    return
                if refine_now:
                    self._refine_step()
                continue
            try:
                world, origin = item
                self.mapper.integrate(world, origin)
                self.trained += 1
                self._idle_budget += self.steps_per_scan
            except Exception as exc:  # a bad scan must not end training
                self.failed += 1
                self.on_error(exc)

    def _refine_step(self) -> None:
        try:
            if not self.mapper.trainer.step():
                self._idle_budget = 0  # nothing to train on
                return
            self.idle_steps += 1
            self._idle_budget -= 1
        except Exception as exc:
            self._idle_budget = 0
            self.on_error(exc)

    def finish(self, timeout: float | None = None) -> bool:
        """Integrate what is still queued (no more idle refinement), then stop. True when done."""
        self.queue.close()
        self.join(timeout)
        return not self.is_alive()


def setting_help() -> dict[str, str]:
    """``{"section.key": help text}`` of every setting."""
    out = {}
    for section in dataclasses.fields(MapperConfig):
        for f in dataclasses.fields(section.default_factory):
            out[f"{section.name}.{f.name}"] = f.metadata.get("help", "")
    return out


def is_ros_parameter(name: str) -> bool:
    """Parameters rclpy itself declares or reads (not mapper settings)."""
    return name in ROS_OWN_PARAMETERS or name.startswith(ROS_OWN_PREFIXES)


# ---------------------------------------------------------------------------------- the node


def _make_node_class():
    """The Node subclass, built on first use so that ``--help`` needs no ROS libraries."""
    import numpy as np
    from builtin_interfaces.msg import Time
    from nav_msgs.msg import Odometry, Path as PathMsg
    from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
    from rclpy.node import Node
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                           qos_profile_sensor_data)
    from sensor_msgs.msg import PointCloud2
    from std_srvs.srv import Trigger
    from visualization_msgs.msg import MarkerArray

    from msg_adapters.mesh_markers import mesh_to_markers
    from msg_adapters.point_cloud2 import CloudError, read_cloud
    from msg_adapters.poses import (append_to_path, matrix_to_odometry, seconds_to_time,
                                     time_to_seconds)

    from .mapper import Mapper

    reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)

    class MapperNode(Node):
        def __init__(self, cli_args: list[str] | None = None):
            super().__init__(NODE_NAME, cli_args=cli_args,
                             automatically_declare_parameters_from_overrides=True)
            self.cfg = self._read_settings()  # raises ConfigError
            ncfg = self.cfg.node
            if self.cfg.trainer.torch_threads > 0:
                import torch
                torch.set_num_threads(self.cfg.trainer.torch_threads)
            self.output_dir = Path(ncfg.output_dir).expanduser().resolve()
            self.restored = bool(ncfg.map_file)
            if self.restored:
                self.mapper = Mapper.from_checkpoint(ncfg.map_file, self.cfg)  # raises ValueError
                self.get_logger().info(f"continuing the map of {ncfg.map_file} "
                                       f"({len(self.mapper.poses)} poses)")
            else:
                self.mapper = Mapper(self.cfg)

            self.received = self.malformed = self.odometry_failed = 0
            self.mesh_size = (0, 0)
            self._marker_ids: set[int] = set()
            self._meshed_at_steps = -1
            self._last_stamp = None  # builtin_interfaces/Time of the latest posed scan
            self._frame_noted = False
            self._closing = False
            self._throttle = Throttle()
            self._scan_lock = threading.Lock()
            self._mesh_lock = threading.Lock()
            self._save_lock = threading.Lock()

            self.queue = ScanQueue(ncfg.queue_size)
            self.worker = TrainingWorker(self.mapper, self.queue, self.cfg.trainer.steps_per_scan,
                                         self._on_training_error)

            self.path = PathMsg()
            self.path.header.frame_id = ncfg.map_frame
            for stamp, pose in self.mapper.poses:  # a restored map keeps its trajectory
                append_to_path(self.path, pose, stamp)

            self.odometry_pub = self.create_publisher(Odometry, "~/odometry", reliable)
            self.path_pub = self.create_publisher(PathMsg, "~/path", latched)
            self.mesh_pub = self.create_publisher(MarkerArray, "~/mesh", latched)
            if self.path.poses:
                self.path.header.stamp = self.path.poses[-1].header.stamp
                self.path_pub.publish(self.path)
            self.create_subscription(PointCloud2, ncfg.input_topic, self._on_cloud,
                                     qos_profile_sensor_data,
                                     callback_group=MutuallyExclusiveCallbackGroup())
            # Reentrant on purpose: a tick during a long meshing runs and is skipped at once.
            self.create_timer(ncfg.mesh_period, self._on_mesh_timer,
                              callback_group=ReentrantCallbackGroup())
            self.create_timer(ncfg.status_period, self.log_status,
                              callback_group=MutuallyExclusiveCallbackGroup())
            services = MutuallyExclusiveCallbackGroup()
            self.create_service(Trigger, "~/save_mesh", self._on_save_mesh, callback_group=services)
            self.create_service(Trigger, "~/save_map", self._on_save_map, callback_group=services)
            self.add_on_set_parameters_callback(self._on_set_parameters)

            self.worker.start()
            sub_topic = self.resolve_topic_name(ncfg.input_topic)
            self.get_logger().info(
                f"mapping {sub_topic} -> {self.get_fully_qualified_name()}/{{odometry,path,mesh}} "
                f"in frame '{ncfg.map_frame}'; device {self.mapper.trainer.device}, "
                f"{self.cfg.trainer.steps_per_scan} steps per scan, queue {ncfg.queue_size}, "
                f"files to {self.output_dir}")

        # ------------------------------------------------------------------ settings
        def _read_settings(self) -> MapperConfig:
            """Declare every setting (default from MapperConfig), read all back, validate."""
            helps = setting_help()
            for key, default in to_flat(MapperConfig()).items():
                if not self.has_parameter(key):
                    self.declare_parameter(key, default, ParameterDescriptor(
                        description=helps.get(key, ""), dynamic_typing=True))
            names = self.list_parameters([], 0).names
            values = {name: self.get_parameter(name).value for name in names
                      if not is_ros_parameter(name)}
            return config_from_flat(values)

        def _on_set_parameters(self, params):
            for p in params:
                if not is_ros_parameter(p.name):
                    return SetParametersResult(
                        successful=False,
                        reason=f"{p.name}: settings are read at start; restart the node to change it")
            return SetParametersResult(successful=True)

        # ------------------------------------------------------------------ logging
        def warn(self, kind: str, text: str) -> None:
            """A warning, at most one per kind every WARN_PERIOD_S (the rest are counted)."""
            emit, held = self._throttle.admit(kind)
            if emit:
                more = f" ({held} similar warnings suppressed)" if held else ""
                self.get_logger().warning(text + more)

        def _on_training_error(self, exc: Exception) -> None:
            self.warn("training", f"training failed on a scan (skipped): {type(exc).__name__}: {exc}")

        def status_line(self) -> str:
            trainer = self.mapper.trainer
            with trainer.lock:
                octree = trainer.field.octree.memory_bytes()
                total = trainer.memory_bytes()
                steps, rate = trainer.stats.steps, trainer.stats.steps_per_second()
            vertices, faces = self.mesh_size
            queued = len(self.queue)
            failed = self.odometry_failed + self.worker.failed
            return (f"status: scans {self.received} received, {self.worker.trained} trained, "
                    f"{self.queue.dropped} dropped, {self.malformed} malformed, {failed} failed, "
                    f"{queued} queued | training {rate:.1f} steps/s, {steps} steps | "
                    f"memory {total / 2**20:.1f} MB (octree {octree / 2**20:.1f} MB) | "
                    f"mesh {vertices} vertices, {faces} faces")

        def log_status(self) -> None:
            try:
                self.get_logger().info(self.status_line())
            except Exception as exc:
                self.warn("status", f"status failed: {type(exc).__name__}: {exc}")

        # ------------------------------------------------------------------ scans
        def _on_cloud(self, msg) -> None:
            if self._closing:
                return
            with self._scan_lock:
                self.received += 1
                try:
                    cloud = read_cloud(msg)
                except Exception as exc:  # CloudError, or an object that is no PointCloud2 at all
                    self.malformed += 1
                    reason = str(exc) if isinstance(exc, CloudError) else f"{type(exc).__name__}: {exc}"
                    self.warn("malformed", f"malformed PointCloud2 skipped ({self.malformed} "
                                           f"malformed so far): {reason}")
                    return
                try:
                    self._register(msg, cloud)
                except Exception as exc:
                    self.odometry_failed += 1
                    self.warn("odometry", f"odometry failed on the scan at {cloud.stamp:.3f} s "
                                          f"(skipped; {self.odometry_failed} failed so far): "
                                          f"{type(exc).__name__}: {exc}")

        def _register(self, msg, cloud) -> None:
            ncfg = self.cfg.node
            if not self._frame_noted:
                self._frame_noted = True
                self.get_logger().info(
                    f"first scan: {len(cloud.xyz)} points in frame '{cloud.frame_id}', per-point "
                    f"times {'present' if cloud.times is not None else 'absent (no deskewing)'}; "
                    f"poses are published as '{ncfg.map_frame}' -> '{ncfg.sensor_frame}'")
            pose, world = self.mapper.register(cloud.xyz, cloud.times, cloud.stamp)
            if not np.isfinite(pose).all():
                raise ValueError("the estimated pose is not finite")
            # The pose's time is the one the mapper recorded for it; when that is the header
            # stamp, it is copied exactly rather than through float seconds.
            seconds = self.mapper.poses[-1][0]
            stamp = (Time(sec=msg.header.stamp.sec, nanosec=msg.header.stamp.nanosec)
                     if seconds == cloud.stamp else seconds_to_time(seconds))
            self._last_stamp = stamp
            odometry = matrix_to_odometry(pose, seconds, ncfg.map_frame, ncfg.sensor_frame)
            odometry.header.stamp = stamp
            self.odometry_pub.publish(odometry)
            append_to_path(self.path, pose, seconds)
            self.path.poses[-1].header.stamp = stamp
            self.path.header.stamp = stamp
            self.path_pub.publish(self.path)
            if len(world) == 0:
                raise ValueError("no point within the odometry range")
            if self.queue.put((world, pose[:3, 3].copy())):
                self.warn("dropped", f"training is behind: dropped the oldest queued scan "
                                     f"({self.queue.dropped} dropped so far)")

        # ------------------------------------------------------------------ mesh
        def _on_mesh_timer(self) -> None:
            if self._closing or not self._mesh_lock.acquire(blocking=False):
                return  # the previous meshing still runs: skip this tick
            try:
                self.publish_mesh()
            except Exception as exc:
                self.warn("mesh", f"meshing failed: {type(exc).__name__}: {exc}")
            finally:
                self._mesh_lock.release()

        def publish_mesh(self) -> None:
            """Re-mesh around the sensor and publish the markers, if the field changed."""
            trainer = self.mapper.trainer
            steps = trainer.stats.steps
            if not self.mapped() or steps == self._meshed_at_steps:
                return
            started = time.monotonic()
            mesh = self.mapper.local_mesh()
            stamp = time_to_seconds(self._last_stamp) if self._last_stamp is not None else 0.0
            markers, self._marker_ids = mesh_to_markers(
                mesh.vertices, mesh.faces, self.cfg.node.map_frame, stamp,
                self.cfg.node.marker_max_triangles, self._marker_ids)
            if markers.markers:
                self.mesh_pub.publish(markers)
            self.mesh_size = (len(mesh.vertices), len(mesh.faces))
            self._meshed_at_steps = steps
            self.get_logger().debug(f"mesh: {len(mesh.vertices)} vertices, {len(mesh.faces)} "
                                    f"faces in {len(markers.markers)} markers, "
                                    f"{time.monotonic() - started:.2f} s")

        # ------------------------------------------------------------------ files
        def mapped(self) -> bool:
            return self.worker.trained > 0 or self.restored

        def save_mesh(self) -> Path:
            if not self.mapped():
                raise NothingMapped("nothing mapped yet (no scan has been integrated)")
            path = self.output_dir / "mesh.ply"
            with self._save_lock:
                mesh = self.mapper.save_mesh(path)
            self.get_logger().info(f"wrote {path} ({len(mesh.vertices)} vertices, "
                                   f"{len(mesh.faces)} faces)")
            return path

        def save_poses(self) -> Path:
            path = self.output_dir / "poses.txt"
            with self._save_lock:
                self.mapper.save_poses(path)
            self.get_logger().info(f"wrote {path} ({len(self.mapper.poses)} poses)")
            return path

        def save_map(self) -> tuple[Path, Path]:
            if not self.mapped():
                raise NothingMapped("nothing mapped yet (no scan has been integrated)")
            path = self.output_dir / "map.pt"
            with self._save_lock:
                self.mapper.save_checkpoint(path)
            self.get_logger().info(f"wrote {path}")
            return path, self.save_poses()

        def _answer(self, response, action):
            try:
                response.message = action()
                response.success = True
            except NothingMapped as exc:
                response.success, response.message = False, str(exc)
            except Exception as exc:
                response.success = False
                response.message = f"{type(exc).__name__}: {exc}"
                self.get_logger().error(f"save failed: {response.message}")
            return response

        def _on_save_mesh(self, request, response):
            return self._answer(response, lambda: str(self.save_mesh()))

        def _on_save_map(self, request, response):
            def action():
                checkpoint, poses = self.save_map()
                return f"{checkpoint} (poses: {poses})"
            return self._answer(response, action)

        # ------------------------------------------------------------------ shutdown
        def final_steps(self) -> None:
            """``trainer.final_steps`` replay-only steps, learning rate decayed (Trainer.consolidate),
            before the shutdown save. A signal (KeyboardInterrupt) or an error ends them early; the
            field as it is then gets saved."""
            steps = self.cfg.trainer.final_steps
            if steps <= 0 or self.worker.trained == 0:
                return
            log, started = self.get_logger(), time.monotonic()
            log.info(f"final steps: {steps} over the whole map before saving "
                     "(a second signal skips the rest)")
            progress = Throttle(self.cfg.node.status_period)
            progress.admit("final steps")  # the line above is the first of the period
            done = 0

            def logged(steps_range):
                nonlocal done
                for i in steps_range:
                    if progress.admit("final steps")[0]:
                        log.info(f"final steps: {done}/{steps}")
                    yield i
                    done = i + 1  # consolidate has taken step i when it asks for the next

            try:
                losses = self.mapper.trainer.consolidate(progress=logged)
                log.info(f"final steps: {steps} in {time.monotonic() - started:.1f} s, "
                         f"loss {losses.get('total', float('nan')):.4f}")
            except KeyboardInterrupt:
                log.warning(f"final steps interrupted after {done}/{steps}: saving the field as it is")
            except Exception as exc:
                log.error(f"final steps failed after {done}/{steps} ({type(exc).__name__}: {exc}): "
                          "saving the field as it is")

        def close(self) -> int:
            """Stop taking work, integrate what is queued, do the final save. Returns the exit
            status (0, or 1 when the final save failed)."""
            self._closing = True
            for lock in (self._scan_lock, self._mesh_lock, self._save_lock):
                with lock:  # wait for a callback still running
                    pass
            queued = len(self.queue)
            if queued:
                self.get_logger().info(f"integrating the {queued} queued scans before exit")
            self.worker.finish()
            self.log_status()
            if not self.cfg.node.save_on_shutdown:
                return 0
            if not self.mapped():
                self.get_logger().info("nothing mapped: no files written")
                return 0
            self.final_steps()
            try:
                self.save_mesh()
                self.save_poses()
            except Exception as exc:
                self.get_logger().error(f"final save failed: {type(exc).__name__}: {exc}")
                return 1
            return 0

    return MapperNode


# ---------------------------------------------------------------------------------- entry point


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=NODE_NAME, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Online LiDAR mapping node: registers each PointCloud2 scan with KISS-ICP, "
                    "trains a neural signed-distance field on it, and publishes odometry, the "
                    "path and the (refined) mesh as RViz markers. Settings are ROS parameters.",
        epilog=(
            "ROS usage:\n"
            f"  {ROS_USAGE}\n\n"
            "Topics: subscribes points (PointCloud2, remappable); publishes ~/odometry, ~/path,\n"
            "~/mesh (MarkerArray). Services (std_srvs/Trigger): ~/save_mesh -> OUTPUT_DIR/mesh.ply,\n"
            "~/save_map -> OUTPUT_DIR/map.pt and poses.txt. SIGINT/SIGTERM save mesh.ply and\n"
            "poses.txt (node.save_on_shutdown) and exit 0.\n\n"
            "Parameters (name = default  # meaning):\n" + describe()))
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``mapper`` executable (``argv`` without the program name)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    try:
        from rclpy.utilities import remove_ros_args
        own_args = remove_ros_args([NODE_NAME, *argv])[1:]
    except ImportError:  # no ROS libraries: --help still works
        own_args = argv[:argv.index("--ros-args")] if "--ros-args" in argv else argv
    except Exception as exc:  # malformed --ros-args
        print(f"{NODE_NAME}: bad ROS arguments: {exc}", file=sys.stderr)
        return 2
    parser.parse_args(own_args)  # --help prints and exits 0 here, before ROS starts

    stop = threading.Event()

    def on_signal(signum, frame):
        if stop.is_set():  # a second signal: give up the final save
            raise KeyboardInterrupt
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    import rclpy
    import rclpy.logging
    import torch  # noqa: F401  (loaded before any ROS thread runs)
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    try:
        rclpy.init(args=[NODE_NAME, *argv], signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:
        print(f"{NODE_NAME}: cannot start ROS: {exc}", file=sys.stderr)
        return 1
    logger = rclpy.logging.get_logger(NODE_NAME)
    node = None
    try:
        try:
            node = _make_node_class()()
        except ConfigError as exc:
            logger.error(f"bad setting: {exc}")
            return 2
        except ValueError as exc:  # unreadable node.map_file
            logger.error(str(exc))
            return 1
        executor = MultiThreadedExecutor(num_threads=EXECUTOR_THREADS)
        executor.add_node(node)
        warn_throttle = Throttle()
        while not stop.is_set() and rclpy.ok():
            try:
                executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
            except (ExternalShutdownException, KeyboardInterrupt):
                break
            except Exception as exc:  # callbacks catch their own errors; this is a last guard
                if warn_throttle.admit("spin")[0]:
                    logger.error(f"executor: {type(exc).__name__}: {exc}")
        node.get_logger().info("shutting down")
        executor.shutdown(timeout_sec=0)
        return node.close()
    except KeyboardInterrupt:
        logger.warning("interrupted again: exiting without the final save")
        return 130
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())

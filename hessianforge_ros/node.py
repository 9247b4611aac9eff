"""The ``mapper`` ROS 2 node: PointCloud2 scans in; odometry, path and mesh markers out.

A thin shell around :class:`hessianforge_ros.mapper.Mapper` (training, meshing, files) and a
:class:`hessianforge_ros.front_end_process.FrontEndProcess` (odometry and each scan's map update, in a process
of its own); all the mapping happens there. ``tools/mapper.py`` is the executable's entry point.

Topics (``~`` is the node name, ``/mapper`` by default):

* subscribes ``node.input_topic`` (default ``points``, relative, so ``-r points:=/x`` works),
  sensor_msgs/PointCloud2, sensor-data QoS (best effort; reliable publishers match it too);
* publishes ``~/odometry`` (nav_msgs/Odometry, one per scan, frame ``node.odom_frame``, child
  the base frame: ``node.base_frame``, or the cloud's own; twist from the pose before, covariances
  from ``node.position_covariance`` and ``node.orientation_covariance``), the same pose as
  ``odom -> base`` on /tf with the static ``map -> odom`` (identity) and ``base -> sensor``
  (``node.base_to_sensor``, when they differ) on /tf_static (``tf_output.TfOutput``; frames in
  ``frames.Frames``), ``~/path`` (nav_msgs/Path in ``node.map_frame``, its poses
  ``node.path_spacing`` apart, at most once every ``node.path_period`` s)
  and ``~/mesh`` (visualization_msgs/MarkerArray of TRIANGLE_LIST markers, one per tile of the
  map, ``tiles.MeshTiles``: each update holds only the tiles that changed and DELETEs for those
  gone, a new subscriber gets the whole mesh once). Path and mesh are transient-local.

Services (std_srvs/Trigger): ``~/save_mesh`` writes ``node.output_dir``/mesh.ply (whole map at full
resolution, refined, written atomically) and answers with its path; ``~/save_map`` writes the
checkpoint map.pt and poses.txt there (continue later with ``node.map_file``). Files are in the
map's own frame, the sensor's at the first scan (``frames``). Both answer
``success=false`` with the reason when nothing is mapped yet, the field has no surface yet
(``~/save_mesh``: an earlier mesh.ply is kept) or writing fails.

Every scan is ingested. The scan callback only decodes the cloud and hands it to the front-end
process; it never waits. A results thread publishes each pose as soon as the front end has it and
queues each scan's update for the training thread, which writes it into the map between steps.
The node subscribes once the front-end process has started. When the front end falls behind the
sensor, the next scans are thinned (``workers.Pacer``: a share of their hits is walked, never
less than ``node.min_share``, and as many rays drawn), not dropped; only a scan arriving with
``node.max_in_flight`` still in the front end is dropped, and so is the oldest update queued for
training when 4 x ``node.max_in_flight`` wait there (memory stays bounded when applying lags). The training thread steps on the replay buffer continuously while scans
come, then until it has run ``trainer.steps_per_scan`` steps per scan ingested; while no scan comes
it then settles the map with ``trainer.final_steps`` final steps (replay only, learning rate
decayed, as ``map`` ends; a scan ends them), then rests. The
meshing thread (``workers.MeshWorker``, every ``node.mesh_period`` s, at training's priority and
at most a quarter of the time) re-meshes around the sensor when the field changed and someone
subscribes to ``~/mesh``; otherwise it does nothing, and the CPU learns.

Bad input never stops the node: a malformed PointCloud2 (missing fields, inconsistent sizes,
truncated data, no valid point) is counted and skipped with a throttled warning naming the
problem; odometry or training errors are counted and logged the same way.

Every ``node.status_period`` seconds one status line is logged::

    status: scans 97 received, 96 ingested (12 thinned), 0 dropped, 0 malformed, 0 failed, 1 in flight | front end 78 ms a scan, share 0.84 | training 12.1 steps/s, 1170 steps | memory 210.3 MB (octree 41.2 MB; regions 9 in it, 0 on disk) | mesh 25651 vertices, 35391 faces (0.8 s a local mesh)

``received`` counts every PointCloud2 that arrived, so received = ingested + dropped + malformed +
failed + in flight. ``failed`` are odometry failures, scans with no point in the odometry range,
and failures to write an update into the map.

SIGINT / SIGTERM end the spin loop; within ``node.shutdown_timeout`` seconds the scans still in
the front end are ingested, the final steps not yet taken since the last scan settle the
field (on every core; progress logged every ``node.status_period``; they end in time for the save,
whose length is estimated by meshing a sample of the map), then (with ``node.save_on_shutdown``
and something mapped) mesh.ply and poses.txt are written once and the process exits with status 0
(map.pt instead of mesh.ply when the mesh would not fit the timeout, ``node.shutdown_save``, or
when the field has no surface yet). A second
signal cuts the final steps short; at any other time of the closing it is held back, so the save
always happens (only SIGKILL stops it; files are written atomically: the old ones stay whole). Exit
status 1 means a runtime failure (unreadable ``node.map_file``, the final save failed), 2 a bad
setting or argument.
"""
from __future__ import annotations

import itertools
import threading
import time
from pathlib import Path

from builtin_interfaces.msg import Time
from nav_msgs.msg import Odometry, Path as PathMsg
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from msg_adapters.mesh_markers import height_range, tiles_to_markers
from msg_adapters.point_cloud2 import CloudError, read_cloud
from msg_adapters.poses import (append_to_path, body_velocity, matrix_to_odometry, seconds_to_time,
                                time_to_seconds)

from .config import ConfigError, MapperConfig, check_setting, config_from_flat, setting_specs, to_flat
from .device import pick_device
from .front_end_process import Failure, FrontEndProcess, PoseResult, UpdateResult
from .mapper import Mapper
from .node_files import MapFiles
from .node_parameters import descriptor, is_ros_parameter
from .profiles import PROFILES, resolve_profile
from .runtime import keep_freed_memory
from .tf_output import NO_TF, TfOutput
from .tiles import MeshTiles
from .workers import MeshWorker, Pacer, Throttle, TrainingWorker

NODE_NAME = "mapper"
FRONT_END_START_S = 120.0  # seconds the front-end process may take to start
HEIGHT_SAMPLES = 100_000  # mesh vertices the height colours' span is taken from
RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


class MapperNode(MapFiles, Node):
    def __init__(self, cli_args: list[str] | None = None):
        super().__init__(NODE_NAME, cli_args=cli_args)
        self.cfg, self.profile = self._read_settings()  # raises ConfigError
        ncfg = self.cfg.node
        keep_freed_memory()
        self.output_dir = Path(ncfg.output_dir).expanduser().resolve()
        self.front = FrontEndProcess(self.cfg)
        try:
            self.restored = bool(ncfg.map_file)
            if self.restored:
                self.mapper = Mapper.from_checkpoint(ncfg.map_file, self.cfg, False, self.front)  # ValueError
                self.get_logger().info(f"continuing the map of {ncfg.map_file} "
                                       f"({len(self.mapper.poses)} poses)")
            else:
                self.mapper = Mapper(self.cfg, use_odometry=False, front=self.front)
        except BaseException:
            self.front.close()
            raise

        self.received = self.malformed = self.dropped = self.ingested = self.thinned = 0
        self.failed = 0
        self.front_seconds = 0.0  # the front end's time per scan (moving average)
        self.mesh_size = (0, 0)
        self._ids = itertools.count()
        self._stamps: dict[int, tuple[Time, float]] = {}  # scan id -> (header stamp, seconds)
        self.tiles = MeshTiles.for_mesher(self.cfg.node.mesh_resolution or self.cfg.mesher.resolution)
        self._heights = (0.0, 1.0)  # the span of the mesh's height colours (m)
        self._subscribers = 0  # to ~/mesh at the latest meshing
        self._meshed_at_steps = -1
        self._last_stamp = None  # builtin_interfaces/Time of the latest pose
        self._previous_pose = None  # (s, (4,4) T_odom_base) of the pose before, for the twist
        self._closing = False
        self._in_final_steps = False
        self.signals_held = 0  # stop signals while closing outside the final steps
        self._throttle = Throttle()
        self._swap_errors_seen = 0  # region swap failures already warned of
        self._scan_lock = threading.Lock()
        self._save_lock = threading.Lock()
        self.pacer = Pacer(min_share=ncfg.min_share)
        self.training = TrainingWorker(self.mapper, self.cfg.trainer.steps_per_scan,
                                       self._on_training_error, self._on_applied,
                                       max_pending=4 * ncfg.max_in_flight,
                                       final_steps=self.cfg.trainer.final_steps)

        try:
            self.tf = TfOutput(self, ncfg)
        except ValueError as exc:
            self.front.close()
            raise ConfigError(f"node frames: {exc}") from None
        self.path = PathMsg()
        self.path.header.frame_id = ncfg.map_frame  # map -> odom is the identity
        for stamp, pose in self.mapper.poses:  # a restored map keeps its trajectory
            append_to_path(self.path, self.tf.frames.base_pose(pose), stamp, ncfg.path_spacing)
        self._path_published = -float("inf")  # time.monotonic() of the last ~/path

        self.odometry_pub = self.create_publisher(Odometry, "~/odometry", RELIABLE)
        self.path_pub = self.create_publisher(PathMsg, "~/path", LATCHED)
        self.mesh_pub = self.create_publisher(MarkerArray, "~/mesh", LATCHED)
        if self.path.poses:
            self.path.header.stamp = self.path.poses[-1].header.stamp
            self.path_pub.publish(self.path)
        # subscribe once the front end can take scans: those of its first seconds (starting,
        # compiling its kernels) piled up and were dropped
        if not self.front.ready.wait(FRONT_END_START_S) or not self.front.alive:
            self.front.close()
            raise RuntimeError(f"the front-end process did not start within {FRONT_END_START_S:.0f} s")
        self.create_subscription(PointCloud2, ncfg.input_topic, self._on_cloud, qos_profile_sensor_data,
                                 callback_group=MutuallyExclusiveCallbackGroup())
        self.create_timer(ncfg.status_period, self.log_status, callback_group=MutuallyExclusiveCallbackGroup())
        services = MutuallyExclusiveCallbackGroup()
        self.create_service(Trigger, "~/save_mesh", self._on_save_mesh, callback_group=services)
        self.create_service(Trigger, "~/save_map", self._on_save_map, callback_group=services)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.results = threading.Thread(target=self._consume, name="front end results", daemon=True)
        self.results.start()
        self.training.start()
        self.meshing = MeshWorker(self._mesh_if_watched, ncfg.mesh_period,
                                  lambda exc: self.warn("mesh", f"meshing failed: {type(exc).__name__}: {exc}"))
        self.meshing.start()
        t = self.cfg.trainer
        self.get_logger().info(
            f"mapping {self.resolve_topic_name(ncfg.input_topic)} -> "
            f"{self.get_fully_qualified_name()}/{{odometry,path,mesh}}; odometry in '{ncfg.odom_frame}', "
            f"mesh and path in '{ncfg.map_frame}'; "
            f"device {self.mapper.device}, profile '{self.profile}' (decoder {self.cfg.decoder.hidden_dim} "
            f"wide, batch {t.batch_size}, {self.cfg.sampling.rays_per_scan} rays a scan; any setting "
            f"can be overridden: mapper --help); files to {self.output_dir}")
        self.get_logger().info(self.tf.describe())
        self.get_logger().info(
            "a 10 Hz LiDAR sends ~20 MB/s of PointCloud2: run with a transport that carries it "
            "(the project's params/fastdds.xml: shared memory for large messages; a stock DDS "
            "setup lost a quarter of the clouds in tests)")

    # ------------------------------------------------------------------ settings
    def _read_settings(self) -> tuple[MapperConfig, str]:
        """Declare every setting with its description, type and range (default: the device
        profile's, else MapperConfig's; read-only unless it can act at once), the params file's
        values checked first; read all back. Returns the settings and the profile's name."""
        specs = setting_specs()
        overrides = self._parameter_overrides  # rclpy's: the params file's and -p values
        for name in overrides:
            if not is_ros_parameter(name) and name not in specs:
                check_setting(name, None)  # raises ConfigError naming the unknown key
        for name in specs.keys() & overrides.keys():  # converted (an integer for a float) to fit its type
            overrides[name] = Parameter(name, value=check_setting(name, overrides[name].value))
        self.declare_parameter("node.profile", "auto", descriptor("node.profile", specs["node.profile"]))
        wanted = self.get_parameter("node.profile").value
        device = overrides["trainer.device"].value if "trainer.device" in overrides else "auto"
        profile = resolve_profile(wanted, pick_device(device).type == "cuda")
        defaults = {**to_flat(MapperConfig()), **PROFILES[profile]}
        for key, default in defaults.items():
            if key != "node.profile":
                self.declare_parameter(key, check_setting(key, default), descriptor(key, specs[key]))
        return config_from_flat({key: self.get_parameter(key).value for key in defaults}), profile

    def _on_set_parameters(self, params):
        """``ros2 param set`` of a setting that acts at once (LIVE_SETTINGS): checked, then applied;
        the others are read-only (rclpy refuses them before this is called)."""
        checked = {}
        for p in params:
            if is_ros_parameter(p.name):
                continue
            try:
                checked[p.name] = check_setting(p.name, p.value)
            except ConfigError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            if p.name == "node.publish_tf" and checked[p.name] and not self.tf.available:
                return SetParametersResult(successful=False, reason=NO_TF)
        for key, value in checked.items():
            section, _, name = key.partition(".")
            setattr(getattr(self.cfg, section), name, value)
            apply = {"node.mesh_period": lambda v: setattr(self.meshing, "period", v),
                     "node.min_share": lambda v: setattr(self.pacer, "min_share", v),
                     "trainer.steps_per_scan": lambda v: setattr(self.training, "steps_per_scan", v),
                     "trainer.final_steps": lambda v: setattr(self.training, "final_steps", v)}.get(key)
            if apply is not None:
                apply(value)
            self.get_logger().info(f"{key} set to {value!r}")
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ logging
    def warn(self, kind: str, text: str) -> None:
        """A warning, at most one per kind every WARN_PERIOD_S (the rest are counted)."""
        emit, held = self._throttle.admit(kind)
        if emit:
            more = f" ({held} similar warnings suppressed)" if held else ""
            self.get_logger().warning(text + more)

    def _on_training_error(self, exc: Exception) -> None:
        self.warn("training", f"a training step or a scan's update failed: {type(exc).__name__}: {exc}")

    def status_line(self) -> str:
        memory = self.mapper.memory()
        regions = self.mapper.regions()
        stats = self.mapper.stats
        vertices, faces = self.mesh_size
        return (f"status: scans {self.received} received, {self.ingested} ingested ({self.thinned} "
                f"thinned), {self.dropped + self.training.discarded} dropped, {self.malformed} malformed, {self.failed} failed, "
                f"{self.front.in_flight + self.training.pending} in flight | front end {1e3 * self.front_seconds:.0f} ms a scan, "
                f"share {self.pacer.share:.2f} | training {stats.steps_per_second():.1f} steps/s, "
                f"{stats.steps} steps | memory {sum(memory.values()) / 2**20:.1f} MB (octree "
                f"{memory['octree'] / 2**20:.1f} MB; regions {regions['regions_resident']} in it, "
                f"{regions['regions_swapped']} on disk) | mesh {vertices} vertices, {faces} faces "
                f"({self.meshing.last_seconds:.1f} s a local mesh)")

    def log_status(self) -> None:
        try:
            self.get_logger().info(self.status_line())
            submaps = self.mapper.submaps
            if submaps.errors > self._swap_errors_seen:
                self._swap_errors_seen = submaps.errors
                self.warn("regions", f"{submaps.errors} region swap(s) failed; the last: {submaps.last_error}")
        except Exception as exc:
            self.warn("status", f"status failed: {type(exc).__name__}: {exc}")

    # ------------------------------------------------------------------ scans
    def _on_cloud(self, msg) -> None:
        """Decode, then hand to the front end; never waits for it."""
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
            first = not self.tf.sensor_known
            try:
                mismatch = self.tf.sensor_seen(cloud.frame_id)
            except ValueError as exc:
                self.malformed += 1
                self.warn("malformed", f"PointCloud2 skipped ({self.malformed} malformed so far): {exc}")
                return
            if mismatch:
                self.warn("frame", mismatch)
            if first:
                f = self.tf.frames
                self.get_logger().info(
                    f"first scan: {len(cloud.xyz)} points in frame '{f.sensor}', per-point "
                    f"times {'present' if cloud.times is not None else 'absent (no deskewing)'}; "
                    f"poses are published as '{f.odom}' -> '{f.base}'"
                    + (f", the sensor mounted at {list(self.cfg.node.base_to_sensor)} on it" if f.has_mount else ""))
            in_flight = self.front.in_flight
            if in_flight >= self.cfg.node.max_in_flight:
                self.dropped += 1
                self.warn("dropped", f"the front end holds {in_flight} scans: dropped this one "
                                     f"({self.dropped} dropped so far)")
                return
            share = self.pacer.arrived(in_flight)
            scan_id = next(self._ids)
            self._stamps[scan_id] = (Time(sec=msg.header.stamp.sec, nanosec=msg.header.stamp.nanosec),
                                     cloud.stamp)
            try:
                self.front.submit(scan_id, cloud.xyz, cloud.times, cloud.stamp, share)
            except Exception as exc:
                self._stamps.pop(scan_id, None)
                self.failed += 1
                self.warn("front", f"the front end took no scan: {type(exc).__name__}: {exc}")

    def _consume(self) -> None:
        """The results thread: poses are published, updates written into the map, in scan order."""
        while True:
            item = self.front.results.get()
            if item is None:  # the front-end process ended
                if not self._closing:
                    self.get_logger().error("the front-end process ended: no further scans are mapped")
                return
            try:
                if isinstance(item, PoseResult):
                    self._publish_pose(item)
                elif isinstance(item, UpdateResult):
                    self._stamps.pop(item.scan_id, None)
                    busy = sum(item.update.seconds.values())
                    self.front_seconds = busy if self.front_seconds == 0 else 0.9 * self.front_seconds + 0.1 * busy
                    self.pacer.finished(busy)
                    if not self.training.add(item.update):
                        self.warn("discarded", f"training is {self.training.pending} scans behind: the "
                                               f"oldest queued scan was discarded ({self.training.discarded} "
                                               "so far, counted as dropped)")
                elif isinstance(item, Failure):
                    self._stamps.pop(item.scan_id, None)
                    self.failed += 1
                    self.warn("odometry", f"a scan failed in the front end (skipped; {self.failed} "
                                          f"failed so far): {item.reason}")
            except Exception as exc:
                self.failed += 1
                self.warn("apply", f"a scan could not be mapped: {type(exc).__name__}: {exc}")

    def _on_applied(self, update) -> None:
        """A scan's update is in the map (the training thread)."""
        self.ingested += 1
        if update.share < 1.0:
            self.thinned += 1
            self.warn("thinned", f"the front end is behind the sensor: scans are thinned to "
                                 f"{update.share:.0%} of their rays ({self.thinned} so far)")

    def _publish_pose(self, result: PoseResult) -> None:
        ncfg = self.cfg.node
        header, stamp_s = self._stamps.get(result.scan_id, (None, None))
        self.mapper.record_pose(result.pose_time, result.pose)
        # The pose's time is the one the front end gave it; when that is the header stamp, it is
        # copied exactly rather than through float seconds.
        stamp = header if header is not None and result.pose_time == stamp_s else seconds_to_time(result.pose_time)
        self._last_stamp = stamp
        frames = self.tf.frames
        base = frames.base_pose(result.pose)
        variances = [ncfg.position_covariance] * 3 + [ncfg.orientation_covariance] * 3
        linear = angular = twist_variances = None
        if self._previous_pose is not None and result.pose_time > self._previous_pose[0]:
            seconds = result.pose_time - self._previous_pose[0]
            linear, angular = body_velocity(self._previous_pose[1], base, seconds)
            twist_variances = [2.0 * v / seconds**2 for v in variances]  # a difference of two poses
        self._previous_pose = (result.pose_time, base)
        odometry = matrix_to_odometry(base, result.pose_time, frames.odom, frames.base,
                                      linear, angular, variances, twist_variances)
        odometry.header.stamp = stamp
        self.odometry_pub.publish(odometry)
        self.tf.publish_pose(base, stamp)
        if append_to_path(self.path, base, result.pose_time, ncfg.path_spacing):
            self.path.poses[-1].header.stamp = stamp
        self.path.header.stamp = stamp
        now = time.monotonic()
        if now - self._path_published >= ncfg.path_period:  # its size grows with the drive
            self._path_published = now
            self.path_pub.publish(self.path)

    # ------------------------------------------------------------------ mesh
    def _mesh_if_watched(self) -> None:
        """The meshing thread's work: a mesh only while someone subscribes to it; the whole mesh
        once more when a subscriber joined (a late one holds only the last update's tiles)."""
        subscribers = 0 if self._closing else self.mesh_pub.get_subscription_count()
        if subscribers > 0:
            self.publish_mesh(whole=subscribers > self._subscribers)
        self._subscribers = subscribers

    def publish_mesh(self, whole: bool = False) -> None:
        """Re-mesh around the sensor if the field changed and publish the tiles that changed (and
        removals); ``whole``: every tile of the mesh."""
        if not self.mapped():
            return
        steps = self.mapper.stats.steps
        changed, removed = {}, set()
        if steps != self._meshed_at_steps:
            blocks, gone = self.mapper.local_mesh(resolution=self.cfg.node.mesh_resolution)
            changed, removed = self.tiles.update(blocks, gone)
            self._heights = height_range(self.tf.frames.to_odom(self.tiles.sample_vertices(HEIGHT_SAMPLES)))
            self.mesh_size = self.tiles.size()
            self._meshed_at_steps = steps
        if whole:
            changed = self.tiles.current
        if not changed and not removed:
            return
        stamp = time_to_seconds(self._last_stamp) if self._last_stamp is not None else 0.0
        to_odom = self.tf.frames.to_odom  # the map's frame is the sensor's at the first scan
        changed = {tile: (to_odom(vertices), faces) for tile, (vertices, faces) in changed.items()}
        self.mesh_pub.publish(tiles_to_markers(changed, removed, self.cfg.node.map_frame, stamp,
                                               self._heights))

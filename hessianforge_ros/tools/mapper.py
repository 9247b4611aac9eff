"""``mapper``: the executable of the ROS 2 node (``ros2 run hessianforge_ros mapper``).

Parses its own arguments first, so that ``--help`` (every setting with its default and meaning)
works without ROS; then starts ROS, the node (:mod:`hessianforge_ros.node`) and a multi-threaded
executor, and on SIGINT / SIGTERM closes the node (which saves the map) and exits.
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading

from ..config import ConfigError, describe
from ..workers import Throttle

NODE_NAME = "mapper"
ROS_USAGE = ("ros2 run hessianforge_ros mapper --ros-args --params-file params/kitti.yaml "
             "-r points:=/velodyne_points")
EXECUTOR_THREADS = 4  # scan callback, mesh timer, status timer, services
SPIN_TIMEOUT_S = 0.25  # the spin loop checks for a shutdown signal this often


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=NODE_NAME, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Online LiDAR mapping node: registers each PointCloud2 scan with KISS-ICP, "
                    "trains a neural signed-distance field on every scan, and publishes odometry, "
                    "the path and the (refined) mesh as RViz markers. Settings are ROS parameters; "
                    "without a params file the node sizes them for its device (node.profile).",
        epilog=(
            "ROS usage:\n"
            f"  {ROS_USAGE}\n\n"
            "Topics: subscribes points (PointCloud2, remappable); publishes ~/odometry (odom ->\n"
            "base), /tf (odom -> base), /tf_static (map -> odom, base -> sensor), ~/path and ~/mesh\n"
            "(MarkerArray, while subscribed) in map. Services (std_srvs/Trigger): ~/save_mesh ->\n"
            "OUTPUT_DIR/mesh.ply, ~/save_map -> OUTPUT_DIR/map.pt and poses.txt. SIGINT/SIGTERM save\n"
            "mesh.ply and poses.txt (node.save_on_shutdown) and exit 0.\n\n"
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
    node = None

    def on_signal(signum, frame):
        if not stop.is_set():
            stop.set()
        elif node is not None and node.holds_signals():  # closing: the save comes first
            node.signals_held += 1
        else:  # a second signal: give up the final steps (or a start-up)
            raise KeyboardInterrupt

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    # hand the interpreter lock over every millisecond (default 5): the scan callback, the results
    # thread and the services wait less for the training thread between two of its operations
    sys.setswitchinterval(0.001)
    import rclpy
    import rclpy.logging
    import torch  # noqa: F401  (loaded before any ROS thread runs)
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from ..node import MapperNode

    try:
        rclpy.init(args=[NODE_NAME, *argv], signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:
        print(f"{NODE_NAME}: cannot start ROS: {exc}", file=sys.stderr)
        return 1
    logger = rclpy.logging.get_logger(NODE_NAME)
    try:
        try:
            node = MapperNode()
        except ConfigError as exc:
            logger.error(f"bad setting: {exc}")
            return 2
        except (ValueError, RuntimeError) as exc:  # unreadable node.map_file, no front end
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
            node.front.close(1.0)
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())

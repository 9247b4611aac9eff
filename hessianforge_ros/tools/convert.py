"""Convert LiDAR datasets into ROS 2 bags (rosbag2): KITTI odometry sequences and ROS 1 bags.

    convert kitti SEQ_DIR --out BAG [--topic /points] [--frame-id lidar] [--storage mcap|sqlite3]
    convert ros1 IN.bag [IN2.bag ...] --out BAG [--topics /a /b] [--storage mcap|sqlite3]

The bag layout and stamp convention are those of :mod:`hessianforge_ros.datasets.rosbag`. The bag
is built under a temporary name and appears at ``--out`` only when complete. Errors print one
line naming the file at fault and exit with status 2.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hessianforge_ros.datasets.rosbag import STORAGES, convert_ros1, write_kitti_bag


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="convert",
        description="Convert a LiDAR dataset into a ROS 2 bag (rosbag2, ROS 2 Jazzy message types).")
    commands = parser.add_subparsers(dest="command", required=True, metavar="{kitti,ros1}")

    kitti = commands.add_parser(
        "kitti", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        help="KITTI odometry sequence folder -> bag of PointCloud2 (+ ground-truth Odometry)",
        description="Write a KITTI odometry sequence folder (velodyne/, times.txt, optional "
                    "velodyne_times/, poses.txt, calib.txt; .ply / .pcd scans in velodyne/, ply/ or "
                    "pcd/ also do) as a bag: one sensor_msgs/PointCloud2 "
                    "per scan (x y z intensity [time], float32) stamped with the times.txt value "
                    "in seconds (no epoch added), and, when poses.txt exists, the ground-truth "
                    "LiDAR poses as nav_msgs/Odometry at the same stamps.")
    kitti.add_argument("seq_dir", type=Path, metavar="SEQ_DIR", help="the sequence folder")
    kitti.add_argument("--topic", default="/points", help="PointCloud2 topic")
    kitti.add_argument("--frame-id", default="lidar",
                       help="frame of the clouds (and child frame of the odometry)")
    kitti.add_argument("--odom-topic", default="/ground_truth", help="ground-truth Odometry topic")
    kitti.add_argument("--map-frame", default="map", help="parent frame of the odometry")

    ros1 = commands.add_parser(
        "ros1", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        help="ROS 1 bag(s) -> ROS 2 bag (e.g. Newer College's Ouster recordings)",
        description="Convert one ROS 1 bag, or the parts of one recording, into a single ROS 2 "
                    "bag: message types are mapped onto their ROS 2 Jazzy definitions (headers "
                    "lose seq), record times and contents are kept.")
    ros1.add_argument("in_bags", type=Path, nargs="+", metavar="IN.bag", help="ROS 1 bag file(s)")
    ros1.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics (default: all)")

    for sub in (kitti, ros1):
        sub.add_argument("--out", type=Path, required=True, metavar="BAG",
                         help="bag folder to create")
        sub.add_argument("--storage", choices=list(STORAGES), default="mcap",
                         help="storage format of the bag")
        sub.add_argument("--overwrite", action="store_true",
                         help="replace an existing --out bag (once the new one is complete)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit code."""
    args = _parser().parse_args(argv)
    try:
        if args.command == "kitti":
            count = write_kitti_bag(args.seq_dir, args.out, topic=args.topic,
                                    frame_id=args.frame_id, odom_topic=args.odom_topic,
                                    map_frame=args.map_frame, storage=args.storage,
                                    overwrite=args.overwrite)
            print(f"convert: wrote {count} scans to {args.out}")
        else:
            count = convert_ros1(args.in_bags, args.out, topics=args.topics, storage=args.storage,
                                 overwrite=args.overwrite)
            print(f"convert: wrote {count} messages to {args.out}")
    except (ValueError, OSError) as error:  # BagError and KittiFormatError are ValueErrors
        print(f"convert: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"convert: interrupted; {args.out} left untouched", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())

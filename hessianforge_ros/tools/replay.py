"""Publish the messages of a ROS 2 bag on their topics, with the recorded timing.

    replay BAG [--rate R] [--loop] [--start S] [--duration D] [--remap /a:=/b ...]
               [--topics /a ...] [--wait-for-subscribers [N]] [--qos sensor|reliable]
               [--clock [HZ]]

The stored CDR bytes are published as they are (no decoding), through rclpy publishers of the
message type recorded in the bag, so any type whose ROS 2 package is installed can be replayed.
Message ``k`` goes out ``(t_k - t_0) / R`` seconds of wall time after the first, where ``t`` is
the record time in the bag. SIGINT (Ctrl-C) or SIGTERM stops the replay cleanly between two
messages (the counts printed are exact). ``--clock`` also publishes rosgraph_msgs/Clock on ``/clock``
with the bag's time (``HZ`` times a wall second, default 100, and at every message), so nodes with
``use_sim_time:=true`` follow the bag (with ``--loop`` the clock jumps back at each pass). With ``--qos reliable`` the replay waits at the end, up
to 5 s per topic, until the subscribers have acknowledged the last messages (with Fast DDS' default
heartbeat period that takes up to about 3 s), so that none is lost when the process exits.

Exit status: 0 when done or interrupted, 1 when ``--wait-for-subscribers`` timed out, 2 for a
usage error or an unreadable bag. The DDS environment (``ROS_DOMAIN_ID``, ...) is taken as set.
"""
from __future__ import annotations

import argparse
import importlib
import signal
import sys
import time
from collections import Counter
from pathlib import Path

from tqdm import tqdm

from hessianforge_ros.datasets.rosbag import BagError, bag_info, read_bag

QOS_CHOICES = ("reliable", "sensor")
RELIABLE_DEPTH = 10  # messages kept for retransmission per reliable publisher
ACK_TIMEOUT = 5.0  # s to wait at the end for reliable subscribers to acknowledge everything
POLL_PERIOD = 0.05  # s between subscriber-count checks
CLOCK_HZ = 100.0  # /clock messages a wall second with --clock


def message_class(msgtype: str):
    """The rclpy message class of a bag type name (``sensor_msgs/msg/PointCloud2`` ->
    ``sensor_msgs.msg.PointCloud2``). Raises ValueError when it cannot be imported."""
    parts = msgtype.split("/")
    if len(parts) != 3:
        raise ValueError(f"message type {msgtype!r} is not of the form package/msg/Name")
    package, kind, name = parts
    try:
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ImportError, AttributeError):
        raise ValueError(f"message type {msgtype} is not available here "
                         f"(is the ROS 2 package {package} installed?)") from None


def _clock_publisher(node, qos: str):
    """A function that publishes a bag time (ns) as rosgraph_msgs/Clock on /clock."""
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock

    publisher = node.create_publisher(Clock, "/clock", _qos(qos))

    def publish(stamp_ns: int) -> None:
        publisher.publish(Clock(clock=Time(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)))
    return publish


def _qos(name: str):
    from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                           qos_profile_sensor_data)

    if name == "sensor":
        return qos_profile_sensor_data
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=RELIABLE_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


def _parse_remaps(remaps: list[str], topics: list[str]) -> dict[str, str]:
    """``/a:=/b`` strings -> {bag topic: published topic}; raises ValueError for a bad one."""
    out = {}
    for remap in remaps:
        source, sep, target = remap.partition(":=")
        if not sep or not source or not target:
            raise ValueError(f"--remap {remap!r}: expected FROM:=TO, e.g. /points:=/velodyne_points")
        if source not in topics:
            raise ValueError(f"--remap {remap!r}: {source} is not a replayed topic "
                             f"({', '.join(topics)})")
        out[source] = target
    return out


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="replay", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Publish the messages of a ROS 2 bag (rosbag2 folder, .mcap or .db3) on "
                    "their topics with the recorded timing; prints how many messages went out "
                    "on each topic.")
    parser.add_argument("bag", type=Path, metavar="BAG", help="the bag to replay")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="speed factor: 2 plays twice as fast as recorded")
    parser.add_argument("--loop", action="store_true", help="start over at the end, until stopped")
    parser.add_argument("--start", type=float, default=0.0, metavar="S",
                        help="skip the first S seconds of the bag")
    parser.add_argument("--duration", type=float, metavar="D",
                        help="play only D seconds of bag time from --start (default: to the end)")
    parser.add_argument("--remap", nargs="+", action="extend", default=[], metavar="FROM:=TO",
                        help="publish bag topic FROM on topic TO")
    parser.add_argument("--topics", nargs="+", action="extend", metavar="TOPIC",
                        help="replay only these bag topics (default: all)")
    parser.add_argument("--wait-for-subscribers", type=int, nargs="?", const=1, default=0,
                        metavar="N",
                        help="before starting, wait until every replayed topic has at least N "
                             "subscribers (N defaults to 1 when the flag is given alone)")
    parser.add_argument("--wait-timeout", type=float, default=30.0, metavar="SECONDS",
                        help="how long --wait-for-subscribers waits before giving up")
    parser.add_argument("--clock", type=float, nargs="?", const=CLOCK_HZ, default=0.0, metavar="HZ",
                        help=f"publish /clock with the bag's time, HZ times a second (default "
                             f"{CLOCK_HZ:.0f}) and at every message")
    parser.add_argument("--qos", choices=QOS_CHOICES, default="reliable",
                        help=f"publisher QoS: reliable (keep last {RELIABLE_DEPTH}, volatile) or "
                             "sensor (best effort, keep last 5, as drivers publish)")
    return parser


class _StopRequest:
    """Signal handler that records SIGINT / SIGTERM; the replay checks it between messages, so a
    message is either published and counted or neither."""

    def __init__(self):
        self.requested = False

    def __call__(self, signum, frame):
        self.requested = True

    def sleep_until(self, deadline: float) -> None:
        """Sleep until ``deadline`` (time.monotonic() s) or until a stop is requested."""
        while not self.requested and (remaining := deadline - time.monotonic()) > 0:
            time.sleep(min(remaining, POLL_PERIOD))


def _wait_for_subscribers(publishers: dict, minimum: int, timeout: float,
                          stop: _StopRequest) -> list[str]:
    """Poll until every publisher has ``minimum`` subscribers; returns the topics still short."""
    deadline = time.monotonic() + timeout
    while True:
        short = [f"{p.topic_name} ({p.get_subscription_count()} of {minimum})"
                 for p in publishers.values() if p.get_subscription_count() < minimum]
        if not short or stop.requested or time.monotonic() >= deadline:
            return short
        stop.sleep_until(time.monotonic() + POLL_PERIOD)


def _play(bag: Path, publishers: dict, window: tuple[int | None, int | None], rate: float,
          loop: bool, total: int | None, counts: Counter, stop: _StopRequest, clock=None,
          clock_hz: float = CLOCK_HZ) -> None:
    """Publish the bag's messages with their recorded spacing scaled by 1 / ``rate``; ``clock``
    (called with the bag time in ns): at every message and ``clock_hz`` times a second between."""
    with tqdm(total=total, desc="replay", unit="msg") as bar:
        passes = 0
        while True:
            passes += 1
            if passes > 1:
                bar.reset(total=total)
                bar.set_description(f"replay (pass {passes})")
            wall0 = bag0 = None
            for topic, _, timestamp, raw in read_bag(bag, list(publishers), *window):
                if wall0 is None:
                    wall0, bag0 = time.monotonic(), timestamp
                due = wall0 + (timestamp - bag0) * 1e-9 / rate
                while clock is not None and not stop.requested and time.monotonic() + 1.0 / clock_hz < due:
                    stop.sleep_until(time.monotonic() + 1.0 / clock_hz)
                    # never past the next message's time (a sleep may overrun): /clock never goes back
                    clock(min(timestamp, bag0 + round((time.monotonic() - wall0) * rate * 1e9)))
                stop.sleep_until(due)
                if stop.requested:
                    return
                if clock is not None:
                    clock(timestamp)
                publishers[topic].publish(raw)
                counts[topic] += 1
                bar.update()
            if not loop or wall0 is None:
                return


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit code (see the module docstring)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.rate <= 0 or args.start < 0 or (args.duration is not None and args.duration <= 0):
        parser.error("--rate and --duration must be > 0, --start >= 0")
    if args.wait_for_subscribers < 0 or args.wait_timeout <= 0:
        parser.error("--wait-for-subscribers must be >= 0 and --wait-timeout > 0")
    if args.clock < 0:
        parser.error("--clock must be > 0 (times a second)")
    try:
        info = bag_info(args.bag)
        topics = args.topics or sorted(info.topics)
        unknown = [t for t in topics if t not in info.topics]
        if unknown:
            raise BagError(f"{args.bag}: no topic {', '.join(unknown)} "
                           f"(topics: {', '.join(sorted(info.topics))})")
        remaps = _parse_remaps(args.remap, topics)
        classes = {t: message_class(info.topics[t][0]) for t in topics}
    except ValueError as error:  # BagError is a ValueError
        print(f"replay: {error}", file=sys.stderr)
        return 2

    if args.start == 0 and args.duration is None:
        window, total = (None, None), sum(info.topics[t][1] for t in topics)
    else:
        start_ns = info.start_ns + round(args.start * 1e9)
        window = (start_ns, None if args.duration is None else start_ns + round(args.duration * 1e9))
        total = None

    import rclpy
    from rclpy.context import Context
    from rclpy.duration import Duration
    from rclpy.exceptions import InvalidTopicNameException
    from rclpy.signals import SignalHandlerOptions

    stop = _StopRequest()
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    context, node = Context(), None
    counts: Counter = Counter()
    status = 0
    try:
        rclpy.init(args=[], context=context, signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node("replay", context=context)
        publishers = {t: node.create_publisher(classes[t], remaps.get(t, t), _qos(args.qos))
                      for t in topics}
        if args.wait_for_subscribers:
            short = _wait_for_subscribers(publishers, args.wait_for_subscribers, args.wait_timeout,
                                          stop)
            if short and not stop.requested:
                print(f"replay: no subscribers after {args.wait_timeout} s on: {', '.join(short)}",
                      file=sys.stderr)
                return 1
        clock = _clock_publisher(node, args.qos) if args.clock else None
        _play(args.bag, publishers, window, args.rate, args.loop, total, counts, stop, clock,
              args.clock or CLOCK_HZ)
        if args.qos == "reliable" and not stop.requested:
            for publisher in publishers.values():
                publisher.wait_for_all_acked(Duration(seconds=ACK_TIMEOUT))
    except (BagError, InvalidTopicNameException) as error:
        print(f"replay: {error}", file=sys.stderr)
        status = 2
    finally:
        if node is not None:
            node.destroy_node()
        context.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if stop.requested:
        print("replay: interrupted", file=sys.stderr)
    print(f"replay: published {sum(counts.values())} messages")
    for topic in topics:
        target = remaps.get(topic, topic)
        print(f"  {topic}{f' -> {target}' if target != topic else ''}: {counts[topic]}")
    return status


if __name__ == "__main__":
    sys.exit(main())

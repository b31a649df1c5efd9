"""``bag_player``: republish a recorded bag with its original timing (``ros2 bag play``).

Messages are published raw (the recorded CDR bytes, no deserialization) in
log-time order, spaced by their recorded receive times divided by ``rate``.
Each topic gets a publisher with the QoS its recorded publishers offered
(rosbag2's ``adapt_offer_to_recorded_offers``): reliability and durability of
the offers when they all agree, else rosbag2's default (reliable, volatile).
A transient-local (latched) topic keeps one message per recorded publisher,
so a late subscriber gets what it would have got from the originals.

Service introspection topics (``/_service_event``) are not republished unless
asked for: they describe calls that happened, replaying them would look like
new calls to anyone watching.
"""

from __future__ import annotations

# isort: off
# first, before the heavy imports: a stop request meanwhile is remembered, not raised
from cst_ros.ros import early_signals  # noqa: F401
# isort: on

import argparse
import sys
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from cst_ros.ros.node import CstNode
from cst_ros.ros.runner import limit_teardown, ros_session, spin_until_stopped

from .reader import SERVICE_EVENT_SUFFIX, BagError, RawMessage, bag_info, iter_raw
from .recorder import message_class

__all__ = ["BagPlayer", "add_play_arguments", "main", "playback_qos", "schedule"]

_VOLATILE_DEPTH = 100  # absorbs a subscriber that briefly falls behind a recorded burst


def playback_qos(offers: Sequence[dict[str, Any]]) -> QoSProfile:
    """Return the publisher QoS for a topic recorded with these offered profiles.

    Parameters
    ----------
    offers : list of dict
        ``offered_qos_profiles`` of the channel (rosbag2 v9 mapping form).
    """
    reliability = {o.get("reliability") for o in offers}
    durability = {o.get("durability") for o in offers}
    if offers and len(reliability) == 1 and len(durability) == 1:
        reliable = reliability != {"best_effort"}
        latched = durability == {"transient_local"}
    else:
        # Mixed or unknown offers: rosbag2 falls back to its default profile.
        reliable, latched = True, False
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=max(1, len(offers)) if latched else _VOLATILE_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def schedule(
    messages: Iterable[RawMessage], rate: float, start: float = 0.0
) -> Iterator[tuple[float, RawMessage]]:
    """Pair each message with its due time: ``start + (log_time - first) / rate``.

    Parameters
    ----------
    messages : iterable of RawMessage
        In log-time order.
    rate : float
        Playback speed factor (> 0); 2.0 plays twice as fast.
    start : float
        Due time of the first message (seconds, any monotonic clock).
    """
    if rate <= 0:
        raise ValueError("rate must be > 0")
    first = None
    for message in messages:
        if first is None:
            first = message.log_time
        yield start + (message.log_time - first) / 1e9 / rate, message


class BagPlayer(CstNode):
    """Publish the messages of a bag with their recorded timing.

    Parameters
    ----------
    path : str or Path
        The bag file.
    rate : float, optional
        Speed factor (default 1.0).
    topics : iterable of str, optional
        Play only these topics (default: all except service events).
    loop : bool, optional
        Start over when the end is reached, until stopped.
    wait_for_subscribers : float, optional
        Before playing, wait up to this many seconds until every publisher
        has matched a subscriber (default 0: start at once).
    services : bool, optional
        Also republish ``/_service_event`` topics.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        rate: float = 1.0,
        topics: Iterable[str] | None = None,
        loop: bool = False,
        wait_for_subscribers: float = 0.0,
        services: bool = False,
        **node_kwargs: Any,
    ):
        super().__init__("bag_player", **node_kwargs)
        if rate <= 0:
            raise BagError(f"--rate must be > 0, got {rate}")
        self.path = Path(path)
        self._rate = float(rate)
        self._loop = bool(loop)
        self._wait = float(wait_for_subscribers)
        info = bag_info(self.path)
        recorded = {t["name"]: t for t in info["topics"]}
        if topics is not None:
            wanted = list(dict.fromkeys(topics))
            missing = [t for t in wanted if t not in recorded]
            if missing:
                raise BagError(
                    f"{self.path} has no topic(s) {', '.join(missing)}; it has "
                    f"{', '.join(sorted(recorded)) or 'none'}"
                )
        else:
            wanted = [
                name for name in recorded if services or not name.endswith(SERVICE_EVENT_SUFFIX)
            ]
        self._pubs: dict[str, Any] = {}
        for name in wanted:
            topic = recorded[name]
            if topic["count"] == 0:
                continue
            try:
                cls = message_class(topic["type"])
            except ImportError as err:
                self.get_logger().warning(
                    f"Not playing {name}: type {topic['type']} is not installed ({err})"
                )
                continue
            qos = playback_qos(topic["offered_qos_profiles"])
            self._pubs[name] = self.counted_publisher(cls, name, qos)
            self.get_logger().info(
                f"Publishing {name} [{topic['type']}] ({qos.reliability.name.lower()}, "
                f"{qos.durability.name.lower()}, depth {qos.depth})"
            )
        self._count = sum(recorded[n]["count"] for n in self._pubs)
        self.published = 0
        self.passes = 0
        self.finished = threading.Event()
        self._stop = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="bag_player", daemon=True)

    def start(self) -> None:
        """Start playing in a background thread (the caller keeps spinning the node)."""
        self._thread.start()

    def stop(self) -> None:
        """Stop playback as soon as possible."""
        self._stop.set()

    @property
    def error(self) -> BaseException | None:
        """The exception that ended playback early, if any."""
        return self._error

    def _wait_for_subscribers(self) -> None:
        deadline = time.monotonic() + self._wait
        while not self._stop.is_set() and time.monotonic() < deadline:
            if all(p.get_subscription_count() > 0 for p in self._pubs.values()):
                return
            self._stop.wait(0.01)
        lonely = [t for t, p in self._pubs.items() if p.get_subscription_count() == 0]
        if lonely:
            self.get_logger().info(f"No subscriber yet on {', '.join(lonely)}; playing anyway")

    def _run(self) -> None:
        try:
            if self._wait > 0:
                self._wait_for_subscribers()
            self.get_logger().info(
                f"Playing {self._count} messages on {len(self._pubs)} topics from "
                f"{self.path} at rate {self._rate:g}{' (looping)' if self._loop else ''}"
            )
            topics = sorted(self._pubs)
            while not self._stop.is_set():
                start = time.monotonic()
                for due, message in schedule(iter_raw(self.path, topics), self._rate, start):
                    delay = due - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):
                        break
                    self._pubs[message.topic].publish(message.data)
                    self.published += 1
                self.passes += 1
                if not self._loop or not topics:
                    break
            # Let reliable subscribers acknowledge the tail before anyone tears us down.
            for pub in self._pubs.values():
                if pub.qos_profile.reliability == ReliabilityPolicy.RELIABLE:
                    pub.wait_for_all_acked(rclpy.duration.Duration(seconds=2.0))
            self.get_logger().info(f"Done: published {self.published} messages")
        except BaseException as err:  # reported by main(); the thread must not die silently
            self._error = err
            self.get_logger().error(f"Playback failed: {err}")
        finally:
            self.finished.set()


def add_play_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``bag play`` options to ``parser``."""
    parser.add_argument("bag", help="the .mcap file to play")
    parser.add_argument(
        "--rate",
        "-r",
        type=float,
        default=1.0,
        help="speed factor, e.g. 2.0 plays twice as fast (default 1.0)",
    )
    parser.add_argument(
        "--topics",
        nargs="+",
        metavar="TOPIC",
        help="play only these topics (default: all but service events)",
    )
    parser.add_argument(
        "--loop", "-l", action="store_true", help="start over at the end, until interrupted"
    )
    parser.add_argument(
        "--wait-for-subscribers",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="wait up to SECONDS for every topic to have a subscriber "
        "before the first message (default 0)",
    )
    parser.add_argument(
        "--services", action="store_true", help="also republish /_service_event topics"
    )


def run(args: argparse.Namespace, ros_args: Sequence[str] = ()) -> int:
    """Play according to parsed :func:`add_play_arguments` options; return the exit code."""
    with ros_session(["bag_player", *ros_args]) as stop:  # the one shutdown path
        node = None
        try:
            node = BagPlayer(
                args.bag,
                rate=args.rate,
                topics=args.topics,
                loop=args.loop,
                wait_for_subscribers=args.wait_for_subscribers,
                services=args.services,
            )
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            node.start()
            spin_until_stopped(executor, stop, 0.05, until=node.finished.is_set)
            node.stop()
            node.finished.wait(5.0)
            if node.error is not None:
                raise (
                    node.error
                    if isinstance(node.error, BagError)
                    else BagError(f"playback failed: {node.error}")
                )
            return 0
        finally:
            if node is not None:
                node.stop()
                limit_teardown()
                node.destroy_node()


def main(argv: Sequence[str] | None = None) -> int:
    """``bag_player BAG [--rate R] [--topics ...] [--loop]`` (ROS args after ``--ros-args``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    # ROS arguments go last; rcl checks them (one line if it refuses them, in ros_session)
    cut = argv.index("--ros-args") if "--ros-args" in argv else len(argv)
    ros_args = argv[cut:]
    parser = argparse.ArgumentParser(prog="bag_player", description=__doc__.splitlines()[0])
    add_play_arguments(parser)
    args = parser.parse_args(argv[:cut])
    try:
        return run(args, ros_args)
    except BagError as err:
        print(f"bag_player: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())

"""
Republishing a recorded bag with its recorded timing, like ``ros2 bag play``.

:class:`BagReplayer` owns one node with a publisher per replayed topic and publishes the
recorded CDR bytes as they are (no decode, no re-encode), in record-time order, paced on the
wall clock: a message recorded ``dt`` after the first one goes out ``dt / rate`` after playback
started, never earlier (when publishing falls behind it catches up without sleeping).

QoS: the contract topics use the profile of :mod:`esd_ros.contract.topics` (so /scenario,
/reference_path
and /markers are transient-local, as recorded, and a late subscriber still gets them); any
other topic uses what the bag says it was offered with. Volatile topics get a deep publisher
queue: a reliable publisher keeps that many unacknowledged messages to resend, so a subscriber
that briefly falls behind loses nothing.

Before playback starts it waits (up to ``wait_s``) until every replayed topic has a
subscriber, so the first messages are not published into the void; and at the end it waits
(as long again, at most) until reliable subscribers have acknowledged everything.

With ``clock`` it publishes rosgraph_msgs/Clock with the record time before the first message
of every new record time (a recorded /clock topic is then not replayed: one clock only); with
``loop`` each pass starts the clock over, as ``ros2 bag play --loop --clock`` does.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
import threading
import time
from typing import Any

import numpy as np
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock

from esd_ros.bags.reader import BagReader, RawMessage, TopicInfo
from esd_ros.contract.errors import EsdError
from esd_ros.contract.topics import CLOCK, DIAGNOSTICS, TOPICS
from esd_ros.contract.units import NS_PER_S
from esd_ros.ros.qos import message_class, topic_qos

DEFAULT_WAIT_S = 2.0
# Publisher queue of volatile topics: ~1 s of a 1 kHz topic kept for reliable resends.
REPLAY_QUEUE_DEPTH = 1000
# How often the subscriber wait polls, and the longest single sleep (stop() is noticed within).
WAIT_POLL_S = 0.01
DEFAULT_NODE_NAME = 'esd_replay'


class ReplayError(EsdError, ValueError):
    """The replay cannot start: bad options or nothing to replay; the message says what."""


@dataclass(frozen=True)
class ReplayOptions:
    rate: float = 1.0                        # playback speed factor, > 0
    loop: bool = False                       # start over at the end, until stopped
    topics: tuple[str, ...] | None = None    # only these (None: every topic of the bag)
    clock: bool = False                      # publish /clock from the record times
    wait_s: float = DEFAULT_WAIT_S           # wait for subscribers before starting (s), >= 0


@dataclass(frozen=True)
class ReplayResult:
    published: int                           # messages (not counting /clock)
    per_topic: dict[str, int]
    clock_messages: int
    passes: int                              # complete passes over the bag
    wall_seconds: float                      # from the first message to the last
    recorded_seconds: float                  # record-time span of one pass
    interrupted: bool
    unmatched: tuple[str, ...]               # topics without a subscriber when it started
    skipped: tuple[str, ...] = field(default_factory=tuple)  # types that cannot be imported
    truncated: bool = False                  # the bag was cut short (what was read is played)


def playback_offsets(log_times_ns: Sequence[int] | np.ndarray, rate: float) -> np.ndarray:
    """
    Compute when each message goes out, relative to the start of a pass.

    :param log_times_ns: record times of the messages in playback order (ns).
    :param rate: playback speed factor, > 0.
    :return: (N,) wall-clock offsets (s): (t - t_first) / rate.
    """
    times = np.asarray(log_times_ns, dtype=np.int64)
    if times.size == 0:
        return np.zeros(0)
    return (times - times[0]) / NS_PER_S / rate


def replay_qos(info: TopicInfo) -> QoSProfile:
    """
    Choose the publisher QoS of a replayed topic.

    :param info: the recorded topic.
    :return: the contract profile for contract topics, else the profile the bag recorded as
        offered (reliable only if every offer was, transient-local only if every offer was).
    """
    if info.name in TOPICS or info.name == DIAGNOSTICS:
        profile = topic_qos(info.name)
        if profile.durability == DurabilityPolicy.VOLATILE:
            profile.depth = REPLAY_QUEUE_DEPTH
        return profile
    offers = info.offered_qos
    reliable = all(str(offer.get('reliability', 'reliable')) != 'best_effort' for offer in offers)
    latched = bool(offers) and all(
        str(offer.get('durability', '')) == 'transient_local' for offer in offers
    )
    depth = REPLAY_QUEUE_DEPTH
    if latched:
        depths = [int(offer.get('depth', 1) or 1) for offer in offers]
        depth = max(1, max(depths))
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if latched
                    else DurabilityPolicy.VOLATILE),
    )


class BagReplayer:
    """Republish a bag at its recorded timing from one node."""

    def __init__(
        self,
        bag: Path | str,
        options: ReplayOptions | None = None,
        *,
        context: Context | None = None,
        node_name: str = DEFAULT_NODE_NAME,
    ) -> None:
        """
        Read the bag and create the node and its publishers (nothing is published yet).

        :param bag: bag directory or .mcap file (a truncated bag is played as far as it goes).
        :param options: rate, loop, topics, clock, wait.
        :param context: the rclpy context (initialised by the caller); None: the default one.
        :param node_name: name of the replay node.
        :raises BagReadError: when the bag cannot be read.
        :raises ReplayError: for a bad option, or a requested topic the bag does not have.
        """
        self.options = options or ReplayOptions()
        if not self.options.rate > 0.0 or not np.isfinite(self.options.rate):
            raise ReplayError(f'rate must be a finite number > 0, got {self.options.rate!r}')
        if not self.options.wait_s >= 0.0:
            raise ReplayError(f'wait must be >= 0 s, got {self.options.wait_s!r}')
        self._stop = threading.Event()
        reader = BagReader(bag)
        wanted = None if self.options.topics is None else set(self.options.topics)
        messages = list(reader.messages(wanted))
        topics = reader.topics
        if wanted is not None:
            unknown = sorted(wanted - set(topics))
            if unknown:
                raise ReplayError(
                    f'{bag}: no topic {", ".join(unknown)} in the bag '
                    f'(it has {", ".join(sorted(topics)) or "none"})'
                )
        if self.options.clock:
            # One clock only: ours, from the record times.
            messages = [message for message in messages if message.topic != CLOCK]
        self.truncated = reader.truncated
        self.truncation = reader.truncation
        skipped: list[str] = []
        classes: dict[str, type] = {}
        for name in sorted({message.topic for message in messages}):
            try:
                classes[name] = message_class(topics[name].type_name)
            except (ImportError, AttributeError, ValueError):
                skipped.append(name)
        self.skipped = tuple(skipped)
        # Record-time order; the sort is stable, so ties keep the bag's (arrival) order.
        self.messages: list[RawMessage] = sorted(
            (message for message in messages if message.topic in classes),
            key=lambda message: message.log_time_ns,
        )
        if not self.messages:
            raise ReplayError(f'{bag}: nothing to replay (no message on the chosen topics)')
        self.node = Node(node_name, context=context)
        try:
            self.publishers: dict[str, Any] = {
                name: self.node.create_publisher(cls, name, replay_qos(topics[name]))
                for name, cls in classes.items()
            }
            self._clock_publisher = (
                self.node.create_publisher(Clock, CLOCK, topic_qos(CLOCK))
                if self.options.clock else None
            )
        except BaseException:
            self.node.destroy_node()
            raise
        self._offsets = playback_offsets(
            [message.log_time_ns for message in self.messages], self.options.rate
        )

    @property
    def recorded_seconds(self) -> float:
        """:return: the record-time span of one pass (s)."""
        return (self.messages[-1].log_time_ns - self.messages[0].log_time_ns) / NS_PER_S

    def stop(self) -> None:
        """Stop playback (from any thread or a signal handler); play() returns soon after."""
        self._stop.set()

    def unmatched_topics(self) -> tuple[str, ...]:
        """:return: the replayed topics with no subscriber right now."""
        return tuple(
            name for name, publisher in self.publishers.items()
            if publisher.get_subscription_count() == 0
        )

    def wait_for_subscribers(self, timeout_s: float) -> tuple[str, ...]:
        """
        Wait until every replayed topic has a subscriber, or the timeout.

        :param timeout_s: how long to wait at most (s).
        :return: the topics still without a subscriber.
        """
        deadline = time.monotonic() + timeout_s
        unmatched = self.unmatched_topics()
        while unmatched and time.monotonic() < deadline and not self._stop.is_set():
            self._stop.wait(min(WAIT_POLL_S, max(deadline - time.monotonic(), 0.0)))
            unmatched = self.unmatched_topics()
        return unmatched

    def play(self) -> ReplayResult:
        """
        Wait for subscribers, then publish every message at its time (and again with loop).

        :return: what was published; ``interrupted`` when stop() ended it.
        """
        unmatched = self.wait_for_subscribers(self.options.wait_s)
        counts: Counter[str] = Counter()
        clock_messages = 0
        passes = 0
        start = time.monotonic()
        clock = Clock()
        while not self._stop.is_set():
            pass_start = time.monotonic()
            last_clock_ns = None
            for message, offset in zip(self.messages, self._offsets, strict=True):
                delay = pass_start + offset - time.monotonic()
                if delay > 0.0 and self._stop.wait(delay):
                    break
                if self._stop.is_set():
                    break
                if self._clock_publisher is not None and message.log_time_ns != last_clock_ns:
                    last_clock_ns = message.log_time_ns
                    clock.clock.sec, clock.clock.nanosec = divmod(
                        message.log_time_ns, 1_000_000_000
                    )
                    self._clock_publisher.publish(clock)
                    clock_messages += 1
                self.publishers[message.topic].publish(message.data)
                counts[message.topic] += 1
            else:
                passes += 1
                if self.options.loop:
                    continue
                break
        wall = time.monotonic() - start
        interrupted = self._stop.is_set()
        if not interrupted:
            self._wait_for_acknowledgements(self.options.wait_s)
        return ReplayResult(
            published=sum(counts.values()),
            per_topic=dict(counts),
            clock_messages=clock_messages,
            passes=passes,
            wall_seconds=wall,
            recorded_seconds=self.recorded_seconds,
            interrupted=interrupted,
            unmatched=unmatched,
            skipped=self.skipped,
            truncated=self.truncated,
        )

    def _wait_for_acknowledgements(self, timeout_s: float) -> None:
        # Reliable subscribers acknowledge what they received: wait for them so that closing
        # the node right after playback does not drop the last messages in flight.
        deadline = time.monotonic() + timeout_s
        for publisher in self.publishers.values():
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return
            publisher.wait_for_all_acked(Duration(nanoseconds=int(remaining * NS_PER_S)))

    def close(self) -> None:
        """Destroy the node and its publishers."""
        self.node.destroy_node()

    def __enter__(self) -> BagReplayer:
        """:return: self."""
        return self

    def __exit__(self, *exc_info: object) -> None:
        """Close the node."""
        self.close()

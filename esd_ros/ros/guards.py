"""
Input guards: what a node checks of each message before it counts, and how it counts the rest.

A subscription is a :class:`GuardedInput` (only the registry's publisher of its topic is
heard), a stamp ahead of the node clock is refused (:func:`check_stamp`), and every rejection is
counted per topic and reason for /diagnostics (:class:`RejectionCounter`), logged at most once a
second (:class:`LogThrottle`): the node answers any of them with its safe output.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import time
from typing import Any

from rclpy.node import Node

from esd_ros.contract.topics import TOPICS, node_topic
from esd_ros.contract.units import NS_PER_S
from esd_ros.core.watchdog import PublisherGate, PublisherIdentity, future_stamp_reason
from esd_ros.ros.messages import InvalidMessageError, Rejection

# A message logged from a per-tick path at most this often.
LOG_THROTTLE_PERIOD_S = 1.0


class LogThrottle:
    """
    Let a log message through at most once per period of steady time, decided before formatting.

    rclpy's own ``throttle_duration_sec`` identifies its caller with ``inspect`` on every call,
    throttled or not (reading the source file: ~0.1 ms), too slow for a 1 kHz path that may
    fail closed on every tick.
    """

    def __init__(self, period_s: float = LOG_THROTTLE_PERIOD_S) -> None:
        """
        Create the throttle (the first message passes).

        :param period_s: shortest time between two messages (s).
        """
        self._period_ns = round(period_s * NS_PER_S)
        self._next_ns: int | None = None

    def due(self) -> bool:
        """:return: whether a message may be logged now (then the next one waits a period)."""
        now_ns = time.monotonic_ns()
        if self._next_ns is not None and now_ns < self._next_ns:
            return False
        self._next_ns = now_ns + self._period_ns
        return True


class RejectionCounter:
    """Counts rejected input messages per topic and reason, logging them throttled."""

    def __init__(self, node: Node) -> None:
        """
        Create an empty counter.

        :param node: the node whose logger reports rejections.
        """
        self._node = node
        self.counts: dict[str, int] = {}
        self.total = 0
        self._log = LogThrottle()

    def count(self, error: InvalidMessageError) -> None:
        """
        Count one rejection.

        :param error: what was wrong.
        """
        key = f'rejected{error.topic.replace("/", "_")}_{error.rejection.value}'
        self.counts[key] = self.counts.get(key, 0) + 1
        self.total += 1
        if self._log.due():
            self._node.get_logger().error(f'rejected input, safe output instead: {error}')


def check_stamp(stamp_ns: int, now_ns: int, topic: str) -> None:
    """
    Reject a stamp ahead of the node clock by more than the allowed skew.

    :param stamp_ns: the message's header stamp (ns).
    :param now_ns: now on the node clock (ns).
    :param topic: its topic (for the error).
    :raises InvalidMessageError: when the stamp is too far ahead.
    """
    reason = future_stamp_reason(stamp_ns, now_ns)
    if reason is not None:
        raise InvalidMessageError(topic, Rejection.STAMP, reason)


class GuardedInput:
    """
    A subscription whose messages count only when they come from the registry's publisher.

    Call :meth:`check` first thing in the callback's ``try``: it raises the same
    :class:`InvalidMessageError` a malformed message does, so every node answers a foreign
    sender exactly as it answers a corrupt message (its safe output, counted in /diagnostics).
    """

    def __init__(self, node: Node, message_type: type, topic: str,
                 callback: Callable[[Any], None], qos: Any) -> None:
        """
        Subscribe.

        :param node: the subscribing node.
        :param message_type: the topic's message class.
        :param topic: the topic (its registry entry names the publisher).
        :param callback: the node's callback.
        :param qos: the subscription's QoS.
        """
        self.topic = topic
        self.subscription = node.create_subscription(message_type, node_topic(topic), callback,
                                                     qos)
        resolved = self.subscription.topic_name

        def identities() -> list[PublisherIdentity]:
            return [PublisherIdentity(info.node_name, info.node_namespace)
                    for info in node.get_publishers_info_by_topic(resolved)]

        self.gate = PublisherGate(
            topic, PublisherIdentity(TOPICS[topic].publisher, node.get_namespace()),
            self.subscription.get_publisher_count, identities,
        )

    def check(self) -> None:
        """
        Refuse the message being taken unless the registry's node is the topic's only publisher.

        :raises InvalidMessageError: for a foreign or second publisher.
        """
        reason = self.gate.reason()
        if reason is not None:
            raise InvalidMessageError(self.topic, Rejection.FOREIGN, reason)

    @property
    def refused(self) -> int:
        """:return: messages refused for their sender."""
        return self.gate.refused


def foreign_messages(inputs: Sequence[GuardedInput]) -> int:
    """
    Count the messages a node refused for their sender.

    :param inputs: its guarded inputs.
    :return: the total.
    """
    return sum(guarded.refused for guarded in inputs)

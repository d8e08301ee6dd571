"""
Publishing and diagnostics: counted publishers with the table's QoS, and each node's /diagnostics.

A :class:`CountedPublisher` counts what it sent (the in-process graph drains the recorder by
it) and can hand every message with its serialized bytes to a tap (the in-process recording); a
:class:`DiagnosticsReporter` publishes one DiagnosticStatus per node at most once per period.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.publisher import Publisher
from rclpy.serialization import serialize_message

from esd_ros.contract.topics import (
    DIAGNOSTICS,
    DIAGNOSTICS_FINAL_KEY,
    DIAGNOSTICS_SENT_PREFIX,
    node_topic,
)
from esd_ros.contract.units import NS_PER_S
from esd_ros.ros.messages import set_stamp
from esd_ros.ros.qos import publisher_qos

# Called with (message, serialized bytes) after each publish (the in-process recording).
PublishTap = Callable[[Any, bytes], None]


class CountedPublisher:
    """A publisher that counts what it sent (the in-process graph drains the recorder by it)."""

    def __init__(self, node: Node, message_type: type, topic: str, *,
                 depth: int | None = None) -> None:
        """
        Create the publisher with the topic's QoS from the table.

        :param node: the publishing node.
        :param message_type: the message class.
        :param topic: a contract topic.
        :param depth: keep-last depth override (a publisher that sends bursts needs a history
            that holds a whole burst until a reliable reader in another process acks it).
        """
        # The message packages ship no types: a message is Any to mypy.
        self._publisher: Publisher[Any] = node.create_publisher(
            message_type, node_topic(topic), publisher_qos(topic, depth=depth))
        self.topic = topic
        self.count = 0
        self._tap: PublishTap | None = None

    def set_tap(self, tap: PublishTap) -> None:
        """
        Also hand every message from now on, with its serialized bytes, to a callable.

        The message is serialized once and the same bytes are published (rclpy's raw publish):
        what the tap gets is exactly what the subscribers get, for ~2 us more per message.

        :param tap: called with (message, serialized bytes) right after each publish.
        :raises RuntimeError: if something was published already (the tap would miss it).
        """
        if self.count:
            raise RuntimeError(f'{self.topic}: a tap must be set before the first publish '
                               f'({self.count} messages sent)')
        self._tap = tap

    def clear_tap(self) -> None:
        """
        Publish plainly again, before anything was published.

        :raises RuntimeError: if something was published already (through the tap).
        """
        if self.count:
            raise RuntimeError(f'{self.topic}: a tap can only be cleared before the first '
                               f'publish ({self.count} messages sent)')
        self._tap = None

    def publish(self, msg: Any) -> None:
        """
        Publish and count.

        :param msg: the message (rclpy serializes it: reusing the object afterwards is safe).
        """
        tap = self._tap
        if tap is None:
            self._publisher.publish(msg)
        else:
            serialized = serialize_message(msg)
            self._publisher.publish(serialized)
            tap(msg, serialized)
        self.count += 1

    def get_subscription_count(self) -> int:
        """:return: matched subscriptions."""
        return self._publisher.get_subscription_count()


class DiagnosticsReporter:
    """Publishes one DiagnosticStatus for its node on /diagnostics, at most once per period."""

    def __init__(self, node: Node, *, period_s: float, hardware_id: str = 'esd_ros') -> None:
        """
        Create the /diagnostics publisher of a node.

        :param node: the node reporting.
        :param period_s: minimum time between reports on the node's clock (s).
        :param hardware_id: DiagnosticStatus.hardware_id.
        """
        self._node = node
        self._period_ns = int(period_s * NS_PER_S)
        self.publisher = CountedPublisher(node, DiagnosticArray, DIAGNOSTICS)
        self._next_ns: int | None = None
        self._hardware_id = hardware_id
        self._name = f'esd_ros/{node.get_name()}'
        self._last: tuple[bytes, str, dict[str, Any]] | None = None

    def set_period(self, period_s: float) -> None:
        """
        Change the minimum time between reports (from the next report on).

        :param period_s: the new period (s).
        """
        self._period_ns = int(period_s * NS_PER_S)

    def due(self, now_ns: int) -> bool:
        """
        Tell whether a report is due.

        :param now_ns: the current time (ns), from a stamp or the node clock.
        :return: whether a report is due now.
        """
        return self._next_ns is None or now_ns >= self._next_ns

    def publish(
        self,
        now_ns: int,
        level: bytes,
        message: str,
        values: dict[str, Any],
    ) -> None:
        """
        Publish one report.

        :param now_ns: report time (ns).
        :param level: DiagnosticStatus.OK / WARN / ERROR.
        :param message: one-line summary.
        :param values: key/value details.
        """
        self._next_ns = now_ns + self._period_ns
        self._last = (level, message, values)
        self._send(now_ns, level, message, {**values, **self._sent_counts()})

    def publish_final(self, now_ns: int) -> None:
        """
        Publish the last report again, as the node's final one, after its last message.

        Its ``sent:<topic>`` counts are then every message the node published, so a verifier
        can tell how many of them a bag lacks (``final: true`` says nothing follows).

        :param now_ns: report time (ns).
        """
        level, message, values = self._last or (DiagnosticStatus.OK, 'stopping', {})
        self._send(now_ns, level, message, {**values, **self._sent_counts(),
                                                   DIAGNOSTICS_FINAL_KEY: True})

    def _sent_counts(self) -> dict[str, int]:
        publishers = getattr(self._node, 'publishers_by_topic', {})
        return {f'{DIAGNOSTICS_SENT_PREFIX}{topic}': publisher.count
                for topic, publisher in publishers.items() if topic != DIAGNOSTICS}

    def _send(self, now_ns: int, level: bytes, message: str, values: dict[str, Any]) -> None:
        array = DiagnosticArray()
        set_stamp(array.header.stamp, now_ns)
        status = DiagnosticStatus(
            level=level,
            name=self._name,
            message=message,
            hardware_id=self._hardware_id,
            values=[KeyValue(key=key, value=str(value)) for key, value in values.items()],
        )
        array.status = [status]
        self.publisher.publish(array)


def worst_level(*levels: bytes) -> bytes:
    """
    Combine diagnostic levels.

    :param levels: DiagnosticStatus levels.
    :return: the most severe.
    """
    return max(levels, key=lambda level: level[0])

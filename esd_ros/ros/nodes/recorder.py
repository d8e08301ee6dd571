"""
recorder node: every topic of the contract, serialized as received, into a rosbag2 MCAP bag.

"Every topic" is esd_ros.contract.topics.RECORDED_TOPICS: the contract's topics, /diagnostics and
/parameter_events, where each node's rclpy announces every parameter change (``ros2 param set
/safety_filter alpha 1.0``), so the bag says which alpha was in force at each tick. Of
/parameter_events only the events that change or delete a parameter are written: the
declarations every node makes while it starts race the recorder's subscription (which of them
arrive differs from run to run, and a wall-clock node stamps them with the wall time), so they
would make two lockstep runs of the same inputs record different bags while saying nothing the
scenario and the nodes' parameter files do not.

Subscriptions are raw (CDR bytes straight to the writer, no deserialization), reliable and deep
enough that a lockstep burst never drops a message; the bag is closed (MCAP summary and
metadata.yaml written) at the end and on Ctrl-C, with every message received.

In one process (esd_ros/ros/graph.py) a topic can instead be recorded at its publishers
(:meth:`RecorderNode.record_at_publisher`): the bytes they send, when they send them, without
a delivery back through DDS (half the deliveries of a lockstep tick were the recorder's).
/parameter_events has no such tap (rclpy publishes it inside each node), so it is always recorded
through its subscription.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from rcl_interfaces.msg import ParameterEvent
from rclpy.clock import Clock, ClockType
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message
from rclpy.subscription import Subscription
from rosbags.interfaces import Connection

from esd_ros.bags.writer import DEFAULT_FLUSH_PERIOD_S, BagWriter, Compression
from esd_ros.contract.topics import (
    PARAMETER_EVENTS,
    RECORDED_TOPICS,
    RECORDER,
    RECORDER_QUEUE_DEPTH,
)
from esd_ros.ros.lifecycle import run_node
from esd_ros.ros.parameters import declare
from esd_ros.ros.qos import message_class, topic_qos


class RecorderNode(Node):
    """Record the contract's topics to MCAP."""

    def __init__(self, *, context: Context | None = None,
                 parameter_overrides: list[Parameter] | None = None) -> None:
        super().__init__(RECORDER, context=context, parameter_overrides=parameter_overrides)
        bag = declare(
            self, 'bag', '', 'Output bag directory (must not exist yet)', read_only=True,
        )
        if not bag:
            raise ValueError('recorder: parameter `bag` (output directory) is required')
        topics = declare(
            self, 'topics', [spec.name for spec in RECORDED_TOPICS],
            'Topics to record (default: every topic of the contract)',
            array_of=str, read_only=True,
        )
        compression = Compression.parse(declare(
            self, 'compression', Compression.NONE.value,
            'MCAP chunk compression: none or zstd', read_only=True,
        ))
        queue_depth = declare(
            self, 'queue_depth', RECORDER_QUEUE_DEPTH,
            'Subscription queue depth (messages) per topic', low=1, high=100000, read_only=True,
        )
        decimated = declare(
            self, 'decimate_topics', [''],
            'Topics of which only every `decimation`-th message is recorded (small bags)',
            array_of=str, read_only=True,
        )
        self._decimation = declare(
            self, 'decimation', 1, 'Record every N-th message of `decimate_topics`',
            low=1, high=1000000, read_only=True,
        )
        specs = {spec.name: spec for spec in RECORDED_TOPICS}
        self._specs = specs
        self._queue_depth = queue_depth
        decimated = [topic for topic in decimated if topic]
        unknown_decimated = [topic for topic in decimated if topic not in topics]
        if unknown_decimated:
            raise ValueError(f'recorder: decimate_topics {unknown_decimated} are not recorded')
        unknown = [topic for topic in topics if topic not in specs]
        if unknown:
            raise ValueError(
                f'recorder: unknown topics {unknown} (known: {", ".join(specs)})'
            )
        flush_period = declare(
            self, 'flush_period', DEFAULT_FLUSH_PERIOD_S,
            'Longest wall time a received message stays unflushed: what a SIGKILL can lose',
            unit='s', low=0.01, high=60.0, read_only=True,
        )
        self.bag_path = Path(bag)
        self._writer = BagWriter(
            self.bag_path, compression=compression, flush_period_s=flush_period
        )
        # Steady wall-clock timer: also flushes while no message arrives, and keeps working
        # when the node is on (stopped) sim time.
        self.create_timer(
            flush_period, self._writer.flush_if_due, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )
        self.message_counts: dict[str, int] = {}
        # Messages received per topic (the bag holds fewer where a topic is decimated).
        self.received_counts: dict[str, int] = {}
        self._recorders: dict[str, Callable[[bytes], None]] = {}
        self._topic_subscriptions: dict[str, Subscription] = {}
        for topic in topics:
            spec = specs[topic]
            qos = topic_qos(topic, depth=queue_depth)
            connection = self._writer.add_topic(topic, spec.type_name, qos)
            self.message_counts[topic] = 0
            self.received_counts[topic] = 0
            every = self._decimation if topic in decimated else 1
            keep = _changes_parameters if topic == PARAMETER_EVENTS else None
            self._recorders[topic] = self._make_recorder(topic, connection, every, keep)
            self._subscribe(topic)
        self.get_logger().info(f'recording {len(topics)} topics to {self.bag_path}')

    def _make_recorder(
        self, topic: str, connection: Connection, every: int,
        keep: Callable[[bytes], bool] | None = None,
    ) -> Callable[[bytes], None]:
        received_counts, message_counts = self.received_counts, self.message_counts
        write = self._writer.write
        # The clock's rcl handle: Clock.now() builds two Python objects per call, and this runs
        # once per recorded message (~2.5 us of the ~3 us); the time is the same reading.
        read_clock = self.get_clock().handle.get_now

        def record(serialized: bytes) -> None:
            received = received_counts[topic]
            received_counts[topic] = received + 1
            if received % every or (keep is not None and not keep(serialized)):
                return
            write(connection, read_clock().nanoseconds, serialized)
            message_counts[topic] += 1

        return record

    @property
    def subscribed_topics(self) -> tuple[str, ...]:
        """:return: the topics recorded through a subscription of this node."""
        return tuple(self._topic_subscriptions)

    def record_at_publisher(self, topic: str) -> Callable[[bytes], None] | None:
        """
        Record a topic at its publishers in this process instead of through a subscription.

        The subscription is destroyed; the publishers hand over each serialized message as they
        send it (:meth:`esd_ros.ros.diagnostics.CountedPublisher.set_tap`), recorded at the node
        clock's time of sending. Call it before anything is published on the topic: what
        publishers outside this process send is no longer recorded.

        :param topic: a recorded topic.
        :return: the callable taking the serialized bytes, or None if the topic is not recorded.
        """
        record = self._recorders.get(topic)
        if record is None:
            return None
        subscription = self._topic_subscriptions.pop(topic, None)
        if subscription is not None:
            self.destroy_subscription(subscription)
        return record

    def record_by_subscription(self, topic: str) -> None:
        """
        Record a topic through a subscription again (undo :meth:`record_at_publisher`).

        :param topic: a recorded topic.
        """
        if topic not in self._topic_subscriptions and topic in self._recorders:
            self._subscribe(topic)

    def _subscribe(self, topic: str) -> None:
        self._topic_subscriptions[topic] = self.create_subscription(
            message_class(self._specs[topic].type_name), topic, self._recorders[topic],
            topic_qos(topic, depth=self._queue_depth), raw=True,
        )

    @property
    def total_messages(self) -> int:
        """:return: messages received so far, all topics."""
        return sum(self.received_counts.values())

    def close(self) -> None:
        """Finish the bag (summary and metadata); idempotent."""
        self._writer.close()


def _changes_parameters(serialized: bytes) -> bool:
    """:return: whether a serialized ParameterEvent changes or deletes a parameter."""
    event = deserialize_message(serialized, ParameterEvent)
    return bool(event.changed_parameters or event.deleted_parameters)


def main(args: Sequence[str] | None = None) -> int:
    """Run the recorder node (``ros2 run esd_ros recorder --ros-args -p bag:=DIR``)."""
    return run_node(RecorderNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

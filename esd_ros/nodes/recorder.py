"""
recorder node: every topic of the contract, serialized as received, into a rosbag2 MCAP bag.

Subscriptions are raw (CDR bytes straight to the writer, no deserialization), reliable and deep
enough that a lockstep burst never drops a message; the bag is closed (MCAP summary and
metadata.yaml written) at the end and on Ctrl-C, with every message received.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from rclpy.clock import Clock, ClockType
from rclpy.node import Node

from esd_ros.bag_writer import DEFAULT_FLUSH_PERIOD_S, BagWriter, Compression
from esd_ros.nodes.common import declare, run_node
from esd_ros.topics import RECORDED_TOPICS, RECORDER, RECORDER_QUEUE_DEPTH, topic_qos


class RecorderNode(Node):
    """Record the contract's topics to MCAP."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__(RECORDER, **kwargs)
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
        for topic in topics:
            spec = specs[topic]
            qos = topic_qos(topic, depth=queue_depth)
            connection = self._writer.add_topic(topic, spec.type_name, qos)
            self.message_counts[topic] = 0
            self.received_counts[topic] = 0
            every = self._decimation if topic in decimated else 1
            self.create_subscription(
                spec.message_class, topic, self._make_callback(topic, connection, every), qos,
                raw=True,
            )
        self.get_logger().info(f'recording {len(topics)} topics to {self.bag_path}')

    def _make_callback(self, topic: str, connection: object, every: int):  # noqa: ANN202
        def on_message(serialized: bytes) -> None:
            received = self.received_counts[topic]
            self.received_counts[topic] = received + 1
            if received % every:
                return
            self._writer.write(connection, self.get_clock().now().nanoseconds, serialized)
            self.message_counts[topic] += 1

        return on_message

    @property
    def total_messages(self) -> int:
        """:return: messages received so far, all topics."""
        return sum(self.received_counts.values())

    def close(self) -> None:
        """Finish the bag (summary and metadata); idempotent."""
        self._writer.close()


def main(args: Sequence[str] | None = None) -> int:
    """Run the recorder node (``ros2 run esd_ros recorder --ros-args -p bag:=DIR``)."""
    return run_node(RecorderNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

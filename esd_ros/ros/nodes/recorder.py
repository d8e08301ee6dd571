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

A bag is either readable or not there. The node checks the bag path while it is built (an
unusable path fails before anything moves) but creates the bag only when the first message
arrives, and hands that first chunk (the header, the topic's definitions and the message) to
the OS at once. So a recorder stopped, killed or failing during start-up leaves no directory at
all; one stopped by SIGINT/SIGTERM afterwards (:func:`esd_ros.ros.lifecycle.run_node` turns both
into a flag and calls :meth:`RecorderNode.close` on every exit path) leaves a closed bag; one
stopped before any message arrived, a closed bag with its topics and no message; and a SIGKILL
after the first message leaves an MCAP file without summary or metadata.yaml whose every chunk
up to the last flush is read by esd_ros.bags.reader (at most ``flush_period`` is lost).

Offered QoS: as rosbag2 does, each topic's metadata (metadata.yaml ``offered_qos_profiles`` and
the MCAP channel) records the QoS its publishers offer, one profile per publisher, queried from
the ROS graph (``get_publishers_info_by_topic``) when the topic's first message arrives (or, for
a topic without a message, when the bag is closed), so ``esd replay`` and ``ros2 bag play``
republish with the publisher's QoS, not the recorder's. A topic with no publisher discovered
then records the QoS the contract's publisher offers (esd_ros.ros.qos.publisher_qos).

In one process (esd_ros/ros/graph.py) a topic can instead be recorded at its publishers
(:meth:`RecorderNode.record_at_publisher`): the bytes they send, when they send them, without
a delivery back through DDS (half the deliveries of a lockstep tick were the recorder's).
/parameter_events has no such tap (rclpy publishes it inside each node), so it is always recorded
through its subscription.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
import threading

from rcl_interfaces.msg import ParameterEvent
from rclpy.clock import Clock, ClockType
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.subscription import Subscription
from rclpy.timer import Timer
from rosbags.interfaces import Connection
from std_msgs.msg import UInt64

from esd_ros.bags.writer import (
    DEFAULT_FLUSH_PERIOD_S,
    BagWriter,
    Compression,
    check_bag_path,
    load_typestore,
)
from esd_ros.contract.topics import (
    DECIMATED_TOPICS_KEY,
    PARAMETER_EVENTS,
    PER_TICK_TOPICS,
    RECORDED_TOPICS,
    RECORDER,
    RECORDER_CREDIT,
    RECORDER_QUEUE_DEPTH,
    QosClass,
    node_topic,
)
from esd_ros.core.backpressure import RecorderCredit
from esd_ros.ros.lifecycle import run_node
from esd_ros.ros.parameters import declare
from esd_ros.ros.qos import message_class, publisher_qos, subscription_qos, topic_qos

# How often (steady time) a realtime recorder looks for the first publisher of a state topic.
AWAIT_PUBLISHER_POLL_S = 0.02
# How often (steady time) a lockstep recorder looks whether to grant the plant more ticks.
CREDIT_PERIOD_S = 0.005
# What a recorder writes a topic's messages with: (connection, record time ns, serialized).
Write = Callable[[Connection, int, bytes], None]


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
        # The bag is created with its first message (see the module docstring): check its path
        # now, so an unusable one fails before anything moves, and build the writer's typestore
        # now (~0.1 s once per process), so the first message does not wait for it.
        check_bag_path(self.bag_path)
        load_typestore()
        self._compression = compression
        self._flush_period = flush_period
        self._decimated = tuple(decimated) if self._decimation > 1 else ()
        # Lockstep runs on sim time: every state message is a tick (read reliably, and the
        # plant is held back to what this recorder can take); realtime reads measured state
        # best-effort, so a driver that offers only that is recorded too.
        self._lockstep = bool(self.get_parameter('use_sim_time').value)
        self._writer: BagWriter | None = None
        self._connections: dict[str, Connection] = {}
        # Guards the writer's creation, the topics' connections and the close.
        self._bag_lock = threading.Lock()
        self._first_flushed = False
        self._closed = False
        # Steady wall-clock timer: also flushes while no message arrives, and keeps working
        # when the node is on (stopped) sim time.
        self.create_timer(
            flush_period, self._flush_if_due, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )
        self.message_counts: dict[str, int] = {}
        # Messages received per topic (the bag holds fewer where a topic is decimated).
        self.received_counts: dict[str, int] = {}
        self._recorders: dict[str, Callable[[bytes], None]] = {}
        self._topic_subscriptions: dict[str, Subscription] = {}
        self._awaiting_publishers: set[str] = set()   # realtime state topics, see _subscribe
        self._await_timer: Timer | None = None
        # Lockstep back-pressure (esd_ros.core.backpressure): created before the subscriptions,
        # so a plant that sees this recorder's subscriptions also finds the grant's publisher.
        self._credit = RecorderCredit(queue_depth)
        self._per_tick = tuple(topic for topic in PER_TICK_TOPICS if topic in topics)
        self._credit_pub = None
        if self._lockstep and self._per_tick:
            self._credit_pub = self.create_publisher(
                UInt64, node_topic(RECORDER_CREDIT), topic_qos(RECORDER_CREDIT))
            self._credit_msg = UInt64()
            self.create_timer(CREDIT_PERIOD_S, self._grant_credit,
                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        # Of /parameter_events (global), only this graph's nodes' events.
        namespace = self.get_namespace()
        self._own_node_prefix = namespace.rstrip('/') + '/'
        for topic in topics:
            self.message_counts[topic] = 0
            self.received_counts[topic] = 0
            every = self._decimation if topic in decimated else 1
            keep = self._keeps_parameter_event if topic == PARAMETER_EVENTS else None
            self._recorders[topic] = self._make_recorder(topic, every, keep)
            self._subscribe(topic)
        self.get_logger().info(f'recording {len(topics)} topics to {self.bag_path}')

    def _make_recorder(
        self, topic: str, every: int, keep: Callable[[bytes], bool] | None = None,
    ) -> Callable[[bytes], None]:
        received_counts, message_counts = self.received_counts, self.message_counts
        connect, first_written = self._connect, self._first_written
        # The clock's rcl handle: Clock.now() builds two Python objects per call, and this runs
        # once per recorded message (~2.5 us of the ~3 us); the time is the same reading.
        read_clock = self.get_clock().handle.get_now
        # The topic's connection and the writer's write, from its first message on (kept
        # apart, not bound together: this runs once per recorded message).
        connection: Connection | None = None
        write: Write | None = None

        def record(serialized: bytes) -> None:
            nonlocal connection, write
            received = received_counts[topic]
            received_counts[topic] = received + 1
            if received % every or (keep is not None and not keep(serialized)):
                return
            time_ns = read_clock().nanoseconds
            if connection is not None and write is not None:
                write(connection, time_ns, serialized)
                message_counts[topic] += 1
                return
            opened = connect(topic)
            if opened is None:
                return   # closed: the bag is finished
            connection, write = opened
            write(connection, time_ns, serialized)
            message_counts[topic] += 1
            first_written()

        return record

    def _connect(self, topic: str) -> tuple[Connection, Write] | None:
        """
        Give what a topic's messages are written with, creating the bag and the connection.

        :param topic: a recorded topic, whose first message is about to be written.
        :return: its connection and the writer's write; None once the recorder is closed.
        """
        with self._bag_lock:
            if self._closed:
                return None
            writer = self._open_writer()
            connection = self._connections.get(topic)
            if connection is None:
                connection = self._add_connection(writer, topic)
            return connection, writer.write

    def _open_writer(self) -> BagWriter:
        """:return: the bag's writer, created (and the bag with it) on the first call."""
        if self._writer is None:
            self._writer = BagWriter(
                self.bag_path, compression=self._compression, flush_period_s=self._flush_period
            )
            if self._decimated:
                self._writer.set_custom_data(DECIMATED_TOPICS_KEY, ','.join(self._decimated))
        return self._writer

    def _add_connection(self, writer: BagWriter, topic: str) -> Connection:
        """Add a topic to the bag with the QoS its publishers offer (see the module docstring)."""
        publishers = sorted(self.get_publishers_info_by_topic(node_topic(topic)),
                            key=lambda info: (info.node_namespace, info.node_name))
        offered = [info.qos_profile for info in publishers] or [publisher_qos(topic)]
        # Under its full name, as ros2 bag record writes it (/arm1/ee_pose in /arm1).
        connection = writer.add_topic(self.resolve_topic_name(node_topic(topic)),
                                      self._specs[topic].type_name, offered)
        self._connections[topic] = connection
        return connection

    def _first_written(self) -> None:
        """After a topic's first message: flush if it was the bag's first (header and all)."""
        with self._bag_lock:
            if self._first_flushed or self._writer is None:
                return
            self._first_flushed = True
            self._writer.flush()

    def _flush_if_due(self) -> None:
        writer = self._writer
        if writer is not None:
            writer.flush_if_due()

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
        self._awaiting_publishers.discard(topic)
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
        """
        Subscribe to a topic; in realtime measured state with its publishers' reliability.

        A reliable reader hears no best-effort writer (a robot driver's state), and a
        best-effort reader never gets back what a stall made it miss from a reliable one (the
        simulated plant's). So, as ``ros2 bag record`` does, a realtime recorder subscribes to
        measured state once a publisher is there, reliable when every publisher offers it.

        :param topic: a recorded topic.
        """
        qos = topic_qos(topic, depth=self._queue_depth)
        if not self._lockstep and self._specs[topic].qos_class is QosClass.STATE:
            offered = self.get_publishers_info_by_topic(node_topic(topic))
            if not offered:
                self._awaiting_publishers.add(topic)
                if self._await_timer is None:
                    self._await_timer = self.create_timer(
                        AWAIT_PUBLISHER_POLL_S, self._subscribe_awaited,
                        clock=Clock(clock_type=ClockType.STEADY_TIME))
                return
            if any(info.qos_profile.reliability != ReliabilityPolicy.RELIABLE
                   for info in offered):
                qos = subscription_qos(topic, realtime=True, depth=self._queue_depth)
        self._awaiting_publishers.discard(topic)
        self._topic_subscriptions[topic] = self.create_subscription(
            message_class(self._specs[topic].type_name), node_topic(topic),
            self._recorders[topic], qos, raw=True,
        )

    def _subscribe_awaited(self) -> None:
        """Subscribe to the state topics whose first publisher has appeared."""
        for topic in sorted(self._awaiting_publishers):
            self._subscribe(topic)
        if not self._awaiting_publishers and self._await_timer is not None:
            self._await_timer.cancel()

    def _grant_credit(self) -> None:
        """Lockstep: tell the plant up to which tick it may publish (back-pressure)."""
        publisher = self._credit_pub
        if publisher is None or publisher.get_subscription_count() == 0:
            return
        counts = [self.received_counts[topic] for topic in self._per_tick
                  if self._publishes(topic)]
        credit = self._credit.grant(counts)
        if credit is not None:
            self._credit_msg.data = max(0, credit)
            publisher.publish(self._credit_msg)

    def _publishes(self, topic: str) -> bool:
        """:return: whether a topic has a publisher now (one nobody publishes holds no tick)."""
        subscription = self._topic_subscriptions.get(topic)
        return subscription is not None and subscription.get_publisher_count() > 0

    def _keeps_parameter_event(self, serialized: bytes) -> bool:
        """:return: whether a ParameterEvent is this graph's and changes or deletes something."""
        event = deserialize_message(serialized, ParameterEvent)
        node_namespace = event.node.rsplit('/', 1)[0] + '/'
        return (node_namespace == self._own_node_prefix
                and bool(event.changed_parameters or event.deleted_parameters))

    @property
    def total_messages(self) -> int:
        """:return: messages received so far, all topics."""
        return sum(self.received_counts.values())

    def close(self) -> None:
        """
        Finish the bag (summary and metadata); idempotent.

        Topics without a message are added now, so the bag lists every recorded topic; a
        recorder that received nothing leaves a closed bag with no message.
        """
        with self._bag_lock:
            if self._closed:
                return
            self._closed = True
            writer = self._open_writer()
            for topic in self._recorders:
                if topic not in self._connections:
                    self._add_connection(writer, topic)
        writer.close()


def main(args: Sequence[str] | None = None) -> int:
    """Run the recorder node (``ros2 run esd_ros recorder --ros-args -p bag:=DIR``)."""
    return run_node(RecorderNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

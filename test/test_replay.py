"""`esd replay`: every recorded message republished, in order, with the recorded timing and QoS."""

from __future__ import annotations

from pathlib import Path
import threading
import time

from geometry_msgs.msg import PoseStamped
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, String

from esd_ros.bags.reader import TopicInfo, iter_messages
from esd_ros.bags.signals import load_signals
from esd_ros.bags.writer import BagWriter
from esd_ros.cli import main as esd_main
from esd_ros.contract.topics import (
    CLOCK,
    EE_POSE,
    JOINT_COMMAND,
    LATCHED_TOPICS,
    MARKERS,
    REFERENCE_PATH,
    SCENARIO,
)
from esd_ros.ros.messages import fill_pose
from esd_ros.ros.qos import topic_qos
from esd_ros.ros.replay import (
    REPLAY_QUEUE_DEPTH,
    BagReplayer,
    ReplayOptions,
    playback_offsets,
    replay_qos,
)

TICKS = 300
PERIOD_NS = 1_000_000
EXTRA = '/extra'          # not a contract topic: its QoS comes from the bag
EXTRA_TIMES_NS = (0, 100_000_000, 200_000_000)
DEADLINE_S = 20.0
SUBSCRIBER_DEPTH = 10_000  # the test's reader never drops what it was sent
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _reader_qos(topic: str) -> QoSProfile:
    if topic in LATCHED_TOPICS or topic == EXTRA:
        return LATCHED_QOS
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=SUBSCRIBER_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


@pytest.fixture(scope='module')
def small_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Write a bag as our recorder does: latched /scenario, 1 kHz topics, /clock, /extra."""
    bag = tmp_path_factory.mktemp('replay') / 'small'
    writer = BagWriter(bag)
    connections = {
        SCENARIO: writer.add_topic(SCENARIO, 'std_msgs/msg/String', topic_qos(SCENARIO)),
        EE_POSE: writer.add_topic(EE_POSE, 'geometry_msgs/msg/PoseStamped', topic_qos(EE_POSE)),
        JOINT_COMMAND: writer.add_topic(JOINT_COMMAND, 'std_msgs/msg/Float64MultiArray',
                                        topic_qos(JOINT_COMMAND)),
        CLOCK: writer.add_topic(CLOCK, 'rosgraph_msgs/msg/Clock', topic_qos(CLOCK)),
        EXTRA: writer.add_topic(EXTRA, 'std_msgs/msg/String', LATCHED_QOS),
    }
    writer.write(connections[SCENARIO], 0, serialize_message(String(data='name: replayed')))
    extra = 0
    for tick in range(TICKS):
        stamp = tick * PERIOD_NS
        if extra < len(EXTRA_TIMES_NS) and EXTRA_TIMES_NS[extra] == stamp:
            writer.write(connections[EXTRA], stamp, serialize_message(String(data=f'x{extra}')))
            extra += 1
        clock = Clock()
        clock.clock.sec, clock.clock.nanosec = divmod(stamp, 1_000_000_000)
        writer.write(connections[CLOCK], stamp, serialize_message(clock))
        pose = PoseStamped()
        fill_pose(pose, stamp, (1e-6 * tick, 0.0, 0.03), (0.0, 0.0, 0.0, 1.0))
        writer.write(connections[EE_POSE], stamp, serialize_message(pose))
        writer.write(connections[JOINT_COMMAND], stamp,
                     serialize_message(Float64MultiArray(data=[float(tick), 0.0, 0.0])))
    writer.close()
    return bag


class Listener:
    """Subscribe to topics in a fresh context and keep what arrives, per topic, in order."""

    def __init__(self, topics: dict[str, type]) -> None:
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = Node('replay_listener', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.received: dict[str, list] = {topic: [] for topic in topics}
        for topic, cls in topics.items():
            self.node.create_subscription(cls, topic, self.received[topic].append,
                                          _reader_qos(topic))

    def play(self, replayer: BagReplayer, until=None):
        """Play in a thread while spinning here; return the result once done (or `until`)."""
        box = {}
        thread = threading.Thread(target=lambda: box.update(result=replayer.play()))
        thread.start()
        deadline = time.monotonic() + DEADLINE_S
        try:
            while thread.is_alive():
                assert time.monotonic() < deadline, 'replay did not finish before the deadline'
                self.executor.spin_once(timeout_sec=0.01)
                if until is not None and until(self.received):
                    replayer.stop()
        finally:
            replayer.stop()
            thread.join()
        return box['result']

    def spin_until(self, predicate) -> None:
        """Spin until the predicate holds (deadline-bounded)."""
        deadline = time.monotonic() + DEADLINE_S
        while not predicate(self.received):
            assert time.monotonic() < deadline, 'messages did not arrive before the deadline'
            self.executor.spin_once(timeout_sec=0.01)

    def close(self) -> None:
        """Destroy everything, shut the context down."""
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


def _replayer(bag: Path, listener: Listener, **options) -> BagReplayer:
    return BagReplayer(bag, ReplayOptions(wait_s=DEADLINE_S / 2, **options),
                       context=listener.context)


def _stamps(messages: list) -> list[int]:
    return [m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec for m in messages]


def test_every_message_arrives_in_order(small_bag: Path) -> None:
    """Receive every recorded message of every topic, in recorded order, latched ones too."""
    listener = Listener({SCENARIO: String, EE_POSE: PoseStamped,
                         JOINT_COMMAND: Float64MultiArray, CLOCK: Clock, EXTRA: String})
    try:
        with _replayer(small_bag, listener, rate=2.0) as replayer:
            result = listener.play(replayer)
            listener.spin_until(lambda got: len(got[EE_POSE]) == TICKS
                                and len(got[JOINT_COMMAND]) == TICKS and len(got[CLOCK]) == TICKS)
        got = listener.received
    finally:
        listener.close()
    assert not result.interrupted and result.passes == 1 and result.unmatched == ()
    assert result.published == 1 + 3 * TICKS + len(EXTRA_TIMES_NS)
    assert [m.data for m in got[SCENARIO]] == ['name: replayed']
    assert _stamps(got[EE_POSE]) == [tick * PERIOD_NS for tick in range(TICKS)]
    assert [m.data[0] for m in got[JOINT_COMMAND]] == [float(t) for t in range(TICKS)]
    assert [m.clock.nanosec for m in got[CLOCK]] == [t * PERIOD_NS for t in range(TICKS)]
    # /extra is transient-local depth 1 as recorded: a reader keeps the last one at least.
    assert got[EXTRA] and got[EXTRA][-1].data == f'x{len(EXTRA_TIMES_NS) - 1}'


def test_rate_scales_the_schedule(small_bag: Path) -> None:
    """Space messages by record time / rate, and never publish one before its time."""
    offsets = playback_offsets([0, 1_000_000, 1_000_000, 4_000_000], 4.0)
    np.testing.assert_allclose(offsets, [0.0, 0.25e-3, 0.25e-3, 1e-3])
    listener = Listener({EE_POSE: PoseStamped})
    try:
        with _replayer(small_bag, listener, rate=4.0, topics=(EE_POSE,)) as replayer:
            result = listener.play(replayer)
            listener.spin_until(lambda got: len(got[EE_POSE]) == TICKS)
    finally:
        listener.close()
    assert result.recorded_seconds == pytest.approx((TICKS - 1) * 1e-3)
    # Pacing: the last message waits for its time (a lower bound, which no load can break).
    assert result.wall_seconds >= result.recorded_seconds / 4.0
    assert result.per_topic == {EE_POSE: TICKS}


def test_loop_starts_over_until_stopped(small_bag: Path) -> None:
    """Replay the bag again and again with loop, in the same order each pass, until stop()."""
    listener = Listener({EE_POSE: PoseStamped})
    try:
        with _replayer(small_bag, listener, topics=(EE_POSE,), loop=True, rate=2.0) as replayer:
            result = listener.play(replayer, until=lambda got: len(got[EE_POSE]) > 2 * TICKS)
        stamps = _stamps(listener.received[EE_POSE])
    finally:
        listener.close()
    assert result.interrupted and result.passes >= 2
    one_pass = [tick * PERIOD_NS for tick in range(TICKS)]
    assert stamps[:2 * TICKS] == one_pass + one_pass


def test_clock_from_record_times(small_bag: Path) -> None:
    """Publish /clock from the record times with --clock, instead of the recorded /clock."""
    listener = Listener({CLOCK: Clock, EE_POSE: PoseStamped})
    try:
        with _replayer(small_bag, listener, clock=True, rate=4.0,
                       topics=(EE_POSE, CLOCK)) as replayer:
            result = listener.play(replayer)
            listener.spin_until(lambda got: len(got[CLOCK]) == TICKS)
        clocks = [m.clock.sec * 1_000_000_000 + m.clock.nanosec
                  for m in listener.received[CLOCK]]
    finally:
        listener.close()
    assert CLOCK not in result.per_topic and result.clock_messages == TICKS
    assert clocks == [tick * PERIOD_NS for tick in range(TICKS)]


def test_recorded_graph_run_replays_whole(graph_runs) -> None:
    """Replay a bag the node graph recorded: every /ee_pose in order, the latched topics too."""
    from nav_msgs.msg import Path as PathMsg
    from visualization_msgs.msg import MarkerArray

    bag, _ = graph_runs.get('scenario3', duration=2.0, tag='-first')
    recorded = [message for _, _, message in iter_messages(bag, {EE_POSE})]
    latched_counts = load_signals(bag).message_counts
    listener = Listener({EE_POSE: PoseStamped, SCENARIO: String, REFERENCE_PATH: PathMsg,
                         MARKERS: MarkerArray})
    try:
        topics = (EE_POSE, SCENARIO, REFERENCE_PATH, MARKERS)
        with _replayer(bag, listener, rate=4.0, topics=topics) as replayer:
            listener.play(replayer)
            listener.spin_until(lambda got: len(got[EE_POSE]) == len(recorded))
        got = listener.received
    finally:
        listener.close()
    assert _stamps(got[EE_POSE]) == _stamps(recorded)
    assert got[EE_POSE][-1].pose.position.x == recorded[-1].pose.position.x
    assert len(got[SCENARIO]) == 1 and 'scenario3' in got[SCENARIO][0].data
    # Latched as recorded (depth 1): at least the last one of each arrives.
    for topic in (REFERENCE_PATH, MARKERS):
        assert 1 <= len(got[topic]) <= latched_counts[topic], topic


def test_qos_follows_the_contract_and_the_bag() -> None:
    """Latch the contract's latched topics, and other topics as the bag says they were offered."""
    assert replay_qos(TopicInfo(SCENARIO, 'std_msgs/msg/String', 'cdr')).durability \
        == DurabilityPolicy.TRANSIENT_LOCAL
    control = replay_qos(TopicInfo(EE_POSE, 'geometry_msgs/msg/PoseStamped', 'cdr'))
    assert control.durability == DurabilityPolicy.VOLATILE
    assert control.depth == REPLAY_QUEUE_DEPTH
    latched = replay_qos(TopicInfo('/map', 'std_msgs/msg/String', 'cdr', (
        {'durability': 'transient_local', 'reliability': 'reliable', 'depth': 1},)))
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL and latched.depth == 1
    lossy = replay_qos(TopicInfo('/scan', 'std_msgs/msg/String', 'cdr', (
        {'durability': 'volatile', 'reliability': 'best_effort', 'depth': 5},)))
    assert lossy.reliability == ReliabilityPolicy.BEST_EFFORT


def test_cli_rejects_bad_bags_and_topics(small_bag: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 2 naming the problem for a missing bag or a topic the bag does not have."""
    assert esd_main(['replay', str(tmp_path / 'missing')]) == 2
    assert 'no such bag' in capsys.readouterr().err
    assert esd_main(['replay', str(small_bag), '--topics', '/nope']) == 2
    assert '/nope' in capsys.readouterr().err


def test_cli_replays_without_subscribers(small_bag: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    """Replay with nobody listening after --wait, and say so."""
    assert esd_main(['replay', str(small_bag), '--wait', '0', '--rate', '20',
                     '--topics', EE_POSE]) == 0
    out = capsys.readouterr().out
    assert f'published {TICKS} messages' in out
    assert f'no subscriber when playback started: {EE_POSE}' in out

"""The recorder: a rosbag2 MCAP directory that rosbags and mcap both read, closed on Ctrl-C."""

from __future__ import annotations

import os
from pathlib import Path
import signal
import time

from geometry_msgs.msg import PoseStamped
from mcap.reader import make_reader
import pytest
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from std_msgs.msg import String
import yaml

from esd_ros.bags.reader import MCAP_MAGIC, BagReader
from esd_ros.bags.writer import BagPathError
from esd_ros.contract.topics import BARRIER, EE_POSE, RECORDED_TOPICS, SCENARIO
from esd_ros.contract.units import NS_PER_S
from esd_ros.core.scenario import resolve_scenario_path
from esd_ros.ros.executors import ExecutorKind
from esd_ros.ros.graph import GraphOptions, InProcessGraph
from esd_ros.ros.messages import fill_pose
from esd_ros.ros.nodes.recorder import RecorderNode
from esd_ros.ros.qos import publisher_qos, topic_qos

MESSAGES = 200
DEADLINE_S = 10.0
# rosbag2's infinite QoS duration (the largest representable time), in ns.
INFINITE_NS = 9223372036854775807
# How the ROS graph reports an offered profile: DDS announces no history or depth (rosbag2
# records them as unknown and 0 too), and the system-default liveliness as what it resolves to.
FROM_THE_GRAPH = {'history': 'unknown', 'depth': 0, 'liveliness': 'automatic'}


def _spin_until(executor, predicate, deadline_s: float = DEADLINE_S) -> None:
    deadline = time.monotonic() + deadline_s
    while not predicate():
        assert time.monotonic() < deadline, 'condition not reached before the deadline'
        executor.spin_once(timeout_sec=0.05)


def test_round_trip_rosbags_and_mcap(context, tmp_path: Path) -> None:
    """Write every received message; rosbags and the mcap library both read them back."""
    bag = tmp_path / 'bag'
    recorder = RecorderNode(
        context=context,
        parameter_overrides=[Parameter('bag', value=str(bag)),
                             Parameter('topics', value=[EE_POSE, SCENARIO])],
    )
    source = Node('source', context=context)
    pose_pub = source.create_publisher(PoseStamped, EE_POSE, topic_qos(EE_POSE))
    scenario_pub = source.create_publisher(String, SCENARIO, topic_qos(SCENARIO))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(recorder)
    executor.add_node(source)
    try:
        _spin_until(executor, lambda: pose_pub.get_subscription_count() > 0)
        scenario_pub.publish(String(data='name: test'))
        message = PoseStamped()
        for index in range(MESSAGES):
            fill_pose(message, index * 1000, (index * 1e-3, 0.5, -0.25), (0.0, 0.0, 0.0, 1.0))
            pose_pub.publish(message)
        _spin_until(executor, lambda: recorder.message_counts[EE_POSE] == MESSAGES
                    and recorder.message_counts[SCENARIO] == 1)
    finally:
        recorder.close()
        executor.shutdown()
        recorder.destroy_node()
        source.destroy_node()

    metadata = yaml.safe_load((bag / 'metadata.yaml').read_text())
    info = metadata['rosbag2_bagfile_information']
    assert info['storage_identifier'] == 'mcap'
    assert info['message_count'] == MESSAGES + 1

    with AnyReader([bag]) as reader:
        positions = [
            reader.deserialize(raw, conn.msgtype).pose.position.x
            for conn, _, raw in reader.messages()
            if conn.topic == EE_POSE
        ]
    assert positions == [index * 1e-3 for index in range(MESSAGES)]

    mcap_files = list(bag.glob('*.mcap'))
    assert len(mcap_files) == 1
    with mcap_files[0].open('rb') as stream:
        counts: dict[str, int] = {}
        for _, channel, _ in make_reader(stream).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts == {EE_POSE: MESSAGES, SCENARIO: 1}


def test_existing_bag_path_is_rejected(context, tmp_path: Path) -> None:
    """Refuse an existing output directory before anything is recorded."""
    existing = tmp_path / 'exists'
    existing.mkdir()
    with pytest.raises(BagPathError, match='exists already'):
        RecorderNode(context=context, parameter_overrides=[Parameter('bag', value=str(existing))])


def test_ctrl_c_closes_the_bag_with_everything_received(tmp_path: Path, monkeypatch) -> None:
    """Close a whole bag (summary + metadata) holding every message received before Ctrl-C."""
    bag = tmp_path / 'interrupted'
    options = GraphOptions(
        scenario=str(resolve_scenario_path('scenario1')), bag=bag,
        executor=ExecutorKind.SINGLE_THREADED, duration=5.0,
    )
    with InProcessGraph(options) as graph:
        real_spin_once = graph.executor.spin_once

        def spin_once_then_interrupt(timeout_sec: float | None = None) -> None:
            if graph.plant.tick == 300:
                os.kill(os.getpid(), signal.SIGINT)  # a real Ctrl-C, handled by run()
            real_spin_once(timeout_sec=timeout_sec)

        monkeypatch.setattr(graph.executor, 'spin_once', spin_once_then_interrupt)
        result = graph.run()
    assert result.interrupted
    assert 300 <= result.ticks < 5000
    with AnyReader([bag]) as reader:
        recorded = {conn.topic: conn.msgcount for conn in reader.connections}
    assert {topic: n for topic, n in recorded.items() if n} == {
        topic: n for topic, n in result.message_counts.items() if n
    }
    assert recorded[EE_POSE] >= 300


def _recovered_messages(mcap_bytes: bytes) -> int:
    """Count the messages a sequential reader recovers from an MCAP cut where it stands."""
    from io import BytesIO

    from mcap.exceptions import McapError
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    count = 0
    try:
        for record in StreamReader(BytesIO(mcap_bytes), emit_chunks=False).records:
            count += isinstance(record, Message)
    except (McapError, EOFError, ValueError):
        pass  # the cut: everything before it has been counted
    return count


def test_sigkill_loses_at_most_the_flush_period(tmp_path: Path, monkeypatch) -> None:
    """Keep every message older than the flush period readable in the file, before any close."""
    from esd_ros.bags import writer as bag_writer_module
    from esd_ros.bags.writer import BagWriter

    clock = {'now': 100.0}
    monkeypatch.setattr(bag_writer_module.time, 'monotonic', lambda: clock['now'])
    writer = BagWriter(tmp_path / 'bag', flush_period_s=0.25, max_chunk_bytes=1 << 30)
    connection = writer.add_topic(SCENARIO, 'std_msgs/msg/String', topic_qos(SCENARIO))
    from rclpy.serialization import serialize_message

    payload = serialize_message(String(data='x' * 100))
    mcap = tmp_path / 'bag' / 'bag.mcap'
    for index in range(100):           # 100 messages over 1 s of (fake) wall time
        writer.write(connection, index, payload)
        clock['now'] += 0.01
    # As a SIGKILL would leave it: no close, no summary, no metadata.yaml.
    recovered = _recovered_messages(mcap.read_bytes())
    assert not (tmp_path / 'bag' / 'metadata.yaml').exists()
    assert writer.flushes >= 3
    assert recovered >= 100 - 26       # at most 0.25 s (25 messages) + the one in flight
    clock['now'] += 1.0
    writer.flush_if_due()              # the recorder's timer, while nothing arrives
    assert _recovered_messages(mcap.read_bytes()) == 100
    writer.close()
    assert (tmp_path / 'bag' / 'metadata.yaml').exists()


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM])
def test_recorder_process_closes_the_bag_on_signal(tmp_path: Path, context, signum) -> None:
    """Write metadata and every received message when the recorder executable is stopped."""
    import subprocess
    import sys

    bag = tmp_path / 'bag'
    process = subprocess.Popen(
        [sys.executable, '-m', 'esd_ros.ros.nodes.recorder', '--ros-args', '-p', f'bag:={bag}',
         '-p', f'topics:=[{EE_POSE}]'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    source = Node('source', context=context)
    publisher = source.create_publisher(PoseStamped, EE_POSE, topic_qos(EE_POSE))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(source)
    try:
        _spin_until(executor, lambda: publisher.get_subscription_count() > 0, 30.0)
        # Publish until the recorder has flushed 50 to disk: the first messages may go out
        # before its side of the reliable match is complete (volatile QoS drops those).
        message = PoseStamped()
        deadline = time.monotonic() + DEADLINE_S
        mcap = bag / 'bag.mcap'
        published = 0
        while not (mcap.exists() and _recovered_messages(mcap.read_bytes()) >= 50):
            assert time.monotonic() < deadline, 'recorder did not receive the messages'
            fill_pose(message, published, (published * 1e-3, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
            publisher.publish(message)
            published += 1
            executor.spin_once(timeout_sec=0.01)
        flushed = _recovered_messages(mcap.read_bytes())
        process.send_signal(signum)
        output, _ = process.communicate(timeout=DEADLINE_S)
    finally:
        if process.poll() is None:
            process.kill()
        executor.shutdown()
        source.destroy_node()
    assert process.returncode == 0, output
    with AnyReader([bag]) as reader:  # a whole bag: metadata.yaml and the MCAP summary
        recorded = sum(conn.msgcount for conn in reader.connections)
    assert flushed <= recorded <= published
    # The offered QoS is the publisher's, found across processes in the ROS graph.
    offered = _offered_qos(bag)[EE_POSE]
    assert offered == [{**_qos_entries(publisher.qos_profile), **FROM_THE_GRAPH}]


def _offered_qos(bag: Path) -> dict[str, list[dict]]:
    """:return: offered_qos_profiles per topic, from metadata.yaml (checked equal to MCAP's)."""
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    from_metadata = {entry['topic_metadata']['name']:
                     entry['topic_metadata']['offered_qos_profiles']
                     for entry in info['topics_with_message_count']}
    with next(bag.glob('*.mcap')).open('rb') as stream:
        summary = make_reader(stream).get_summary()
    from_channels = {channel.topic: yaml.safe_load(channel.metadata['offered_qos_profiles'])
                     for channel in summary.channels.values()}
    assert from_channels == from_metadata
    return from_metadata


def _qos_entries(profile) -> dict:
    """:return: an rclpy profile as rosbag2's metadata (v9) writes it."""
    def duration(value) -> dict:
        nanoseconds = value.nanoseconds or INFINITE_NS   # 0: unspecified, the default
        return {'sec': nanoseconds // NS_PER_S, 'nsec': nanoseconds % NS_PER_S}

    return {
        'history': profile.history.name.lower(),
        'depth': profile.depth,
        'reliability': profile.reliability.name.lower(),
        'durability': profile.durability.name.lower(),
        'deadline': duration(profile.deadline),
        'lifespan': duration(profile.lifespan),
        'liveliness': profile.liveliness.name.lower(),
        'liveliness_lease_duration': duration(profile.liveliness_lease_duration),
        'avoid_ros_namespace_conventions': profile.avoid_ros_namespace_conventions,
    }


def test_offered_qos_is_each_publishers(context, tmp_path: Path) -> None:
    """Record the QoS every publisher offers (not the recorder's), one profile per publisher."""
    bag = tmp_path / 'bag'
    recorder = RecorderNode(
        context=context,
        parameter_overrides=[Parameter('bag', value=str(bag)),
                             Parameter('topics', value=[EE_POSE, SCENARIO, BARRIER])],
    )
    # A publisher offering what the recorder does not ask for: transient-local, a lifespan and
    # a deadline (compatible with the recorder's volatile, deadline-free subscription).
    offered = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL,
                         lifespan=Duration(seconds=2), deadline=Duration(seconds=0.5))
    sources = [Node('source_a', context=context), Node('source_b', context=context)]
    pose_pub = sources[0].create_publisher(PoseStamped, EE_POSE, offered)
    scenario_pubs = [node.create_publisher(String, SCENARIO, topic_qos(SCENARIO))
                     for node in sources]
    executor = SingleThreadedExecutor(context=context)
    for node in (recorder, *sources):
        executor.add_node(node)
    try:
        _spin_until(executor, lambda: pose_pub.get_subscription_count() > 0
                    and all(pub.get_subscription_count() > 0 for pub in scenario_pubs))
        message = PoseStamped()
        fill_pose(message, 0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
        pose_pub.publish(message)
        scenario_pubs[0].publish(String(data='name: test'))
        _spin_until(executor, lambda: recorder.message_counts[EE_POSE] == 1
                    and recorder.message_counts[SCENARIO] == 1)
    finally:
        recorder.close()
        executor.shutdown()
        for node in (recorder, *sources):
            node.destroy_node()
    recorded = _offered_qos(bag)
    assert recorded[EE_POSE] == [{**_qos_entries(offered), **FROM_THE_GRAPH}]
    assert recorded[EE_POSE][0]['lifespan'] == {'sec': 2, 'nsec': 0}
    assert recorded[SCENARIO] == [{**_qos_entries(topic_qos(SCENARIO)), **FROM_THE_GRAPH}] * 2
    # Nobody publishes /barrier: the QoS the contract's publisher offers.
    assert recorded[BARRIER] == [_qos_entries(publisher_qos(BARRIER))]
    reader = BagReader(bag)
    reader.read()
    assert reader.topics[EE_POSE].offered_qos[0]['durability'] == 'transient_local'
    with AnyReader([bag]) as rosbags_reader:
        (pose,) = [conn for conn in rosbags_reader.connections if conn.topic == EE_POSE]
        assert pose.ext.offered_qos_profiles[0].durability.name == 'TRANSIENT_LOCAL'


def _absent_or_readable(bag: Path) -> str:
    """
    Check that a recorder left no bag, or one every reader opens whole.

    :param bag: the bag directory given to the recorder.
    :return: 'absent', or 'closed' with its message count.
    """
    if not bag.exists():
        return 'absent'
    assert (bag / 'metadata.yaml').is_file(), sorted(path.name for path in bag.iterdir())
    (mcap,) = bag.glob('*.mcap')
    data = mcap.read_bytes()
    assert data.startswith(MCAP_MAGIC) and data.endswith(MCAP_MAGIC), f'{mcap}: {len(data)} B'
    with mcap.open('rb') as stream:
        assert make_reader(stream).get_summary() is not None   # the footer and summary
    contents = BagReader(bag).read()
    assert not contents.truncated, contents.truncation
    with AnyReader([bag]) as reader:
        assert sum(conn.msgcount for conn in reader.connections) == contents.message_count
    return f'closed, {contents.message_count} messages'


def test_construction_cut_short_leaves_no_bag(context, tmp_path: Path, monkeypatch) -> None:
    """Create nothing when the node is interrupted while it is being built (Ctrl-C in-process)."""
    bag = tmp_path / 'bag'
    real_create = RecorderNode.create_subscription
    calls = []

    def create_then_interrupt(self, *args, **kwargs):
        calls.append(args[1])
        if len(calls) == 3:
            raise KeyboardInterrupt   # what a Ctrl-C without run_node's handlers raises
        return real_create(self, *args, **kwargs)

    monkeypatch.setattr(RecorderNode, 'create_subscription', create_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        RecorderNode(context=context, parameter_overrides=[Parameter('bag', value=str(bag))])
    assert len(calls) == 3
    assert not bag.exists()


def test_stopped_before_any_message_leaves_a_closed_bag(context, tmp_path: Path) -> None:
    """Close a whole bag, listing every topic with no message, when nothing was received."""
    bag = tmp_path / 'bag'
    recorder = RecorderNode(context=context,
                            parameter_overrides=[Parameter('bag', value=str(bag))])
    try:
        assert not bag.exists()   # created with the first message, or at the close
        recorder.close()
        recorder.close()          # idempotent
    finally:
        recorder.destroy_node()
    assert _absent_or_readable(bag) == 'closed, 0 messages'
    assert set(BagReader(bag).read().message_counts) == {spec.name for spec in RECORDED_TOPICS}


# When the signal goes out after the recorder process starts (s): in Python's start-up (the
# kernel's default action or a KeyboardInterrupt), while rclpy and the node are being built,
# and after; 'built' is right after the node says it records. Alternating SIGINT and SIGTERM.
STARTUP_MOMENTS = ((0.05, signal.SIGINT), (0.5, signal.SIGTERM), (1.0, signal.SIGINT),
                   ('built', signal.SIGTERM))


def test_recorder_stopped_during_start_up_leaves_no_bag_or_a_whole_one(
        tmp_path: Path, context) -> None:
    """Leave no directory or a closed, readable bag, whenever start-up is interrupted."""
    import subprocess
    import sys
    import threading

    source = Node('source', context=context)
    publisher = source.create_publisher(PoseStamped, EE_POSE, topic_qos(EE_POSE))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(source)
    stop = threading.Event()

    def publish() -> None:   # so that a recorder up long enough records something
        message = PoseStamped()
        tick = 0
        while not stop.is_set():
            fill_pose(message, tick, (tick * 1e-6, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
            publisher.publish(message)
            tick += 1
            executor.spin_once(timeout_sec=0.005)

    publishing = threading.Thread(target=publish, daemon=True)
    publishing.start()
    outcomes = []
    try:
        for index, (moment, signum) in enumerate(STARTUP_MOMENTS):
            bag = tmp_path / f'bag{index}'
            process = subprocess.Popen(
                [sys.executable, '-m', 'esd_ros.ros.nodes.recorder', '--ros-args',
                 '-p', f'bag:={bag}', '-p', f'topics:=[{EE_POSE}]'],
                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            )
            try:
                if moment == 'built':
                    for line in process.stdout:
                        if 'recording' in line:
                            break
                else:
                    time.sleep(moment)
                process.send_signal(signum)
                process.communicate(timeout=DEADLINE_S)
            finally:
                if process.poll() is None:
                    process.kill()
                    process.wait()
            outcomes.append((moment, signum.name, process.returncode, _absent_or_readable(bag)))
    finally:
        stop.set()
        publishing.join()
        executor.shutdown()
        source.destroy_node()
    # Each run ended by the signal (its default action, or a KeyboardInterrupt before the
    # node's handlers) or cleanly (0) once the handlers were in place; never by SIGKILL.
    assert all(code in (0, 1, -signal.SIGINT, -signal.SIGTERM) for *_, code, _ in outcomes), \
        outcomes
    # Once built, a stop closes the bag (with or without messages).
    assert outcomes[-1][2] == 0 and outcomes[-1][3].startswith('closed'), outcomes


@pytest.mark.parametrize('reliability', [ReliabilityPolicy.BEST_EFFORT,
                                         ReliabilityPolicy.RELIABLE])
def test_realtime_state_is_recorded_with_its_publishers_reliability(
    context, tmp_path: Path, reliability: ReliabilityPolicy,
) -> None:
    """A best-effort driver's /ee_pose is recorded; a reliable one's reliably (repairs losses)."""
    recorder = RecorderNode(context=context, parameter_overrides=[
        Parameter('bag', value=str(tmp_path / 'bag')), Parameter('topics', value=[EE_POSE])])
    driver = Node('endoscope_plant', context=context)   # the registry's publisher of /ee_pose
    publisher = driver.create_publisher(
        PoseStamped, 'ee_pose', QoSProfile(depth=10, reliability=reliability))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(recorder)
    executor.add_node(driver)
    try:
        # Subscribed only once the driver is there, with the reliability it offers.
        _spin_until(executor, lambda: EE_POSE in recorder.subscribed_topics)
        subscription = recorder._topic_subscriptions[EE_POSE]
        assert subscription.qos_profile.reliability == reliability
        _spin_until(executor, lambda: subscription.get_publisher_count() == 1)
        msg = PoseStamped()
        for index in range(5):
            fill_pose(msg, (index + 1) * NS_PER_S, (0.0, 0.0, 0.03), (0.0, 0.0, 0.0, 1.0))
            publisher.publish(msg)
        _spin_until(executor, lambda: recorder.message_counts[EE_POSE] == 5)
    finally:
        recorder.close()
        for node in (recorder, driver):
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
    assert BagReader(tmp_path / 'bag').read().message_counts[EE_POSE] == 5

"""The recorder: a rosbag2 MCAP directory that rosbags and mcap both read, closed on Ctrl-C."""

from __future__ import annotations

import os
from pathlib import Path
import signal
import time

from geometry_msgs.msg import PoseStamped
from mcap.reader import make_reader
import pytest
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rosbags.highlevel import AnyReader
from std_msgs.msg import String
import yaml

from esd_ros.bags.writer import BagPathError
from esd_ros.contract.topics import EE_POSE, SCENARIO
from esd_ros.core.scenario import resolve_scenario_path
from esd_ros.ros.executors import ExecutorKind
from esd_ros.ros.graph import GraphOptions, InProcessGraph
from esd_ros.ros.messages import fill_pose
from esd_ros.ros.nodes.recorder import RecorderNode
from esd_ros.ros.qos import topic_qos

MESSAGES = 200
DEADLINE_S = 10.0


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

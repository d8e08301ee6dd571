"""Integration: all five nodes in one process, lockstep, for each paper scenario."""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import pytest

from esd_ros.analysis.verify import verify_bag, verify_trajectory
from esd_ros.bags.reader import iter_messages
from esd_ros.contract.topics import (
    DIAGNOSTICS,
    EE_POSE,
    JOINT_STATES,
    LATCHED_TOPICS,
    PER_TICK_TOPICS,
    RECORDED_TOPICS,
)
from esd_ros.core.robot import JOINT_NAMES, EndoscopeRobot
from esd_ros.core.scenario import load_scenario
from esd_ros.core.sim import SimConfig, simulate
from esd_ros.ros.qos import message_class

SCENARIOS = ('scenario1', 'scenario2', 'scenario3', 'scenario4')
MIN_SWEPT_DEGREES = 340.0
MAX_MEDIAN_CLEARANCE_M = 1.5e-3
SAFETY_TOLERANCE_M = 1e-6
EQUIVALENCE_TOLERANCE_M = 1e-9


def _stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


@pytest.mark.parametrize('scenario', SCENARIOS)
def test_scenario_is_safe_and_really_cut(graph_runs, scenario: str) -> None:
    """Keep every h >= -1e-6 m while sweeping >= 340 deg around the target close to its margin."""
    bag, result = graph_runs.get(scenario)
    assert not result.interrupted
    report = verify_bag(bag)
    assert report.safe, report
    for constraint in report.constraints:
        assert constraint.min_value is not None
        assert constraint.min_value >= -SAFETY_TOLERANCE_M, constraint
    assert report.cuts, 'every paper scenario removes a tumor'
    for cut in report.cuts:
        assert cut.swept_degrees >= MIN_SWEPT_DEGREES, cut
        assert cut.median_clearance <= MAX_MEDIAN_CLEARANCE_M, cut


@pytest.mark.parametrize('scenario', SCENARIOS)
def test_every_tick_recorded_once_and_pose_is_fk(graph_runs, scenario: str) -> None:
    """Record one /ee_pose per plant tick, equal to FK(/joint_states) of the same stamp."""
    bag, result = graph_runs.get(scenario)
    robot = EndoscopeRobot()
    poses: dict[int, np.ndarray] = {}
    joints: dict[int, np.ndarray] = {}
    pose_count = 0
    for topic, _, message in iter_messages(bag, {EE_POSE, JOINT_STATES}):
        stamp = _stamp_ns(message.header)
        if topic == EE_POSE:
            pose_count += 1
            point = message.pose.position
            poses[stamp] = np.array([point.x, point.y, point.z])
        else:
            assert list(message.name) == list(JOINT_NAMES)
            joints[stamp] = np.asarray(message.position, dtype=float)
    period_ns = 1_000_000
    expected_stamps = [tick * period_ns for tick in range(result.ticks + 1)]
    assert pose_count == result.ticks + 1
    assert sorted(poses) == expected_stamps
    assert sorted(joints) == expected_stamps
    for stamp, position in poses.items():
        np.testing.assert_array_equal(position, robot.forward_kinematics(joints[stamp]))


@pytest.mark.parametrize('scenario', SCENARIOS)
def test_recorder_lost_nothing(graph_runs, scenario: str) -> None:
    """Hold every per-tick message, the latched topics and diagnostics in the bag."""
    _, result = graph_runs.get(scenario)
    counts = result.message_counts
    assert set(counts) == {spec.name for spec in RECORDED_TOPICS}
    for topic in PER_TICK_TOPICS:
        assert counts[topic] == result.ticks + 1, topic
    for topic in LATCHED_TOPICS:
        assert counts[topic] == 1, topic
    assert counts[DIAGNOSTICS] >= 5  # every node reports at t = 0 and then once per second


@pytest.mark.parametrize('scenario', SCENARIOS)
def test_node_graph_equals_pure_numpy_sim(graph_runs, scenario: str) -> None:
    """Give the same tip trajectory through the node graph as through the pure-numpy loop."""
    bag, _ = graph_runs.get(scenario)
    recorded = sorted(
        (_stamp_ns(message.header), message.pose.position)
        for _, _, message in iter_messages(bag, {EE_POSE})
    )
    graph_positions = np.array([[p.x, p.y, p.z] for _, p in recorded])
    trajectory = simulate(load_scenario(scenario), SimConfig())
    assert graph_positions.shape == trajectory.tip_positions.shape
    deviation = np.abs(graph_positions - trajectory.tip_positions).max()
    assert deviation <= EQUIVALENCE_TOLERANCE_M


def test_larger_alpha_is_less_conservative() -> None:
    """
    Reproduce the paper: on scenario 1, alpha 0.2, 0.4, 1.0 give strictly decreasing min h.

    On the pure loop, which the graph equals to 1e-9 m (tested above): two more full graph runs
    would add ~40 s and test nothing the equivalence does not.
    """
    scenario = load_scenario('scenario1')
    minima = []
    for alpha in (0.2, 0.4, 1.0):
        trajectory = simulate(scenario, SimConfig(alpha=alpha))
        report = verify_trajectory(scenario, trajectory.time_ns, trajectory.tip_positions)
        assert report.safe, alpha
        minima.append(report.constraints[0].min_value)
    assert all(value >= 0.0 for value in minima), minima
    assert minima[0] > minima[1] > minima[2], minima


def _contents(bag) -> dict[str, list]:
    by_topic: dict[str, list] = defaultdict(list)
    for topic, _, message in iter_messages(bag):
        if topic != DIAGNOSTICS:  # diagnostics carry wall-clock solve times
            by_topic[topic].append(repr(message))
    return by_topic


def test_two_runs_give_identical_messages(graph_runs) -> None:
    """Record the same message contents, topic by topic, in two runs of the same inputs."""
    first, _ = graph_runs.get('scenario3', duration=2.0, tag='-first')
    second, _ = graph_runs.get('scenario3', duration=2.0, tag='-second')
    first_contents = _contents(first)
    second_contents = _contents(second)
    assert set(first_contents) == set(second_contents)
    for topic, messages in first_contents.items():
        assert messages == second_contents[topic], topic


def test_recording_at_the_publishers_gives_the_subscribers_bag(graph_runs) -> None:
    """Record the same messages at the same record times at the publishers as by subscribing."""
    tapped, tapped_result = graph_runs.get('scenario4', duration=1.0, tag='-tapped')
    subscribed, subscribed_result = graph_runs.get(
        'scenario4', duration=1.0, tag='-subscribed', record_at_publishers=False
    )
    assert tapped_result.message_counts == subscribed_result.message_counts
    timed: list[dict[str, list]] = []
    for bag in (tapped, subscribed):
        by_topic: dict[str, list] = defaultdict(list)
        for topic, log_time_ns, message in iter_messages(bag):
            if topic == DIAGNOSTICS:
                for status in message.status:  # all but the wall-clock solve times
                    status.values = [kv for kv in status.values if not kv.key.endswith('_us')]
            by_topic[topic].append((log_time_ns, repr(message)))
        timed.append(by_topic)
    assert set(timed[0]) == set(timed[1])
    for topic, messages in timed[0].items():
        assert messages == timed[1][topic], topic


def _outside_publisher(topic: str):
    """Make a publisher in a context of its own: to the graph, one outside its process."""
    import rclpy
    from rclpy.context import Context

    from esd_ros.contract.topics import TOPICS
    from esd_ros.ros.qos import topic_qos

    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node('outside_publisher', context=context)
    publisher = node.create_publisher(message_class(TOPICS[topic].type_name), topic,
                                      topic_qos(topic))
    return context, node, publisher


def _poll(condition, what: str, timeout_s: float = 10.0) -> None:
    import time

    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


def test_a_topic_with_an_outside_publisher_is_recorded_by_subscription(tmp_path) -> None:
    """Record what a publisher outside the process sends on a per-tick topic, with the rest."""
    from geometry_msgs.msg import PointStamped
    import rclpy

    from esd_ros.contract.topics import REFERENCE
    from esd_ros.core.scenario import resolve_scenario_path
    from esd_ros.ros.graph import GraphOptions, InProcessGraph

    context, node, publisher = _outside_publisher(REFERENCE)
    injected = PointStamped()
    injected.header.frame_id = 'injected'
    try:
        options = GraphOptions(scenario=str(resolve_scenario_path('scenario1')),
                               bag=tmp_path / 'bag', duration=0.3)
        with InProcessGraph(options) as graph:
            _poll(lambda: graph.plant.count_publishers(REFERENCE) >= 2,
                  'the outside publisher was never discovered')
            sent = []

            def inject() -> None:
                if not sent and graph.plant.tick >= 100:
                    publisher.publish(injected)
                    sent.append(graph.plant.tick)

            result = graph.run(on_spin=inject)
        assert sent and result.unrecorded_foreign_topics == ()
        frames = [message.header.frame_id
                  for _, _, message in iter_messages(tmp_path / 'bag', {REFERENCE})]
        assert frames.count('injected') == 1
        assert len(frames) == result.ticks + 2  # every tick's reference and the injected one
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)


def test_an_outside_publisher_joining_during_the_run_is_reported(tmp_path) -> None:
    """Say which topic recorded at the publishers got an outside publisher during the run."""
    import rclpy

    from esd_ros.contract.topics import REFERENCE
    from esd_ros.core.scenario import resolve_scenario_path
    from esd_ros.ros.graph import GraphOptions, InProcessGraph

    outside: list = []
    try:
        options = GraphOptions(scenario=str(resolve_scenario_path('scenario1')),
                               bag=tmp_path / 'bag', duration=3.0)
        with InProcessGraph(options) as graph:

            def join() -> None:
                if not outside and graph.plant.tick >= 100:
                    outside.extend(_outside_publisher(REFERENCE))

            result = graph.run(on_spin=join)
        assert result.unrecorded_foreign_topics == (REFERENCE,)
    finally:
        if outside:
            outside[1].destroy_node()
            rclpy.shutdown(context=outside[0])

"""
Fail-closed watchdogs (realtime): a stopped input gives the safe output within the timeout.

Each test runs one node in realtime mode on its own timer, feeds it from a publisher node at the
same rate, stops one publisher and checks, on the node clock (header stamps, or receive times
for /joint_command), that the output is zero from ``input_timeout`` (plus at most two periods)
after the last message on, and stays zero. Polls with deadlines; no fixed sleeps.
"""

from __future__ import annotations

from collections.abc import Callable
import time

from geometry_msgs.msg import PoseStamped, TwistStamped
import pytest
import rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from esd_ros.executors import ExecutorKind, make_executor
from esd_ros.messages import fill_pose, fill_twist, stamp_to_ns
from esd_ros.model.robot import JOINT_NAMES
from esd_ros.nodes.common import FilterNodeStatus
from esd_ros.nodes.endoscope_plant import EndoscopePlantNode
from esd_ros.nodes.safety_filter import SafetyFilterNode
from esd_ros.nodes.velocity_controller import VelocityControllerNode
from esd_ros.topics import (
    DESIRED_TWIST,
    EE_POSE,
    JOINT_COMMAND,
    JOINT_STATES,
    SAFE_TWIST,
    topic_qos,
)

RATE_HZ = 200.0
PERIOD_NS = 5_000_000
TIMEOUT_S = 0.05
TIMEOUT_NS = 50_000_000
DEADLINE_S = 20.0
SAFE_POSITION = (0.0075, 0.0, 0.032)   # scenario1: 4.5 mm outside the margin
AWAY = (1e-3, 0.0, 0.0)                # moving away from the tumor: the filter passes it
REALTIME = [Parameter('rate_hz', value=RATE_HZ), Parameter('input_timeout', value=TIMEOUT_S)]
STALL_GAP_NS = 1.5 * PERIOD_NS
PROBE_DEPTH = 1000  # the plant publishes every state of a catch-up burst: keep them all


class Source(Node):
    """Publishes one topic at RATE_HZ from a message factory of the node-clock time."""

    def __init__(self, context: Context, name: str, message_type: type, topic: str,
                 make: Callable[[object, int], None]) -> None:
        super().__init__(f'source_{name}', context=context)
        self._publisher = self.create_publisher(message_type, topic, topic_qos(topic))
        self._msg = message_type()
        self._make = make
        self.last_stamp_ns: int | None = None
        self._timer = self.create_timer(1.0 / RATE_HZ, self._tick)

    def _tick(self) -> None:
        now_ns = self.get_clock().now().nanoseconds
        self._make(self._msg, now_ns)
        self._publisher.publish(self._msg)
        self.last_stamp_ns = now_ns

    def stop(self) -> int:
        """Stop publishing; return the node-clock time of the last message."""
        self._timer.cancel()
        return self.last_stamp_ns

    def restart(self) -> None:
        """Publish again."""
        self._timer.reset()


class Probe(Node):
    """Records (time, value) of one topic: the header stamp, or the receive time."""

    def __init__(self, context: Context, message_type: type, topic: str,
                 value: Callable[[object], object], stamped: bool = True) -> None:
        super().__init__('probe', context=context)
        self.samples: list[tuple[int, object]] = []
        self._value = value
        self._stamped = stamped
        self.create_subscription(message_type, topic, self._on_message,
                                 topic_qos(topic, depth=PROBE_DEPTH))

    def _on_message(self, msg: object) -> None:
        when = (stamp_to_ns(msg.header.stamp) if self._stamped
                else self.get_clock().now().nanoseconds)
        self.samples.append((when, self._value(msg)))

    def after(self, time_ns: int) -> list[tuple[int, object]]:
        """:return: the samples at or after a time."""
        return [sample for sample in self.samples if sample[0] >= time_ns]


@pytest.fixture
def graph():
    """Give an explicit context and events executor: yields (context, add, spin_until)."""
    context = Context()
    rclpy.init(context=context)
    executor = make_executor(ExecutorKind.EVENTS, context=context)
    nodes: list[Node] = []

    def add(node: Node) -> Node:
        nodes.append(node)
        executor.add_node(node)
        return node

    def spin_until(predicate: Callable[[], bool], what: str) -> None:
        deadline = time.monotonic() + DEADLINE_S
        while not predicate():
            assert time.monotonic() < deadline, f'not reached before the deadline: {what}'
            executor.spin_once(timeout_sec=0.01)

    try:
        yield context, add, spin_until
    finally:
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)


def _assert_fail_closed(probe: Probe, last_input_ns: int, is_zero: Callable[[object], bool],
                        *, allowance_ns: int = 2 * PERIOD_NS) -> None:
    """Check: zero within the timeout plus the allowance after the last input, and ever after."""
    expiry = last_input_ns + TIMEOUT_NS
    after = probe.after(expiry + allowance_ns)
    assert after and all(is_zero(value) for _, value in after), after[:5]
    zeros = [when for when, value in probe.after(last_input_ns) if is_zero(value)]
    first_zero = zeros[0]
    earlier = [when for when, _ in probe.samples if when < first_zero]
    stalled = bool(earlier) and first_zero - earlier[-1] > STALL_GAP_NS
    # A stall of the whole process (this machine is shared) delays the tick itself; the tick
    # that ends it is zero all the same (checked above).
    assert first_zero <= expiry + allowance_ns or stalled, (
        f'first zero {(first_zero - last_input_ns) / 1e6:.1f} ms after the last input')


def _pose_source(context: Context) -> Source:
    return Source(context, 'pose', PoseStamped, EE_POSE,
                  lambda msg, now: (fill_pose(msg, now, SAFE_POSITION, (0.0, 0.0, 0.0, 1.0)),
                                    setattr(msg.header, 'frame_id', 'base_link')))


def _twist_source(context: Context, topic: str, linear=AWAY) -> Source:
    return Source(context, topic.strip('/'), TwistStamped, topic,
                  lambda msg, now: (fill_twist(msg, now, linear),
                                    setattr(msg.header, 'frame_id', 'base_link')))


def _linear(msg: TwistStamped) -> tuple[float, float, float]:
    return (msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z)


@pytest.mark.parametrize('stopped', [DESIRED_TWIST, EE_POSE])
def test_filter_publishes_zero_velocity_while_an_input_is_stale(graph, stopped: str) -> None:
    """Hold zero velocity (STALE_INPUT) from input_timeout after an input stops, then resume."""
    context, add, spin_until = graph
    node = add(SafetyFilterNode(context=context, parameter_overrides=[
        Parameter('scenario', value='scenario1'), *REALTIME]))
    sources = {EE_POSE: add(_pose_source(context)),
               DESIRED_TWIST: add(_twist_source(context, DESIRED_TWIST))}
    probe = add(Probe(context, TwistStamped, SAFE_TWIST, _linear))
    spin_until(lambda: sum(value == AWAY for _, value in probe.samples) >= 10,
               'the filter passes the desired velocity')
    last = sources[stopped].stop()
    spin_until(lambda: len(probe.after(last + TIMEOUT_NS + 2 * PERIOD_NS)) >= 10,
               'ten ticks after the timeout')
    _assert_fail_closed(probe, last, lambda value: value == (0.0, 0.0, 0.0))
    assert node.last_status is FilterNodeStatus.STALE_INPUT
    # Fresh input again: the filter follows it again.
    resumed = node.get_clock().now().nanoseconds
    sources[stopped].restart()
    spin_until(lambda: any(value == AWAY for _, value in probe.after(resumed)),
               'the filter resumes')


def test_filter_rejects_a_realtime_input_from_the_future_or_the_wrong_frame(graph) -> None:
    """Hold zero velocity (INVALID_INPUT) on a pose stamped 1 s ahead or in another frame."""
    context, add, spin_until = graph
    node = add(SafetyFilterNode(context=context, parameter_overrides=[
        Parameter('scenario', value='scenario1'), *REALTIME]))
    add(_twist_source(context, DESIRED_TWIST))
    add(Source(context, 'pose', PoseStamped, EE_POSE,
               lambda msg, now: (fill_pose(msg, now + 1_000_000_000, SAFE_POSITION,
                                           (0.0, 0.0, 0.0, 1.0)),
                                 setattr(msg.header, 'frame_id', 'base_link'))))
    add(Source(context, 'pose_map', PoseStamped, EE_POSE,
               lambda msg, now: (fill_pose(msg, now, SAFE_POSITION, (0.0, 0.0, 0.0, 1.0)),
                                 setattr(msg.header, 'frame_id', 'map'))))
    probe = add(Probe(context, TwistStamped, SAFE_TWIST, _linear))
    counts = node._rejections.counts
    spin_until(lambda: counts.get('rejected_ee_pose_stamp', 0) >= 5
               and counts.get('rejected_ee_pose_frame', 0) >= 5, 'both rejections counted')
    assert probe.samples and all(value == (0.0, 0.0, 0.0) for _, value in probe.samples)
    assert node.last_status in (FilterNodeStatus.INVALID_INPUT, FilterNodeStatus.STALE_INPUT)
    assert node._status_counts[FilterNodeStatus.INVALID_INPUT] > 0


def _joint_state_source(context: Context) -> Source:
    def make(msg: JointState, now: int) -> None:
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(now, 1_000_000_000)
        msg.name = list(JOINT_NAMES)
        msg.position = [0.003, 0.0, 0.0]
        msg.velocity = [1e-3, 0.0, 0.0]   # moving: a nonzero damping effort

    return Source(context, 'joint_states', JointState, JOINT_STATES, make)


@pytest.mark.parametrize('stopped', [SAFE_TWIST, JOINT_STATES])
def test_controller_publishes_zero_effort_while_an_input_is_stale(graph, stopped: str) -> None:
    """Command zero effort from input_timeout after /safe_twist or /joint_states stops."""
    context, add, spin_until = graph
    add(VelocityControllerNode(context=context, parameter_overrides=REALTIME))
    sources = {SAFE_TWIST: add(_twist_source(context, SAFE_TWIST, (0.0, 0.0, 0.0))),
               JOINT_STATES: add(_joint_state_source(context))}
    probe = add(Probe(context, Float64MultiArray, JOINT_COMMAND,
                      lambda msg: tuple(msg.data), stamped=False))
    spin_until(lambda: sum(value[0] < 0.0 for _, value in probe.samples) >= 10,
               'the controller damps the motion')
    last = sources[stopped].stop()
    spin_until(lambda: len(probe.after(last + TIMEOUT_NS + 2 * PERIOD_NS)) >= 10,
               'ten ticks after the timeout')
    # Receive times lag the controller's tick by the transport: one more period of allowance.
    _assert_fail_closed(probe, last, lambda value: value == (0.0, 0.0, 0.0),
                        allowance_ns=3 * PERIOD_NS)


def test_plant_applies_zero_effort_while_the_command_is_stale(graph) -> None:
    """Apply zero effort from input_timeout after /joint_command stops, and keep stepping."""
    context, add, spin_until = graph
    plant = add(EndoscopePlantNode(context=context, parameter_overrides=[
        Parameter('scenario', value='scenario1'), Parameter('wait_for_graph', value=False),
        *REALTIME]))

    def make(msg: Float64MultiArray, now: int) -> None:
        msg.data = [1e-5, 0.0, 0.0]

    source = add(Source(context, 'command', Float64MultiArray, JOINT_COMMAND, make))
    probe = add(Probe(context, JointState, JOINT_STATES, lambda msg: tuple(msg.effort)))
    spin_until(lambda: sum(value[0] == 1e-5 for _, value in probe.samples) >= 10,
               'the plant applies the command')
    last = source.stop()
    spin_until(lambda: len(probe.after(last + TIMEOUT_NS + 2 * PERIOD_NS)) >= 10,
               'ten ticks after the timeout')
    # A state stamped t_k was integrated with the effort decided at its tick (~t_k).
    _assert_fail_closed(probe, last, lambda value: value == (0.0, 0.0, 0.0))
    assert plant._zero_effort_steps >= 10
    if plant._dropped_periods == 0:   # every period integrated and published, on the grid
        ticks = [when for when, _ in probe.samples]
        gaps = [later - earlier for earlier, later in zip(ticks, ticks[1:], strict=False)]
        assert set(gaps) == {PERIOD_NS}, sorted(set(gaps))

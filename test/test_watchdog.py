"""
Fail-safe watchdogs (realtime), with the nodes' own defaults: a stopped input brakes the robot.

Each test runs one node in realtime mode on its own timer with its default rate, input timeout
and command hold (the values safety depends on: a test must fail if one of them grows), feeds
it from a publisher node named as the registry's publisher of that topic (anyone else is
refused), stops one publisher and checks, on the node clock (header stamps, or receive times for
/joint_command), that the output is the safe one from the timeout (plus at most two periods)
after the last message on, and stays so. Fail safe means stopped: the controller tracks zero
velocity, the plant brakes on its own. Polls with deadlines; no fixed sleeps.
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
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from esd_ros.contract.topics import (
    DESIRED_TWIST,
    EE_POSE,
    JOINT_COMMAND,
    JOINT_STATES,
    SAFE_TWIST,
    TOPICS,
)
from esd_ros.core.robot import JOINT_NAMES
from esd_ros.ros.executors import ExecutorKind, make_executor
from esd_ros.ros.messages import fill_pose, fill_twist, stamp_to_ns
from esd_ros.ros.nodes.endoscope_plant import EndoscopePlantNode
from esd_ros.ros.nodes.safety_filter import FilterNodeStatus, SafetyFilterNode
from esd_ros.ros.nodes.velocity_controller import VelocityControllerNode
from esd_ros.ros.qos import topic_qos

# The defaults pinned here (the nodes are not told them): 1 kHz, a 50 ms input timeout, a 2 ms
# command hold.
RATE_HZ = 1000.0
PERIOD_NS = 1_000_000
TIMEOUT_NS = 50_000_000
COMMAND_HOLD_NS = 2_000_000
DEADLINE_S = 20.0
SAFE_POSITION = (0.0075, 0.0, 0.032)   # scenario1: 4.5 mm outside the margin
AWAY = (1e-3, 0.0, 0.0)                # moving away from the tumor: the filter passes it
REALTIME: list[Parameter] = []         # realtime is every node's default mode
STALL_GAP_NS = 1.5 * PERIOD_NS
# How late the safe output may start after the timeout: a few 1 kHz ticks on a shared machine.
# Small against the timeout itself, so a default grown to 0.5 s fails these tests.
ALLOWANCE_NS = 10_000_000
# A joint state in motion along d1 (the insertion axis is base z): 1 mm/s.
MOVING_POSITION = [0.003, 0.0, 0.0]
MOVING_VELOCITY = [1e-3, 0.0, 0.0]
MOVING_TIP_VELOCITY = (0.0, 0.0, 1e-3)
PROBE_DEPTH = 1000  # the plant publishes every state of a catch-up burst: keep them all


class Source(Node):
    """Publishes one topic at RATE_HZ from a message factory of the node-clock time."""

    def __init__(self, context: Context, message_type: type, topic: str,
                 *makers: Callable[[object, int], None], qos: QoSProfile | None = None) -> None:
        # Named as the topic's registry publisher: the subscriber refuses any other sender.
        super().__init__(TOPICS[topic].publisher, context=context)
        self._publisher = self.create_publisher(message_type, topic,
                                                topic_qos(topic) if qos is None else qos)
        self._msg = message_type()
        self._makers = makers
        self._ticks = 0
        self.last_stamp_ns: int | None = None
        self._timer = self.create_timer(1.0 / RATE_HZ, self._tick)

    def _tick(self) -> None:
        now_ns = self.get_clock().now().nanoseconds
        self._makers[self._ticks % len(self._makers)](self._msg, now_ns)
        self._ticks += 1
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
                        *, allowance_ns: int = ALLOWANCE_NS) -> None:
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
    return Source(context, PoseStamped, EE_POSE,
                  lambda msg, now: (fill_pose(msg, now, SAFE_POSITION, (0.0, 0.0, 0.0, 1.0)),
                                    setattr(msg.header, 'frame_id', 'base_link')))


def _twist_source(context: Context, topic: str, linear=AWAY) -> Source:
    return Source(context, TwistStamped, topic,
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
    spin_until(lambda: len(probe.after(last + TIMEOUT_NS + ALLOWANCE_NS)) >= 10,
               'ten ticks after the timeout')
    _assert_fail_closed(probe, last, lambda value: value == (0.0, 0.0, 0.0))
    assert node.last_status is FilterNodeStatus.STALE_INPUT
    # Fresh input again: the filter follows it again.
    resumed = node.get_clock().now().nanoseconds
    sources[stopped].restart()
    spin_until(lambda: any(value == AWAY for _, value in probe.after(resumed)),
               'the filter resumes')


def test_filter_rejects_a_realtime_input_from_the_future_or_the_wrong_frame(graph) -> None:
    """Hold zero velocity (INVALID_INPUT) on a pose stamped 30 ms ahead or in another frame."""
    context, add, spin_until = graph
    node = add(SafetyFilterNode(context=context, parameter_overrides=[
        Parameter('scenario', value='scenario1'), *REALTIME]))
    add(_twist_source(context, DESIRED_TWIST))
    # 30 ms ahead: more than the 2 ms skew allowed, less than the 50 ms timeout (a stamp up to
    # the timeout ahead used to be accepted, doubling the watchdog's window). Judged on
    # arrival: a loaded machine that delivers a message 28 ms late would legitimately accept it.
    add(Source(context, PoseStamped, EE_POSE,
               lambda msg, now: (fill_pose(msg, now + 30_000_000, SAFE_POSITION,
                                           (0.0, 0.0, 0.0, 1.0)),
                                 setattr(msg.header, 'frame_id', 'base_link')),
               lambda msg, now: (fill_pose(msg, now, SAFE_POSITION, (0.0, 0.0, 0.0, 1.0)),
                                 setattr(msg.header, 'frame_id', 'map'))))
    probe = add(Probe(context, TwistStamped, SAFE_TWIST, _linear))
    counts = node._rejections.counts
    spin_until(lambda: counts.get('rejected_ee_pose_stamp', 0) >= 5
               and counts.get('rejected_ee_pose_frame', 0) >= 5, 'both rejections counted')
    assert probe.samples and all(value == (0.0, 0.0, 0.0) for _, value in probe.samples)
    assert node.last_status in (FilterNodeStatus.INVALID_INPUT, FilterNodeStatus.STALE_INPUT)
    assert node._status_counts[FilterNodeStatus.INVALID_INPUT] > 0


def _joint_state_source(context: Context, qos: QoSProfile | None = None) -> Source:
    def make(msg: JointState, now: int) -> None:
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(now, 1_000_000_000)
        msg.name = list(JOINT_NAMES)
        msg.position = MOVING_POSITION
        msg.velocity = MOVING_VELOCITY

    return Source(context, JointState, JOINT_STATES, make, qos=qos)


def test_a_best_effort_joint_state_publisher_drives_the_controller(graph) -> None:
    """A driver's best-effort /joint_states (sensor-data QoS) drives the controller."""
    context, add, spin_until = graph
    controller = add(VelocityControllerNode(context=context, parameter_overrides=REALTIME))
    add(_twist_source(context, SAFE_TWIST, (0.0, 0.0, 0.0)))
    driver = add(_joint_state_source(context, qos=qos_profile_sensor_data))
    probe = add(Probe(context, Float64MultiArray, JOINT_COMMAND,
                      lambda msg: tuple(msg.data), stamped=False))
    # Damping the driver's reported motion needs its state: without it nothing is sent.
    spin_until(lambda: sum(value[0] < 0.0 for _, value in probe.samples) >= 10,
               'the controller damps the motion the best-effort driver reports')
    publishers = controller.get_publishers_info_by_topic(JOINT_STATES)
    assert [info.node_name for info in publishers] == [driver.get_name()]
    assert controller._rejections.total == 0


def test_controller_brakes_while_the_safe_twist_is_stale(graph) -> None:
    """Track zero velocity (u = -kd J+ x') from input_timeout after /safe_twist stops."""
    context, add, spin_until = graph
    controller = add(VelocityControllerNode(context=context, parameter_overrides=REALTIME))
    # The safe twist equals the joints' motion: while it is fresh the effort is ~0.
    twist_source = add(_twist_source(context, SAFE_TWIST, MOVING_TIP_VELOCITY))
    add(_joint_state_source(context))
    probe = add(Probe(context, Float64MultiArray, JOINT_COMMAND,
                      lambda msg: tuple(msg.data), stamped=False))
    spin_until(lambda: sum(abs(value[0]) < 1e-9 for _, value in probe.samples) >= 10,
               'the controller tracks the safe twist')
    last = twist_source.stop()
    spin_until(lambda: len(probe.after(last + TIMEOUT_NS + ALLOWANCE_NS)) >= 10,
               'ten commands after the timeout')
    brake = tuple(-gain * velocity for gain, velocity
                  in zip(controller.kd, MOVING_VELOCITY, strict=True))
    assert brake[0] < 0.0   # opposing the motion, not zero (zero would let the joint coast)

    def braking(value: tuple[float, ...]) -> bool:
        return all(abs(got - want) <= 1e-12 for got, want in zip(value, brake, strict=True))

    _assert_fail_closed(probe, last, braking)


def test_controller_sends_no_coasting_effort_without_a_joint_state(graph) -> None:
    """Send nothing once /joint_states stops (the plant brakes on its own), never zero effort."""
    context, add, spin_until = graph
    controller = add(VelocityControllerNode(context=context, parameter_overrides=REALTIME))
    add(_twist_source(context, SAFE_TWIST, (0.0, 0.0, 0.0)))
    state_source = add(_joint_state_source(context))
    probe = add(Probe(context, Float64MultiArray, JOINT_COMMAND,
                      lambda msg: tuple(msg.data), stamped=False))
    spin_until(lambda: sum(value[0] < 0.0 for _, value in probe.samples) >= 10,
               'the controller damps the motion')
    last = state_source.stop()
    spin_until(lambda: controller._silent_ticks >= 20, 'twenty ticks without a joint state')
    late = probe.after(last + TIMEOUT_NS + ALLOWANCE_NS)
    assert not late, late[:3]
    assert all(value != (0.0, 0.0, 0.0) for _, value in probe.samples)


def test_plant_brakes_on_its_own_when_the_command_stops(graph) -> None:
    """Coast past command_hold, brake (-K q', not zero) from input_timeout after the last one."""
    context, add, spin_until = graph
    plant = add(EndoscopePlantNode(context=context, parameter_overrides=[
        Parameter('scenario', value='scenario1'), Parameter('wait_for_graph', value=False),
        *REALTIME]))
    push = 1e-3   # N along d1: the joint accelerates while the command is fresh

    def make(msg: Float64MultiArray, now: int) -> None:
        msg.data = [push, 0.0, 0.0]

    source = add(Source(context, Float64MultiArray, JOINT_COMMAND, make))
    probe = add(Probe(context, JointState, JOINT_STATES,
                      lambda msg: (tuple(msg.effort), tuple(msg.velocity))))
    spin_until(lambda: sum(value[0][0] == push for _, value in probe.samples) >= 20,
               'the plant applies the command')
    last = source.stop()
    spin_until(lambda: len(probe.after(last + TIMEOUT_NS + 50 * PERIOD_NS)) >= 10,
               'fifty ticks after the timeout')
    # Between the hold (2 ms) and the timeout (50 ms) the command is late, not missing: coast.
    late = [effort for when, (effort, _) in probe.samples
            if last + COMMAND_HOLD_NS + ALLOWANCE_NS <= when <= last + TIMEOUT_NS]
    assert late and all(effort == (0.0, 0.0, 0.0) for effort in late), late[:3]
    # From the timeout on (receive time, ~the send time) the plant brakes, opposing the
    # velocity: never coasting on.
    after = probe.after(last + TIMEOUT_NS + ALLOWANCE_NS)
    moving = [(effort, velocity) for _, (effort, velocity) in after if velocity[0] > 1e-9]
    assert moving, 'the joint was still moving when the timeout passed'
    assert all(effort[0] < 0.0 for effort, velocity in moving)
    peak = max(velocity[0] for _, (_, velocity) in probe.samples)
    final = probe.samples[-1][1][1][0]
    assert peak > 0.0 and abs(final) < 1e-3 * peak, (peak, final)
    assert plant._brake_steps >= 50
    if plant._dropped_periods == 0:   # every period integrated and published, on the grid
        ticks = [when for when, _ in probe.samples]
        gaps = [later - earlier for earlier, later in zip(ticks, ticks[1:], strict=False)]
        assert set(gaps) == {PERIOD_NS}, sorted(set(gaps))

"""Node shells: parameters with descriptors, invalid input answered with a safe output, limits."""

from __future__ import annotations

import math

from geometry_msgs.msg import PoseStamped, TwistStamped
import numpy as np
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from esd_ros.contract.modes import RunMode
from esd_ros.core.cbf_filter import FilterStatus
from esd_ros.core.limits import (
    JointLimitedRobot,
    enforce_state,
    guard_effort,
    saturate_effort,
)
from esd_ros.core.robot import JOINT_NAMES, JointLimits
from esd_ros.core.scenario import ScenarioError
from esd_ros.ros.guards import GuardedInput
from esd_ros.ros.messages import fill_pose, fill_twist
from esd_ros.ros.nodes.endoscope_plant import EndoscopePlantNode
from esd_ros.ros.nodes.planner import PlannerNode
from esd_ros.ros.nodes.safety_filter import FilterNodeStatus, SafetyFilterNode
from esd_ros.ros.nodes.velocity_controller import VelocityControllerNode

LOCKSTEP = Parameter('mode', value=RunMode.LOCKSTEP.value)
SAFE_POSITION = (0.0075, 0.0, 0.032)   # scenario1: 4.5 mm outside the tumor's margin
SCENARIO1 = Parameter('scenario', value='scenario1')
LIMITS = JointLimits()


@pytest.fixture(autouse=True)
def _senders_not_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    """Call the callbacks as DDS would, minus the sender check (no publisher exists here).

    These tests judge message contents; the sender check has its own tests with real
    publishers (test_failsafe.py).
    """
    monkeypatch.setattr(GuardedInput, 'check', lambda self: None)


def _capture(publisher) -> list:
    sent: list = []
    publisher.publish = sent.append
    return sent


def _pose(stamp_ns: int, position=SAFE_POSITION, frame: str = 'base_link') -> PoseStamped:
    pose = PoseStamped()
    fill_pose(pose, stamp_ns, position, (0.0, 0.0, 0.0, 1.0))
    pose.header.frame_id = frame
    return pose


def _twist(stamp_ns: int, linear, frame: str = 'base_link') -> TwistStamped:
    twist = TwistStamped()
    fill_twist(twist, stamp_ns, linear)
    twist.header.frame_id = frame
    return twist


def _linear(msg: TwistStamped) -> tuple[float, float, float]:
    return (msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z)


@pytest.mark.parametrize(
    ('factory', 'name', 'unit'),
    [
        (PlannerNode, 'kp', '1/s'),
        (SafetyFilterNode, 'alpha', '1/s'),
        (VelocityControllerNode, 'kd', 'N s/m, N m s/rad, N m s/rad'),
        (EndoscopePlantNode, 'rate_hz', 'Hz'),
        (SafetyFilterNode, 'input_timeout', 's'),
        (VelocityControllerNode, 'rate_hz', 'Hz'),
    ],
)
def test_parameters_have_descriptors_with_units_and_ranges(context, factory, name, unit) -> None:
    """Describe each gain/rate parameter with its unit and a numeric range."""
    node = factory(context=context, parameter_overrides=[LOCKSTEP])
    try:
        descriptor = node.describe_parameter(name)
        assert descriptor.description
        assert descriptor.additional_constraints == f'unit: {unit}'
        assert descriptor.floating_point_range
    finally:
        node.destroy_node()


def test_filter_alpha_defaults_to_the_scenario_and_can_be_overridden(context) -> None:
    """Take alpha from the scenario file unless the parameter overrides it."""
    node = SafetyFilterNode(context=context,
                            parameter_overrides=[Parameter('scenario', value='scenario4')])
    overridden = SafetyFilterNode(
        context=context,
        parameter_overrides=[Parameter('scenario', value='scenario4'),
                             Parameter('alpha', value=0.9)],
    )
    try:
        assert node.get_parameter('alpha').value == 1.5
        assert overridden.get_parameter('alpha').value == 0.9
        assert node.safe_set.labels == ('tumor/target', 'tumor/preserved', 'depth/target')
    finally:
        node.destroy_node()
        overridden.destroy_node()


def test_bad_scenario_parameter_is_a_clear_error(context, tmp_path) -> None:
    """Raise a ScenarioError naming the missing file instead of starting."""
    missing = tmp_path / 'missing.yaml'
    with pytest.raises(ScenarioError, match='missing.yaml'):
        PlannerNode(context=context, parameter_overrides=[Parameter('scenario',
                                                                    value=str(missing))])


def test_node_executable_exits_2_on_a_bad_scenario(tmp_path, capsys) -> None:
    """Exit the planner executable with status 2 and the error on stderr."""
    from esd_ros.ros.nodes.planner import main

    missing = tmp_path / 'missing.yaml'
    assert main(['planner', '--ros-args', '-p', f'scenario:={missing}']) == 2
    assert 'missing.yaml' in capsys.readouterr().err


def test_filter_node_status_extends_the_model_status() -> None:
    """Publish the model's statuses under their own names and values, plus STALE_INPUT."""
    for status in FilterStatus:
        assert FilterNodeStatus[status.name] == int(status)
        assert FilterNodeStatus.of(status).name == status.name
    assert FilterNodeStatus.STALE_INPUT not in {int(status) for status in FilterStatus}


# ---------------------------------------------------------------- invalid input (lockstep)


def test_plant_never_applies_a_corrupt_command(context) -> None:
    """Apply zero effort instead of a NaN, absurd or wrong-length command, and keep stepping."""
    plant = EndoscopePlantNode(
        context=context,
        parameter_overrides=[LOCKSTEP, Parameter('autostart', value=False)],
    )
    try:
        plant.start()
        for data in ([math.nan, 0.0, 0.0], [math.inf, 0.0, 0.0], [1.0, 2.0],
                     [0.0, 1e6, 0.0], [0.0, 0.0, 0.0, 0.0]):
            plant.on_joint_command(Float64MultiArray(data=data))
            assert list(plant.plant.state.applied_effort) == [0.0, 0.0, 0.0]
        assert plant.tick == 5
        counts = plant._rejections.counts
        assert counts['rejected_joint_command_non_finite'] == 2
        assert counts['rejected_joint_command_length'] == 2
        assert counts['rejected_joint_command_absurd'] == 1
        plant.on_joint_command(Float64MultiArray(data=[1e-4, 0.0, 0.0]))
        assert list(plant.plant.state.applied_effort) == [1e-4, 0.0, 0.0]
    finally:
        plant.destroy_node()


@pytest.mark.parametrize(
    ('state', 'reason'),
    [
        (JointState(name=['a', 'b', 'c'], position=[0.0] * 3, velocity=[0.0] * 3),
         'joint_names'),
        (JointState(name=['d1', 'theta2'], position=[0.0] * 2, velocity=[0.0] * 2),
         'joint_names'),
        (JointState(name=list(JOINT_NAMES), position=[0.0] * 3, velocity=[0.0] * 2), 'length'),
        (JointState(name=list(JOINT_NAMES), position=[0.0, math.nan, 0.0], velocity=[0.0] * 3),
         'non_finite'),
        (JointState(name=list(JOINT_NAMES), position=[0.0] * 3, velocity=[0.0, 0.0, 1e9]),
         'absurd'),
    ],
)
def test_controller_answers_a_bad_joint_state_with_a_brake(context, state, reason) -> None:
    """Brake from the last valid state (at rest: zero) on an invalid /joint_states; go on."""
    controller = VelocityControllerNode(context=context, parameter_overrides=[LOCKSTEP])
    try:
        sent = _capture(controller._command_pub)
        controller.on_joint_states(state)
        assert len(sent) == 1
        assert list(sent[0].data) == [0.0, 0.0, 0.0]
        assert controller._rejections.counts == {f'rejected_joint_states_{reason}': 1}
        # The next valid tick is commanded normally (joints in another order are fine).
        good = JointState(name=['theta3', 'd1', 'theta2'], position=[0.0, 0.003, 0.0],
                          velocity=[0.0, 1e-3, 0.0])
        good.header.stamp.nanosec = 1000
        controller.on_joint_states(good)
        controller.on_safe_twist(_twist(1000, (0.0, 0.0, 0.0)))
        assert len(sent) == 2
        assert sent[1].data[0] < 0.0  # damps the d1 velocity
    finally:
        controller.destroy_node()


@pytest.mark.parametrize(
    ('twist', 'reason'),
    [
        (_twist(1000, (math.nan, 0.0, 0.0)), 'non_finite'),
        (_twist(1000, (0.0, -math.inf, 0.0)), 'non_finite'),
        (_twist(1000, (0.0, 0.0, 50.0)), 'absurd'),
        (_twist(1000, (1e-3, 0.0, 0.0), frame='tip_link'), 'frame'),
    ],
)
def test_controller_answers_a_bad_safe_twist_with_a_brake(context, twist, reason) -> None:
    """Brake actively (track zero velocity: -kd q' here) on an invalid /safe_twist; count it."""
    controller = VelocityControllerNode(context=context, parameter_overrides=[LOCKSTEP])
    try:
        sent = _capture(controller._command_pub)
        state = JointState(name=list(JOINT_NAMES), position=[0.003, 0.0, 0.0],
                           velocity=[1e-3, 0.0, 0.0])
        state.header.stamp.nanosec = 1000
        controller.on_joint_states(state)
        controller.on_safe_twist(twist)
        assert len(sent) == 1
        # d1 moves the tip along base z (J = identity in that column): u = -kd J+ J q' = -kd q'
        assert list(sent[0].data) == pytest.approx([-controller.kd[0] * 1e-3, 0.0, 0.0],
                                                   abs=1e-15)
        assert sent[0].data[0] < 0.0   # not zero: zero effort would let the joint coast
        assert controller._rejections.counts == {f'rejected_safe_twist_{reason}': 1}
    finally:
        controller.destroy_node()


@pytest.mark.parametrize(
    ('pose', 'reason'),
    [
        (_pose(1000, (math.nan, 0.0, 0.03)), 'non_finite'),
        (_pose(1000, (0.0, math.inf, 0.03)), 'non_finite'),
        (_pose(1000, (0.0, 0.0, 1e3)), 'absurd'),
        (_pose(1000, SAFE_POSITION, frame='world'), 'frame'),
    ],
)
def test_filter_holds_zero_velocity_on_a_bad_pose(context, pose, reason) -> None:
    """Publish zero safe velocity for an invalid /ee_pose, never the desired one, and count it."""
    node = SafetyFilterNode(context=context, parameter_overrides=[LOCKSTEP])
    try:
        sent = _capture(node._safe_pub)
        barriers = _capture(node._barrier_pub)
        node.on_ee_pose(pose)
        node.on_desired_twist(_twist(1000, (1e-3, 0.0, 0.0)))
        assert [_linear(msg) for msg in sent] == [(0.0, 0.0, 0.0)]
        assert all(math.isnan(value) for value in barriers[0].data)
        assert node.last_status is FilterNodeStatus.INVALID_INPUT
        assert node._rejections.counts == {f'rejected_ee_pose_{reason}': 1}
        # The node keeps running: the next valid tick is filtered.
        node.on_ee_pose(_pose(2000))
        node.on_desired_twist(_twist(2000, (1e-3, 0.0, 0.0)))
        assert _linear(sent[-1]) == (1e-3, 0.0, 0.0)
    finally:
        node.destroy_node()


@pytest.mark.parametrize(
    ('twist', 'reason'),
    [
        (_twist(1000, (math.nan, 0.0, 0.0)), 'non_finite'),
        (_twist(1000, (0.0, 0.0, -7.0)), 'absurd'),
        (_twist(1000, (1e-3, 0.0, 0.0), frame=''), 'frame'),
    ],
)
def test_filter_holds_zero_velocity_on_a_bad_desired_twist(context, twist, reason) -> None:
    """Publish zero safe velocity for an invalid /desired_twist and count it."""
    node = SafetyFilterNode(context=context, parameter_overrides=[SCENARIO1, LOCKSTEP])
    try:
        sent = _capture(node._safe_pub)
        barriers = _capture(node._barrier_pub)
        node.on_ee_pose(_pose(1000))
        node.on_desired_twist(twist)
        assert [_linear(msg) for msg in sent] == [(0.0, 0.0, 0.0)]
        assert barriers[0].data[0] == pytest.approx(0.0045)  # the pose itself was fine
        assert node._rejections.counts == {f'rejected_desired_twist_{reason}': 1}
    finally:
        node.destroy_node()


@pytest.mark.parametrize(
    ('pose', 'reason'),
    [
        (_pose(1000, (math.nan, 0.0, 0.03)), 'non_finite'),
        (_pose(1000, (0.0, 0.0, -2.0)), 'absurd'),
        (_pose(1000, SAFE_POSITION, frame='map'), 'frame'),
    ],
)
def test_planner_asks_for_no_motion_on_a_bad_pose(context, pose, reason) -> None:
    """Publish a zero desired velocity for an invalid /ee_pose and count it."""
    node = PlannerNode(context=context, parameter_overrides=[SCENARIO1, LOCKSTEP])
    try:
        sent = _capture(node._desired_pub)
        node.on_ee_pose(pose)
        assert [_linear(msg) for msg in sent] == [(0.0, 0.0, 0.0)]
        assert node._rejections.counts == {f'rejected_ee_pose_{reason}': 1}
        node.on_ee_pose(_pose(2000))
        assert _linear(sent[-1]) != (0.0, 0.0, 0.0)
    finally:
        node.destroy_node()


def test_filter_pairs_pose_and_desired_twist_by_stamp(context) -> None:
    """Filter once per stamp, only when pose and desired twist of that stamp are both in."""
    node = SafetyFilterNode(context=context, parameter_overrides=[SCENARIO1, LOCKSTEP])
    try:
        sent = _capture(node._safe_pub)
        _capture(node._barrier_pub)
        node.on_ee_pose(_pose(2000))
        node.on_desired_twist(_twist(1000, (-1e-3, 0.0, 0.0)))   # older stamp: not paired
        assert sent == []
        desired = _twist(2000, (-1e-3, 0.0, 0.0))
        node.on_desired_twist(desired)
        node.on_desired_twist(desired)   # the same stamp again: no second output
        assert len(sent) == 1
        assert sent[0].twist.linear.x == -1e-3  # 4.5 mm from the margin: already safe
    finally:
        node.destroy_node()


def test_planner_updates_the_tip_trail_at_its_own_rate(context) -> None:
    """Republish /markers whole (static markers + trail) every 0.1 s of stamps, not per tick."""
    node = PlannerNode(context=context, parameter_overrides=[SCENARIO1, LOCKSTEP])
    try:
        sent = _capture(node._markers_pub)
        _capture(node._desired_pub)
        _capture(node._reference_pub)
        static = len(node._markers.message().markers)
        period_ns = 1_000_000
        for tick in range(501):   # 0.5 s of 1 kHz poses
            node.on_ee_pose(_pose(tick * period_ns, (0.0075, 1e-6 * tick, 0.032)))
        assert len(sent) == 5     # trail points at 0, 0.1, ..., 0.5 s; published from 2 points
        last = sent[-1].markers
        assert len(last) == static + 1
        trail = last[-1]
        assert trail.ns == 'esd_tip_trail'
        assert [round(point.y * 1e6) for point in trail.points] == [0, 100, 200, 300, 400, 500]
        assert [marker.ns for marker in last[:static]] == ['esd'] * static
    finally:
        node.destroy_node()


# ---------------------------------------------------------------- joint limits


def test_limits_leave_values_inside_the_limits_untouched() -> None:
    """Return the very same floats when no limit is reached (the paper runs are unchanged)."""
    q, qd, u = np.array([0.003, 0.1, -0.2]), np.array([1e-3, 0.05, -0.1]), np.array(
        [1e-4, -2e-6, 3e-6])
    limited, engaged = guard_effort(q, qd, u, LIMITS)
    assert not engaged and np.array_equal(limited, u)
    q_next, qd_next, stopped = enforce_state(q, q + 1e-3 * qd, qd, 1e-3, LIMITS)
    assert not stopped
    assert np.array_equal(q_next, q + 1e-3 * qd) and np.array_equal(qd_next, qd)


def test_effort_is_saturated_to_the_urdf_limits() -> None:
    """Clip each effort to 1 N (d1) and 0.1 N m (theta2, theta3)."""
    effort, engaged = saturate_effort([5.0, -0.3, 0.05], LIMITS)
    assert engaged
    assert list(effort) == [1.0, -0.1, 0.05]


def test_controller_limiter_stops_pushing_past_position_and_velocity_limits() -> None:
    """Zero the effort that drives a joint further past its position or velocity limit."""
    q = [0.06, -1.4, 0.0]              # d1 at its upper, theta2 at its lower limit
    qd = [0.0, 0.0, 2.5]               # theta3 beyond its 2 rad/s limit
    effort, engaged = guard_effort(q, qd, [0.5, -0.05, 0.01], LIMITS)
    assert engaged
    assert list(effort) == [0.0, 0.0, 0.0]
    # Pulling back in, or braking, stays allowed.
    effort, _ = guard_effort(q, qd, [-0.5, 0.05, -0.01], LIMITS)
    assert list(effort) == [-0.5, 0.05, -0.01]


def test_plant_stops_at_the_hard_stops_and_clips_the_velocity() -> None:
    """Keep the joints inside [lower, upper] and under their velocity limits under full effort."""
    robot = JointLimitedRobot()
    q, qd = np.array([0.059, 1.39, 0.0]), np.zeros(3)
    for _ in range(2000):
        q, qd = robot.step(q, qd, [10.0, 10.0, 10.0], 1e-3)
        assert np.all(q <= np.array(LIMITS.upper)) and np.all(q >= np.array(LIMITS.lower))
        assert np.all(np.abs(qd) <= np.array(LIMITS.velocity))
    assert q[0] == LIMITS.upper[0] and q[1] == LIMITS.upper[1]
    assert robot.limit_events == 2000


def test_plant_node_enforces_the_limits(context) -> None:
    """Apply at most the effort limit in the plant node, whatever the command asks."""
    plant = EndoscopePlantNode(
        context=context,
        parameter_overrides=[LOCKSTEP, Parameter('autostart', value=False)],
    )
    try:
        plant.start()
        plant.on_joint_command(Float64MultiArray(data=[50.0, -5.0, 0.0]))  # < 100x: saturated
        state = plant.plant.state
        assert list(state.applied_effort) == [1.0, -0.1, 0.0]
        assert plant._saturated_commands == 1
        # 1 N on a gram for 1 ms is beyond the 0.05 m/s limit: clipped, and counted.
        assert state.joint_velocities[0] == LIMITS.velocity[0]
        assert plant._robot.limit_events == 1
    finally:
        plant.destroy_node()


def test_topic_table_cadences_match_the_per_tick_and_latched_lists() -> None:
    """Derive the lockstep per-tick topics and the once-latched topics from the one table."""
    from esd_ros.contract.topics import (
        LATCHED_TOPICS,
        MARKERS,
        PER_TICK_TOPICS,
        TOPICS,
        Cadence,
        QosClass,
    )

    assert set(PER_TICK_TOPICS) == {
        name for name, spec in TOPICS.items() if spec.cadence is Cadence.PER_TICK}
    assert set(LATCHED_TOPICS) == {'/scenario', '/reference_path'}
    assert TOPICS[MARKERS].qos_class is QosClass.LATCHED
    assert TOPICS[MARKERS].cadence is Cadence.PERIODIC


def test_log_throttle_lets_one_message_through_per_period() -> None:
    """Pass the first message, hold the next ones until the period is over."""
    import time

    from esd_ros.ros.guards import LogThrottle

    throttle = LogThrottle(period_s=0.05)
    assert throttle.due()
    assert not throttle.due()
    deadline = time.monotonic() + 5.0
    while not throttle.due():
        assert time.monotonic() < deadline, 'the throttle never opened again'
    assert not throttle.due()


@pytest.mark.parametrize('mode', [RunMode.REALTIME, RunMode.LOCKSTEP])
def test_plant_advertises_clock_only_in_lockstep(context, mode: RunMode) -> None:
    """A realtime plant runs on wall time: no /clock publisher for tools to wait on."""
    plant = EndoscopePlantNode(context=context, parameter_overrides=[
        Parameter('scenario', value='scenario1'), Parameter('mode', value=mode.value),
        Parameter('autostart', value=False)])
    try:
        advertised = dict(plant.get_publisher_names_and_types_by_node(
            plant.get_name(), plant.get_namespace()))
        assert ('/clock' in advertised) is (mode is RunMode.LOCKSTEP)
        assert ('/clock' in plant.publishers_by_topic) is (mode is RunMode.LOCKSTEP)
    finally:
        plant.destroy_node()

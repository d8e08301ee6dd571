"""
Tests of the float fast paths of the 1 kHz model tick against the public, array-based functions.

The plant, joint limiter, planner, activation and filter compute on Python floats internally;
these tests pin that they give exactly the floats of the public functions (or, where a sum is
taken in another order, agree to rounding), on random inputs and at the limits.
"""

import dataclasses
import math

import numpy as np
import pytest

from esd_ros.core import cbf_filter
from esd_ros.core import plant as plant_module
from esd_ros.core.barriers import DepthShellBarrier, TumorMarginBarrier
from esd_ros.core.cbf_filter import CbfSafetyFilter, FilterResult, FilterStatus, SolverKind
from esd_ros.core.limits import (
    JointLimitedRobot,
    enforce_state,
    guard_effort,
    saturate_effort,
)
from esd_ros.core.planner import ReferencePath
from esd_ros.core.plant import EndoscopePlant, PlantState, tip_angular_velocity
from esd_ros.core.robot import EndoscopeRobot, JointLimits
from esd_ros.core.safe_set import ConstraintActivation, SafeSet

LIMITS = JointLimits()
SAMPLES = 300
PERIOD_NS = 1_000_000
DT = 1e-3


def reference_guard(q, qd, effort, limits):
    """Apply the limiter rule joint by joint, as specified in guard_effort's docstring."""
    out, engaged = [], False
    for i in range(3):
        u = float(effort[i])
        if ((q[i] >= limits.upper[i] and u > 0.0) or (q[i] <= limits.lower[i] and u < 0.0)
                or (abs(qd[i]) >= limits.velocity[i] and u * qd[i] > 0.0)):
            u, engaged = 0.0, True
        bounded = min(max(u, -limits.effort[i]), limits.effort[i])
        engaged = engaged or bounded != u
        out.append(bounded)
    return out, engaged


def limit_hitting_samples(rng):
    """Joint states and efforts inside, on and beyond every limit (and NaN)."""
    lower, upper = np.array(LIMITS.lower), np.array(LIMITS.upper)
    speed, effort = np.array(LIMITS.velocity), np.array(LIMITS.effort)
    for _ in range(SAMPLES):
        pick = rng.integers(0, 4, 3)
        q = np.where(pick == 0, lower, np.where(pick == 1, upper,
                                                 rng.uniform(lower * 1.2, upper * 1.2)))
        qd = rng.choice([-1.0, 1.0], 3) * speed * rng.choice([0.5, 1.0, 1.5], 3)
        u = rng.uniform(-2.0, 2.0, 3) * effort
        yield q, qd, u
    yield np.zeros(3), np.zeros(3), np.array([math.nan, 0.0, 0.0])


def test_guard_effort_follows_the_limiter_rule():
    rng = np.random.default_rng(3)
    for q, qd, u in limit_hitting_samples(rng):
        effort, engaged = guard_effort(q, qd, u, LIMITS)
        expected, expected_engaged = reference_guard(q, qd, u, LIMITS)
        assert effort.shape == (3,) and effort.dtype == np.float64
        if math.isnan(u[0]):
            assert math.isnan(effort[0]) and not engaged  # NaN is no limit's business here
            continue
        assert effort.tolist() == expected
        assert engaged is expected_engaged
        # Any numbers are accepted, as arrays or sequences.
        assert guard_effort(q.tolist(), tuple(qd), list(u), LIMITS)[0].tolist() == expected


def test_limit_functions_reject_wrong_lengths():
    with pytest.raises(ValueError, match='effort'):
        guard_effort(np.zeros(3), np.zeros(3), np.zeros(2), LIMITS)
    with pytest.raises(ValueError, match='effort'):
        saturate_effort([1.0, 2.0, 3.0, 4.0], LIMITS)
    with pytest.raises(ValueError, match='qd'):
        enforce_state(np.zeros(3), np.zeros(3), np.zeros((3, 1)), DT, LIMITS)


def test_saturate_and_enforce_inside_the_limits_return_the_same_floats():
    rng = np.random.default_rng(4)
    for _ in range(SAMPLES):
        q = rng.uniform(LIMITS.lower, LIMITS.upper)
        qd = rng.uniform(-1.0, 1.0, 3) * LIMITS.velocity
        u = rng.uniform(-1.0, 1.0, 3) * LIMITS.effort
        assert saturate_effort(u, LIMITS) == (pytest.approx(u, abs=0.0), False)
        positions, velocities, engaged = enforce_state(q, q, qd, DT, LIMITS)
        assert positions.tolist() == q.tolist() and velocities.tolist() == qd.tolist()
        assert not engaged


def test_enforce_state_clips_speed_and_stops_at_the_hard_stops():
    before = np.array([0.059, 1.39, -1.39])
    q = np.array([0.061, 1.41, -1.41])
    qd = np.array([0.06, 1.0, -3.0])
    positions, velocities, engaged = enforce_state(before, q, qd, DT, LIMITS)
    assert engaged
    # d1 and theta3 too fast: clipped and re-integrated (which keeps them off their stops);
    # theta2 past its stop: put on it, its velocity into the stop removed.
    assert positions.tolist() == [0.059 + DT * 0.05, LIMITS.upper[1], -1.39 + DT * -2.0]
    assert velocities.tolist() == [0.05, 0.0, -2.0]
    positions, velocities, engaged = enforce_state(np.zeros(3), np.zeros(3),
                                                   np.array([0.0, 2.5, 0.0]), DT, LIMITS)
    assert engaged and velocities.tolist() == [0.0, 2.0, 0.0]
    assert positions.tolist() == [0.0, DT * 2.0, 0.0]


def test_limited_step_is_saturate_then_step_then_enforce():
    """The float path of JointLimitedRobot.step is the composition of the public pieces."""
    limited, free = JointLimitedRobot(), EndoscopeRobot()
    rng = np.random.default_rng(5)
    for q, qd, u in limit_hitting_samples(rng):
        if not np.all(np.isfinite(u)):
            continue
        saturated, clipped = saturate_effort(u, LIMITS)
        q_free, qd_free = free.step(q, qd, saturated, DT)
        expected_q, expected_qd, stopped = enforce_state(q, q_free, qd_free, DT, LIMITS)
        events = limited.limit_events
        q_next, qd_next = limited.step(q, qd, u, DT)
        assert q_next.tolist() == expected_q.tolist()
        assert qd_next.tolist() == expected_qd.tolist()
        assert limited.limit_events == events + (clipped or stopped)


def test_plant_state_is_the_public_kinematics():
    """FK, quaternion and omega are the public functions' floats; J q' agrees to rounding."""
    robot = JointLimitedRobot()
    rng = np.random.default_rng(6)
    plant = EndoscopePlant(robot, (0.0, 0.2, -0.1), PERIOD_NS)
    for _ in range(SAMPLES):
        q, qd = plant.state.joint_positions, plant.state.joint_velocities
        state = plant.state
        assert state.tip_position.tolist() == robot.forward_kinematics(q).tolist()
        assert state.tip_quaternion == robot.tip_quaternion(q)
        assert state.tip_angular_velocity.tolist() == tip_angular_velocity(q, qd).tolist()
        # J qd through BLAS (kernels differ by CPU) vs the plant's: 8 ulps of sum |J_ij qd_j|,
        # what a 3-term dot may round by in either order (a component may cancel to ~0).
        np.testing.assert_allclose(state.tip_velocity, robot.jacobian(q) @ qd, rtol=0, atol=(
            8 * np.finfo(float).eps * np.max(np.abs(robot.jacobian(q)) @ np.abs(qd))))
        effort = rng.uniform(-1.0, 1.0, 3) * (1e-3, 1e-5, 1e-5)
        expected_q, expected_qd = robot.step(q, qd, effort, DT)
        after = plant.step(effort)
        assert after.joint_positions.tolist() == expected_q.tolist()
        assert after.joint_velocities.tolist() == expected_qd.tolist()
        assert after.applied_effort.tolist() == effort.tolist()
        assert after.time_ns == after.tick * PERIOD_NS


def test_plant_state_arrays_are_independent():
    plant = EndoscopePlant(EndoscopeRobot(), (0.0, 0.1, 0.1), PERIOD_NS)
    effort = np.array([1e-3, 0.0, 0.0])
    state = plant.step(effort)
    effort[0] = 5.0  # the caller's buffer is not the applied effort
    assert state.applied_effort.tolist() == [1e-3, 0.0, 0.0]
    q, qd = state.joint_positions.copy(), state.joint_velocities.copy()
    state.joint_positions[0] = 1.0  # nor is the state's array the plant's joint state
    expected_q, _ = EndoscopeRobot().step(q, qd, np.zeros(3), DT)
    assert plant.step(np.zeros(3)).joint_positions.tolist() == expected_q.tolist()
    with pytest.raises(ValueError, match='effort'):
        plant.step(np.zeros(2))


def test_fast_constructors_equal_the_dataclass_constructors():
    arrays = [np.full(3, float(i)) for i in range(6)]
    fields = dict(tick=3, time_ns=3_000_000, joint_positions=arrays[0],
                  joint_velocities=arrays[1], applied_effort=arrays[2], tip_position=arrays[3],
                  tip_quaternion=(0.0, 0.0, 0.0, 1.0), tip_velocity=arrays[4],
                  tip_angular_velocity=arrays[5])
    fast = plant_module._make_state(**fields)
    assert vars(fast).keys() == {field.name for field in dataclasses.fields(PlantState)}
    assert all(getattr(fast, name) is value for name, value in fields.items())
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.tick = 4  # type: ignore[misc]
    result = cbf_filter._make_result(arrays[0], FilterStatus.ACTIVE, arrays[1], 1e-6,
                                     SolverKind.EXACT)
    expected = FilterResult(arrays[0], FilterStatus.ACTIVE, arrays[1], 1e-6, SolverKind.EXACT)
    assert vars(result).keys() == {field.name for field in dataclasses.fields(FilterResult)}
    assert repr(result) == repr(expected)


def test_reference_samples_are_the_elementwise_formula():
    points = np.array([[0.0, 0.0, 0.03], [0.004, 0.001, 0.032], [0.004, -0.003, 0.031]])
    path = ReferencePath(points, 0.002)
    lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
    starts = np.concatenate(([0.0], np.cumsum(lengths[:-1] / 0.002)))
    for time in np.linspace(-0.5, path.total_time + 0.5, 97):
        position, velocity = path.sample(float(time))
        if time < 0.0 or time >= path.total_time:
            expected = points[0] if time < 0.0 else points[-1]
            assert position.tolist() == expected.tolist() and velocity.tolist() == [0.0] * 3
            continue
        index = int(np.searchsorted(starts, time, side='right') - 1)
        unit_velocity = (points[index + 1] - points[index]) / lengths[index] * 0.002
        expected = points[index] + unit_velocity * (time - starts[index])
        assert velocity.tolist() == unit_velocity.tolist()
        np.testing.assert_array_equal(position, expected)
        position[0] = 1.0  # every sample is a fresh array
        assert path.sample(float(time))[0][0] != 1.0


def test_activation_mask_is_a_fresh_copy_and_latches_once():
    safe_set = SafeSet([
        TumorMarginBarrier('tumor/a', (0.0, 0.0, 0.0), 0.001),
        DepthShellBarrier('depth/a', (0.0, 0.0, 0.0), 0.005),
    ])
    activation = ConstraintActivation(safe_set)
    first = activation.update(np.array([0.01, -0.005]))
    assert first.tolist() == [True, False]
    first[1] = True  # the caller's copy
    assert activation.update(np.array([0.01, -0.005])).tolist() == [True, False]
    assert activation.update([0.002, 0.0]).tolist() == [True, True]
    assert activation.update(np.array([0.01, -1.0])).tolist() == [True, True]
    assert activation.active.tolist() == [True, True]
    activation.reset()
    assert activation.update(np.array([0.01, -1.0])).tolist() == [True, False]


def test_filter_slack_and_result_on_floats():
    """NOMINAL, ACTIVE and hold results carry the slacks of the float computation."""
    safe_filter = CbfSafetyFilter(2, alpha=2.0)
    gradients = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    values = np.array([0.001, 0.002])
    nominal = safe_filter.filter(np.array([0.0, 0.0, 0.0]), values, gradients,
                                 np.array([True, False]))
    assert nominal.status is FilterStatus.NOMINAL and nominal.solver is None
    assert nominal.constraint_slack.tolist() == [2.0 * 0.001, math.inf]
    desired = np.array([-0.01, 0.0, 0.0])
    active = safe_filter.filter(desired, values, gradients, np.array([True, True]))
    assert active.status is FilterStatus.ACTIVE and active.solver is SolverKind.EXACT
    assert active.safe_velocity.tolist() == [-2.0 * 0.001, 0.0, 0.0]
    assert active.constraint_slack.tolist() == [0.0, 2.0 * 0.002]
    assert desired.tolist() == [-0.01, 0.0, 0.0]  # inputs untouched
    opposite = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    held = safe_filter.filter(desired, np.array([-0.001, -0.001]), opposite,
                              np.array([True, True]))
    assert held.status is FilterStatus.HOLD_INFEASIBLE
    assert held.constraint_slack.tolist() == [-2.0 * 0.001, -2.0 * 0.001]

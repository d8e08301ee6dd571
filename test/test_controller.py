"""Tests of esd_ros.core.controller: the model-free law u = -kd J^+(q) (J(q) qd - xs)."""

import math

import numpy as np
import pytest

from esd_ros.core.controller import DEFAULT_KD, VelocityController
from esd_ros.core.robot import EndoscopeRobot

ROBOT = EndoscopeRobot()
N_RANDOM = 200
EPS = np.finfo(float).eps
# Ulps of cond(J) |J^+| |e| that two solutions of J u = e (SVD, Cramer) may differ by: each is
# backward stable with a small constant (measured worst here: 0.05 cond(J) eps |J^+| |e|).
PINV_ULPS = 8.0
STEP_DT = 1e-4  # s, small against the velocity loop's time constant (~1/130 s)
# Joint ranges of the default limits.
D1_RANGE = (-0.02, 0.06)
BENDING = 1.4


def random_q(rng):
    return np.array([rng.uniform(*D1_RANGE), *rng.uniform(-BENDING, BENDING, 2)])


def random_qd(rng):
    return np.array([rng.uniform(-0.02, 0.02), *rng.uniform(-0.5, 0.5, 2)])


def random_cutting_q(rng):
    """Joints that put the tip in the cutting workspace of the scenarios (around z = 32 mm)."""
    point = np.array([*rng.uniform(-0.008, 0.008, 2), rng.uniform(0.025, 0.04)])
    return ROBOT.inverse_kinematics(point)


def expected_effort(kd, q, qd, xs):
    jacobian = ROBOT.jacobian(q)
    # J is square and invertible inside the joint limits (det = lend r cos(theta2) cos(theta3))
    return -np.asarray(kd) * np.linalg.solve(jacobian, jacobian @ qd - xs)


def test_default_gains_are_valid():
    """Accept the default gains and return them as a copy."""
    controller = VelocityController(ROBOT, DEFAULT_KD)
    np.testing.assert_array_equal(controller.kd, DEFAULT_KD)
    gains = controller.kd
    gains[0] = 99.0
    np.testing.assert_array_equal(controller.kd, DEFAULT_KD)


@pytest.mark.parametrize('kd', [DEFAULT_KD, (0.5, 1e-4, 3e-5), (1.0, 1.0, 1.0)])
def test_effort_matches_the_control_law(kd):
    """Compute u = -kd J^+ (J qd - xs) at random joints in the workspace."""
    controller = VelocityController(ROBOT, kd)
    rng = np.random.default_rng(1)
    for _ in range(N_RANDOM):
        q, qd = random_q(rng), random_qd(rng)
        xs = rng.uniform(-0.005, 0.005, 3)
        effort = controller.effort(q, qd, xs)
        expected = expected_effort(kd, q, qd, xs)
        assert effort.shape == (3,)
        np.testing.assert_allclose(effort, expected, rtol=1e-9, atol=1e-12 * max(kd))
        jacobian = ROBOT.jacobian(q)
        pinv = np.linalg.pinv(jacobian)
        error = jacobian @ qd - xs
        # LAPACK's SVD and Cramer's rule each solve J u = e to ~cond(J) eps |J^+| |e| (cond up
        # to ~1e3 over the workspace): a bound in ulps of that, not of each component (the
        # former rtol 1e-12 was 89 % used here; another CPU's kernels round differently).
        rounding = (PINV_ULPS * np.linalg.cond(jacobian) * EPS * np.linalg.norm(pinv, 2)
                    * np.linalg.norm(error))
        reference = -np.asarray(kd) * (pinv @ error)
        assert np.all(np.abs(effort - reference) <= np.asarray(kd) * rounding)


def test_effort_is_linear_in_the_velocity_error():
    """Scale the effort with the velocity error and each joint's gain."""
    controller = VelocityController(ROBOT, DEFAULT_KD)
    doubled = VelocityController(ROBOT, 2.0 * np.asarray(DEFAULT_KD))
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = random_q(rng)
        xs = rng.uniform(-0.005, 0.005, 3)
        at_rest = controller.effort(q, np.zeros(3), xs)
        np.testing.assert_allclose(controller.effort(q, np.zeros(3), 2.0 * xs), 2.0 * at_rest,
                                   rtol=1e-12, atol=1e-20)
        np.testing.assert_allclose(doubled.effort(q, np.zeros(3), xs), 2.0 * at_rest,
                                   rtol=1e-12, atol=1e-20)
        # a tip velocity error along joint 1's column maps onto joint 1 only
        column = ROBOT.jacobian(q)[:, 0]
        effort = controller.effort(q, np.zeros(3), column)
        np.testing.assert_allclose(effort, [DEFAULT_KD[0], 0.0, 0.0], atol=1e-12)


def test_effort_is_zero_when_tracking():
    """Return zero effort when J qd equals the safe velocity."""
    controller = VelocityController(ROBOT, DEFAULT_KD)
    rng = np.random.default_rng(4)
    for _ in range(N_RANDOM):
        q, qd = random_q(rng), random_qd(rng)
        xs = ROBOT.jacobian(q) @ qd
        effort = controller.effort(q, qd, xs)
        # the error is a rounding error (~1e-18 m/s); the effort is many orders below kd * qd
        np.testing.assert_allclose(effort, np.zeros(3), atol=1e-14)
    np.testing.assert_array_equal(
        controller.effort(np.zeros(3), np.zeros(3), np.zeros(3)), np.zeros(3)
    )


def test_tip_velocity_is_jacobian_times_joint_velocity():
    """Measure the tip velocity as J(q) qd, matching finite differences of the kinematics."""
    controller = VelocityController(ROBOT, DEFAULT_KD)
    rng = np.random.default_rng(5)
    step = 1e-7
    for _ in range(20):
        q, qd = random_q(rng), random_qd(rng)
        velocity = controller.tip_velocity(q, qd)
        np.testing.assert_allclose(velocity, ROBOT.jacobian(q) @ qd, rtol=1e-14, atol=1e-18)
        finite = (ROBOT.forward_kinematics(q + step * qd)
                  - ROBOT.forward_kinematics(q - step * qd)) / (2 * step)
        np.testing.assert_allclose(velocity, finite, atol=1e-9)


def test_effort_at_a_singular_configuration_uses_the_pseudo_inverse():
    """Use the pseudo-inverse where J is singular (theta2 = pi/2) and stay finite."""
    controller = VelocityController(ROBOT, DEFAULT_KD)
    q = np.array([0.0, math.pi / 2, 0.3])
    jacobian = ROBOT.jacobian(q)
    assert np.linalg.matrix_rank(jacobian, tol=1e-10) == 2
    qd = np.array([0.001, 0.1, -0.2])
    xs = np.array([0.001, -0.002, 0.003])
    effort = controller.effort(q, qd, xs)
    assert np.all(np.isfinite(effort))
    np.testing.assert_allclose(
        effort, -np.asarray(DEFAULT_KD) * (np.linalg.pinv(jacobian) @ (jacobian @ qd - xs)),
        rtol=1e-9, atol=1e-15,
    )


def test_one_dynamics_step_reduces_the_velocity_error():
    """Reduce ||J qd - xs|| over one small plant step in the cutting workspace."""
    controller = VelocityController(ROBOT, DEFAULT_KD)
    rng = np.random.default_rng(6)
    for _ in range(N_RANDOM):
        q, qd = random_cutting_q(rng), random_qd(rng)
        xs = rng.uniform(-0.005, 0.005, 3)
        error_before = np.linalg.norm(ROBOT.jacobian(q) @ qd - xs)
        q_next, qd_next = ROBOT.step(q, qd, controller.effort(q, qd, xs), STEP_DT)
        error_after = np.linalg.norm(ROBOT.jacobian(q_next) @ qd_next - xs)
        assert error_after < error_before
        # and without the controller the error would not shrink like that
        q_free, qd_free = ROBOT.step(q, qd, np.zeros(3), STEP_DT)
        error_free = np.linalg.norm(ROBOT.jacobian(q_free) @ qd_free - xs)
        assert error_after < error_free


def test_repeated_steps_converge_to_the_safe_velocity():
    """Drive the tip velocity to a constant safe velocity within 0.1 s at 1 kHz."""
    controller = VelocityController(ROBOT, DEFAULT_KD)
    q = ROBOT.inverse_kinematics([0.0075, 0.0, 0.032])
    qd = np.zeros(3)
    xs = np.array([0.0, 0.002, 0.0])
    initial = np.linalg.norm(xs)
    for _ in range(100):
        q, qd = ROBOT.step(q, qd, controller.effort(q, qd, xs), 1e-3)
    assert np.linalg.norm(ROBOT.jacobian(q) @ qd - xs) < 1e-3 * initial


def test_effort_with_zero_safe_velocity_dissipates_kinetic_energy():
    """Lower the kinetic energy over one step when xs = 0, anywhere in the joint range."""
    controller = VelocityController(ROBOT, DEFAULT_KD)
    rng = np.random.default_rng(7)
    for _ in range(N_RANDOM):
        q, qd = random_q(rng), random_qd(rng)
        energy = ROBOT.kinetic_energy(q, qd)
        q_next, qd_next = ROBOT.step(q, qd, controller.effort(q, qd, np.zeros(3)), STEP_DT)
        assert ROBOT.kinetic_energy(q_next, qd_next) < energy


@pytest.mark.parametrize('kd', [
    (0.2, 4.5e-5),
    (0.2, 4.5e-5, 1.2e-5, 1.0),
    (),
    [[0.2, 4.5e-5, 1.2e-5]],
    (-0.2, 4.5e-5, 1.2e-5),
    (0.2, -1e-9, 1.2e-5),
    (0.2, 4.5e-5, math.nan),
    (math.inf, 4.5e-5, 1.2e-5),
    (0.2, -math.inf, 1.2e-5),
])
def test_invalid_gains_are_rejected(kd):
    """Reject gains of the wrong length, negative or not finite, in the constructor and setter."""
    with pytest.raises(ValueError):
        VelocityController(ROBOT, kd)
    controller = VelocityController(ROBOT, DEFAULT_KD)
    with pytest.raises(ValueError):
        controller.kd = kd
    np.testing.assert_array_equal(controller.kd, DEFAULT_KD)


def test_kd_setter_applies_valid_gains():
    """Replace the gains through the setter and use them in the effort."""
    controller = VelocityController(ROBOT, DEFAULT_KD)
    new = [0.4, 9e-5, 2.4e-5]
    controller.kd = new
    np.testing.assert_array_equal(controller.kd, new)
    rng = np.random.default_rng(8)
    q, qd = random_q(rng), random_qd(rng)
    xs = rng.uniform(-0.005, 0.005, 3)
    np.testing.assert_allclose(controller.effort(q, qd, xs), expected_effort(new, q, qd, xs),
                               rtol=1e-9, atol=1e-15)
    controller.kd = (0.0, 0.0, 0.0)
    np.testing.assert_array_equal(controller.effort(q, qd, xs), np.zeros(3))

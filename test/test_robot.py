"""
Tests of esd_ros.core.robot: kinematics, dynamics, energy, URDF and a Pinocchio cross-check.

Tolerances (all verified with margin):

* Jacobian vs central differences (step 1e-6): 1e-9 absolute (entries are 1e-2..1).
* IK(FK(q)) round trip: 1e-9 absolute.
* Pinocchio vs closed forms: 1e-10 relative to the largest entry (observed ~1e-15).
* Energy, semi-implicit Euler (``step``), 2 s from a nonzero velocity under tilted 9.81 m/s^2
  gravity: relative drift (max |E - E0| / max kinetic energy) < 2e-2 at dt = 1e-4 (observed
  1.3e-2) and first-order convergence, drift(1e-3) / drift(1e-4) in [5, 20] (observed 9.5).
* Energy, classical RK4 on ``forward_dynamics``, dt = 1e-3, 2 s: relative drift < 1e-5
  (observed 6.8e-7), while a 1 % error in C already gives ~1e-2 and C = 0 gives ~0.7.
"""

import dataclasses
import math
import os
from pathlib import Path
import subprocess
import sys
import xml.etree.ElementTree as ET

from hypothesis import given, settings
import hypothesis.strategies as st
import numpy as np
import pinocchio as pin
import pytest

from esd_ros.core.robot import (
    JOINT_NAMES,
    EndoscopeRobot,
    JointLimits,
    LinkInertia,
    RobotParameters,
    UnreachableError,
    tube_links,
)

URDF_PATH = Path(__file__).parent.parent / 'urdf' / 'esd_endoscope.urdf'
REPO_ROOT = Path(__file__).parent.parent
LINK_NAMES = ('link1', 'link2', 'link3')
INERTIA_KEYS = ('ixx', 'ixy', 'ixz', 'iyy', 'iyz', 'izz')
TIP_FRAME = 'tip_link'

FD_STEP = 1e-6
JACOBIAN_TOL = 1e-9
IK_TOL = 1e-9
PIN_RTOL = 1e-10
SKEW_RTOL = 1e-8
TILTED_GRAVITY = (1.5, -9.81, 0.0)
ENERGY_Q0 = (0.01, 0.3, -0.4)
ENERGY_QD0 = (0.02, 1.0, -1.5)
ENERGY_DURATION = 2.0
EULER_DRIFT_TOL = 2e-2
EULER_ORDER_RATIO = (5.0, 20.0)
RK4_DT = 1e-3
RK4_DRIFT_TOL = 1e-5
WRONG_MODEL_MIN_DRIFT = 1e-3
N_RANDOM = 20

DEFAULT = RobotParameters()
LOWER = np.array(DEFAULT.joint_limits.lower)
UPPER = np.array(DEFAULT.joint_limits.upper)

q_within_limits = st.tuples(*(
    st.floats(lo, hi, allow_nan=False, allow_infinity=False)
    for lo, hi in zip(DEFAULT.joint_limits.lower, DEFAULT.joint_limits.upper, strict=True)))


def relative_error(actual: np.ndarray, expected: np.ndarray) -> float:
    """
    Return the max-abs error relative to the largest magnitude of ``expected``.

    :param actual: Computed value.
    :param expected: Reference value.
    :return: ``max|actual - expected| / max|expected|``.
    """
    return float(np.max(np.abs(np.asarray(actual) - expected)) / np.max(np.abs(expected)))


def random_states(seed: int, count: int = N_RANDOM) -> list[tuple[np.ndarray, np.ndarray]]:
    """
    Draw joint positions (wider than the limits) and velocities.

    :param seed: RNG seed.
    :param count: Number of states.
    :return: List of ``(q, qd)``.
    """
    rng = np.random.default_rng(seed)
    return [(rng.uniform([-0.05, -math.pi, -math.pi], [0.1, math.pi, math.pi]),
             rng.normal(size=3) * (0.05, 2.0, 2.0)) for _ in range(count)]


def general_parameters(seed: int) -> RobotParameters:
    """
    Build parameters with off-axis COMs, full inertia tensors and a random gravity.

    :param seed: RNG seed.
    :return: Parameters exercising every term of the closed forms.
    """
    rng = np.random.default_rng(seed)
    links = []
    for _ in range(3):
        factor = rng.normal(size=(3, 3)) * 1e-4
        tensor = factor @ factor.T + 1e-9 * np.eye(3)
        links.append(LinkInertia(
            mass=rng.uniform(1e-4, 1e-3), com=tuple(rng.normal(size=3) * 3e-3),
            inertia=tuple(tensor[i, j] for i, j in
                          ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)))))
    return RobotParameters(links=tuple(links), gravity=tuple(rng.normal(size=3) * 5.0))


def urdf_with_inertias(parameters: RobotParameters) -> str:
    """
    Return the checked-in URDF with its inertials replaced by those of ``parameters``.

    :param parameters: Parameters whose link inertias to write.
    :return: URDF XML text.
    """
    root = ET.parse(URDF_PATH).getroot()
    for name, link in zip(LINK_NAMES, parameters.links, strict=True):
        inertial = root.find(f"./link[@name='{name}']/inertial")
        inertial.find('origin').set('xyz', ' '.join(repr(c) for c in link.com))
        inertial.find('mass').set('value', repr(link.mass))
        for key, value in zip(INERTIA_KEYS, link.inertia, strict=True):
            inertial.find('inertia').set(key, repr(value))
    return ET.tostring(root, encoding='unicode')


def pinocchio_model(parameters: RobotParameters, xml: str | None = None) -> pin.Model:
    """
    Load the URDF into Pinocchio with the parameters' gravity.

    :param parameters: Supplies the gravity vector.
    :param xml: URDF text; the checked-in file if ``None``.
    :return: Pinocchio model.
    """
    if xml is None:
        model = pin.buildModelFromUrdf(str(URDF_PATH))
    else:
        model = pin.buildModelFromXML(xml)
    model.gravity.linear = np.array(parameters.gravity)
    return model


def rot_x(angle: float) -> np.ndarray:
    """
    Rotation about x.

    :param angle: Angle in rad.
    :return: 3x3 rotation matrix.
    """
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle: float) -> np.ndarray:
    """
    Rotation about y.

    :param angle: Angle in rad.
    :return: 3x3 rotation matrix.
    """
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def quaternion_to_matrix(quat: tuple[float, float, float, float]) -> np.ndarray:
    """
    Convert an ``(x, y, z, w)`` unit quaternion to a rotation matrix.

    :param quat: Quaternion.
    :return: 3x3 rotation matrix.
    """
    x, y, z, w = quat
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


# ---------------------------------------------------------------------------- kinematics


@settings(max_examples=200, deadline=None, derandomize=True)
@given(q_within_limits)
def test_forward_kinematics_matches_formula(q: tuple[float, float, float]) -> None:
    d1, t2, t3 = q
    p = DEFAULT
    r = p.l2 + p.lend * math.cos(t3)
    expected = (p.lend * math.sin(t3), -r * math.sin(t2), d1 + p.l1 + r * math.cos(t2))
    np.testing.assert_array_equal(EndoscopeRobot().forward_kinematics(q), expected)


def test_forward_kinematics_straight_and_bent() -> None:
    robot = EndoscopeRobot()
    p = robot.parameters
    np.testing.assert_allclose(robot.forward_kinematics((0.0, 0.0, 0.0)),
                               (0.0, 0.0, p.l1 + p.l2 + p.lend), atol=1e-15)
    np.testing.assert_allclose(robot.forward_kinematics(np.array([0.01, 0.0, math.pi / 2])),
                               (p.lend, 0.0, 0.01 + p.l1 + p.l2), atol=1e-15)
    np.testing.assert_allclose(robot.forward_kinematics([0.0, math.pi / 2, 0.0]),
                               (0.0, -(p.l2 + p.lend), p.l1), atol=1e-15)


@settings(max_examples=200, deadline=None, derandomize=True)
@given(q_within_limits)
def test_jacobian_matches_central_differences(q: tuple[float, float, float]) -> None:
    robot = EndoscopeRobot()
    numeric = np.empty((3, 3))
    for j in range(3):
        step = np.zeros(3)
        step[j] = FD_STEP
        numeric[:, j] = (robot.forward_kinematics(np.add(q, step))
                         - robot.forward_kinematics(np.subtract(q, step))) / (2 * FD_STEP)
    np.testing.assert_allclose(robot.jacobian(q), numeric, rtol=0.0, atol=JACOBIAN_TOL)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(q_within_limits)
def test_tip_quaternion_is_rx_ry(q: tuple[float, float, float]) -> None:
    quat = EndoscopeRobot().tip_quaternion(q)
    assert math.isclose(math.fsum(c * c for c in quat), 1.0, rel_tol=1e-14)
    np.testing.assert_allclose(quaternion_to_matrix(quat), rot_x(q[1]) @ rot_y(q[2]),
                               atol=1e-14)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(q_within_limits)
def test_inverse_kinematics_round_trip(q: tuple[float, float, float]) -> None:
    robot = EndoscopeRobot()
    np.testing.assert_allclose(robot.inverse_kinematics(robot.forward_kinematics(q)), q,
                               rtol=0.0, atol=IK_TOL)


def test_inverse_kinematics_at_limit_corners() -> None:
    robot = EndoscopeRobot()
    for d1 in (LOWER[0], UPPER[0]):
        for t2 in (LOWER[1], 0.0, UPPER[1]):
            for t3 in (LOWER[2], 0.0, UPPER[2]):
                q = np.array([d1, t2, t3])
                solution = robot.inverse_kinematics(robot.forward_kinematics(q))
                np.testing.assert_allclose(solution, q, rtol=0.0, atol=IK_TOL)
                assert np.all(solution >= LOWER) and np.all(solution <= UPPER)


@pytest.mark.parametrize(('position', 'fragment'), [
    ((0.0171, 0.0, 0.02), 'x = '),                          # |x| > lend
    ((0.0, 0.028, 0.0), 'y = '),                            # |y| > l2 + lend
    ((0.012, 0.023, 0.0), 'y = '),                          # |y| > r(theta3)
    ((0.0169, 0.0, 0.02), 'theta3'),                        # theta3 = 1.46 > 1.4
    ((0.0, -0.0269, 0.0065), 'theta2'),                     # theta2 = 1.49 > 1.4
    ((0.0, 0.0, 0.2), 'd1'),                                # d1 above its upper limit
    ((0.0, 0.0, -0.1), 'd1'),                               # d1 below its lower limit
])
def test_inverse_kinematics_unreachable(position: tuple[float, float, float],
                                        fragment: str) -> None:
    with pytest.raises(UnreachableError, match=fragment):
        EndoscopeRobot().inverse_kinematics(position)


def test_unreachable_error_is_value_error_and_rejects_nan() -> None:
    assert issubclass(UnreachableError, ValueError)
    with pytest.raises(ValueError):
        EndoscopeRobot().inverse_kinematics((math.nan, 0.0, 0.03))


@pytest.mark.parametrize('bad', [(0.0, 0.0), (0.0, 0.0, 0.0, 0.0), np.zeros((3, 1)),
                                 np.zeros((1, 3)), 'abc'])
def test_rejects_malformed_vectors(bad: object) -> None:
    with pytest.raises(ValueError):
        EndoscopeRobot().forward_kinematics(bad)


# ---------------------------------------------------------------------------- dynamics


@pytest.mark.parametrize('parameters', [DEFAULT, general_parameters(3)])
def test_mass_matrix_symmetric_positive_definite(parameters: RobotParameters) -> None:
    robot = EndoscopeRobot(parameters)
    for q, _ in random_states(1):
        mass = robot.mass_matrix(q)
        np.testing.assert_array_equal(mass, mass.T)
        assert np.linalg.eigvalsh(mass)[0] > 0.0
        assert mass[0, 0] == pytest.approx(sum(link.mass for link in parameters.links))


@pytest.mark.parametrize('parameters', [DEFAULT, general_parameters(4)])
def test_mass_rate_minus_two_coriolis_is_skew(parameters: RobotParameters) -> None:
    robot = EndoscopeRobot(parameters)
    for q, qd in random_states(2):
        # dM/dt along the motion by central differences, M depends smoothly on q.
        mass_rate = (robot.mass_matrix(q + FD_STEP * qd)
                     - robot.mass_matrix(q - FD_STEP * qd)) / (2 * FD_STEP)
        coriolis = robot.coriolis_matrix(q, qd)
        scale = np.max(np.abs(mass_rate))
        np.testing.assert_allclose(coriolis + coriolis.T, mass_rate, rtol=0.0,
                                   atol=SKEW_RTOL * scale)
        skew = mass_rate - 2.0 * coriolis
        np.testing.assert_allclose(skew, -skew.T, rtol=0.0, atol=SKEW_RTOL * scale)


@pytest.mark.parametrize('parameters', [RobotParameters(gravity=TILTED_GRAVITY),
                                        general_parameters(5)])
def test_gravity_vector_is_gradient_of_potential(parameters: RobotParameters) -> None:
    robot = EndoscopeRobot(parameters)
    for q, _ in random_states(3):
        numeric = np.empty(3)
        for j in range(3):
            step = np.zeros(3)
            step[j] = FD_STEP
            numeric[j] = (robot.potential_energy(q + step)
                          - robot.potential_energy(q - step)) / (2 * FD_STEP)
        np.testing.assert_allclose(robot.gravity_vector(q), numeric, rtol=0.0,
                                   atol=1e-8 * np.max(np.abs(numeric)))


def test_default_gravity_is_zero() -> None:
    robot = EndoscopeRobot()
    assert robot.parameters.gravity == (0.0, 0.0, 0.0)
    for q, _ in random_states(4, 5):
        np.testing.assert_array_equal(robot.gravity_vector(q), np.zeros(3))
        assert robot.potential_energy(q) == 0.0


def test_forward_dynamics_solves_the_equation_of_motion() -> None:
    robot = EndoscopeRobot(general_parameters(6))
    rng = np.random.default_rng(7)
    for q, qd in random_states(5):
        tau = rng.normal(size=3) * (1e-3, 1e-5, 1e-5)
        qdd = robot.forward_dynamics(q, qd, tau)
        rhs = tau - robot.coriolis_matrix(q, qd) @ qd - robot.gravity_vector(q)
        np.testing.assert_allclose(robot.mass_matrix(q) @ qdd, rhs, rtol=0.0,
                                   atol=1e-12 * np.max(np.abs(rhs)))


def test_kinetic_energy_is_quadratic_form() -> None:
    robot = EndoscopeRobot(general_parameters(8))
    for q, qd in random_states(6):
        assert robot.kinetic_energy(q, qd) == pytest.approx(
            0.5 * qd @ robot.mass_matrix(q) @ qd, rel=1e-13)


def test_step_is_semi_implicit_euler_and_deterministic() -> None:
    robot = EndoscopeRobot(RobotParameters(gravity=TILTED_GRAVITY))
    q = np.array([0.01, 0.2, -0.3])
    qd = np.array([0.01, 0.5, -0.7])
    tau = np.array([1e-4, 2e-6, -1e-6])
    dt = 1e-3
    q_in, qd_in = q.copy(), qd.copy()
    q_next, qd_next = robot.step(q, qd, tau, dt)
    np.testing.assert_array_equal(q, q_in)
    np.testing.assert_array_equal(qd, qd_in)
    expected_qd = qd + dt * robot.forward_dynamics(q, qd, tau)
    np.testing.assert_allclose(qd_next, expected_qd, rtol=1e-15, atol=0.0)
    np.testing.assert_allclose(q_next, q + dt * qd_next, rtol=1e-15, atol=0.0)
    again = robot.step(tuple(q), list(qd), tuple(tau), dt)
    assert q_next.tobytes() == again[0].tobytes()
    assert qd_next.tobytes() == again[1].tobytes()
    assert q_next.shape == (3,) and qd_next.shape == (3,)
    for bad_dt in (0.0, -1e-3, math.nan, math.inf):
        with pytest.raises(ValueError):
            robot.step(q, qd, tau, bad_dt)


def _energy_drift(robot: EndoscopeRobot, states: list[tuple[np.ndarray, np.ndarray]],
                  energy0: float) -> float:
    """
    Compute the relative energy drift of a trajectory.

    :param robot: Model providing the energies.
    :param states: Trajectory ``(q, qd)`` samples.
    :param energy0: Initial total energy.
    :return: ``max|E - E0| / max kinetic energy``.
    """
    kinetic = np.array([robot.kinetic_energy(q, qd) for q, qd in states])
    total = kinetic + np.array([robot.potential_energy(q) for q, _ in states])
    return float(np.max(np.abs(total - energy0)) / np.max(kinetic))


def _simulate_euler(robot: EndoscopeRobot, dt: float) -> float:
    """
    Integrate with ``step`` and zero input, return the relative energy drift.

    :param robot: Model to integrate.
    :param dt: Step length.
    :return: Relative energy drift over :data:`ENERGY_DURATION`.
    """
    q, qd = np.array(ENERGY_Q0), np.array(ENERGY_QD0)
    energy0 = robot.kinetic_energy(q, qd) + robot.potential_energy(q)
    states = []
    for _ in range(round(ENERGY_DURATION / dt)):
        q, qd = robot.step(q, qd, (0.0, 0.0, 0.0), dt)
        states.append((q, qd))
    return _energy_drift(robot, states, energy0)


def test_step_conserves_energy_first_order() -> None:
    robot = EndoscopeRobot(RobotParameters(gravity=TILTED_GRAVITY))
    fine = _simulate_euler(robot, 1e-4)
    coarse = _simulate_euler(robot, 1e-3)
    assert fine < EULER_DRIFT_TOL
    # The error shrinks ~linearly with dt: it is integrator error, not a model error.
    assert EULER_ORDER_RATIO[0] < coarse / fine < EULER_ORDER_RATIO[1]


@pytest.mark.parametrize(('coriolis_scale', 'conserves'), [
    (1.0, True), (0.99, False), (1.01, False), (0.0, False)])
def test_rk4_energy_conservation_detects_wrong_coriolis(coriolis_scale: float,
                                                        conserves: bool) -> None:
    robot = EndoscopeRobot(RobotParameters(gravity=TILTED_GRAVITY))

    def derivative(x: np.ndarray) -> np.ndarray:
        q, qd = x[:3], x[3:]
        if coriolis_scale == 1.0:
            qdd = robot.forward_dynamics(q, qd, (0.0, 0.0, 0.0))
        else:
            bias = coriolis_scale * robot.coriolis_matrix(q, qd) @ qd + robot.gravity_vector(q)
            qdd = np.linalg.solve(robot.mass_matrix(q), -bias)
        return np.concatenate([qd, qdd])

    x = np.concatenate([ENERGY_Q0, ENERGY_QD0])
    energy0 = robot.kinetic_energy(x[:3], x[3:]) + robot.potential_energy(x[:3])
    states = []
    for _ in range(round(ENERGY_DURATION / RK4_DT)):
        k1 = derivative(x)
        k2 = derivative(x + RK4_DT / 2 * k1)
        k3 = derivative(x + RK4_DT / 2 * k2)
        k4 = derivative(x + RK4_DT * k3)
        x = x + RK4_DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        states.append((x[:3], x[3:]))
    drift = _energy_drift(robot, states, energy0)
    if conserves:
        assert drift < RK4_DRIFT_TOL
    else:
        assert drift > WRONG_MODEL_MIN_DRIFT


# ---------------------------------------------------------------------------- pinocchio


@pytest.mark.parametrize('parameters', [DEFAULT, RobotParameters(gravity=TILTED_GRAVITY),
                                        general_parameters(9), general_parameters(10)])
def test_matches_pinocchio(parameters: RobotParameters) -> None:
    xml = None if parameters.links == DEFAULT.links else urdf_with_inertias(parameters)
    model = pinocchio_model(parameters, xml)
    data = model.createData()
    assert tuple(model.names)[1:] == JOINT_NAMES
    tip = model.getFrameId(TIP_FRAME)
    robot = EndoscopeRobot(parameters)
    rng = np.random.default_rng(11)
    for q, qd in random_states(12, 10):
        tau = rng.normal(size=3) * (1e-3, 1e-5, 1e-5)
        pin.framesForwardKinematics(model, data, q)
        np.testing.assert_allclose(robot.forward_kinematics(q), data.oMf[tip].translation,
                                   rtol=0.0, atol=1e-15)
        np.testing.assert_allclose(quaternion_to_matrix(robot.tip_quaternion(q)),
                                   data.oMf[tip].rotation, rtol=0.0, atol=1e-14)
        jac = pin.computeFrameJacobian(model, data, q, tip, pin.LOCAL_WORLD_ALIGNED)[:3]
        assert relative_error(robot.jacobian(q), jac) < PIN_RTOL
        mass = pin.crba(model, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        assert relative_error(robot.mass_matrix(q), mass) < PIN_RTOL
        coriolis = pin.computeCoriolisMatrix(model, data, q, qd)
        assert relative_error(robot.coriolis_matrix(q, qd), coriolis) < PIN_RTOL
        nle = pin.nonLinearEffects(model, data, q, qd)
        ours = robot.coriolis_matrix(q, qd) @ qd + robot.gravity_vector(q)
        assert relative_error(ours, nle) < PIN_RTOL
        qdd = pin.aba(model, data, q, qd, tau)
        assert relative_error(robot.forward_dynamics(q, qd, tau), qdd) < PIN_RTOL
        assert robot.kinetic_energy(q, qd) == pytest.approx(
            pin.computeKineticEnergy(model, data, q, qd), rel=PIN_RTOL)
        if any(parameters.gravity):
            gravity = pin.computeGeneralizedGravity(model, data, q)
            assert relative_error(robot.gravity_vector(q), gravity) < PIN_RTOL
            assert robot.potential_energy(q) == pytest.approx(
                pin.computePotentialEnergy(model, data, q), rel=PIN_RTOL)


def test_pinocchio_limits_match_parameters() -> None:
    model = pinocchio_model(DEFAULT)
    limits = DEFAULT.joint_limits
    np.testing.assert_array_equal(model.lowerPositionLimit, limits.lower)
    np.testing.assert_array_equal(model.upperPositionLimit, limits.upper)
    np.testing.assert_array_equal(model.velocityLimit, limits.velocity)
    np.testing.assert_array_equal(model.effortLimit, limits.effort)


# ---------------------------------------------------------------------------- URDF & params


def _floats(text: str) -> tuple[float, ...]:
    """
    Parse a whitespace-separated list of floats.

    :param text: Attribute text.
    :return: The floats.
    """
    return tuple(float(v) for v in text.split())


def test_urdf_numbers_equal_python_parameters() -> None:
    root = ET.parse(URDF_PATH).getroot()
    p = DEFAULT
    for name, link in zip(LINK_NAMES, p.links, strict=True):
        inertial = root.find(f"./link[@name='{name}']/inertial")
        assert float(inertial.find('mass').get('value')) == link.mass
        assert _floats(inertial.find('origin').get('xyz')) == link.com
        assert _floats(inertial.find('origin').get('rpy')) == (0.0, 0.0, 0.0)
        inertia = inertial.find('inertia')
        assert tuple(float(inertia.get(key)) for key in INERTIA_KEYS) == link.inertia
        for kind in ('visual', 'collision'):
            cylinder = root.find(f"./link[@name='{name}']/{kind}/geometry/cylinder")
            assert float(cylinder.get('radius')) == p.outer_diameter / 2.0
    lengths = (p.l1, p.l2, p.lend)
    for name, length in zip(LINK_NAMES, lengths, strict=True):
        cylinder = root.find(f"./link[@name='{name}']/visual/geometry/cylinder")
        assert float(cylinder.get('length')) == length
    joints = {j.get('name'): j for j in root.findall('joint')}
    expected = {'d1': ('prismatic', 'base_link', 'link1', (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
                'theta2': ('revolute', 'link1', 'link2', (0.0, 0.0, p.l1), (1.0, 0.0, 0.0)),
                'theta3': ('revolute', 'link2', 'link3', (0.0, 0.0, p.l2), (0.0, 1.0, 0.0))}
    for i, joint_name in enumerate(JOINT_NAMES):
        joint = joints[joint_name]
        kind, parent, child, xyz, axis = expected[joint_name]
        assert joint.get('type') == kind
        assert joint.find('parent').get('link') == parent
        assert joint.find('child').get('link') == child
        assert _floats(joint.find('origin').get('xyz')) == xyz
        assert _floats(joint.find('axis').get('xyz')) == axis
        limit = joint.find('limit')
        assert float(limit.get('lower')) == p.joint_limits.lower[i]
        assert float(limit.get('upper')) == p.joint_limits.upper[i]
        assert float(limit.get('velocity')) == p.joint_limits.velocity[i]
        assert float(limit.get('effort')) == p.joint_limits.effort[i]
    tip = joints['tip_joint']
    assert tip.get('type') == 'fixed'
    assert tip.find('child').get('link') == TIP_FRAME
    assert _floats(tip.find('origin').get('xyz')) == (0.0, 0.0, p.lend)


def test_default_links_are_steel_tubes() -> None:
    p = DEFAULT
    area = math.pi / 4.0 * (p.outer_diameter ** 2 - p.inner_diameter ** 2)
    for link, length in zip(p.links, (p.l1, p.l2, p.lend), strict=True):
        assert link.mass == pytest.approx(p.density * area * length, rel=1e-14)
        assert link.com == (0.0, 0.0, length / 2.0)
        ixx, ixy, ixz, iyy, iyz, izz = link.inertia
        assert ixy == ixz == iyz == 0.0 and ixx == iyy
        radii_sq = (p.outer_diameter ** 2 + p.inner_diameter ** 2) / 4.0
        assert izz == pytest.approx(link.mass * radii_sq / 2.0, rel=1e-14)
        assert ixx == pytest.approx(link.mass * (3 * radii_sq + length ** 2) / 12.0, rel=1e-14)
    assert [round(link.mass, 8) for link in p.links] == [1.082e-4, 3.6067e-4, 6.1315e-4]


def test_parameters_validation_and_geometry_consistency() -> None:
    with pytest.raises(ValueError, match='from_geometry'):
        RobotParameters(l2=0.02)
    custom = RobotParameters.from_geometry(l2=0.02, gravity=(0.0, 0.0, -9.81))
    assert custom.links == tube_links(l2=0.02)
    assert custom.links[1].com == (0.0, 0.0, 0.01)
    changed = dataclasses.replace(DEFAULT, gravity=[0.0, -9.81, 0.0])
    assert changed.gravity == (0.0, -9.81, 0.0) and changed.links == DEFAULT.links
    with pytest.raises(ValueError):
        LinkInertia(mass=0.0, com=(0.0, 0.0, 0.0), inertia=(1.0, 0.0, 0.0, 1.0, 0.0, 1.0))
    with pytest.raises(ValueError):
        LinkInertia(mass=1.0, com=(0.0, 0.0, 0.0), inertia=(1.0, 2.0, 0.0, 1.0, 0.0, 1.0))
    with pytest.raises(ValueError):
        JointLimits(lower=(0.1, -1.0, -1.0), upper=(0.0, 1.0, 1.0))
    with pytest.raises(ValueError):
        RobotParameters(inner_diameter=0.004, links=DEFAULT.links[::-1])
    with pytest.raises(ValueError):
        RobotParameters(gravity=(0.0, math.nan, 0.0))


def test_module_imports_neither_rclpy_nor_sympy() -> None:
    code = ('import sys, esd_ros.core.robot; '
            "assert not {'rclpy', 'sympy'} & set(sys.modules), sorted(sys.modules)")
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    subprocess.run([sys.executable, '-c', code], check=True, cwd=REPO_ROOT, env=env)

"""
Property-based tests of esd_ros.core.cbf_filter against an independent brute-force QP solution.

The reference enumerates every subset of the active constraints, solves the KKT equality system
of each with numpy and keeps the cheapest candidate that is primal feasible with nonnegative
multipliers: slow, but exact and sharing no code with the filter. Every property runs every
available solver (exact, OSQP, and quadprog when it is installed, as the test extras have it) on
the same inputs and also compares them with each other.
"""

import itertools
import math

from hypothesis import example, given, settings
from hypothesis import strategies as st
import numpy as np
import pytest

from esd_ros.core import cbf_filter, qp_backends
from esd_ros.core.barriers import DepthShellBarrier, TumorMarginBarrier
from esd_ros.core.cbf_filter import (
    DEFAULT_SOLVER,
    CbfSafetyFilter,
    FilterResult,
    FilterStatus,
    SolverKind,
)
from esd_ros.core.qp_exact import ExactSolution, QpStatus
from esd_ros.core.safe_set import SafeSet

CONSTRAINT_TOLERANCE = 1e-9  # m/s, the filter's guarantee on every active constraint
MATCH_TOLERANCE = 1e-9  # m/s, agreement with the brute-force reference
# m/s: no node accepts a faster velocity (esd_ros.ros.messages.MAX_ABS_SPEED_M_S; not imported, the
# model's tests need no ROS messages).
MAX_ABS_SPEED_M_S = 1.0
REFERENCE_TOLERANCE = 1e-12  # m/s, feasibility / multiplier slack inside the reference
RANK_TOLERANCE = 1e-9  # singular value below which a subset counts as dependent
EXAMPLES = 300
HOLDS = (FilterStatus.HOLD_INFEASIBLE, FilterStatus.HOLD_CHECK_FAILED)
# Every built-in solver that can run here (quadprog is optional).
SOLVERS = tuple(kind for kind in SolverKind if qp_backends.BACKENDS[kind.value]().available)

# --- independent reference -----------------------------------------------------------------


def brute_force_qp(desired, values, gradients, active, alpha):
    """
    Solve min |v - v_d|^2 s.t. g_i . v >= -alpha h_i (active i) by active-set enumeration.

    :return: The optimal velocity, or None if no subset gives a feasible KKT point.
    """
    rows = np.flatnonzero(active)
    bound = -alpha * np.asarray(values)
    best, best_cost = None, math.inf
    for size in range(len(rows) + 1):
        for subset in itertools.combinations(rows, size):
            subset = list(subset)
            g = gradients[subset].reshape(size, 3)
            if size and np.linalg.matrix_rank(g, tol=RANK_TOLERANCE) < size:
                continue  # dependent rows: an independent subset gives the same point
            # [I  -G^T] [v  ]   [v_d]
            # [G   0  ] [lam] = [b  ]
            kkt = np.zeros((3 + size, 3 + size))
            kkt[:3, :3] = np.eye(3)
            kkt[:3, 3:] = -g.T
            kkt[3:, :3] = g
            rhs = np.concatenate([desired, bound[subset]])
            solution = np.linalg.lstsq(kkt, rhs, rcond=None)[0]
            if np.max(np.abs(kkt @ solution - rhs)) > REFERENCE_TOLERANCE:
                continue
            velocity, multipliers = solution[:3], solution[3:]
            if np.any(multipliers < -REFERENCE_TOLERANCE):
                continue
            if np.any(gradients[rows] @ velocity - bound[rows] < -REFERENCE_TOLERANCE):
                continue
            cost = float(np.sum((velocity - desired) ** 2))
            if cost < best_cost:
                best, best_cost = velocity, cost
    return best


def active_slack(result_velocity, values, gradients, active, alpha):
    return (gradients @ result_velocity + alpha * np.asarray(values))[active]


# Ulps of the largest term that two evaluations of grad . v + alpha h may differ by (the filter
# sums on Python floats, numpy's matmul with fused multiply-adds).
ROUNDING_ULPS = 8


def slack_rounding(result_velocity, values, gradients, active, alpha):
    """Bound how far rounding alone can move a slack (~1e-18 m/s at mm/s, more on huge ones)."""
    terms = np.abs(gradients) @ np.abs(result_velocity) + alpha * np.abs(np.asarray(values))
    return (ROUNDING_ULPS * np.finfo(float).eps * terms)[active]


# --- problem generation --------------------------------------------------------------------

unit_component = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
direction = st.tuples(unit_component, unit_component, unit_component).filter(
    lambda v: math.hypot(*v) > 0.1
)
speed_component = st.floats(-0.01, 0.01, allow_nan=False, allow_infinity=False)  # m/s
alphas = st.floats(0.05, 5.0, allow_nan=False, allow_infinity=False)


def unit(vector):
    vector = np.asarray(vector, dtype=float)
    return vector / np.linalg.norm(vector)


@st.composite
def barrier_problems(draw, allow_depth=True, max_tumors=4):
    """
    Tip outside the margins of 1..max_tumors random spheres, optionally with a depth row.

    :return: (safe_set, position, values, gradients, active).
    """
    position = np.array(draw(st.tuples(*[st.floats(-0.05, 0.05)] * 3)))
    barriers = []
    for index in range(draw(st.integers(1, max_tumors))):
        distance = draw(st.floats(1e-3, 0.02))
        margin = distance * draw(st.floats(0.05, 1.0))  # h = distance - margin >= 0
        center = position - distance * unit(draw(direction))
        barriers.append(TumorMarginBarrier(f'tumor/t{index}', tuple(center), margin))
    depth_state = draw(st.sampled_from(['none', 'inside', 'latched_outside', 'not_entered']))
    if not allow_depth:
        depth_state = 'none'
    if depth_state != 'none':
        host = barriers[draw(st.integers(0, len(barriers) - 1))]
        distance = float(np.linalg.norm(position - np.array(host.center)))
        if depth_state == 'inside':
            shell = distance * draw(st.floats(1.0, 2.0))  # h >= 0
        else:
            shell = distance * draw(st.floats(0.5, 0.999))  # h < 0: left the shell
        shell = max(shell, host.radius * 1.01)
        barriers.append(DepthShellBarrier('depth/host', host.center, shell))
    safe_set = SafeSet(barriers)
    values, gradients = safe_set.evaluate(position)
    active = np.ones(safe_set.size, dtype=bool)
    if depth_state == 'not_entered' and values[-1] < 0:
        active[-1] = False
    return safe_set, position, values, gradients, active


def make_filter(size, alpha, solver=DEFAULT_SOLVER, **kwargs):
    return CbfSafetyFilter(size, alpha=alpha, solver=solver, **kwargs)


def check_against_reference(result, reference, values, gradients, active, alpha):
    """Assert what every filter answer must satisfy, given the brute-force reference."""
    assert isinstance(result, FilterResult)
    assert result.safe_velocity.shape == (3,)
    assert np.all(np.isfinite(result.safe_velocity))
    assert result.constraint_slack.shape == values.shape
    assert np.all(result.constraint_slack[~active] == math.inf)
    if result.status in (FilterStatus.NOMINAL, FilterStatus.ACTIVE):
        slack = active_slack(result.safe_velocity, values, gradients, active, alpha)
        rounding = slack_rounding(result.safe_velocity, values, gradients, active, alpha)
        assert np.all(slack >= -(CONSTRAINT_TOLERANCE + rounding))
        assert np.all(np.abs(result.constraint_slack[active] - slack) <= 1e-15 + rounding)
    if reference is None:
        # Infeasible (a depth row latched outside can conflict with a tumor): hold or a
        # velocity that is still safe to the tolerance.
        assert result.status in (*HOLDS, FilterStatus.ACTIVE)
        if result.status in HOLDS:
            assert np.array_equal(result.safe_velocity, np.zeros(3))
        return
    if np.max(np.abs(reference)) > MAX_ABS_SPEED_M_S and result.status in HOLDS:
        # A nearly parallel pair of rows can put the optimum at metres per second, beyond what
        # any node accepts as a velocity (the controller rejects it as absurd): there holding
        # zero velocity is as safe an answer (OSQP's iterations stop short on such problems).
        assert np.array_equal(result.safe_velocity, np.zeros(3))
        return
    assert result.status in (FilterStatus.NOMINAL, FilterStatus.ACTIVE), result.status
    assert np.max(np.abs(result.safe_velocity - reference)) <= MATCH_TOLERANCE
    if result.status is FilterStatus.NOMINAL:
        assert result.solve_time_s == 0.0
        assert result.solver is None
    else:
        assert result.solve_time_s > 0.0
        assert result.solver in SOLVERS


# --- properties ----------------------------------------------------------------------------


# Problems hypothesis found: a row 1e-10 off parallel puts the optimum at 1e8 m/s, where a
# slack's rounding exceeds 1e-9 (FOUND_HUGE); two rows 1e-3 off parallel put it at 4.9 m/s,
# where OSQP stops short and holds (FOUND_FAST).
FOUND_HUGE = (None, None, np.array([7.8125e-03, 0.0, 0.0, -1.73472348e-18, -7.734375e-03]),
              np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1e-10, 1.0, 0.0],
                        [-math.sqrt(0.5), 0.0, -math.sqrt(0.5)], [-0.0, -1.0, -0.0]]),
              np.ones(5, dtype=bool))
FOUND_FAST = (None, None,
              np.array([0.0078125, 0.00045563, 0.0078125, 0.01171875, 0.0078125, -0.0078125]),
              np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, -0.6, 0.8],
                        [9.44451561e-04, -9.99999554e-01, 0.0], [-0.0, 0.6, -0.8]]),
              np.ones(6, dtype=bool))


@settings(max_examples=EXAMPLES, deadline=None)
@given(problem=barrier_problems(), desired=st.tuples(*[speed_component] * 3), alpha=alphas)
@example(problem=FOUND_HUGE, desired=(0.0, 0.0, 0.0), alpha=5.0)
@example(problem=FOUND_HUGE, desired=(0.0, 0.0, 0.0), alpha=1.0)
def test_output_is_safe_and_matches_the_reference(problem, desired, alpha):
    _, _, values, gradients, active = problem
    desired = np.array(desired)
    reference = brute_force_qp(desired, values, gradients, active, alpha)
    results = {}
    for solver in SOLVERS:
        results[solver] = make_filter(len(values), alpha, solver).filter(
            desired, values, gradients, active
        )
        check_against_reference(results[solver], reference, values, gradients, active, alpha)
    exact = results[SolverKind.EXACT]
    for solver in SOLVERS[1:]:
        general = results[solver]
        # The same NOMINAL decision and slack bits; the same velocity to 1e-9 whenever both
        # answer.
        if FilterStatus.NOMINAL in (exact.status, general.status):
            assert exact.status is general.status is FilterStatus.NOMINAL
            assert exact.safe_velocity.tobytes() == general.safe_velocity.tobytes()
            assert exact.constraint_slack.tobytes() == general.constraint_slack.tobytes()
        elif exact.status is general.status is FilterStatus.ACTIVE:
            assert np.max(np.abs(exact.safe_velocity - general.safe_velocity)) <= MATCH_TOLERANCE


@settings(max_examples=EXAMPLES, deadline=None)
@given(
    problem=barrier_problems(max_tumors=8),
    desired=st.tuples(*[speed_component] * 3),
    alpha=alphas,
)
@example(problem=FOUND_FAST, desired=(0.0, 0.0, 0.0), alpha=1.0)
def test_up_to_nine_constraints_match_the_reference(problem, desired, alpha):
    _, _, values, gradients, active = problem
    desired = np.array(desired)
    reference = brute_force_qp(desired, values, gradients, active, alpha)
    for solver in SOLVERS:
        result = make_filter(len(values), alpha, solver).filter(desired, values, gradients, active)
        check_against_reference(result, reference, values, gradients, active, alpha)


@settings(max_examples=EXAMPLES, deadline=None)
@given(problem=barrier_problems(), desired=st.tuples(*[speed_component] * 3), alpha=alphas)
def test_safe_desired_velocity_is_returned_unchanged(problem, desired, alpha):
    _, _, values, gradients, active = problem
    desired = np.array(desired)
    slack = active_slack(desired, values, gradients, active, alpha)
    for solver in SOLVERS:
        result = make_filter(len(values), alpha, solver).filter(desired, values, gradients,
                                                                active)
        if np.all(slack >= 0.0):
            assert result.status is FilterStatus.NOMINAL
            assert result.safe_velocity.tobytes() == desired.tobytes()
            assert result.safe_velocity is not desired
        else:
            # Never passed through: either corrected to satisfy every constraint, or a hold.
            assert result.status is not FilterStatus.NOMINAL
            if result.status is FilterStatus.ACTIVE:
                slack_out = active_slack(result.safe_velocity, values, gradients, active, alpha)
                assert np.all(slack_out >= -CONSTRAINT_TOLERANCE)
            else:
                assert np.array_equal(result.safe_velocity, np.zeros(3))


@settings(max_examples=EXAMPLES, deadline=None)
@given(
    problem=barrier_problems(allow_depth=False),
    heading=direction,
    speed=st.floats(0.0, 0.02),
    alpha=alphas,
)
def test_velocity_scaled_into_the_safe_set_is_nominal(problem, heading, speed, alpha):
    _, _, values, gradients, active = problem
    values = np.maximum(values, 0.0)  # margins touching the tip may round to h = -1e-18
    heading = unit(heading)
    rates = gradients @ heading  # every h >= 0 here, so a short enough step is safe
    approaching = rates < 0
    with np.errstate(over='ignore'):  # a denormal rate gives an infinite (harmless) limit
        limit = np.min(alpha * values[approaching] / -rates[approaching], initial=math.inf)
    desired = heading * min(speed, 0.5 * limit)
    for solver in SOLVERS:
        result = make_filter(len(values), alpha, solver).filter(desired, values, gradients,
                                                                active)
        assert result.status is FilterStatus.NOMINAL
        assert result.safe_velocity.tobytes() == desired.tobytes()


@settings(max_examples=EXAMPLES, deadline=None)
@given(
    axis=direction,
    depths=st.tuples(st.floats(0.01, 1.0), st.floats(0.01, 1.0)),
    distance=st.floats(1e-3, 0.02),
    desired=st.tuples(*[speed_component] * 3),
    alpha=alphas,
    extra=st.integers(0, 2),
    seed=st.integers(0, 2**32 - 1),
)
def test_conflicting_constraints_hold(axis, depths, distance, desired, alpha, extra, seed):
    # The tip is inside two opposite margins: one requires moving along +axis, the other -axis.
    axis = unit(axis)
    position = np.zeros(3)
    barriers = [
        TumorMarginBarrier('tumor/plus', tuple(distance * axis), distance * (1 + depths[0])),
        TumorMarginBarrier('tumor/minus', tuple(-distance * axis), distance * (1 + depths[1])),
    ]
    rng = np.random.default_rng(seed)
    for index in range(extra):
        center = rng.normal(size=3) * 0.02
        barriers.append(TumorMarginBarrier(f'tumor/x{index}', tuple(center),
                                           0.5 * float(np.linalg.norm(center))))
    values, gradients = SafeSet(barriers).evaluate(position)
    active = np.ones(len(barriers), dtype=bool)
    assert brute_force_qp(np.array(desired), values, gradients, active, alpha) is None
    for solver in SOLVERS:
        safe_filter = make_filter(len(barriers), alpha, solver)
        result = safe_filter.filter(desired, values, gradients, active)
        assert result.status in HOLDS
        assert np.array_equal(result.safe_velocity, np.zeros(3))
        assert np.all(np.isfinite(result.safe_velocity))
        np.testing.assert_allclose(result.constraint_slack, alpha * values, rtol=0, atol=1e-18)


@pytest.mark.parametrize('solver', SOLVERS)
def test_tumor_and_depth_with_inverted_radii_hold(solver):
    # A (mis-configured) depth shell smaller than the margin: both rows violated, opposite.
    barriers = [
        TumorMarginBarrier('tumor/a', (0.0, 0.0, 0.0), 0.01),
        DepthShellBarrier('depth/a', (0.0, 0.0, 0.0), 0.004),
    ]
    values, gradients = SafeSet(barriers).evaluate((0.006, 0.0, 0.0))
    result = make_filter(2, 1.0, solver).filter([1e-3, 0.0, 0.0], values, gradients,
                                                [True, True])
    assert result.status in HOLDS
    assert np.array_equal(result.safe_velocity, np.zeros(3))


@pytest.mark.parametrize('solver', SOLVERS)
@pytest.mark.parametrize('clearance', [0.0, 1e-15, 1e-12, 1e-9])
def test_degenerate_corner_matches_the_reference(clearance, solver):
    # Three margins and a depth shell all touching the tip (h ~ 0): the feasible set is a thin
    # cone, OSQP's dual is degenerate and ADMM converges slowly; the refinement must still give
    # the exact answer.
    position = np.array([0.001, -0.002, 0.003])
    barriers = []
    for index, heading in enumerate([(1, 0, 0), (-0.5, 0.8, 0.1), (-0.4, -0.7, 0.6)]):
        center = position - 0.01 * unit(heading)
        barriers.append(TumorMarginBarrier(f'tumor/t{index}', tuple(center), 0.01 - clearance))
    barriers.append(DepthShellBarrier('depth/t0', barriers[0].center, 0.01 + clearance))
    values, gradients = SafeSet(barriers).evaluate(position)
    active = np.ones(4, dtype=bool)
    for desired in ([-3e-3, 1e-3, 2e-3], [2e-3, -1e-3, -4e-3], [0.0, 0.0, -1e-2]):
        desired = np.array(desired)
        result = make_filter(4, 2.0, solver).filter(desired, values, gradients, active)
        reference = brute_force_qp(desired, values, gradients, active, 2.0)
        assert reference is not None
        assert result.status in (FilterStatus.NOMINAL, FilterStatus.ACTIVE)
        assert np.max(np.abs(result.safe_velocity - reference)) <= MATCH_TOLERANCE
        assert np.all(active_slack(result.safe_velocity, values, gradients, active, 2.0)
                      >= -CONSTRAINT_TOLERANCE)


@pytest.mark.parametrize('solver', SOLVERS)
def test_single_constraint_by_hand(solver):
    # h = 1 mm, gradient +x, alpha = 2: v_x >= -2 mm/s.
    result = make_filter(1, 2.0, solver).filter(
        [-5e-3, 1e-3, 0.0], [1e-3], [[1.0, 0.0, 0.0]], [True]
    )
    assert result.status is FilterStatus.ACTIVE
    np.testing.assert_allclose(result.safe_velocity, [-2e-3, 1e-3, 0.0], rtol=0, atol=1e-18)
    np.testing.assert_allclose(result.constraint_slack, [0.0], rtol=0, atol=1e-18)


def test_no_active_constraints_is_nominal():
    desired = np.array([1e-3, -2e-3, 3e-3])
    result = make_filter(2, 1.0).filter(
        desired, [-1.0, -1.0], [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [False, False]
    )
    assert result.status is FilterStatus.NOMINAL
    assert result.safe_velocity.tobytes() == desired.tobytes()
    assert np.all(result.constraint_slack == math.inf)
    result = CbfSafetyFilter(0, alpha=1.0).filter(desired, [], np.zeros((0, 3)), [])
    assert result.status is FilterStatus.NOMINAL
    assert result.safe_velocity.tobytes() == desired.tobytes()


@pytest.mark.parametrize('solver', SOLVERS)
def test_inactive_rows_are_ignored(solver):
    # The second row would forbid everything, but it is not active.
    values = [1e-3, -1.0]
    gradients = [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    result = make_filter(2, 1.0, solver).filter([-3e-3, 0.0, 0.0], values, gradients,
                                                [True, False])
    assert result.status is FilterStatus.ACTIVE
    np.testing.assert_allclose(result.safe_velocity, [-1e-3, 0.0, 0.0], rtol=0, atol=1e-18)
    assert result.constraint_slack[1] == math.inf


# --- invalid inputs ------------------------------------------------------------------------

GOOD = (
    np.array([-3e-3, 0.0, 1e-3]),
    np.array([1e-3, 2e-3]),
    np.array([[1.0, 0.0, 0.0], [0.0, 0.6, 0.8]]),
    np.array([True, True]),
)


def with_input(index, replacement):
    inputs = list(GOOD)
    inputs[index] = replacement
    return inputs


def with_element(index, flat_position, value):
    array = np.array(GOOD[index], dtype=float)
    array.reshape(-1)[flat_position % array.size] = value
    return with_input(index, array)


INVALID_INPUTS = [
    with_input(0, [0.0, 0.0]),
    with_input(0, np.zeros((1, 3))),
    with_input(0, 'fast'),
    with_input(0, None),
    with_input(0, [1e-3, 'a', 0.0]),
    with_input(1, [1e-3]),
    with_input(1, np.zeros((2, 1))),
    with_input(1, 1e-3),
    with_input(2, np.zeros((2, 2))),
    with_input(2, np.zeros(6)),
    with_input(2, np.zeros((3, 3))),
    with_input(3, [True]),
    with_input(3, np.array([1, 1])),
    with_input(3, np.array([1.0, 0.0])),
    with_input(3, None),
    with_input(0, [1e20, 0.0, 0.0]),
]


@pytest.mark.parametrize('inputs', INVALID_INPUTS)
def test_invalid_inputs_hold(inputs):
    for solver in SOLVERS:
        result = make_filter(2, 1.0, solver).filter(*inputs)
        assert result.status is FilterStatus.INVALID_INPUT
        assert np.array_equal(result.safe_velocity, np.zeros(3))
        assert result.constraint_slack.shape == (2,)
        assert result.solve_time_s == 0.0
        assert result.solver is None


@settings(max_examples=EXAMPLES, deadline=None)
@given(
    index=st.integers(0, 2),
    flat_position=st.integers(0, 5),
    value=st.sampled_from([math.nan, math.inf, -math.inf]),
)
def test_non_finite_inputs_hold(index, flat_position, value):
    for solver in SOLVERS:
        result = make_filter(2, 1.0, solver).filter(*with_element(index, flat_position, value))
        assert result.status is FilterStatus.INVALID_INPUT
        assert np.array_equal(result.safe_velocity, np.zeros(3))
        assert np.all(np.isnan(result.constraint_slack))


@pytest.mark.parametrize('solver', SOLVERS)
def test_non_finite_inputs_in_inactive_rows_hold_too(solver):
    inputs = with_element(1, 1, math.nan)
    inputs[3] = np.array([True, False])
    assert make_filter(2, 1.0, solver).filter(*inputs).status is FilterStatus.INVALID_INPUT


@pytest.mark.parametrize('limit_factor, valid', [(1.0, True), (1.0 + 1e-15, False)])
def test_input_magnitude_limit_is_per_element(limit_factor, valid):
    # Every element may reach the limit (the check is not on a sum or a norm).
    limit = cbf_filter.MAX_INPUT_MAGNITUDE * limit_factor
    inputs = [np.array([limit, -limit, 0.0]), np.array([limit, -limit]),
              np.array([[limit, -limit, limit], [0.0, 1.0, 0.0]]), np.array([False, True])]
    result = make_filter(2, 1.0).filter(*inputs)
    assert (result.status is not FilterStatus.INVALID_INPUT) is valid


@pytest.mark.parametrize('solver', SOLVERS)
def test_filter_recovers_after_invalid_and_infeasible_calls(solver):
    safe_filter = make_filter(2, 1.0, solver)
    expected = safe_filter.filter(*GOOD)
    safe_filter.filter(*with_element(0, 0, math.nan))
    opposite = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    held = safe_filter.filter(GOOD[0], [-1e-3, -1e-3], opposite, GOOD[3])
    assert held.status in HOLDS
    again = safe_filter.filter(*GOOD)
    assert again.status is expected.status is FilterStatus.ACTIVE
    np.testing.assert_allclose(again.safe_velocity, expected.safe_velocity, rtol=0, atol=1e-18)


# --- safety nets ---------------------------------------------------------------------------


def backend_of(safe_filter, solver):
    """Return the filter's backend of one solver of its chain."""
    return dict(safe_filter._chain)[solver]


@pytest.mark.parametrize('bad', [(-1.0, 0.0, 0.0), (math.nan, 0.0, 0.0)])
@pytest.mark.parametrize('solver', SOLVERS)
def test_failed_check_holds(monkeypatch, solver, bad):
    # Every backend of the chain answers something unsafe (or NaN): each is asked, then hold.
    safe_filter = make_filter(2, 1.0, solver)
    asked = []

    def answering(kind):
        def solve(*args):
            asked.append(kind)
            return np.array(bad)
        return solve

    for kind in safe_filter.solver_chain:
        monkeypatch.setattr(backend_of(safe_filter, kind), 'solve', answering(kind))
    result = safe_filter.filter(*GOOD)
    assert result.status is FilterStatus.HOLD_CHECK_FAILED
    assert np.array_equal(result.safe_velocity, np.zeros(3))
    assert asked == list(safe_filter.solver_chain)
    assert result.solver is safe_filter.solver_chain[-1]


def test_default_chain_is_exact_then_osqp():
    assert make_filter(2, 1.0, SolverKind.EXACT).solver_chain == (SolverKind.EXACT,
                                                                  SolverKind.OSQP)
    assert make_filter(2, 1.0, SolverKind.OSQP).solver_chain == (SolverKind.OSQP,)


def broken_update(**kwargs):
    raise ValueError('bad data')


def test_solver_exception_holds(monkeypatch):
    safe_filter = make_filter(2, 1.0, SolverKind.OSQP)
    monkeypatch.setattr(backend_of(safe_filter, SolverKind.OSQP)._solver, 'update',
                        broken_update)
    result = safe_filter.filter(*GOOD)
    assert result.status is FilterStatus.HOLD_INFEASIBLE
    assert np.array_equal(result.safe_velocity, np.zeros(3))


def test_exact_solver_does_not_need_osqp_but_falls_back_to_it(monkeypatch):
    safe_filter = make_filter(2, 1.0, SolverKind.EXACT)
    monkeypatch.setattr(backend_of(safe_filter, SolverKind.OSQP)._solver, 'update',
                        broken_update)
    result = safe_filter.filter(*GOOD)
    assert result.status is FilterStatus.ACTIVE
    assert result.solver is SolverKind.EXACT
    # Infeasible: the exact solver has no answer, OSQP is asked (and is broken here): hold.
    opposite = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    result = safe_filter.filter(GOOD[0], [-1e-3, -1e-3], opposite, GOOD[3])
    assert result.status is FilterStatus.HOLD_INFEASIBLE
    assert result.solver is SolverKind.OSQP
    assert np.array_equal(result.safe_velocity, np.zeros(3))


@pytest.mark.parametrize('status', [QpStatus.FAILED, QpStatus.INFEASIBLE])
def test_exact_solver_without_answer_falls_back_to_osqp(monkeypatch, status):
    monkeypatch.setattr(qp_backends, 'solve_validated',
                        lambda *args: ExactSolution(status, None, (), (), 1))
    result = make_filter(2, 1.0, SolverKind.EXACT).filter(*GOOD)
    expected = make_filter(2, 1.0, SolverKind.OSQP).filter(*GOOD)
    assert result.status is expected.status is FilterStatus.ACTIVE
    assert result.solver is SolverKind.OSQP
    assert result.safe_velocity.tobytes() == expected.safe_velocity.tobytes()


@pytest.mark.parametrize('bad', [(-1.0, 0.0, 0.0), (math.nan, 0.0, 0.0), (math.inf, 0.0, 0.0)])
def test_exact_answer_failing_the_check_falls_back_to_osqp(monkeypatch, bad):
    # Defence in depth: a "certified" answer is still checked, and a failure goes to OSQP.
    monkeypatch.setattr(qp_backends, 'solve_validated',
                        lambda *args: ExactSolution(QpStatus.SOLVED, bad, (0,), (1.0,), 1))
    result = make_filter(2, 1.0, SolverKind.EXACT).filter(*GOOD)
    expected = make_filter(2, 1.0, SolverKind.OSQP).filter(*GOOD)
    assert result.status is FilterStatus.ACTIVE
    assert result.solver is SolverKind.OSQP
    assert result.safe_velocity.tobytes() == expected.safe_velocity.tobytes()


def test_result_names_the_solver():
    safe_filter = make_filter(2, 1.0)
    assert safe_filter.solver is DEFAULT_SOLVER is SolverKind.EXACT
    assert safe_filter.filter(np.zeros(3), *GOOD[1:]).solver is None
    assert safe_filter.filter(*GOOD).solver is SolverKind.EXACT
    for solver in SOLVERS:
        assert make_filter(2, 1.0, solver.value).filter(*GOOD).solver is solver


def test_out_of_range_scaled_bounds_hold_without_a_stale_answer(capfd):
    # alpha * |h| / velocity_scale = 1e31 exceeds OSQP's infinity (1e30): OSQP would reject the
    # update with a printed error and keep solving the previous problem.
    safe_filter = CbfSafetyFilter(1, alpha=1.0, solver=SolverKind.OSQP)
    first = safe_filter.filter([-5e-3, 0.0, 0.0], [1e-3], [[1.0, 0.0, 0.0]], [True])
    assert first.status is FilterStatus.ACTIVE
    safe_filter.alpha = 1e31
    result = safe_filter.filter([-5e-3, 0.0, 0.0], [-1e-3], [[1.0, 0.0, 0.0]], [True])
    assert result.status is FilterStatus.HOLD_INFEASIBLE
    assert np.array_equal(result.safe_velocity, np.zeros(3))
    captured = capfd.readouterr()
    assert captured.out == '' and captured.err == ''


def test_exact_solver_has_no_range_limit(capfd):
    # The same problem has an exact (absurd but certified) answer: v_x = alpha |h| = 1e28 m/s,
    # which the independent check accepts; nothing is printed.
    safe_filter = CbfSafetyFilter(1, alpha=1e31, solver=SolverKind.EXACT)
    result = safe_filter.filter([-5e-3, 0.0, 0.0], [-1e-3], [[1.0, 0.0, 0.0]], [True])
    assert result.status is FilterStatus.ACTIVE
    assert result.solver is SolverKind.EXACT
    np.testing.assert_allclose(result.safe_velocity, [1e28, 0.0, 0.0], rtol=1e-15, atol=0)
    captured = capfd.readouterr()
    assert captured.out == '' and captured.err == ''


@pytest.mark.parametrize('solver', SOLVERS)
def test_nothing_is_printed(capfd, solver):
    rng = np.random.default_rng(3)
    safe_filter = make_filter(3, 1.0, solver)
    for _ in range(50):
        gradients = rng.normal(size=(3, 3))
        gradients /= np.linalg.norm(gradients, axis=1, keepdims=True)
        safe_filter.filter(rng.normal(size=3) * 1e-2, rng.uniform(-1e-3, 1e-2, 3), gradients,
                           np.ones(3, dtype=bool))
    captured = capfd.readouterr()
    assert captured.out == '' and captured.err == ''


# --- determinism and configuration ---------------------------------------------------------


def random_sequence(seed, size, length):
    rng = np.random.default_rng(seed)
    calls = []
    for _ in range(length):
        gradients = rng.normal(size=(size, 3))
        gradients /= np.linalg.norm(gradients, axis=1, keepdims=True)
        values = rng.uniform(-2e-3, 1e-2, size)  # some violated: includes infeasible calls
        calls.append((rng.normal(size=3) * 5e-3, values, gradients, rng.random(size) < 0.9))
    return calls


@pytest.mark.parametrize('solver', SOLVERS)
@pytest.mark.parametrize('size', [1, 3, 5])
def test_two_instances_are_bitwise_identical(size, solver):
    first, second = make_filter(size, 0.7, solver), make_filter(size, 0.7, solver)
    statuses = set()
    for call in random_sequence(size, size, 200):
        a, b = first.filter(*call), second.filter(*call)
        assert a.status is b.status
        assert a.safe_velocity.tobytes() == b.safe_velocity.tobytes()
        assert a.constraint_slack.tobytes() == b.constraint_slack.tobytes()
        statuses.add(a.status)
    assert FilterStatus.ACTIVE in statuses


@pytest.mark.parametrize('solver', SOLVERS)
@pytest.mark.parametrize('size', [2, 5])
def test_output_does_not_depend_on_the_filter_history(size, solver):
    # A filter that has been through valid, infeasible and invalid calls answers exactly like a
    # fresh one: a logged tick can be replayed offline.
    used = make_filter(size, 0.7, solver)
    for index, call in enumerate(random_sequence(100 + size, size, 150)):
        if index % 7 == 0:
            used.filter(call[0] * math.nan, *call[1:])
        fresh = make_filter(size, 0.7, solver)
        a, b = used.filter(*call), fresh.filter(*call)
        assert a.status is b.status
        assert a.safe_velocity.tobytes() == b.safe_velocity.tobytes()
        assert a.constraint_slack.tobytes() == b.constraint_slack.tobytes()


@pytest.mark.parametrize('bad', [0.0, -1.0, math.nan, math.inf, -math.inf, '1.0', None, True])
def test_alpha_setter_validation(bad):
    safe_filter = make_filter(1, 1.0)
    with pytest.raises(ValueError, match='alpha') as error:
        safe_filter.alpha = bad
    assert repr(bad) in str(error.value)
    assert safe_filter.alpha == 1.0
    with pytest.raises(ValueError, match='alpha'):
        CbfSafetyFilter(1, alpha=bad)


@pytest.mark.parametrize('solver', SOLVERS)
def test_alpha_setter_changes_the_constraint(solver):
    safe_filter = make_filter(1, 1.0, solver)
    safe_filter.alpha = 3.0
    assert safe_filter.alpha == 3.0
    result = safe_filter.filter([-1e-2, 0.0, 0.0], [1e-3], [[1.0, 0.0, 0.0]], [True])
    np.testing.assert_allclose(result.safe_velocity, [-3e-3, 0.0, 0.0], rtol=0, atol=1e-18)


@pytest.mark.parametrize(
    'kwargs, error',
    [
        (dict(num_constraints=-1), ValueError),
        (dict(num_constraints=2.0), TypeError),
        (dict(num_constraints=True), TypeError),
        (dict(num_constraints='2'), TypeError),
        (dict(velocity_scale=0.0), ValueError),
        (dict(velocity_scale=math.nan), ValueError),
        (dict(check_tolerance=-1e-9), ValueError),
        (dict(check_tolerance=math.inf), ValueError),
        (dict(solver='qpoases'), ValueError),
        (dict(solver=None), ValueError),
        (dict(issf_epsilon=0.0), ValueError),
        (dict(issf_epsilon=-1.0), ValueError),
        (dict(issf_epsilon=math.nan), ValueError),
        (dict(issf_epsilon='1'), ValueError),
        (dict(issf_epsilon=True), ValueError),
        (dict(disturbance_margin=-1e-3), ValueError),
        (dict(disturbance_margin=math.nan), ValueError),
        (dict(disturbance_margin=math.inf), ValueError),
        (dict(disturbance_margin=None), ValueError),
    ],
)
def test_constructor_validation(kwargs, error):
    arguments = dict(num_constraints=2, alpha=1.0) | kwargs
    with pytest.raises(error):
        CbfSafetyFilter(arguments.pop('num_constraints'), **arguments)


def test_num_constraints_accepts_numpy_integers():
    safe_filter = CbfSafetyFilter(np.int64(2), alpha=1.0)
    assert safe_filter.num_constraints == 2 and type(safe_filter.num_constraints) is int
    with pytest.raises(TypeError):
        CbfSafetyFilter(np.bool_(True), alpha=1.0)


def test_filter_runs_on_a_safe_set_of_protocol_barriers():
    """The filter only sees the safe set's arrays: any barrier kind works through it."""
    margin = TumorMarginBarrier('tumor/a', (0.0, 0.0, 0.0), 0.003)
    shell = DepthShellBarrier('depth/a', (0.0, 0.0, 0.0), 0.006)
    safe_set = SafeSet([margin, shell])
    position = (0.004, 0.0, 0.0)  # 1 mm outside the margin, 2 mm inside the shell
    values, gradients = safe_set.evaluate(position)
    safe_filter = CbfSafetyFilter(safe_set.size, alpha=1.0)
    result = safe_filter.filter([-0.01, 0.0, 0.0], values, gradients, np.array([True, True]))
    assert result.status is FilterStatus.ACTIVE
    # Towards the tumor: clipped to -alpha h of the margin (1 mm at 1/s).
    np.testing.assert_allclose(result.safe_velocity, [-1e-3, 0.0, 0.0], rtol=0, atol=1e-12)


def test_solver_names_parse():
    assert SolverKind.parse('exact') is SolverKind.EXACT
    assert SolverKind.parse(SolverKind.OSQP) is SolverKind.OSQP
    assert SolverKind.parse('quadprog') is SolverKind.QUADPROG
    with pytest.raises(ValueError, match='exact, osqp, quadprog'):
        SolverKind.parse('fast')
    assert CbfSafetyFilter(1, alpha=1.0, solver='osqp').solver is SolverKind.OSQP
    with pytest.raises(ValueError, match="exact, osqp, quadprog.*'fast'"):
        CbfSafetyFilter(1, alpha=1.0, solver='fast')


# --- robust (ISSf) constraint ------------------------------------------------------------------

EPSILONS = st.floats(100.0, 1e5)  # s/m: 1/epsilon from 10 mm/s down to 0.01 mm/s
MARGINS = st.floats(0.0, 5e-3)  # m/s


def robust_values(values, gradients, alpha, epsilon, margin):
    """Barrier values whose plain bound -alpha h' equals the robust bound of (values, eps, d)."""
    norms = np.linalg.norm(gradients, axis=1)
    return np.asarray(values) - (norms**2 / epsilon + norms * margin) / alpha


@pytest.mark.parametrize('solver', SOLVERS)
@pytest.mark.parametrize('off', [dict(issf_epsilon=None, disturbance_margin=0.0),
                                 dict(issf_epsilon=math.inf), dict(disturbance_margin=0.0)])
def test_robust_terms_off_are_bitwise_the_plain_filter(solver, off):
    plain, robust = make_filter(4, 0.7, solver), make_filter(4, 0.7, solver, **off)
    for call in random_sequence(41, 4, 200):
        a, b = plain.filter(*call), robust.filter(*call)
        assert a.status is b.status
        assert a.safe_velocity.tobytes() == b.safe_velocity.tobytes()
        assert a.constraint_slack.tobytes() == b.constraint_slack.tobytes()


@settings(max_examples=EXAMPLES, deadline=None)
@given(problem=barrier_problems(), desired=st.tuples(*[speed_component] * 3), alpha=alphas,
       epsilon=st.one_of(st.none(), EPSILONS), margin=MARGINS)
def test_robust_filter_matches_the_shifted_reference(problem, desired, alpha, epsilon, margin):
    _, _, values, gradients, active = problem
    desired = np.array(desired)
    shifted = robust_values(values, gradients, alpha, math.inf if epsilon is None else epsilon,
                            margin)
    reference = brute_force_qp(desired, shifted, gradients, active, alpha)
    for solver in SOLVERS:
        result = make_filter(len(values), alpha, solver, issf_epsilon=epsilon,
                             disturbance_margin=margin).filter(desired, values, gradients, active)
        # Slack, check and reference all refer to the robust bound (the shifted values).
        check_against_reference(result, reference, shifted, gradients, active, alpha)


@pytest.mark.parametrize('solver', SOLVERS)
def test_robust_single_constraint_by_hand(solver):
    # h = 1 mm, gradient +x, alpha = 2: plain v_x >= -2 mm/s; epsilon = 1000 s/m adds 1 mm/s;
    # delta = 0.5 mm/s adds 0.5 mm/s.
    args = ([-5e-3, 1e-3, 0.0], [1e-3], [[1.0, 0.0, 0.0]], [True])
    for kwargs, bound in [(dict(issf_epsilon=1000.0), -1e-3),
                          (dict(disturbance_margin=5e-4), -1.5e-3),
                          (dict(issf_epsilon=1000.0, disturbance_margin=5e-4), -5e-4)]:
        safe_filter = make_filter(1, 2.0, solver, **kwargs)
        result = safe_filter.filter(*args)
        assert result.status is FilterStatus.ACTIVE
        np.testing.assert_allclose(result.safe_velocity, [bound, 1e-3, 0.0], rtol=0, atol=1e-18)
    # -1.8 mm/s is safe for the plain filter but not for the robust one.
    args = ([-1.8e-3, 0.0, 0.0], *args[1:])
    assert make_filter(1, 2.0, solver).filter(*args).status is FilterStatus.NOMINAL
    robust = make_filter(1, 2.0, solver, disturbance_margin=5e-4)
    assert robust.issf_epsilon is None and robust.disturbance_margin == 5e-4
    assert robust.filter(*args).status is FilterStatus.ACTIVE
    assert make_filter(1, 2.0, solver, issf_epsilon=1000.0).issf_epsilon == 1000.0


def closed_loop_min_barrier(safe_filter, *, delta, alpha, steps=3000, dt=1e-3):
    """
    Drive a velocity-controlled point at a sphere under the worst disturbance |d| = delta.

    x' = v + d with d = -delta grad h (straight into the sphere) and a desired velocity of
    5 mm/s towards its centre. h is convex, so h(x_{k+1}) >= h(x_k) + dt grad h . (v + d): the
    discrete run is at least as safe as the continuous bound says.
    """
    del alpha  # the filter holds it
    safe_set = SafeSet([TumorMarginBarrier('tumor/t', (0.0, 0.0, 0.0), 3e-3)])
    position = np.array([6e-3, 0.0, 0.0])
    lowest = math.inf
    for _ in range(steps):
        values, gradients = safe_set.evaluate(position)
        lowest = min(lowest, float(values[0]))
        desired = -5e-3 * position / np.linalg.norm(position)
        result = safe_filter.filter(desired, values, gradients, np.ones(1, dtype=bool))
        assert result.status is FilterStatus.ACTIVE or result.status is FilterStatus.NOMINAL
        position = position + dt * (result.safe_velocity - delta * gradients[0])
    return lowest


@pytest.mark.parametrize('solver', SOLVERS)
def test_disturbance_margin_keeps_the_set_safe_under_the_worst_disturbance(solver):
    alpha, delta = 2.0, 1e-3
    plain = closed_loop_min_barrier(make_filter(1, alpha, solver), delta=delta, alpha=alpha)
    # Without the margin the tip settles where grad h . v = -alpha h, i.e. h -> -delta / alpha.
    assert plain < -0.9 * delta / alpha
    robust = closed_loop_min_barrier(make_filter(1, alpha, solver, disturbance_margin=delta),
                                     delta=delta, alpha=alpha)
    assert robust >= 0.0


@pytest.mark.parametrize('solver', SOLVERS)
def test_issf_bounds_the_violation_by_epsilon_delta_squared(solver):
    # ISSf (Kolathaya & Ames): h >= -epsilon delta^2 / (4 alpha), tight for epsilon = 2 / delta.
    alpha, delta = 2.0, 1e-3
    for epsilon in (2.0 / delta, 500.0, 5000.0):
        lowest = closed_loop_min_barrier(make_filter(1, alpha, solver, issf_epsilon=epsilon),
                                         delta=delta, alpha=alpha)
        bound = -epsilon * delta**2 / (4 * alpha)
        assert lowest >= bound - 1e-12, (epsilon, lowest, bound)
        assert lowest > -delta / alpha  # strictly better than the plain filter

"""
Tests of esd_ros.core.qp_exact against the brute-force reference and OSQP.

The distributions are those of test_cbf_filter (tips among random tumor margins and depth
shells), plus problems built from a known KKT point with 1, 2 or 3 active rows among up to 8 (the
random barrier problems rarely have more than one row active at the optimum), degenerate rows
(duplicates, opposites, zero normals) and infeasible sets with their Farkas certificate.
"""

import math

from hypothesis import assume, example, given, settings
from hypothesis import strategies as st
import numpy as np
import pytest
from test_cbf_filter import (
    EXAMPLES,
    MATCH_TOLERANCE,
    alphas,
    barrier_problems,
    brute_force_qp,
    speed_component,
)

from esd_ros.core.cbf_filter import CbfSafetyFilter, FilterStatus, SolverKind
from esd_ros.core.qp_exact import (
    ExactSolution,
    QpStatus,
    min_deviation_velocity,
    solve_validated,
)

FEASIBILITY_TOLERANCE = 1e-12  # m/s: a SOLVED answer satisfies every row to this (small speeds)
FARKAS_TOLERANCE = 1e-9  # relative: |sum y_i g_i| of an infeasibility certificate
SCALE = 1e-3  # m/s, the filter's velocity scale
# The brute-force reference solves its KKT system K [v; lam] = r with LAPACK's lstsq (SVD):
# backward stable, so each component is within ~cond(K) eps |r| of the exact answer, and the
# last bits depend on the CPU's kernels (1.08e-15 here on a problem exact in 1e-16). Bound the
# difference to this many units of cond(K) eps max|r| (measured here: 0.33 of one unit).
REFERENCE_ULPS = 16.0


def reference_rounding(desired, bounds, active_gradients):
    """Bound lstsq's error on the KKT system of the active rows (REFERENCE_ULPS says why)."""
    size = len(active_gradients)
    kkt = np.zeros((3 + size, 3 + size))
    kkt[:3, :3] = np.eye(3)
    kkt[:3, 3:] = -active_gradients.T
    kkt[3:, :3] = active_gradients
    # |r| <= the largest of the desired velocity and the bounds (r = [v_d; b_active])
    right_side = max(np.max(np.abs(desired)), np.max(np.abs(bounds)))
    return REFERENCE_ULPS * np.linalg.cond(kkt) * np.finfo(float).eps * right_side


def residuals(velocity, bounds, gradients):
    return np.asarray(gradients) @ np.asarray(velocity) - np.asarray(bounds)


def assert_farkas(solution, bounds, gradients):
    """Check the Farkas certificate: weights >= 0, normals cancel, bounds sum to > 0."""
    assert solution.status is QpStatus.INFEASIBLE
    weights = np.array(solution.multipliers)
    rows = list(solution.active_rows)
    assert len(rows) == len(set(rows)) and np.all(weights >= 0.0)
    g = np.asarray(gradients)[rows]
    combination = weights @ g
    assert np.linalg.norm(combination) <= FARKAS_TOLERANCE * np.sum(weights * np.linalg.norm(
        g, axis=1))
    assert weights @ np.asarray(bounds)[rows] > 0.0


def osqp_answer(desired, bounds, gradients, rows):
    """Solve the same problem with the filter's OSQP path (alpha = 1, values = -bounds)."""
    m = len(bounds)
    active = np.zeros(m, dtype=bool)
    active[list(rows)] = True
    return CbfSafetyFilter(m, alpha=1.0, solver=SolverKind.OSQP).filter(
        desired, -np.asarray(bounds), gradients, active
    )


# --- the filter's distribution ---------------------------------------------------------------


@settings(max_examples=EXAMPLES, deadline=None)
@given(problem=barrier_problems(max_tumors=8), desired=st.tuples(*[speed_component] * 3),
       alpha=alphas)
def test_barrier_problems_match_brute_force_and_osqp(problem, desired, alpha):
    _, _, values, gradients, active = problem
    desired = np.array(desired)
    bounds = -alpha * values
    rows = np.flatnonzero(active).tolist()
    solution = min_deviation_velocity(desired, bounds, gradients, rows, magnitude_floor=SCALE)
    reference = brute_force_qp(desired, values, gradients, active, alpha)
    if reference is None:
        assert solution.status in (QpStatus.INFEASIBLE, QpStatus.FAILED)
        if solution.status is QpStatus.INFEASIBLE:
            assert_farkas(solution, bounds, gradients)
        return
    assert solution.status is QpStatus.SOLVED
    velocity = np.array(solution.velocity)
    assert np.max(np.abs(velocity - reference)) <= MATCH_TOLERANCE
    assert np.all(residuals(velocity, bounds, gradients)[rows] >= -FEASIBILITY_TOLERANCE)
    general = osqp_answer(desired, bounds, gradients, rows)
    if general.status is FilterStatus.ACTIVE:
        assert np.max(np.abs(velocity - general.safe_velocity)) <= MATCH_TOLERANCE
    else:
        assert general.status is FilterStatus.NOMINAL
        assert velocity.tobytes() == desired.tobytes()


# --- problems with a known optimum -------------------------------------------------------------

unit_component = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
normals = st.tuples(unit_component, unit_component, unit_component).filter(
    lambda v: math.hypot(*v) > 0.1
)


@st.composite
def kkt_problems(draw):
    """
    Build a known optimum v* with k = 1..3 rows tight (multipliers >= 1e-4 m/s) among up to 8 rows.

    :return: (desired, bounds, gradients, v*, tight rows, multipliers).
    """
    count = draw(st.integers(1, 8))
    tight = draw(st.integers(1, min(3, count)))
    gradients = np.array([draw(normals) for _ in range(count)])
    gradients /= np.linalg.norm(gradients, axis=1, keepdims=True)
    # A well-conditioned tight set: the optimum (and its active set) is well defined.
    assume(np.linalg.svd(gradients[:tight], compute_uv=False).min() >= 0.05)
    optimum = np.array(draw(st.tuples(*[speed_component] * 3)))
    bounds = gradients @ optimum
    inactive_slack = np.array([draw(st.floats(1e-4, 1e-2)) for _ in range(count - tight)])
    bounds[tight:] -= inactive_slack
    multipliers = np.array([draw(st.floats(1e-4, 1e-2)) for _ in range(tight)])
    desired = optimum - gradients[:tight].T @ multipliers
    permutation = np.array(draw(st.permutations(range(count))))
    return (desired, bounds[permutation], gradients[permutation], optimum,
            sorted(int(np.flatnonzero(permutation == k)[0]) for k in range(tight)),
            multipliers)


@settings(max_examples=EXAMPLES, deadline=None)
@given(problem=kkt_problems())
def test_known_optimum_with_up_to_three_active_rows(problem):
    desired, bounds, gradients, optimum, tight, multipliers = problem
    solution = min_deviation_velocity(desired, bounds, gradients, magnitude_floor=SCALE)
    assert solution.status is QpStatus.SOLVED
    velocity = np.array(solution.velocity)
    assert np.max(np.abs(velocity - optimum)) <= MATCH_TOLERANCE
    assert sorted(solution.active_rows) == tight
    np.testing.assert_allclose(sorted(solution.multipliers), sorted(multipliers), rtol=1e-6)
    reference = brute_force_qp(desired, -bounds, gradients, np.ones(len(bounds), bool), 1.0)
    assert np.max(np.abs(velocity - reference)) <= MATCH_TOLERANCE
    general = osqp_answer(desired, bounds, gradients, range(len(bounds)))
    assert general.status is FilterStatus.ACTIVE
    assert np.max(np.abs(velocity - general.safe_velocity)) <= MATCH_TOLERANCE


@settings(max_examples=EXAMPLES, deadline=None)
@given(problem=kkt_problems(), copies=st.integers(1, 3), flip=st.booleans())
def test_duplicated_and_opposite_rows(problem, copies, flip):
    # Duplicates of a tight row (the same constraint listed again, as for two identical tumors)
    # and its opposite with a bound that admits the optimum (a depth shell around it) must not
    # change the answer, although they make the active normals dependent.
    desired, bounds, gradients, optimum, tight, _ = problem
    row = tight[0]
    extra_g = [gradients[row]] * copies
    extra_b = [bounds[row]] * copies
    if flip:
        extra_g.append(-gradients[row])
        extra_b.append(-bounds[row] - 1e-3)
    gradients = np.vstack([gradients, extra_g])
    bounds = np.concatenate([bounds, extra_b])
    solution = min_deviation_velocity(desired, bounds, gradients, magnitude_floor=SCALE)
    assert solution.status is QpStatus.SOLVED
    assert np.max(np.abs(np.array(solution.velocity) - optimum)) <= MATCH_TOLERANCE


def test_zero_normal_rows():
    desired = [-5e-3, 1e-3, 0.0]
    gradients = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    # 0 . v >= -1: always true, ignored.
    solution = min_deviation_velocity(desired, [-1.0, -2e-3], gradients)
    assert solution.status is QpStatus.SOLVED
    assert solution.velocity == (-2e-3, 1e-3, 0.0)
    # 0 . v >= 1: never true, certified.
    solution = min_deviation_velocity(desired, [1.0, -2e-3], gradients)
    assert_farkas(solution, [1.0, -2e-3], gradients)


# --- infeasible sets ---------------------------------------------------------------------------


@settings(max_examples=EXAMPLES, deadline=None)
@given(normal=normals, gap=st.floats(1e-6, 1e-2), extra=st.integers(0, 5),
       seed=st.integers(0, 2**32 - 1), desired=st.tuples(*[speed_component] * 3))
# Found by hypothesis: a subnormal normal component gave a Farkas weight of -1e-311.
@example(normal=(-1.0, 0.03125, 2.225073858507e-311), gap=0.0078125, extra=5, seed=5,
         desired=(0.0, 0.0, 0.0))
def test_infeasible_sets_are_never_solved(normal, gap, extra, seed, desired):
    # g . v >= b and -g . v >= -b + gap: empty. Random extra rows around it.
    rng = np.random.default_rng(seed)
    g = np.array(normal) / np.linalg.norm(normal)
    level = rng.uniform(-1e-2, 1e-2)
    gradients = np.vstack([g, -g, rng.normal(size=(extra, 3))])
    bounds = np.concatenate([[level, -level + gap], rng.uniform(-1e-2, 1e-2, extra)])
    solution = min_deviation_velocity(desired, bounds, gradients, magnitude_floor=SCALE)
    assert solution.status in (QpStatus.INFEASIBLE, QpStatus.FAILED)
    assert solution.velocity is None
    if solution.status is QpStatus.INFEASIBLE:
        assert_farkas(solution, bounds, gradients)


def test_infeasible_cone_of_three_rows_is_certified():
    # x >= 1, y >= 1, -(x + y) >= -1: empty, and no two of the rows are parallel.
    gradients = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, -1.0, 0.0]]
    bounds = [1.0, 1.0, -1.0]
    solution = min_deviation_velocity([0.0, 0.0, 0.0], bounds, gradients)
    assert_farkas(solution, bounds, gradients)
    assert sorted(solution.active_rows) == [0, 1, 2]


# --- small cases by hand -------------------------------------------------------------------


def test_single_row_closed_form_is_exact():
    # h = 1 mm, alpha = 2: v_x >= -2 mm/s, computed as v_d + (b - g . v_d) / |g|^2 g.
    solution = min_deviation_velocity([-5e-3, 1e-3, 0.0], [-2e-3], [[1.0, 0.0, 0.0]])
    assert solution == ExactSolution(QpStatus.SOLVED, (-2e-3, 1e-3, 0.0), (0,), (3e-3,), 1)


def test_corner_of_three_rows():
    # x >= 1, y >= 2, z >= 3 from the origin: the corner, multipliers = the bounds.
    gradients = np.eye(3)
    solution = min_deviation_velocity([0.0, 0.0, 0.0], [1.0, 2.0, 3.0], gradients)
    assert solution.status is QpStatus.SOLVED
    assert solution.velocity == (1.0, 2.0, 3.0)
    assert sorted(zip(solution.active_rows, solution.multipliers, strict=True)) == [
        (0, 1.0), (1, 2.0), (2, 3.0)]


def test_a_row_dropped_on_the_way():
    # x >= 0, x + y >= 0, y >= -0.3, x - y + z >= -1 from (-2, -0.4, -0.3): the iterations add
    # and drop rows (4 steps) before ending on x >= 0 and x + y >= 0, i.e. at (0, 0, -0.3).
    gradients = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [1.0, -1.0, 1.0]])
    bounds = np.array([0.0, 0.0, -0.3, -1.0])
    desired = np.array([-2.0, -0.4, -0.3])
    solution = min_deviation_velocity(desired, bounds, gradients)
    assert solution.status is QpStatus.SOLVED
    assert solution.iterations > len(solution.active_rows) == 2
    assert sorted(solution.active_rows) == [0, 1]
    np.testing.assert_allclose(solution.velocity, [0.0, 0.0, -0.3], rtol=0, atol=1e-15)
    np.testing.assert_allclose(sorted(solution.multipliers), [0.4, 1.6], rtol=1e-14)
    reference = brute_force_qp(desired, -bounds, gradients, np.ones(4, bool), 1.0)
    assert np.max(np.abs(np.array(solution.velocity) - reference)) <= reference_rounding(
        desired, bounds, gradients[sorted(solution.active_rows)])


def test_feasible_desired_is_returned_exactly():
    desired = [1e-3, -2e-3, 3e-3]
    solution = min_deviation_velocity(desired, [-1.0, 0.0], [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    assert solution == ExactSolution(QpStatus.SOLVED, tuple(desired), (), (), 0)
    assert min_deviation_velocity(desired, [], np.zeros((0, 3))).velocity == tuple(desired)


def test_rows_select_the_enforced_constraints():
    gradients = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    bounds = [1.0, 2.0, 3.0]
    solution = min_deviation_velocity([0.0, 0.0, 0.0], bounds, gradients, rows=[2, 0])
    assert solution.velocity == (1.0, 0.0, 3.0)
    assert sorted(solution.active_rows) == [0, 2]


def test_results_are_deterministic():
    rng = np.random.default_rng(5)
    for _ in range(200):
        gradients = rng.normal(size=(5, 3))
        bounds = rng.uniform(-1e-2, 1e-2, 5)
        desired = rng.normal(size=3) * 5e-3
        first = min_deviation_velocity(desired, bounds, gradients)
        assert min_deviation_velocity(desired.copy(), bounds.copy(), gradients.copy()) == first


# --- inputs ----------------------------------------------------------------------------------


@pytest.mark.parametrize('value', [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize('where', ['desired', 'bounds', 'gradients'])
def test_non_finite_inputs_are_rejected_or_never_solved(value, where):
    inputs = {'desired': [-5e-3, 1e-3, 0.0], 'bounds': [-2e-3, 1e-3],
              'gradients': [[1.0, 0.0, 0.0], [0.0, 0.6, 0.8]]}
    if where == 'gradients':
        inputs[where][1][2] = value
    else:
        inputs[where][-1] = value
    with pytest.raises(ValueError, match=where):
        min_deviation_velocity(inputs['desired'], inputs['bounds'], inputs['gradients'])
    # The unchecked hot path (for callers that validated) still never claims a non-finite
    # answer (daqp, for one, reports success with NaN output on NaN input).
    solution = solve_validated(inputs['desired'], inputs['bounds'], inputs['gradients'], None,
                               SCALE)
    assert solution.status is not QpStatus.SOLVED or all(
        math.isfinite(component) for component in solution.velocity)
    if solution.status is QpStatus.SOLVED:
        assert np.all(residuals(solution.velocity, inputs['bounds'], inputs['gradients'])
                      >= -FEASIBILITY_TOLERANCE)


@pytest.mark.parametrize(
    'args, kwargs',
    [
        (([0.0, 0.0], [1.0], [[1.0, 0.0, 0.0]]), {}),
        (([0.0, 0.0, 0.0], [1.0, 2.0], [[1.0, 0.0, 0.0]]), {}),
        (([0.0, 0.0, 0.0], [[1.0]], [[1.0, 0.0, 0.0]]), {}),
        (([0.0, 0.0, 0.0], [1.0], [[1.0, 0.0]]), {}),
        (([0.0, 'a', 0.0], [1.0], [[1.0, 0.0, 0.0]]), {}),
        (([0.0, 0.0, 0.0], [1.0], [[1.0, 0.0, 0.0]]), {'rows': [1]}),
        (([0.0, 0.0, 0.0], [1.0], [[1.0, 0.0, 0.0]]), {'rows': [0, 0]}),
        (([0.0, 0.0, 0.0], [1.0], [[1.0, 0.0, 0.0]]), {'magnitude_floor': -1.0}),
        (([0.0, 0.0, 0.0], [1.0], [[1.0, 0.0, 0.0]]), {'magnitude_floor': math.nan}),
    ],
)
def test_bad_inputs_raise(args, kwargs):
    with pytest.raises(ValueError):
        min_deviation_velocity(*args, **kwargs)

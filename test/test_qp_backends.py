"""
Tests of esd_ros.core.qp_backends: the backends against the brute-force reference, the chain.

Every available backend is asked directly (as the filter asks it) on the distributions of
test_cbf_filter and test_qp_exact and compared with the brute-force KKT enumeration; infeasible
sets must come back as a typed no-answer. The fallback chain is driven with fake backends
registered for the test, and plug-ins with fake ``importlib.metadata`` entry points.
"""

import importlib.metadata
import importlib.util
import math
import types

from hypothesis import assume, given, settings
from hypothesis import strategies as st
import numpy as np
import pytest
from test_cbf_filter import (
    CONSTRAINT_TOLERANCE,
    EXAMPLES,
    GOOD,
    MATCH_TOLERANCE,
    MAX_ABS_SPEED_M_S,
    alphas,
    barrier_problems,
    brute_force_qp,
    speed_component,
)
from test_qp_exact import SCALE, kkt_problems, normals

from esd_ros.core import qp_backends
from esd_ros.core.cbf_filter import CbfSafetyFilter, FilterStatus, SolverKind
from esd_ros.core.qp_backends import (
    BACKENDS,
    ENTRY_POINT_GROUP,
    FALLBACKS,
    NoAnswer,
    NoAnswerStatus,
    QpBackend,
    build_chain,
    create_backend,
    parse_solver,
)

AVAILABLE = tuple(name for name, factory in BACKENDS.items() if factory().available)
PLUGIN = 'fake-plugin'


def solve(name, desired, bounds, gradients, active=None):
    """Ask one backend, set up for these rows, with the inputs as the filter hands them over."""
    gradients = np.asarray(gradients, dtype=float).reshape(-1, 3)
    m = len(gradients)
    active = np.ones(m, dtype=bool) if active is None else np.asarray(active, dtype=bool)
    backend = create_backend(name)
    backend.setup(m, SCALE)
    rows = None if active.all() else np.flatnonzero(active).tolist()
    return backend.solve(np.asarray(desired, dtype=float).tolist(),
                         np.asarray(bounds, dtype=float).tolist(), gradients.tolist(),
                         active.tolist(), rows, float(np.abs(gradients).max(initial=0.0)))


def assert_velocity(answer):
    assert not isinstance(answer, NoAnswer), answer
    assert isinstance(answer, np.ndarray) and answer.shape == (3,) and answer.dtype == np.float64
    assert np.all(np.isfinite(answer))


# --- the registry ------------------------------------------------------------------------------


def test_builtin_backends_satisfy_the_protocol():
    assert set(BACKENDS) == {kind.value for kind in SolverKind} == set(FALLBACKS)
    for name, factory in BACKENDS.items():
        backend = factory()
        assert isinstance(backend, QpBackend)
        assert backend.name == name
        assert parse_solver(name) is SolverKind(name)
    # Today's behaviour: exact falls back to OSQP, the others to nothing.
    assert FALLBACKS == {'exact': ('osqp',), 'osqp': (), 'quadprog': ()}


def test_quadprog_availability_follows_its_import():
    backend = BACKENDS['quadprog']()
    installed = importlib.util.find_spec('quadprog') is not None
    assert backend.available is installed
    assert (backend.unavailable_reason == '') is installed


def test_unknown_backend_is_refused_with_the_known_names():
    for ask in (lambda: create_backend('qpoases'), lambda: parse_solver('qpoases'),
                lambda: CbfSafetyFilter(2, alpha=1.0, solver='qpoases')):
        with pytest.raises(ValueError, match="exact, osqp, quadprog.*got 'qpoases'"):
            ask()
    with pytest.raises(ValueError, match='None'):
        create_backend(None)


@pytest.fixture
def quadprog_missing(monkeypatch):
    """Make the quadprog package look as if its import had failed."""
    monkeypatch.setattr(qp_backends, '_quadprog', None)
    monkeypatch.setattr(qp_backends, '_QUADPROG_IMPORT_ERROR',
                        "ModuleNotFoundError: No module named 'quadprog'")


def test_unavailable_backend_is_refused_when_asked_for(quadprog_missing):
    backend = BACKENDS['quadprog']()
    assert not backend.available
    assert 'pip install quadprog' in backend.unavailable_reason
    for solver in ('quadprog', SolverKind.QUADPROG):
        with pytest.raises(ValueError, match="'quadprog' is not available.*No module named"
                                             ".*pip install quadprog"):
            create_backend(solver)
        with pytest.raises(ValueError, match='pip install quadprog'):
            CbfSafetyFilter(2, alpha=1.0, solver=solver)
    # Set up anyway, it answers nothing rather than raising.
    backend.setup(1, SCALE)
    answer = backend.solve([-5e-3, 0.0, 0.0], [-2e-3], [[1.0, 0.0, 0.0]], [True], None, 1.0)
    assert isinstance(answer, NoAnswer) and answer.status is NoAnswerStatus.FAILED
    assert 'pip install quadprog' in answer.detail


def test_unavailable_fallback_is_skipped(monkeypatch, quadprog_missing):
    monkeypatch.setitem(FALLBACKS, 'exact', ('quadprog', 'osqp'))
    safe_filter = CbfSafetyFilter(2, alpha=1.0)
    assert safe_filter.solver_chain == (SolverKind.EXACT, SolverKind.OSQP)


@pytest.mark.skipif('quadprog' not in AVAILABLE, reason='quadprog is not installed')
def test_available_fallback_is_kept_in_order(monkeypatch):
    monkeypatch.setitem(FALLBACKS, 'exact', ('quadprog', 'osqp', 'exact', 'quadprog'))
    safe_filter = CbfSafetyFilter(2, alpha=1.0)
    # In order, each backend once (the first is not repeated either).
    assert safe_filter.solver_chain == (SolverKind.EXACT, SolverKind.QUADPROG, SolverKind.OSQP)


def test_unknown_fallback_is_refused(monkeypatch):
    monkeypatch.setitem(FALLBACKS, 'exact', ('osqp', 'qpoases'))
    with pytest.raises(ValueError, match=r"FALLBACKS\['exact'\].*got 'qpoases'"):
        CbfSafetyFilter(2, alpha=1.0)


@pytest.mark.parametrize('name', sorted(BACKENDS))
def test_setup_is_validated_and_required(name):
    backend = BACKENDS[name]()
    with pytest.raises(RuntimeError, match=f"'{name}'.*before setup"):
        backend.solve([-5e-3, 0.0, 0.0], [-2e-3], [[1.0, 0.0, 0.0]], [True], None, 1.0)
    for m, scale in ((-1, SCALE), (1.0, SCALE), (True, SCALE), (1, 0.0), (1, math.nan)):
        with pytest.raises(ValueError, match=f"QP backend '{name}'"):
            backend.setup(m, scale)


# --- every available backend against the reference --------------------------------------------


@pytest.mark.parametrize('name', AVAILABLE)
@settings(max_examples=EXAMPLES, deadline=None)
@given(problem=barrier_problems(max_tumors=8), desired=st.tuples(*[speed_component] * 3),
       alpha=alphas)
def test_barrier_problems_match_the_reference(name, problem, desired, alpha):
    _, _, values, gradients, active = problem
    desired = np.array(desired)
    bounds = -alpha * values
    assume(np.any((gradients @ desired - bounds)[active] < 0.0))  # the filter asks only then
    answer = solve(name, desired, bounds, gradients, active)
    reference = brute_force_qp(desired, values, gradients, active, alpha)
    if reference is None:
        # Infeasible to the reference's 1e-12: no answer, or one that is still safe to the
        # filter's tolerance (a near-infeasible corner).
        if not isinstance(answer, NoAnswer):
            assert np.all((gradients @ answer - bounds)[active] >= -CONSTRAINT_TOLERANCE)
        return
    if isinstance(answer, NoAnswer) and np.max(np.abs(reference)) > MAX_ABS_SPEED_M_S:
        return  # nearly parallel rows put the optimum beyond any speed a node accepts
    assert_velocity(answer)
    assert np.max(np.abs(answer - reference)) <= MATCH_TOLERANCE


@pytest.mark.parametrize('name', AVAILABLE)
@settings(max_examples=EXAMPLES, deadline=None)
@given(problem=kkt_problems())
def test_known_optimum_with_up_to_three_active_rows(name, problem):
    desired, bounds, gradients, optimum, _, _ = problem
    answer = solve(name, desired, bounds, gradients)
    assert_velocity(answer)
    assert np.max(np.abs(answer - optimum)) <= MATCH_TOLERANCE


@pytest.mark.parametrize('name', AVAILABLE)
@settings(max_examples=EXAMPLES, deadline=None)
@given(normal=normals, gap=st.floats(1e-6, 1e-2), extra=st.integers(0, 5),
       seed=st.integers(0, 2**32 - 1), desired=st.tuples(*[speed_component] * 3))
def test_infeasible_sets_get_no_answer(name, normal, gap, extra, seed, desired):
    # g . v >= b and -g . v >= -b + gap: empty. Random extra rows around it.
    rng = np.random.default_rng(seed)
    g = np.array(normal) / np.linalg.norm(normal)
    level = rng.uniform(-1e-2, 1e-2)
    gradients = np.vstack([g, -g, rng.normal(size=(extra, 3))])
    bounds = np.concatenate([[level, -level + gap], rng.uniform(-1e-2, 1e-2, extra)])
    answer = solve(name, desired, bounds, gradients)
    assert isinstance(answer, NoAnswer), answer
    if name == 'quadprog':
        # Goldfarb-Idnani meets the contradiction and says so; the exact solver's Farkas
        # certificate and OSQP's detection may give up first (FAILED), still no velocity.
        assert answer.status is NoAnswerStatus.INFEASIBLE, answer
    assert answer.status in (NoAnswerStatus.INFEASIBLE, NoAnswerStatus.FAILED)


@pytest.mark.parametrize('name', AVAILABLE)
def test_infeasible_cone_of_three_rows(name):
    # x >= 1, y >= 1, -(x + y) >= -1 (in mm/s): empty, and no two of the rows are parallel.
    answer = solve(name, [0.0, 0.0, 0.0], [1e-3, 1e-3, -1e-3],
                   [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, -1.0, 0.0]])
    assert isinstance(answer, NoAnswer) and answer.status is NoAnswerStatus.INFEASIBLE, answer
    assert answer.detail.startswith(name)


@pytest.mark.parametrize('name', AVAILABLE)
def test_inactive_rows_are_ignored(name):
    # The second row forbids everything, but it is not active.
    answer = solve(name, [-3e-3, 0.0, 0.0], [-1e-3, 1.0], [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
                   [True, False])
    assert_velocity(answer)
    np.testing.assert_allclose(answer, [-1e-3, 0.0, 0.0], rtol=0, atol=1e-18)


def test_exact_backend_returns_the_solver_floats():
    # The default path: the backend's answer is qp_exact's floats, unchanged.
    desired, bounds, gradients = [-5e-3, 1e-3, 0.0], [-2e-3, 3e-4], [[1.0, 0.0, 0.0],
                                                                     [0.0, 0.6, 0.8]]
    expected = qp_backends.solve_validated(desired, bounds, gradients, None, SCALE, 1.0)
    answer = solve('exact', desired, bounds, gradients)
    assert answer.tolist() == list(expected.velocity)


# --- backend specifics -------------------------------------------------------------------------


class RecordingOsqp:
    """Stands in front of the OSQP object and records what the backend does with it."""

    def __init__(self, solver):
        self.solver = solver
        self.calls = []

    def update_settings(self, **kwargs):
        self.calls.append(('update_settings', kwargs))
        return self.solver.update_settings(**kwargs)

    def update(self, **kwargs):
        self.calls.append(('update', {key: value.copy() for key, value in kwargs.items()}))
        return self.solver.update(**kwargs)

    def solve(self, **kwargs):
        self.calls.append(('solve', kwargs))
        return self.solver.solve(**kwargs)


def test_osqp_is_set_up_once_and_updated_every_call():
    backend = create_backend('osqp')
    backend.setup(3, SCALE)
    recorder = RecordingOsqp(backend._solver)
    backend._solver = recorder
    gradients = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    for active in ([True, True, True], [True, False, True]):
        answer = backend.solve([-5e-3, -5e-3, 1e-3], [-2e-3, -1e-3, 0.0], gradients, active,
                               None, 1.0)
        assert_velocity(answer)
        np.testing.assert_allclose(answer, [-2e-3, -1e-3 if active[1] else -5e-3, 1e-3],
                                   rtol=0, atol=1e-15)
    assert [name for name, _ in recorder.calls] == ['update_settings', 'update', 'solve'] * 2
    for index in (0, 3):
        assert recorder.calls[index][1] == {'rho': qp_backends.OSQP_RHO}
    # The full pattern every time: an inactive row keeps its 3 entries (zeroed) and gets no
    # bound; z = v / scale.
    second = recorder.calls[4][1]
    assert second['Ax'].shape == (9,) and second['Ax'].reshape(3, 3)[:, 1].tolist() == [0.0] * 3
    assert second['l'][1] <= -backend._infinity
    np.testing.assert_allclose(second['l'][[0, 2]], [-2.0, 0.0], rtol=1e-15)
    np.testing.assert_allclose(second['q'], [5.0, 5.0, -1.0], rtol=1e-15)
    assert recorder.calls[5][1] == {'raise_error': False}


def test_osqp_rejected_data_is_failed():
    backend = create_backend('osqp')
    backend.setup(1, SCALE)

    def broken_update(**kwargs):
        raise ValueError('bad data')

    backend._solver.update = broken_update
    answer = backend.solve([-5e-3, 0.0, 0.0], [-2e-3], [[1.0, 0.0, 0.0]], [True], None, 1.0)
    assert answer == NoAnswer(NoAnswerStatus.FAILED, 'osqp: rejected the data: bad data')
    # Beyond OSQP's infinity in scaled units: refused before OSQP sees it.
    answer = backend.solve([-5e-3, 0.0, 0.0], [1e28], [[1.0, 0.0, 0.0]], [True], None, 1.0)
    assert isinstance(answer, NoAnswer) and 'infinity' in answer.detail


def test_osqp_without_rows_answers_nothing():
    backend = create_backend('osqp')
    backend.setup(0, SCALE)
    answer = backend.solve([1e-3, 0.0, 0.0], [], [], [], None, 0.0)
    assert isinstance(answer, NoAnswer) and answer.status is NoAnswerStatus.FAILED


def fake_quadprog(result=None, error=None):
    """Stand in for the quadprog module: solve_qp returns or raises what it is told."""

    def solve_qp(hessian, target, matrix, level, meq):
        if error is not None:
            raise error
        return result

    return types.SimpleNamespace(solve_qp=solve_qp)


def quadprog_result(z, multipliers):
    z = np.array(z, dtype=float)
    return z, 0.0, z, np.array([1, 0]), np.array(multipliers, dtype=float), np.array([1])


# One row, v_x >= -2 mm/s, from v_d = (-5, 1, 0) mm/s: z* = (-2, 1, 0), lam = 3 (scaled units).
ONE_ROW = ([-5e-3, 1e-3, 0.0], [-2e-3], [[1.0, 0.0, 0.0]], [True], None, 1.0)


@pytest.mark.parametrize(
    'fake, status',
    [
        (fake_quadprog(quadprog_result([-2.0, 1.0, 0.0], [3.0])), None),
        (fake_quadprog(quadprog_result([math.nan, 1.0, 0.0], [3.0])), NoAnswerStatus.FAILED),
        (fake_quadprog(quadprog_result([-2.0, 1.0, 0.0], [math.inf])), NoAnswerStatus.FAILED),
        # Violates the row / not stationary / a negative multiplier / not the optimum.
        (fake_quadprog(quadprog_result([-3.0, 1.0, 0.0], [2.0])), NoAnswerStatus.FAILED),
        (fake_quadprog(quadprog_result([-2.0, 1.0, 0.0], [2.0])), NoAnswerStatus.FAILED),
        (fake_quadprog(quadprog_result([-8.0, 1.0, 0.0], [-3.0])), NoAnswerStatus.FAILED),
        (fake_quadprog(quadprog_result([-1.0, 1.0, 0.0], [4.0])), NoAnswerStatus.FAILED),
        (fake_quadprog(quadprog_result([-2.0, 1.0, 0.0, 0.0], [3.0])), NoAnswerStatus.FAILED),
        (fake_quadprog(error=ValueError('constraints are inconsistent, no solution')),
         NoAnswerStatus.INFEASIBLE),
        (fake_quadprog(error=ValueError('matrix G is not positive definite')),
         NoAnswerStatus.FAILED),
        (fake_quadprog(error=IndexError('Out of bounds on buffer access (axis 0)')),
         NoAnswerStatus.FAILED),
    ],
)
def test_quadprog_output_is_checked(monkeypatch, fake, status):
    monkeypatch.setattr(qp_backends, '_quadprog', fake)
    backend = BACKENDS['quadprog']()
    backend.setup(1, SCALE)
    answer = backend.solve(*ONE_ROW)
    if status is None:
        assert_velocity(answer)
        np.testing.assert_allclose(answer, [-2e-3, 1e-3, 0.0], rtol=1e-15)
    else:
        assert isinstance(answer, NoAnswer) and answer.status is status, answer
        assert answer.detail.startswith('quadprog')


@pytest.mark.skipif('quadprog' not in AVAILABLE, reason='quadprog is not installed')
def test_quadprog_refuses_overflowing_scaled_data():
    answer = solve('quadprog', [-5e-3, 0.0, 0.0], [1e306], [[1.0, 0.0, 0.0]])
    assert isinstance(answer, NoAnswer) and answer.status is NoAnswerStatus.FAILED


# --- the chain, with fake backends -------------------------------------------------------------


class FakeBackend:
    """A backend that gives a fixed answer and counts the calls."""

    available = True
    unavailable_reason = ''

    def __init__(self, name, answer):
        self.name = name
        self.answer = answer
        self.calls = 0
        self.set_up = None

    def setup(self, num_constraints, velocity_scale):
        self.set_up = (num_constraints, velocity_scale)

    def solve(self, desired, bounds, gradients, active, rows, largest_gradient):
        self.calls += 1
        return self.answer


NO_ANSWER = NoAnswer(NoAnswerStatus.FAILED, 'fake: nothing')
UNSAFE = np.array([-1.0, 0.0, 0.0])  # violates GOOD's first row


def register(monkeypatch, name, answer, fallbacks=()):
    """Register a fake backend (and its fallbacks) for this test; return its instances."""
    made = []

    def factory():
        made.append(FakeBackend(name, answer))
        return made[-1]

    monkeypatch.setitem(BACKENDS, name, factory)
    monkeypatch.setitem(FALLBACKS, name, tuple(fallbacks))
    return made


@pytest.mark.parametrize('answer', [NO_ANSWER, UNSAFE, np.array([math.nan, 0.0, 0.0])])
def test_chain_falls_through_to_the_next_backend(monkeypatch, answer):
    made = register(monkeypatch, 'fake-first', answer, fallbacks=('exact',))
    safe_filter = CbfSafetyFilter(2, alpha=1.0, solver='fake-first')
    assert safe_filter.solver == 'fake-first'
    assert safe_filter.solver_chain == ('fake-first', SolverKind.EXACT)
    assert made[0].set_up == (2, 1e-3)
    result = safe_filter.filter(*GOOD)
    expected = CbfSafetyFilter(2, alpha=1.0).filter(*GOOD)
    assert made[0].calls == 1
    assert result.status is expected.status is FilterStatus.ACTIVE
    assert result.solver is SolverKind.EXACT
    assert result.safe_velocity.tobytes() == expected.safe_velocity.tobytes()
    assert result.constraint_slack.tobytes() == expected.constraint_slack.tobytes()


def test_first_checked_answer_is_returned(monkeypatch):
    answer = CbfSafetyFilter(2, alpha=1.0).filter(*GOOD).safe_velocity
    register(monkeypatch, 'fake-first', answer.copy(), fallbacks=('fake-second',))
    second = register(monkeypatch, 'fake-second', UNSAFE)
    result = CbfSafetyFilter(2, alpha=1.0, solver='fake-first').filter(*GOOD)
    assert result.status is FilterStatus.ACTIVE and result.solver == 'fake-first'
    assert result.safe_velocity.tobytes() == answer.tobytes()
    assert second[0].calls == 0
    # A safe desired velocity never reaches the chain.
    result = CbfSafetyFilter(2, alpha=1.0, solver='fake-first').filter(np.zeros(3), *GOOD[1:])
    assert result.status is FilterStatus.NOMINAL and result.solver is None


@pytest.mark.parametrize('last, status', [(NO_ANSWER, FilterStatus.HOLD_INFEASIBLE),
                                          (UNSAFE, FilterStatus.HOLD_CHECK_FAILED)])
def test_chain_without_a_checked_answer_holds(monkeypatch, last, status):
    first = register(monkeypatch, 'fake-first', UNSAFE, fallbacks=('fake-last',))
    final = register(monkeypatch, 'fake-last', last)
    result = CbfSafetyFilter(2, alpha=1.0, solver='fake-first').filter(*GOOD)
    # The status says what the last backend did; the result names it.
    assert result.status is status
    assert result.solver == 'fake-last'
    assert np.array_equal(result.safe_velocity, np.zeros(3))
    assert first[0].calls == final[0].calls == 1


def test_a_factory_must_build_a_backend_of_its_name(monkeypatch):
    monkeypatch.setitem(BACKENDS, 'fake-odd', lambda: FakeBackend('another', NO_ANSWER))
    with pytest.raises(ValueError, match="'fake-odd'.*named 'another'"):
        create_backend('fake-odd')
    monkeypatch.setitem(BACKENDS, 'fake-odd', object)
    with pytest.raises(ValueError, match="'fake-odd'.*lacks what QpBackend requires"):
        create_backend('fake-odd')

    def raising():
        raise RuntimeError('no licence')

    monkeypatch.setitem(BACKENDS, 'fake-odd', raising)
    with pytest.raises(ValueError, match="'fake-odd'.*raised RuntimeError: no licence"):
        create_backend('fake-odd')


# --- plug-ins ----------------------------------------------------------------------------------


class PluginBackend:
    """A plug-in as a third party would write it: here, the exact solver under another name."""

    name = PLUGIN
    available = True
    unavailable_reason = ''

    def __init__(self):
        self._inner = qp_backends.ExactBackend()

    def setup(self, num_constraints, velocity_scale):
        self._inner.setup(num_constraints, velocity_scale)

    def solve(self, desired, bounds, gradients, active, rows, largest_gradient):
        return self._inner.solve(desired, bounds, gradients, active, rows, largest_gradient)


def install_entry_points(monkeypatch, *points):
    """Make importlib.metadata list these (name, value) entry points in the plug-in group."""
    listed = importlib.metadata.EntryPoints(
        importlib.metadata.EntryPoint(name, value, ENTRY_POINT_GROUP) for name, value in points
    )
    real = importlib.metadata.entry_points

    def entry_points(**selection):
        if selection.get('group') != ENTRY_POINT_GROUP:
            return real(**selection)
        return listed.select(**selection)

    monkeypatch.setattr(importlib.metadata, 'entry_points', entry_points)


def test_plugin_is_found_by_name(monkeypatch):
    install_entry_points(monkeypatch, (PLUGIN, f'{__name__}:PluginBackend'))
    assert PLUGIN in qp_backends.backend_names()
    assert parse_solver(PLUGIN) == PLUGIN
    assert isinstance(create_backend(PLUGIN), PluginBackend)
    safe_filter = CbfSafetyFilter(2, alpha=1.0, solver=PLUGIN)
    assert safe_filter.solver == PLUGIN and safe_filter.solver_chain == (PLUGIN,)
    result = safe_filter.filter(*GOOD)
    expected = CbfSafetyFilter(2, alpha=1.0).filter(*GOOD)
    assert result.status is FilterStatus.ACTIVE and result.solver == PLUGIN
    assert result.safe_velocity.tobytes() == expected.safe_velocity.tobytes()
    # Its chain is data too.
    monkeypatch.setitem(FALLBACKS, PLUGIN, ('osqp',))
    assert [solver for solver, _ in build_chain(PLUGIN, 2, SCALE)] == [PLUGIN, SolverKind.OSQP]


def test_plugin_cannot_shadow_a_builtin(monkeypatch):
    install_entry_points(monkeypatch, ('exact', f'{__name__}:PluginBackend'))
    assert isinstance(create_backend('exact'), qp_backends.ExactBackend)
    assert qp_backends.backend_names() == ('exact', 'osqp', 'quadprog')


@pytest.mark.parametrize(
    'points, match',
    [
        ([(PLUGIN, 'esd_ros_no_such_module:Backend')],
         "plug-in 'fake-plugin'.*esd_ros_no_such_module:Backend.*failed to load: "
         'ModuleNotFoundError'),
        ([(PLUGIN, 'math:pi')], "'fake-plugin'.*not a zero-argument factory"),
        ([(PLUGIN, 'builtins:object')], "'fake-plugin'.*lacks what QpBackend requires"),
        ([(PLUGIN, f'{__name__}:FakeBackend')], "'fake-plugin'.*raised TypeError"),
        ([(PLUGIN, f'{__name__}:PluginBackend'), (PLUGIN, 'other:Backend')],
         "'fake-plugin': 2 entry points"),
    ],
)
def test_broken_plugin_is_refused_with_the_reason(monkeypatch, points, match):
    install_entry_points(monkeypatch, *points)
    with pytest.raises(ValueError, match=match):
        create_backend(PLUGIN)
    with pytest.raises(ValueError, match=match):
        CbfSafetyFilter(2, alpha=1.0, solver=PLUGIN)


def test_plugin_with_another_name_is_refused(monkeypatch):
    install_entry_points(monkeypatch, ('renamed', f'{__name__}:PluginBackend'))
    with pytest.raises(ValueError, match="'renamed'.*named 'fake-plugin'"):
        create_backend('renamed')

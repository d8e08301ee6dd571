"""Theorem 3's preconditions in `esd verify`: reference bags, short pure loops, synthetic data."""

from __future__ import annotations

import dataclasses
import json
import math

from conftest import REPO_ROOT
import numpy as np
import pytest

from esd_ros.analysis.rates import velocity_loop_rate
from esd_ros.analysis.theorem import (
    FAILS,
    HOLDS,
    NOT_ESTABLISHED,
    NOT_MEASURABLE,
    conclude,
    judge_theorem,
    model_bounds,
    parse_gains,
    rate_precondition,
    safe_velocity_condition,
    tracking_lyapunov,
    velocity_pairs,
)
from esd_ros.analysis.verify import (
    COMMAND_CHECK_TOLERANCE,
    RecordingFacts,
    VerificationReport,
    format_report,
    verify_bag,
    verify_trajectory,
)
from esd_ros.bags.signals import RunSignals, TimeSeries, load_signals
from esd_ros.core.bounds import velocity_loop_rates
from esd_ros.core.controller import DEFAULT_KD
from esd_ros.core.robot import EndoscopeRobot
from esd_ros.core.safe_set import SafeSet, activation_mask_over_time
from esd_ros.core.scenario import Scenario, load_scenario
from esd_ros.core.sim import SimConfig, simulate

REFERENCE = REPO_ROOT / 'bags' / 'reference'
SCENARIOS = ('scenario1', 'scenario2', 'scenario3', 'scenario4')
PERIOD_NS = 1_000_000
SHORT_RUN_S = 0.3      # s of the pure loop: 300 ticks, enough informative ones for lambda
SOFT = 0.1             # kd scale of a loop ten times slower than the default
SOFT_ALPHA = 30.0      # 1/s, above that loop's rate (~13-45 1/s)
FEW_TICKS = 12         # below MIN_INFORMATIVE_TICKS whatever the data
FAST_RATE = 300.0      # 1/s, a synthetic loop faster than the model's slowest mode


@pytest.fixture(scope='module')
def reports() -> dict[str, VerificationReport]:
    """Verify each reference bag once (~0.2 s each)."""
    return {name: verify_bag(REFERENCE / name) for name in SCENARIOS}


def _sim_report(scenario: Scenario, kd: tuple[float, float, float] = DEFAULT_KD,
                alpha: float | None = None, ticks: int | None = None) -> VerificationReport:
    """Run the pure loop briefly and verify its trajectory with both velocities, full rate."""
    trajectory = simulate(scenario, SimConfig(duration=SHORT_RUN_S, alpha=alpha, kd=kd))
    if alpha is not None:
        # As a recorded /scenario may hold it: beyond what the command line accepts.
        scenario = dataclasses.replace(scenario, alpha=alpha)
    rows = slice(None, ticks)
    stamps = trajectory.time_ns[rows]
    signals = RunSignals(
        tip=TimeSeries(stamps, trajectory.tip_positions[rows]),
        measured_velocity=TimeSeries(stamps, trajectory.tip_velocities[rows]),
        safe_velocity=TimeSeries(stamps, trajectory.safe_velocities[rows]),
    )
    facts = RecordingFacts(plant_rate_hz=1000.0, controller_gains=(kd,),
                           controller_gains_source='the test')
    return verify_trajectory(scenario, stamps, trajectory.tip_positions[rows], signals=signals,
                             recording=facts)


# --- The reference bags (decimated twists: every 10th tick) -----------------------------------


def test_reference_bags_cannot_measure_lambda(reports: dict[str, VerificationReport]) -> None:
    """No consecutive ticks of both twists: 'cannot be measured', why, and the model aside."""
    model = velocity_loop_rates(DEFAULT_KD)
    for name, report in reports.items():
        rate = report.theorem.rate
        assert rate.status == NOT_MEASURABLE and rate.measured is None, name
        assert 'every 10 plant periods' in rate.detail
        assert rate.gains == (DEFAULT_KD,) and '/diagnostics' in rate.gains_source
        assert (rate.model_min, rate.model_max) == (model.minimum, model.maximum)
        text = format_report(report)
        assert '  lambda > alpha: cannot be measured: no three consecutive plant ticks' in text
        assert 'lambda > alpha: holds' not in text and 'lambda > alpha: yes' not in text


def test_reference_bags_s_v_test_with_its_constants(
        reports: dict[str, VerificationReport]) -> None:
    """The S_V test: constants from scenario and model, V and h from the bag, all in S_V."""
    bounds = model_bounds()
    lowest = velocity_loop_rates(DEFAULT_KD).minimum
    for name, report in reports.items():
        theorem = report.theorem
        constants = {c.name: c for c in theorem.constants}
        assert list(constants) == ['alpha', 'lambda', 'k1', 'C_h']
        assert constants['alpha'].value == report.alpha
        assert constants['alpha'].source.startswith('scenario')
        assert constants['lambda'].value == lowest
        assert constants['lambda'].source.startswith('assumed: the robot model')
        assert constants['k1'].value == bounds.k1
        # Distance barriers: |grad h| = 1, so C_h is the Jacobian's bound.
        assert constants['C_h'].value == pytest.approx(bounds.jacobian_norm, rel=1e-12)
        assert theorem.alpha_e == pytest.approx(
            bounds.k1 * (lowest - report.alpha) / constants['C_h'].value, rel=1e-12)
        assert theorem.initial_condition == HOLDS, name
        for item in theorem.initial_conditions:
            assert item.status == HOLDS
            assert item.h_v == pytest.approx(theorem.alpha_e * item.h - item.lyapunov)
            assert item.h_v >= 0.0 and 0.0 < item.lyapunov <= item.bound
    # The depth shell is entered at t = 1.501 s; the bag has both twists only on every 10th tick.
    shell = reports['scenario4'].theorem.initial_conditions[-1]
    assert shell.constraint == 'depth/target'
    assert shell.first_enforced_time == pytest.approx(1.501)
    assert shell.time == pytest.approx(1.510) and 'ms after it was first enforced' in shell.detail


def test_reference_s_v_lyapunov_from_the_bag(reports: dict[str, VerificationReport]) -> None:
    """V at t0 is sqrt(2 KE) of J^-1 (x' - xs'), recomputed from the recorded topics."""
    report = reports['scenario1']
    run = load_signals(REFERENCE / 'scenario1')
    stamp = int(run.pose_stamps_ns[0])
    robot = EndoscopeRobot()
    q = robot.inverse_kinematics(run.tip_positions[0])
    _, tip_velocity = run.measured_velocity.at(np.array([stamp]))
    _, safe_velocity = run.safe_velocity.at(np.array([stamp]))
    joint_error = np.linalg.solve(robot.jacobian(q), tip_velocity[0] - safe_velocity[0])
    expected = math.sqrt(2.0 * robot.kinetic_energy(q, joint_error))
    first = report.theorem.initial_conditions[0]
    assert first.time == 0.0 and first.lyapunov == pytest.approx(expected, rel=1e-9)
    assert report.theorem.assumption2.lyapunov_start == first.lyapunov


def test_reference_bags_refute_assumption2_and_measure_the_gap(
        reports: dict[str, VerificationReport]) -> None:
    """The tip lags the changing safe velocity: Assumption 2 refuted, a um/s gap, its bound."""
    for name, report in reports.items():
        theorem = report.theorem
        assumption = theorem.assumption2
        assert assumption.status == FAILS and 0 < assumption.outside <= assumption.samples, name
        assert 'only ISS' in assumption.detail
        for gap, constraint in zip(theorem.iss_gaps, report.constraints, strict=True):
            assert gap.constraint == constraint.label
            assert gap.min_h == constraint.min_value > 0.0
            assert gap.worst < 0.0 and gap.samples > 0
            # h' + alpha h = slack + gap with slack >= -tolerance (the filter's promise).
            assert gap.net_worst >= gap.worst - COMMAND_CHECK_TOLERANCE
            assert gap.issf_bound == pytest.approx(-max(0.0, -gap.net_worst) / report.alpha)
            assert gap.issf_bound <= 0.0 < gap.min_h
    # Scenario 1: a few um/s at the start, when the tip at rest must follow 1.8 mm/s.
    first = reports['scenario1'].theorem.iss_gaps[0]
    assert -10e-6 < first.net_worst < -1e-6 and first.net_worst_time < 0.1
    assert -30e-6 < first.issf_bound < -1e-6


def test_reference_iss_gap_is_grad_h_of_the_recorded_error(
        reports: dict[str, VerificationReport]) -> None:
    """The gap is min grad h . (x' - xs') over the stamps with both twists (independently)."""
    report = reports['scenario1']
    run = load_signals(REFERENCE / 'scenario1')
    barrier = SafeSet.from_scenario(load_scenario('scenario1')).barriers[0]
    stamps = np.intersect1d(run.measured_velocity.stamps_ns, run.safe_velocity.stamps_ns)
    has_tip, tip = TimeSeries(run.pose_stamps_ns, run.tip_positions).at(stamps)
    assert has_tip.all()
    error = run.measured_velocity.at(stamps)[1] - run.safe_velocity.at(stamps)[1]
    gap = np.einsum('ij,ij->i', barrier.gradients(tip), error)
    measured = report.theorem.iss_gaps[0]
    assert measured.samples == stamps.size
    assert measured.worst == float(gap.min())


def test_reference_conclusion_says_measured_not_proven(
        reports: dict[str, VerificationReport]) -> None:
    """No guarantee claimed; the JSON has the section, strict."""
    for name, report in reports.items():
        theorem = report.theorem
        assert theorem.established is False, name
        assert 'safety here is measured, not proven' in theorem.conclusion
        assert 'guarantees' not in theorem.conclusion
        assert theorem.safe_velocity.status == HOLDS and theorem.safe_velocity.violations == 0
        text = format_report(report)
        assert f'  conclusion: {theorem.conclusion}' in text
        data = json.loads(json.dumps(report.to_dict(), allow_nan=False))['theorem']
        assert data['established'] is False and data['rate']['status'] == NOT_MEASURABLE
        assert [c['name'] for c in data['constants']] == ['alpha', 'lambda', 'k1', 'C_h']
        assert report.verdict.value == 'SAFE'    # unchanged: the verdict is measured


# --- Short runs of the pure loop, both twists at every tick ------------------------------------


def test_full_rate_run_measures_lambda_above_alpha() -> None:
    """Consecutive ticks: lambda measured above alpha, S_V holds, still not established."""
    report = _sim_report(load_scenario('scenario1'))
    theorem = report.theorem
    assert theorem.rate.status == HOLDS
    assert theorem.rate.measured == report.tracking.judged > report.alpha
    assert theorem.rate.gains_source == 'the test'
    assert theorem.initial_condition == HOLDS
    assert theorem.assumption2.status in (FAILS, NOT_ESTABLISHED)
    assert theorem.established is False
    assert 'lambda > alpha: holds: measured' in format_report(report)


def test_slow_loop_fails_lambda_above_alpha_and_s_v() -> None:
    """Soften kd ten times, alpha 30 1/s: lambda < alpha measured, alpha_e < 0: S_V fails."""
    soft = tuple(SOFT * gain for gain in DEFAULT_KD)
    report = _sim_report(load_scenario('scenario1'), kd=soft, alpha=SOFT_ALPHA)
    theorem = report.theorem
    assert theorem.rate.status == FAILS
    assert theorem.rate.measured < SOFT_ALPHA
    assert theorem.rate.model_min == pytest.approx(SOFT * velocity_loop_rates(DEFAULT_KD).minimum)
    assert theorem.alpha_e < 0.0
    assert theorem.initial_condition == FAILS
    assert 'alpha_e <= 0' in theorem.initial_conditions[0].detail
    assert 'fails: lambda > alpha, S_V initial condition' in theorem.conclusion
    assert report.verdict.value != 'UNSAFE'     # the verdict is measured, not the theorem's


def test_slow_loop_fails_s_v_with_lambda_above_alpha() -> None:
    """Soften kd ten times, alpha 0.4: lambda > alpha holds, yet the start is outside S_V."""
    soft = tuple(SOFT * gain for gain in DEFAULT_KD)
    theorem = _sim_report(load_scenario('scenario1'), kd=soft).theorem
    assert theorem.rate.status == HOLDS
    item = theorem.initial_conditions[0]
    assert item.status == FAILS and item.lyapunov > item.bound > 0.0 and item.h_v < 0.0
    # The model's slowest mode (12.7 1/s) is slower than the one the run excites: it is used.
    lam = {c.name: c for c in theorem.constants}['lambda']
    assert lam.value == theorem.rate.model_min < theorem.rate.measured
    assert lam.source.startswith('assumed: the robot model') and lam.source.endswith('kd the test')


def test_few_ticks_cannot_measure_lambda() -> None:
    """Twelve ticks: lambda cannot be measured, never judged 'holds'."""
    report = _sim_report(load_scenario('scenario1'), ticks=FEW_TICKS)
    rate = report.theorem.rate
    assert report.tracking.lambda_fit is not None and not report.tracking.measurable
    assert rate.status == NOT_MEASURABLE and rate.measured is None
    assert 'informative ticks of' in rate.detail
    none = rate_precondition(None, 0.4, (DEFAULT_KD,), 'the test')
    assert none.status == NOT_MEASURABLE and 'no /ee_twist' in none.detail


# --- Pure functions on synthetic data ---------------------------------------------------------


def _constant_safe_velocity_run(rate: float) -> dict:
    """
    Make a tip leave scenario1's start, its velocity converging at `rate` to a constant xs'.

    The lag x' - xs' points towards the tumor (grad h . (x' - xs') < 0): the direction that
    matters for h, where Assumption 2's envelope is a real test.
    """
    scenario = load_scenario('scenario1')
    stamps = np.arange(400, dtype=np.int64) * PERIOD_NS
    times = stamps / 1e9
    safe = np.tile([1e-3, 0.0, 0.0], (len(times), 1))      # 1 mm/s away from the tumor
    velocity = safe * (1.0 - np.exp(-rate * times))[:, None]   # from rest
    positions = np.asarray(scenario.start) + np.cumsum(velocity, axis=0) * 1e-3
    safe_set = SafeSet.from_scenario(scenario)
    values = safe_set.values(positions)
    return {
        'barriers': safe_set.barriers, 'tip_ns': stamps, 'start_ns': 0,
        'positions': positions, 'values': values,
        'enforced': activation_mask_over_time(safe_set, values),
        'measured': TimeSeries(stamps, velocity), 'safe': TimeSeries(stamps, safe),
        'alpha': 0.4, 'alpha_source': 'the test', 'period_ns': PERIOD_NS,
        'gains': (DEFAULT_KD,), 'gains_source': 'the test', 'tolerance': 1e-6,
    }


def test_exponential_tracking_is_consistent_but_never_established() -> None:
    """Every checkable precondition holds; Assumption 2 is only 'not established'."""
    run = _constant_safe_velocity_run(FAST_RATE)
    tracking = velocity_loop_rate(run['measured'], run['safe'], run['alpha'], PERIOD_NS)
    theorem = judge_theorem(**run, tracking=tracking,
                            safe_velocity=safe_velocity_condition([(400, 0)]))
    assert theorem.rate.status == HOLDS
    assert theorem.rate.measured == pytest.approx(FAST_RATE, rel=0.01)
    assert theorem.initial_condition == HOLDS
    assert theorem.assumption2.status == NOT_ESTABLISHED and theorem.assumption2.outside == 0
    assert theorem.established is False
    assert 'not established: Assumption 2' in theorem.conclusion
    assert 'fails' not in theorem.conclusion


def test_slow_tracking_of_a_constant_velocity_refutes_assumption2() -> None:
    """Converging slower than the model's slowest mode leaves the tip below the envelope."""
    run = _constant_safe_velocity_run(10.0)
    theorem = judge_theorem(**run, tracking=None)
    assert theorem.rate.status == NOT_MEASURABLE
    assert theorem.assumption2.status == FAILS and theorem.assumption2.outside > 0
    gap = theorem.iss_gaps[0]
    # The whole 1 mm/s lag at the start, absorbed by the slack alpha h = 1.8 mm/s: no deficit.
    assert gap.worst == pytest.approx(-1e-3) and gap.worst_time == 0.0
    assert gap.net_worst > 0.0 and gap.issf_bound == 0.0
    assert theorem.safe_velocity.status == NOT_MEASURABLE


def test_s_v_fails_near_the_boundary() -> None:
    """A start 1 um outside the margin with a 1 mm/s error is outside S_V."""
    run = _constant_safe_velocity_run(FAST_RATE)
    barrier = run['barriers'][0]
    gradient = barrier.gradients(run['positions'][:1])[0]
    run['positions'] = run['positions'] - gradient * (run['values'][0, 0] - 1e-6)
    run['values'] = barrier.values(run['positions'])[:, None]
    theorem = judge_theorem(**run, tracking=None)
    item = theorem.initial_conditions[0]
    assert item.h == pytest.approx(1e-6, abs=1e-12)
    assert item.status == FAILS and item.lyapunov > item.bound and item.h_v < 0.0
    assert theorem.initial_condition == FAILS


def test_conclude_claims_a_guarantee_only_when_everything_holds() -> None:
    """All holds: a guarantee; anything else: measured, not proven, naming what is open."""
    established, text = conclude((('a', HOLDS), ('b', HOLDS)), 10, 0, 1e-3, 1e-6)
    assert established and 'guarantees' in text
    for other in (FAILS, NOT_MEASURABLE, NOT_ESTABLISHED):
        established, text = conclude((('a', HOLDS), ('b', other)), 10, 2, -5e-6, 1e-6)
        assert not established and f'{other}: b' in text
        assert 'measured, not proven' in text and 'guarantees' not in text
        assert '2 of 10 samples below -1e-06 m' in text and 'min h -5 um' in text
    assert conclude((), 0, 0, None, 1e-6)[0] is False


def test_parse_gains() -> None:
    """The gains as the controller reports them, now and in older bags; nothing else."""
    assert parse_gains('[0.2, 4.5e-05, 1.2e-05]') == (0.2, 4.5e-05, 1.2e-05)
    assert parse_gains('[np.float64(0.2), np.float64(4.5e-05), np.float64(1.2e-05)]') == (
        0.2, 4.5e-05, 1.2e-05)
    for bad in ('[0.2, 1]', '[0.2, -1, 3]', '[0, 1, 2]', '[1e-20, 1, 1]', 'nan', '',
                '[1, 2, 3, 4]'):
        assert parse_gains(bad) is None, bad


def test_tracking_lyapunov_is_the_error_kinetic_energy_norm() -> None:
    """V(q, e') = sqrt(e'^T M e') with e' = J^-1 (x' - xs'); None off the workspace."""
    robot = EndoscopeRobot()
    q = np.array([0.01, 0.2, -0.3])
    joint_velocity = np.array([1e-3, 0.05, -0.02])
    safe = np.array([2e-4, -1e-3, 5e-4])
    tip_velocity = robot.jacobian(q) @ joint_velocity
    joint_error = joint_velocity - np.linalg.solve(robot.jacobian(q), safe)
    value = tracking_lyapunov(robot, robot.forward_kinematics(q), tip_velocity - safe)
    assert value == pytest.approx(math.sqrt(2.0 * robot.kinetic_energy(q, joint_error)),
                                  rel=1e-9)
    assert value >= model_bounds().k1 * float(np.linalg.norm(joint_error))
    assert tracking_lyapunov(robot, np.array([1.0, 0.0, 0.0]), safe) is None


def test_velocity_pairs_by_stamp_and_latest() -> None:
    """Lockstep: equal stamps only; realtime: the latest /safe_twist within the bound."""
    tip_ns = np.array([0, 1, 2, 3]) * PERIOD_NS
    measured = TimeSeries(tip_ns, np.ones((4, 3)))
    safe = TimeSeries(np.array([0, 2]) * PERIOD_NS - 300_000, np.array([[0.5] * 3, [0.25] * 3]))
    assert velocity_pairs(tip_ns, measured, safe).tip_index.size == 0
    pairs = velocity_pairs(tip_ns, measured, safe, max_age_ns=PERIOD_NS)
    assert pairs.tip_index.tolist() == [0, 2]
    assert pairs.errors[:, 0].tolist() == [0.5, 0.75]
    lockstep = velocity_pairs(tip_ns, measured, TimeSeries(tip_ns[1:3], np.zeros((2, 3))))
    assert lockstep.tip_index.tolist() == [1, 2] and lockstep.velocities.sum() == 6.0


def test_controller_gains_from_diagnostics_and_parameter_events() -> None:
    """Every distinct kd the controller reported or was set to, with the topics that said so."""
    from esd_ros.analysis.verify import ParameterEventRecord, _controller_gains

    soft = (0.02, 4.5e-06, 1.2e-06)
    events = [
        ParameterEventRecord(0, '/velocity_controller', 'kd', '[0.02, 4.5e-06, 1.2e-06]', None,
                             False),
        ParameterEventRecord(0, '/safety_filter', 'kd', '[1, 1, 1]', None, False),
        ParameterEventRecord(0, '/velocity_controller', 'kd', '[0.2, 4.5e-05, 1.2e-05]', None,
                             True),
    ]
    gains, source = _controller_gains((DEFAULT_KD,), events)
    assert gains == (DEFAULT_KD, soft)
    assert source == 'as velocity_controller reported it in /diagnostics and /parameter_events'
    assert _controller_gains((), ()) == ((), '')
    rate = rate_precondition(None, 0.4, gains, source)
    assert rate.model_min == velocity_loop_rates(soft).minimum
    assert rate.model_max == velocity_loop_rates(DEFAULT_KD).maximum

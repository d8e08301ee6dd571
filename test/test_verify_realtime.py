"""Verification of realtime bags: stamps paired by the latest earlier one, per-publisher order."""

from __future__ import annotations

from dataclasses import replace
import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from esd_ros.analysis.rates import (
    MIN_INFORMATIVE_TICKS,
    PAIRED_BY_EQUAL_STAMPS,
    PAIRED_BY_LATEST,
    velocity_loop_rate,
)
from esd_ros.analysis.verify import (
    PAIRED_WITH_LATEST_DESIRED,
    STAMPS_PER_PUBLISHER,
    RecordingFacts,
    format_report,
    publisher_order,
    verify_bag,
    verify_trajectory,
)
from esd_ros.bags.signals import RunSignals, TimeSeries, latest_at_or_before
from esd_ros.cli import main as esd_main
from esd_ros.contract.exit_codes import EXIT_TASK_NOT_DONE
from esd_ros.contract.modes import RunMode
from esd_ros.core.scenario import load_scenario

TYPESTORE = get_typestore(Stores.ROS2_KILTED)
DIAGNOSTICS_TYPE = 'diagnostic_msgs/msg/DiagnosticArray'
PERIOD_NS = 1_000_000
PERIOD_S = 1e-3
RATE = 150.0                   # 1/s, the synthetic loop's rate
SAFE_LAG_NS = 400_000          # a realtime filter stamps its output 0.4 periods before a tick
ALPHA = 0.4                    # 1/s
TIMEOUT_NS = 50_000_000        # the nodes' default input timeout
REALTIME_RUN_S = 2.0


# --- Pairing by the latest earlier stamp ------------------------------------------------------


def test_latest_at_or_before_pairs_with_the_nearest_earlier_stamp() -> None:
    """Each query takes the latest stamp at or before it; ties take the equal stamp."""
    stamps = np.array([10, 20, 30], dtype=np.int64)
    index = latest_at_or_before(np.array([5, 10, 15, 20, 29, 30, 100]), stamps, 1000)
    assert index.tolist() == [-1, 0, 0, 1, 1, 2, 2]
    assert index.dtype == np.int64


def test_latest_at_or_before_keeps_within_the_bound() -> None:
    """A stamp exactly max_age older is paired, one a nanosecond older is not."""
    stamps = np.array([10, 20], dtype=np.int64)
    assert latest_at_or_before(np.array([25, 26, 30, 31]), stamps, 5).tolist() == [1, -1, -1, -1]
    assert latest_at_or_before(np.array([20]), stamps, 0).tolist() == [1]
    with pytest.raises(ValueError, match='max_age_ns'):
        latest_at_or_before(np.array([20]), stamps, -1)


def test_latest_at_or_before_of_empty_inputs() -> None:
    """No stamps: nothing paired; no queries: an empty index."""
    none = latest_at_or_before(np.array([1, 2]), np.zeros(0, dtype=np.int64), 10)
    assert none.tolist() == [-1, -1]
    assert latest_at_or_before(np.zeros(0, dtype=np.int64), np.array([1]), 10).size == 0
    series = TimeSeries.empty()
    mask, values = series.latest(np.array([5]), 10)
    assert mask.tolist() == [False] and values.shape == (0, 3)


def test_timeseries_latest_returns_the_values_paired() -> None:
    """TimeSeries.latest looks up the latest sample at or before each stamp, within the bound."""
    series = TimeSeries.of([10, 20, 30], np.arange(3.0), width=1)
    mask, values = series.latest(np.array([9, 12, 25, 45]), 10)
    assert mask.tolist() == [False, True, True, False]
    assert values[:, 0].tolist() == [0.0, 1.0]


def _realtime_loop(ticks: int = 600) -> tuple[TimeSeries, TimeSeries, TimeSeries]:
    """
    Simulate a loop whose commands are stamped SAFE_LAG_NS before the tick that uses them.

    :return: /ee_twist on the tick grid, /safe_twist of realtime stamps, the same /safe_twist
        on the tick grid (the lockstep view of the same run).
    """
    contraction = math.exp(-RATE * PERIOD_S)
    rng = np.random.default_rng(3)
    safe = np.zeros((ticks, 3))
    current = np.zeros((ticks, 3))
    target = np.zeros(3)
    for tick in range(ticks):
        if tick % 60 == 0:
            target = rng.uniform(-2e-3, 2e-3, size=3)
        safe[tick] = target
        if tick + 1 < ticks:
            current[tick + 1] = target + contraction * (current[tick] - target)
    grid = np.arange(ticks, dtype=np.int64) * PERIOD_NS + 5 * PERIOD_NS
    return (TimeSeries(grid, current), TimeSeries(grid - SAFE_LAG_NS, safe),
            TimeSeries(grid, safe))


def test_the_rate_of_a_realtime_loop_equals_that_of_its_lockstep_view() -> None:
    """Pairing by the latest earlier /safe_twist recovers the pairs equal stamps would give."""
    measured, realtime_safe, lockstep_safe = _realtime_loop()
    exact = velocity_loop_rate(measured, lockstep_safe, ALPHA, PERIOD_NS)
    paired = velocity_loop_rate(measured, realtime_safe, ALPHA, PERIOD_NS,
                                max_age_ns=TIMEOUT_NS)
    assert exact.pairing == PAIRED_BY_EQUAL_STAMPS and paired.pairing == PAIRED_BY_LATEST
    assert paired.paired == paired.samples == len(measured)
    assert paired.pairs == exact.pairs == len(measured) - 2
    assert paired.lambda_low == exact.lambda_low == pytest.approx(RATE, rel=1e-6)
    assert paired.lambda_fit == exact.lambda_fit
    assert paired.precondition_met
    # Equal stamps find nothing to pair in the realtime view.
    assert velocity_loop_rate(measured, realtime_safe, ALPHA, PERIOD_NS).pairs == 0


def test_the_pairing_bound_of_the_rate() -> None:
    """A /safe_twist older than the bound is not paired: no rate rather than a stale one."""
    measured, realtime_safe, _ = _realtime_loop()
    stale = velocity_loop_rate(measured, realtime_safe, ALPHA, PERIOD_NS,
                               max_age_ns=SAFE_LAG_NS - 1)
    assert stale.paired == 0 and stale.pairs == 0 and stale.precondition_met is None
    assert velocity_loop_rate(measured, realtime_safe, ALPHA, PERIOD_NS,
                              max_age_ns=SAFE_LAG_NS).paired == len(measured)


def test_too_few_informative_ticks_are_not_judged() -> None:
    """One step that a fast loop absorbs in a few ticks, then noise: lambda is not measurable."""
    ticks, fast = 300, 2000.0          # 1/s: the error shrinks 7-fold per tick
    safe = np.zeros((ticks, 3))
    safe[100:, 0] = 1e-3               # m/s, one step of the command
    current = np.zeros((ticks, 3))
    for tick in range(ticks - 1):
        current[tick + 1] = safe[tick] + math.exp(-fast * PERIOD_S) * (current[tick] - safe[tick])
    current += np.random.default_rng(5).normal(scale=1e-10, size=current.shape)
    stamps = np.arange(ticks, dtype=np.int64) * PERIOD_NS
    report = velocity_loop_rate(TimeSeries(stamps, current), TimeSeries(stamps, safe), ALPHA,
                                PERIOD_NS)
    assert 0 < report.informative_pairs < MIN_INFORMATIVE_TICKS
    assert report.lambda_low is not None and report.lambda_low > ALPHA
    assert not report.measurable and report.precondition_met is None


# --- Filter activity on realtime stamps -------------------------------------------------------


def test_conservatism_pairs_each_safe_twist_with_the_desired_twist_before_it() -> None:
    """Realtime: /desired_twist 0.25 and /safe_twist 0.5 periods after each tick are paired."""
    scenario = load_scenario('scenario1')
    ticks = 400
    stamps = np.arange(ticks, dtype=np.int64) * PERIOD_NS
    start = np.asarray(scenario.start)
    positions = start + np.outer(np.arange(ticks) * 1e-6, [1.0, 0.0, 0.0])
    desired = np.outer(1e-3 + np.arange(ticks) * 1e-7, [1.0, 0.0, 0.0])
    safe = desired.copy()
    safe[: ticks // 4, 0] = 0.0                       # the filter acts on the first quarter
    # On a loaded machine the filter may not have the latest /desired_twist yet: passing the
    # one before through bit for bit is nominal too.
    safe[ticks // 2:: 3] = desired[ticks // 2 - 1:: 3][: len(safe[ticks // 2:: 3])]
    signals = RunSignals(
        tip=TimeSeries(stamps, positions),
        safe_velocity=TimeSeries(stamps + PERIOD_NS // 2, safe),
        desired_velocity=TimeSeries(stamps[1:] + PERIOD_NS // 4, desired[1:]),
        reference=TimeSeries(stamps[1:] + PERIOD_NS // 4, positions[1:] + [0.0, 1e-3, 0.0]),
    )
    facts = RecordingFacts(run_mode=RunMode.REALTIME.value)
    report = verify_trajectory(scenario, stamps, positions, signals=signals, recording=facts)
    conservatism = report.conservatism
    assert conservatism.pairing == PAIRED_WITH_LATEST_DESIRED
    # The first /safe_twist comes before any /desired_twist: every other one is paired.
    assert conservatism.safe_samples == ticks and conservatism.ticks == ticks - 1
    assert conservatism.active_ticks == ticks // 4 - 1
    assert conservatism.active_fraction == pytest.approx((ticks // 4 - 1) / (ticks - 1))
    assert conservatism.active_time == pytest.approx((ticks // 4 - 1) * PERIOD_S)
    assert conservatism.mean_active_deviation == pytest.approx(1e-3, rel=1e-6)
    assert f'{ticks - 1} /safe_twist (of {ticks}) paired' in format_report(report)
    # Without the recorded mode, stamps of no plant tick say the same.
    assert verify_trajectory(scenario, stamps, positions, signals=signals,
                             recording=RecordingFacts()).conservatism == conservatism
    # A /desired_twist older than the filter's input timeout is not the one it used.
    stale = replace_timeout(facts, PERIOD_NS // 4 - 1)
    assert verify_trajectory(scenario, stamps, positions, signals=signals,
                             recording=stale).conservatism.ticks == 0


def replace_timeout(facts: RecordingFacts, timeout_ns: int) -> RecordingFacts:
    """:return: the facts with the safety filter's input timeout set (as its /diagnostics)."""
    return replace(facts, input_timeouts={'esd_ros/safety_filter': timeout_ns / 1e9})


# --- Stamp order per publisher ----------------------------------------------------------------


def test_two_publishers_interleaved_are_each_in_order() -> None:
    """Interleaved publishers whose own stamps increase: nothing goes backwards."""
    stamps = np.array([5, 1, 6, 2, 7, 3])
    publishers = ['a', 'b', 'a', 'b', 'a', 'b']
    assert publisher_order(stamps, publishers) == (0, 0)
    # Taken as one sequence, the same stamps go backwards three times.
    assert int(np.sum(np.diff(stamps) < 0)) == 3


def test_one_publisher_going_backwards_is_counted() -> None:
    """A step back (and a repeated stamp) within one publisher's messages is counted."""
    assert publisher_order(np.array([5, 1, 4, 2, 7, 2]), ['a', 'b', 'a', 'b', 'a', 'b']) \
        == (1, 1)
    assert publisher_order(np.array([3]), ['a']) == (0, 0)
    assert publisher_order(np.zeros(0, dtype=np.int64), []) == (0, 0)
    with pytest.raises(ValueError, match='publishers'):
        publisher_order(np.array([1, 2]), ['a'])


def _diagnostics(stamp_ns: int, node: str):
    """Build a DiagnosticArray from one node (rosbags type)."""
    types = TYPESTORE.types
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    header = types['std_msgs/msg/Header'](
        stamp=types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec), frame_id='')
    status = types['diagnostic_msgs/msg/DiagnosticStatus'](
        level=0, name=f'esd_ros/{node}', message='OK', hardware_id='esd_ros', values=[])
    return types[DIAGNOSTICS_TYPE](header=header, status=[status])


def _diagnostics_bag(path: Path, plant_stamps: list[int]) -> Path:
    """Write scenario1's start, and /diagnostics of the filter (in order) and of the plant."""
    from test_bag_reader import POSE_TYPE, STRING_TYPE, pose_message, string_message, write_topics

    scenario = load_scenario('scenario1')
    poses = [(k * PERIOD_NS, pose_message(k * PERIOD_NS, scenario.start)) for k in range(100)]
    filter_stamps = [10 * PERIOD_NS, 40 * PERIOD_NS, 70 * PERIOD_NS]
    messages = []
    for record, (filter_stamp, plant_stamp) in enumerate(zip(filter_stamps, plant_stamps,
                                                             strict=True)):
        # Each node stamps with its own clock: the plant's run behind the filter's.
        messages.append((2 * record * 30 * PERIOD_NS, _diagnostics(filter_stamp, 'safety_filter')))
        messages.append(((2 * record + 1) * 30 * PERIOD_NS,
                         _diagnostics(plant_stamp, 'endoscope_plant')))
    return write_topics(path, {
        '/scenario': (STRING_TYPE, [(0, string_message(scenario.to_yaml()))]),
        '/ee_pose': (POSE_TYPE, poses),
        '/diagnostics': (DIAGNOSTICS_TYPE, messages),
    })


def test_diagnostics_of_several_nodes_are_ordered_per_node(tmp_path: Path) -> None:
    """Interleaved node clocks are no disorder; one node's clock going back is."""
    report = verify_bag(_diagnostics_bag(tmp_path / 'ordered', [1, 35, 65]))
    topic = next(t for t in report.completeness.topics if t.topic == '/diagnostics')
    assert topic.stamp_source == STAMPS_PER_PUBLISHER and topic.stamp_backsteps == 0
    assert not any('/diagnostics' in warning for warning in report.warnings)
    backwards = verify_bag(_diagnostics_bag(tmp_path / 'backwards', [1, 35, 20]))
    topic = next(t for t in backwards.completeness.topics if t.topic == '/diagnostics')
    assert topic.stamp_backsteps == 1
    assert any(warning.startswith('/diagnostics: header stamps go backwards 1 times within one')
               for warning in backwards.warnings)


# --- A realtime run of the whole graph --------------------------------------------------------


@pytest.fixture(scope='module')
def realtime_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Run `esd sim scenario1 --mode realtime --duration 2` once for this module."""
    bag = tmp_path_factory.mktemp('realtime') / 'run'
    status = esd_main(['sim', 'scenario1', '--mode', 'realtime', '--duration',
                       str(REALTIME_RUN_S), '--bag', str(bag)])
    assert status == EXIT_TASK_NOT_DONE     # 2 s are too short to cut around the tumor
    return bag


def test_realtime_bag_pairs_filter_inputs_and_outputs(realtime_bag: Path) -> None:
    """Most /safe_twist are paired with the /desired_twist the filter used, and it acted."""
    report = verify_bag(realtime_bag)
    conservatism = report.conservatism
    assert conservatism.pairing == PAIRED_WITH_LATEST_DESIRED
    assert 0 < conservatism.ticks <= conservatism.safe_samples
    assert conservatism.ticks >= 0.9 * conservatism.safe_samples
    assert conservatism.active_fraction > 0.0
    assert conservatism.max_age == pytest.approx(TIMEOUT_NS / 1e9)


def test_realtime_bag_gives_lambda_with_its_informative_ticks(realtime_bag: Path,
                                                             capsys: pytest.CaptureFixture[str]
                                                             ) -> None:
    """
    The rate lambda is estimated on a realtime bag, judged against alpha from enough ticks.

    How many ticks are informative depends on how late the chain ran (9 to 71 in 2 s runs on
    the 2-core VM): with enough the fit is judged, with too few the line says lambda cannot be
    measured, and prints the count either way.
    """
    report = verify_bag(realtime_bag)
    tracking = report.tracking
    assert tracking.pairing == PAIRED_BY_LATEST and tracking.judged_by_fit
    assert tracking.paired > 0.9 * tracking.samples and tracking.pairs > 0
    assert tracking.informative_pairs > 0
    assert math.isfinite(tracking.lambda_fit) and tracking.lambda_fit > tracking.alpha
    assert esd_main(['verify', str(realtime_bag)]) == EXIT_TASK_NOT_DONE
    line = next(line for line in capsys.readouterr().out.splitlines()
                if line.startswith('velocity loop:'))
    assert f'{tracking.paired} of {tracking.samples} /ee_twist paired' in line
    if tracking.measurable:
        assert tracking.judged == tracking.lambda_fit and tracking.precondition_met
        assert f'of {tracking.informative_pairs} ticks' in line and 'alpha: yes' in line
    else:
        assert tracking.precondition_met is None
        assert line.startswith(f'velocity loop: lambda cannot be measured: '
                               f'{tracking.informative_pairs} informative ticks of '
                               f'{tracking.pairs}')
        assert 'alpha:' not in line


def test_realtime_bag_has_no_false_disorder_on_diagnostics(realtime_bag: Path) -> None:
    """Every node's /diagnostics, each on its own clock: checked per node, in order."""
    report = verify_bag(realtime_bag)
    topic = next(t for t in report.completeness.topics if t.topic == '/diagnostics')
    assert topic.stamp_source == STAMPS_PER_PUBLISHER and topic.stamp_backsteps == 0
    assert not any('/diagnostics' in warning and 'backwards' in warning
                   for warning in report.warnings)

"""
Realtime mode: timers on the clock's grid, the in-process realtime graph, runtime parameters.

The realtime run is judged as the issue asks: its bag verifies safe and holds at least 95 % of
duration * rate plant ticks (/ee_pose). No assertion depends on hitting 1 kHz timer callbacks
(the machine is shared): the plant integrates every elapsed period and publishes each; how well
the timers kept their rate is measured (diagnostics, GraphRunResult.loops), not asserted.
"""

from __future__ import annotations

from pathlib import Path
import time

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter

from esd_ros.analysis.verify import verify_bag
from esd_ros.bags.reader import iter_messages
from esd_ros.cli import main as esd_main
from esd_ros.contract.modes import RunMode
from esd_ros.contract.topics import DESIRED_TWIST, DIAGNOSTICS, EE_POSE, SAFE_TWIST
from esd_ros.core.cbf_filter import CbfSafetyFilter, FilterStatus
from esd_ros.core.safe_set import ConstraintActivation, SafeSet
from esd_ros.core.scenario import load_scenario, resolve_scenario_path
from esd_ros.ros.executors import ExecutorKind, make_executor
from esd_ros.ros.graph import GraphOptions, InProcessGraph
from esd_ros.ros.timing import FixedRateTimer, TickMonitor

RATE_HZ = 1000.0
REALTIME_S = 3.0
MIN_TICK_SHARE = 0.95
TIMED_NODES = ('endoscope_plant', 'planner', 'safety_filter', 'velocity_controller')
DEADLINE_S = 20.0

# The tip starts 0.5 mm outside the margin and the path heads into the tumor: the filter is
# ACTIVE from the first tick, so alpha decides every safe velocity.
APPROACH_SCENARIO = '''\
name: approach
start: [0.0035, 0.0, 0.032]
speed: 0.002
duration: 0.3
tumors:
  - name: target
    center: [0.0, 0.0, 0.032]
    margin: 0.003
    remove: true
    marking:
      points: [[0.001, 0.0, 0.032], [0.0, 0.0035, 0.032], [-0.0035, 0.0, 0.032]]
'''


def _stamp(msg: object) -> int:
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


def test_tick_monitor_counts_late_ticks_and_missed_periods() -> None:
    """Judge ticks against the grid: late beyond half a period, missed slots counted."""
    period = 1_000_000
    monitor = TickMonitor(period, offset_ns=250_000)
    for slot in range(10):
        monitor.tick(250_000 + slot * period + 10_000)        # on time
    monitor.tick(250_000 + 10 * period + 600_000)             # 0.6 period late
    monitor.tick(250_000 + 13 * period + 1_000)               # slots 11 and 12 missed
    assert (monitor.ticks, monitor.late_ticks, monitor.missed_periods) == (12, 2, 2)
    report = monitor.report(250_000 + 13 * period + 1_000)
    assert report['late_ticks'] == 2 and report['missed_periods'] == 2
    assert float(report['achieved_rate_hz']) == pytest.approx(11 / 0.012991, rel=1e-3)


def test_fixed_rate_timers_tick_on_their_phase_of_the_grid() -> None:
    """Put each timer on its phase of the clock's grid, so one period runs in phase order."""
    context = Context()
    rclpy.init(context=context)
    node = Node('timers', context=context)
    executor = make_executor(ExecutorKind.EVENTS, context=context)
    executor.add_node(node)
    period = 10_000_000   # 100 Hz: a phase error of 1 ms is 10 % of the period
    calls: list[tuple[int, int]] = []
    timers = [FixedRateTimer(node, period, phase, lambda now, i=i: calls.append((i, now)))
              for i, phase in enumerate((0.0, 0.5))]
    try:
        for timer in timers:
            timer.start()
        deadline = time.monotonic() + DEADLINE_S
        while sum(timer.monitor.ticks for timer in timers) < 80:
            assert time.monotonic() < deadline, 'the timers did not tick'
            executor.spin_once(timeout_sec=0.05)
        for index, timer in enumerate(timers):
            phase_errors = [(now - timer.offset_ns) % period
                            for i, now in calls if i == index][3:]
            assert np.median(phase_errors) < 0.1 * period, index
        # Within a period, phase 0 runs before phase 0.5.
        slots = {}
        for i, now in calls[6:]:
            slots.setdefault(now // period, []).append(i)
        ordered = [order == [0, 1] for order in slots.values() if len(order) == 2]
        assert sum(ordered) >= 0.8 * len(ordered)
    finally:
        for timer in timers:
            timer.stop()
        executor.remove_node(node)
        node.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)


def test_realtime_graph_runs_safe_and_records_the_plant_ticks(tmp_path: Path) -> None:
    """Run scenario3 for 3 s of wall time at 1 kHz: a safe bag with >= 95 % of the ticks."""
    bag = tmp_path / 'realtime'
    options = GraphOptions(scenario=str(resolve_scenario_path('scenario3')), bag=bag,
                           mode=RunMode.REALTIME, rate_hz=RATE_HZ, duration=REALTIME_S)
    with InProcessGraph(options) as graph:
        result = graph.run()
        published = graph.published_counts()
    assert not result.interrupted
    report = verify_bag(bag)
    assert report.safe, report
    recorded = result.message_counts[EE_POSE]
    assert recorded == result.ticks + 1            # every state published reached the bag
    # The bar: /ee_pose against duration * rate. The plant integrates (and publishes)
    # every period that elapsed on the clock, whatever the timer callbacks managed.
    assert recorded >= MIN_TICK_SHARE * REALTIME_S * RATE_HZ
    assert result.ticks == round(REALTIME_S * RATE_HZ)
    # Physics on the clock's grid: consecutive stamps one period apart, except where a stall
    # longer than the plant's catch-up made it skip periods, which it reports.
    stamps = sorted(_stamp(message) for _, _, message in iter_messages(bag, {EE_POSE}))
    gaps = np.diff(stamps)
    period_ns = round(1e9 / RATE_HZ)
    assert np.all(gaps % period_ns == 0) and np.all(gaps >= period_ns)
    assert int(np.sum(gaps // period_ns - 1)) == result.dropped_periods
    assert {topic: n for topic, n in published.items() if topic in result.message_counts} == {
        topic: result.message_counts[topic] for topic in published
        if topic in result.message_counts
    }
    assert [loop.node for loop in result.loops] == list(TIMED_NODES)
    assert all(loop.ticks > 0 for loop in result.loops)
    reports = {}
    for _, _, message in iter_messages(bag, {DIAGNOSTICS}):
        for status in message.status:
            reports[status.name] = {value.key: value.value for value in status.values}
    for name in TIMED_NODES:
        values = reports[f'esd_ros/{name}']
        assert {'achieved_rate_hz', 'late_ticks', 'late_share', 'missed_periods'} <= set(values)
        assert values['mode'] == 'realtime'
    safety_filter = reports['esd_ros/safety_filter']
    assert {'status', 'status_code', 'active_constraints', 'last_solve_time_us'} <= set(
        safety_filter)
    assert safety_filter['status'] in ('NOMINAL', 'ACTIVE', 'STALE_INPUT')


def test_esd_sim_realtime_prints_the_loop_rates(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """Run `esd sim --mode realtime` in one process: the verdict and each node's rate."""
    bag = tmp_path / 'cli'
    status = esd_main(['sim', 'scenario1', '--mode', 'realtime', '--duration', '0.5',
                       '--bag', str(bag)])
    out = capsys.readouterr().out
    assert status == 6, out
    assert 'verdict: TASK_NOT_DONE' in out
    for name in TIMED_NODES:
        assert f'  {name}: ' in out
    assert verify_bag(bag).samples == 501


def test_alpha_set_on_a_running_graph_is_used_from_the_next_tick(tmp_path: Path) -> None:
    """Set alpha mid-run; every QP after the set uses it, every QP before used the old one."""
    scenario_file = tmp_path / 'approach.yaml'
    scenario_file.write_text(APPROACH_SCENARIO, encoding='utf-8')
    old_alpha, new_alpha, switch_tick = 0.4, 2.0, 100
    bag = tmp_path / 'alpha'
    options = GraphOptions(scenario=str(scenario_file), bag=bag, alpha=old_alpha)
    switched: dict[str, int] = {}
    with InProcessGraph(options) as graph:
        safety_filter = graph.safety_filter

        def set_alpha_once() -> None:
            if not switched and graph.plant.tick >= switch_tick:
                result = safety_filter.set_parameters([Parameter('alpha', value=new_alpha)])[0]
                assert result.successful, result.reason
                switched['after_ns'] = safety_filter.last_filtered_stamp_ns

        graph.run(on_spin=set_alpha_once)
    assert switched
    by_stamp: dict[int, dict[str, object]] = {}
    for topic, _, message in iter_messages(bag, {EE_POSE, DESIRED_TWIST, SAFE_TWIST}):
        by_stamp.setdefault(_stamp(message), {})[topic] = message
    scenario = load_scenario(str(scenario_file))
    safe_set = SafeSet.from_scenario(scenario)
    activation = ConstraintActivation(safe_set)
    replay = CbfSafetyFilter(safe_set.size, alpha=old_alpha)
    other = CbfSafetyFilter(safe_set.size, alpha=new_alpha)
    first_after = None
    for stamp in sorted(by_stamp):
        messages = by_stamp[stamp]
        position = messages[EE_POSE].pose.position
        linear = messages[DESIRED_TWIST].twist.linear
        values, gradients = safe_set.evaluate((position.x, position.y, position.z))
        active = activation.update(values)
        desired = np.array((linear.x, linear.y, linear.z))
        if stamp > switched['after_ns']:
            replay.alpha = new_alpha
            if first_after is None:
                first_after = stamp
                other.alpha = old_alpha   # what the old gain would have given on that tick
                before = other.filter(desired, values, gradients, active)
        result = replay.filter(desired, values, gradients, active)
        assert result.status is FilterStatus.ACTIVE
        recorded = messages[SAFE_TWIST].twist.linear
        np.testing.assert_array_equal(result.safe_velocity,
                                      (recorded.x, recorded.y, recorded.z))
    assert first_after is not None
    first = by_stamp[first_after][SAFE_TWIST].twist.linear
    assert not np.allclose(before.safe_velocity, (first.x, first.y, first.z))

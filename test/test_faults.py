"""
Faults injected into the multi-process graph (`esd launch --fault`): every node stopped and killed.

Scenario 4, realtime at 250 Hz: what this 2-core machine sustains with five node processes (at
1 kHz their timers fall behind, stalls longer than the 50 ms input timeout make the plant brake
and the tip lags far behind the cut, so no fault moment would be a hazard). The fault comes at
the first moment the pure-numpy loop (esd_ros.core.sim, at the same rate and gains) has the tip
moving toward the enforced constraint of smallest h while that h is small: the moment a coasting
tip would cross the margin soonest. A stop longer than the liveness timeout and a kill must stop
the graph with exit 3 naming the node, and h >= 0 must hold on every enforced constraint of the
bag (computed from the bag alone, esd_ros.analysis.verify). A stop shorter than the liveness
timeout is
survived: the run goes on and its verdict is the exit status.

A bag only certifies what it holds: each test also requires that the bag shows the tip
approaching a margin closer than 1 mm when the fault came (a graph lagging far behind the cut
exercises nothing), and, where the plant lived until the stop, that the bag ends with the plant's
last state (what the launcher's probe received from it).

Each test is one `esd launch` of a few seconds (the graph takes most of the time to connect);
the run ends shortly after the fault whether or not it is detected, so a missed fault fails on
the exit status instead of waiting.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import functools
from pathlib import Path
import re
import subprocess
import sys

import numpy as np
import pytest

from esd_ros.analysis.verify import VerificationReport, verify_bag
from esd_ros.bags.writer import DEFAULT_FLUSH_PERIOD_S
from esd_ros.contract.exit_codes import EXIT_RUN_FAILED, EXIT_TASK_NOT_DONE
from esd_ros.contract.topics import (
    ENDOSCOPE_PLANT,
    PLANNER,
    RECORDER,
    SAFETY_FILTER,
    VELOCITY_CONTROLLER,
)
from esd_ros.core.barriers import depth_label
from esd_ros.core.bounds import stable_gains
from esd_ros.core.controller import DEFAULT_KD
from esd_ros.core.safe_set import SafeSet, activation_mask_over_time
from esd_ros.core.scenario import load_scenario
from esd_ros.core.sim import SimConfig, simulate
from esd_ros.launch.launcher import DEFAULT_LIVENESS_TIMEOUT_S, process_exists

SCENARIO = 'scenario4'
RATE_HZ = 250.0
# The loop the graph runs at that rate: the default gains scaled to be stable there (what the
# velocity_controller node does itself).
LOOP = SimConfig(rate_hz=RATE_HZ, kd=stable_gains(DEFAULT_KD, RATE_HZ))
SEARCH_S = 4.0            # s of the pure loop searched for the fault moment
EARLIEST_FAULT_S = 1.0    # s: the graph has settled into the cut by then
SMALL_H_M = 0.5e-3        # m: h this small, the tip moving toward the margin: the riskiest moment
APPROACH_WINDOW_S = 0.1   # s before the fault over which the bag must show the approach
# m: the graph's h at the fault, at most this (the loop's is < SMALL_H_M): the run did follow the
# cut to the hazard, it did not lag far behind it
APPROACH_MAX_H_M = 2 * SMALL_H_M
LONG_STOP_S = 0.5         # s: twice the liveness timeout, detected while still stopped
SHORT_STOP_S = 0.1        # s: shorter than the liveness timeout, survived
RUN_AFTER_FAULT_S = 1.0   # s of run after the fault (a missed fault ends the run normally)
LAUNCH_DEADLINE_S = 150.0
NS_PER_S = 1_000_000_000
NODES = (PLANNER, SAFETY_FILTER, VELOCITY_CONTROLLER, ENDOSCOPE_PLANT, RECORDER)


@functools.cache
def fault_time() -> float:
    """
    Find when, in the pure loop, the tip moves toward the nearest enforced margin, close to it.

    :return: the first tick time (s) from EARLIEST_FAULT_S on where the enforced constraint of
        smallest h has dh/dt < 0 and h < SMALL_H_M.
    """
    scenario = load_scenario(SCENARIO)
    trajectory = simulate(scenario, dataclasses.replace(LOOP, duration=SEARCH_S))
    times, values = trajectory.times, trajectory.barrier_values
    enforced = activation_mask_over_time(SafeSet.from_scenario(scenario), values)
    rates = np.gradient(values, times, axis=0)
    nearest_h = np.where(enforced, values, np.inf)
    nearest = np.argmin(nearest_h, axis=1)
    rows = np.arange(times.size)
    candidates = np.flatnonzero(
        (times >= EARLIEST_FAULT_S)
        & (rates[rows, nearest] < 0.0)
        & (nearest_h[rows, nearest] < SMALL_H_M)
    )
    assert candidates.size, f'{SCENARIO}: the tip never approaches a margin closer than ' \
        f'{SMALL_H_M * 1e3} mm in {SEARCH_S} s of the pure loop'
    return round(float(times[candidates[0]]), 3)


@dataclass(frozen=True)
class LaunchRun:
    returncode: int
    stdout: str
    stderr: str
    bag: Path

    @property
    def output(self) -> str:
        """:return: stdout and stderr, for assertion messages."""
        return f'--- stdout\n{self.stdout}\n--- stderr\n{self.stderr}'

    def fault_line(self, node: str) -> tuple[float, float | None]:
        """
        Read when the fault of a node was injected and how long after it the graph stopped.

        :param node: the faulted node.
        :return: (t s after the plant started, detection delay s or None).
        """
        match = re.search(rf'^fault {node}:\S+: at t = ([0-9.]+) s'
                          r'(?:, continued at t = [0-9.]+ s)?(?:, detected after ([0-9.]+) s)?$',
                          self.stdout, re.MULTILINE)
        assert match, f'no summary line of the fault of {node}\n{self.output}'
        detected = match.group(2)
        return float(match.group(1)), None if detected is None else float(detected)

    def started_pids(self) -> dict[str, int]:
        """:return: the node processes the launch started."""
        return {name: int(pid) for name, pid in
                re.findall(r'^started (\w+) \(pid (\d+)\)$', self.stdout, re.MULTILINE)}


def _launch(tmp_path: Path, duration: float, *faults: str) -> LaunchRun:
    bag = tmp_path / 'bag'
    command = [sys.executable, '-m', 'esd_ros.cli', 'launch', SCENARIO, '--mode', 'realtime',
               '--rate', f'{RATE_HZ:g}', '--duration', f'{duration:g}', '--bag', str(bag)]
    for fault in faults:
        command += ['--fault', fault]
    done = subprocess.run(command, capture_output=True, text=True, timeout=LAUNCH_DEADLINE_S,
                          check=False)
    run = LaunchRun(done.returncode, done.stdout, done.stderr, bag)
    alive = {name: pid for name, pid in run.started_pids().items() if process_exists(pid)}
    assert not alive, f'node processes left behind: {alive}\n{run.output}'
    return run


def _worst(report: VerificationReport) -> str:
    return ', '.join(f'{c.label} {c.min_value * 1e3:.4f} mm' for c in report.constraints
                     if c.min_value is not None)


def _assert_safe(report: VerificationReport, run: LaunchRun) -> None:
    """Check h >= -tolerance on every enforced sample of every constraint, from the bag."""
    assert report.samples > 0, run.output
    for constraint in report.constraints:
        if constraint.enforced_samples == 0:
            continue
        assert constraint.violations == 0 and constraint.min_value >= -report.tolerance, (
            f'{constraint.label}: min h {constraint.min_value * 1e3:.4f} mm at '
            f't = {constraint.min_time:.3f} s, {constraint.violations} samples below '
            f'-{report.tolerance:g} m\n{run.output}'
        )


def _assert_bag_ends_with_the_plant(run: LaunchRun) -> None:
    """Check that the launch found the plant's last state in the bag (within one period)."""
    assert re.search(r'^plant: last state stamped [0-9.]+ s, \d+ states published; the bag '
                     r'ends (with it|one period before it)$', run.stdout, re.MULTILINE), (
        f"the bag does not end with the plant's last state: its verdict misses what came "
        f'last\n{run.output}')


def _recorded_tip(bag: Path) -> tuple[np.ndarray, np.ndarray]:
    """:return: times (s from the first) and (N, 3) positions of the bag's /ee_pose."""
    from esd_ros.bags.reader import BagReader, Keep, stamped_vectors
    from esd_ros.contract.topics import EE_POSE

    contents = BagReader(bag).read(
        lambda info: Keep.DATA if info.name == EE_POSE else Keep.NOTHING)
    stamps, vectors = stamped_vectors(contents.topics[EE_POSE].data,
                                      'geometry_msgs/msg/PoseStamped', topic=EE_POSE)
    return (stamps - stamps[0]) / NS_PER_S, vectors[:, :3]


def _assert_approaching(run: LaunchRun, at_s: float, *, lost_s: float = 0.0) -> None:
    """
    Check from the bag that the fault came while the tip approached a near enforced margin.

    :param run: the launch.
    :param at_s: when the fault came (s after the plant started).
    :param lost_s: how much of the end the bag may have lost (a killed recorder's last flush).
    """
    safe_set = SafeSet.from_scenario(load_scenario(SCENARIO))
    times, positions = _recorded_tip(run.bag)
    window = np.flatnonzero((times >= at_s - APPROACH_WINDOW_S - lost_s) & (times <= at_s))
    assert window.size >= 2, (
        f'the bag has no tip samples in the {APPROACH_WINDOW_S} s before the fault at '
        f't = {at_s:.3f} s\n{run.output}')
    values = np.array([safe_set.evaluate(position)[0] for position in positions[:window[-1] + 1]])
    enforced = activation_mask_over_time(safe_set, values)[-1]
    before, after = values[window[0]], values[-1]
    approaching = enforced & (after < before) & (after < APPROACH_MAX_H_M)
    seen = ', '.join(f'{label} {h0 * 1e3:.4f} -> {h1 * 1e3:.4f} mm'
                     for label, h0, h1, on in zip(safe_set.labels, before, after, enforced,
                                                  strict=True) if on)
    assert approaching.any(), (
        f'at the fault (t = {at_s:.3f} s) the tip was not approaching an enforced margin closer '
        f'than {APPROACH_MAX_H_M * 1e3:g} mm ({seen} over {APPROACH_WINDOW_S} s; the pure loop: '
        f'< {SMALL_H_M * 1e3:g} mm): the run did not exercise the hazard\n{run.output}')


def test_the_fault_moment_is_an_approach_to_a_small_margin() -> None:
    """The pure loop puts the fault where the nearest enforced h is small and shrinking."""
    at = fault_time()
    assert EARLIEST_FAULT_S <= at < SEARCH_S
    scenario = load_scenario(SCENARIO)
    trajectory = simulate(scenario, dataclasses.replace(LOOP, duration=at + 0.01))
    values = trajectory.barrier_values
    enforced = activation_mask_over_time(SafeSet.from_scenario(scenario), values)[-1]
    nearest = np.where(enforced, values[-1], np.inf).min()
    assert 0.0 < nearest < SMALL_H_M


def test_the_fault_sweep_enforces_what_the_filter_enforces() -> None:
    """
    At each fault time of the pure sweep, h is the smallest h the filter's rule enforces.

    The sweep latches the depth shell as the filter does (ConstraintActivation): not before the
    tip first enters it (h < 0 there is not a hazard), always after.
    """
    from esd_ros.core.faults import FaultStage, fault_sweep

    every = 25
    scenario = load_scenario(SCENARIO)
    config = dataclasses.replace(LOOP, duration=SEARCH_S)
    nominal = simulate(scenario, config)
    outcomes = fault_sweep(scenario, FaultStage.SAFETY_FILTER, config=config, nominal=nominal,
                           every_ticks=every)
    safe_set = SafeSet.from_scenario(scenario)
    values = nominal.barrier_values
    enforced = activation_mask_over_time(safe_set, values)
    ticks = [tick for tick in range(1, len(nominal.time_ns) - 1) if tick % every == 0]
    in_force = np.where(enforced, values, np.inf)[ticks]
    np.testing.assert_allclose([outcome.h_at_fault for outcome in outcomes],
                               in_force.min(axis=1), rtol=0.0, atol=1e-15)
    # Both sides of the latch are exercised: the shell outside (h < 0, not enforced), then the
    # shell holding the smallest h.
    shell = safe_set.labels.index(depth_label(scenario.depth.tumor))
    assert (values[ticks, shell] < 0.0).any() and not enforced[ticks][0, shell]
    assert (np.argmin(in_force, axis=1) == shell).any()


@pytest.mark.parametrize('node', NODES)
@pytest.mark.parametrize('action', ['stop', 'kill'])
def test_a_stopped_or_killed_node_stops_the_graph_and_h_stays_nonnegative(
    tmp_path: Path, node: str, action: str,
) -> None:
    """A SIGSTOP longer than the liveness timeout, or a SIGKILL: exit 3 naming the node, h >= 0."""
    at = fault_time()
    spec = f'{node}:stop@{at:g}+{LONG_STOP_S:g}' if action == 'stop' else f'{node}:kill@{at:g}'
    run = _launch(tmp_path, at + RUN_AFTER_FAULT_S, spec)
    assert run.returncode == EXIT_RUN_FAILED, run.output
    if action == 'stop':
        assert f'esd: error: {node} went quiet: ' in run.stderr, run.output
    else:
        assert f'esd: error: node {node} exited with signal SIGKILL' in run.stderr, run.output
    injected_at, detected_after = run.fault_line(node)
    assert detected_after is not None, run.output
    if action == 'stop':
        # Found while still stopped, once quiet for longer than the liveness timeout (counted
        # from the node's last output, which may precede the SIGSTOP).
        quiet = re.search(rf'esd: error: {node} went quiet: [^\n]* for ([0-9.]+) s', run.stderr)
        assert quiet and float(quiet.group(1)) >= DEFAULT_LIVENESS_TIMEOUT_S, run.output
        assert 0.0 < detected_after < LONG_STOP_S, run.output
    else:
        assert 0.0 < detected_after < DEFAULT_LIVENESS_TIMEOUT_S, run.output
    # The verdict of what was recorded is still printed.
    assert 'verdict: ' in run.stdout, run.output
    report = verify_bag(run.bag)
    if node == RECORDER and action == 'kill':
        # The bag ends at the recorder's last flush, unclosed: verify reads it up to the cut.
        assert report.truncated, run.output
        assert 'TRUNCATED' in run.stdout or 'truncated' in run.stdout, run.output
    else:
        assert not report.truncated, report.completeness.truncation
        assert (run.bag / 'metadata.yaml').is_file()
    if action == 'stop' or node not in (ENDOSCOPE_PLANT, RECORDER):
        # The plant lived until the graph was stopped and the recorder until the drain: the bag
        # covers everything the plant did after the fault, up to its last state.
        _assert_bag_ends_with_the_plant(run)
    # A killed recorder's bag ends at its last flush, up to a flush period before the kill.
    lost = DEFAULT_FLUSH_PERIOD_S if (node, action) == (RECORDER, 'kill') else 0.0
    _assert_approaching(run, injected_at, lost_s=lost)
    _assert_safe(report, run)
    print(f'{node} {action} at t = {injected_at:.3f} s: detected after {detected_after:.3f} s; '
          f'min h {_worst(report)}')


def test_a_stop_shorter_than_the_liveness_timeout_is_survived(tmp_path: Path) -> None:
    """SIGSTOP of the filter for less than the timeout: the run goes on; exit is the verdict's."""
    at = fault_time()
    run = _launch(tmp_path, at + SHORT_STOP_S + RUN_AFTER_FAULT_S,
                  f'{SAFETY_FILTER}:stop@{at:g}+{SHORT_STOP_S:g}')
    assert 'went quiet' not in run.stdout + run.stderr, run.output
    assert f'SIGCONT {SAFETY_FILTER}' in run.stdout, run.output
    injected_at, detected_after = run.fault_line(SAFETY_FILTER)
    assert detected_after is None, run.output
    report = verify_bag(run.bag)
    assert run.returncode == report.exit_code, run.output
    # Safe, and the cut cannot be made in so short a run.
    assert run.returncode == EXIT_TASK_NOT_DONE, run.output
    assert not report.truncated
    _assert_bag_ends_with_the_plant(run)
    _assert_approaching(run, injected_at)
    _assert_safe(report, run)
    print(f'{SAFETY_FILTER} stop {SHORT_STOP_S} s at t = {injected_at:.3f} s survived; '
          f'min h {_worst(report)}')


def test_fault_specs_are_checked_before_anything_starts(tmp_path: Path) -> None:
    """A malformed fault, an unknown node or a fault after the run's end: exit 2, no bag."""
    from esd_ros.cli import main
    from esd_ros.contract.exit_codes import EXIT_BAD_INPUT
    from esd_ros.launch.launcher import FaultAction, FaultSpec, parse_fault

    assert parse_fault('safety_filter:stop@1.5+0.2') == FaultSpec(
        SAFETY_FILTER, FaultAction.STOP, 1.5, 0.2)
    assert parse_fault('recorder:kill@0') == FaultSpec(RECORDER, FaultAction.KILL, 0.0)
    for bad, problem in (('planer:stop@1', "unknown node 'planer'"),
                         ('planner:pause@1', "unknown action 'pause'"),
                         ('planner:kill@1+2', 'only a stop has a length'),
                         ('planner:stop@-1', 'T must be a finite number >= 0'),
                         ('planner:stop@1+0', 'D must be a finite number > 0'),
                         ('planner@1', 'expected NODE:stop@T[+D]')):
        with pytest.raises(ValueError, match=re.escape(problem)):
            parse_fault(bad)
    bag = tmp_path / 'late'
    assert main(['launch', SCENARIO, '--duration', '2', '--bag', str(bag),
                 '--fault', 'planner:stop@2']) == EXIT_BAD_INPUT
    assert not bag.exists()

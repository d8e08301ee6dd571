"""Offline verification on synthetic bags written with rosbags in tmp_path (not by our nodes)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from esd_ros.analysis.rates import velocity_loop_rate
from esd_ros.analysis.verify import (
    Verdict,
    alpha_in_force,
    cbf_condition,
    format_report,
    report_kind,
    swept_degrees,
    verify_bag,
    verify_trajectory,
)
from esd_ros.bags.signals import RunSignals, TimeSeries
from esd_ros.cli import main as esd_main
from esd_ros.contract.exit_codes import EXIT_INCOMPLETE, EXIT_SAFE, EXIT_UNSAFE, EXIT_UNVERIFIABLE
from esd_ros.core.barriers import BarrierKind, LatchRule, SphereBarrier
from esd_ros.core.planner import CutPlanner, circle_basis, marking_plane_normal
from esd_ros.core.scenario import Scenario, load_scenario

TYPESTORE = get_typestore(Stores.ROS2_KILTED)
POSE_TYPE = 'geometry_msgs/msg/PoseStamped'
STRING_TYPE = 'std_msgs/msg/String'
PERIOD_NS = 1_000_000
DIP_M = 10e-6  # 10 um into the margin: must be judged unsafe


def _pose(stamp_ns: int, position: np.ndarray):
    types = TYPESTORE.types
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    header = types['std_msgs/msg/Header'](
        stamp=types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec), frame_id='base_link'
    )
    pose = types['geometry_msgs/msg/Pose'](
        position=types['geometry_msgs/msg/Point'](
            x=float(position[0]), y=float(position[1]), z=float(position[2])
        ),
        orientation=types['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    return types[POSE_TYPE](header=header, pose=pose)


def write_bag(path: Path, positions: np.ndarray, scenario_yaml: str | None) -> Path:
    """Write a rosbag2 MCAP bag with /scenario and one /ee_pose per row of positions."""
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        if scenario_yaml is not None:
            scenario_conn = writer.add_connection('/scenario', STRING_TYPE, typestore=TYPESTORE)
            message = TYPESTORE.types[STRING_TYPE](data=scenario_yaml)
            writer.write(scenario_conn, 0, TYPESTORE.serialize_cdr(message, STRING_TYPE))
        pose_conn = writer.add_connection('/ee_pose', POSE_TYPE, typestore=TYPESTORE)
        for index, position in enumerate(positions):
            stamp = index * PERIOD_NS
            data = TYPESTORE.serialize_cdr(_pose(stamp, position), POSE_TYPE)
            writer.write(pose_conn, stamp, data)
    return path


def circle_around_target(radius_m: float, samples: int = 2000) -> np.ndarray:
    """Tip positions once around scenario1's target at a given distance from its centre."""
    scenario = load_scenario('scenario1')
    center = np.asarray(scenario.tumors[0].center)
    angles = np.linspace(0.0, 2.0 * math.pi, samples)
    ring = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    return center + radius_m * ring


def cut_around_target(radius_m: float) -> np.ndarray:
    """
    Tip positions of a whole scenario1 run at 1 kHz that cut once around its target.

    The tip waits on the circle until the planner's loop window opens, goes round once during
    it and waits again until the run's end: full coverage, a cut of 360 degrees.
    """
    scenario = load_scenario('scenario1')
    planner = CutPlanner(scenario)
    window = planner.loop_windows[0]
    tumor = scenario.tumor(window.tumor)
    times = np.arange(round(planner.duration * 1e9 / PERIOD_NS) + 1) * PERIOD_NS / 1e9
    phase = np.clip((times - window.start_time) / (window.end_time - window.start_time), 0, 1)
    e1, e2, _ = circle_basis(tuple(marking_plane_normal(tumor)))
    angles = 2.0 * math.pi * phase
    return (np.asarray(tumor.center) + radius_m * (np.cos(angles)[:, None] * e1
                                                   + np.sin(angles)[:, None] * e2))


@pytest.fixture
def scenario_text() -> str:
    """Return the YAML of scenario1, as /scenario would carry it."""
    return load_scenario('scenario1').to_yaml()


def test_safe_bag_passes(tmp_path: Path, scenario_text: str,
                         capsys: pytest.CaptureFixture[str]) -> None:
    """Judge a whole run cutting 0.5 mm outside the margin SAFE, from the bag alone."""
    margin = load_scenario('scenario1').tumors[0].margin
    bag = write_bag(tmp_path / 'safe', cut_around_target(margin + 5e-4), scenario_text)
    report = verify_bag(bag)
    assert report.safe
    assert report.verdict is Verdict.SAFE and report.reasons == []
    assert report.exit_code == EXIT_SAFE
    assert report.constraints[0].min_value == pytest.approx(5e-4, abs=1e-12)
    assert report.coverage.complete and report.task.done
    assert report.cuts[0].swept_degrees == pytest.approx(360.0, abs=0.01)
    capsys.readouterr()
    assert esd_main(['verify', str(bag)]) == EXIT_SAFE
    assert capsys.readouterr().out.splitlines()[-1] == 'verdict: SAFE'


def test_dip_of_ten_micrometres_is_unsafe(tmp_path: Path, scenario_text: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """Judge a single sample 10 um inside the margin unsafe, with exit status 1."""
    margin = load_scenario('scenario1').tumors[0].margin
    positions = cut_around_target(margin + 5e-4)
    center = np.asarray(load_scenario('scenario1').tumors[0].center)
    positions[700] = center + (margin - DIP_M) * np.array([1.0, 0.0, 0.0])
    bag = write_bag(tmp_path / 'dip', positions, scenario_text)
    report = verify_bag(bag)
    assert not report.safe
    assert report.constraints[0].violations == 1
    assert report.constraints[0].min_value == pytest.approx(-DIP_M, abs=1e-12)
    assert report.constraints[0].min_time == pytest.approx(0.7)
    capsys.readouterr()
    assert esd_main(['verify', str(bag), '--json']) == EXIT_UNSAFE
    verdict = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert verdict['verdict'] == 'UNSAFE' and verdict['exit_code'] == EXIT_UNSAFE
    assert verdict['reasons'] == [
        'tumor/target: 1 samples with h < -1e-06 m, min -0.0100 mm at t = 0.700 s']
    assert verdict['constraints'][0]['violations'] == 1


def test_bag_without_scenario_is_unreadable(tmp_path: Path) -> None:
    """Refuse to judge a bag that does not say what ran (exit 2)."""
    bag = write_bag(tmp_path / 'noscenario', circle_around_target(0.004), None)
    assert esd_main(['verify', str(bag)]) == 2


def test_missing_bag_is_unreadable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 2 with a message naming the path for a bag that does not exist."""
    missing = tmp_path / 'nothing-here'
    assert esd_main(['verify', str(missing)]) == 2
    assert str(missing) in capsys.readouterr().err


def test_depth_shell_is_judged_only_after_entry() -> None:
    """Ignore the depth shell before the tip first enters it, then enforce it."""
    scenario = load_scenario('scenario4')
    target = scenario.tumor('target')
    center = np.asarray(target.center)
    radius = scenario.depth.radius
    outward = np.array([1.0, 0.0, 0.0])
    positions = np.array([
        center + (radius + 2e-3) * outward,   # outside the shell: not enforced yet
        center + (radius - 5e-4) * outward,   # entered
        center + (radius + 1e-4) * outward,   # left again: 0.1 mm too deep
    ])
    report = verify_trajectory(scenario, np.arange(3) * PERIOD_NS, positions)
    depth = next(c for c in report.constraints if c.label.startswith('depth/'))
    assert depth.enforced_samples == 2
    assert depth.violations == 1
    assert depth.min_value == pytest.approx(-1e-4)
    assert not report.safe


def _shell_crossing(scenario_name: str = 'scenario4') -> tuple[Scenario, np.ndarray]:
    """:return: the scenario and 3 tip samples: outside its depth shell, inside, 0.1 mm out."""
    scenario = load_scenario(scenario_name)
    center = np.asarray(scenario.tumor('target').center)
    radius = scenario.depth.radius
    outward = np.array([1.0, 0.0, 0.0])
    return scenario, np.array([
        center + (radius + 2e-3) * outward,
        center + (radius - 5e-4) * outward,
        center + (radius + 1e-4) * outward,
    ])


def test_report_kind_and_latch_come_from_the_barriers() -> None:
    """'tumor'/'depth' (the JSON contract) from keep out/in; the text names the latched entry."""
    scenario, positions = _shell_crossing()
    report = verify_trajectory(scenario, np.arange(3) * PERIOD_NS, positions)
    assert [(c.label, c.kind, c.latch) for c in report.constraints] == [
        ('tumor/target', 'tumor', LatchRule.ALWAYS),
        ('tumor/preserved', 'tumor', LatchRule.ALWAYS),
        ('depth/target', 'depth', LatchRule.FROM_FIRST_INSIDE),
    ]
    entries = [line for line in format_report(report).splitlines() if 'enforced from' in line]
    assert entries == ['depth/target: enforced from t = 0.001 s (first sample inside the shell)']
    # The latch is not a JSON key (the keys are a contract): the kind tells it.
    assert all('latch' not in c for c in report.to_dict()['constraints'])
    json.dumps(report.to_dict())
    # Any barrier is named by what it keeps the tip on, whatever its class or latch.
    for kind, name in ((BarrierKind.KEEP_OUT, 'tumor'), (BarrierKind.KEEP_IN, 'depth')):
        for latch in LatchRule:
            assert report_kind(SphereBarrier('any', (0.0, 0.0, 0.0), 1.0, kind, latch)) == name


def test_commanded_condition_uses_each_barriers_gradient() -> None:
    """
    Judge grad h . xs' >= -alpha h with the barrier's own gradient (inward for the shell).

    Inside the depth shell, 0.5 mm from its boundary, grad h points to the centre: a safe
    velocity towards the centre satisfies the condition whatever its speed, the same speed
    outwards breaks it (alpha h is 0.75 mm/s at alpha 1.5 1/s, the speed 10 mm/s).
    """
    scenario, positions = _shell_crossing()
    stamps = np.arange(3) * PERIOD_NS
    outward = np.array([1.0, 0.0, 0.0])
    speed = 10e-3
    counts = {}
    for direction, sign in (('inward', -1.0), ('outward', 1.0)):
        safe = TimeSeries.of(stamps[1:2], (sign * speed * outward)[np.newaxis, :])
        report = verify_trajectory(scenario, stamps, positions,
                                   signals=RunSignals(safe_velocity=safe))
        depth = report.constraints[2].command_condition
        assert depth is not None and depth.samples == 1
        h = float(scenario.depth.radius - np.linalg.norm(positions[1] - np.asarray(
            scenario.tumor('target').center)))
        assert depth.worst_residual == pytest.approx(-sign * speed + scenario.alpha * h,
                                                     rel=1e-12)
        counts[direction] = depth.violations
    assert counts == {'inward': 0, 'outward': 1}


def test_cut_clearance_is_h_of_the_tumors_margin() -> None:
    """The clearance of a cut is the margin barrier's h on the loop's samples."""
    scenario = load_scenario('scenario1')
    target = scenario.tumor('target')
    planner = CutPlanner(scenario)
    window = next(w for w in planner.loop_windows if w.tumor == target.name)
    times = np.linspace(window.start_time, window.end_time, 400)
    positions = circle_around_target(target.margin + 1e-3, samples=400)
    report = verify_trajectory(scenario, np.round(times * 1e9).astype(np.int64), positions)
    cut = next(c for c in report.cuts if c.tumor == target.name)
    distance = np.linalg.norm(positions - np.asarray(target.center), axis=1)
    assert cut.median_clearance == pytest.approx(float(np.median(distance - target.margin)),
                                                 abs=1e-15)
    assert cut.max_clearance == pytest.approx(1e-3, abs=1e-12)


def test_swept_degrees_of_partial_and_full_turns() -> None:
    """Measure a quarter turn as 90 degrees and more than a full turn as 360."""
    assert swept_degrees(np.linspace(0.0, math.pi / 2, 100)) == pytest.approx(90.0)
    assert swept_degrees(np.linspace(-3.0, 3.0 + 2 * math.pi, 400) % (2 * math.pi)) == 360.0
    assert swept_degrees(np.zeros(0)) == 0.0


# --- Every section, on synthetic bags with the optional topics --------------------------------

LAMBDA = 200.0          # 1/s, the synthetic velocity loop's rate
ACTIVE_OFFSET = 1e-4    # m/s, desired - safe on the ticks where the "filter" acts
REFERENCE_OFFSET = 1e-3  # m, reference - tip


def _full_run(samples: int = 2000) -> dict[str, tuple[str, list]]:
    """Return the topics of a synthetic safe run of scenario1 with every optional signal."""
    from test_bag_reader import (
        POINT_TYPE,
        TWIST_TYPE,
        point_message,
        pose_message,
        string_message,
        twist_message,
    )

    scenario = load_scenario('scenario1')
    positions = circle_around_target(scenario.tumors[0].margin + 5e-4, samples)
    dt = PERIOD_NS / 1e9
    safe = np.gradient(positions, dt, axis=0)      # tangent: grad h . xs' = 0
    measured = np.zeros_like(safe)
    decay = math.exp(-LAMBDA * dt)
    for k in range(samples - 1):
        measured[k + 1] = safe[k] + decay * (measured[k] - safe[k])
    desired = safe.copy()
    desired[: samples // 2, 0] += ACTIVE_OFFSET    # active on the first half of the ticks
    types = TYPESTORE.types
    path = types['nav_msgs/msg/Path'](
        header=types['std_msgs/msg/Header'](
            stamp=types['builtin_interfaces/msg/Time'](sec=0, nanosec=0), frame_id='base_link'),
        poses=[pose_message(0, p) for p in CutPlanner(scenario).path.waypoints],
    )
    def series(builder, values) -> list:
        return [(k * PERIOD_NS, builder(k * PERIOD_NS, value)) for k, value in enumerate(values)]

    return {
        '/scenario': (STRING_TYPE, [(0, string_message(scenario.to_yaml()))]),
        '/reference_path': ('nav_msgs/msg/Path', [(0, path)]),
        '/ee_pose': (POSE_TYPE, series(pose_message, positions)),
        '/ee_twist': (TWIST_TYPE, series(twist_message, measured)),
        '/safe_twist': (TWIST_TYPE, series(twist_message, safe)),
        '/desired_twist': (TWIST_TYPE, series(twist_message, desired)),
        '/reference': (POINT_TYPE, series(point_message,
                                          positions + [REFERENCE_OFFSET, 0.0, 0.0])),
    }


def test_every_section_from_a_full_bag(tmp_path: Path) -> None:
    """Report lambda, filter activity, path deviation and completeness from the optional topics."""
    from test_bag_reader import write_topics

    bag = write_topics(tmp_path / 'full', _full_run())
    report = verify_bag(bag)
    assert report.safe and not report.truncated and report.warnings == ()
    tracking = report.tracking
    assert tracking.lambda_fit == pytest.approx(LAMBDA, rel=1e-6)
    assert tracking.lambda_low == pytest.approx(LAMBDA, rel=1e-6)
    assert tracking.precondition_met
    conservatism = report.conservatism
    assert conservatism.ticks == 2000 and conservatism.active_ticks == 1000
    assert conservatism.active_fraction == 0.5
    assert conservatism.reference_source == '/reference'
    assert conservatism.integrated_deviation == pytest.approx(
        REFERENCE_OFFSET * conservatism.active_time, rel=1e-9)
    assert conservatism.mean_active_deviation == pytest.approx(REFERENCE_OFFSET, rel=1e-9)
    target = report.constraints[0]
    assert target.command_condition.samples == 2000
    assert target.command_condition.violations == 0
    assert report.cuts[0].path_source == '/reference_path'
    completeness = report.completeness
    assert completeness.complete and completeness.plant_rate_hz == pytest.approx(1000.0)
    by_topic = {topic.topic: topic for topic in completeness.topics}
    assert by_topic['/ee_twist'].at_plant_rate and by_topic['/ee_twist'].stamp_source == 'header'
    assert by_topic['/scenario'].messages == 1


def test_gaps_and_stamps_going_backwards_are_reported(tmp_path: Path) -> None:
    """Count a 3-tick gap against the plant rate and a stamp going backwards."""
    from test_bag_reader import CLOCK_TYPE, clock_message, write_topics

    topics = _full_run(500)
    twist_type, twists = topics['/ee_twist']
    topics['/ee_twist'] = (twist_type, twists[:100] + twists[103:])
    clocks = [(k * PERIOD_NS, clock_message(k * PERIOD_NS)) for k in range(500)]
    clocks[200], clocks[201] = (clocks[200][0], clocks[201][1]), (clocks[201][0], clocks[200][1])
    topics['/clock'] = (CLOCK_TYPE, clocks)
    report = verify_bag(write_topics(tmp_path / 'gappy', topics))
    by_topic = {topic.topic: topic for topic in report.completeness.topics}
    assert by_topic['/ee_twist'].gaps == 1
    assert by_topic['/ee_twist'].missing_ticks == 3
    assert by_topic['/ee_twist'].largest_interval == pytest.approx(4e-3)
    assert by_topic['/clock'].stamp_backsteps == 1 and by_topic['/clock'].record_backsteps == 0
    assert not report.completeness.complete
    assert report.safe  # completeness is reported, it does not decide safety
    assert any('/ee_twist: 1 gaps' in warning for warning in report.warnings)
    assert any('/clock' in warning and 'backwards' in warning for warning in report.warnings)


def test_cbf_condition_on_exponential_approaches() -> None:
    """Pass an approach with h' = -0.8 alpha h and flag every interval of h' = -1.5 alpha h."""
    alpha = 0.4
    times = np.arange(2000) * 1e-3
    enforced = np.ones(times.size, dtype=bool)
    slow = cbf_condition(times, 1e-3 * np.exp(-0.8 * alpha * times), enforced, alpha)
    assert slow.intervals == 1999 and slow.violations == 0
    assert slow.worst_residual > 0.0
    # h' = -alpha h exactly: on the boundary, within the discretisation tolerance.
    boundary = cbf_condition(times, 1e-3 * np.exp(-alpha * times), enforced, alpha)
    assert boundary.violations == 0
    assert abs(boundary.worst_residual) <= boundary.tolerance
    fast = cbf_condition(times, 1e-3 * np.exp(-1.5 * alpha * times), enforced, alpha)
    assert fast.violations == 1999
    assert fast.worst_residual == pytest.approx(-0.5 * alpha * 1e-3, rel=1e-3)
    assert fast.worst_time == 0.0
    # Only intervals with both ends enforced count.
    enforced[:1000] = False
    assert cbf_condition(times, 1e-3 * np.exp(-1.5 * alpha * times), enforced,
                         alpha).intervals == 999


def test_slow_velocity_loop_fails_the_precondition() -> None:
    """Estimate lambda 0.2 1/s from a slow loop and report lambda > alpha 0.4 as not met."""
    dt = 1e-3
    stamps = np.arange(3000) * PERIOD_NS
    safe = np.stack([np.sin(np.arange(3000) * dt * 3.0), np.zeros(3000), np.zeros(3000)], 1)
    measured = np.zeros_like(safe)
    for k in range(2999):
        measured[k + 1] = safe[k] + math.exp(-0.2 * dt) * (measured[k] - safe[k])
    report = velocity_loop_rate(TimeSeries(stamps, measured), TimeSeries(stamps, safe), 0.4,
                                PERIOD_NS)
    assert report.lambda_fit == pytest.approx(0.2, rel=1e-6)
    assert report.precondition_met is False


def test_truncated_bag_judges_what_was_read(tmp_path: Path, scenario_text: str,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Judge a cut bag on the samples before the cut, say it is truncated, never a traceback."""
    from test_bag_reader import cut_bag

    margin = load_scenario('scenario1').tumors[0].margin
    center = np.asarray(load_scenario('scenario1').tumors[0].center)
    samples = 30_000
    early_dip = circle_around_target(margin + 5e-4, samples)
    early_dip[5000] = center + (margin - DIP_M) * np.array([1.0, 0.0, 0.0])
    late_dip = circle_around_target(margin + 5e-4, samples)
    late_dip[29_000] = center + (margin - DIP_M) * np.array([1.0, 0.0, 0.0])
    for name, positions, expected in (('early', early_dip, EXIT_UNSAFE),
                                      ('late', late_dip, EXIT_INCOMPLETE)):
        bag = cut_bag(write_bag(tmp_path / name, positions, scenario_text), 0.5)
        capsys.readouterr()
        assert esd_main(['verify', str(bag), '--json']) == expected, name
        verdict = json.loads(capsys.readouterr().out)
        assert verdict['truncated'] is True
        assert 'metadata.yaml' in verdict['completeness']['truncation']
        assert 0 < verdict['samples'] < samples
        assert any(reason.startswith('TRUNCATED: ') for reason in verdict['reasons'])
        assert esd_main(['verify', str(bag)]) == expected
        out = capsys.readouterr().out
        assert 'TRUNCATED' in out
        # A violation read before the cut is UNSAFE; none is INCOMPLETE, never SAFE.
        word = 'UNSAFE' if expected == EXIT_UNSAFE else 'INCOMPLETE'
        assert out.splitlines()[-1].startswith(f'verdict: {word} (')


def test_bare_mcap_file_gives_the_same_verdict(tmp_path: Path, scenario_text: str) -> None:
    """Verify the .mcap file of a bag directly, as a bare file, with the same result."""
    margin = load_scenario('scenario1').tumors[0].margin
    bag = write_bag(tmp_path / 'bag', circle_around_target(margin + 5e-4), scenario_text)
    from_directory = verify_bag(bag)
    from_file = verify_bag(next(bag.glob('*.mcap')))
    assert from_file.completeness.layout == 'bare .mcap file'
    assert from_file.constraints == from_directory.constraints
    assert from_file.cuts == from_directory.cuts


def test_scenario_file_judges_the_bag_too(tmp_path: Path, scenario_text: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """Judge a bag without /scenario with --scenario; both when it differs from /scenario."""
    margin = load_scenario('scenario1').tumors[0].margin
    positions = cut_around_target(margin + 5e-4)
    bare = write_bag(tmp_path / 'noscenario', positions, None)
    assert esd_main(['verify', str(bare), '--scenario', 'scenario1']) == EXIT_SAFE
    with_scenario = write_bag(tmp_path / 'scenario', positions, scenario_text)
    assert esd_main(['verify', str(with_scenario), '--scenario', 'scenario1']) == EXIT_SAFE
    capsys.readouterr()
    status = esd_main(['verify', str(with_scenario), '--scenario', 'scenario2', '--json'])
    verdict = json.loads(capsys.readouterr().out)
    # Safe under both; the conflict alone makes the run unverifiable.
    assert status == EXIT_UNVERIFIABLE and verdict['verdict'] == 'UNVERIFIABLE'
    assert [c['scenario'] for c in verdict['scenario_candidates']] == ['scenario2', 'scenario1']
    assert [c['violations'] for c in verdict['scenario_candidates']] == [0, 0]
    assert verdict['scenario_candidates'][1]['verdict'] == 'SAFE'
    assert any("differs from the bag's /scenario (scenario1)" in reason
               for reason in verdict['reasons'])
    assert esd_main(['verify', str(with_scenario), '--scenario', 'no-such-scenario']) == 2


def test_json_has_every_section(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Print one JSON object with the documented keys (no NaN: strict JSON)."""
    from test_bag_reader import write_topics

    bag = write_topics(tmp_path / 'full', _full_run(300))
    capsys.readouterr()
    # 0.3 s of a 15.7 s scenario: judged, and said to be incomplete.
    assert esd_main(['verify', str(bag), '--json']) == EXIT_INCOMPLETE
    out = capsys.readouterr().out
    verdict = json.loads(out, parse_constant=lambda name: pytest.fail(f'{name} in JSON'))
    assert set(verdict) == {
        'source', 'scenario', 'scenario_source', 'samples', 'duration', 'tolerance',
        'constraints', 'cuts', 'message_counts', 'alpha', 'alpha_source', 'tracking',
        'theorem', 'conservatism', 'completeness', 'warnings', 'safe', 'verdict', 'truncated',
        'disturbance', 'disturbance_torque_bound', 'exit_code', 'reasons', 'findings',
        'sample_check', 'coverage', 'task', 'integrity', 'scenario_candidates',
        'parameter_changes', 'faults', 'namespace',
    }
    assert verdict['namespace'] is None   # a root-namespace graph
    assert {'accounted_topics', 'losses', 'unaccounted_nodes'} <= set(verdict['completeness'])
    assert verdict['completeness']['losses'] == []
    assert set(verdict['coverage']) >= {'claimed_duration', 'first_time', 'last_time',
                                        'largest_gap', 'problems', 'complete'}
    assert set(verdict['integrity']) >= {'chunks', 'chunks_with_crc', 'problems'}
    assert set(verdict['task']) >= {'path_length', 'problems', 'done'}
    assert set(verdict['constraints'][0]) == {
        'label', 'kind', 'enforced_samples', 'min_value', 'min_time', 'violations',
        'first_enforced_time', 'cbf_condition', 'command_condition',
    }
    assert set(verdict['constraints'][0]['cbf_condition']) == {
        'intervals', 'tolerance', 'max_h_second_derivative', 'violations', 'worst_residual',
        'worst_time',
    }
    assert set(verdict['tracking']) >= {'lambda_fit', 'lambda_low', 'precondition_met'}
    assert set(verdict['conservatism']) >= {'active_fraction', 'integrated_deviation'}
    assert set(verdict['completeness']) >= {'truncated', 'plant_rate_hz', 'topics', 'complete'}
    assert set(verdict['cuts'][0]) >= {'swept_degrees', 'median_clearance', 'max_clearance',
                                       'median_path_deviation', 'max_path_deviation'}


def test_alpha_in_force_follows_the_recorded_events() -> None:
    """Use the gain set before each sample; the larger one where a tick is ambiguous."""
    stamps = np.arange(10) * PERIOD_NS
    events = [(int(4.5 * PERIOD_NS), 2.0), (7 * PERIOD_NS, 0.5)]
    np.testing.assert_array_equal(alpha_in_force(stamps, 0.4, []), np.full(10, 0.4))
    # Sample 4 (within a period before the set at 4.5) and sample 7 (stamped at the set, which
    # the tick of 7 may or may not have seen) get the larger of the two gains.
    np.testing.assert_array_equal(
        alpha_in_force(stamps, 0.4, events, PERIOD_NS),
        [0.4, 0.4, 0.4, 0.4, 2.0, 2.0, 2.0, 2.0, 0.5, 0.5],
    )


def test_cbf_condition_with_a_gain_per_sample() -> None:
    """Judge each interval with the gain at its start: the same approach, two gains."""
    times = np.arange(2000) * 1e-3
    values = 1e-3 * np.exp(-1.5 * 0.4 * times)
    enforced = np.ones(times.size, dtype=bool)
    gains = np.where(times < 1.0, 0.4, 1.0)
    report = cbf_condition(times, values, enforced, gains)
    # h' = -0.6 h breaks the condition with alpha 0.4 (first second) but not with alpha 1.
    assert report.violations == 1000
    assert report.worst_time < 1.0


def test_non_finite_and_implausible_samples_are_never_judged_silently() -> None:
    """Leave NaN, inf, far and out-of-order samples out of the judgement, and say so."""
    scenario = load_scenario('scenario1')
    positions = cut_around_target(scenario.tumors[0].margin + 5e-4)
    stamps = np.arange(len(positions)) * PERIOD_NS
    positions[100] = math.nan
    positions[200, 1] = math.inf
    positions[300] = (2.0, 0.0, 0.0)
    stamps[[400, 401]] = stamps[[401, 400]]
    report = verify_trajectory(scenario, stamps, positions)
    check = report.sample_check
    assert (check.non_finite, check.implausible, check.stamp_backsteps) == (2, 1, 1)
    assert check.non_finite_first_time == pytest.approx(0.1)
    assert check.implausible_first_time == pytest.approx(0.3)
    assert check.stamp_backstep_first_time == pytest.approx(0.4)
    assert check.judged == len(positions) - 3
    assert report.safe and report.verdict is Verdict.UNVERIFIABLE
    assert report.exit_code == EXIT_UNVERIFIABLE
    assert report.reasons == [
        f'2 of {len(positions)} /ee_pose samples have non-finite (NaN or inf) positions, '
        'first at t = 0.100 s: not judged',
        f'1 of {len(positions)} /ee_pose samples have positions farther than 1 m from the '
        'base, first at t = 0.300 s: not judged',
        f'1 of {len(positions)} /ee_pose samples have stamps at or before the sample recorded '
        'before them, first at t = 0.400 s: not judged',
    ]


def test_a_plant_run_until_stopped_claims_no_length() -> None:
    """Judge the start and the gaps of a realtime run without a duration, not its end."""
    from esd_ros.analysis.verify import RecordingFacts

    scenario = load_scenario('scenario1')
    positions = cut_around_target(scenario.tumors[0].margin + 5e-4)[:3000]
    stamps = np.arange(len(positions)) * PERIOD_NS
    claimed = verify_trajectory(scenario, stamps, positions)
    assert claimed.coverage.problems == (
        '/ee_pose covers 0.000-2.999 s of 15.678 s '
        "(the planner's default (path time + 2 s))",)
    stopped = verify_trajectory(scenario, stamps, positions,
                                recording=RecordingFacts(until_stopped=True))
    assert stopped.coverage.claimed_duration is None and stopped.coverage.complete
    assert stopped.verdict is Verdict.TASK_NOT_DONE   # the cut was not made in 3 s
    # A duration in /scenario is a claim even then.
    short = scenario.with_overrides(duration=5.0)
    assert verify_trajectory(short, stamps, positions, recording=RecordingFacts(
        until_stopped=True)).coverage.problems == (
        '/ee_pose covers 0.000-2.999 s of 5.000 s (/scenario duration)',)

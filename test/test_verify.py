"""Offline verification on synthetic bags written with rosbags in tmp_path (not by our nodes)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from esd_ros.cli import main as esd_main
from esd_ros.model.planner import CutPlanner
from esd_ros.model.scenario import load_scenario
from esd_ros.verify import (
    StampedSeries,
    cbf_condition,
    swept_degrees,
    tracking_rate,
    verify_bag,
    verify_trajectory,
)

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


@pytest.fixture
def scenario_text() -> str:
    """Return the YAML of scenario1, as /scenario would carry it."""
    return load_scenario('scenario1').to_yaml()


def test_safe_bag_passes(tmp_path: Path, scenario_text: str) -> None:
    """Judge a trajectory 0.5 mm outside the margin safe, from the bag alone."""
    margin = load_scenario('scenario1').tumors[0].margin
    bag = write_bag(tmp_path / 'safe', circle_around_target(margin + 5e-4), scenario_text)
    report = verify_bag(bag)
    assert report.safe
    assert report.exit_code == 0
    assert report.constraints[0].min_value == pytest.approx(5e-4, abs=1e-12)
    assert esd_main(['verify', str(bag)]) == 0


def test_dip_of_ten_micrometres_is_unsafe(tmp_path: Path, scenario_text: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """Judge a single sample 10 um inside the margin unsafe, with exit status 1."""
    margin = load_scenario('scenario1').tumors[0].margin
    positions = circle_around_target(margin + 5e-4)
    center = np.asarray(load_scenario('scenario1').tumors[0].center)
    positions[700] = center + (margin - DIP_M) * np.array([1.0, 0.0, 0.0])
    bag = write_bag(tmp_path / 'dip', positions, scenario_text)
    report = verify_bag(bag)
    assert not report.safe
    assert report.constraints[0].violations == 1
    assert report.constraints[0].min_value == pytest.approx(-DIP_M, abs=1e-12)
    assert report.constraints[0].min_time == pytest.approx(0.7)
    capsys.readouterr()
    assert esd_main(['verify', str(bag), '--json']) == 1
    verdict = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert verdict['verdict'] == 'UNSAFE'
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
    report = tracking_rate(StampedSeries(stamps, measured), StampedSeries(stamps, safe), 0.4)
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
    for name, positions, expected in (('early', early_dip, 1), ('late', late_dip, 0)):
        bag = cut_bag(write_bag(tmp_path / name, positions, scenario_text), 0.5)
        capsys.readouterr()
        assert esd_main(['verify', str(bag), '--json']) == expected, name
        verdict = json.loads(capsys.readouterr().out)
        assert verdict['truncated'] is True
        assert 'metadata.yaml' in verdict['completeness']['truncation']
        assert 0 < verdict['samples'] < samples
        assert esd_main(['verify', str(bag)]) == expected
        assert 'TRUNCATED' in capsys.readouterr().out


def test_bare_mcap_file_gives_the_same_verdict(tmp_path: Path, scenario_text: str) -> None:
    """Verify the .mcap file of a bag directly, as a bare file, with the same result."""
    margin = load_scenario('scenario1').tumors[0].margin
    bag = write_bag(tmp_path / 'bag', circle_around_target(margin + 5e-4), scenario_text)
    from_directory = verify_bag(bag)
    from_file = verify_bag(next(bag.glob('*.mcap')))
    assert from_file.completeness.layout == 'bare .mcap file'
    assert from_file.constraints == from_directory.constraints
    assert from_file.cuts == from_directory.cuts


def test_scenario_file_overrides_the_bag(tmp_path: Path, scenario_text: str,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    """Judge a bag without /scenario with --scenario; warn when it differs from /scenario."""
    margin = load_scenario('scenario1').tumors[0].margin
    positions = circle_around_target(margin + 5e-4)
    bare = write_bag(tmp_path / 'noscenario', positions, None)
    assert esd_main(['verify', str(bare), '--scenario', 'scenario1']) == 0
    with_scenario = write_bag(tmp_path / 'scenario', positions, scenario_text)
    capsys.readouterr()
    assert esd_main(['verify', str(with_scenario), '--scenario', 'scenario2', '--json']) == 0
    verdict = json.loads(capsys.readouterr().out)
    assert verdict['scenario'] == 'scenario2'
    assert any('differs' in warning for warning in verdict['warnings'])
    assert esd_main(['verify', str(with_scenario), '--scenario', 'no-such-scenario']) == 2


def test_json_has_every_section(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Print one JSON object with the documented keys (no NaN: strict JSON)."""
    from test_bag_reader import write_topics

    bag = write_topics(tmp_path / 'full', _full_run(300))
    capsys.readouterr()
    assert esd_main(['verify', str(bag), '--json']) == 0
    out = capsys.readouterr().out
    verdict = json.loads(out, parse_constant=lambda name: pytest.fail(f'{name} in JSON'))
    assert set(verdict) == {
        'source', 'scenario', 'scenario_source', 'samples', 'duration', 'tolerance',
        'constraints', 'cuts', 'message_counts', 'alpha', 'alpha_source', 'tracking',
        'conservatism', 'completeness', 'warnings', 'safe', 'verdict', 'truncated',
        'disturbance', 'disturbance_torque_bound',
    }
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

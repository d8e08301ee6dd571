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
from esd_ros.model.scenario import load_scenario
from esd_ros.verify import swept_degrees, verify_bag, verify_trajectory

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

"""The committed reference bags (bags/reference/): small, complete and judged safe."""

from __future__ import annotations

from conftest import REPO_ROOT
import numpy as np
import pytest

from esd_ros.analysis.verify import verify_bag
from esd_ros.bags.signals import load_signals
from esd_ros.cli import main as esd_main
from esd_ros.core.scenario import load_scenario
from esd_ros.core.sim import simulate

REFERENCE = REPO_ROOT / 'bags' / 'reference'
SCENARIOS = ('scenario1', 'scenario2', 'scenario3', 'scenario4')
MAX_TOTAL_BYTES = 10 * 1000 * 1000
PLANT_PERIOD_NS = 1_000_000
REPLAY_RATE = 50.0  # the 15.7 s recording in ~0.3 s
# The bags match the pure-numpy loop to this (m); if the controller changes, regenerate them.
SAME_TRAJECTORY_M = 1e-9


def test_reference_bags_are_small() -> None:
    """All of them together stay within 10 MB."""
    total = sum(path.stat().st_size for path in REFERENCE.rglob('*') if path.is_file())
    assert 0 < total <= MAX_TOTAL_BYTES


@pytest.mark.parametrize('name', SCENARIOS)
def test_reference_bag_verifies_safe(name: str) -> None:
    """Each bag says what ran and passes `esd verify` with the tip at the full 1 kHz."""
    report = verify_bag(REFERENCE / name)
    assert report.scenario == name
    assert report.safe
    assert all(c.min_value is not None and c.min_value > 0.0 for c in report.constraints)
    assert all(cut.swept_degrees > 350.0 for cut in report.cuts)
    run = load_signals(REFERENCE / name)
    assert np.all(np.diff(run.pose_stamps_ns) == PLANT_PERIOD_NS)
    assert esd_main(['verify', str(REFERENCE / name)]) == 0


def test_reference_bag_replays_whole(capsys: pytest.CaptureFixture[str]) -> None:
    """`esd replay` republishes every message of a reference bag (fast, nobody listening)."""
    bag = REFERENCE / 'scenario2'
    total = sum(load_signals(bag).message_counts.values())
    assert esd_main(['replay', str(bag), '--wait', '0', '--rate', str(REPLAY_RATE)]) == 0
    assert f'published {total} messages' in capsys.readouterr().out


def test_reference_bag_is_what_the_code_computes() -> None:
    """The scenario 1 bag's tip path is the pure-numpy loop's (else: regenerate, bags/README)."""
    run = load_signals(REFERENCE / 'scenario1')
    trajectory = simulate(load_scenario('scenario1'))
    assert run.tip_positions.shape == trajectory.tip_positions.shape
    difference = float(np.abs(run.tip_positions - trajectory.tip_positions).max())
    assert difference <= SAME_TRAJECTORY_M, (
        f'bags/reference/scenario1 differs from the current code by {difference:.3g} m: '
        'regenerate the reference bags with the command in bags/README.md'
    )

"""`esd robustness`: Monte Carlo under disturbance, and random-scenario safety runs."""

from __future__ import annotations

import json

import pytest

from esd_ros.cli import main as esd_main

# Low-frequency torque on both bending joints: large enough to push the nominal loop through
# the margin of scenario 1 (measured: h ~ -0.49 mm), within the stated bound.
STRONG = 'torque=sine:0,1.5e-6,1.5e-6@0.3'


def _last_json(capsys: pytest.CaptureFixture[str]) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_nominal_breaks_under_disturbance_the_robust_margin_holds(capsys) -> None:
    """Violate safety without the robust term, keep h >= 0 with it, and h >= -gamma always."""
    status = esd_main(['robustness', 'scenario1', '--seeds', '2', '--duration', '8',
                       '--disturbance', STRONG, '--jobs', '1', '--json'])
    result = _last_json(capsys)
    rows = {row['variant']: row for row in result['rows']}
    nominal, robust = rows['nominal filter'], rows['robust (ISSf margin)']
    assert nominal['unsafe_runs'] == 2
    assert nominal['worst_min_h_m'] < 0.0
    assert nominal['worst_min_h_m'] >= -result['gamma_m']
    assert robust['unsafe_runs'] == 0
    assert robust['worst_min_h_m'] >= 0.0
    assert status == 0  # the robust variant stayed safe


def test_random_scenarios_are_summarised(capsys) -> None:
    """Run random scenarios and report every run in the summary's 'all' row."""
    assert esd_main(['robustness', 'random', '--seeds', '3', '--duration', '1.5',
                     '--jobs', '1', '--json']) == 0
    result = _last_json(capsys)
    overall = result['rows'][-1]
    assert overall['group'] == 'all'
    assert overall['runs'] == 3
    assert overall['unsafe_runs'] == 0


def test_bad_disturbance_is_bad_input(capsys) -> None:
    """Exit 2 naming the bad part of the SPEC."""
    assert esd_main(['robustness', 'scenario1', '--disturbance', 'noise=1']) == 2
    assert 'noise' in capsys.readouterr().err

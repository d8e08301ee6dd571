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
    assert result['reference'] == 'time'
    # 1.5 s is too short for any cut: every run is listed, with verify's reason.
    assert overall['tasks_not_done'] == 3 == len(result['tasks_not_done'])
    assert all('was not made' in run['reasons'][0] for run in result['tasks_not_done'])


def test_a_progress_study_says_why_each_cut_was_not_made(capsys) -> None:
    """Seed 16 with a progress reference: held against a margin, and said so."""
    assert esd_main(['robustness', 'random', '--seeds', '1', '--first-seed', '16',
                     '--reference', 'progress', '--jobs', '1', '--json']) == 0
    result = _last_json(capsys)
    assert result['reference'] == 'progress'
    [run] = result['tasks_not_done']
    assert run['seed'] == 16
    assert 'held against a margin' in run['reasons'][0], run


def test_bad_disturbance_is_bad_input(capsys) -> None:
    """Exit 2 naming the bad part of the SPEC."""
    assert esd_main(['robustness', 'scenario1', '--disturbance', 'noise=1']) == 2
    assert 'noise' in capsys.readouterr().err


def test_stated_bound_scales_with_the_torque_and_is_what_the_study_reports(capsys) -> None:
    """e_max is linear in the torque bound, zero without one; gamma = e_max / alpha."""
    import numpy as np

    from esd_ros.analysis.robustness import stated_bound, tip_velocity_error_bound
    from esd_ros.core.controller import DEFAULT_KD
    from esd_ros.core.disturbance import parse_disturbance
    from esd_ros.core.scenario import load_scenario

    scenario = load_scenario('scenario1')
    kd = np.asarray(DEFAULT_KD)
    single = tip_velocity_error_bound(scenario, parse_disturbance(STRONG), kd)
    double = tip_velocity_error_bound(
        scenario, parse_disturbance('torque=sine:0,3e-6,3e-6@0.3'), kd)
    assert single > 0.0
    assert double == pytest.approx(2.0 * single, rel=1e-12)
    assert tip_velocity_error_bound(scenario, parse_disturbance('none'), kd) == 0.0
    bound = stated_bound(scenario, parse_disturbance(STRONG), kd)
    assert bound.gamma == pytest.approx(single / bound.alpha, rel=1e-15)
    assert esd_main(['robustness', 'scenario1', '--seeds', '1', '--duration', '0.5',
                     '--disturbance', STRONG, '--jobs', '1', '--json']) == 0
    result = _last_json(capsys)
    assert result['tip_velocity_error_bound_m_s'] == single
    assert result['gamma_m'] == bound.gamma
    assert result['robust_margin_m_s'] == single

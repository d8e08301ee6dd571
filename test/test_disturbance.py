"""Disturbances: SPEC parsing, bounds, determinism, delay and Bouc-Wen hysteresis."""

from __future__ import annotations

import numpy as np
import pytest

from esd_ros.core.disturbance import (
    BoucWenTransmission,
    Disturbance,
    DisturbanceSpecError,
    TorqueKind,
    disturbance_bound,
    parse_disturbance,
)
from esd_ros.core.scenario import load_scenario
from esd_ros.core.sim import SimConfig, simulate

PERIOD_S = 1e-3


@pytest.mark.parametrize('spec', [
    'torque=const:1e-5,1e-8,1e-9',
    'torque=sine:1e-5,1e-8,1e-9@2.5;seed=4',
    'torque=random:1e-5,0,1e-9@10;noise=1e-6,1e-5;hysteresis=0.3;delay=0.004;seed=9',
    'none',
    '',
])
def test_spec_round_trips(spec: str) -> None:
    """Parse a SPEC and its canonical form back to the same disturbance."""
    parsed = parse_disturbance(spec)
    assert parse_disturbance(parsed.to_spec()) == parsed


@pytest.mark.parametrize(('spec', 'names'), [
    ('torque=const:1,2', 'torque=const:1,2'),
    ('torque=wobble:1,2,3@1', 'wobble'),
    ('torque=sine:1,2,3', '@FREQUENCY_HZ'),
    ('torque=const:1,2,3@4', 'no frequency'),
    ('noise=1', 'noise=POSITION,VELOCITY'),
    ('hysteresis=1.5', 'hysteresis=1.5'),
    ('delay=-1', 'delay=-1'),
    ('delay=nan', 'delay=nan'),
    ('seed=x', 'seed=x'),
    ('gravity=1', 'unknown part'),
    ('delay=1;delay=2', 'given twice'),
    ('torque', 'key=value'),
])
def test_bad_spec_names_the_part(spec: str, names: str) -> None:
    """Reject a malformed SPEC with a message naming the part that is wrong."""
    with pytest.raises(DisturbanceSpecError, match=names.replace('+', r'\+')):
        parse_disturbance(spec)


@pytest.mark.parametrize('kind', ['sine', 'random'])
def test_external_torque_respects_its_bound_and_seed(kind: str) -> None:
    """Keep |d_i| <= D_i at every tick and repeat exactly for the same seed."""
    spec = parse_disturbance(f'torque={kind}:1e-5,2e-8,3e-9@20;seed=5')
    bounds = np.array(spec.torque_bound)
    first, second = Disturbance(spec, PERIOD_S), Disturbance(spec, PERIOD_S)
    torques = np.array([first.external_torque(k * PERIOD_S) for k in range(5000)])
    again = np.array([second.external_torque(k * PERIOD_S) for k in range(5000)])
    assert np.all(np.abs(torques) <= bounds)
    np.testing.assert_array_equal(torques, again)
    assert np.abs(torques).max(axis=0)[0] > 0.3 * bounds[0]  # it really disturbs
    assert disturbance_bound(spec) == 1e-5


def test_delay_shifts_the_command_by_whole_ticks() -> None:
    """Apply the command of tick k at tick k + delay/period, zero before that."""
    disturbance = Disturbance(parse_disturbance('delay=0.003'), PERIOD_S)
    assert disturbance.delay_ticks == 3
    applied = [disturbance.applied_effort(np.full(3, float(k + 1)), k * PERIOD_S)[0]
               for k in range(6)]
    assert applied == [0.0, 0.0, 0.0, 1.0, 2.0, 3.0]


def test_bouc_wen_is_identity_without_hysteresis_and_loops_with_it() -> None:
    """Pass efforts unchanged at share 0; give different outputs up and down at share > 0."""
    rigid = BoucWenTransmission(0.0)
    command = np.array([1e-3, -2e-6, 0.0])
    np.testing.assert_array_equal(rigid.transmit(command), command)
    tendon = BoucWenTransmission(0.8)
    sweep = np.concatenate([np.linspace(0, 1, 50), np.linspace(1, -1, 100),
                            np.linspace(-1, 1, 100)])
    outputs = np.array([tendon.transmit(np.full(3, value))[0] for value in sweep])
    down = outputs[50:150][np.argmin(np.abs(sweep[50:150]))]   # at u ~ 0 going down
    up = outputs[150:][np.argmin(np.abs(sweep[150:]))]         # at u ~ 0 going up
    assert abs(down - up) > 0.1                   # same input, other output: a hysteresis loop
    assert np.all(np.abs(outputs) <= 1.0 + 1e-9)                # bounded by the input scale


def test_noise_is_bounded_and_only_on_the_measurement() -> None:
    """Add bounded noise to the measured joint state, never to the true one."""
    disturbance = Disturbance(parse_disturbance('noise=1e-6,1e-5;seed=2'), PERIOD_S)
    positions, velocities = np.array([0.01, 0.2, -0.1]), np.zeros(3)
    for _ in range(200):
        measured_q, measured_qd = disturbance.measure(positions, velocities)
        assert np.all(np.abs(measured_q - positions) <= 1e-6)
        assert np.all(np.abs(measured_qd - velocities) <= 1e-5)
    np.testing.assert_array_equal(positions, [0.01, 0.2, -0.1])


def test_zero_disturbance_leaves_the_closed_loop_unchanged() -> None:
    """Give bit-identical trajectories for no disturbance and the 'none' SPEC."""
    scenario = load_scenario('scenario1')
    nominal = simulate(scenario, SimConfig(duration=1.0))
    none = simulate(scenario, SimConfig(duration=1.0, disturbance=parse_disturbance('none')))
    np.testing.assert_array_equal(nominal.tip_positions, none.tip_positions)


def test_a_disturbed_run_differs_and_is_reproducible() -> None:
    """Change the trajectory under a torque disturbance, the same way for the same seed."""
    scenario = load_scenario('scenario1')
    spec = parse_disturbance('torque=random:2e-5,2e-8,5e-9@5;seed=11')
    assert spec.torque_kind is TorqueKind.RANDOM
    first = simulate(scenario, SimConfig(duration=1.0, disturbance=spec))
    second = simulate(scenario, SimConfig(duration=1.0, disturbance=spec))
    nominal = simulate(scenario, SimConfig(duration=1.0))
    np.testing.assert_array_equal(first.tip_positions, second.tip_positions)
    assert np.abs(first.tip_positions - nominal.tip_positions).max() > 1e-7

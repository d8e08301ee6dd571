"""Fuzzing scenario files: valid ones stay safe in the pure sim, invalid ones exit 2 cleanly."""

from __future__ import annotations

import copy
import math
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
import pytest
import yaml

from esd_ros.analysis.verify import verify_trajectory
from esd_ros.cli import main as esd_main
from esd_ros.core.scenario import ScenarioError, check_feasible, scenario_from_dict
from esd_ros.core.scenario_gen import random_scenario, random_scenario_dict
from esd_ros.core.sim import SimConfig, simulate

FUZZ_DURATION_S = 2.0  # s of each valid run: enough to reach the margins of small scenarios


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(min_value=0, max_value=2**31 - 1))
def test_valid_random_scenarios_never_violate_safety(seed: int) -> None:
    """Keep h >= -1e-6 m on every constraint of a random valid scenario in the pure sim."""
    generated = random_scenario(seed)
    trajectory = simulate(generated.scenario, SimConfig(duration=FUZZ_DURATION_S))
    report = verify_trajectory(generated.scenario, trajectory.time_ns, trajectory.tip_positions)
    assert report.safe, (seed, [(c.label, c.min_value) for c in report.constraints])


def _set(data: dict, path: tuple, value: object) -> None:
    target = data
    for key in path[:-1]:
        target = target[key]
    if value is _DELETE:
        del target[path[-1]]
    else:
        target[path[-1]] = value(data) if callable(value) else value


def _overlapping_tumor(data: dict) -> list:
    """Return the tumors with a preserved one at the target's centre inserted as tumors[1]."""
    overlap = {'name': 'overlap', 'center': list(data['tumors'][0]['center']), 'margin': 0.001,
               'remove': False}
    return [data['tumors'][0], overlap, *data['tumors'][1:]]


def _at_the_target_centre(data: dict) -> list:
    return list(data['tumors'][0]['center'])


_DELETE = object()
# (where, new value, the field the error must name)
MUTATIONS = [
    (('name',), _DELETE, 'name'),
    (('name',), 42, 'name'),
    (('start',), [0.0, 0.0], 'start'),
    (('start', 1), math.nan, 'start[1]'),
    (('start', 2), math.inf, 'start[2]'),
    (('speed',), -0.002, 'speed'),
    (('speed',), 'fast', 'speed'),
    (('alpha',), 0.0, 'alpha'),
    (('tumors',), [], 'tumors'),
    (('tumors', 0, 'margin'), -0.001, 'tumors[0].margin'),
    (('tumors', 0, 'center'), 'here', 'tumors[0].center'),
    (('tumors', 0, 'marking', 'count'), 2, 'tumors[0].marking.count'),
    (('tumors', 0, 'marking', 'count'), True, 'tumors[0].marking.count'),
    (('tumors', 0, 'marking', 'clearance'), -1.0, 'tumors[0].marking.clearance'),
    (('tumors', 0, 'marking', 'normal'), [0.0, 0.0, 0.0], 'tumors[0].marking.normal'),
    (('tumors', 0, 'remove'), 'yes', 'tumors[0].remove'),
    (('tumors', 0, 'colour'), 'red', 'tumors[0].colour'),
    (('depth',), {'tumor': 'nobody', 'radius': 0.01}, 'depth.tumor'),
    (('depth',), {'tumor': 'target', 'radius': 0.0001}, 'depth.radius'),
    (('duration',), -5.0, 'duration'),
    # beyond the bounds (esd_ros.core.bounds)
    (('name',), '../escape', 'name'),
    (('name',), 'ran\x00dom', 'name'),
    (('speed',), 1e-300, 'speed'),
    (('speed',), 1e308, 'speed'),
    (('duration',), 1e300, 'duration'),
    (('alpha',), 5000.0, 'alpha'),
    (('tumors', 0, 'marking', 'count'), 10**8, 'tumors[0].marking.count'),
    (('start',), [0.5, 0.0, 0.032], 'start[0]'),
    (('tumors', 0, 'marking', 'unsafe'), [{'after': 0, 'point': [0.0, 0.5, 0.032]}],
     'tumors[0].marking.unsafe[0].point[1]'),
    # what the robot cannot do (check_feasible)
    (('tumors',), _overlapping_tumor, 'tumors[1].center'),
    (('tumors', 0, 'marking', 'clearance'), 0.02, 'tumors[0].marking'),
    (('tumors', 0, 'marking'), lambda data: {'points': [_at_the_target_centre(data)] * 3},
     'tumors[0].marking.points[0]'),
    (('start',), _at_the_target_centre, 'start'),
]


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(min_value=0, max_value=2**31 - 1),
       mutation=st.sampled_from(MUTATIONS))
def test_invalid_scenarios_exit_2_naming_the_field(tmp_path: Path, capsys, seed, mutation) -> None:
    """Reject a mutated scenario file with exit 2 and a message naming the field, no traceback."""
    import numpy as np

    path, value, field = mutation
    data = copy.deepcopy(random_scenario_dict(np.random.default_rng(seed)))
    _set(data, path, value)
    scenario_file = tmp_path / f'fuzz-{seed}.yaml'
    scenario_file.write_text(yaml.safe_dump(data), encoding='utf-8')
    bag = tmp_path / f'bag-{seed}'
    capsys.readouterr()
    assert esd_main(['sim', str(scenario_file), '--bag', str(bag)]) == 2
    error = capsys.readouterr().err
    assert f'{scenario_file}: {field}:' in error, error
    assert 'Traceback' not in error
    assert not bag.exists()


@pytest.mark.parametrize('first_seed', range(0, 2000, 200))
def test_generator_always_yields_valid_scenarios(first_seed: int) -> None:
    """Produce data the scenario loader accepts, bounds and feasibility included, every seed."""
    import numpy as np

    for seed in range(first_seed, first_seed + 200):
        data = random_scenario_dict(np.random.default_rng(seed))
        try:
            check_feasible(scenario_from_dict(data))
        except ScenarioError as err:  # pragma: no cover - the failure message is the point
            pytest.fail(f'seed {seed}: {err}')

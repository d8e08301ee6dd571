"""The scenario file's JSON Schema: `esd schema`, the shipped copy, and what editors accept."""

from __future__ import annotations

import copy
import json
from pathlib import Path
import subprocess
import sys

from conftest import REPO_ROOT
import jsonschema
import numpy as np
import pytest
import yaml

from esd_ros.cli import main as esd_main
from esd_ros.core.scenario import (
    JSON_SCHEMA_DIALECT,
    ScenarioError,
    load_scenario,
    scenario_from_dict,
    scenario_json_schema,
)
from esd_ros.core.scenario_gen import random_scenario_dict

SHIPPED = REPO_ROOT / 'config' / 'scenario.schema.json'
ESD = Path(sys.executable).parent / 'esd'
SUBPROCESS_TIMEOUT_S = 60.0
RANDOM_SEEDS = range(40)


def _scenario_files() -> list[Path]:
    """Every bundled scenario: config/scenarios/*.yaml and any scenario among config/*.yaml."""
    files = sorted((REPO_ROOT / 'config' / 'scenarios').glob('*.yaml'))
    for path in sorted((REPO_ROOT / 'config').glob('*.yaml')):
        data = yaml.safe_load(path.read_text(encoding='utf-8'))
        if isinstance(data, dict) and 'tumors' in data:
            files.append(path)
    return files


@pytest.fixture(scope='module')
def validator() -> jsonschema.protocols.Validator:
    schema = json.loads(SHIPPED.read_text(encoding='utf-8'))
    validator_class = jsonschema.validators.validator_for(schema)
    validator_class.check_schema(schema)
    return validator_class(schema)


def test_the_shipped_schema_is_what_esd_schema_prints(capsys: pytest.CaptureFixture[str]) -> None:
    """Keep config/scenario.schema.json equal to `esd schema` (regenerate it with -o)."""
    capsys.readouterr()
    assert esd_main(['schema']) == 0
    printed = capsys.readouterr().out
    assert printed == SHIPPED.read_text(encoding='utf-8'), (
        'config/scenario.schema.json is stale: run `esd schema -o config/scenario.schema.json`')
    assert json.loads(printed) == scenario_json_schema()


def test_esd_schema_writes_the_same_with_output(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Write the schema to -o PATH, byte for byte what stdout gets, and say where."""
    output = tmp_path / 'scenario.schema.json'
    assert esd_main(['schema', '-o', str(output)]) == 0
    assert capsys.readouterr().out == f'schema: {output}\n'
    assert output.read_bytes() == SHIPPED.read_bytes()


def test_the_console_script_prints_only_the_schema(tmp_path: Path) -> None:
    """Print nothing but the schema on stdout and nothing on stderr from the installed script."""
    result = subprocess.run([str(ESD), 'schema'], cwd=tmp_path, capture_output=True, text=True,
                            timeout=SUBPROCESS_TIMEOUT_S, check=False)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ''
    assert result.stdout == SHIPPED.read_text(encoding='utf-8')


def test_the_schema_is_a_draft_2020_12_schema_with_units() -> None:
    """Name its dialect, forbid unknown fields and state the SI unit of every length."""
    schema = scenario_json_schema()
    assert schema['$schema'] == JSON_SCHEMA_DIALECT
    assert schema['additionalProperties'] is False
    assert schema['required'] == ['name', 'start', 'speed', 'tumors']
    assert schema['properties']['speed']['unit'] == 'm/s'
    assert schema['properties']['start']['items']['unit'] == 'm'
    assert schema['$defs']['TumorFile']['properties']['margin']['unit'] == 'm'
    schema['properties'].clear()   # a copy: the next caller gets the whole schema again
    assert scenario_json_schema()['properties']


@pytest.mark.parametrize('path', _scenario_files(), ids=lambda path: path.name)
def test_every_bundled_scenario_validates_against_the_shipped_schema(
    validator: jsonschema.protocols.Validator, path: Path
) -> None:
    """Accept each bundled scenario in an editor (JSON Schema) as esd_ros does."""
    data = yaml.safe_load(path.read_text(encoding='utf-8'))
    errors = [f'{list(error.absolute_path)}: {error.message}'
              for error in validator.iter_errors(data)]
    assert errors == []
    load_scenario(path)


def test_there_are_bundled_scenarios_to_check() -> None:
    assert len(_scenario_files()) >= 4


@pytest.mark.parametrize('seed', RANDOM_SEEDS)
def test_random_valid_scenarios_validate_against_the_schema(
    validator: jsonschema.protocols.Validator, seed: int
) -> None:
    """Accept what the scenario generator produces (all valid for esd_ros) in the JSON Schema."""
    data = random_scenario_dict(np.random.default_rng(seed))
    scenario_from_dict(copy.deepcopy(data))
    assert list(validator.iter_errors(data)) == []


def _base() -> dict:
    return yaml.safe_load((REPO_ROOT / 'config' / 'scenarios' / 'scenario4.yaml').read_text(
        encoding='utf-8'))


def _edit(path: tuple, value: object) -> dict:
    data = _base()
    target = data
    for key in path[:-1]:
        target = target[key]
    if value is _DELETE:
        del target[path[-1]]
    else:
        target[path[-1]] = value
    return data


_DELETE = object()
# (where, new value, the field esd_ros names): mistakes one file shows on its own, which the
# JSON Schema must flag in an editor as the loader refuses them.
FIELD_MISTAKES = [
    (('name',), _DELETE, 'name'),
    (('name',), '../escape', 'name'),
    (('name',), 'n' * 65, 'name'),
    (('speed',), 'fast', 'speed'),
    (('speed',), 0.0, 'speed'),
    (('speed',), 1.0, 'speed'),
    (('duration',), 0.0, 'duration'),
    (('alpha',), -1.0, 'alpha'),
    (('alpha',), True, 'alpha'),
    (('start',), [0.0, 0.0], 'start'),
    (('start', 0), 0.5, 'start[0]'),
    (('aplha',), 0.4, 'aplha'),
    (('tumors',), [], 'tumors'),
    (('tumors', 0, 'margin'), 0.0, 'tumors[0].margin'),
    (('tumors', 0, 'remove'), 'yes', 'tumors[0].remove'),
    (('tumors', 0, 'margn'), 0.003, 'tumors[0].margn'),
    (('tumors', 0, 'marking'), _DELETE, 'tumors[0].marking'),
    (('tumors', 0, 'marking', 'count'), 2, 'tumors[0].marking.count'),
    (('tumors', 0, 'marking', 'count'), 3.5, 'tumors[0].marking.count'),
    (('tumors', 0, 'marking', 'points'), [[0.004, 0.0, 0.032]] * 3, 'tumors[0].marking'),
    (('tumors', 0, 'marking', 'clearance'), -0.001, 'tumors[0].marking.clearance'),
    (('tumors', 0, 'marking', 'normal'), [0, 0, 0], 'tumors[0].marking.normal'),
    (('depth', 'radius'), 0.5, 'depth.radius'),
    (('depth', 'radious'), 0.005, 'depth.radious'),
]


@pytest.mark.parametrize(('path', 'value', 'field'), FIELD_MISTAKES,
                         ids=[f'{".".join(map(str, case[0]))}={case[1]!r:.20}'
                              for case in FIELD_MISTAKES])
def test_the_schema_flags_what_the_loader_refuses(
    validator: jsonschema.protocols.Validator, path: tuple, value: object, field: str
) -> None:
    """Refuse a field-level mistake both in the loader (naming the field) and in the schema."""
    data = _edit(path, value)
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(copy.deepcopy(data), source='edited.yaml')
    assert info.value.field == field
    assert not validator.is_valid(data)


def test_several_mistakes_are_counted_in_one_line() -> None:
    """Report the first mistake and how many more there are, on one line."""
    data = _edit(('speed',), 'fast')
    data['start'] = 'here'
    del data['tumors'][0]['margin']
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data, source='many.yaml')
    assert str(info.value) == (
        "many.yaml: start: must be a list of 3 numbers [x, y, z] (m), got str 'here' (+2 more)")

"""Tests of esd_ros.core.scenario: bundled scenarios, round trips and every rejection path."""

import copy
import math
from pathlib import Path
import time

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
import numpy as np
import pytest
import yaml

from esd_ros.core.bounds import MAX_SCENARIO_FILE_BYTES, MAX_YAML_DEPTH, MAX_YAML_NODES
from esd_ros.core.scenario import (
    DEFAULT_CLEARANCE,
    DEFAULT_NORMAL,
    MAX_PROBLEM_CHARS,
    MAX_REPR_CHARS,
    Scenario,
    ScenarioError,
    check_feasible,
    load_scenario,
    parse_scenario,
    resolve_scenario_path,
    scenario_from_dict,
)

REPO_ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ('scenario1', 'scenario2', 'scenario3', 'scenario4')
MM = 1e-3
HOSTILE_DEADLINE_S = 5.0  # s: a refused document is refused within seconds (shared CPUs)

# A valid scenario that every malformed case below is one edit away from.
BASE_YAML = '''\
name: base
description: "a valid scenario"
start: [0.0075, 0.0, 0.03]
speed: 0.002
duration: 12.0
alpha: 0.5
tumors:
  - name: target
    center: [0.0, 0.0, 0.03]
    margin: 0.003
    remove: true
    marking:
      count: 6
      clearance: 0.0005
      normal: [0.0, 0.0, 1.0]
      unsafe:
        - {after: 1, point: [0.0, 0.002, 0.03]}
  - name: other
    center: [0.0, 0.02, 0.03]
    margin: 0.002
    remove: false
depth:
  tumor: target
  radius: 0.0045
'''


def base_data():
    return yaml.safe_load(BASE_YAML)


def edited(edit):
    """Return the base scenario as YAML text after applying ``edit`` to its data."""
    data = base_data()
    edit(data)
    return yaml.safe_dump(data, sort_keys=False)


def text_replaced(old, new):
    assert old in BASE_YAML
    return BASE_YAML.replace(old, new, 1)


def _delete(path):
    def edit(data):
        *parents, key = path
        target = data
        for parent in parents:
            target = target[parent]
        del target[key]

    return edit


def _set(path, value):
    def edit(data):
        *parents, key = path
        target = data
        for parent in parents:
            target = target[parent]
        target[key] = value

    return edit


def _marking_points_instead_of_count(data):
    marking = data['tumors'][0]['marking']
    for key in ('count', 'clearance', 'normal', 'unsafe'):
        del marking[key]
    marking['points'] = [[0.004, 0.0, 0.03], [0.0, 0.004, 0.03], [-0.004, 0.0, 0.03]]


def _points_and_count(data):
    data['tumors'][0]['marking']['points'] = [
        [0.004, 0.0, 0.03], [0.0, 0.004, 0.03], [-0.004, 0.0, 0.03],
    ]


def _neither_points_nor_count(data):
    del data['tumors'][0]['marking']['count']
    del data['tumors'][0]['marking']['unsafe']


def _duplicate_names(data):
    data['tumors'][1]['name'] = 'target'


def _two_point_list(data):
    _marking_points_instead_of_count(data)
    data['tumors'][0]['marking']['points'] = [[0.004, 0.0, 0.03], [0.0, 0.004, 0.03]]


def _points_with_clearance(data):
    _marking_points_instead_of_count(data)
    data['tumors'][0]['marking']['clearance'] = 0.001


def _marking_on_preserved(data):
    data['tumors'][1]['marking'] = {'count': 4}


def _explicit(points):
    def edit(data):
        data['tumors'][0]['marking'] = {'points': points}

    return edit


def _overlapping_tumors(data):
    data['tumors'][1]['center'] = [0.0, 0.004, 0.03]   # 4 mm apart, margins 3 + 2 mm


def _seventeen_tumors(data):
    other = data['tumors'][1]
    data['tumors'] += [{**other, 'name': f'other{index}'} for index in range(16)]


def _long_slow_path(data):
    # ten times round a 4 mm square at 10 um/s: 226 mm, 22,600 s
    square = [[0.004, 0.0, 0.03], [0.0, 0.004, 0.03], [-0.004, 0.0, 0.03], [0.0, -0.004, 0.03]]
    data['tumors'][0]['marking'] = {'points': square * 10}
    data['speed'] = 1e-5


# Bounds, strings and what the robot can do (esd_ros.core.bounds; check_feasible).
BOUNDED = [
    # names and strings
    ('name-with-path', text_replaced('name: base', 'name: ../../escape'), 'name'),
    ('name-with-slash', text_replaced('name: base', 'name: a/b'), 'name'),
    ('name-with-nul', text_replaced('name: base', 'name: "ba\\0se"'), 'name'),
    ('name-hidden', text_replaced('name: base', 'name: .base'), 'name'),
    ('name-option', text_replaced('name: base', 'name: -base'), 'name'),
    ('name-space', text_replaced('name: base', 'name: "my base"'), 'name'),
    ('name-too-long', text_replaced('name: base', 'name: ' + 'b' * 65), 'name'),
    ('tumor-name-bell', text_replaced('name: target', 'name: "tar\\aget"'), 'tumors[0].name'),
    ('tumor-name-too-long', edited(_set(['tumors', 1, 'name'], 'o' * 65)), 'tumors[1].name'),
    ('description-nul', text_replaced('description: "a valid scenario"',
                                      'description: "a\\0b"'), 'description'),
    ('description-too-long', edited(_set(['description'], 'd' * 1001)), 'description'),
    # numbers beyond the bounds
    ('speed-tiny', edited(_set(['speed'], 1e-300)), 'speed'),
    ('speed-huge', edited(_set(['speed'], 1e308)), 'speed'),
    ('speed-above-joint-limit', text_replaced('speed: 0.002', 'speed: 0.06'), 'speed'),
    ('duration-huge', edited(_set(['duration'], 1e300)), 'duration'),
    ('duration-above-an-hour', text_replaced('duration: 12.0', 'duration: 3601.0'), 'duration'),
    ('alpha-above-the-loop-bound', text_replaced('alpha: 0.5', 'alpha: 40.0'), 'alpha'),
    ('alpha-5000', text_replaced('alpha: 0.5', 'alpha: 5000'), 'alpha'),
    ('count-1e8-int', text_replaced('count: 6', 'count: 100000000'), 'tumors[0].marking.count'),
    ('count-1e8-float', edited(_set(['tumors', 0, 'marking', 'count'], 1e8)),
     'tumors[0].marking.count'),
    ('count-1e8-text', text_replaced('count: 6', 'count: 1e8'), 'tumors[0].marking.count'),
    ('count-361', text_replaced('count: 6', 'count: 361'), 'tumors[0].marking.count'),
    ('margin-below-0.1-mm', text_replaced('margin: 0.003', 'margin: 0.00001'),
     'tumors[0].margin'),
    ('clearance-half-a-metre', text_replaced('clearance: 0.0005', 'clearance: 0.5'),
     'tumors[0].marking.clearance'),
    ('normal-huge', text_replaced('normal: [0.0, 0.0, 1.0]', 'normal: [1.0e+300, 0.0, 1.0]'),
     'tumors[0].marking.normal'),
    ('start-half-a-metre-away',
     text_replaced('start: [0.0075, 0.0, 0.03]', 'start: [0.5, 0, 0.03]'), 'start[0]'),
    ('center-half-a-metre-away',
     text_replaced('center: [0.0, 0.0, 0.03]', 'center: [0, 0, 0.53]'), 'tumors[0].center[2]'),
    ('points-half-a-metre-away',
     edited(_explicit([[0.5, 0.0, 0.03], [0.0, 0.5, 0.03], [-0.5, 0.0, 0.03]])),
     'tumors[0].marking.points[0][0]'),
    ('unsafe-point-half-a-metre-away',
     text_replaced('point: [0.0, 0.002, 0.03]', 'point: [0.0, 0.502, 0.03]'),
     'tumors[0].marking.unsafe[0].point[1]'),
    ('seventeen-tumors', edited(_seventeen_tumors), 'tumors'),
    ('361-points', edited(_explicit([[0.004, 0.0, 0.03], [0.0, 0.004, 0.03]] * 181)),
     'tumors[0].marking.points'),
    ('depth-radius-half-a-metre', text_replaced('radius: 0.0045', 'radius: 0.5'), 'depth.radius'),
    # what the robot cannot do
    ('overlapping-tumors', edited(_overlapping_tumors), 'tumors[1].center'),
    ('start-beyond-the-reach', text_replaced('start: [0.0075, 0.0, 0.03]',
                                             'start: [0.02, 0.0, 0.03]'), 'start'),
    ('start-outside-the-operating-box', text_replaced('start: [0.0075, 0.0, 0.03]',
                                                      'start: [0.0, 0.016, 0.03]'), 'start'),
    ('auto-points-outside-the-operating-box',
     text_replaced('clearance: 0.0005', 'clearance: 0.008'), 'tumors[0].marking'),
    ('explicit-point-outside-the-workspace',
     edited(_explicit([[0.004, 0.0, 0.03], [0.0, 0.004, 0.03], [0.0, 0.0, 0.095]])),
     'tumors[0].marking.points[2]'),
    ('unsafe-point-beyond-the-insertion',
     text_replaced('point: [0.0, 0.002, 0.03]', 'point: [0.0, 0.0, 0.1]'),
     'tumors[0].marking.unsafe[0].point'),
    ('unsafe-point-at-the-centre',
     text_replaced('point: [0.0, 0.002, 0.03]', 'point: [0.0, 0.0001, 0.03]'),
     'tumors[0].marking.unsafe[0].point'),
    ('all-points-at-the-centre', edited(_explicit([[0.0, 0.0, 0.03]] * 3)),
     'tumors[0].marking.points[0]'),
    ('all-points-at-one-place', edited(_explicit([[0.004, 0.0, 0.03]] * 4)),
     'tumors[0].marking'),
    ('points-on-a-line',
     edited(_explicit([[0.004, 0.0, 0.03], [-0.004, 0.0, 0.03], [0.0042, 0.0, 0.03]])),
     'tumors[0].marking'),
    ('auto-circle-outside-the-shell', text_replaced('radius: 0.0045', 'radius: 0.0032'),
     'depth.radius'),
    ('explicit-point-outside-the-shell',
     edited(_explicit([[0.004, 0.0, 0.03], [0.0, 0.005, 0.03], [-0.004, 0.0, 0.03]])),
     'depth.radius'),
    ('path-too-long-for-the-speed', edited(_long_slow_path), 'speed'),
]


# (id, YAML text, expected ScenarioError.field)
MALFORMED = [
    # missing required fields
    ('missing-name', edited(_delete(['name'])), 'name'),
    ('missing-start', edited(_delete(['start'])), 'start'),
    ('missing-speed', edited(_delete(['speed'])), 'speed'),
    ('missing-tumors', edited(_delete(['tumors'])), 'tumors'),
    ('null-speed', text_replaced('speed: 0.002', 'speed:'), 'speed'),
    ('empty-tumors', edited(_set(['tumors'], [])), 'tumors'),
    ('missing-center', edited(_delete(['tumors', 0, 'center'])), 'tumors[0].center'),
    ('missing-margin', edited(_delete(['tumors', 0, 'margin'])), 'tumors[0].margin'),
    ('missing-tumor-name', edited(_delete(['tumors', 1, 'name'])), 'tumors[1].name'),
    ('missing-unsafe-point', edited(_delete(['tumors', 0, 'marking', 'unsafe', 0, 'point'])),
     'tumors[0].marking.unsafe[0].point'),
    ('missing-depth-radius', edited(_delete(['depth', 'radius'])), 'depth.radius'),
    ('remove-without-marking', edited(_delete(['tumors', 0, 'marking'])),
     'tumors[0].marking'),
    # wrong types
    ('string-speed', text_replaced('speed: 0.002', 'speed: fast'), 'speed'),
    ('quoted-number-speed', text_replaced('speed: 0.002', 'speed: "0.002"'), 'speed'),
    ('bool-speed', text_replaced('speed: 0.002', 'speed: true'), 'speed'),
    ('bool-count', text_replaced('count: 6', 'count: true'), 'tumors[0].marking.count'),
    ('float-count', text_replaced('count: 6', 'count: 6.0'), 'tumors[0].marking.count'),
    ('two-element-start', text_replaced('start: [0.0075, 0.0, 0.03]', 'start: [0.01, 0.0]'),
     'start'),
    ('four-element-center',
     text_replaced('center: [0.0, 0.0, 0.03]', 'center: [0.0, 0.0, 0.03, 0.0]'),
     'tumors[0].center'),
    ('string-start', text_replaced('start: [0.0075, 0.0, 0.03]', 'start: "0.01 0 0.03"'),
     'start'),
    ('string-in-start', text_replaced('start: [0.0075, 0.0, 0.03]', 'start: [0.01, x, 0.03]'),
     'start[1]'),
    ('string-remove', text_replaced('remove: true', 'remove: "yes"'), 'tumors[0].remove'),
    ('number-name', text_replaced('name: base', 'name: 42'), 'name'),
    ('blank-name', text_replaced('name: base', 'name: "  "'), 'name'),
    ('tumor-not-mapping', edited(_set(['tumors', 1], 'other')), 'tumors[1]'),
    ('document-is-list', '- name: base\n- speed: 0.002\n', '<document>'),
    ('empty-document', '', '<document>'),
    ('unsafe-not-list', edited(_set(['tumors', 0, 'marking', 'unsafe'], {'after': 1})),
     'tumors[0].marking.unsafe'),
    # non-finite numbers
    ('nan-speed', text_replaced('speed: 0.002', 'speed: .nan'), 'speed'),
    ('inf-speed', text_replaced('speed: 0.002', 'speed: .inf'), 'speed'),
    ('inf-margin', text_replaced('margin: 0.003', 'margin: .inf'), 'tumors[0].margin'),
    ('nan-start', text_replaced('start: [0.0075, 0.0, 0.03]', 'start: [.nan, 0.0, 0.03]'),
     'start[0]'),
    ('minus-inf-center',
     text_replaced('center: [0.0, 0.02, 0.03]', 'center: [0.0, -.inf, 0.03]'),
     'tumors[1].center[1]'),
    ('nan-alpha', text_replaced('alpha: 0.5', 'alpha: .nan'), 'alpha'),
    ('nan-clearance', text_replaced('clearance: 0.0005', 'clearance: .NaN'),
     'tumors[0].marking.clearance'),
    # out-of-range numbers
    ('zero-margin', text_replaced('margin: 0.003', 'margin: 0.0'), 'tumors[0].margin'),
    ('negative-margin', text_replaced('margin: 0.003', 'margin: -0.003'), 'tumors[0].margin'),
    ('zero-speed', text_replaced('speed: 0.002', 'speed: 0'), 'speed'),
    ('negative-duration', text_replaced('duration: 12.0', 'duration: -1.0'), 'duration'),
    ('zero-alpha', text_replaced('alpha: 0.5', 'alpha: 0'), 'alpha'),
    ('negative-clearance', text_replaced('clearance: 0.0005', 'clearance: -0.0001'),
     'tumors[0].marking.clearance'),
    ('zero-normal', text_replaced('normal: [0.0, 0.0, 1.0]', 'normal: [0.0, 0.0, 0.0]'),
     'tumors[0].marking.normal'),
    ('count-two', text_replaced('count: 6', 'count: 2'), 'tumors[0].marking.count'),
    ('count-zero', text_replaced('count: 6', 'count: 0'), 'tumors[0].marking.count'),
    ('two-points', edited(_two_point_list), 'tumors[0].marking.points'),
    ('after-equals-count', text_replaced('{after: 1,', '{after: 6,'),
     'tumors[0].marking.unsafe[0].after'),
    ('after-negative', text_replaced('{after: 1,', '{after: -1,'),
     'tumors[0].marking.unsafe[0].after'),
    # geometric consistency
    ('start-inside-margin',
     text_replaced('start: [0.0075, 0.0, 0.03]', 'start: [0.001, 0.001, 0.03]'), 'start'),
    ('start-inside-second-margin',
     text_replaced('start: [0.0075, 0.0, 0.03]', 'start: [0.0, 0.0195, 0.03]'), 'start'),
    ('duplicate-tumor-names', edited(_duplicate_names), 'tumors[1].name'),
    ('depth-unknown-tumor', text_replaced('tumor: target', 'tumor: nobody'), 'depth.tumor'),
    ('depth-preserved-tumor', text_replaced('tumor: target', 'tumor: other'), 'depth.tumor'),
    ('depth-radius-equals-margin', text_replaced('radius: 0.0045', 'radius: 0.003'),
     'depth.radius'),
    ('depth-radius-below-margin', text_replaced('radius: 0.0045', 'radius: 0.002'),
     'depth.radius'),
    ('marking-on-preserved-tumor', edited(_marking_on_preserved), 'tumors[1].marking'),
    # marking shape
    ('points-and-count', edited(_points_and_count), 'tumors[0].marking'),
    ('neither-points-nor-count', edited(_neither_points_nor_count), 'tumors[0].marking'),
    ('points-with-clearance', edited(_points_with_clearance),
     'tumors[0].marking.clearance'),
    # unknown fields (typos)
    ('typo-top-level', text_replaced('alpha: 0.5', 'aplha: 0.5'), 'aplha'),
    ('typo-tumor', text_replaced('margin: 0.002', 'margn: 0.002'), 'tumors[1].margn'),
    ('typo-marking', text_replaced('clearance: 0.0005', 'clearence: 0.0005'),
     'tumors[0].marking.clearence'),
    ('typo-unsafe', text_replaced('{after: 1,', '{afterr: 1,'),
     'tumors[0].marking.unsafe[0].afterr'),
    ('typo-depth', text_replaced('radius: 0.0045', 'radious: 0.0045'), 'depth.radious'),
    # YAML level
    ('duplicate-key', text_replaced('speed: 0.002', 'speed: 0.002\nspeed: 0.004'), '<yaml>'),
    ('duplicate-nested-key', text_replaced('margin: 0.003', 'margin: 0.003\n    margin: 0.004'),
     '<yaml>'),
    ('yaml-syntax-error', text_replaced('start: [0.0075, 0.0, 0.03]', 'start: [0.01, 0.0, 0.03'),
     '<yaml>'),
    ('yaml-bad-indent', text_replaced('    margin: 0.003', '  margin: 0.003'), '<yaml>'),
]


def test_base_scenario_is_valid(tmp_path):
    """Check that the template of the malformed cases is itself accepted."""
    path = tmp_path / 'base.yaml'
    path.write_text(BASE_YAML, encoding='utf-8')
    scenario = load_scenario(path)
    assert scenario.name == 'base'
    assert scenario.source == str(path)
    assert [t.name for t in scenario.tumors] == ['target', 'other']


@pytest.mark.parametrize(('text', 'field'), [case[1:] for case in MALFORMED],
                         ids=[case[0] for case in MALFORMED])
def test_malformed_file_is_rejected_naming_file_and_field(tmp_path, text, field):
    """Reject a malformed file with one ScenarioError naming the file and the field."""
    path = tmp_path / 'bad.yaml'
    path.write_text(text, encoding='utf-8')
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    error = info.value
    assert type(error) is ScenarioError
    assert error.field == field
    assert error.source == str(path)
    assert str(error) == f'{path}: {field}: {error.problem}'
    assert str(path) in str(error)
    assert error.problem


HUGE_INTEGER = '1' + '0' * 400  # a valid YAML int that no float can hold


@pytest.mark.parametrize(('old', 'new', 'field'), [
    ('speed: 0.002', f'speed: {HUGE_INTEGER}', 'speed'),
    ('start: [0.0075, 0.0, 0.03]', f'start: [{HUGE_INTEGER}, 0.0, 0.03]', 'start[0]'),
], ids=['speed', 'start'])
def test_integer_too_large_for_a_float_is_rejected(tmp_path, old, new, field):
    """Reject an integer beyond float range with a ScenarioError, not an OverflowError."""
    path = tmp_path / 'huge.yaml'
    path.write_text(text_replaced(old, new), encoding='utf-8')
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert info.value.field == field
    assert str(path) in str(info.value)


def test_duplicate_key_message_names_the_key(tmp_path):
    """Name the duplicated key and its line in the duplicate-key message."""
    path = tmp_path / 'dup.yaml'
    path.write_text(text_replaced('speed: 0.002', 'speed: 0.002\nspeed: 0.004'), 'utf-8')
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert "'speed'" in info.value.problem
    assert 'line 5' in info.value.problem


def test_missing_file_is_rejected(tmp_path):
    """Reject a path that does not exist with field '<file>' and the path in the message."""
    path = tmp_path / 'nowhere' / 'missing.yaml'
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert info.value.field == '<file>'
    assert info.value.source == str(path)
    assert str(path) in str(info.value)
    assert 'scenario1' in info.value.problem  # lists the bundled scenarios


def test_unknown_bundled_name_is_rejected():
    """Reject a bundled name that does not exist."""
    with pytest.raises(ScenarioError) as info:
        load_scenario('scenario99')
    assert info.value.field == '<file>'
    assert 'scenario99' in str(info.value)


def test_scenario_error_is_a_value_error():
    """Format ScenarioError as 'source: field: problem', keep its parts, derive from EsdError."""
    from esd_ros.contract.errors import EsdError

    error = ScenarioError('file.yaml', 'speed', 'must be > 0')
    assert isinstance(error, ValueError)
    assert isinstance(error, EsdError)
    assert str(error) == 'file.yaml: speed: must be > 0'
    assert (error.source, error.field, error.problem) == ('file.yaml', 'speed', 'must be > 0')


def test_parse_scenario_uses_given_source():
    """Name the given source in errors of parse_scenario and scenario_from_dict."""
    with pytest.raises(ScenarioError, match=r'^/scenario: speed: '):
        parse_scenario(text_replaced('speed: 0.002', 'speed: -1'), source='/scenario')
    data = base_data()
    data['speed'] = 'x'
    with pytest.raises(ScenarioError, match=r'^topic: speed: '):
        scenario_from_dict(data, source='topic')


@pytest.mark.parametrize(('text', 'field'), [case[1:] for case in BOUNDED],
                         ids=[case[0] for case in BOUNDED])
def test_out_of_bounds_or_infeasible_file_is_rejected(tmp_path, text, field):
    """Refuse values beyond the bounds and what the robot cannot do: one short line, the field."""
    path = tmp_path / 'bad.yaml'
    path.write_text(text, encoding='utf-8')
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    error = info.value
    assert error.field == field, str(error)
    assert str(error) == f'{path}: {field}: {error.problem}'
    assert '\n' not in str(error) and '\x00' not in str(error)
    assert len(error.problem) <= MAX_PROBLEM_CHARS


def _nested(depth, inner=''):
    return '[' * depth + inner + ']' * depth


def _alias_bomb(levels=9, width=9):
    """Billion laughs: level k is `width` aliases of level k - 1 (width**levels strings)."""
    lines = [f'l0: &l0 [{", ".join(["lol"] * width)}]']
    lines += [f'l{k}: &l{k} [{", ".join([f"*l{k - 1}"] * width)}]' for k in range(1, levels + 1)]
    return '\n'.join(lines) + f'\nname: *l{levels}\n'


def _deepening_chain(links=10):
    """Each alias nests its target one level deeper: shallow text, deep data."""
    lines = [f'a0: &a0 {_nested(MAX_YAML_DEPTH - 5, "x")}']
    lines += [f'a{k}: &a{k} [*a{k - 1}]' for k in range(1, links)]
    return '\n'.join(lines) + '\n'


# (id, YAML text): documents the bounded loader refuses as '<yaml>' before anything is built
HOSTILE_YAML = [
    ('deep-flow-nesting', f'name: base\nstart: {_nested(100_000)}\n'),
    ('deep-block-nesting', 'name: base\nstart:\n' + ''.join(
        f'{" " * (2 * level)}- \n' for level in range(1, 200))),
    ('nested-just-above-the-bound', f'name: base\nstart: {_nested(MAX_YAML_DEPTH)}\n'),
    ('alias-bomb', _alias_bomb()),
    ('alias-deepening-chain', _deepening_chain()),
    ('recursive-alias', 'name: base\nstart: &loop [0.0, *loop, 0.03]\n'),
    ('undefined-alias', 'name: *nowhere\n'),
    ('unhashable-key', '? [1, 2]\n: 3\n'),
    ('huge-integer', 'name: base\nspeed: ' + '9' * 5000 + '\n'),
    ('nul-byte', 'name: ba\x00se\n'),
    ('two-documents', f'{BASE_YAML}---\n{BASE_YAML}'),
    ('too-many-nodes', 'name: [' + ', '.join(['1'] * MAX_YAML_NODES) + ']\n'),
]


@pytest.mark.parametrize('text', [case[1] for case in HOSTILE_YAML],
                         ids=[case[0] for case in HOSTILE_YAML])
def test_hostile_yaml_is_refused_quickly_on_one_line(text):
    """Refuse deep nests, alias bombs, recursive aliases and odd values as '<yaml>', fast."""
    started = time.monotonic()
    with pytest.raises(ScenarioError) as info:
        parse_scenario(text, source='hostile.yaml')
    assert time.monotonic() - started < HOSTILE_DEADLINE_S
    assert info.value.field == '<yaml>', str(info.value)
    assert str(info.value).startswith('hostile.yaml: <yaml>: not ')
    assert '\n' not in str(info.value) and len(str(info.value)) <= 2 * MAX_PROBLEM_CHARS


def test_nesting_at_the_bound_still_parses_to_a_schema_error():
    """Accept MAX_YAML_DEPTH levels in the YAML layer: the schema then names the field."""
    with pytest.raises(ScenarioError) as info:
        parse_scenario(f'name: base\nstart: {_nested(MAX_YAML_DEPTH - 1)}\n')
    assert info.value.field == 'start'


def test_a_plain_alias_is_accepted():
    """Use an anchor and an alias the ordinary way (the depth shell names its tumor by alias)."""
    text = text_replaced('name: target', 'name: &t target').replace('tumor: target', 'tumor: *t')
    scenario = parse_scenario(text)
    assert scenario.depth.tumor == 'target'


def test_a_type_error_in_a_huge_value_quotes_only_its_start(tmp_path):
    """Name the field and quote at most MAX_REPR_CHARS of a huge wrong value, quickly."""
    path = tmp_path / 'huge.yaml'
    huge = '[' + ', '.join(['x' * 100] * 5000) + ']'  # 0.5 MB, within the node bound
    path.write_text(text_replaced('name: base', f'name: {huge}'), encoding='utf-8')
    started = time.monotonic()
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert time.monotonic() - started < HOSTILE_DEADLINE_S
    assert info.value.field == 'name'
    assert len(info.value.problem) < MAX_REPR_CHARS + 40, info.value.problem


def test_file_larger_than_the_cap_is_refused_unread(tmp_path):
    """Refuse a file above MAX_SCENARIO_FILE_BYTES as '<file>' before parsing it."""
    path = tmp_path / 'big.yaml'
    path.write_text(BASE_YAML + '#' * MAX_SCENARIO_FILE_BYTES, encoding='utf-8')
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert info.value.field == '<file>'
    assert 'larger than' in info.value.problem
    with pytest.raises(ScenarioError) as info:
        parse_scenario(BASE_YAML + '#' * MAX_SCENARIO_FILE_BYTES)
    assert info.value.field == '<yaml>'


def test_unreadable_paths_are_scenario_errors(tmp_path):
    """Refuse a NUL in the path, a directory and a file that is not UTF-8, as '<file>'."""
    binary = tmp_path / 'binary.yaml'
    binary.write_bytes(b'name: \xff\xfe\n')
    for path in (f'{tmp_path}/bad\x00name.yaml', tmp_path, binary):
        with pytest.raises(ScenarioError) as info:
            load_scenario(path)
        assert info.value.field == '<file>'
        assert '\x00' not in str(info.value)


def test_with_overrides_applies_the_bounds():
    """Refuse an override beyond the bounds like the same value in the file."""
    scenario = load_scenario('scenario1')
    for overrides, field in (({'alpha': 5000.0}, 'alpha'), ({'duration': 1e300}, 'duration')):
        with pytest.raises(ScenarioError) as info:
            scenario.with_overrides(**overrides)
        assert info.value.field == field


def test_check_feasible_refuses_what_scenario_from_dict_accepts():
    """Keep the two layers apart: the schema accepts overlapping tumors, check_feasible not."""
    data = base_data()
    _overlapping_tumors(data)
    scenario = scenario_from_dict(data, source='layers.yaml')
    with pytest.raises(ScenarioError, match=r'^layers\.yaml: tumors\[1\]\.center: '):
        check_feasible(scenario)
    assert check_feasible(load_scenario('scenario4')) == load_scenario('scenario4')


# ---------------------------------------------------------------- bundled scenarios


@pytest.mark.parametrize('name', BUNDLED)
def test_bundled_scenario_loads_by_name_and_path(name):
    """Load each bundled scenario by name and by path, with the same content."""
    by_name = load_scenario(name)
    path = REPO_ROOT / 'config' / 'scenarios' / f'{name}.yaml'
    by_path = load_scenario(path)
    assert by_name.name == name
    assert by_name.to_dict() == by_path.to_dict()
    assert resolve_scenario_path(name).name == f'{name}.yaml'
    assert resolve_scenario_path(name).is_file()
    assert by_name.speed > 0
    assert by_name.removed_tumors


def test_scenario1_has_one_tumor_with_two_unsafe_insertions():
    """Check scenario1: one removed tumor, two unsafe insertions inside its margin."""
    scenario = load_scenario('scenario1')
    assert len(scenario.tumors) == 1
    tumor = scenario.tumors[0]
    assert tumor.remove
    assert len(tumor.marking.unsafe) == 2
    for insertion in tumor.marking.unsafe:
        assert math.dist(insertion.point, tumor.center) < tumor.margin
    assert scenario.alpha == pytest.approx(0.4)
    assert scenario.depth is None


@pytest.mark.parametrize('name', ['scenario2', 'scenario3'])
def test_scenarios_2_and_3_have_close_preserved_tumor(name):
    """Check scenarios 2 and 3: a preserved tumor within 2 mm margin gap of the target."""
    scenario = load_scenario(name)
    removed = scenario.removed_tumors
    preserved = [tumor for tumor in scenario.tumors if not tumor.remove]
    assert len(removed) == 1
    assert len(preserved) == 1
    target, kept = removed[0], preserved[0]
    assert kept.marking is None
    gap = math.dist(target.center, kept.center) - target.margin - kept.margin
    assert 0.0 < gap <= 2 * MM
    assert scenario.alpha == pytest.approx(0.4)
    assert scenario.depth is None


def test_scenario4_has_depth_shell_and_alpha_1_5():
    """Check scenario4: depth shell around the removed tumor and alpha 1.5."""
    scenario = load_scenario('scenario4')
    assert scenario.alpha == pytest.approx(1.5)
    assert scenario.depth is not None
    tumor = scenario.tumor(scenario.depth.tumor)
    assert tumor.remove
    assert scenario.depth.radius > tumor.margin
    assert scenario.depth.radius == pytest.approx(0.0045)


def test_tumor_lookup_raises_key_error_for_unknown_name():
    """Raise KeyError when looking up a tumor that does not exist."""
    scenario = load_scenario('scenario3')
    assert scenario.tumor('preserved').margin == pytest.approx(0.0025)
    with pytest.raises(KeyError):
        scenario.tumor('nobody')


# ---------------------------------------------------------------- round trips and overrides


@pytest.mark.parametrize('name', BUNDLED)
def test_bundled_scenario_round_trips_through_yaml(name):
    """Round-trip each bundled scenario through to_yaml and parse_scenario."""
    scenario = load_scenario(name)
    again = parse_scenario(scenario.to_yaml(), source=scenario.source)
    assert again.to_dict() == scenario.to_dict()
    assert again == scenario


def test_to_dict_fills_in_defaults():
    """Write the default clearance and normal of an auto circle into to_dict."""
    data = base_data()
    marking = data['tumors'][0]['marking']
    del marking['clearance']
    del marking['normal']
    scenario = scenario_from_dict(data)
    out = scenario.to_dict()['tumors'][0]['marking']
    assert out['clearance'] == DEFAULT_CLEARANCE
    assert out['normal'] == list(DEFAULT_NORMAL)
    assert scenario.source == '<memory>'


def test_explicit_points_round_trip():
    """Round-trip a scenario with explicit marking points."""
    data = base_data()
    _marking_points_instead_of_count(data)
    scenario = scenario_from_dict(data)
    assert scenario.tumors[0].marking.points is not None
    assert scenario.tumors[0].marking.count is None
    again = parse_scenario(scenario.to_yaml())
    assert again.to_dict() == scenario.to_dict()
    assert 'count' not in again.to_dict()['tumors'][0]['marking']


def test_with_overrides_applies_alpha_and_duration():
    """Apply alpha and duration overrides and keep everything else."""
    scenario = load_scenario('scenario3')
    effective = scenario.with_overrides(alpha=1.25, duration=7.5)
    assert effective.alpha == 1.25
    assert effective.duration == 7.5
    assert scenario.alpha == pytest.approx(0.4)
    assert scenario.duration is None
    expected = scenario.to_dict()
    expected['alpha'] = 1.25
    expected['duration'] = 7.5
    assert effective.to_dict() == expected
    assert parse_scenario(effective.to_yaml()).to_dict() == expected


def test_with_overrides_none_keeps_values():
    """Keep the file's values when no override is given."""
    scenario = load_scenario('scenario4')
    assert scenario.with_overrides().to_dict() == scenario.to_dict()
    assert scenario.with_overrides(duration=3.0).alpha == pytest.approx(1.5)


@pytest.mark.parametrize(
    ('overrides', 'field'),
    [
        ({'alpha': -1.0}, 'alpha'),
        ({'alpha': 0.0}, 'alpha'),
        ({'alpha': math.nan}, 'alpha'),
        ({'alpha': math.inf}, 'alpha'),
        ({'duration': -1.0}, 'duration'),
        ({'duration': 0.0}, 'duration'),
        ({'duration': math.nan}, 'duration'),
    ],
)
def test_with_overrides_revalidates(overrides, field):
    """Reject invalid overrides with a ScenarioError naming the overridden field."""
    scenario = load_scenario('scenario1')
    with pytest.raises(ScenarioError) as info:
        scenario.with_overrides(**overrides)
    assert info.value.field == field
    assert scenario.source in str(info.value)


# ---------------------------------------------------------------- hypothesis: valid scenarios

finite = {'allow_nan': False, 'allow_infinity': False}
name_text = st.text(
    alphabet=st.characters(codec='ascii', categories=('L', 'N', 'P', 'Zs')),
    min_size=1, max_size=12,
).filter(lambda text: text.strip())
scenario_names = st.from_regex(r'[A-Za-z0-9_][A-Za-z0-9_.-]{0,11}', fullmatch=True)
unit_component = st.floats(-1.0, 1.0, **finite)
normals = st.tuples(unit_component, unit_component, unit_component).filter(
    lambda v: math.hypot(*v) > 0.1
)

# Feasible by construction: one tumor per row, rows 8 mm apart along y (centres >= 7 mm apart,
# margins <= 2 mm, loops within 3.5 mm of their centre), the start beside them at x = -7 mm:
# every point inside the operating box (|x| <= 4.5 mm, |y| <= 12 mm near z = 0.03 m).
TUMOR_ROWS_Y = (-0.008, 0.0, 0.008)  # m
START_X = -0.007  # m
MAX_LOOP_RADIUS = 0.0035  # m: margin <= 2 mm plus clearance <= 1.5 mm
# Explicit points and unsafe insertions sit at least this fraction of the margin from the centre
# (check_feasible refuses marking points at a centre).
INSIDE_FRACTION = (0.3, 0.9)


def _offset(draw, low, high):
    """Draw a vector of random direction and a length in [low, high]."""
    direction = np.asarray(draw(normals))
    length = draw(st.floats(low, high, **finite))
    return direction / np.linalg.norm(direction) * length


@st.composite
def tumor_dicts(draw, index):
    center = [
        draw(st.floats(-0.001, 0.001, **finite)),
        TUMOR_ROWS_Y[index] + draw(st.floats(-0.0005, 0.0005, **finite)),
        0.03 + draw(st.floats(-0.002, 0.002, **finite)),
    ]
    margin = draw(st.floats(0.0005, 0.002, **finite))
    remove = draw(st.booleans())
    tumor = {'center': center, 'margin': margin, 'remove': remove}
    if not remove:
        return tumor, {'center': center, 'margin': margin, 'remove': False}, []
    if draw(st.booleans()):
        count = draw(st.integers(3, 16))
        marking = {'count': count}
        expected = {'count': count, 'clearance': DEFAULT_CLEARANCE,
                    'normal': list(DEFAULT_NORMAL)}
        if draw(st.booleans()):
            marking['clearance'] = expected['clearance'] = draw(st.floats(0.0, 0.0015, **finite))
        if draw(st.booleans()):
            marking['normal'] = expected['normal'] = list(draw(normals))
        unsafe = [
            {'after': draw(st.integers(0, count - 1)),
             'point': [float(c + o) for c, o in zip(
                 center, _offset(draw, *(f * margin for f in INSIDE_FRACTION)), strict=True)]}
            for _ in range(draw(st.integers(0, 3)))
        ]
        if unsafe:
            marking['unsafe'] = expected['unsafe'] = unsafe
        loop = [margin + expected['clearance']]
    else:
        count = draw(st.integers(3, 8))
        step = 2 * math.pi / count
        points = []
        for point in range(count):
            angle = point * step + draw(st.floats(-0.2 * step, 0.2 * step, **finite))
            radius = draw(st.floats(0.3 * margin, 1.5 * margin + 0.0005, **finite))
            points.append([center[0] + radius * math.cos(angle),
                           center[1] + radius * math.sin(angle),
                           center[2] + draw(st.floats(-0.0005, 0.0005, **finite))])
        marking = {'points': points}
        expected = {'points': points}
        loop = [math.dist(point, center) for point in points]
    tumor['marking'] = marking
    return tumor, {'center': center, 'margin': margin, 'remove': True, 'marking': expected}, loop


@st.composite
def scenario_dicts(draw):
    """Return (file data, the to_dict() the parsed scenario must produce)."""
    names = draw(st.lists(name_text, min_size=1, max_size=3, unique=True))
    data = {'name': draw(scenario_names)}
    expected = {'name': data['name']}
    if draw(st.booleans()):
        data['description'] = expected['description'] = draw(name_text)
    start = [START_X, draw(st.floats(-0.01, 0.01, **finite)), 0.03]
    data['start'] = expected['start'] = start
    data['speed'] = expected['speed'] = draw(st.floats(5e-4, 0.01, **finite))
    if draw(st.booleans()):
        data['duration'] = expected['duration'] = draw(st.floats(0.1, 100.0, **finite))
    if draw(st.booleans()):
        data['alpha'] = expected['alpha'] = draw(st.floats(0.01, 10.0, **finite))
    data['tumors'] = []
    expected['tumors'] = []
    loops = {}
    for index, name in enumerate(names):
        tumor, tumor_expected, loop = draw(tumor_dicts(index))
        data['tumors'].append({'name': name, **tumor})
        expected['tumors'].append({'name': name, **tumor_expected})
        loops[name] = loop
    removed = [tumor for tumor in data['tumors'] if tumor['remove']]
    if removed and draw(st.booleans()):
        tumor = draw(st.sampled_from(removed))
        # outside the margin and every (non-inserted) marking point: the shell contains the loop
        inner = max([tumor['margin'], *loops[tumor['name']]])
        radius = inner + draw(st.floats(1e-5, 0.003, **finite))
        data['depth'] = expected['depth'] = {'tumor': tumor['name'], 'radius': radius}
    return data, expected


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenario_dicts())
def test_random_valid_scenarios_parse_and_round_trip(pair):
    """Parse random valid scenarios and round-trip them through to_yaml."""
    data, expected = pair
    text = yaml.safe_dump(copy.deepcopy(data), sort_keys=False)
    scenario = parse_scenario(text, source='random.yaml')
    assert isinstance(scenario, Scenario)
    assert scenario.to_dict() == expected
    again = parse_scenario(scenario.to_yaml(), source='random.yaml')
    assert again.to_dict() == scenario.to_dict()
    assert again == scenario
    assert [t.name for t in scenario.removed_tumors] == [
        t['name'] for t in data['tumors'] if t['remove']
    ]


def test_a_recorded_scenario_keeps_the_schema_but_not_the_run_bounds():
    """Accept a recorded alpha beyond today's loop bound; still refuse a schema violation."""
    from esd_ros.core.scenario import parse_recorded_scenario

    fast = text_replaced('alpha: 0.5', 'alpha: 40.0')
    with pytest.raises(ScenarioError, match=r'^bag: alpha: must be <= '):
        parse_scenario(fast, source='bag')
    assert parse_recorded_scenario(fast, source='bag').alpha == 40.0
    with pytest.raises(ScenarioError, match=r'^bag: alpha: must be > 0 1/s, got -1.0$'):
        parse_recorded_scenario(text_replaced('alpha: 0.5', 'alpha: -1.0'), source='bag')


def test_an_unknown_field_is_named_before_the_field_it_misspells():
    """Name the typo, not the required field it leaves missing, and count the rest."""
    with pytest.raises(ScenarioError) as info:
        parse_scenario(text_replaced('margin: 0.002', 'margn: 0.002'), source='typo.yaml')
    assert str(info.value) == ('typo.yaml: tumors[1].margn: unknown field (allowed: center, '
                               'margin, marking, name, remove) (+1 more)')

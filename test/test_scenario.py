"""Tests of esd_ros.model.scenario: bundled scenarios, round trips and every rejection path."""

import copy
import math
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
import pytest
import yaml

from esd_ros.model.scenario import (
    DEFAULT_CLEARANCE,
    DEFAULT_NORMAL,
    Scenario,
    ScenarioError,
    load_scenario,
    parse_scenario,
    resolve_scenario_path,
    scenario_from_dict,
)

REPO_ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ('scenario1', 'scenario2', 'scenario3', 'scenario4')
MM = 1e-3

# A valid scenario that every malformed case below is one edit away from.
BASE_YAML = '''\
name: base
description: "a valid scenario"
start: [0.01, 0.0, 0.03]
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
    ('two-element-start', text_replaced('start: [0.01, 0.0, 0.03]', 'start: [0.01, 0.0]'),
     'start'),
    ('four-element-center',
     text_replaced('center: [0.0, 0.0, 0.03]', 'center: [0.0, 0.0, 0.03, 0.0]'),
     'tumors[0].center'),
    ('string-start', text_replaced('start: [0.01, 0.0, 0.03]', 'start: "0.01 0 0.03"'),
     'start'),
    ('string-in-start', text_replaced('start: [0.01, 0.0, 0.03]', 'start: [0.01, x, 0.03]'),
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
    ('nan-start', text_replaced('start: [0.01, 0.0, 0.03]', 'start: [.nan, 0.0, 0.03]'),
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
     text_replaced('start: [0.01, 0.0, 0.03]', 'start: [0.001, 0.001, 0.03]'), 'start'),
    ('start-inside-second-margin',
     text_replaced('start: [0.01, 0.0, 0.03]', 'start: [0.0, 0.0195, 0.03]'), 'start'),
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
    ('yaml-syntax-error', text_replaced('start: [0.01, 0.0, 0.03]', 'start: [0.01, 0.0, 0.03'),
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
    ('start: [0.01, 0.0, 0.03]', f'start: [{HUGE_INTEGER}, 0.0, 0.03]', 'start[0]'),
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
    """Format ScenarioError as 'source: field: problem' and keep its parts."""
    error = ScenarioError('file.yaml', 'speed', 'must be > 0')
    assert isinstance(error, ValueError)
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
unit_component = st.floats(-1.0, 1.0, **finite)
normals = st.tuples(unit_component, unit_component, unit_component).filter(
    lambda v: math.hypot(*v) > 0.1
)

TUMOR_SPACING = 0.05  # m between tumor centres along x: far apart for every margin below


@st.composite
def tumor_dicts(draw, index):
    center = [
        index * TUMOR_SPACING + draw(st.floats(-0.002, 0.002, **finite)),
        draw(st.floats(-0.01, 0.01, **finite)),
        draw(st.floats(0.02, 0.05, **finite)),
    ]
    margin = draw(st.floats(0.0005, 0.005, **finite))
    remove = draw(st.booleans())
    tumor = {'center': center, 'margin': margin, 'remove': remove}
    if not remove:
        return tumor, {'center': center, 'margin': margin, 'remove': False}
    if draw(st.booleans()):
        count = draw(st.integers(3, 16))
        marking = {'count': count}
        expected = {'count': count, 'clearance': DEFAULT_CLEARANCE,
                    'normal': list(DEFAULT_NORMAL)}
        if draw(st.booleans()):
            marking['clearance'] = expected['clearance'] = draw(st.floats(0.0, 0.002, **finite))
        if draw(st.booleans()):
            marking['normal'] = expected['normal'] = list(draw(normals))
        unsafe = draw(st.lists(
            st.fixed_dictionaries({
                'after': st.integers(0, count - 1),
                'point': st.tuples(*(st.floats(-0.001, 0.001, **finite),) * 3).map(
                    lambda offset: [c + o for c, o in zip(center, offset, strict=True)]),
            }),
            max_size=3,
        ))
        if unsafe:
            marking['unsafe'] = expected['unsafe'] = unsafe
    else:
        points = draw(st.lists(
            st.tuples(*(st.floats(-0.01, 0.01, **finite),) * 3).map(
                lambda offset: [c + o for c, o in zip(center, offset, strict=True)]),
            min_size=3, max_size=8,
        ))
        marking = {'points': points}
        expected = {'points': points}
    tumor['marking'] = marking
    return tumor, {'center': center, 'margin': margin, 'remove': True, 'marking': expected}


@st.composite
def scenario_dicts(draw):
    """Return (file data, the to_dict() the parsed scenario must produce)."""
    names = draw(st.lists(name_text, min_size=1, max_size=3, unique=True))
    data = {'name': draw(name_text)}
    expected = {'name': data['name']}
    if draw(st.booleans()):
        data['description'] = expected['description'] = draw(name_text)
    start = [-TUMOR_SPACING, draw(st.floats(-0.01, 0.01, **finite)), 0.03]
    data['start'] = expected['start'] = start
    data['speed'] = expected['speed'] = draw(st.floats(1e-4, 0.01, **finite))
    if draw(st.booleans()):
        data['duration'] = expected['duration'] = draw(st.floats(0.1, 100.0, **finite))
    if draw(st.booleans()):
        data['alpha'] = expected['alpha'] = draw(st.floats(0.01, 10.0, **finite))
    data['tumors'] = []
    expected['tumors'] = []
    for index, name in enumerate(names):
        tumor, tumor_expected = draw(tumor_dicts(index))
        data['tumors'].append({'name': name, **tumor})
        expected['tumors'].append({'name': name, **tumor_expected})
    removed = [tumor for tumor in data['tumors'] if tumor['remove']]
    if removed and draw(st.booleans()):
        tumor = draw(st.sampled_from(removed))
        radius = tumor['margin'] + draw(st.floats(1e-5, 0.005, **finite))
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

"""
`esd verify` cannot be fooled: bags altered after a real run are never certified SAFE.

Each bad bag starts from a real recording (the committed scenario 1 reference bag, or a short
lockstep graph run of this module), rewritten with the `mcap` library's writer with messages
altered, dropped or added; each is judged through the command line and the verdict, exit status
and reasons are checked.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
import json
import math
from pathlib import Path
import shutil
import struct

from conftest import REPO_ROOT
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from test_bag_reader import cut_bag, pose_message
import yaml

from esd_ros.bags.reader import BagReader
from esd_ros.cli import main as esd_main
from esd_ros.contract.exit_codes import (
    EXIT_BAD_INPUT,
    EXIT_INCOMPLETE,
    EXIT_SAFE,
    EXIT_TASK_NOT_DONE,
    EXIT_UNSAFE,
    EXIT_UNVERIFIABLE,
)
from esd_ros.core.scenario import ScenarioError, load_scenario, parse_scenario

TYPESTORE = get_typestore(Stores.ROS2_KILTED)
REFERENCE = REPO_ROOT / 'bags' / 'reference' / 'scenario1'
REFERENCE_SAMPLES = 15680        # /ee_pose messages of the scenario 1 reference bag
REFERENCE_DURATION = '15.678'    # s, the planner's default run length of scenario 1
POSE_TYPE = 'geometry_msgs/msg/PoseStamped'
STRING_TYPE = 'std_msgs/msg/String'
EVENT_TYPE = 'rcl_interfaces/msg/ParameterEvent'
DIAGNOSTICS_TYPE = 'diagnostic_msgs/msg/DiagnosticArray'
PARAMETER_DOUBLE = 3             # rcl_interfaces/ParameterType PARAMETER_DOUBLE
NS_PER_MS = 1_000_000
NS_PER_S = 1_000_000_000
DIP_M = 10e-6                    # 10 um into the margin
CDR_STAMP = struct.Struct('<iI')  # after the 4-byte CDR header
# In a PoseStamped of frame 'base_link': CDR header 4, stamp 8, frame_id 4 + 10, padding to 28,
# then position x, y, z (little-endian doubles): the byte holding the sign of z.
POSITION_Z_SIGN_BYTE = 28 + 2 * 8 + 7
SIGN_BIT = 0x80
LIVE_SWITCH_TICK = 300
LIVE_ALPHA = 1.0
LIVE_KD = [0.3, 4.5e-05, 1.2e-05]

Message = tuple[str, str, int, bytes]   # topic, type, record time, serialized


def _stamp_ns(data: bytes) -> int:
    sec, nanosec = CDR_STAMP.unpack_from(data, 4)
    return sec * NS_PER_S + nanosec


def _position(data: bytes) -> np.ndarray:
    point = TYPESTORE.deserialize_cdr(data, POSE_TYPE).pose.position
    return np.array([point.x, point.y, point.z])


def _pose(stamp_ns: int, position: Iterable[float]) -> bytes:
    return TYPESTORE.serialize_cdr(pose_message(stamp_ns, list(position)), POSE_TYPE)


def _messages(source: Path) -> list[Message]:
    reader = BagReader(source)
    raw = list(reader.messages())
    return [(m.topic, reader.topics[m.topic].type_name, m.log_time_ns, m.data) for m in raw]


def rewrite(
    source: Path,
    target: Path,
    alter: Callable[[list[Message]], list[Message]] | None = None,
) -> Path:
    """
    Copy a bag into a bare .mcap (uncompressed, with CRCs), altering its messages on the way.

    :param source: the bag to copy.
    :param target: the .mcap file to write.
    :param alter: takes the messages in file order and returns those to write.
    :return: target.
    """
    messages = _messages(source)
    if alter is not None:
        messages = alter(messages)
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target, 'wb') as stream:
        writer = McapWriter(stream, compression=CompressionType.NONE)
        writer.start(profile='ros2', library='test_verify_certificate')
        channels: dict[str, int] = {}
        for topic, type_name, log_time, data in messages:
            if topic not in channels:
                text, _ = TYPESTORE.generate_msgdef(type_name, ros_version=2)
                schema = writer.register_schema(type_name, 'ros2msg', text.encode())
                channels[topic] = writer.register_channel(topic, 'cdr', schema)
            writer.add_message(channels[topic], log_time, data, log_time)
        writer.finish()
    return target


def map_poses(change: Callable[[int, int, bytes], bytes | None]) -> Callable:
    """
    Build an alteration of /ee_pose: change(index, stamp, data) -> new data, or None to drop.

    :param change: applied to every /ee_pose message.
    :return: the alteration for :func:`rewrite`.
    """
    def alter(messages: list[Message]) -> list[Message]:
        result, index = [], 0
        for topic, type_name, log_time, data in messages:
            if topic == '/ee_pose':
                data = change(index, _stamp_ns(data), data)
                index += 1
                if data is None:
                    continue
            result.append((topic, type_name, log_time, data))
        return result
    return alter


def verify_json(bag: Path, capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, dict]:
    """Run `esd verify BAG --json`; return its exit status and the JSON object."""
    capsys.readouterr()
    status = esd_main(['verify', str(bag), '--json', *args])
    return status, json.loads(capsys.readouterr().out)


def verdict_line(bag: Path, capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """Run `esd verify BAG`; return its exit status and the verdict line."""
    capsys.readouterr()
    status = esd_main(['verify', str(bag), *args])
    return status, capsys.readouterr().out.splitlines()[-1]


def _dip(data: bytes, stamp: int) -> bytes:
    """Move one reference sample 10 um into the target's margin, at the same angle."""
    target = load_scenario('scenario1').tumor('target')
    center = np.asarray(target.center)
    offset = _position(data) - center
    return _pose(stamp, center + (target.margin - DIP_M) * offset / np.linalg.norm(offset))


def _string(text: str) -> bytes:
    return TYPESTORE.serialize_cdr(TYPESTORE.types[STRING_TYPE](data=text), STRING_TYPE)


@pytest.fixture(scope='module')
def reference_copy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Rewrite the reference bag unchanged (what every alteration starts from)."""
    return rewrite(REFERENCE, tmp_path_factory.mktemp('copy') / 'copy.mcap')


def test_a_faithful_copy_is_safe(reference_copy: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    """The rewriting itself changes nothing: SAFE, no reason, every CRC checked."""
    status, verdict = verify_json(reference_copy, capsys)
    assert status == EXIT_SAFE and verdict['verdict'] == 'SAFE' and verdict['reasons'] == []
    integrity = verdict['integrity']
    assert integrity['chunks'] > 0 and integrity['chunks_with_crc'] == integrity['chunks']
    assert integrity['problems'] == []
    assert verdict['coverage']['complete'] and verdict['task']['done']
    assert verdict_line(reference_copy, capsys) == (EXIT_SAFE, 'verdict: SAFE')


def test_every_position_nan_is_unverifiable(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """All /ee_pose positions NaN: nothing can be judged, UNVERIFIABLE (was SAFE)."""
    bag = rewrite(REFERENCE, tmp_path / 'nan.mcap',
                  map_poses(lambda _, stamp, data: _pose(stamp, [math.nan] * 3)))
    status, verdict = verify_json(bag, capsys)
    assert status == EXIT_UNVERIFIABLE and verdict['verdict'] == 'UNVERIFIABLE'
    assert verdict['reasons'][:2] == [
        f'{REFERENCE_SAMPLES} of {REFERENCE_SAMPLES} /ee_pose samples have non-finite (NaN or '
        'inf) positions, first at t = 0.000 s: not judged',
        f'none of the {REFERENCE_SAMPLES} /ee_pose samples can be judged',
    ]
    assert verdict['safe'] is False
    status, line = verdict_line(bag, capsys)
    assert status == EXIT_UNVERIFIABLE and line.startswith('verdict: UNVERIFIABLE (')


def test_a_violation_followed_by_nan_is_unsafe(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    """A finite violation is UNSAFE whatever follows it; the NaN after it is reported too."""
    def change(index: int, stamp: int, data: bytes) -> bytes:
        if index == 5000:
            return _dip(data, stamp)
        return _pose(stamp, [math.nan] * 3) if 5000 < index < 6000 else data

    bag = rewrite(REFERENCE, tmp_path / 'dip-then-nan.mcap', map_poses(change))
    status, verdict = verify_json(bag, capsys)
    assert status == EXIT_UNSAFE and verdict['verdict'] == 'UNSAFE'
    assert verdict['reasons'][0] == (
        'tumor/target: 1 samples with h < -1e-06 m, min -0.0100 mm at t = 5.000 s')
    assert (f'999 of {REFERENCE_SAMPLES} /ee_pose samples have non-finite (NaN or inf) '
            'positions, first at t = 5.001 s: not judged') in verdict['reasons']
    assert 'gap of 1.000 s at t = 5.000 s in /ee_pose' in verdict['reasons']


def test_a_violation_hidden_by_nan_and_inf_is_unverifiable(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The samples of a dip replaced by NaN and inf: no longer SAFE, UNVERIFIABLE."""
    def change(index: int, stamp: int, data: bytes) -> bytes:
        if 5000 <= index < 5005:
            return _pose(stamp, [math.nan, 0.0, 0.032])
        return _pose(stamp, [0.0, math.inf, -math.inf]) if 5005 <= index < 5010 else data

    bag = rewrite(REFERENCE, tmp_path / 'hidden.mcap', map_poses(change))
    status, verdict = verify_json(bag, capsys)
    assert status == EXIT_UNVERIFIABLE
    assert verdict['sample_check']['non_finite'] == 10
    assert verdict['reasons'][0] == (
        f'10 of {REFERENCE_SAMPLES} /ee_pose samples have non-finite (NaN or inf) positions, '
        'first at t = 5.000 s: not judged')
    assert all(constraint['violations'] == 0 for constraint in verdict['constraints'])
    status, line = verdict_line(bag, capsys)
    assert status == EXIT_UNVERIFIABLE and 'first at t = 5.000 s' in line


@pytest.mark.parametrize(('name', 'change', 'reason'), [
    ('far', lambda index, stamp, data: _pose(stamp, [1e3, 0.0, 0.0]) if index == 700 else data,
     f'1 of {REFERENCE_SAMPLES} /ee_pose samples have positions farther than 1 m from the '
     'base, first at t = 0.700 s: not judged'),
    ('backwards', lambda index, stamp, data: _pose(stamp - 2 * NS_PER_MS, _position(data))
     if index == 900 else data,
     f'1 of {REFERENCE_SAMPLES} /ee_pose samples have stamps at or before the sample recorded '
     'before them, first at t = 0.898 s: not judged'),
])
def test_implausible_samples_are_unverifiable(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str], name: str,
                                              change: Callable, reason: str) -> None:
    """A tip 1 km away, a stamp going backwards: UNVERIFIABLE, naming the first."""
    bag = rewrite(REFERENCE, tmp_path / f'{name}.mcap', map_poses(change))
    status, verdict = verify_json(bag, capsys)
    assert status == EXIT_UNVERIFIABLE and verdict['reasons'] == [reason]


def test_ten_milliseconds_of_a_run_are_incomplete(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """/ee_pose covering 10 ms of a 15.7 s run: INCOMPLETE (was SAFE, 'complete')."""
    bag = rewrite(REFERENCE, tmp_path / 'short.mcap',
                  map_poses(lambda _, stamp, data: data if stamp <= 10 * NS_PER_MS else None))
    status, verdict = verify_json(bag, capsys)
    assert status == EXIT_INCOMPLETE and verdict['verdict'] == 'INCOMPLETE'
    assert verdict['reasons'][0] == (
        f"/ee_pose covers 0.000-0.010 s of {REFERENCE_DURATION} s (the planner's default "
        '(path time + 2 s))')
    status, line = verdict_line(bag, capsys)
    assert status == EXIT_INCOMPLETE
    assert line.startswith('verdict: INCOMPLETE (/ee_pose covers 0.000-0.010 s of ')


@pytest.mark.parametrize(('name', 'keep', 'reason'), [
    ('gap', lambda stamp: not 3_200 * NS_PER_MS <= stamp < 4_000 * NS_PER_MS,
     'gap of 0.801 s at t = 3.199 s in /ee_pose'),
    ('late-start', lambda stamp: stamp >= NS_PER_S,
     '/ee_pose starts at t = 1.000 s: the run started at the first /ee_twist stamp'),
])
def test_missing_samples_are_incomplete(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                        name: str, keep: Callable[[int], bool],
                                        reason: str) -> None:
    """A gap of 0.8 s, or the first second missing: INCOMPLETE, saying where."""
    bag = rewrite(REFERENCE, tmp_path / f'{name}.mcap',
                  map_poses(lambda _, stamp, data: data if keep(stamp) else None))
    status, verdict = verify_json(bag, capsys)
    assert status == EXIT_INCOMPLETE and verdict['reasons'][0] == reason


@pytest.mark.parametrize(('forged_margin', 'dip', 'expected', 'violated'), [
    # The real run dips 10 um into its margin; a forged /scenario with a smaller margin,
    # recorded first, would have passed it (the old verifier judged the first).
    (2.5e-3, True, EXIT_UNSAFE, 'real'),
    # Vice versa: the real run is safe, a forged larger margin recorded first is violated.
    (3.5e-3, False, EXIT_UNSAFE, 'forged'),
    # No violation under either: the conflict alone.
    (2.5e-3, False, EXIT_UNVERIFIABLE, None),
])
def test_conflicting_scenarios_are_judged_strictest(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], forged_margin: float, dip: bool,
        expected: int, violated: str | None) -> None:
    """Two different /scenario messages: judged against each, the strictest verdict kept."""
    data = load_scenario('scenario1').to_dict()
    data['name'] = 'scenario1-forged'
    data['tumors'][0]['margin'] = forged_margin
    forged = parse_scenario(json.dumps(data)).to_yaml()

    def alter(messages: list[Message]) -> list[Message]:
        change = map_poses(lambda index, stamp, pose: _dip(pose, stamp)
                           if dip and index == 5000 else pose)
        return [('/scenario', STRING_TYPE, 0, _string(forged)), *change(messages)]

    bag = rewrite(REFERENCE, tmp_path / 'forged.mcap', alter)
    status, verdict = verify_json(bag, capsys)
    assert status == expected
    assert ('2 different /scenario messages (/scenario #1 of 2: scenario1-forged, /scenario #2 '
            'of 2: scenario1): the run is judged against each, the strictest verdict kept'
            ) in verdict['reasons']
    candidates = {c['scenario']: c for c in verdict['scenario_candidates']}
    assert set(candidates) == {'scenario1', 'scenario1-forged'}
    real, fake = candidates['scenario1'], candidates['scenario1-forged']
    assert (real['violations'] > 0, fake['violations'] > 0) == (violated == 'real',
                                                               violated == 'forged')
    if violated is not None:
        label = '/scenario #2 of 2 (scenario1)' if violated == 'real' else \
            '/scenario #1 of 2 (scenario1-forged)'
        assert any(reason.startswith(f'under {label}: tumor/target: ')
                   for reason in verdict['reasons'])
        assert verdict['verdict'] == 'UNSAFE'


def test_a_scenario_file_that_differs_is_unverifiable(
        reference_copy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--scenario FILE unlike the bag's /scenario: judged against both, UNVERIFIABLE."""
    assert verify_json(reference_copy, capsys, '--scenario', 'scenario1')[0] == EXIT_SAFE
    data = load_scenario('scenario1').to_dict()
    data['alpha'] = 1.5
    other = tmp_path / 'other.yaml'
    other.write_text(parse_scenario(json.dumps(data)).to_yaml(), encoding='utf-8')
    status, verdict = verify_json(reference_copy, capsys, '--scenario', str(other))
    assert status == EXIT_UNVERIFIABLE
    assert verdict['reasons'] == [
        f"the scenario given ({other}) differs from the bag's /scenario (scenario1): the run is "
        'judged against each, the strictest verdict kept']
    assert [c['verdict'] for c in verdict['scenario_candidates']] == ['SAFE', 'SAFE']


def test_a_byte_flipped_after_writing_is_unverifiable(
        reference_copy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One bit of one tip position changed in place: the chunk CRC says so, UNVERIFIABLE."""
    bag = tmp_path / 'flipped.mcap'
    data = bytearray(reference_copy.read_bytes())
    poses = [m for m in _messages(reference_copy) if m[0] == '/ee_pose']
    payload = poses[8000][3]
    data[bytes(data).index(payload) + POSITION_Z_SIGN_BYTE] ^= SIGN_BIT
    bag.write_bytes(bytes(data))
    flipped = [m for m in _messages(bag) if m[0] == '/ee_pose'][8000][3]
    assert _position(flipped)[2] == -_position(payload)[2]   # the tip moved 6 cm: a forgery
    status, verdict = verify_json(bag, capsys)
    assert status == EXIT_UNVERIFIABLE and verdict['verdict'] == 'UNVERIFIABLE'
    reasons = verdict['reasons']
    assert reasons[0].startswith('integrity: flipped.mcap: chunk at byte ')
    assert 'CRC mismatch' in reasons[0]
    assert verdict_line(bag, capsys)[0] == EXIT_UNVERIFIABLE


@pytest.mark.parametrize('keep_fraction', [0.05, 0.5])
def test_a_truncated_bag_is_incomplete(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                       keep_fraction: float) -> None:
    """The writer killed (file cut, no metadata.yaml): INCOMPLETE, judged up to the cut."""
    bag = tmp_path / 'cut'
    shutil.copytree(REFERENCE, bag)
    cut_bag(bag, keep_fraction)
    status, verdict = verify_json(bag, capsys)
    assert status == EXIT_INCOMPLETE and verdict['verdict'] == 'INCOMPLETE'
    assert verdict['reasons'][0].startswith('TRUNCATED: no metadata.yaml')
    assert 0 < verdict['samples'] < REFERENCE_SAMPLES
    assert verdict['safe'] is True   # what was read is judged
    status, line = verdict_line(bag, capsys)
    assert status == EXIT_INCOMPLETE and line.startswith('verdict: INCOMPLETE (TRUNCATED: ')


def test_a_tip_that_never_moved_did_not_do_the_task(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Every sample at the start: safe and complete, but TASK_NOT_DONE."""
    start = load_scenario('scenario1').start
    bag = rewrite(REFERENCE, tmp_path / 'still.mcap',
                  map_poses(lambda _, stamp, data: _pose(stamp, start)))
    status, verdict = verify_json(bag, capsys)
    assert status == EXIT_TASK_NOT_DONE and verdict['verdict'] == 'TASK_NOT_DONE'
    assert verdict['reasons'] == [
        'the tip never moved: its path is 0.0000 mm long (at least 0.1 mm expected)',
        'the cut around target was not made: 0.0 deg swept (at least 330 deg expected)',
    ]
    assert verdict['safe'] is True and verdict['coverage']['complete']
    assert verdict_line(bag, capsys)[1].startswith('verdict: TASK_NOT_DONE (the tip never')


def _alpha_event(stamp_ns: int, alpha: float) -> bytes:
    types = TYPESTORE.types
    value = types['rcl_interfaces/msg/ParameterValue'](
        type=PARAMETER_DOUBLE, bool_value=False, integer_value=0, double_value=alpha,
        string_value='', byte_array_value=np.zeros(0, np.uint8),
        bool_array_value=np.zeros(0, bool), integer_array_value=np.zeros(0, np.int64),
        double_array_value=np.zeros(0), string_array_value=[],
    )
    sec, nanosec = divmod(stamp_ns, NS_PER_S)
    event = types[EVENT_TYPE](
        stamp=types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec),
        node='/safety_filter', new_parameters=[], deleted_parameters=[],
        changed_parameters=[types['rcl_interfaces/msg/Parameter'](name='alpha', value=value)],
    )
    return TYPESTORE.serialize_cdr(event, EVENT_TYPE)


def test_alpha_changed_mid_run_is_used_in_the_cbf_check(
        reference_copy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A recorded alpha 0.4 -> 0.01 at t = 3 s: the checks use 0.01 from then on."""
    switch_ns = 3 * NS_PER_S

    def alter(messages: list[Message]) -> list[Message]:
        event = ('/parameter_events', EVENT_TYPE, switch_ns, _alpha_event(switch_ns, 0.01))
        return [*messages, event]

    bag = rewrite(REFERENCE, tmp_path / 'alpha.mcap', alter)
    status, verdict = verify_json(bag, capsys)
    _, constant = verify_json(reference_copy, capsys)
    assert status == EXIT_SAFE   # the CBF condition is reported; h >= 0 decides
    assert [change['name'] for change in verdict['parameter_changes']] == ['alpha']
    command = verdict['constraints'][0]['command_condition']
    before = constant['constraints'][0]['command_condition']
    # The filter kept grad h . xs' >= -0.4 h: judged with 0.01 after t = 3 s it breaks it.
    assert before['violations'] == 0
    assert command['violations'] > 0 and command['worst_time'] >= 3.0
    cbf = verdict['constraints'][0]['cbf_condition']
    assert cbf['violations'] > constant['constraints'][0]['cbf_condition']['violations']
    capsys.readouterr()
    esd_main(['verify', str(bag)])
    out = capsys.readouterr().out
    assert ('parameter change (/parameter_events): alpha 0.4 -> 0.01 at t = 3.000 s by '
            '/safety_filter') in out


def _diagnostics(stamp_ns: int, counters: dict[str, str]) -> bytes:
    types = TYPESTORE.types
    sec, nanosec = divmod(stamp_ns, NS_PER_S)
    status = types['diagnostic_msgs/msg/DiagnosticStatus'](
        level=0, name='esd_ros/safety_filter', message='', hardware_id='esd_ros',
        values=[types['diagnostic_msgs/msg/KeyValue'](key=key, value=value)
                for key, value in counters.items()],
    )
    array = types[DIAGNOSTICS_TYPE](
        header=types['std_msgs/msg/Header'](
            stamp=types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec), frame_id=''),
        status=[status],
    )
    return TYPESTORE.serialize_cdr(array, DIAGNOSTICS_TYPE)


def test_fault_counters_are_reported_per_node(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """The largest foreign_messages / brake_ticks / rejected_inputs per node; verdict kept."""
    def alter(messages: list[Message]) -> list[Message]:
        return [*messages,
                ('/diagnostics', DIAGNOSTICS_TYPE, NS_PER_S, _diagnostics(
                    NS_PER_S, {'foreign_messages': '3', 'brake_ticks': '12'})),
                ('/diagnostics', DIAGNOSTICS_TYPE, 2 * NS_PER_S, _diagnostics(
                    2 * NS_PER_S, {'foreign_messages': '5', 'rejected_inputs': 'n/a'}))]

    bag = rewrite(REFERENCE, tmp_path / 'faults.mcap', alter)
    status, verdict = verify_json(bag, capsys)
    assert status == EXIT_SAFE
    assert verdict['faults']['esd_ros/safety_filter'] == {'foreign_messages': 5.0,
                                                          'brake_ticks': 12.0}
    capsys.readouterr()
    esd_main(['verify', str(bag)])
    assert 'esd_ros/safety_filter: brake_ticks 12, foreign_messages 5 (the others 0)' in \
        capsys.readouterr().out


# --- A live lockstep run of our own stack (our writer's CRCs, our recorder's events) ----------


@pytest.fixture(scope='module')
def live_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Run scenario 1 for 1 s, setting alpha and kd at tick 300 as `ros2 param set` would."""
    from rclpy.parameter import Parameter

    from esd_ros.core.scenario import resolve_scenario_path
    from esd_ros.ros.graph import GraphOptions, InProcessGraph

    bag = tmp_path_factory.mktemp('live') / 'bag'
    options = GraphOptions(scenario=str(resolve_scenario_path('scenario1')), bag=bag,
                           duration=1.0)
    switched: list[bool] = []
    with InProcessGraph(options) as graph:
        def switch() -> None:
            if not switched and graph.plant.tick >= LIVE_SWITCH_TICK:
                switched.append(graph.safety_filter.set_parameters(
                    [Parameter('alpha', value=LIVE_ALPHA)])[0].successful)
                graph.controller.set_parameters([Parameter('kd', value=LIVE_KD)])

        graph.run(on_spin=switch)
    assert switched == [True]
    return bag


def test_recorded_parameter_changes_of_a_live_run(live_run: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """The recorder keeps /parameter_events: each change listed, alpha used where in force."""
    status, verdict = verify_json(live_run, capsys)
    # 1 s of a 15.7 s path: safe and complete, the cut cannot have been made.
    assert status == EXIT_TASK_NOT_DONE and verdict['coverage']['complete']
    changes = {change['name']: change for change in verdict['parameter_changes']}
    assert changes['alpha']['node'] == '/safety_filter'
    assert (changes['alpha']['old'], changes['alpha']['new']) == ('0.4', '1')
    assert changes['alpha']['time'] == pytest.approx(LIVE_SWITCH_TICK * 1e-3, abs=2e-3)
    assert changes['kd']['node'] == '/velocity_controller'
    assert verdict['constraints'][0]['command_condition']['violations'] == 0
    # The same bag without its events: the filter's commands after the switch (alpha 1) look
    # like broken promises under the scenario's 0.4.
    stripped = rewrite(live_run, tmp_path / 'no-events.mcap', lambda messages: [
        m for m in messages if m[0] != '/parameter_events'])
    _, constant = verify_json(stripped, capsys)
    assert constant['constraints'][0]['command_condition']['violations'] > 0
    assert constant['constraints'][0]['command_condition']['worst_time'] >= 0.299


def test_our_writer_crcs_catch_an_edit(live_run: Path, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    """Our BagWriter's chunk and data CRCs are checked; one changed byte is UNVERIFIABLE."""
    status, verdict = verify_json(live_run, capsys)
    integrity = verdict['integrity']
    assert integrity['chunks_with_crc'] == integrity['chunks'] > 0 and integrity['problems'] == []
    assert status == EXIT_TASK_NOT_DONE
    bag = tmp_path / 'edited'
    shutil.copytree(live_run, bag)
    mcap = next(bag.glob('*.mcap'))
    data = bytearray(mcap.read_bytes())
    poses = [m for m in _messages(live_run) if m[0] == '/ee_pose']
    payload = poses[500][3]
    data[bytes(data).index(payload) + POSITION_Z_SIGN_BYTE] ^= SIGN_BIT
    mcap.write_bytes(bytes(data))
    status, line = verdict_line(bag, capsys)
    assert status == EXIT_UNVERIFIABLE
    assert line.startswith(f'verdict: UNVERIFIABLE (integrity: {mcap.name}: chunk at byte ')


def test_a_decimated_tip_topic_is_incomplete(live_run: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    """Every other /ee_pose dropped: the plant's rate_hz says half of them are missing."""
    bag = rewrite(live_run, tmp_path / 'decimated.mcap',
                  map_poses(lambda index, _, data: None if index % 2 else data))
    status, verdict = verify_json(bag, capsys)
    assert status == EXIT_INCOMPLETE
    assert ('/ee_pose at 500.0 Hz, the plant ran at 1000.0 Hz (/diagnostics rate_hz): most of '
            'its samples are not in the bag') in verdict['reasons']


def test_a_recorded_scenario_beyond_todays_run_bounds_is_still_judged(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A bag is evidence of what ran: its alpha above the bound new runs get is not refused."""
    data = load_scenario('scenario1').to_dict()
    data['alpha'] = 100.0
    with pytest.raises(ScenarioError, match='alpha'):
        parse_scenario(json.dumps(data))
    recorded = yaml.safe_dump(data)

    def alter(messages: list[Message]) -> list[Message]:
        return [(topic, type_name, log_time,
                 _string(recorded) if topic == '/scenario' else payload)
                for topic, type_name, log_time, payload in messages]

    bag = rewrite(REFERENCE, tmp_path / 'alpha100.mcap', alter)
    status, verdict = verify_json(bag, capsys)
    assert status != EXIT_BAD_INPUT, verdict
    assert verdict['alpha'] == 100.0

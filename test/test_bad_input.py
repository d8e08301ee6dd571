"""
Bad input never runs and never leaves a bag: exit 2, one line on stderr, nothing created.

Every case runs `esd sim` twice in a fresh working directory: once with ``--bag`` into tmp_path,
once with the default bag path (``bags/<scenario>-<UTC stamp>`` under that directory); neither
may create anything. Two cases run the console script in a subprocess to show the whole path
has no traceback, and the alias bomb runs in a subprocess with its address space capped.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
import subprocess
import sys
import textwrap
import time

from conftest import REPO_ROOT
import pytest
import yaml

from esd_ros.cli import main as esd_main
from esd_ros.contract.exit_codes import EXIT_BAD_INPUT

SCENARIOS = REPO_ROOT / 'config' / 'scenarios'
ESD = Path(sys.executable).parent / 'esd'
FAST_S = 5.0                 # s: a refused input is refused within seconds
SUBPROCESS_TIMEOUT_S = 60.0  # s: the interpreter start and imports included
# The alias bomb's child may grow its address space by this much after its imports (the bomb
# expanded would need ~1e9 strings: gigabytes).
BOMB_ADDRESS_SPACE_BYTES = 200 * 1024 * 1024


def _scenario(name: str) -> dict:
    return yaml.safe_load((SCENARIOS / f'{name}.yaml').read_text(encoding='utf-8'))


def _edited(name: str, edit) -> str:
    data = copy.deepcopy(_scenario(name))
    edit(data)
    return yaml.safe_dump(data, sort_keys=False)


def _set(path: tuple, value: object):
    def edit(data: dict) -> None:
        target = data
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return edit


def _explicit_points(points: list) -> object:
    return _set(('tumors', 0, 'marking'), {'points': points})


def _alias_bomb(levels: int = 9, width: int = 9) -> str:
    """Billion laughs, its expansion (width**levels strings) in a field with a type error."""
    lines = [f'l0: &l0 [{", ".join(["lol"] * width)}]']
    lines += [f'l{k}: &l{k} [{", ".join([f"*l{k - 1}"] * width)}]' for k in range(1, levels + 1)]
    return '\n'.join(lines) + f'\nname: *l{levels}\n'


# (id, esd sim arguments before --bag, a scenario file's text or None, what the line names)
CASES = [
    # the run's flags, against esd_ros.core.bounds
    ('alpha-5000', ['--alpha', '5000'], None, '--alpha: must be <='),
    ('alpha-above-the-bound', ['--alpha', '16'], None, '--alpha: must be <='),
    ('alpha-nan', ['--alpha', 'nan'], None, '--alpha: must be a finite number'),
    ('alpha-negative', ['--alpha', '-1'], None, '--alpha: must be a finite number'),
    ('alpha-for-a-slow-rate', ['--alpha', '10', '--rate', '100'], None, '--alpha: must be <='),
    ('duration-1e300', ['--duration', '1e300'], None, '--duration: must be'),
    ('duration-inf', ['--duration', 'inf'], None, '--duration: must be'),
    ('duration-zero', ['--duration', '0'], None, '--duration: must be'),
    ('rate-1e9', ['--rate', '1e9'], None, '--rate: must be in'),
    ('rate-zero', ['--rate', '0'], None, '--rate: must be in'),
    ('rate-not-whole-ns', ['--rate', '7777'], None, '--rate: rate 7777.0 Hz'),
    ('scenario-alpha-too-fast-for-the-rate', ['scenario4', '--rate', '20'], None,
     'scenario4.yaml: alpha: must be <='),
    ('default-alpha-too-fast-for-the-rate', ['--rate', '10'], None, 'alpha: must be <='),
    # the scenario file
    ('nul-in-the-name', [], _edited('scenario1', _set(('name',), 'scen\x00ario1')),
     ': name: must not contain control characters'),
    ('nul-in-a-tumor-name', [], _edited('scenario3', _set(('tumors', 1, 'name'), 'pre\x00')),
     ': tumors[1].name: must not contain control characters'),
    ('dot-dot-name', [], _edited('scenario1', _set(('name',), '../../outside')), ': name: '),
    ('path-in-the-name', [], _edited('scenario1', _set(('name',), 'a/../../b')), ': name: '),
    ('deep-nesting', [], 'name: ' + '[' * 50_000 + ']' * 50_000 + '\n',
     ': <yaml>: not valid YAML: nested deeper than'),
    ('alias-bomb', [], _alias_bomb(), ': <yaml>: not valid YAML: more than'),
    ('count-1e8-text', [], _edited('scenario1', _set(('tumors', 0, 'marking', 'count'), '1e8')),
     ': tumors[0].marking.count: must be an integer'),
    ('count-1e8', [], _edited('scenario1', _set(('tumors', 0, 'marking', 'count'), 10**8)),
     ': tumors[0].marking.count: must be in 3..360'),
    ('speed-1e-300', [], _edited('scenario1', _set(('speed',), 1e-300)), ': speed: must be >='),
    ('speed-1e308', [], _edited('scenario1', _set(('speed',), 1e308)), ': speed: must be <='),
    ('duration-key-1e300', [], _edited('scenario1', _set(('duration',), 1e300)),
     ': duration: must be <='),
    ('alpha-key-5000', [], _edited('scenario1', _set(('alpha',), 5000.0)), ': alpha: must be <='),
    ('overlapping-tumors', [],
     _edited('scenario3', _set(('tumors', 1, 'center'), [0.0, 0.004, 0.032])),
     ': tumors[1].center: the margin sphere'),
    ('marking-points-half-a-metre-away', [], _edited('scenario1', _explicit_points(
        [[0.5, 0.0, 0.032], [0.0, 0.5, 0.032], [-0.5, 0.0, 0.032]])),
     ': tumors[0].marking.points[0][0]: must be within'),
    ('marking-points-outside-the-workspace', [], _edited('scenario1', _explicit_points(
        [[0.012, 0.0, 0.032], [0.0, 0.004, 0.032], [-0.004, 0.0, 0.032]])),
     ': tumors[0].marking.points[0]: the marking point [0.012, 0, 0.032] needs theta3'),
    ('unsafe-point-outside-the-workspace', [],
     _edited('scenario1', _set(('tumors', 0, 'marking', 'unsafe', 0, 'point'),
                               [0.0, 0.0, 0.1])),
     ': tumors[0].marking.unsafe[0].point: the unsafe point'),
    ('auto-points-outside-the-workspace', [],
     _edited('scenario1', _set(('tumors', 0, 'marking', 'clearance'), 0.008)),
     ': tumors[0].marking: auto marking point 0'),
    ('all-marking-points-at-the-centre', [],
     _edited('scenario1', _explicit_points([[0.0, 0.0, 0.032]] * 4)),
     ': tumors[0].marking.points[0]: the marking point [0, 0, 0.032] is at the centre'),
    ('all-marking-points-at-one-place', [],
     _edited('scenario1', _explicit_points([[0.004, 0.0, 0.032]] * 4)),
     ': tumors[0].marking: the 4 marking points'),
    ('start-inside-a-margin', [], _edited('scenario3', _set(('start',), [0.0, 0.006, 0.032])),
     ': start: [0, 0.006, 0.032] is inside the margin of tumor'),
    ('start-outside-the-workspace', [],
     _edited('scenario1', _set(('start',), [0.0, 0.016, 0.032])),
     ': start: the start [0, 0.016, 0.032] needs theta2'),
]


def _tree(root: Path) -> list[str]:
    return sorted(str(path.relative_to(root)) for path in root.rglob('*'))


@pytest.fixture
def workdir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Run in an empty working directory: the default bag root is its bags/."""
    cwd = tmp_path / 'cwd'
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    return cwd


def _scenario_argument(tmp_path: Path, argv: list[str], text: str | None) -> list[str]:
    if text is None:
        return argv if argv and not argv[0].startswith('-') else ['scenario1', *argv]
    path = tmp_path / 'input' / 'scenario.yaml'
    path.parent.mkdir(exist_ok=True)
    path.write_text(text, encoding='utf-8')
    return [str(path), *argv]


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    """Run `esd sim` in-process; assert exit 2 and exactly one stderr line; return it."""
    capsys.readouterr()
    started = time.monotonic()
    status = esd_main(['sim', *argv])
    elapsed = time.monotonic() - started
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert status == EXIT_BAD_INPUT, captured.out + captured.err
    assert len(lines) == 1, captured.err
    assert lines[0].startswith('esd: error: ')
    assert 'Traceback' not in captured.err and captured.out == ''
    assert elapsed < FAST_S
    return lines[0]


@pytest.mark.parametrize(('argv', 'text', 'names'), [case[1:] for case in CASES],
                         ids=[case[0] for case in CASES])
def test_bad_input_exits_2_with_one_line_and_no_bag(
    tmp_path: Path, workdir: Path, capsys: pytest.CaptureFixture[str], argv: list[str],
    text: str | None, names: str
) -> None:
    """Refuse each bad flag value or scenario: exit 2, one line naming the field, no bag."""
    arguments = _scenario_argument(tmp_path, argv, text)
    explicit_root = tmp_path / 'explicit'
    line = _refused(capsys, [*arguments, '--bag', str(explicit_root / 'run')])
    assert names in line
    if text is not None:
        assert f'{tmp_path / "input" / "scenario.yaml"}: ' in line
    assert not explicit_root.exists()
    assert _refused(capsys, arguments) == line   # the default bag path: bags/ under cwd
    assert _tree(workdir) == []


@pytest.mark.parametrize('bag', ['run\x00bag', 'run\nbag'], ids=['nul', 'newline'])
def test_a_bag_path_with_control_characters_is_refused(
    tmp_path: Path, workdir: Path, capsys: pytest.CaptureFixture[str], bag: str
) -> None:
    """Refuse a --bag with a NUL or a newline before anything is made."""
    line = _refused(capsys, ['scenario1', '--bag', str(tmp_path / 'explicit' / bag)])
    assert '--bag: must not contain control characters' in line
    assert not (tmp_path / 'explicit').exists()
    assert _tree(workdir) == []


def test_the_default_bag_stays_under_bags(workdir: Path) -> None:
    """Put the default bag directly under bags/ and refuse a name that would leave it."""
    from esd_ros.commands.common import default_bag_path

    path = default_bag_path('scenario1')
    assert path.parent == Path('bags') and path.name.startswith('scenario1-')
    for name in ('../escape', 'a/b', '.hidden', ''):
        with pytest.raises(ValueError):
            default_bag_path(name)


@pytest.mark.parametrize(('argv', 'names'), [
    (['--seeds', '0'], '--seeds: must be in'),
    (['--first-seed', '-1'], '--first-seed: must be in'),
    (['--jobs', '0'], '--jobs: must be in'),
    (['--duration', '1e300'], '--duration: must be'),
    (['--margin', 'nan'], '--margin: must be in'),
    (['--issf-epsilon', '-1'], '--issf-epsilon: must be a finite number > 0'),
])
def test_robustness_refuses_arguments_beyond_the_bounds(
    capsys: pytest.CaptureFixture[str], argv: list[str], names: str
) -> None:
    """Exit 2 with one line naming the argument, before any run."""
    assert esd_main(['robustness', 'scenario1', *argv]) == 2
    error = capsys.readouterr().err
    assert names in error and len(error.splitlines()) == 1, error


def test_robustness_refuses_a_bad_scenario(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Refuse an infeasible scenario file like esd sim does."""
    path = tmp_path / 'overlap.yaml'
    path.write_text(_edited('scenario3', _set(('tumors', 1, 'center'), [0.0, 0.004, 0.032])),
                    encoding='utf-8')
    assert esd_main(['robustness', str(path), '--seeds', '1']) == 2
    assert f'{path}: tumors[1].center: ' in capsys.readouterr().err


def test_a_node_refusing_after_the_check_is_bad_input_and_leaves_no_bag(
    tmp_path: Path, workdir: Path, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch
) -> None:
    """Map an exception while the graph is built (the recorder built) to exit 2, no bag."""
    from rclpy.exceptions import InvalidParameterValueException

    import esd_ros.ros.nodes.planner as planner_module

    opened: list[str] = []

    class RefusingPlanner(planner_module.PlannerNode):
        def __init__(self, **_: object) -> None:  # noqa: D107 - refuses before Node.__init__
            opened.extend(_tree(workdir))   # the recorder is built first (its bag not yet)
            raise InvalidParameterValueException('duration', 1e9, 'out of range\nsecond line')

    # The graph builds each node from the registry's module and class name.
    monkeypatch.setattr(planner_module, 'PlannerNode', RefusingPlanner)
    line = _refused(capsys, ['scenario1', '--duration', '0.1'])
    assert 'a node refused the run before it started: InvalidParameterValueException' in line
    assert 'out of range second line' in line
    # The recorder creates its bag with the first message: none while the graph is built.
    assert not any(path.startswith('bags/scenario1-') for path in opened), opened
    assert _tree(workdir) == []   # and bags/, made for it, is gone


def test_a_launched_node_refusing_before_the_run_is_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Map a node process exiting 2 before the graph connected to exit 2 and its reason."""
    import esd_ros.launch.launcher as launcher

    log = tmp_path / 'logs' / 'safety_filter.log'

    def refuse(self: object) -> None:
        raise launcher.NodeDiedError('safety_filter', EXIT_BAD_INPUT, log,
                                     ['starting', 'error: parameter alpha: must be <= 15.9'])

    monkeypatch.setattr(launcher.Launcher, 'run', refuse)
    bag = tmp_path / 'bags' / 'run'
    assert esd_main(['launch', 'scenario1', '--bag', str(bag)]) == EXIT_BAD_INPUT
    error = capsys.readouterr().err
    assert error.splitlines() == [
        f'esd: error: node safety_filter refused the run before it started: error: parameter '
        f'alpha: must be <= 15.9 (log: {log})'
    ]
    assert not (tmp_path / 'bags').exists()


def _run_esd(arguments: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(ESD), *arguments], cwd=cwd, capture_output=True, text=True,
                          timeout=SUBPROCESS_TIMEOUT_S, check=False)


def test_end_to_end_no_traceback(tmp_path: Path) -> None:
    """Run the console script: a bad flag and a deep nest give one line, exit 2, no bag."""
    deep = tmp_path / 'deep.yaml'
    deep.write_text('name: ' + '[' * 100_000 + ']' * 100_000 + '\n', encoding='utf-8')
    cwd = tmp_path / 'cwd'
    cwd.mkdir()
    for arguments, names in ((['sim', 'scenario1', '--alpha', '5000'], '--alpha: '),
                             (['sim', str(deep)], f'{deep}: <yaml>: ')):
        result = _run_esd(arguments, cwd)
        assert result.returncode == EXIT_BAD_INPUT, result.stderr
        assert len(result.stderr.splitlines()) == 1, result.stderr
        assert names in result.stderr and 'Traceback' not in result.stderr
        assert _tree(cwd) == []


def test_alias_bomb_is_refused_in_bounded_memory_and_time(tmp_path: Path) -> None:
    """Refuse a billion-laughs file with its address space capped 200 MB above the imports."""
    bomb = tmp_path / 'bomb.yaml'
    bomb.write_text(_alias_bomb(), encoding='utf-8')
    bag = tmp_path / 'bag'
    child = textwrap.dedent(f'''
        import resource, sys
        import esd_ros.bags.writer, esd_ros.commands.sim, esd_ros.core.scenario
        from esd_ros.cli import build_parser
        args = build_parser().parse_args(['sim', {str(bomb)!r}, '--bag', {str(bag)!r}])
        with open('/proc/self/statm') as statm:
            pages = int(statm.read().split()[0])
        limit = pages * resource.getpagesize() + {BOMB_ADDRESS_SPACE_BYTES}
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        sys.exit(args.handler(args))
    ''')
    started = time.monotonic()
    result = subprocess.run([sys.executable, '-c', child], cwd=tmp_path, capture_output=True,
                            text=True, timeout=SUBPROCESS_TIMEOUT_S, check=False,
                            env={**os.environ, 'OPENBLAS_NUM_THREADS': '1'})
    assert result.returncode == EXIT_BAD_INPUT, result.stderr[-2000:]
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f'esd: error: {bomb}: <yaml>: not valid YAML: more than ')
    assert 'aliases expanded' in lines[0]
    assert time.monotonic() - started < SUBPROCESS_TIMEOUT_S
    assert not bag.exists()

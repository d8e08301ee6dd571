"""Exit statuses and argument types shared by the `esd` subcommands."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import datetime as dt
import math
from pathlib import Path
import sys
from typing import Any, NoReturn

from esd_ros.contract.errors import EsdError
from esd_ros.contract.exit_codes import (  # noqa: F401 - re-exported for the subcommands
    EXIT_BAD_INPUT,
    EXIT_INCOMPLETE,
    EXIT_INTERRUPTED,
    EXIT_RUN_FAILED,
    EXIT_SAFE,
    EXIT_TASK_NOT_DONE,
    EXIT_UNSAFE,
    EXIT_UNVERIFIABLE,
)
from esd_ros.core.defaults import DEFAULT_SCENARIO

DEFAULT_BAG_ROOT = Path('bags')
# One-line error messages: a quoted argument is cut to this many characters, a whole message to
# this many (a node's reason, a library's exception).
MAX_ARGUMENT_QUOTE = 80
MAX_ERROR_CHARS = 400
# What a recorder leaves in a bag directory before anything was recorded.
BAG_METADATA_FILE = 'metadata.yaml'
BAG_STORAGE_SUFFIX = '.mcap'


def error(message: str) -> None:
    """
    Print an error for the user on stderr.

    :param message: what is wrong, naming the file/field/path.
    """
    print(f'esd: error: {message}', file=sys.stderr)


def _bounded_float(text: str, *, allow_zero: bool) -> float:
    try:
        value = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from err
    if not math.isfinite(value) or value < 0.0 or (value == 0.0 and not allow_zero):
        bound = '>= 0' if allow_zero else '> 0'
        raise argparse.ArgumentTypeError(f'must be a finite number {bound}, got {text!r}')
    return value


def namespace_argument(text: str) -> str:
    """
    Parse a ROS namespace (argparse type).

    :param text: the argument, e.g. ``/arm1``.
    :return: the absolute namespace.
    :raises argparse.ArgumentTypeError: naming what is wrong with it.
    """
    from esd_ros.contract.topics import NamespaceError, parse_namespace

    try:
        return parse_namespace(text)
    except NamespaceError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def positive_float(text: str) -> float:
    """
    Parse a finite number > 0 (argparse type).

    :param text: the argument.
    :return: the number.
    :raises argparse.ArgumentTypeError: naming the argument.
    """
    return _bounded_float(text, allow_zero=False)


def non_negative_float(text: str) -> float:
    """
    Parse a finite number >= 0 (argparse type).

    :param text: the argument.
    :return: the number.
    :raises argparse.ArgumentTypeError: naming the argument.
    """
    return _bounded_float(text, allow_zero=True)


def number(text: str) -> float:
    """
    Parse a number, any float (argparse type); its range is checked with the run's other input.

    The run arguments are checked in :func:`check_run_input` rather than here, so that a value
    out of range gives the one-line message of every other bad input (argparse would print its
    usage too).

    :param text: the argument.
    :return: the number (possibly nan, inf or negative).
    :raises argparse.ArgumentTypeError: when it is not a number.
    """
    try:
        return float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f'{text[:MAX_ARGUMENT_QUOTE]!r} is not a number') from err


def one_line(text: object) -> str:
    """
    Make an error's text one line of bounded length (a node's reason, a library's message).

    :param text: the error or its text.
    :return: whitespace runs as single spaces, cut to MAX_ERROR_CHARS.
    """
    line = ' '.join(str(text)[:4 * MAX_ERROR_CHARS].split())
    line = line.encode('unicode_escape').decode('ascii') if not line.isprintable() else line
    return line if len(line) <= MAX_ERROR_CHARS else line[:MAX_ERROR_CHARS - 3] + '...'


def rate_problem(rate_hz: float) -> str | None:
    """
    Check a run's rate against the run bounds and the integer-nanosecond clock.

    :param rate_hz: the plant (and node) rate (Hz).
    :return: None when usable, else what is wrong.
    """
    from esd_ros.core.bounds import MAX_RATE_HZ, MIN_RATE_HZ
    from esd_ros.core.timebase import period_ns

    if not (math.isfinite(rate_hz) and MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ):
        return f'must be in {MIN_RATE_HZ:g}..{MAX_RATE_HZ:g} Hz, got {rate_hz:g}'
    try:
        period_ns(rate_hz)
    except ValueError as err:
        return f'{err} (the clock counts whole nanoseconds)'
    return None


def duration_problem(duration_s: float) -> str | None:
    """
    Check a run length against the run bounds.

    :param duration_s: the run length (s).
    :return: None when usable, else what is wrong.
    """
    from esd_ros.core.bounds import MAX_DURATION_S

    if not (math.isfinite(duration_s) and 0.0 < duration_s <= MAX_DURATION_S):
        return f'must be > 0 and <= {MAX_DURATION_S:g} s, got {duration_s:g}'
    return None


def path_problem(text: str) -> str | None:
    """
    Check a path argument for characters no file name should have.

    :param text: the path as given.
    :return: None when usable, else what is wrong.
    """
    if not text.isprintable():
        return (f'must not contain control characters, got '
                f'{text[:MAX_ARGUMENT_QUOTE].encode("unicode_escape").decode("ascii")!r}')
    return None


class BadRunInput(EsdError):
    """A run's input was rejected; the message has been printed."""


@dataclass(frozen=True)
class RunInput:
    """What `esd sim` and `esd launch` checked before anything starts."""

    scenario: Any        # the effective Scenario (file + command-line overrides)
    scenario_path: Path  # the file the nodes load
    bag: Path            # the bag directory to create (its parent exists)
    created: tuple[Path, ...] = ()  # the bag's parents this check made, deepest first
    # s: the run length to ask the nodes for (None: theirs). A progress reference's default
    # depends on alpha: given once here, every node (and /scenario) has the same.
    duration: float | None = None
    reference: Any = None  # the --reference override (a ReferenceMode), or None


def _refuse(message: str, cause: BaseException | None = None) -> NoReturn:
    error(message)
    raise BadRunInput(message) from cause


def check_run_input(args: argparse.Namespace) -> RunInput:
    """
    Check everything a run is given before any node starts (bad input: exit 2, nothing made).

    The numbers against esd_ros.core.bounds (the ranges the nodes enforce): ``--rate`` (and a
    whole-nanosecond period), ``--duration``, ``--alpha`` and the scenario's alpha at that rate;
    the scenario file (schema, bounds and what the robot can do, see
    :func:`esd_ros.core.scenario.check_feasible`); the bag path (printable, new, its parent
    writable; by default ``bags/<scenario name>-<UTC stamp>``). Only then are the bag's parent
    directories created; the bag itself is the recorder's.

    :param args: parsed arguments with scenario, rate, alpha, duration and bag.
    :return: the checked input.
    :raises BadRunInput: after printing what is wrong on one line (file or argument, field,
        problem).
    """
    from esd_ros.bags.writer import BagPathError, check_bag_path
    from esd_ros.core.bounds import check_alpha
    from esd_ros.core.defaults import DEFAULT_ALPHA
    from esd_ros.core.scenario import ScenarioError, load_scenario, resolve_scenario_path

    problem = rate_problem(args.rate)
    if problem is not None:
        _refuse(f'--rate: {problem}')
    if args.duration is not None:
        problem = duration_problem(args.duration)
        if problem is not None:
            _refuse(f'--duration: {problem}')
    if args.alpha is not None:
        problem = check_alpha(args.alpha, args.rate)
        if problem is not None:
            _refuse(f'--alpha: {problem}')
    for option, value in (('--bag', args.bag), ('--log-dir', getattr(args, 'log_dir', None))):
        problem = None if value is None else path_problem(value)
        if problem is not None:
            _refuse(f'{option}: {problem}')
    from esd_ros.contract.modes import ReferenceMode
    from esd_ros.core.planner import CutPlanner

    reference_text = getattr(args, 'reference', None)
    reference = None if reference_text is None else ReferenceMode.parse(reference_text)
    try:
        scenario = load_scenario(args.scenario)
        effective = scenario.with_overrides(alpha=args.alpha, duration=args.duration,
                                            reference=reference)
    except ScenarioError as err:
        _refuse(str(err), err)
    duration = args.duration
    if duration is None and effective.reference is ReferenceMode.PROGRESS:
        duration = CutPlanner(effective).duration
    if args.alpha is None:
        alpha = DEFAULT_ALPHA if effective.alpha is None else effective.alpha
        problem = check_alpha(alpha, args.rate)
        if problem is not None and effective.alpha is None:
            _refuse(f'--rate: too slow for the default alpha {alpha:g} 1/s: {problem}')
        if problem is not None:
            _refuse(f'{scenario.source}: alpha: {problem}')
    bag = Path(args.bag) if args.bag else default_bag_path(effective.name)
    try:
        check_bag_path(bag)
    except BagPathError as err:
        _refuse(one_line(err), err)
    created = tuple(parent for parent in bag.parents if not parent.exists())
    try:
        bag.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        _refuse(f'bag path {bag}: cannot create its directory: {one_line(err)}', err)
    return RunInput(scenario=effective, scenario_path=resolve_scenario_path(args.scenario),
                    bag=bag, created=created, duration=duration, reference=reference)


def _holds_no_messages(bag: Path) -> bool:
    """
    Tell whether a bag directory holds only what a recorder writes before any message.

    :param bag: the bag directory.
    :return: True when it is empty, or holds only its metadata (0 messages) and MCAP storage.
    """
    import yaml

    entries = list(bag.iterdir())
    if any(not entry.is_file() or not (entry.name == BAG_METADATA_FILE
                                       or entry.name.endswith(BAG_STORAGE_SUFFIX))
           for entry in entries):
        return False
    metadata = bag / BAG_METADATA_FILE
    if not metadata.exists():
        return not entries   # storage without metadata: a writer that never closed
    try:
        info = yaml.safe_load(metadata.read_text(encoding='utf-8'))
        return info['rosbag2_bagfile_information']['message_count'] == 0
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return False


def discard_unrun_bag(checked: RunInput) -> bool:
    """
    Remove what a run that never started left: its empty bag and the parents the check made.

    :param checked: the run's checked input (the bag did not exist before it).
    :return: whether nothing is left (False: the bag holds messages, or cannot be removed).
    """
    bag = checked.bag
    try:
        if bag.is_dir():
            if not _holds_no_messages(bag):
                return False
            for entry in bag.iterdir():
                entry.unlink()
            bag.rmdir()
    except OSError:
        return False
    for parent in checked.created:  # deepest first
        try:
            parent.rmdir()
        except OSError:  # not empty (e.g. esd launch's log directory beside the bag)
            break
    return True


def default_bag_path(scenario_name: str, *, root: Path = DEFAULT_BAG_ROOT) -> Path:
    """
    Choose the default bag directory of a run.

    :param scenario_name: the scenario's name (a file-name-safe word, see
        :data:`esd_ros.core.scenario.NAME_PATTERN`).
    :param root: where run bags go.
    :return: ``bags/<scenario>-<UTC timestamp>`` (with a suffix if that exists already).
    :raises ValueError: for a name that would put the bag anywhere but directly under ``root``.
    """
    from esd_ros.core.scenario import NAME_PATTERN

    if not NAME_PATTERN.fullmatch(scenario_name):
        raise ValueError(f'scenario name {scenario_name[:MAX_ARGUMENT_QUOTE]!r} is no file name')
    stamp = dt.datetime.now(dt.UTC).strftime('%Y%m%dT%H%M%SZ')
    path = root / f'{scenario_name}-{stamp}'
    suffix = 1
    while path.exists():
        suffix += 1
        path = root / f'{scenario_name}-{stamp}-{suffix}'
    return path


def print_verdict(report: Any, bag: Path, *, interrupted: bool, stopped: str) -> int:
    """
    Print a run's verification table and bag path; return the run's exit status.

    The table ends with the verdict line `esd verify` prints (verdict and reasons).

    :param report: the VerificationReport of the bag.
    :param bag: the bag directory.
    :param interrupted: whether SIGINT/SIGTERM ended the run.
    :param stopped: what the interrupted message says was done.
    :return: 130 when interrupted, else the verdict's status as `esd verify` returns it (0 SAFE,
        1 UNSAFE, 4 INCOMPLETE, 5 UNVERIFIABLE, 6 TASK_NOT_DONE).
    """
    from esd_ros.analysis.verify import format_report

    print(format_report(report))
    print(f'bag: {bag}')
    if interrupted:
        print(f'interrupted: {stopped}')
        return EXIT_INTERRUPTED
    return report.exit_code


def filter_rule_parameters(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """
    Turn ``--constraints`` into the safety filter's parameter (none when not given).

    :param args: parsed `esd sim` / `esd launch` arguments.
    :return: node name -> parameter overrides.
    """
    rule = getattr(args, 'constraints', None)
    return {} if rule is None else {'safety_filter': {'constraints': rule}}


def add_run_arguments(parser: argparse.ArgumentParser, *, default_mode: str) -> None:
    """
    Add the arguments `esd sim` and `esd launch` share.

    :param parser: the subcommand's parser.
    :param default_mode: 'lockstep' or 'realtime'.
    """
    parser.add_argument('scenario', nargs='?', default=DEFAULT_SCENARIO,
                        help='scenario file or bundled name (scenario1..scenario4; default '
                        f'{DEFAULT_SCENARIO})')
    parser.add_argument('--mode', choices=['lockstep', 'realtime'], default=default_mode,
                        help='lockstep: simulated time, the plant steps on each command; '
                        f'realtime: wall-clock timers, as on a robot (default {default_mode})')
    parser.add_argument('--duration', type=number, default=None,
                        help='run length in s (realtime: wall time; lockstep: simulated); '
                        "default: the scenario's, or path time + 2 s")
    parser.add_argument('--alpha', type=number, default=None,
                        help="CBF gain in 1/s (default: the scenario's; at most "
                        'esd_ros.core.bounds.alpha_limit at the rate)')
    parser.add_argument('--constraints', choices=['all', 'closest'], default=None,
                        help="the safety filter's QP rows: every enforced barrier (all, the "
                        "default) or only the one of smallest h (closest, the paper's scenario 4 "
                        'text: the others are then not promised)')
    parser.add_argument('--reference', choices=['time', 'progress'], default=None,
                        help="how the reference moves (default: the scenario's, else time): "
                        'time, at the path speed (the default); progress, never more than '
                        '2 mm of path ahead of the tip, so a tip the filter slows is waited '
                        'for (default run length: 1.5x the path time + the CBF approach time '
                        '+ 2 s)')
    parser.add_argument('--bag', default=None,
                        help='output bag directory (default: bags/<scenario>-<UTC timestamp>)')
    parser.add_argument('--rate', type=number, default=1000.0,
                        help='plant rate in Hz (default 1000; within esd_ros.core.bounds, a '
                        'whole-nanosecond period)')

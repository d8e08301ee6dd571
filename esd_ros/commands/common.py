"""Exit statuses and argument types shared by the `esd` subcommands."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
import datetime as dt
import math
from pathlib import Path
import sys
from typing import Any

from esd_ros.exit_codes import (  # noqa: F401 - re-exported for the subcommands
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    EXIT_RUN_FAILED,
    EXIT_SAFE,
    EXIT_UNSAFE,
)

DEFAULT_SCENARIO = 'scenario3'
DEFAULT_BAG_ROOT = Path('bags')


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

class BadRunInput(Exception):
    """A run's input was rejected; the message has been printed."""


@dataclass(frozen=True)
class RunInput:
    """What `esd sim` and `esd launch` checked before anything starts."""

    scenario: Any        # the effective Scenario (file + command-line overrides)
    scenario_path: Path  # the file the nodes load
    bag: Path            # the bag directory to create (its parent exists)


def check_run_input(args: argparse.Namespace) -> RunInput:
    """
    Check a run's scenario, start and bag path before any node starts (bad input: exit 2).

    :param args: parsed arguments with scenario, alpha, duration and bag.
    :return: the checked input.
    :raises BadRunInput: after printing what is wrong (file, field, path).
    """
    from esd_ros.bag_writer import BagPathError, check_bag_path
    from esd_ros.model.robot import EndoscopeRobot, UnreachableError
    from esd_ros.model.scenario import ScenarioError, load_scenario, resolve_scenario_path

    try:
        scenario = load_scenario(args.scenario)
        effective = scenario.with_overrides(alpha=args.alpha, duration=args.duration)
    except ScenarioError as err:
        error(str(err))
        raise BadRunInput from err
    try:
        EndoscopeRobot().inverse_kinematics(effective.start)
    except UnreachableError as err:
        error(f'{scenario.source}: start: not reachable by the endoscope: {err}')
        raise BadRunInput from err
    bag = Path(args.bag) if args.bag else default_bag_path(effective.name)
    try:
        check_bag_path(bag)
    except BagPathError as err:
        error(str(err))
        raise BadRunInput from err
    bag.parent.mkdir(parents=True, exist_ok=True)
    return RunInput(scenario=effective, scenario_path=resolve_scenario_path(args.scenario),
                    bag=bag)


def default_bag_path(scenario_name: str, *, root: Path = DEFAULT_BAG_ROOT) -> Path:
    """
    Choose the default bag directory of a run.

    :param scenario_name: the scenario's name.
    :param root: where run bags go.
    :return: ``bags/<scenario>-<UTC timestamp>`` (with a suffix if that exists already).
    """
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

    :param report: the VerificationReport of the bag.
    :param bag: the bag directory.
    :param interrupted: whether SIGINT/SIGTERM ended the run.
    :param stopped: what the interrupted message says was done.
    :return: 130 when interrupted, else the verdict's 0 safe / 1 unsafe.
    """
    from esd_ros.verify import format_report

    print(format_report(report))
    print(f'bag: {bag}')
    if interrupted:
        print(f'interrupted: {stopped}')
        return EXIT_INTERRUPTED
    return report.exit_code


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
    parser.add_argument('--duration', type=positive_float, default=None,
                        help='run length in s (realtime: wall time; lockstep: simulated); '
                        "default: the scenario's, or path time + 2 s")
    parser.add_argument('--alpha', type=positive_float, default=None,
                        help="CBF gain in 1/s (default: the scenario's)")
    parser.add_argument('--bag', default=None,
                        help='output bag directory (default: bags/<scenario>-<UTC timestamp>)')
    parser.add_argument('--rate', type=positive_float, default=1000.0,
                        help='plant rate in Hz (default 1000)')

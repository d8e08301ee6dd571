"""
`esd robustness`: Monte Carlo safety under disturbance, with and without the robust (ISSf) term.

    esd robustness SCENARIO --seeds N --disturbance SPEC [--jobs J] [--json]
    esd robustness random --seeds 1000 [--jobs J]          # random scenarios, no disturbance

Parse, call :mod:`esd_ros.analysis.robustness` (the stated bound h >= -gamma(||d||) and the
studies), print.
"""

from __future__ import annotations

import argparse
import json
import os
from typing import Any

from esd_ros.commands.common import (
    DEFAULT_SCENARIO,
    EXIT_BAD_INPUT,
    EXIT_SAFE,
    EXIT_UNSAFE,
    duration_problem,
    error,
    number,
    one_line,
)
from esd_ros.contract.units import MM_PER_M

DEFAULT_SEEDS = 20
MAX_SEEDS = 100_000        # runs of one study (each a few seconds of pure-numpy loop)
MAX_SEED = 2**32 - 1       # the last seed a study may use
MAX_JOBS = 64              # worker processes


def _argument_problem(args: argparse.Namespace) -> str | None:
    """
    Check the study's numbers before anything runs.

    :param args: the parsed arguments.
    :return: None when usable, else the one-line message naming the argument.
    """
    import math

    from esd_ros.core.bounds import MAX_SPEED_M_S

    if not 1 <= args.seeds <= MAX_SEEDS:
        return f'--seeds: must be in 1..{MAX_SEEDS}, got {args.seeds}'
    if not 0 <= args.first_seed <= MAX_SEED - args.seeds + 1:
        return (f'--first-seed: must be in 0..{MAX_SEED - args.seeds + 1} (seeds up to '
                f'{MAX_SEED}), got {args.first_seed}')
    if not 1 <= args.jobs <= MAX_JOBS:
        return f'--jobs: must be in 1..{MAX_JOBS}, got {args.jobs}'
    if args.duration is not None:
        problem = duration_problem(args.duration)
        if problem is not None:
            return f'--duration: {problem}'
    if args.margin is not None and not (math.isfinite(args.margin)
                                        and 0.0 <= args.margin <= MAX_SPEED_M_S):
        return (f'--margin: must be in 0..{MAX_SPEED_M_S:g} m/s (a velocity margin beyond the '
                f'fastest reference leaves nothing to do), got {args.margin:g}')
    if args.issf_epsilon is not None and not (math.isfinite(args.issf_epsilon)
                                              and args.issf_epsilon > 0.0):
        return f'--issf-epsilon: must be a finite number > 0, got {args.issf_epsilon:g}'
    return None


def command_robustness(args: argparse.Namespace) -> int:
    """Run the Monte Carlo study and print its table."""
    import numpy as np

    from esd_ros.analysis.montecarlo import RANDOM_SCENARIOS
    from esd_ros.analysis.robustness import disturbance_study, random_study, study_unsafe
    from esd_ros.contract.modes import ReferenceMode
    from esd_ros.core.controller import DEFAULT_KD
    from esd_ros.core.disturbance import DisturbanceSpecError, parse_disturbance
    from esd_ros.core.scenario import ScenarioError, load_scenario

    problem = _argument_problem(args)
    if problem is not None:
        error(problem)
        return EXIT_BAD_INPUT
    try:
        spec = parse_disturbance(args.disturbance)
    except DisturbanceSpecError as err:
        error(f'--disturbance: {one_line(err)}')
        return EXIT_BAD_INPUT
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    if args.scenario == RANDOM_SCENARIOS:
        result = random_study(spec, seeds, duration=args.duration, jobs=args.jobs,
                              progress=not args.json,
                              reference=None if args.reference is None
                              else ReferenceMode.parse(args.reference))
    else:
        try:
            scenario = load_scenario(args.scenario)
            if args.reference is not None:
                scenario = scenario.with_overrides(reference=ReferenceMode.parse(args.reference))
        except ScenarioError as err:
            error(str(err))
            return EXIT_BAD_INPUT
        result = disturbance_study(scenario, spec, seeds, np.asarray(DEFAULT_KD),
                                   duration=args.duration, margin=args.margin,
                                   issf_epsilon=args.issf_epsilon, jobs=args.jobs,
                                   progress=not args.json)
    if args.json:
        print(json.dumps(result))
    else:
        print(format_result(result))
    return EXIT_UNSAFE if study_unsafe(result) else EXIT_SAFE


def format_result(result: dict[str, Any]) -> str:
    """
    Format a study's result as a table.

    :param result: from :func:`esd_ros.analysis.robustness.disturbance_study` or
        :func:`~esd_ros.analysis.robustness.random_study`.
    :return: the text.
    """
    lines = [f'{result["study"]}: disturbance {result["disturbance"]}']
    if result['study'] == 'disturbance':
        lines.append(
            f'scenario {result["scenario"]}, alpha {result["alpha"]} 1/s, ||d||_inf '
            f'{result["torque_bound_inf"]:g}, e_max {result["tip_velocity_error_bound_m_s"]:.3g} '
            f'm/s, stated bound h >= -gamma = {-result["gamma_m"] * MM_PER_M:.4f} mm'
        )
        lines.append(f'{"variant":<24}{"runs":>6}{"unsafe":>8}{"worst min h (mm)":>18}'
                     f'{"median min h (mm)":>19}')
        for row in result['rows']:
            worst, median = row['worst_min_h_m'] * MM_PER_M, row['median_min_h_m'] * MM_PER_M
            lines.append(f'{row["variant"]:<24}{row["runs"]:>6}{row["unsafe_runs"]:>8}'
                         f'{worst:>18.4f}{median:>19.4f}')
    else:
        lines[0] += f', reference {result.get("reference", "time")}'
        lines.append(f'{"group":<28}{"runs":>6}{"unsafe":>8}{"worst min h (mm)":>18}'
                     f'{"median swept (deg)":>20}{"cut not made":>14}')
        for row in result['rows']:
            worst = row['worst_min_h_m'] * MM_PER_M
            lines.append(f'{row["group"]:<28}{row["runs"]:>6}{row["unsafe_runs"]:>8}'
                         f'{worst:>18.4f}{row["median_swept_deg"]:>20.1f}'
                         f'{row.get("tasks_not_done", 0):>14}')
        for run in result.get('tasks_not_done', []):
            lines.append(f'  seed {run["seed"]}: {"; ".join(run["reasons"])}')
    return '\n'.join(lines)


def register(commands: argparse._SubParsersAction) -> None:
    """
    Add `esd robustness`.

    :param commands: the `esd` sub-parsers.
    """
    parser = commands.add_parser(
        'robustness', help='Monte Carlo safety under disturbance (pure-numpy loop, parallel)',
        description='Seeded Monte Carlo on the pure-numpy closed loop. With a scenario: each '
        'seed with the nominal filter and with the robust (ISSf) margin, against the stated '
        'bound h >= -gamma(||d||). With `random`: one random scenario per seed. Exit 0 when the '
        'robust variant (or every random scenario) stayed safe, 1 otherwise.',
    )
    parser.add_argument('scenario', nargs='?', default=DEFAULT_SCENARIO,
                        help=f'scenario file or bundled name, or `random` (default '
                        f'{DEFAULT_SCENARIO})')
    parser.add_argument('--seeds', type=int, default=DEFAULT_SEEDS,
                        help=f'number of seeded runs (default {DEFAULT_SEEDS})')
    parser.add_argument('--first-seed', type=int, default=0, help='first seed (default 0)')
    parser.add_argument('--disturbance', default='none',
                        help='disturbance SPEC (see esd_ros/core/disturbance.py), e.g. '
                        "'torque=random:2e-5,2e-8,5e-9@5'")
    parser.add_argument('--reference', choices=['time', 'progress'], default=None,
                        help="how the reference moves (default: the scenario's, else time; "
                        'progress waits for a tip the filter slows)')
    parser.add_argument('--duration', type=number, default=None,
                        help="run length in s (default: the scenario's)")
    parser.add_argument('--margin', type=number, default=None,
                        help='robust variant: disturbance margin in m/s (default: the stated '
                        'e_max)')
    parser.add_argument('--issf-epsilon', type=number, default=None,
                        help='robust variant: also the ISSf term ||grad h||^2 / epsilon')
    parser.add_argument('--jobs', type=int, default=min(os.cpu_count() or 1, MAX_JOBS),
                        help='worker processes (default: the number of cores)')
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.set_defaults(handler=command_robustness)

"""`esd sweep`: lockstep runs of one scenario over several alphas, in parallel; table + figures."""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

from esd_ros.commands.common import (
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    EXIT_RUN_FAILED,
    EXIT_SAFE,
    EXIT_UNSAFE,
    default_bag_path,
    duration_problem,
    error,
    number,
    one_line,
    path_problem,
    rate_problem,
)

DEFAULT_SWEEP_ROOT = Path('bags')
TABLE_FILE = 'sweep.txt'
JSON_FILE = 'sweep.json'
OVERLAY_FILE = 'sweep.png'
ALPHA_FIGURE_FILE = 'sweep-alpha.png'
DIP_FIGURE_FILE = 'sweep-dip.png'
# Recorded like `esd sim` but zstd-compressed: a sweep writes many full-rate bags.
SWEEP_RECORDER_PARAMETERS = {'recorder': {'compression': 'zstd'}}
# Each run has its own DDS domain id, distinct from the parent's: 0..101 leaves 101 of them.
MAX_RUNS = 101
MAX_JOBS = 64  # processes at a time (each a whole graph); more only thrash the cores


def positive_int(text: str) -> int:
    """
    Parse an integer >= 1 (argparse type).

    :param text: the argument.
    :return: the number.
    :raises argparse.ArgumentTypeError: naming the argument.
    """
    try:
        value = int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f'{text!r} is not an integer') from err
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be >= 1, got {text!r}')
    return value


def bag_name(alpha: float) -> str:
    """
    Name the bag of one run.

    :param alpha: the run's alpha (1/s).
    :return: ``alpha-<alpha>``.
    """
    return f'alpha-{alpha:g}'


def _argument_problem(args: argparse.Namespace, alphas: list[float]) -> str | None:
    """
    Check a sweep's numbers and paths against the run bounds before anything is made.

    :param args: the parsed arguments.
    :param alphas: the distinct alphas, in order.
    :return: None when every argument is usable, else the one-line message.
    """
    from esd_ros.core.bounds import check_alpha

    problem = rate_problem(args.rate)
    if problem is not None:
        return f'--rate: {problem}'
    if args.duration is not None:
        problem = duration_problem(args.duration)
        if problem is not None:
            return f'--duration: {problem}'
    if len(alphas) > MAX_RUNS:
        return f'--alpha: at most {MAX_RUNS} values (one DDS domain each), got {len(alphas)}'
    names: dict[str, float] = {}
    for alpha in alphas:
        problem = check_alpha(alpha, args.rate)
        if problem is not None:
            return f'--alpha: {problem}'
        if bag_name(alpha) in names:
            return (f'--alpha: {alpha!r} and {names[bag_name(alpha)]!r} would share the bag '
                    f'{bag_name(alpha)} (give them as distinct to 6 significant digits)')
        names[bag_name(alpha)] = alpha
    if args.jobs is not None and args.jobs > MAX_JOBS:
        return f'--jobs: at most {MAX_JOBS}, got {args.jobs}'
    for option, value in (('--out', args.out), ('--output', args.output)):
        problem = None if value is None else path_problem(value)
        if problem is not None:
            return f'{option}: {problem}'
    return None


def command_sweep(args: argparse.Namespace) -> int:
    """Run the sweep, print the table, write the bags, the JSON and the figures."""
    from esd_ros.core.planner import CutPlanner
    from esd_ros.core.scenario import ScenarioError, load_scenario, resolve_scenario_path
    from esd_ros.core.timebase import period_ns, tick_count
    from esd_ros.studies.sweep import (
        ProgressLine,
        SweepJob,
        build_table,
        child_domain_id,
        parent_domain_id,
        run_sweep,
        write_json,
    )

    alphas = list(dict.fromkeys(args.alpha))  # repeated values run once
    problem = _argument_problem(args, alphas)
    if problem is not None:
        error(problem)
        return EXIT_BAD_INPUT
    try:
        scenario = load_scenario(args.scenario)
        for alpha in alphas:
            scenario.with_overrides(alpha=alpha, duration=args.duration)
    except ScenarioError as err:
        error(str(err))
        return EXIT_BAD_INPUT
    out = Path(args.out) if args.out else default_bag_path(f'sweep-{scenario.name}',
                                                           root=DEFAULT_SWEEP_ROOT)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        error(f'{out}: the sweep directory exists and is not an empty directory (choose another '
              '--out)')
        return EXIT_BAD_INPUT
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        error(f'{out}: cannot create the sweep directory: {one_line(err)}')
        return EXIT_BAD_INPUT
    figure_path = Path(args.output) if args.output else out / OVERLAY_FILE

    scenario_file = str(resolve_scenario_path(args.scenario))
    parent = parent_domain_id()
    jobs = [
        SweepJob(index=index, scenario=scenario_file, alpha=alpha,
                 bag=str(out / bag_name(alpha)), duration=args.duration, rate_hz=args.rate,
                 domain_id=child_domain_id(parent, index),
                 node_parameters=SWEEP_RECORDER_PARAMETERS)
        for index, alpha in enumerate(alphas)
    ]
    run_s = args.duration if args.duration is not None else CutPlanner(scenario).duration
    ticks = tick_count(run_s, period_ns(args.rate)) + 1
    processes = min(args.jobs, len(jobs)) if args.jobs else min(len(jobs), os.cpu_count() or 1)
    progress = ProgressLine(f'sweep {scenario.name}', [ticks] * len(jobs))
    try:
        rows = run_sweep(jobs, processes=processes, progress=progress)
    except KeyboardInterrupt:
        progress.close()
        error(f'interrupted: the bags so far are in {out}')
        return EXIT_INTERRUPTED
    progress.close()

    table = build_table(rows)
    print(f'{scenario.name}: {len(rows)} lockstep runs, {processes} at a time, '
          f'{run_s:.3f} s each at {args.rate:g} Hz')
    print(table)
    (out / TABLE_FILE).write_text(table + '\n', encoding='utf-8')
    write_json(rows, out / JSON_FILE, scenario=scenario.name)
    figures_written = _write_figures(rows, figure_path, out, scenario.name)
    print(f'bags, table and figures: {out}')
    if any(row.error == 'interrupted' for row in rows):
        return EXIT_INTERRUPTED
    if not figures_written or any(row.error is not None for row in rows):
        return EXIT_RUN_FAILED
    return EXIT_SAFE if all(row.safe for row in rows) else EXIT_UNSAFE


def _write_figures(rows: list, overlay: Path, directory: Path, scenario: str) -> bool:
    """
    Write the overlay of every completed run, the zoom on the dip and min h against alpha.

    :param rows: the sweep's rows.
    :param overlay: the overlay PNG.
    :param directory: where the dip and min-h-against-alpha PNGs go.
    :param scenario: the scenario's name.
    :return: whether the figures were written.
    """
    from esd_ros.analysis.plots import (
        PlotError,
        build_dip_figure,
        build_figure,
        read_series,
        save_figure,
    )
    from esd_ros.bags.reader import BagReadError
    from esd_ros.studies.sweep import build_alpha_figure

    alpha_figure, dip_figure = directory / ALPHA_FIGURE_FILE, directory / DIP_FIGURE_FILE
    done = sorted((row for row in rows if row.error is None), key=lambda row: row.alpha)
    if not done:
        return False
    try:
        runs = [read_series(row.bag) for row in done]
        print(f'figure: {save_figure(build_figure(runs), overlay)}')
        # The dip figure details the run that came closest to (or went past) the boundary.
        lowest = min(range(len(done)), key=lambda i: math.inf if done[i].min_h is None
                     else done[i].min_h)
        dips = [runs[lowest]] + runs[:lowest] + runs[lowest + 1:]
        print(f'figure: {save_figure(build_dip_figure(dips), dip_figure)}')
        if len(done) > 1:
            print(f'figure: {save_figure(build_alpha_figure(done, scenario), alpha_figure)}')
    except (BagReadError, PlotError) as err:
        error(str(err))
        return False
    return True


def register(commands: argparse._SubParsersAction) -> None:
    """
    Add `esd sweep`.

    :param commands: the `esd` sub-parsers.
    """
    sweep = commands.add_parser(
        'sweep', help='lockstep runs over several alphas in parallel: table + overlay figure',
        description='Run the node graph of one scenario in lockstep once per alpha, in '
        'parallel processes (each its own DDS participant, discovery off), one bag each; print '
        'the table (alpha, min h, swept degrees, clearance, tracking error, measured lambda, '
        'verdict) and write the overlay figure. Exit 0 all safe, 1 some run unsafe, 2 bad '
        'input, 3 a run failed, 130 interrupted.',
    )
    sweep.add_argument('scenario', help='scenario file or bundled name (scenario1..scenario4)')
    sweep.add_argument('--alpha', type=number, nargs='+', required=True,
                       metavar='A', help='CBF gains to run (1/s; each at most '
                       'esd_ros.core.bounds.alpha_limit at the rate)')
    sweep.add_argument('--jobs', type=positive_int, default=None,
                       help='runs at a time (default: min(runs, CPU count))')
    sweep.add_argument('--duration', type=number, default=None,
                       help="run length in s (default: the scenario's)")
    sweep.add_argument('--rate', type=number, default=1000.0,
                       help='plant rate in Hz (default 1000)')
    sweep.add_argument('--out', default=None,
                       help='directory for the bags, table and figures '
                       '(default: bags/sweep-<scenario>-<UTC timestamp>)')
    sweep.add_argument('-o', '--output', default=None,
                       help=f'overlay figure PNG (default: OUT/{OVERLAY_FILE})')
    sweep.set_defaults(handler=command_sweep)


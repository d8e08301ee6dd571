"""`esd launch`: the node graph as one OS process per node, recorded, stopped cleanly, verified."""

from __future__ import annotations

import argparse
from pathlib import Path

from esd_ros.commands.common import (
    EXIT_BAD_INPUT,
    EXIT_RUN_FAILED,
    BadRunInput,
    add_run_arguments,
    check_run_input,
    error,
    print_verdict,
)


def command_launch(args: argparse.Namespace) -> int:
    """Run one process per node, record the bag, stop everything in order, print the verdict."""
    from esd_ros.nodes.common import RunMode

    # Everything the nodes would reject is checked before a process starts.
    try:
        checked = check_run_input(args)
    except BadRunInput:
        return EXIT_BAD_INPUT
    effective, bag = checked.scenario, checked.bag

    from esd_ros.bag_reader import BagReadError
    from esd_ros.launcher import (
        Launcher,
        LaunchError,
        LaunchOptions,
        NodeDiedError,
        format_timing,
        measure_timing,
    )
    from esd_ros.verify import verify_bag

    mode = RunMode.parse(args.mode)
    options = LaunchOptions(
        scenario=str(checked.scenario_path.resolve()),
        bag=bag,
        mode=mode,
        duration=args.duration,
        alpha=args.alpha,
        rate_hz=args.rate,
        log_dir=Path(args.log_dir) if args.log_dir else None,
    )
    print(f'{effective.name}: launching 5 node processes ({mode.value}); '
          f'logs in {options.logs}', flush=True)
    try:
        result = Launcher(options).run()
    except NodeDiedError as err:
        error(f'{err}; every other node was stopped. Last lines of {err.log_path}:')
        for line in err.last_lines:
            print(f'  {err.node}: {line}')
        print(f'bag so far: {bag}')
        return EXIT_RUN_FAILED
    except LaunchError as err:
        error(f'the launch failed: {err} (logs: {options.logs}, bag so far: {bag})')
        return EXIT_RUN_FAILED
    try:
        report = verify_bag(bag)
        timing = measure_timing(bag, rate_hz=args.rate, mode=mode)
    except BagReadError as err:
        error(str(err))
        return EXIT_RUN_FAILED
    ran = (f'{result.sim_seconds:.3f} s simulated in {result.wall_seconds:.2f} s wall'
           if mode is RunMode.LOCKSTEP and result.sim_seconds is not None
           else f'{result.wall_seconds:.2f} s wall')
    print(f'{effective.name}: {mode.value}, {ran}, connected in {result.connect_seconds:.2f} s')
    stops = ', '.join(f'{name} needed {how}' for name, how in result.escalations.items())
    if stops:
        print(f'warning: stopping: {stops}')
    print(format_timing(timing))
    return print_verdict(
        report, bag, interrupted=result.interrupted,
        stopped='every node was stopped and the bag closed with all it received',
    )


def register(commands: argparse._SubParsersAction) -> None:
    """
    Add `esd launch`.

    :param commands: the `esd` sub-parsers.
    """
    launch = commands.add_parser(
        'launch', help='run the graph as one OS process per node, record, verify',
        description='Start recorder, planner, safety_filter, velocity_controller and '
        'endoscope_plant as separate processes (the node executables, as `ros2 run` starts '
        'them), wait until every publisher and subscription is connected, run, stop every '
        'process in order (recorder last), verify the bag. '
        'Exit 0 safe, 1 unsafe, 2 bad input, 3 a node died or the graph failed, 130 interrupted.',
    )
    add_run_arguments(launch, default_mode='realtime')
    launch.add_argument('--log-dir', default=None,
                        help="directory of the nodes' log files (default: <bag>-logs)")
    launch.set_defaults(handler=command_launch)

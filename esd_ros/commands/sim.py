"""`esd sim`: the whole node graph in one process, recorded to MCAP, then the verdict."""

from __future__ import annotations

import argparse

from esd_ros.commands.common import (
    EXIT_BAD_INPUT,
    EXIT_RUN_FAILED,
    BadRunInput,
    add_run_arguments,
    check_run_input,
    discard_unrun_bag,
    error,
    filter_rule_parameters,
    one_line,
    print_verdict,
)


def command_sim(args: argparse.Namespace) -> int:
    """Run the whole node graph in one process, record the bag, print the verdict."""
    from esd_ros.contract.modes import RunMode
    from esd_ros.core.disturbance import DisturbanceSpecError, parse_disturbance
    from esd_ros.ros.executors import ExecutorKind

    try:
        disturbance = parse_disturbance(args.disturbance)
    except DisturbanceSpecError as err:
        error(f'--disturbance: {one_line(err)}')
        return EXIT_BAD_INPUT
    try:
        checked = check_run_input(args)
    except BadRunInput:
        return EXIT_BAD_INPUT
    effective, bag = checked.scenario, checked.bag

    from esd_ros.analysis.verify import BagReadError, verify_bag
    from esd_ros.ros.graph import GraphError, GraphOptions, InProcessGraph

    options = GraphOptions(
        scenario=str(checked.scenario_path),
        bag=bag,
        mode=RunMode.parse(args.mode),
        executor=ExecutorKind.parse(args.executor),
        rate_hz=args.rate,
        duration=checked.duration,
        alpha=args.alpha,
        reference=checked.reference,
        log_level='info' if args.verbose else 'warn',
        node_parameters=filter_rule_parameters(args) | (
            {'endoscope_plant': {'disturbance': disturbance.to_spec()}}
            if not disturbance.is_zero else {}),
    )
    try:
        graph = InProcessGraph(options)
    except Exception as err:  # noqa: BLE001 - whatever a node refuses before the run is input
        # Nothing ran: no traceback, no bag (the recorder, built first, has recorded nothing).
        left = '' if discard_unrun_bag(checked) else f' (bag left: {bag})'
        error(f'a node refused the run before it started: {type(err).__name__}: '
              f'{one_line(err)}{left}')
        return EXIT_BAD_INPUT
    try:
        with graph:
            result = graph.run()
    except GraphError as err:
        error(f'the graph failed: {err} (bag so far: {bag})')
        return EXIT_RUN_FAILED
    try:
        report = verify_bag(bag)
    except BagReadError as err:
        error(str(err))
        return EXIT_RUN_FAILED
    print(
        f'{effective.name}: {result.ticks} ticks, {result.sim_seconds:.3f} s simulated in '
        f'{result.wall_seconds:.2f} s wall ({result.speed_factor:.2f} sim-s/wall-s, '
        f'{options.executor.value} executor, {options.mode.value})'
    )
    for loop in result.loops:
        print(
            f'  {loop.node}: {loop.achieved_rate_hz:.0f} of {loop.rate_hz:g} Hz, '
            f'{loop.late_share:.1%} late ticks, {loop.missed_periods} missed periods'
        )
    if result.loops:
        print(f'  plant physics: every period integrated, {result.dropped_periods} dropped '
              '(stalls of the process beyond its catch-up)')
    for topic in result.unrecorded_foreign_topics:
        error(f'{topic}: a publisher outside this process joined during the run; the bag lacks '
              'its messages')
    return print_verdict(report, bag, interrupted=result.interrupted,
                         stopped='the bag holds every message received until Ctrl-C')


def register(commands: argparse._SubParsersAction) -> None:
    """
    Add `esd sim`.

    :param commands: the `esd` sub-parsers.
    """
    sim = commands.add_parser(
        'sim', help='run the whole node graph in one process, record the bag, print the verdict',
        description='Run planner, safety_filter, velocity_controller, endoscope_plant and '
        'recorder in one process, record every topic to MCAP, verify the bag. '
        "Exit: the verdict's status as `esd verify` gives it (0 SAFE, 1 UNSAFE, 4 INCOMPLETE, "
        '5 UNVERIFIABLE, 6 TASK_NOT_DONE), 2 bad input, 3 the graph failed, 130 interrupted.',
    )
    add_run_arguments(sim, default_mode='lockstep')
    sim.add_argument('--executor', choices=['events', 'single'], default='events',
                     help='rclpy executor (default events, driven by spin_once)')
    sim.add_argument('--disturbance', default='none',
                     help="plant disturbance SPEC, e.g. 'torque=random:2e-5,2e-8,5e-9@5;seed=1' "
                     '(esd_ros/core/disturbance.py); recorded in the bag')
    sim.add_argument('--verbose', action='store_true', help="show the nodes' info logs")
    sim.set_defaults(handler=command_sim)

"""`esd launch`: the node graph as one OS process per node, recorded, stopped cleanly, verified."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from esd_ros.commands.common import (
    EXIT_BAD_INPUT,
    EXIT_INCOMPLETE,
    EXIT_RUN_FAILED,
    EXIT_SAFE,
    EXIT_TASK_NOT_DONE,
    BadRunInput,
    add_run_arguments,
    check_run_input,
    discard_unrun_bag,
    error,
    filter_rule_parameters,
    namespace_argument,
    one_line,
    positive_float,
    print_verdict,
)
from esd_ros.contract.units import NS_PER_S


def fault_argument(text: str) -> Any:
    """
    Parse ``--fault NODE:stop@T[+D]`` / ``NODE:kill@T`` (argparse type).

    :param text: the argument.
    :return: the FaultSpec.
    :raises argparse.ArgumentTypeError: naming the spec and what is wrong.
    """
    from esd_ros.launch.launcher import parse_fault

    try:
        return parse_fault(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def _check_faults(faults: list[Any], duration: float | None, realtime: bool) -> bool:
    """
    Refuse a fault that cannot happen during a realtime run (nothing starts then).

    :param faults: the parsed specs.
    :param duration: the run's wall time (s).
    :param realtime: whether T is within a known duration.
    :return: True when every fault falls inside the run.
    """
    if not realtime or duration is None:
        return True
    late = [fault for fault in faults if fault.at_s >= duration]
    for fault in late:
        error(f'--fault {fault}: T = {fault.at_s:g} s is not before the end of the run '
              f'({duration:g} s after the plant started)')
    return not late


def _print_plant_tail(result: Any) -> None:
    """Say whether the bag ends with the plant's last state (what the drain waited for)."""
    if result.plant_last_stamp_ns is None:
        return
    stamp = result.plant_last_stamp_ns / NS_PER_S
    states = ('' if result.plant_states_published is None
              else f', {result.plant_states_published} states published')
    if result.bag_ends_with_last_state:
        end = ('ends with it' if result.bag_last_stamp_ns >= result.plant_last_stamp_ns
               else 'ends one period before it')
        print(f'plant: last state stamped {stamp:.3f} s{states}; the bag {end}')
    elif result.bag_last_stamp_ns is not None:
        short = (result.plant_last_stamp_ns - result.bag_last_stamp_ns) / NS_PER_S
        error(f"the bag ends {short:.3f} s before the plant's last state (stamped {stamp:.3f} s"
              f'{states}; the bag holds {result.bag_states})')


def _print_faults(result: Any) -> None:
    for fault in result.faults:
        resumed = ('' if fault.resumed_at_s is None
                   else f', continued at t = {fault.resumed_at_s:.3f} s')
        detected = ('' if fault.detected_after_s is None
                    else f', detected after {fault.detected_after_s:.3f} s')
        print(f'fault {fault.spec}: at t = {fault.at_s:.3f} s{resumed}{detected}')
    if result.longest_quiet_s:
        quiet = ', '.join(f'{name} {seconds:.3f} s'
                          for name, seconds in sorted(result.longest_quiet_s.items()))
        print(f'liveness: longest quiet per node: {quiet}')
    if result.starved_s:
        starved = ', '.join(f'{name} {seconds:.3f} s'
                            for name, seconds in sorted(result.starved_s.items()))
        print(f'warning: quiet beyond the liveness timeout while waiting for a CPU (the machine '
              f'is overloaded; not counted against them): {starved}')


def _report(bag: Path, result: Any, mode: Any, rate_hz: float, *,
            failed: bool) -> int:
    """
    Verify the bag and print the run's tables and the verdict.

    :param bag: the bag directory.
    :param result: the LaunchResult.
    :param mode: the RunMode.
    :param rate_hz: the nominal rate.
    :param failed: whether the graph failed during the run (exit 3 whatever the verdict).
    :return: the exit status.
    """
    from esd_ros.analysis.verify import verify_bag
    from esd_ros.bags.reader import BagReadError
    from esd_ros.contract.modes import RunMode
    from esd_ros.launch.launcher import format_timing, measure_timing

    try:
        report = verify_bag(bag)
        timing = measure_timing(bag, rate_hz=rate_hz, mode=mode)
    except BagReadError as err:
        error(str(err))
        return EXIT_RUN_FAILED
    ran = (f'{result.sim_seconds:.3f} s simulated in {result.wall_seconds:.2f} s wall'
           if mode is RunMode.LOCKSTEP and result.sim_seconds is not None
           else f'{result.wall_seconds:.2f} s wall')
    print(f'{report.scenario}: {mode.value}, {ran}, connected in {result.connect_seconds:.2f} s')
    stops = ', '.join(f'{name} needed {how}' for name, how in result.escalations.items())
    if stops:
        print(f'warning: stopping: {stops}')
    _print_faults(result)
    _print_plant_tail(result)
    print(format_timing(timing))
    code = print_verdict(
        report, bag, interrupted=result.interrupted,
        stopped='every node was stopped and the bag closed with all it received',
    )
    if failed:
        return EXIT_RUN_FAILED
    if result.bag_ends_with_last_state is False and code in (EXIT_SAFE, EXIT_TASK_NOT_DONE):
        # The launcher knows of plant states the bag lacks: it does not cover the run.
        error("exit 4 (INCOMPLETE): the bag lacks the plant's last states (see above)")
        return EXIT_INCOMPLETE
    return code


def _refusal(lines: Any) -> str:
    """
    Pick a refusing node's reason from the last lines of its log.

    :param lines: the log's last lines.
    :return: its last ``error:`` line (what a node prints before exit 2), else its last line.
    """
    lines = [line for line in lines if line.strip()]
    errors = [line for line in lines if line.lstrip().startswith('error:')]
    return one_line((errors or lines or ['(no log output)'])[-1])


def command_launch(args: argparse.Namespace) -> int:
    """Run one process per node, record the bag, stop everything in order, print the verdict."""
    from esd_ros.contract.modes import RunMode

    mode = RunMode.parse(args.mode)
    faults = list(args.fault or [])
    # Everything the nodes would reject is checked before a process starts.
    try:
        checked = check_run_input(args)
    except BadRunInput:
        return EXIT_BAD_INPUT
    effective, bag = checked.scenario, checked.bag
    duration = args.duration
    if duration is None and mode is RunMode.REALTIME:
        from esd_ros.core.planner import CutPlanner

        duration = CutPlanner(effective).duration
    if not _check_faults(faults, duration, mode is RunMode.REALTIME):
        return EXIT_BAD_INPUT

    from esd_ros.launch.launcher import Launcher, LaunchError, LaunchOptions, NodeDiedError

    options = LaunchOptions(
        scenario=str(checked.scenario_path.resolve()),
        bag=bag,
        mode=mode,
        duration=checked.duration,
        alpha=args.alpha,
        reference=checked.reference,
        rate_hz=args.rate,
        log_dir=Path(args.log_dir) if args.log_dir else None,
        liveness_timeout_s=args.liveness_timeout,
        faults=tuple(faults),
        namespace=args.namespace,
        node_parameters=filter_rule_parameters(args),
    )
    print(f'{effective.name}: launching 5 node processes ({mode.value}); '
          f'logs in {options.logs}; liveness timeout {options.liveness_timeout:g} s', flush=True)
    launcher = Launcher(options)
    try:
        result = launcher.run()
    except LaunchError as err:
        if (isinstance(err, NodeDiedError) and err.returncode == EXIT_BAD_INPUT
                and not launcher.connected.is_set()):
            # A node refused its input before the graph ran (what check_run_input missed):
            # bad input, one line with the node's reason, no bag.
            left = '' if discard_unrun_bag(checked) else f', bag left: {bag}'
            error(f'node {err.node} refused the run before it started: '
                  f'{_refusal(err.last_lines)} (log: {err.log_path}{left})')
            return EXIT_BAD_INPUT
        if err.result is None or not bag.exists():
            error(f'the launch failed: {err} (logs: {options.logs}, bag so far: {bag})')
            return EXIT_RUN_FAILED
        # Failed while it ran (a node died or went quiet): the graph was stopped in order, the
        # bag holds what was recorded; its verdict is printed, the exit status is 3.
        lines = getattr(err, 'last_lines', ())
        log = getattr(err, 'log_path', None)
        error(f'{err}; every other node was stopped'
              + (f'. Last lines of {log}:' if lines and log else ''))
        for line in lines if isinstance(err, NodeDiedError) else lines[-3:]:
            print(f'  {err.node}: {line}')
        code = _report(bag, err.result, mode, args.rate, failed=True)
        error(f'{err} (exit {code}; the verdict above is of what was recorded)')
        return code
    return _report(bag, result, mode, args.rate, failed=False)


def register(commands: argparse._SubParsersAction) -> None:
    """
    Add `esd launch`.

    :param commands: the `esd` sub-parsers.
    """
    from esd_ros.core.defaults import DEFAULT_LIVENESS_TIMEOUT_S

    launch = commands.add_parser(
        'launch', help='run the graph as one OS process per node, record, verify',
        description='Start recorder, planner, safety_filter, velocity_controller and '
        'endoscope_plant as separate processes (the node executables, as `ros2 run` starts '
        'them), wait until every publisher and subscription is connected, run, stop every '
        'process in order (plant first, recorder last), verify the bag. A node that dies or '
        'goes quiet for longer than the liveness timeout stops the graph. '
        'Exit 0 safe, 1 unsafe, 2 bad input, 3 a node died, went quiet or the graph failed '
        '(the verdict of what was recorded is still printed), 130 interrupted.',
    )
    add_run_arguments(launch, default_mode='realtime')
    launch.add_argument('--namespace', type=namespace_argument, default='/', metavar='NS',
                        help='run every node (and so every topic) in this ROS namespace, e.g. '
                        '/arm1: graphs in different namespaces share a domain without '
                        'cross-talk; in lockstep /clock is remapped into it (default /)')
    launch.add_argument('--log-dir', default=None,
                        help="directory of the nodes' log files (default: <bag>-logs)")
    launch.add_argument('--liveness-timeout', type=positive_float,
                        default=DEFAULT_LIVENESS_TIMEOUT_S, metavar='S',
                        help='a node whose per-tick output (the recorder: its bag) stops for '
                        'longer than this, or whose process is stopped that long, stops the '
                        f'graph with exit 3 (default {DEFAULT_LIVENESS_TIMEOUT_S:g} s; at least '
                        '5 periods of --rate)')
    launch.add_argument('--fault', action='append', type=fault_argument, default=None,
                        metavar='NODE:stop@T[+D]|NODE:kill@T',
                        help='inject a fault T s after the plant started: SIGSTOP NODE (then '
                        'SIGCONT after D s, if given) or SIGKILL it; repeatable. A stop shorter '
                        'than the liveness timeout is survived')
    launch.set_defaults(handler=command_launch)

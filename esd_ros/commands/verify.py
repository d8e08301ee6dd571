"""`esd verify`: offline verification of a recorded run from the bag alone."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from esd_ros.commands.common import EXIT_BAD_INPUT, error, namespace_argument


def command_verify(args: argparse.Namespace) -> int:
    """Verify a bag offline; print the table or one JSON object."""
    from esd_ros.analysis.verify import BagReadError, format_report, verify_bag
    from esd_ros.core.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(args.scenario) if args.scenario else None
        report = verify_bag(Path(args.bag), scenario=scenario, namespace=args.namespace)
    except (BagReadError, ScenarioError) as err:
        if args.json:
            print(json.dumps({'source': args.bag, 'error': str(err), 'verdict': 'UNREADABLE',
                              'exit_code': EXIT_BAD_INPUT, 'reasons': [str(err)]}))
        else:
            error(str(err))
        return EXIT_BAD_INPUT
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(format_report(report))
    return report.exit_code


def register(commands: argparse._SubParsersAction) -> None:
    """
    Add `esd verify`.

    :param commands: the `esd` sub-parsers.
    """
    verify = commands.add_parser(
        'verify', help='verify h(x) >= 0 from a bag alone',
        description='Offline verification from the bag alone (scenario from /scenario, tip from '
        '/ee_pose header stamps; every other topic is used when present): safety, the CBF '
        'condition, the velocity loop rate lambda vs alpha, the cut, filter activity, '
        "completeness, the bag's CRCs. A truncated bag (writer killed) is read up to the cut "
        'and judged. The verdict is the strictest that applies. Exit 0 SAFE; 1 UNSAFE (a '
        'judged sample violates h >= -1e-6 m); 2 unreadable; 4 INCOMPLETE (truncated, or the '
        '/ee_pose samples do not cover the run: start, end, gaps); 5 UNVERIFIABLE (non-finite '
        'or implausible samples, a CRC mismatch, conflicting scenarios); 6 TASK_NOT_DONE (safe, '
        'but the tip never moved or the cut was not made).',
    )
    verify.add_argument('bag', help='rosbag2 MCAP directory (closed or not) or a .mcap file')
    verify.add_argument('--json', action='store_true', help='print one JSON object')
    verify.add_argument('--scenario', metavar='FILE', default=None,
                        help='judge against this scenario file (or bundled name); when it '
                        "differs from the bag's /scenario the run is judged against both and "
                        'the verdict is at least UNVERIFIABLE')
    verify.add_argument('--namespace', type=namespace_argument, default=None, metavar='NS',
                        help='judge the graph of this ROS namespace (e.g. /arm1), for a bag that '
                        "holds several; default: the bag's one graph")
    verify.set_defaults(handler=command_verify)

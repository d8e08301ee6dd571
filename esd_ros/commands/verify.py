"""`esd verify`: offline verification of a recorded run from the bag alone."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from esd_ros.commands.common import EXIT_BAD_INPUT, error


def command_verify(args: argparse.Namespace) -> int:
    """Verify a bag offline; print the table or one JSON object."""
    from esd_ros.model.scenario import ScenarioError, load_scenario
    from esd_ros.verify import BagReadError, format_report, verify_bag

    try:
        scenario = load_scenario(args.scenario) if args.scenario else None
        report = verify_bag(Path(args.bag), scenario=scenario)
    except (BagReadError, ScenarioError) as err:
        if args.json:
            print(json.dumps({'source': args.bag, 'error': str(err), 'verdict': 'UNREADABLE'}))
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
        'completeness. A truncated bag (writer killed) is read up to the cut and judged. '
        'Exit 0 safe, 1 unsafe, 2 unreadable.',
    )
    verify.add_argument('bag', help='rosbag2 MCAP directory (closed or not) or a .mcap file')
    verify.add_argument('--json', action='store_true', help='print one JSON object')
    verify.add_argument('--scenario', metavar='FILE', default=None,
                        help="judge against this scenario file (or bundled name) instead of "
                        "the bag's /scenario")
    verify.set_defaults(handler=command_verify)

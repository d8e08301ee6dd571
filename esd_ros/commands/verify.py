"""`esd verify`: offline verification of h(x) >= 0 from a bag alone."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from esd_ros.commands.common import EXIT_BAD_INPUT, error


def command_verify(args: argparse.Namespace) -> int:
    """Verify a bag offline; print the table or one JSON object."""
    from esd_ros.verify import BagReadError, format_report, verify_bag

    try:
        report = verify_bag(Path(args.bag))
    except BagReadError as err:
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
        description='Offline verification from the bag alone (scenario from /scenario). '
        'Exit 0 safe, 1 unsafe, 2 unreadable.',
    )
    verify.add_argument('bag', help='rosbag2 MCAP directory')
    verify.add_argument('--json', action='store_true', help='print one JSON object')
    verify.set_defaults(handler=command_verify)

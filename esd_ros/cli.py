"""
The `esd` command: what ros2 run / ros2 bag would do here, and the safety verdict.

Each subcommand lives in its own module under :mod:`esd_ros.commands`. Exit statuses:
0 safe, 1 unsafe, 2 bad input or unreadable bag, 3 the graph failed, 130 interrupted.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from esd_ros.commands import register_all
from esd_ros.commands.common import EXIT_BAD_INPUT, error
from esd_ros.core.resources import ShareDirectoryError


def build_parser() -> argparse.ArgumentParser:
    """:return: the `esd` argument parser."""
    parser = argparse.ArgumentParser(
        prog='esd',
        description='CBF safety-critical control for robotic ESD: run, record and verify.',
    )
    register_all(parser.add_subparsers(dest='command', required=True, metavar='COMMAND'))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """
    Entry point of the `esd` console script.

    :param argv: arguments (default: sys.argv[1:]).
    :return: the exit status.
    """
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except ShareDirectoryError as err:
        # An install without its data files: say where it looked, not a traceback.
        error(str(err))
        return EXIT_BAD_INPUT


if __name__ == '__main__':
    raise SystemExit(main())

"""`esd plot`: the paper's figures (tip path, h per constraint, velocity tracking) from bags."""

from __future__ import annotations

import argparse
from pathlib import Path

from esd_ros.commands.common import EXIT_BAD_INPUT, EXIT_SAFE, error

OVERLAY_SUFFIX = '-overlay'


def default_output(bags: list[str]) -> Path:
    """
    Choose where the figure goes by default: beside the (first) bag, never inside it.

    :param bags: the bag directories given.
    :return: ``<bag>.png`` for one bag, ``<first bag>-overlay.png`` for several.
    """
    first = Path(bags[0].rstrip('/'))
    suffix = OVERLAY_SUFFIX if len(bags) > 1 else ''
    return first.with_name(f'{first.name}{suffix}.png')


def command_plot(args: argparse.Namespace) -> int:
    """Read the bags, draw the figure, write the PNG."""
    from esd_ros.analysis.plots import PlotError, plot_bags
    from esd_ros.bags.reader import BagReadError

    output = Path(args.output) if args.output else default_output(args.bags)
    if output.suffix.lower() != '.png':
        error(f'{output}: the figure is written as PNG: give a .png file')
        return EXIT_BAD_INPUT
    try:
        written = plot_bags([Path(bag) for bag in args.bags], output)
    except (BagReadError, PlotError) as err:
        error(str(err))
        return EXIT_BAD_INPUT
    print(f'figure: {written}')
    return EXIT_SAFE


def register(commands: argparse._SubParsersAction) -> None:
    """
    Add `esd plot`.

    :param commands: the `esd` sub-parsers.
    """
    plot = commands.add_parser(
        'plot', help="the paper's figures from bags (PNG)",
        description="Draw the paper's Fig. 6/7 from bags alone: (a) the tip path, top view and "
        '3-D, with the reference, tumors, margins, marking points (safe blue, unsafe red) and '
        'the depth shell; (b) h per constraint over time; (c) desired, safe and current '
        'velocity. Several bags of one scenario overlay (e.g. an alpha sweep); the velocity '
        'panel shows the first. Exit 0 written; 2 (one line on stderr) for a bag that is '
        'unreadable, truncated, without /scenario or /ee_pose, or with non-finite or implausible '
        'tip positions, or an unwritable output.',
    )
    plot.add_argument('bags', nargs='+', metavar='BAG', help='rosbag2 MCAP directories')
    plot.add_argument('-o', '--output', default=None,
                      help='PNG file (default: <bag>.png beside the bag, '
                      f'<first bag>{OVERLAY_SUFFIX}.png for several)')
    plot.set_defaults(handler=command_plot)

"""`esd replay`: republish a bag with its recorded timing, like ``ros2 bag play``."""

from __future__ import annotations

import argparse
from collections.abc import Callable
import signal
import threading
from types import FrameType
from typing import Any

from esd_ros.commands.common import (
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    error,
    non_negative_float,
    positive_float,
)

EXIT_DONE = 0


# What signal.signal() takes and returns.
SignalHandler = Callable[[int, FrameType | None], Any] | int | signal.Handlers | None


def command_replay(args: argparse.Namespace) -> int:
    """Replay a bag until its end (or Ctrl-C with --loop); print what was published."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from esd_ros.bags.reader import BagReadError
    from esd_ros.ros.replay import BagReplayer, ReplayError, ReplayOptions

    options = ReplayOptions(
        rate=args.rate,
        loop=args.loop,
        topics=tuple(args.topics) if args.topics else None,
        clock=args.clock,
        wait_s=args.wait,
    )
    context = Context()
    # Our own SIGINT/SIGTERM handling: stop between two messages and close the node cleanly.
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    previous: dict[signal.Signals, SignalHandler] = {}
    try:
        try:
            replayer = BagReplayer(args.bag, options, context=context)
        except (BagReadError, ReplayError) as err:
            error(str(err))
            return EXIT_BAD_INPUT
        with replayer:
            if threading.current_thread() is threading.main_thread():
                for signum in (signal.SIGINT, signal.SIGTERM):
                    previous[signum] = signal.signal(signum, lambda *_: replayer.stop())
            note = ' (truncated bag: played as far as it goes)' if replayer.truncated else ''
            print(
                f'{args.bag}: replaying {len(replayer.messages)} messages on '
                f'{len(replayer.publishers)} topics, {replayer.recorded_seconds:.3f} s recorded, '
                f'at rate {args.rate:g}{" in a loop" if args.loop else ""}'
                f'{", with /clock" if args.clock else ""}{note}',
                flush=True,
            )
            result = replayer.play()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        rclpy.shutdown(context=context)
    print(
        f'published {result.published} messages ({result.passes} complete passes'
        f'{f", {result.clock_messages} /clock" if result.clock_messages else ""}) in '
        f'{result.wall_seconds:.3f} s wall'
    )
    if result.unmatched:
        print(f'no subscriber when playback started: {", ".join(result.unmatched)}')
    if result.skipped:
        print(f'not replayed (message type not installed): {", ".join(result.skipped)}')
    return EXIT_INTERRUPTED if result.interrupted else EXIT_DONE


def register(commands: argparse._SubParsersAction) -> None:
    """
    Add `esd replay`.

    :param commands: the `esd` sub-parsers.
    """
    replay = commands.add_parser(
        'replay', help='republish a bag with its recorded timing (like ros2 bag play)',
        description='Republish the recorded messages in record-time order, paced by the record '
        'times divided by --rate, with the recorded QoS (transient-local for /scenario, '
        '/reference_path, /markers). Waits up to --wait s for a subscriber on every topic '
        'before it starts. Exit 0 done, 2 unreadable bag or bad option, 130 interrupted.',
    )
    replay.add_argument('bag', help='rosbag2 MCAP directory (closed or not) or a .mcap file')
    replay.add_argument('--rate', type=positive_float, default=1.0,
                        help='playback speed factor (default 1)')
    replay.add_argument('--loop', action='store_true', help='start over at the end, until Ctrl-C')
    replay.add_argument('--topics', nargs='+', metavar='T', default=None,
                        help='only these topics (default: all)')
    replay.add_argument('--clock', action='store_true',
                        help='publish /clock from the record times (a recorded /clock is not '
                        'replayed then)')
    replay.add_argument('--wait', type=non_negative_float, default=2.0, metavar='S',
                        help='wait up to S seconds for subscribers before starting (default 2)')
    replay.set_defaults(handler=command_replay)

"""
Executor choice for spinning esd_ros nodes.

The EventsExecutor was ~5x faster per hop on these wheels, but only when driven through
``spin_once``: its ``spin()`` dispatched nothing and ignored Ctrl-C here. Every esd_ros loop is a
``spin_once`` loop, so either executor works; the events one is the default.
"""

from __future__ import annotations

import enum
import sys
from typing import TextIO

from rclpy.context import Context
from rclpy.executors import Executor, SingleThreadedExecutor

from esd_ros.contract.choices import parse_choice


class ExecutorKind(enum.Enum):
    EVENTS = 'events'
    SINGLE_THREADED = 'single'

    @classmethod
    def parse(cls, text: str) -> ExecutorKind:
        """
        Parse an executor name.

        :param text: 'events' or 'single'.
        :return: the kind.
        :raises ValueError: naming the accepted values.
        """
        return parse_choice(cls, text, 'executor')


def make_executor(kind: ExecutorKind, *, context: Context | None = None) -> Executor:
    """
    Create an executor.

    :param kind: which executor.
    :param context: the rclpy context (default: the global one).
    :return: a new executor.
    """
    if kind is ExecutorKind.EVENTS:
        from rclpy.experimental import EventsExecutor

        # It calls faulthandler.enable() on sys.stderr, which fails where stderr is not a real
        # file (pytest's capsys, Jupyter): give it the process's real stderr meanwhile.
        if _has_fileno(sys.stderr):
            return EventsExecutor(context=context)
        replaced, sys.stderr = sys.stderr, sys.__stderr__
        try:
            return EventsExecutor(context=context)
        finally:
            sys.stderr = replaced
    return SingleThreadedExecutor(context=context)


def _has_fileno(stream: TextIO) -> bool:
    try:
        stream.fileno()
    except (AttributeError, OSError, ValueError):
        return False
    return True

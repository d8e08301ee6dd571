"""
Node lifecycle: a node executable's main(), from rclpy.init to a clean stop on Ctrl-C or SIGTERM.

:func:`run_node` builds the node (bad input: a message and EXIT_BAD_INPUT before anything
moves), spins it until a stop request (:class:`StopRequest`, signals as a flag) or the node is
finished, then stops its timers and waits for its subscribers to acknowledge what it published.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import signal
import sys
import threading
import time
from typing import Any

import rclpy
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from esd_ros.contract.exit_codes import EXIT_BAD_INPUT, EXIT_SAFE
from esd_ros.contract.units import NS_PER_S
from esd_ros.core.scenario import ScenarioError
from esd_ros.ros.executors import ExecutorKind, make_executor

RCLError = rclpy_implementation.RCLError
SPIN_TIMEOUT_S = 0.1
# On a stop request a node waits this long for its subscribers to acknowledge what it published
# (a recorder in another process may lag, and Fast DDS repairs a lost sample only after its next
# heartbeat, every 3 s by default): the bag keeps the last ticks. Under the launcher's 5 s SIGTERM.
STOP_ACK_TIMEOUT_S = 4.0


class StopRequest:
    """SIGINT / SIGTERM as a flag the spin loop reads: no KeyboardInterrupt mid-callback."""

    def __init__(self) -> None:
        """Install the handlers (the main thread only; elsewhere nothing is installed)."""
        self.requested = False
        self._previous: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._on_signal)

    def _on_signal(self, signum: int, frame: object) -> None:
        self.requested = True

    def restore(self) -> None:
        """Put the previous handlers back."""
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()


def _stop_publishing(node: Node) -> None:
    """
    Stop a node's timers, then wait for every publisher's data to be acknowledged.

    :param node: the node being stopped.
    """
    stop = getattr(node, 'stop', None)
    if stop is not None:
        stop()
    for timer in list(node.timers):
        timer.cancel()
    final_report = getattr(node, 'final_report', None)
    if final_report is not None:
        # After its last message: the counts it carries are everything the node sent.
        final_report()
    deadline = time.monotonic() + STOP_ACK_TIMEOUT_S
    for publisher in list(node.publishers):
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            break
        try:
            publisher.wait_for_all_acked(Duration(nanoseconds=round(remaining * NS_PER_S)))
        except (RCLError, RuntimeError):
            break   # the middleware is already going away: nothing more to wait for


def run_node(
    factory: Callable[..., Node],
    args: Sequence[str] | None = None,
    *,
    executor_kind: ExecutorKind = ExecutorKind.EVENTS,
) -> int:
    """
    Run a node executable's main(): init, spin, clean shutdown on Ctrl-C or SIGTERM.

    The node's own handlers turn SIGINT/SIGTERM into a flag: the spin loop ends between two
    callbacks (no traceback, no FATAL log), the node stops its timers and waits for its
    subscribers to acknowledge what it published (up to STOP_ACK_TIMEOUT_S), and only then is
    the context shut down.

    :param factory: builds the node (its constructor).
    :param args: command-line arguments (``--ros-args ...``), default sys.argv.
    :param executor_kind: which executor spins the node.
    :return: the process exit status.
    """
    rclpy.init(args=None if args is None else list(args),
               signal_handler_options=SignalHandlerOptions.NO)
    stop_request = StopRequest()
    node: Node | None = None
    executor = None
    try:
        try:
            node = factory()
        except (ScenarioError, ValueError, ParameterException) as err:
            # Bad input: say what is wrong and exit before anything moves.
            print(f'error: {err}', file=sys.stderr)
            return EXIT_BAD_INPUT
        executor = make_executor(executor_kind)
        executor.add_node(node)
        while rclpy.ok() and not stop_request.requested:
            executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
            if getattr(node, 'finished', False):
                break
        _stop_publishing(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (RCLError, RuntimeError):
        # The context went away under a callback (another thread shut it down): a clean stop.
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            close = getattr(node, 'close', None)
            if close is not None:
                close()
            if executor is not None:
                executor.remove_node(node)
            node.destroy_node()
        if executor is not None:
            executor.shutdown()
        rclpy.try_shutdown()
        stop_request.restore()
    return EXIT_SAFE

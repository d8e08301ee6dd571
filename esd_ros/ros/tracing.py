"""
Command tracing: the effort commands sent and received, as CSV, for offline latency measurement.

The velocity_controller and the endoscope_plant each open one with :func:`open_command_trace`
(their ``latency_trace`` parameter); ``esd bench`` matches the two files.
"""

from __future__ import annotations

from collections.abc import Sequence

from rclpy.node import Node

from esd_ros.ros.parameters import declare


class CommandTrace:
    """
    One CSV line per effort command sent or received, for measuring the loop's latency offline.

    The velocity_controller writes ``sent,<e0>,<e1>,<e2>,<state stamp ns>,<send time ns>`` (the
    stamp of the joint state the command was computed from, -1 for a zero-effort hold), the
    endoscope_plant ``received,<e0>,<e1>,<e2>,<receive time ns>``; efforts in ``repr`` form, so
    a command is matched by its exact floats whatever is lost or reordered between the two
    (/joint_command has no header). Off (no file, no cost but one test) unless a path is given;
    lines are buffered and written at :meth:`close` or when the buffer fills.
    """

    def __init__(self, path: str) -> None:
        """
        Open the trace file.

        :param path: the CSV file to create (its directory must exist).
        :raises ValueError: naming the path when it cannot be created.
        """
        try:
            self._file = open(path, 'w', encoding='ascii')  # noqa: SIM115 (closed in close())
        except OSError as err:
            raise ValueError(f'latency_trace: cannot create {path!r}: {err}') from err
        self.path = path

    def sent(self, effort: Sequence[float], state_stamp_ns: int, sent_ns: int) -> None:
        """
        Trace a command sent.

        :param effort: the efforts published.
        :param state_stamp_ns: stamp of the joint state it answers (-1: none, a hold).
        :param sent_ns: when it was published (node clock, ns).
        """
        e0, e1, e2 = effort
        self._file.write(f'sent,{e0!r},{e1!r},{e2!r},{state_stamp_ns},{sent_ns}\n')

    def received(self, effort: Sequence[float], received_ns: int) -> None:
        """
        Trace a command received.

        :param effort: the efforts as received.
        :param received_ns: when it arrived (node clock, ns).
        """
        if len(effort) == 3:
            e0, e1, e2 = effort
            self._file.write(f'received,{e0!r},{e1!r},{e2!r},{received_ns}\n')

    def close(self) -> None:
        """Write out and close (idempotent)."""
        self._file.close()


def open_command_trace(node: Node) -> CommandTrace | None:
    """
    Declare the ``latency_trace`` parameter of a node and open its trace if one is asked for.

    :param node: the velocity_controller or the endoscope_plant.
    :return: the trace, or None when the parameter is empty (the default).
    """
    path = declare(
        node, 'latency_trace', '',
        'CSV file to trace every effort command to, for offline latency measurement '
        "(esd bench); '' = off", read_only=True,
    )
    return CommandTrace(path) if path else None

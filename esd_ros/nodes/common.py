"""What every esd_ros node shares: run modes, parameter declaration, diagnostics and main()."""

from __future__ import annotations

from collections.abc import Callable, Sequence
import enum
import sys
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
)
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from esd_ros.executors import ExecutorKind, make_executor
from esd_ros.exit_codes import EXIT_BAD_INPUT, EXIT_SAFE
from esd_ros.messages import set_stamp
from esd_ros.model.scenario import ScenarioError
from esd_ros.topics import DIAGNOSTICS, topic_qos

DEFAULT_SCENARIO = 'scenario3'
DEFAULT_DIAGNOSTICS_PERIOD_S = 1.0
MAX_GAIN = 1000.0    # 1/s, upper end of the gain parameter ranges
SPIN_TIMEOUT_S = 0.1


class RunMode(enum.Enum):
    LOCKSTEP = 'lockstep'  # simulated time: the plant steps when this tick's command arrived
    REALTIME = 'realtime'  # wall-clock timers at the configured rates

    @classmethod
    def parse(cls, text: str) -> RunMode:
        """
        Parse a run mode name.

        :param text: 'lockstep' or 'realtime'.
        :return: the mode.
        :raises ValueError: naming the accepted values.
        """
        try:
            return cls(text)
        except ValueError as err:
            accepted = ', '.join(mode.value for mode in cls)
            raise ValueError(f'mode must be one of {accepted}, got {text!r}') from err


_PARAMETER_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
}


def declare(
    node: Node,
    name: str,
    default: Any,
    description: str,
    *,
    unit: str = '',
    low: float | None = None,
    high: float | None = None,
    read_only: bool = False,
    array_of: type | None = None,
) -> Any:
    """
    Declare a parameter with a descriptor (description, unit, range) and return its value.

    :param node: the node.
    :param name: parameter name.
    :param default: default value (its type is the parameter's type).
    :param description: what it is.
    :param unit: SI unit, shown in the descriptor's additional_constraints.
    :param low: inclusive lower bound (numbers only).
    :param high: inclusive upper bound (numbers only).
    :param read_only: whether it can be changed after start.
    :param array_of: element type when the parameter is an array.
    :return: the value in effect (the default or an override).
    """
    descriptor = ParameterDescriptor(
        name=name,
        description=description,
        read_only=read_only,
        additional_constraints=f'unit: {unit}' if unit else '',
    )
    if array_of is not None:
        descriptor.type = {
            float: ParameterType.PARAMETER_DOUBLE_ARRAY,
            int: ParameterType.PARAMETER_INTEGER_ARRAY,
            str: ParameterType.PARAMETER_STRING_ARRAY,
            bool: ParameterType.PARAMETER_BOOL_ARRAY,
        }[array_of]
    else:
        descriptor.type = _PARAMETER_TYPES[type(default)]
    if low is not None and high is not None:
        if isinstance(default, float) or array_of is float:
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=float(low), to_value=float(high), step=0.0)
            ]
        elif isinstance(default, int):
            descriptor.integer_range = [
                IntegerRange(from_value=int(low), to_value=int(high), step=1)
            ]
    return node.declare_parameter(name, default, descriptor).value


class DiagnosticsReporter:
    """Publishes one DiagnosticStatus for its node on /diagnostics, at most once per period."""

    def __init__(self, node: Node, *, period_s: float, hardware_id: str = 'esd_ros') -> None:
        """
        Create the /diagnostics publisher of a node.

        :param node: the node reporting.
        :param period_s: minimum time between reports on the node's clock (s).
        :param hardware_id: DiagnosticStatus.hardware_id.
        """
        self._node = node
        self._period_ns = int(period_s * 1e9)
        self._publisher = node.create_publisher(
            DiagnosticArray, DIAGNOSTICS, topic_qos(DIAGNOSTICS)
        )
        self._next_ns: int | None = None
        self._hardware_id = hardware_id

    def due(self, now_ns: int) -> bool:
        """
        Tell whether a report is due.

        :param now_ns: the current time (ns), from a stamp or the node clock.
        :return: whether a report is due now.
        """
        return self._next_ns is None or now_ns >= self._next_ns

    def publish(
        self,
        now_ns: int,
        level: bytes,
        message: str,
        values: dict[str, Any],
    ) -> None:
        """
        Publish one report.

        :param now_ns: report time (ns).
        :param level: DiagnosticStatus.OK / WARN / ERROR.
        :param message: one-line summary.
        :param values: key/value details.
        """
        self._next_ns = now_ns + self._period_ns
        array = DiagnosticArray()
        set_stamp(array.header.stamp, now_ns)
        status = DiagnosticStatus(
            level=level,
            name=f'esd_ros/{self._node.get_name()}',
            message=message,
            hardware_id=self._hardware_id,
            values=[KeyValue(key=key, value=str(value)) for key, value in values.items()],
        )
        array.status = [status]
        self._publisher.publish(array)


def run_node(
    factory: Callable[..., Node],
    args: Sequence[str] | None = None,
    *,
    executor_kind: ExecutorKind = ExecutorKind.EVENTS,
) -> int:
    """
    Run a node executable's main(): init, spin, clean shutdown on Ctrl-C.

    :param factory: builds the node (its constructor).
    :param args: command-line arguments (``--ros-args ...``), default sys.argv.
    :param executor_kind: which executor spins the node.
    :return: the process exit status.
    """
    rclpy.init(args=args)
    node: Node | None = None
    executor = None
    try:
        try:
            node = factory()
        except (ScenarioError, ValueError) as err:
            # Bad input: say what is wrong and exit before anything moves.
            print(f'error: {err}', file=sys.stderr)
            return EXIT_BAD_INPUT
        executor = make_executor(executor_kind)
        executor.add_node(node)
        while rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
            if getattr(node, 'finished', False):
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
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
    return EXIT_SAFE

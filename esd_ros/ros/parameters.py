"""
Node parameters: declared with a descriptor, validated on every set, applied between two ticks.

:func:`declare` gives a parameter its description, unit and range; a :class:`ParameterGuard`
checks every value (at start and at runtime, arrays and NaN included, with :func:`in_range`)
and hands accepted runtime changes to the node's model objects; :func:`declare_loop_settings`
declares the run-mode parameters every node has and returns them as :class:`LoopSettings`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
import math
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.node import Node
from rclpy.parameter import Parameter

from esd_ros.contract.modes import ReferenceMode, RunMode
from esd_ros.contract.units import NS_PER_S
from esd_ros.core.bounds import (
    MAX_DIAGNOSTICS_PERIOD_S,
    MAX_INPUT_TIMEOUT_S,
    MAX_RATE_HZ,
    MIN_DIAGNOSTICS_PERIOD_S,
    MIN_INPUT_TIMEOUT_S,
    MIN_RATE_HZ,
)
from esd_ros.core.defaults import DEFAULT_INPUT_TIMEOUT_S, DEFAULT_RATE_HZ
from esd_ros.core.timebase import period_ns

DEFAULT_DIAGNOSTICS_PERIOD_S = 1.0
MAX_GAIN = 1000.0    # 1/s, upper end of the gain parameter ranges


_PARAMETER_TYPES = {
    bool: ParameterType.PARAMETER_BOOL,
    int: ParameterType.PARAMETER_INTEGER,
    float: ParameterType.PARAMETER_DOUBLE,
    str: ParameterType.PARAMETER_STRING,
}
_ARRAY_TYPES = {
    float: ParameterType.PARAMETER_DOUBLE_ARRAY,
    int: ParameterType.PARAMETER_INTEGER_ARRAY,
    str: ParameterType.PARAMETER_STRING_ARRAY,
    bool: ParameterType.PARAMETER_BOOL_ARRAY,
}

# Parameters rclpy declares itself (so no descriptor of ours marks them read-only) that must not
# change while a node runs, with the reason given to whoever tries.
FIXED_AFTER_START = {
    'use_sim_time': 'is fixed once the node runs: with sim time any /clock publisher would own '
                    "the node's timers and watchdogs",
}

# A validator returns None for an acceptable value, else the reason it is rejected.
Validator = Callable[[Any], 'str | None']

# The node attribute holding the names of its floating-point parameters (see _accept_integers).
_FLOAT_PARAMETERS_ATTRIBUTE = '_esd_float_parameters'


def _as_double(parameter: Parameter) -> Parameter:
    """
    Turn a whole-number value of a floating-point parameter into a double.

    :param parameter: a value given for a floating-point parameter.
    :return: the same value as DOUBLE (DOUBLE_ARRAY); other types unchanged, so the type
        check still refuses a string or a bool.
    """
    if parameter.type_ is Parameter.Type.INTEGER:
        return Parameter(parameter.name, Parameter.Type.DOUBLE, float(parameter.value))
    if parameter.type_ is Parameter.Type.INTEGER_ARRAY:
        return Parameter(parameter.name, Parameter.Type.DOUBLE_ARRAY,
                         [float(item) for item in parameter.value])
    return parameter


def _accept_integers(node: Node, name: str) -> None:
    """
    Let a floating-point parameter take a whole number (``-p alpha:=2``, ``rate_hz: 250``).

    Command lines, YAML files, launch arguments and ``ros2 param set`` all type ``2`` as an
    INTEGER, which rclpy refuses for a DOUBLE parameter. A pre-set callback converts it before
    rclpy's type and range checks (runtime sets); at declaration rclpy calls no pre-set
    callback, so the override itself is converted first. The descriptor stays DOUBLE with its
    range, so ``ros2 param describe`` shows the real type and the range still applies.

    :param node: the node declaring the parameter.
    :param name: the floating-point parameter.
    """
    names: set[str] | None = getattr(node, _FLOAT_PARAMETERS_ATTRIBUTE, None)
    if names is None:
        names = set()
        setattr(node, _FLOAT_PARAMETERS_ATTRIBUTE, names)
        float_names = names

        def convert(parameters: list[Parameter]) -> list[Parameter]:
            return [_as_double(parameter) if parameter.name in float_names else parameter
                    for parameter in parameters]

        node.add_pre_set_parameters_callback(convert)
    names.add(name)
    # rclpy keeps the node's overrides (command line, params files, parameter_overrides) here
    # and reads them in declare_parameter; there is no public setter.
    overrides: dict[str, Parameter] = getattr(node, '_parameter_overrides', {})
    if name in overrides:
        overrides[name] = _as_double(overrides[name])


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
        descriptor.type = _ARRAY_TYPES[array_of]
    else:
        descriptor.type = _PARAMETER_TYPES[type(default)]
    if array_of is float or (array_of is None and isinstance(default, float)):
        _accept_integers(node, name)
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


def reference_choice(value: Any) -> str | None:
    """
    Validate a ``reference`` parameter: a reference mode name, or '' for the scenario's.

    :param value: the parameter's value.
    :return: None when valid, else what is wrong.
    """
    if value == '':
        return None
    try:
        ReferenceMode.parse(value)
    except ValueError as err:
        return f"{err} (or '' for the scenario's)"
    return None


def in_range(low: float, high: float) -> Validator:
    """
    Make a validator of a finite number (or every element of an array) in [low, high].

    rclpy checks a descriptor's range for scalars only; this covers arrays (and NaN) too.

    :param low: inclusive lower bound.
    :param high: inclusive upper bound.
    :return: the validator.
    """
    def validate(value: Any) -> str | None:
        values = list(value) if isinstance(value, list | tuple) or hasattr(value, 'tolist') \
            else [value]
        for item in values:
            if not (isinstance(item, int | float) and math.isfinite(item)
                    and low <= item <= high):
                return f'must be finite and in [{low:g}, {high:g}], got {list(values)}'
        return None

    return validate


class ParameterGuard:
    """
    Validate every parameter set of a node (on-set callback) and apply the accepted ones.

    Registered before the node declares its parameters, so a bad override (``-p alpha:=-1``) is
    refused at start with the same reason a runtime ``ros2 param set`` gets. Appliers run in
    the post-set callback, i.e. in the executor between two ticks: a tick sees either the old
    or the new value, never half of a change, and the next tick uses the new one.
    """

    def __init__(self, node: Node) -> None:
        """
        Register the callbacks.

        :param node: the node whose parameters are guarded.
        """
        self._node = node
        self._validators: dict[str, Validator] = {}
        self._appliers: dict[str, Callable[[Any], None]] = {}
        self._active = False
        self.rejected = 0
        self.applied = 0
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)

    def validate(self, name: str, validator: Validator) -> None:
        """
        Check every value of a parameter (call before declaring it).

        :param name: the parameter.
        :param validator: returns None or the reason a value is rejected.
        """
        self._validators[name] = validator

    def apply(self, name: str, applier: Callable[[Any], None]) -> None:
        """
        Apply accepted runtime changes of a parameter.

        :param name: the parameter (not read-only).
        :param applier: takes the new value into the node's model objects.
        """
        self._appliers[name] = applier

    def activate(self) -> None:
        """Start applying changes (call once the node's model objects exist)."""
        self._active = True

    def _on_set(self, parameters: list[Parameter]) -> SetParametersResult:
        for parameter in parameters:
            if self._active and parameter.name in FIXED_AFTER_START:
                self.rejected += 1
                message = (f'{self._node.get_name()}: parameter {parameter.name}: '
                           f'{FIXED_AFTER_START[parameter.name]}')
                self._node.get_logger().warning(f'rejected: {message}')
                return SetParametersResult(successful=False, reason=message)
            validator = self._validators.get(parameter.name)
            reason = validator(parameter.value) if validator is not None else None
            if reason is not None:
                self.rejected += 1
                message = f'{self._node.get_name()}: parameter {parameter.name}: {reason}'
                if self._active:
                    self._node.get_logger().warning(f'rejected: {message}')
                return SetParametersResult(successful=False, reason=message)
        return SetParametersResult(successful=True)

    def _post_set(self, parameters: list[Parameter]) -> None:
        if not self._active:
            return
        for parameter in parameters:
            applier = self._appliers.get(parameter.name)
            if applier is not None:
                applier(parameter.value)
                self.applied += 1
                self._node.get_logger().info(f'{parameter.name} set to {parameter.value}')


@dataclass(frozen=True)
class LoopSettings:
    """The run-mode parameters every node declares."""

    mode: RunMode
    rate_hz: float
    period_ns: int
    phase: float
    input_timeout_ns: int
    autostart: bool
    diagnostics_period_s: float

    @property
    def realtime(self) -> bool:
        """:return: whether the node runs on its timer."""
        return self.mode is RunMode.REALTIME


def declare_loop_settings(
    node: Node,
    guard: ParameterGuard,
    *,
    phase: float,
    rate_description: str,
    autostart_description: str = 'Realtime: start the timer at once (the in-process graph '
                                 'starts it itself once the graph is connected)',
) -> LoopSettings:
    """
    Declare mode, rate_hz, phase, input_timeout, autostart and diagnostics_period.

    :param node: the node.
    :param guard: its parameter guard.
    :param phase: the default phase of its timer (fraction of the period).
    :param rate_description: what its rate is.
    :param autostart_description: what autostart means for it.
    :return: the settings.
    :raises ValueError: for a rate that is not a whole number of nanoseconds.
    """
    mode = RunMode.parse(declare(
        node, 'mode', RunMode.REALTIME.value,
        'realtime (fixed-rate timers on the node clock) or lockstep (simulated time, driven '
        'by the topic events of each plant tick)', read_only=True,
    ))
    guard.validate('rate_hz', in_range(MIN_RATE_HZ, MAX_RATE_HZ))
    rate_hz = declare(node, 'rate_hz', DEFAULT_RATE_HZ, rate_description, unit='Hz',
                      low=MIN_RATE_HZ, high=MAX_RATE_HZ, read_only=True)
    phase = declare(
        node, 'phase', phase,
        'Realtime: where in each period the timer ticks (fraction of the period); the '
        'defaults order one period as plant 0, planner 0.25, filter 0.5, controller 0.75',
        low=0.0, high=0.999, read_only=True,
    )
    guard.validate('input_timeout', in_range(MIN_INPUT_TIMEOUT_S, MAX_INPUT_TIMEOUT_S))
    input_timeout = declare(
        node, 'input_timeout', DEFAULT_INPUT_TIMEOUT_S,
        'Realtime watchdog: an input older than this (node clock) gives the safe output '
        '(the brake)', unit='s', low=MIN_INPUT_TIMEOUT_S, high=MAX_INPUT_TIMEOUT_S,
        read_only=True,
    )
    autostart = declare(node, 'autostart', True, autostart_description, read_only=True)
    if mode is RunMode.REALTIME and node.get_parameter('use_sim_time').value:
        # A realtime node's watchdogs judge ages on its clock: on sim time whoever publishes
        # /clock could freeze them (a stale input would look fresh forever).
        raise ValueError(f'{node.get_name()}: parameter use_sim_time: must be false in '
                         'realtime mode (lockstep runs on sim time)')
    guard.validate('diagnostics_period',
                   in_range(MIN_DIAGNOSTICS_PERIOD_S, MAX_DIAGNOSTICS_PERIOD_S))
    diagnostics_period = declare(
        node, 'diagnostics_period', DEFAULT_DIAGNOSTICS_PERIOD_S,
        'Minimum time between /diagnostics reports (runtime: from the next report)', unit='s',
        low=MIN_DIAGNOSTICS_PERIOD_S, high=MAX_DIAGNOSTICS_PERIOD_S,
    )
    return LoopSettings(
        mode=mode,
        rate_hz=rate_hz,
        period_ns=period_ns(rate_hz),
        phase=phase,
        input_timeout_ns=round(input_timeout * NS_PER_S),
        autostart=autostart,
        diagnostics_period_s=diagnostics_period,
    )

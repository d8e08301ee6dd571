"""
What every esd_ros node shares: run modes, parameters, realtime timers, watchdogs, diagnostics.

Realtime mode (the default of a node run alone): every node computes on a fixed-rate timer of
its node clock from the latest sample of each input, never waiting for one. The timers sit on
one grid of the clock (tick ``k`` of a node at ``k * period + phase * period`` since the clock's
epoch), so ticks never drift and the stages of one period run in the causal order of their
phases: endoscope_plant at 0 (steps with the command it holds, publishes the state of t_k),
planner at 0.25, safety_filter at 0.5, velocity_controller at 0.75 of the period, and the next
plant tick applies that command. One period from a measurement to the effort acting on it, as
in the lockstep graph plus the one tick a computation takes; in an arbitrary timer order the
chain pose -> planner -> filter -> controller -> plant could take up to four periods, and the
velocity loop (joint state -> controller -> plant) two: at its rate of up to 400 1/s (0.4 per
1 kHz tick) the loop's pole radius is 0.63 with one period of delay, 0.88 with two. A stage
whose input is late uses the previous sample (one period more). Every input's age is checked
on every tick (see :class:`LatestInput`): one older than ``input_timeout``, or a rejected one,
gives the node's safe output (zero velocity, zero effort) until a fresh valid one arrives.

Lockstep mode: no timers; every node computes on the topic events of the tick (plant state ->
planner -> filter -> controller -> plant), as the pure-numpy loop does.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
import enum
import inspect
import math
import signal
import sys
import threading
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
import rclpy
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from rclpy.signals import SignalHandlerOptions

from esd_ros.contract.exit_codes import EXIT_BAD_INPUT, EXIT_SAFE
from esd_ros.contract.modes import RunMode  # noqa: F401 - re-exported
from esd_ros.contract.topics import DIAGNOSTICS, TOPICS
from esd_ros.core.bounds import (
    MAX_DIAGNOSTICS_PERIOD_S,
    MAX_INPUT_TIMEOUT_S,
    MAX_RATE_HZ,
    MIN_DIAGNOSTICS_PERIOD_S,
    MIN_INPUT_TIMEOUT_S,
    MIN_RATE_HZ,
)
from esd_ros.core.cbf_filter import FilterStatus
from esd_ros.core.defaults import DEFAULT_INPUT_TIMEOUT_S, DEFAULT_RATE_HZ
from esd_ros.core.scenario import ScenarioError
from esd_ros.core.timebase import NANOSECONDS_PER_SECOND, period_ns
from esd_ros.core.watchdog import (  # noqa: F401 - InputState, LatestInput re-exported
    InputState,
    LatestInput,
    PublisherGate,
    PublisherIdentity,
    future_stamp_reason,
)
from esd_ros.ros.executors import ExecutorKind, make_executor
from esd_ros.ros.messages import InvalidMessageError, Rejection, set_stamp
from esd_ros.ros.qos import publisher_qos

RCLError = rclpy_implementation.RCLError
# Called with (message, serialized bytes) after each publish (the in-process recording).
PublishTap = Callable[[Any, bytes], None]
DEFAULT_SCENARIO = 'scenario3'
DEFAULT_DIAGNOSTICS_PERIOD_S = 1.0
MAX_GAIN = 1000.0    # 1/s, upper end of the gain parameter ranges
SPIN_TIMEOUT_S = 0.1
# A tick that starts more than this fraction of a period after its slot is late.
LATE_TICK_FRACTION = 0.5
# The timer's grid is re-aligned when its next call is off the phase by more than this (the
# clock is read around the measurement, so the tolerance also covers the reading's own time),
# checked at the start and then every ALIGNMENT_CHECK_TICKS ticks (only a clock jump moves it).
ALIGNMENT_TOLERANCE_NS = 10_000
ALIGNMENT_CHECK_TICKS = 1000

# Default timer phases (fraction of the period): the causal order of one realtime period.
PLANT_PHASE = 0.0
PLANNER_PHASE = 0.25
FILTER_PHASE = 0.5
CONTROLLER_PHASE = 0.75


class FilterNodeStatus(enum.IntEnum):
    """
    The safety_filter node's status on /diagnostics.

    The model's :class:`FilterStatus` (same names and values) plus the node's watchdog status.
    """

    NOMINAL = FilterStatus.NOMINAL
    ACTIVE = FilterStatus.ACTIVE
    HOLD_INFEASIBLE = FilterStatus.HOLD_INFEASIBLE
    HOLD_CHECK_FAILED = FilterStatus.HOLD_CHECK_FAILED
    INVALID_INPUT = FilterStatus.INVALID_INPUT
    STALE_INPUT = 5  # /ee_pose or /desired_twist older than input_timeout: zero velocity

    @classmethod
    def of(cls, status: FilterStatus) -> FilterNodeStatus:
        """
        Map a model status to the node status of the same name.

        :param status: the model's status.
        :return: the node status.
        """
        return cls(int(status))


HOLD_STATUSES = frozenset((
    FilterNodeStatus.HOLD_INFEASIBLE,
    FilterNodeStatus.HOLD_CHECK_FAILED,
    FilterNodeStatus.INVALID_INPUT,
    FilterNodeStatus.STALE_INPUT,
))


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


def realtime_timer(
    node: Node, settings: LoopSettings, callback: Callable[[int], None]
) -> FixedRateTimer | None:
    """
    Create a node's realtime loop timer (None in lockstep, where topic events drive it).

    :param node: the node.
    :param settings: its loop settings.
    :param callback: the tick, called with the scheduled time (ns).
    :return: the timer, started when the node autostarts.
    """
    if not settings.realtime:
        return None
    timer = FixedRateTimer(node, settings.period_ns, settings.phase, callback)
    if settings.autostart:
        timer.start()
    return timer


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
        input_timeout_ns=round(input_timeout * NANOSECONDS_PER_SECOND),
        autostart=autostart,
        diagnostics_period_s=diagnostics_period,
    )


class TickMonitor:
    """Achieved rate and late ticks of a fixed-rate loop, measured on its clock."""

    def __init__(self, period_ns: int, offset_ns: int) -> None:
        """
        Watch a loop whose tick k is due at ``k * period + offset`` of its clock.

        :param period_ns: the period (ns).
        :param offset_ns: the grid's offset from the clock's epoch (ns).
        """
        self.period_ns = period_ns
        self.offset_ns = offset_ns
        self._late_ns = int(LATE_TICK_FRACTION * period_ns)
        self.ticks = 0
        self.late_ticks = 0
        self.missed_periods = 0
        self.max_lateness_ns = 0
        self._last_slot: int | None = None
        self._window_start_ns: int | None = None
        self._window_ticks = 0
        self._window_max_lateness_ns = 0

    def tick(self, now_ns: int) -> None:
        """
        Record a tick.

        A tick is due in the slot after the previous tick's; it is late when it starts more
        than LATE_TICK_FRACTION of a period after that slot began (so the tick that ends a run
        of missed periods is late by all of them).

        :param now_ns: when its callback started (clock ns).
        """
        slot = (now_ns - self.offset_ns) // self.period_ns
        due = slot if self._last_slot is None else self._last_slot + 1
        if slot > due:
            self.missed_periods += slot - due
        self._last_slot = max(slot, due - 1)
        lateness = now_ns - (self.offset_ns + due * self.period_ns)
        self.ticks += 1
        if lateness > self._late_ns:
            self.late_ticks += 1
        if lateness > self._window_max_lateness_ns:
            self._window_max_lateness_ns = lateness
        if self._window_start_ns is None:
            self._window_start_ns = now_ns
        self._window_ticks += 1

    @property
    def late_share(self) -> float:
        """:return: late ticks over all ticks (0 before the first)."""
        return self.late_ticks / self.ticks if self.ticks else 0.0

    def report(self, now_ns: int) -> dict[str, Any]:
        """
        Summarise, and start a new measurement window.

        :param now_ns: now (clock ns).
        :return: achieved rate over the window, late ticks, missed periods, worst lateness.
        """
        window_s = 0.0
        if self._window_start_ns is not None:
            window_s = (now_ns - self._window_start_ns) / NANOSECONDS_PER_SECOND
        rate = (self._window_ticks - 1) / window_s if window_s > 0.0 else 0.0
        self.max_lateness_ns = max(self.max_lateness_ns, self._window_max_lateness_ns)
        values = {
            'achieved_rate_hz': f'{rate:.1f}',
            'ticks': self.ticks,
            'late_ticks': self.late_ticks,
            'late_share': f'{self.late_share:.4f}',
            'missed_periods': self.missed_periods,
            'max_lateness_us': f'{self._window_max_lateness_ns / 1e3:.0f}',
        }
        self._window_start_ns = now_ns
        self._window_ticks = 1
        self._window_max_lateness_ns = 0
        return values


class FixedRateTimer:
    """
    A timer of the node clock at a fixed rate, on the clock's grid ``k * period + phase``.

    The rcl timer advances its next call by exactly one period (skipping missed ones), so it
    does not drift. It starts anywhere; its first callback shifts it onto the grid by making one
    period shorter (rcl computes the next call from the scheduled one, not the actual one, so
    the shift is exact whatever the callback latency), and every ALIGNMENT_CHECK_TICKS ticks it
    checks it is still there (only a clock jump moves it). rclpy timers have no phase of their
    own: without this, the phases of the stages would be their creation times.
    """

    def __init__(
        self,
        node: Node,
        period_ns: int,
        phase: float,
        callback: Callable[[int], None],
    ) -> None:
        """
        Prepare the timer (nothing ticks before :meth:`start`).

        :param node: the node (its clock and executor run the timer).
        :param period_ns: the period (ns).
        :param phase: where in the period it ticks (fraction, [0, 1)).
        :param callback: called with the node-clock time (ns) of each tick.
        """
        self._node = node
        self._clock = node.get_clock()
        # The rcl clock itself: Clock.now() wraps the reading in two Python objects per tick.
        self._read_clock = self._clock.handle.get_now
        self.period_ns = period_ns
        self.offset_ns = round(phase * period_ns) % period_ns
        self._callback = callback
        self._timer = None
        self._shifted = False
        self._next_on_grid = False
        self._ticks_to_check = 0
        self.monitor = TickMonitor(period_ns, self.offset_ns)

    @property
    def running(self) -> bool:
        """:return: whether it ticks."""
        return self._timer is not None

    def start(self) -> None:
        """Start ticking (idempotent)."""
        if self._timer is None:
            self._shifted = False
            self._next_on_grid = False
            self._ticks_to_check = 0
            on_timer = self._on_timer
            rcl_timer: list = []

            def callback() -> None:
                # A queued event of a timer stopped since (cancelled, not destroyed) is dropped.
                if rcl_timer and self._timer is rcl_timer[0]:
                    on_timer()

            # rclpy inspects a timer callback's signature on every call (for a TimerInfo
            # argument): ~17 us for a bound method, ~2 us for a function that carries it.
            callback.__signature__ = inspect.Signature()
            self._timer = self._node.create_timer(
                self.period_ns / NANOSECONDS_PER_SECOND, callback
            )
            rcl_timer.append(self._timer)

    def stop(self) -> None:
        """Stop ticking (idempotent); the rclpy timer is cancelled, and destroyed with the node."""
        if self._timer is not None:
            # Not destroyed here: stop() runs inside the timer's own callback (the plant's last
            # tick), and the EventsExecutor may still dispatch an event of a destroyed timer
            # (a crash seen once in CI). A later start() creates a new one.
            self._timer.cancel()
            self._timer = None

    def _on_timer(self) -> None:
        now_ns = self._read_clock().nanoseconds
        on_grid = self._next_on_grid
        self._next_on_grid = self._align(now_ns)
        if on_grid:  # the ticks before the timer is on its grid are not judged late
            self.monitor.tick(now_ns)
        self._callback(now_ns)

    def _align(self, now_ns: int) -> bool:
        """
        Keep the next calls on the grid.

        :param now_ns: now (clock ns).
        :return: whether the next call is on the grid.
        """
        timer = self._timer
        if self._shifted:
            # rcl has scheduled the next call with the shifted period: back to the normal one.
            timer.timer_period_ns = self.period_ns
            self._shifted = False
            self._ticks_to_check = 0
            return True
        if self._ticks_to_check > 0:
            self._ticks_to_check -= 1
            return True
        self._ticks_to_check = ALIGNMENT_CHECK_TICKS
        # The next call lies between the two readings plus the time until it.
        before = self._clock.now().nanoseconds
        until = timer.time_until_next_call()
        after = self._clock.now().nanoseconds
        if until is None:
            return False
        error = ((before + after) // 2 + until - self.offset_ns) % self.period_ns
        tolerance = max(ALIGNMENT_TOLERANCE_NS, after - before)
        if tolerance < error < self.period_ns - tolerance:
            # rcl schedules the call after next one period after the next one: make that one
            # period (period - error) long once, and it falls on the grid.
            timer.timer_period_ns = self.period_ns - error
            self._shifted = True
            return False
        return True


# A message logged from a per-tick path at most this often.
LOG_THROTTLE_PERIOD_S = 1.0


class LogThrottle:
    """
    Let a log message through at most once per period of steady time, decided before formatting.

    rclpy's own ``throttle_duration_sec`` identifies its caller with ``inspect`` on every call,
    throttled or not (reading the source file: ~0.1 ms), too slow for a 1 kHz path that may
    fail closed on every tick.
    """

    def __init__(self, period_s: float = LOG_THROTTLE_PERIOD_S) -> None:
        """
        Create the throttle (the first message passes).

        :param period_s: shortest time between two messages (s).
        """
        self._period_ns = round(period_s * NANOSECONDS_PER_SECOND)
        self._next_ns: int | None = None

    def due(self) -> bool:
        """:return: whether a message may be logged now (then the next one waits a period)."""
        now_ns = time.monotonic_ns()
        if self._next_ns is not None and now_ns < self._next_ns:
            return False
        self._next_ns = now_ns + self._period_ns
        return True


class RejectionCounter:
    """Counts rejected input messages per topic and reason, logging them throttled."""

    def __init__(self, node: Node) -> None:
        """
        Create an empty counter.

        :param node: the node whose logger reports rejections.
        """
        self._node = node
        self.counts: dict[str, int] = {}
        self.total = 0
        self._log = LogThrottle()

    def count(self, error: InvalidMessageError) -> None:
        """
        Count one rejection.

        :param error: what was wrong.
        """
        key = f'rejected{error.topic.replace("/", "_")}_{error.rejection.value}'
        self.counts[key] = self.counts.get(key, 0) + 1
        self.total += 1
        if self._log.due():
            self._node.get_logger().error(f'rejected input, safe output instead: {error}')


def check_stamp(stamp_ns: int, now_ns: int, topic: str) -> None:
    """
    Reject a stamp ahead of the node clock by more than the allowed skew.

    :param stamp_ns: the message's header stamp (ns).
    :param now_ns: now on the node clock (ns).
    :param topic: its topic (for the error).
    :raises InvalidMessageError: when the stamp is too far ahead.
    """
    reason = future_stamp_reason(stamp_ns, now_ns)
    if reason is not None:
        raise InvalidMessageError(topic, Rejection.STAMP, reason)


class GuardedInput:
    """
    A subscription whose messages count only when they come from the registry's publisher.

    Call :meth:`check` first thing in the callback's ``try``: it raises the same
    :class:`InvalidMessageError` a malformed message does, so every node answers a foreign
    sender exactly as it answers a corrupt message (its safe output, counted in /diagnostics).
    """

    def __init__(self, node: Node, message_type: type, topic: str,
                 callback: Callable[[Any], None], qos: Any) -> None:
        """
        Subscribe.

        :param node: the subscribing node.
        :param message_type: the topic's message class.
        :param topic: the topic (its registry entry names the publisher).
        :param callback: the node's callback.
        :param qos: the subscription's QoS.
        """
        self.topic = topic
        self.subscription = node.create_subscription(message_type, topic, callback, qos)
        resolved = self.subscription.topic_name

        def identities() -> list[PublisherIdentity]:
            return [PublisherIdentity(info.node_name, info.node_namespace)
                    for info in node.get_publishers_info_by_topic(resolved)]

        self.gate = PublisherGate(
            topic, PublisherIdentity(TOPICS[topic].publisher, node.get_namespace()),
            self.subscription.get_publisher_count, identities,
        )

    def check(self) -> None:
        """
        Refuse the message being taken unless the registry's node is the topic's only publisher.

        :raises InvalidMessageError: for a foreign or second publisher.
        """
        reason = self.gate.reason()
        if reason is not None:
            raise InvalidMessageError(self.topic, Rejection.FOREIGN, reason)

    @property
    def refused(self) -> int:
        """:return: messages refused for their sender."""
        return self.gate.refused


def foreign_messages(inputs: Sequence[GuardedInput]) -> int:
    """
    Count the messages a node refused for their sender.

    :param inputs: its guarded inputs.
    :return: the total.
    """
    return sum(guarded.refused for guarded in inputs)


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


class CountedPublisher:
    """A publisher that counts what it sent (the in-process graph drains the recorder by it)."""

    def __init__(self, node: Node, message_type: type, topic: str, *,
                 depth: int | None = None) -> None:
        """
        Create the publisher with the topic's QoS from the table.

        :param node: the publishing node.
        :param message_type: the message class.
        :param topic: a contract topic.
        :param depth: keep-last depth override (a publisher that sends bursts needs a history
            that holds a whole burst until a reliable reader in another process acks it).
        """
        self._publisher = node.create_publisher(message_type, topic,
                                                publisher_qos(topic, depth=depth))
        self.topic = topic
        self.count = 0
        self._tap: PublishTap | None = None

    def set_tap(self, tap: PublishTap) -> None:
        """
        Also hand every message from now on, with its serialized bytes, to a callable.

        The message is serialized once and the same bytes are published (rclpy's raw publish):
        what the tap gets is exactly what the subscribers get, for ~2 us more per message.

        :param tap: called with (message, serialized bytes) right after each publish.
        :raises RuntimeError: if something was published already (the tap would miss it).
        """
        if self.count:
            raise RuntimeError(f'{self.topic}: a tap must be set before the first publish '
                               f'({self.count} messages sent)')
        self._tap = tap

    def clear_tap(self) -> None:
        """
        Publish plainly again, before anything was published.

        :raises RuntimeError: if something was published already (through the tap).
        """
        if self.count:
            raise RuntimeError(f'{self.topic}: a tap can only be cleared before the first '
                               f'publish ({self.count} messages sent)')
        self._tap = None

    def publish(self, msg: Any) -> None:
        """
        Publish and count.

        :param msg: the message (rclpy serializes it: reusing the object afterwards is safe).
        """
        tap = self._tap
        if tap is None:
            self._publisher.publish(msg)
        else:
            serialized = serialize_message(msg)
            self._publisher.publish(serialized)
            tap(msg, serialized)
        self.count += 1

    def get_subscription_count(self) -> int:
        """:return: matched subscriptions."""
        return self._publisher.get_subscription_count()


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
        self.publisher = CountedPublisher(node, DiagnosticArray, DIAGNOSTICS)
        self._next_ns: int | None = None
        self._hardware_id = hardware_id
        self._name = f'esd_ros/{node.get_name()}'

    def set_period(self, period_s: float) -> None:
        """
        Change the minimum time between reports (from the next report on).

        :param period_s: the new period (s).
        """
        self._period_ns = int(period_s * 1e9)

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
            name=self._name,
            message=message,
            hardware_id=self._hardware_id,
            values=[KeyValue(key=key, value=str(value)) for key, value in values.items()],
        )
        array.status = [status]
        self.publisher.publish(array)


def worst_level(*levels: bytes) -> bytes:
    """
    Combine diagnostic levels.

    :param levels: DiagnosticStatus levels.
    :return: the most severe.
    """
    return max(levels, key=lambda level: level[0])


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
    deadline = time.monotonic() + STOP_ACK_TIMEOUT_S
    for publisher in list(node.publishers):
        remaining = deadline - time.monotonic()
        if remaining <= 0.0:
            break
        try:
            publisher.wait_for_all_acked(Duration(nanoseconds=round(remaining * 1e9)))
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
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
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

"""
Loop timing: the fixed-rate timers of realtime mode, on one grid of the node clock, and their rate.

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
on every tick (see :class:`esd_ros.core.watchdog.LatestInput`): one older than
``input_timeout``, or a rejected one, gives the node's safe output (zero velocity, zero effort)
until a fresh valid one arrives.

Lockstep mode: no timers; every node computes on the topic events of the tick (plant state ->
planner -> filter -> controller -> plant), as the pure-numpy loop does.
"""

from __future__ import annotations

from collections.abc import Callable
import inspect
from typing import Any

from rclpy.node import Node
from rclpy.timer import Timer

from esd_ros.contract.registry import node_spec
from esd_ros.contract.topics import ENDOSCOPE_PLANT, PLANNER, SAFETY_FILTER, VELOCITY_CONTROLLER
from esd_ros.contract.units import NS_PER_S
from esd_ros.ros.parameters import LoopSettings

# A tick that starts more than this fraction of a period after its slot is late.
LATE_TICK_FRACTION = 0.5
# The timer's grid is re-aligned when its next call is off the phase by more than this (the
# clock is read around the measurement, so the tolerance also covers the reading's own time),
# checked at the start and then every ALIGNMENT_CHECK_TICKS ticks (only a clock jump moves it).
ALIGNMENT_TOLERANCE_NS = 10_000
ALIGNMENT_CHECK_TICKS = 1000



def registry_phase(name: str) -> float:
    """
    Return a node's default timer phase, as the node registry gives it.

    :param name: a registry node with a timer.
    :return: its phase (fraction of the period).
    :raises ValueError: when the registry gives that node no timer.
    """
    phase = node_spec(name).phase
    if phase is None:
        raise ValueError(f'node {name!r} has no timer phase in the node registry')
    return phase


# Default timer phases (fraction of the period): the causal order of one realtime period.
PLANT_PHASE = registry_phase(ENDOSCOPE_PLANT)
PLANNER_PHASE = registry_phase(PLANNER)
FILTER_PHASE = registry_phase(SAFETY_FILTER)
CONTROLLER_PHASE = registry_phase(VELOCITY_CONTROLLER)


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
            window_s = (now_ns - self._window_start_ns) / NS_PER_S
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
        self._timer: Timer | None = None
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
            rcl_timer: list[Timer] = []

            def callback() -> None:
                # A queued event of a timer stopped since (cancelled, not destroyed) is dropped.
                if rcl_timer and self._timer is rcl_timer[0]:
                    on_timer()

            # rclpy inspects a timer callback's signature on every call (for a TimerInfo
            # argument): ~17 us for a bound method, ~2 us for a function that carries it.
            # (A function takes any attribute; mypy's view of it has no __signature__.)
            callback.__signature__ = inspect.Signature()  # type: ignore[attr-defined]
            self._timer = self._node.create_timer(
                self.period_ns / NS_PER_S, callback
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
        if timer is None:  # stopped by the callback this tick: nothing left to align
            return False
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

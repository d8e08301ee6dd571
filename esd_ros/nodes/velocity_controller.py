"""
velocity_controller node: safe twist -> joint efforts, ``u = -kd J^+(q) (x' - xs')``.

Publishes /joint_command (effort per joint, order d1, theta2, theta3). Model-free: no M, C or g
is used. Every command passes the joint limiter (esd_ros/model/limits.py): no effort pushes a
joint further past a position limit or beyond its velocity limit, and each is saturated to the
joint's effort limit.

lockstep: pairs /safe_twist with the /joint_states of the same stamp, one command per tick.
realtime: on its timer (phase 0.75 of the period), from the latest of both, once per new joint
state (a tick without one sends nothing: the plant holds the last command for its
``command_hold``, then coasts); the watchdog gives zero effort, every tick, while either input is
older than ``input_timeout`` (now - header.stamp, node clock) or its latest message was
rejected. ``kd`` can be changed at runtime: the next tick uses it.
"""

from __future__ import annotations

from collections.abc import Sequence

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import TwistStamped
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from esd_ros.messages import (
    InvalidMessageError,
    labelled_array,
    read_joint_state,
    read_twist_linear,
    stamp_to_ns,
)
from esd_ros.model.controller import DEFAULT_KD, VelocityController
from esd_ros.model.limits import guard_effort
from esd_ros.model.robot import JOINT_NAMES, EndoscopeRobot
from esd_ros.nodes.common import (
    CONTROLLER_PHASE,
    CountedPublisher,
    DiagnosticsReporter,
    FixedRateTimer,
    InputState,
    LatestInput,
    ParameterGuard,
    RejectionCounter,
    RunMode,
    check_stamp,
    declare,
    declare_loop_settings,
    open_command_trace,
    realtime_timer,
    run_node,
    worst_level,
)
from esd_ros.topics import (
    BASE_FRAME,
    JOINT_COMMAND,
    JOINT_STATES,
    SAFE_TWIST,
    VELOCITY_CONTROLLER,
    topic_qos,
)

ZERO_EFFORT = (0.0, 0.0, 0.0)
MAX_KD = 1e3  # upper end of each gain's range


def _validate_kd(value: object) -> str | None:
    gains = list(value)
    if len(gains) != len(JOINT_NAMES):
        return f'needs {len(JOINT_NAMES)} gains ({", ".join(JOINT_NAMES)}), got {gains}'
    for gain in gains:
        if not (isinstance(gain, float) and np.isfinite(gain) and 0.0 <= gain <= MAX_KD):
            return f'each gain must be finite and in [0, {MAX_KD:g}], got {gains}'
    return None


class VelocityControllerNode(Node):
    """Model-free joint-effort velocity controller."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__(VELOCITY_CONTROLLER, **kwargs)
        guard = ParameterGuard(self)
        guard.validate('kd', _validate_kd)
        kd = declare(
            self, 'kd', list(DEFAULT_KD),
            'Per-joint velocity gains [d1, theta2, theta3] (runtime: next tick)',
            unit='N s/m, N m s/rad, N m s/rad', low=0.0, high=MAX_KD, array_of=float,
        )
        self.settings = declare_loop_settings(
            self, guard, phase=CONTROLLER_PHASE,
            rate_description='Realtime: rate of the effort commands (default: the plant rate)',
        )
        self.mode = self.settings.mode
        robot = EndoscopeRobot()
        self._limits = robot.parameters.joint_limits
        self._controller = VelocityController(robot, kd)
        guard.apply('kd', self._set_kd)
        self._command_pub = CountedPublisher(self, Float64MultiArray, JOINT_COMMAND)
        self._diagnostics = DiagnosticsReporter(self, period_s=self.settings.diagnostics_period_s)
        guard.apply('diagnostics_period', self._diagnostics.set_period)
        self.publishers_by_topic = {
            pub.topic: pub for pub in (self._command_pub, self._diagnostics.publisher)
        }
        self.create_subscription(
            JointState, JOINT_STATES, self.on_joint_states, topic_qos(JOINT_STATES)
        )
        self.create_subscription(
            TwistStamped, SAFE_TWIST, self.on_safe_twist, topic_qos(SAFE_TWIST)
        )
        self._command_msg = labelled_array(JOINT_NAMES)
        self._state = LatestInput(JOINT_STATES)
        self._safe = LatestInput(SAFE_TWIST)
        self._rejections = RejectionCounter(self)
        self._state_stamp_ns: int | None = None
        self._safe_stamp_ns: int | None = None
        self._last_commanded_ns: int | None = None
        self._commands = 0
        self._zero_commands = 0
        self._limited_commands = 0
        self._timeout_ns = self.settings.input_timeout_ns
        self._used_state_ns: int | None = None
        self._repeat_ticks = 0
        self._trace = open_command_trace(self)
        self._timer = realtime_timer(self, self.settings, self.on_timer)
        guard.activate()

    @property
    def timer(self) -> FixedRateTimer | None:
        """:return: the realtime timer (None in lockstep)."""
        return self._timer

    @property
    def kd(self) -> np.ndarray:
        """:return: the gains in effect."""
        return self._controller.kd

    def _set_kd(self, kd: Sequence[float]) -> None:
        self._controller.kd = kd  # validating setter; the next command uses it

    def on_joint_states(self, msg: JointState) -> None:
        """Keep the joint state (reordered to d1, theta2, theta3); lockstep: command if paired."""
        stamp_ns = stamp_to_ns(msg.header.stamp)
        lockstep = self.mode is RunMode.LOCKSTEP
        try:
            if not lockstep:
                check_stamp(stamp_ns, self.get_clock().now().nanoseconds,
                            self.settings.input_timeout_ns, JOINT_STATES)
            self._state.set(read_joint_state(msg, JOINT_NAMES, JOINT_STATES), stamp_ns)
        except InvalidMessageError as err:
            self._rejections.count(err)
            self._state.reject()
            if lockstep:
                # Without a valid state the only safe effort is none; the plant still gets its
                # command for this tick.
                self._publish(stamp_ns, ZERO_EFFORT, zero=True)
                self._state_stamp_ns = None
                return
        self._state_stamp_ns = stamp_ns
        if lockstep:
            self._command_if_paired()

    def on_safe_twist(self, msg: TwistStamped) -> None:
        """Keep the safe twist; in lockstep command when its joint state is already here."""
        stamp_ns = stamp_to_ns(msg.header.stamp)
        lockstep = self.mode is RunMode.LOCKSTEP
        try:
            if not lockstep:
                check_stamp(stamp_ns, self.get_clock().now().nanoseconds,
                            self.settings.input_timeout_ns, SAFE_TWIST)
            self._safe.set(read_twist_linear(msg, SAFE_TWIST, BASE_FRAME), stamp_ns)
        except InvalidMessageError as err:
            self._rejections.count(err)
            self._safe.reject()
        self._safe_stamp_ns = stamp_ns
        if lockstep:
            self._command_if_paired()

    def _command_if_paired(self) -> None:
        stamp_ns = self._state_stamp_ns
        if stamp_ns is None or self._safe_stamp_ns != stamp_ns:
            return
        if stamp_ns == self._last_commanded_ns:
            return
        if self._safe.value is None or self._state.value is None:
            self._publish(stamp_ns, ZERO_EFFORT, zero=True)
            return
        self._command(stamp_ns)

    def on_timer(self, now_ns: int) -> None:
        """
        Realtime: the effort from the latest joint state and safe twist, or zero when stale.

        :param now_ns: the tick's time on the node clock (ns).
        """
        timeout = self._timeout_ns
        if (self._state.state(now_ns, timeout) is not InputState.FRESH
                or self._safe.state(now_ns, timeout) is not InputState.FRESH):
            self._publish(now_ns, ZERO_EFFORT, zero=True)
        elif self._state.stamp_ns != self._used_state_ns:
            self._used_state_ns = self._state.stamp_ns
            self._command(now_ns)
        else:
            # No joint state since the last command: a second effort from the same state would
            # only extend its hold in the plant, which lets the joints coast after command_hold.
            self._repeat_ticks += 1

    def _command(self, stamp_ns: int) -> None:
        position, velocity = self._state.value
        effort, limited = guard_effort(
            position, velocity,
            self._controller.effort(position, velocity, self._safe.value),
            self._limits,
        )
        if limited:
            self._limited_commands += 1
        self._publish(stamp_ns, effort)

    def _publish(self, stamp_ns: int, effort: Sequence[float], *, zero: bool = False) -> None:
        self._last_commanded_ns = stamp_ns
        self._command_msg.data = effort
        self._command_pub.publish(self._command_msg)
        if self._trace is not None:
            self._trace.sent(self._command_msg.data, -1 if zero else self._state.stamp_ns,
                             self.get_clock().now().nanoseconds)
        self._commands += 1
        if zero:
            self._zero_commands += 1
        if self._diagnostics.due(stamp_ns):
            self._report(stamp_ns, zero)

    def close(self) -> None:
        """Close the latency trace, if any (idempotent)."""
        if self._trace is not None:
            self._trace.close()

    def _report(self, now_ns: int, zero: bool) -> None:
        warn = self._rejections.total or self._limited_commands
        level = DiagnosticStatus.WARN if warn else DiagnosticStatus.OK
        message = 'tracking the safe velocity'
        values: dict[str, object] = {
            'mode': self.mode.value,
            'commands': self._commands,
            'zero_effort_commands': self._zero_commands,
            'limited_commands': self._limited_commands,
            'rejected_inputs': self._rejections.total,
            'rejected_states': sum(n for key, n in self._rejections.counts.items()
                                   if key.startswith('rejected_joint_states')),
            'kd': [float(gain) for gain in self._controller.kd],
        }
        if self._timer is not None:
            timeout = self.settings.input_timeout_ns
            state = self._state.state(now_ns, timeout)
            safe = self._safe.state(now_ns, timeout)
            if zero:
                level = worst_level(level, DiagnosticStatus.ERROR)
                message = f'zero effort: /joint_states {state.value}, /safe_twist {safe.value}'
            values.update(self._timer.monitor.report(now_ns))
            values.update({
                'rate_hz': self.settings.rate_hz,
                'joint_states': state.value,
                'joint_states_age_ms': self._state.age_ms(now_ns),
                'safe_twist': safe.value,
                'safe_twist_age_ms': self._safe.age_ms(now_ns),
                'input_timeout_s': timeout / 1e9,
                'ticks_without_new_state': self._repeat_ticks,
            })
        values.update(self._rejections.counts)
        self._diagnostics.publish(now_ns, level, message, values)


def main(args: Sequence[str] | None = None) -> int:
    """Run the velocity_controller node (``ros2 run esd_ros velocity_controller``)."""
    return run_node(VelocityControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

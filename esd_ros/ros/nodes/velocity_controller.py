"""
velocity_controller node: safe twist -> joint efforts, ``u = -kd J^+(q) (x' - xs')``.

Publishes /joint_command (effort per joint, order d1, theta2, theta3). Model-free: no M, C or g
is used. Every command passes the joint limiter (esd_ros/core/limits.py): no effort pushes a
joint further past a position limit or beyond its velocity limit, and each is saturated to the
joint's effort limit.

lockstep: pairs /safe_twist with the /joint_states of the same stamp, one command per tick.
realtime: on its timer (phase 0.75 of the period), from the latest of both, once per new joint
state (a tick without one sends nothing: the plant holds the last command for its
``command_hold``, then brakes on its own).

Fail safe is stopped, not coasting (the plant has no friction): while /safe_twist is older than
``input_timeout`` (now - header.stamp, node clock), or its latest message was rejected (malformed,
stamped ahead of the clock, or sent while a publisher other than safety_filter is matched), the
controller brakes actively: it tracks zero velocity, ``u = -kd J^+ x'``. Without a fresh, valid
joint state it cannot compute any effort, so it sends none and the plant's own brake acts (in
lockstep, where the plant waits for a command every tick, it brakes from the last valid state).
``kd`` can be changed at runtime within :func:`esd_ros.core.bounds.check_gains` (stable at the
rate, no slower than the loop the alpha bound assumes): the next tick uses it.
"""

from __future__ import annotations

from collections.abc import Sequence

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import TwistStamped
import numpy as np
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from esd_ros.contract.modes import RunMode
from esd_ros.contract.topics import (
    BASE_FRAME,
    JOINT_COMMAND,
    JOINT_STATES,
    SAFE_TWIST,
    VELOCITY_CONTROLLER,
)
from esd_ros.contract.units import NS_PER_S
from esd_ros.core.bounds import check_gains, stable_gains
from esd_ros.core.controller import DEFAULT_KD
from esd_ros.core.defaults import ZERO_VELOCITY
from esd_ros.core.robot import JOINT_NAMES, EndoscopeRobot
from esd_ros.core.stages import ControllerStage
from esd_ros.core.watchdog import InputState, LatestInput
from esd_ros.ros.diagnostics import CountedPublisher, DiagnosticsReporter, worst_level
from esd_ros.ros.guards import GuardedInput, RejectionCounter, check_stamp, foreign_messages
from esd_ros.ros.lifecycle import run_node
from esd_ros.ros.messages import (
    FloatVector,
    InvalidMessageError,
    labelled_array,
    read_joint_state,
    read_twist_linear,
    stamp_to_ns,
)
from esd_ros.ros.parameters import ParameterGuard, declare, declare_loop_settings
from esd_ros.ros.qos import subscription_qos
from esd_ros.ros.timing import CONTROLLER_PHASE, FixedRateTimer, realtime_timer
from esd_ros.ros.tracing import open_command_trace

ZERO_EFFORT = (0.0, 0.0, 0.0)
MAX_KD = 1e3  # upper end of each gain's descriptor range; check_gains is the real bound


def _gains_reason(value: Sequence[float], rate_hz: float) -> str | None:
    gains = list(value)
    if len(gains) != len(JOINT_NAMES):
        return f'needs {len(JOINT_NAMES)} gains ({", ".join(JOINT_NAMES)}), got {gains}'
    for gain in gains:
        if not (isinstance(gain, float) and np.isfinite(gain) and 0.0 < gain <= MAX_KD):
            return f'each gain must be finite and in (0, {MAX_KD:g}], got {gains}'
    return check_gains(gains, rate_hz)


class VelocityControllerNode(Node):
    """Model-free joint-effort velocity controller."""

    def __init__(self, *, context: Context | None = None,
                 parameter_overrides: list[Parameter] | None = None) -> None:
        super().__init__(VELOCITY_CONTROLLER, context=context,
                         parameter_overrides=parameter_overrides)
        guard = ParameterGuard(self)
        self.settings = declare_loop_settings(
            self, guard, phase=CONTROLLER_PHASE,
            rate_description='Realtime: rate of the effort commands (default: the plant rate)',
        )
        self.mode = self.settings.mode
        rate_hz = self.settings.rate_hz
        guard.validate('kd', lambda value: _gains_reason(value, rate_hz))
        kd = declare(
            self, 'kd', list(stable_gains(DEFAULT_KD, rate_hz)),
            'Per-joint velocity gains [d1, theta2, theta3] (default: the paper-scale gains, '
            'scaled down where the rate needs it for stability; runtime: next tick)',
            unit='N s/m, N m s/rad, N m s/rad', low=0.0, high=MAX_KD, array_of=float,
        )
        self.stage = ControllerStage(EndoscopeRobot(), kd)
        guard.apply('kd', self._set_kd)
        self._command_pub = CountedPublisher(self, Float64MultiArray, JOINT_COMMAND)
        self._diagnostics = DiagnosticsReporter(self, period_s=self.settings.diagnostics_period_s)
        guard.apply('diagnostics_period', self._diagnostics.set_period)
        self.publishers_by_topic = {
            pub.topic: pub for pub in (self._command_pub, self._diagnostics.publisher)
        }
        realtime = self.settings.realtime
        self._state_input = GuardedInput(
            self, JointState, JOINT_STATES, self.on_joint_states,
            subscription_qos(JOINT_STATES, realtime=realtime),
        )
        self._safe_input = GuardedInput(
            self, TwistStamped, SAFE_TWIST, self.on_safe_twist,
            subscription_qos(SAFE_TWIST, realtime=realtime),
        )
        self._command_msg = labelled_array(JOINT_NAMES)
        self._state = LatestInput(JOINT_STATES)
        self._safe = LatestInput(SAFE_TWIST)
        self._rejections = RejectionCounter(self)
        self._state_stamp_ns: int | None = None
        self._safe_stamp_ns: int | None = None
        self._last_commanded_ns: int | None = None
        self._commands = 0
        self._brake_commands = 0
        self._silent_ticks = 0
        # lockstep: the last valid joint state, to brake from when this tick's is rejected
        self._last_valid_state: tuple[np.ndarray, np.ndarray] | None = None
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
        return self.stage.kd

    def _set_kd(self, kd: Sequence[float]) -> None:
        self.stage.kd = kd  # validating setter; the next command uses it

    def on_joint_states(self, msg: JointState) -> None:
        """Keep the joint state (reordered to d1, theta2, theta3); lockstep: command if paired."""
        stamp_ns = stamp_to_ns(msg.header.stamp)
        lockstep = self.mode is RunMode.LOCKSTEP
        try:
            self._state_input.check()
            if not lockstep:
                check_stamp(stamp_ns, self.get_clock().now().nanoseconds, JOINT_STATES)
            self._state.set(read_joint_state(msg, JOINT_NAMES, JOINT_STATES), stamp_ns)
        except InvalidMessageError as err:
            self._rejections.count(err)
            self._state.reject()
            if lockstep:
                # The plant still needs this tick's command (one: a forged copy of the tick's
                # state must not step the plant twice): brake from the last valid state.
                if stamp_ns != self._last_commanded_ns:
                    self._brake_from(stamp_ns, self._last_valid_state)
                self._state_stamp_ns = None
                return
        else:
            self._last_valid_state = self._state.value
        self._state_stamp_ns = stamp_ns
        if lockstep:
            self._command_if_paired()

    def on_safe_twist(self, msg: TwistStamped) -> None:
        """Keep the safe twist; in lockstep command when its joint state is already here."""
        stamp_ns = stamp_to_ns(msg.header.stamp)
        lockstep = self.mode is RunMode.LOCKSTEP
        try:
            self._safe_input.check()
            if not lockstep:
                check_stamp(stamp_ns, self.get_clock().now().nanoseconds, SAFE_TWIST)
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
        if self._state.value is None:
            self._brake_from(stamp_ns, self._last_valid_state)
        elif self._safe.value is None:
            self._brake_from(stamp_ns, self._state.value)
        else:
            self._command(stamp_ns, self._safe.value)

    def on_timer(self, now_ns: int) -> None:
        """
        Realtime: track the latest safe twist, brake on a bad one, stay silent without a state.

        :param now_ns: the tick's time on the node clock (ns).
        """
        timeout = self._timeout_ns
        if self._state.state(now_ns, timeout) is not InputState.FRESH:
            # No effort can be computed without the joint state: sending none lets the plant's
            # own brake act after its command hold (a zero effort would make it coast).
            self._silent_ticks += 1
            if self._diagnostics.due(now_ns):
                self._report(now_ns, braking=True)
            return
        if self._state.stamp_ns == self._used_state_ns:
            # No joint state since the last command: a second effort from the same state would
            # only extend its hold in the plant.
            self._repeat_ticks += 1
            return
        self._used_state_ns = self._state.stamp_ns
        if self._safe.state(now_ns, timeout) is InputState.FRESH:
            self._command(now_ns, self._safe.value)
        else:
            self._brake_from(now_ns, self._state.value)

    def _brake_from(self, stamp_ns: int,
                    state: tuple[np.ndarray, np.ndarray] | None) -> None:
        """
        Brake actively: track zero tip velocity, ``u = -kd J^+ x'``.

        :param stamp_ns: the command's tick (ns).
        :param state: the joint state to brake from (None: none was ever valid, the joints
            are still at rest, so the brake's effort is zero).
        """
        self._brake_commands += 1
        if state is None:
            self._publish(stamp_ns, ZERO_EFFORT, braking=True)
            return
        position, velocity = state
        effort, limited = self.stage(position, velocity, ZERO_VELOCITY)
        if limited:
            self._limited_commands += 1
        self._publish(stamp_ns, effort, braking=True)

    def _command(self, stamp_ns: int, safe_velocity: np.ndarray) -> None:
        position, velocity = self._state.value
        effort, limited = self.stage(position, velocity, safe_velocity)
        if limited:
            self._limited_commands += 1
        self._publish(stamp_ns, effort)

    def _publish(self, stamp_ns: int, effort: FloatVector, *, braking: bool = False) -> None:
        self._last_commanded_ns = stamp_ns
        self._command_msg.data = effort
        self._command_pub.publish(self._command_msg)
        if self._trace is not None:
            self._trace.sent(self._command_msg.data, -1 if braking else self._state.stamp_ns,
                             self.get_clock().now().nanoseconds)
        self._commands += 1
        if self._diagnostics.due(stamp_ns):
            self._report(stamp_ns, braking=braking)

    def close(self) -> None:
        """Close the latency trace, if any (idempotent)."""
        if self._trace is not None:
            self._trace.close()

    def _report(self, now_ns: int, *, braking: bool) -> None:
        foreign = foreign_messages((self._state_input, self._safe_input))
        warn = self._rejections.total or self._limited_commands or self._brake_commands
        level = DiagnosticStatus.WARN if warn else DiagnosticStatus.OK
        message = 'tracking the safe velocity'
        values: dict[str, object] = {
            'mode': self.mode.value,
            'commands': self._commands,
            'brake_ticks': self._brake_commands,
            'silent_ticks': self._silent_ticks,
            'limited_commands': self._limited_commands,
            'rejected_inputs': self._rejections.total,
            'foreign_messages': foreign,
            'rejected_states': sum(n for key, n in self._rejections.counts.items()
                                   if key.startswith('rejected_joint_states')),
            'kd': [float(gain) for gain in self.stage.kd],
        }
        if braking:
            level = worst_level(level, DiagnosticStatus.ERROR)
            message = 'braking: no valid, fresh safe twist and joint state'
        if self._timer is not None:
            timeout = self.settings.input_timeout_ns
            state = self._state.state(now_ns, timeout)
            safe = self._safe.state(now_ns, timeout)
            if braking:
                message = f'braking: /joint_states {state.value}, /safe_twist {safe.value}'
            values.update(self._timer.monitor.report(now_ns))
            values.update({
                'rate_hz': self.settings.rate_hz,
                'joint_states': state.value,
                'joint_states_age_ms': self._state.age_ms(now_ns),
                'safe_twist': safe.value,
                'safe_twist_age_ms': self._safe.age_ms(now_ns),
                'input_timeout_s': timeout / NS_PER_S,
                'ticks_without_new_state': self._repeat_ticks,
            })
        values.update(self._rejections.counts)
        self._diagnostics.publish(now_ns, level, message, values)

    def final_report(self) -> None:
        """Publish the final /diagnostics report (at the stop, after the node's last message)."""
        self._diagnostics.publish_final(self.get_clock().now().nanoseconds)


def main(args: Sequence[str] | None = None) -> int:
    """Run the velocity_controller node (``ros2 run esd_ros velocity_controller``)."""
    return run_node(VelocityControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

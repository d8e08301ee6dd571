"""
velocity_controller node: safe twist -> joint efforts, ``u = -kd J^+(q) (x' - xs')``.

Pairs /safe_twist with the /joint_states of the same stamp and publishes one /joint_command
(effort per joint, order d1, theta2, theta3) per tick. Model-free: no M, C or g is used.
"""

from __future__ import annotations

from collections.abc import Sequence

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import TwistStamped
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from esd_ros.messages import all_finite, labelled_array, stamp_to_ns, vector_of
from esd_ros.model.controller import DEFAULT_KD, VelocityController
from esd_ros.model.robot import JOINT_NAMES, EndoscopeRobot
from esd_ros.nodes.common import (
    DEFAULT_DIAGNOSTICS_PERIOD_S,
    DiagnosticsReporter,
    declare,
    run_node,
)
from esd_ros.topics import (
    JOINT_COMMAND,
    JOINT_STATES,
    SAFE_TWIST,
    VELOCITY_CONTROLLER,
    topic_qos,
)

ZERO_EFFORT = (0.0, 0.0, 0.0)


class VelocityControllerNode(Node):
    """Model-free joint-effort velocity controller."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__(VELOCITY_CONTROLLER, **kwargs)
        kd = declare(
            self, 'kd', list(DEFAULT_KD),
            'Per-joint velocity gains [d1, theta2, theta3]', unit='N s/m, N m s/rad, N m s/rad',
            low=0.0, high=1e3, array_of=float, read_only=True,
        )
        diagnostics_period = declare(
            self, 'diagnostics_period', DEFAULT_DIAGNOSTICS_PERIOD_S,
            'Minimum time between /diagnostics reports', unit='s', low=0.01, high=3600.0,
        )
        self._controller = VelocityController(EndoscopeRobot(), kd)
        self._command_pub = self.create_publisher(
            Float64MultiArray, JOINT_COMMAND, topic_qos(JOINT_COMMAND)
        )
        self._diagnostics = DiagnosticsReporter(self, period_s=diagnostics_period)
        self.create_subscription(
            JointState, JOINT_STATES, self.on_joint_states, topic_qos(JOINT_STATES)
        )
        self.create_subscription(
            TwistStamped, SAFE_TWIST, self.on_safe_twist, topic_qos(SAFE_TWIST)
        )
        self._command_msg = labelled_array(JOINT_NAMES)
        self._state: tuple[int, np.ndarray, np.ndarray] | None = None
        self._safe: tuple[int, np.ndarray] | None = None
        self._last_commanded_ns: int | None = None
        self._commands = 0
        self._rejected_states = 0

    def on_joint_states(self, msg: JointState) -> None:
        """Keep this tick's joint state (reordered to d1, theta2, theta3)."""
        stamp_ns = stamp_to_ns(msg.header.stamp)
        try:
            order = [list(msg.name).index(name) for name in JOINT_NAMES]
            position = np.array([msg.position[i] for i in order], dtype=float)
            velocity = np.array([msg.velocity[i] for i in order], dtype=float)
        except (ValueError, IndexError):
            self._reject_state(stamp_ns, f'joint_states must name {JOINT_NAMES} with position '
                                         f'and velocity, got names {list(msg.name)}')
            return
        if not (all_finite(position) and all_finite(velocity)):
            self._reject_state(stamp_ns, 'joint_states with non-finite position or velocity')
            return
        self._state = (stamp_ns, position, velocity)
        self._command_if_paired()

    def on_safe_twist(self, msg: TwistStamped) -> None:
        """Keep this tick's safe twist; command when its joint state is already here."""
        self._safe = (stamp_to_ns(msg.header.stamp), vector_of(msg.twist.linear))
        self._command_if_paired()

    def _reject_state(self, stamp_ns: int, reason: str) -> None:
        # Without a valid state the only safe effort is none; the plant still gets its command.
        self._rejected_states += 1
        self._state = None
        self.get_logger().error(reason, throttle_duration_sec=1.0)
        self._publish(stamp_ns, ZERO_EFFORT)

    def _command_if_paired(self) -> None:
        if self._state is None or self._safe is None:
            return
        stamp_ns, position, velocity = self._state
        if self._safe[0] != stamp_ns or stamp_ns == self._last_commanded_ns:
            return
        safe_velocity = self._safe[1]
        if all_finite(safe_velocity):
            effort = self._controller.effort(position, velocity, safe_velocity)
        else:
            effort = np.zeros(len(JOINT_NAMES))
        self._publish(stamp_ns, effort)

    def _publish(self, stamp_ns: int, effort: Sequence[float]) -> None:
        self._last_commanded_ns = stamp_ns
        self._command_msg.data = effort
        self._command_pub.publish(self._command_msg)
        self._commands += 1
        if self._diagnostics.due(stamp_ns):
            level = DiagnosticStatus.OK if self._rejected_states == 0 else DiagnosticStatus.WARN
            self._diagnostics.publish(
                stamp_ns, level, 'tracking the safe velocity',
                {'commands': self._commands, 'rejected_states': self._rejected_states,
                 'kd': list(self._controller.kd)},
            )


def main(args: Sequence[str] | None = None) -> int:
    """Run the velocity_controller node (``ros2 run esd_ros velocity_controller``)."""
    return run_node(VelocityControllerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

"""
safety_filter node: desired twist -> the closest safe twist (the CBF QP, paper eq. 23).

The safe set comes from the scenario file the node loads itself: it never trusts the planner for
its constraints. For every tick it pairs /desired_twist with the /ee_pose of the same stamp,
solves the QP and publishes /safe_twist and /barrier with that stamp.
"""

from __future__ import annotations

from collections.abc import Sequence

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped, TwistStamped
import numpy as np
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from esd_ros.messages import (
    all_finite,
    fill_twist,
    labelled_array,
    pose_position,
    stamp_to_ns,
    vector_of,
)
from esd_ros.model.cbf_filter import CbfSafetyFilter, FilterStatus
from esd_ros.model.defaults import (
    DEFAULT_ALPHA,
    DEFAULT_CHECK_TOLERANCE,
    DEFAULT_VELOCITY_SCALE,
)
from esd_ros.model.safe_set import ConstraintActivation, SafeSet
from esd_ros.model.scenario import load_scenario
from esd_ros.nodes.common import (
    DEFAULT_DIAGNOSTICS_PERIOD_S,
    DEFAULT_SCENARIO,
    MAX_GAIN,
    DiagnosticsReporter,
    declare,
    run_node,
)
from esd_ros.topics import (
    BARRIER,
    BASE_FRAME,
    DESIRED_TWIST,
    EE_POSE,
    SAFE_TWIST,
    SAFETY_FILTER,
    topic_qos,
)

_HOLD_STATUSES = (
    FilterStatus.HOLD_INFEASIBLE,
    FilterStatus.HOLD_CHECK_FAILED,
    FilterStatus.INVALID_INPUT,
)


class SafetyFilterNode(Node):
    """Control-barrier-function safety filter over the scenario's safe set."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__(SAFETY_FILTER, **kwargs)
        scenario_name = declare(
            self, 'scenario', DEFAULT_SCENARIO,
            'Scenario file path or bundled name; the safe set is read from it', read_only=True,
        )
        self.scenario = load_scenario(scenario_name)
        alpha = declare(
            self, 'alpha',
            self.scenario.alpha if self.scenario.alpha is not None else DEFAULT_ALPHA,
            "CBF gain: grad h . xs' >= -alpha h (default: the scenario's)",
            unit='1/s', low=1e-6, high=MAX_GAIN, read_only=True,
        )
        velocity_scale = declare(
            self, 'velocity_scale', DEFAULT_VELOCITY_SCALE,
            'Velocity unit the QP is solved in (solver tolerances are relative to it)',
            unit='m/s', low=1e-9, high=1.0, read_only=True,
        )
        check_tolerance = declare(
            self, 'check_tolerance', DEFAULT_CHECK_TOLERANCE,
            'Largest constraint violation accepted from the solver before holding',
            unit='m/s', low=0.0, high=1e-3, read_only=True,
        )
        diagnostics_period = declare(
            self, 'diagnostics_period', DEFAULT_DIAGNOSTICS_PERIOD_S,
            'Minimum time between /diagnostics reports', unit='s', low=0.01, high=3600.0,
        )
        self.safe_set = SafeSet.from_scenario(self.scenario)
        self._activation = ConstraintActivation(self.safe_set)
        self._filter = CbfSafetyFilter(
            self.safe_set.size,
            alpha=alpha,
            velocity_scale=velocity_scale,
            check_tolerance=check_tolerance,
        )

        self._safe_pub = self.create_publisher(TwistStamped, SAFE_TWIST, topic_qos(SAFE_TWIST))
        self._barrier_pub = self.create_publisher(
            Float64MultiArray, BARRIER, topic_qos(BARRIER)
        )
        self._diagnostics = DiagnosticsReporter(self, period_s=diagnostics_period)
        self.create_subscription(PoseStamped, EE_POSE, self.on_ee_pose, topic_qos(EE_POSE))
        self.create_subscription(
            TwistStamped, DESIRED_TWIST, self.on_desired_twist, topic_qos(DESIRED_TWIST)
        )

        self._safe_msg = TwistStamped()
        self._safe_msg.header.frame_id = BASE_FRAME
        self._barrier_msg = labelled_array(self.safe_set.labels)
        self._pose: tuple[int, np.ndarray] | None = None
        self._desired: tuple[int, np.ndarray] | None = None
        self._last_filtered_ns: int | None = None
        self._status_counts = {status: 0 for status in FilterStatus}
        self._last_status = FilterStatus.NOMINAL
        self._last_solve_time_s = 0.0
        self.get_logger().info(
            f'safe set of {self.safe_set.size} constraints ({", ".join(self.safe_set.labels)}), '
            f'alpha {alpha} 1/s'
        )

    def on_ee_pose(self, msg: PoseStamped) -> None:
        """Keep this tick's tip position; filter when its desired twist is already here."""
        self._pose = (stamp_to_ns(msg.header.stamp), pose_position(msg))
        self._filter_if_paired()

    def on_desired_twist(self, msg: TwistStamped) -> None:
        """Keep this tick's desired twist; filter when its tip position is already here."""
        self._desired = (stamp_to_ns(msg.header.stamp), vector_of(msg.twist.linear))
        self._filter_if_paired()

    def _filter_if_paired(self) -> None:
        if self._pose is None or self._desired is None:
            return
        stamp_ns, position = self._pose
        if self._desired[0] != stamp_ns or stamp_ns == self._last_filtered_ns:
            return
        self._last_filtered_ns = stamp_ns
        desired = self._desired[1]
        if all_finite(position):
            values, gradients = self.safe_set.evaluate(position)
            active = self._activation.update(values)
            result = self._filter.filter(desired, values, gradients, active)
        else:
            values = np.full(self.safe_set.size, np.nan)
            result = self._filter.filter(desired, values, np.zeros((values.size, 3)),
                                         np.ones(values.size, dtype=bool))
        self._status_counts[result.status] += 1
        self._last_status = result.status
        self._last_solve_time_s = result.solve_time_s
        if result.status in _HOLD_STATUSES:
            self.get_logger().warning(
                f'safety filter {result.status.name} at t={stamp_ns} ns: holding zero velocity',
                throttle_duration_sec=1.0,
            )
        fill_twist(self._safe_msg, stamp_ns, result.safe_velocity)
        self._safe_pub.publish(self._safe_msg)
        self._barrier_msg.data = values
        self._barrier_pub.publish(self._barrier_msg)
        if self._diagnostics.due(stamp_ns):
            self._report(stamp_ns)

    def _report(self, stamp_ns: int) -> None:
        holds = sum(self._status_counts[status] for status in _HOLD_STATUSES)
        level = DiagnosticStatus.OK if holds == 0 else DiagnosticStatus.WARN
        values = {
            'status': self._last_status.name,
            'active_constraints': ','.join(
                label
                for label, active in zip(self.safe_set.labels, self._activation.active,
                                         strict=True)
                if active
            ),
            'alpha': self._filter.alpha,
            'last_solve_time_us': f'{self._last_solve_time_s * 1e6:.1f}',
        }
        values.update({f'count_{status.name}': n for status, n in self._status_counts.items()})
        self._diagnostics.publish(stamp_ns, level, self._last_status.name, values)


def main(args: Sequence[str] | None = None) -> int:
    """Run the safety_filter node (``ros2 run esd_ros safety_filter``)."""
    return run_node(SafetyFilterNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

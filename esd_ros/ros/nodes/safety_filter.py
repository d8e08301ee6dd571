"""
safety_filter node: desired twist -> the closest safe twist (the CBF QP, paper eq. 23).

The safe set comes from the scenario file the node loads itself: it never trusts the planner for
its constraints.

lockstep: pairs /desired_twist with the /ee_pose of the same stamp, solves the QP and publishes
/safe_twist and /barrier with that stamp. realtime: on its own timer (phase 0.5 of the period),
from the latest /ee_pose and /desired_twist, stamped with the tick time. The fail-closed
watchdog: while either input is older than ``input_timeout`` (now - header.stamp on the node
clock), or its latest message was rejected, the filter publishes zero velocity with status
STALE_INPUT (INVALID_INPUT), every tick, until both are fresh again. ``alpha`` can be changed at
runtime: the next tick's QP uses it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import enum
from typing import Any

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped, TwistStamped
import numpy as np
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from esd_ros.contract.modes import ConstraintRule, RunMode
from esd_ros.contract.topics import (
    BARRIER,
    BASE_FRAME,
    DESIRED_TWIST,
    EE_POSE,
    SAFE_TWIST,
    SAFETY_FILTER,
)
from esd_ros.contract.units import NS_PER_S
from esd_ros.core.bounds import alpha_limit, check_alpha
from esd_ros.core.cbf_filter import DEFAULT_SOLVER, FilterStatus
from esd_ros.core.defaults import (
    DEFAULT_ALPHA,
    DEFAULT_CHECK_TOLERANCE,
    DEFAULT_SCENARIO,
    DEFAULT_VELOCITY_SCALE,
    ZERO_VELOCITY,
)
from esd_ros.core.qp_backends import SolverId, SolverKind
from esd_ros.core.scenario import load_scenario
from esd_ros.core.stages import SafetyStage
from esd_ros.core.watchdog import InputState, LatestInput
from esd_ros.ros.diagnostics import CountedPublisher, DiagnosticsReporter
from esd_ros.ros.guards import (
    GuardedInput,
    LogThrottle,
    RejectionCounter,
    check_stamp,
    foreign_messages,
)
from esd_ros.ros.lifecycle import run_node
from esd_ros.ros.messages import (
    FloatVector,
    InvalidMessageError,
    fill_twist,
    labelled_array,
    read_pose_position,
    read_twist_linear,
    stamp_to_ns,
)
from esd_ros.ros.parameters import ParameterGuard, declare, declare_loop_settings
from esd_ros.ros.qos import subscription_qos
from esd_ros.ros.timing import FILTER_PHASE, FixedRateTimer, realtime_timer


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


# Unpacks and checks one input message: (message, topic, frame) -> the vector it carries.
Reader = Callable[[Any, str, str], np.ndarray]


def solver_name(solver: SolverId) -> str:
    """
    Name a QP backend for the diagnostics.

    :param solver: a built-in backend or a plug-in's name.
    :return: its name.
    """
    return solver.value if isinstance(solver, SolverKind) else solver


class SafetyFilterNode(Node):
    """Control-barrier-function safety filter over the scenario's safe set."""

    def __init__(self, *, context: Context | None = None,
                 parameter_overrides: list[Parameter] | None = None) -> None:
        super().__init__(SAFETY_FILTER, context=context,
                         parameter_overrides=parameter_overrides)
        guard = ParameterGuard(self)
        scenario_name = declare(
            self, 'scenario', DEFAULT_SCENARIO,
            'Scenario file path or bundled name; the safe set is read from it', read_only=True,
        )
        self.scenario = load_scenario(scenario_name)
        self.settings = declare_loop_settings(
            self, guard, phase=FILTER_PHASE,
            rate_description='Realtime: rate of the QP (default: the plant rate)',
        )
        self.mode = self.settings.mode
        rate_hz = self.settings.rate_hz
        # Bounded by the velocity loop the controller guarantees at this rate (bounds.py):
        # above it the loop's lag breaks h >= 0, whatever the QP says.
        guard.validate('alpha', lambda value: check_alpha(value, rate_hz))
        alpha = declare(
            self, 'alpha',
            self.scenario.alpha if self.scenario.alpha is not None else DEFAULT_ALPHA,
            "CBF gain: grad h . xs' >= -alpha h (default: the scenario's; runtime: next tick, "
            'within the bound the velocity loop allows at the rate)',
            unit='1/s', low=1e-6, high=alpha_limit(rate_hz),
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
        solver = SolverKind.parse(declare(
            self, 'solver', DEFAULT_SOLVER.value,
            "QP solver: 'exact' (closed-form active set, OSQP fallback), 'osqp' or 'quadprog' "
            '(needs the quadprog package)',
            read_only=True,
        ))
        issf_epsilon = declare(
            self, 'issf_epsilon', 0.0,
            'Robust (ISSf) term: every bound gains |grad h|^2 / epsilon; 0 = off',
            unit='s/m', low=0.0, high=1e12, read_only=True,
        )
        disturbance_margin = declare(
            self, 'disturbance_margin', 0.0,
            'Bounded-disturbance margin: every bound gains |grad h| * delta; 0 = off',
            unit='m/s', low=0.0, high=1.0, read_only=True,
        )
        constraints = ConstraintRule.parse(declare(
            self, 'constraints', ConstraintRule.ALL.value,
            "QP rows: 'all' enforced barriers (the default), or only the 'closest' (smallest h; "
            "the paper's text for scenario 4: the others are not promised)", read_only=True,
        ))
        self.stage = SafetyStage.from_scenario(
            self.scenario,
            alpha=alpha,
            velocity_scale=velocity_scale,
            check_tolerance=check_tolerance,
            solver=solver,
            issf_epsilon=issf_epsilon or None,
            disturbance_margin=disturbance_margin,
            constraints=constraints,
        )
        self.safe_set = self.stage.safe_set
        self._fallbacks = 0
        guard.apply('alpha', self._set_alpha)

        self._safe_pub = CountedPublisher(self, TwistStamped, SAFE_TWIST)
        self._barrier_pub = CountedPublisher(self, Float64MultiArray, BARRIER)
        self._diagnostics = DiagnosticsReporter(self, period_s=self.settings.diagnostics_period_s)
        guard.apply('diagnostics_period', self._diagnostics.set_period)
        self.publishers_by_topic = {
            pub.topic: pub for pub in (self._safe_pub, self._barrier_pub,
                                       self._diagnostics.publisher)
        }
        realtime = self.settings.realtime
        self._inputs = {
            EE_POSE: GuardedInput(self, PoseStamped, EE_POSE, self.on_ee_pose,
                                  subscription_qos(EE_POSE, realtime=realtime)),
            DESIRED_TWIST: GuardedInput(self, TwistStamped, DESIRED_TWIST,
                                        self.on_desired_twist,
                                        subscription_qos(DESIRED_TWIST, realtime=realtime)),
        }

        self._safe_msg = TwistStamped()
        self._safe_msg.header.frame_id = BASE_FRAME
        self._barrier_msg = labelled_array(self.safe_set.labels)
        self._unknown_values = np.full(self.safe_set.size, np.nan)
        self._pose = LatestInput(EE_POSE)
        self._desired = LatestInput(DESIRED_TWIST)
        self._rejections = RejectionCounter(self)
        # lockstep pairing: the stamp of the last pose and desired twist (valid or not)
        self._pose_stamp_ns: int | None = None
        self._desired_stamp_ns: int | None = None
        self._last_filtered_ns: int | None = None
        self.last_filtered_stamp_ns: int | None = None
        self._status_counts = {status: 0 for status in FilterNodeStatus}
        self._hold_log = LogThrottle()
        self.last_status = FilterNodeStatus.NOMINAL
        self.last_alpha = alpha  # the alpha of the last QP solved
        self._last_solve_time_s = 0.0
        self._timer = realtime_timer(self, self.settings, self.on_timer)
        guard.activate()
        self.get_logger().info(
            f'safe set of {self.safe_set.size} constraints ({", ".join(self.safe_set.labels)}), '
            f'alpha {alpha} 1/s, {self.mode.value}'
        )

    @property
    def timer(self) -> FixedRateTimer | None:
        """:return: the realtime timer (None in lockstep)."""
        return self._timer

    @property
    def alpha(self) -> float:
        """:return: the CBF gain in effect (1/s)."""
        return self.stage.alpha

    def _set_alpha(self, alpha: float) -> None:
        self.stage.alpha = alpha  # validating setter; the next QP uses it

    def on_ee_pose(self, msg: PoseStamped) -> None:
        """Keep the tip position; in lockstep filter when its desired twist is already here."""
        stamp_ns = stamp_to_ns(msg.header.stamp)
        self._take(msg, stamp_ns, self._pose, read_pose_position, EE_POSE)
        self._pose_stamp_ns = stamp_ns
        if self.mode is RunMode.LOCKSTEP:
            self._filter_if_paired()

    def on_desired_twist(self, msg: TwistStamped) -> None:
        """Keep the desired twist; in lockstep filter when its tip position is already here."""
        stamp_ns = stamp_to_ns(msg.header.stamp)
        self._take(msg, stamp_ns, self._desired, read_twist_linear, DESIRED_TWIST)
        self._desired_stamp_ns = stamp_ns
        if self.mode is RunMode.LOCKSTEP:
            self._filter_if_paired()

    def _take(self, msg: Any, stamp_ns: int, slot: LatestInput, read: Reader,
              topic: str) -> None:
        try:
            self._inputs[topic].check()
            if self.mode is RunMode.REALTIME:
                check_stamp(stamp_ns, self.get_clock().now().nanoseconds, topic)
            slot.set(read(msg, topic, BASE_FRAME), stamp_ns)
        except InvalidMessageError as err:
            self._rejections.count(err)
            slot.reject()

    def _filter_if_paired(self) -> None:
        stamp_ns = self._pose_stamp_ns
        if stamp_ns is None or self._desired_stamp_ns != stamp_ns:
            return
        if stamp_ns == self._last_filtered_ns:
            return
        self._last_filtered_ns = stamp_ns
        if self._pose.value is None or self._desired.value is None:
            self._hold(stamp_ns, FilterNodeStatus.INVALID_INPUT, self._pose.value)
            return
        self._solve(stamp_ns, self._pose.value, self._desired.value)

    def on_timer(self, now_ns: int) -> None:
        """
        Realtime: filter the latest desired twist at the latest pose, or hold zero velocity.

        :param now_ns: the tick's time on the node clock (ns).
        """
        timeout = self.settings.input_timeout_ns
        pose = self._pose.state(now_ns, timeout)
        desired = self._desired.state(now_ns, timeout)
        if pose is InputState.FRESH and desired is InputState.FRESH:
            self._solve(now_ns, self._pose.value, self._desired.value)
            return
        status = (FilterNodeStatus.INVALID_INPUT
                  if InputState.INVALID in (pose, desired) else FilterNodeStatus.STALE_INPUT)
        self._hold(now_ns, status, self._pose.value if pose is InputState.FRESH else None)

    def _solve(self, stamp_ns: int, position: np.ndarray, desired: np.ndarray) -> None:
        result, values = self.stage(position, desired)
        self.last_alpha = self.stage.alpha
        self._last_solve_time_s = result.solve_time_s
        if result.solver is not None and result.solver is not self.stage.solver:
            self._fallbacks += 1
        self._publish(stamp_ns, FilterNodeStatus.of(result.status), result.safe_velocity,
                      values)

    def _hold(self, stamp_ns: int, status: FilterNodeStatus,
              position: np.ndarray | None) -> None:
        # Zero velocity; the barrier values are still reported when the pose is usable.
        values = self._unknown_values if position is None else self.stage.observe(position)
        self._publish(stamp_ns, status, ZERO_VELOCITY, values)

    def _publish(self, stamp_ns: int, status: FilterNodeStatus, velocity: FloatVector,
                 values: np.ndarray) -> None:
        self._status_counts[status] += 1
        self.last_status = status
        self.last_filtered_stamp_ns = stamp_ns
        if status in HOLD_STATUSES and self._hold_log.due():
            self.get_logger().warning(f'safety filter {status.name}: holding zero velocity')
        fill_twist(self._safe_msg, stamp_ns, velocity)
        self._safe_pub.publish(self._safe_msg)
        self._barrier_msg.data = values
        self._barrier_pub.publish(self._barrier_msg)
        if self._diagnostics.due(stamp_ns):
            self._report(stamp_ns)

    def _report(self, now_ns: int) -> None:
        holds = sum(self._status_counts[status] for status in HOLD_STATUSES)
        if self.last_status in HOLD_STATUSES:
            level = DiagnosticStatus.ERROR
        elif holds or self._rejections.total:
            level = DiagnosticStatus.WARN
        else:
            level = DiagnosticStatus.OK
        values: dict[str, object] = {
            'mode': self.mode.value,
            'status': self.last_status.name,
            'status_code': int(self.last_status),
            'active_constraints': ','.join(
                label
                for label, active in zip(self.safe_set.labels, self.stage.activation.active,
                                         strict=True)
                if active
            ),
            'alpha': self.stage.alpha,
            'solver': solver_name(self.stage.solver),
            'constraints': self.stage.constraints.value,
            'solver_fallbacks': self._fallbacks,
            'last_solve_time_us': f'{self._last_solve_time_s * 1e6:.1f}',
            'rejected_inputs': self._rejections.total,
            'foreign_messages': foreign_messages(tuple(self._inputs.values())),
            'brake_ticks': holds,
        }
        values.update({f'count_{status.name}': n for status, n in self._status_counts.items()})
        if self._timer is not None:
            values.update(self._timer.monitor.report(now_ns))
            values.update({
                'rate_hz': self.settings.rate_hz,
                'pose_age_ms': self._pose.age_ms(now_ns),
                'desired_age_ms': self._desired.age_ms(now_ns),
                'input_timeout_s': self.settings.input_timeout_ns / NS_PER_S,
            })
        values.update(self._rejections.counts)
        self._diagnostics.publish(now_ns, level, self.last_status.name, values)

    def final_report(self) -> None:
        """Publish the final /diagnostics report (at the stop, after the node's last message)."""
        self._diagnostics.publish_final(self.get_clock().now().nanoseconds)


def main(args: Sequence[str] | None = None) -> int:
    """Run the safety_filter node (``ros2 run esd_ros safety_filter``)."""
    return run_node(SafetyFilterNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

"""
planner node: scenario -> marking points, reference path and the desired tip velocity.

Publishes the effective scenario (/scenario) and the reference path once (latched), and /markers
(latched: the scenario markers plus a tip trail, republished whole every ``trail_period``).
Time along the path is measured from the first valid /ee_pose.

lockstep: on every /ee_pose, the reference point and desired twist with the same stamp, so the
rest of the tick is driven by that event. realtime: on its timer (phase 0.25 of the period), from
the latest /ee_pose, stamped with the tick time; a pose older than ``input_timeout`` (or a
rejected one) gives a zero desired velocity. ``kp`` can be changed at runtime (next tick).
"""

from __future__ import annotations

from collections.abc import Sequence

from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PointStamped, PoseStamped, TwistStamped
from nav_msgs.msg import Path
import numpy as np
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from esd_ros.contract.modes import ReferenceMode, RunMode
from esd_ros.contract.topics import (
    BASE_FRAME,
    DESIRED_TWIST,
    EE_POSE,
    MARKERS,
    PLANNER,
    REFERENCE,
    REFERENCE_PATH,
    SCENARIO,
)
from esd_ros.contract.units import NS_PER_S
from esd_ros.core.bounds import MAX_DURATION_S, alpha_limit, check_alpha
from esd_ros.core.defaults import DEFAULT_ALPHA, DEFAULT_SCENARIO, ZERO_VELOCITY
from esd_ros.core.planner import DEFAULT_KP, CutPlanner
from esd_ros.core.scenario import load_scenario
from esd_ros.core.stages import PlannerStage
from esd_ros.core.timebase import seconds
from esd_ros.core.watchdog import InputState, LatestInput
from esd_ros.ros.diagnostics import CountedPublisher, DiagnosticsReporter, worst_level
from esd_ros.ros.guards import GuardedInput, RejectionCounter, check_stamp
from esd_ros.ros.lifecycle import run_node
from esd_ros.ros.messages import (
    InvalidMessageError,
    fill_point,
    fill_twist,
    read_pose_position,
    set_stamp,
    stamp_to_ns,
)
from esd_ros.ros.parameters import (
    MAX_GAIN,
    ParameterGuard,
    declare,
    declare_loop_settings,
    in_range,
    reference_choice,
)
from esd_ros.ros.qos import subscription_qos
from esd_ros.ros.timing import PLANNER_PHASE, FixedRateTimer, realtime_timer
from esd_ros.ros.visualization import (
    DEFAULT_TRAIL_POINTS,
    ScenarioMarkers,
    reference_path_message,
)

DEFAULT_TRAIL_PERIOD_S = 0.1  # s: the tip trail on /markers is updated at 10 Hz, not per tick


class PlannerNode(Node):
    """Reference trajectory of the cut and the desired velocity along it."""

    def __init__(self, *, context: Context | None = None,
                 parameter_overrides: list[Parameter] | None = None) -> None:
        super().__init__(PLANNER, context=context, parameter_overrides=parameter_overrides)
        guard = ParameterGuard(self)
        scenario_name = declare(
            self, 'scenario', DEFAULT_SCENARIO,
            'Scenario file path or bundled name (scenario1..scenario4)', read_only=True,
        )
        loaded = load_scenario(scenario_name)
        guard.validate('kp', in_range(0.0, MAX_GAIN))
        kp = declare(
            self, 'kp', DEFAULT_KP,
            'Position feedback gain of the desired velocity (runtime: next tick)',
            unit='1/s', low=0.0, high=MAX_GAIN,
        )
        self.settings = declare_loop_settings(
            self, guard, phase=PLANNER_PHASE,
            rate_description='Realtime: rate of the desired velocity (default: the plant rate)',
        )
        self.mode = self.settings.mode
        rate_hz = self.settings.rate_hz
        guard.validate('alpha', lambda value: check_alpha(value, rate_hz))
        alpha = declare(
            self, 'alpha', loaded.alpha if loaded.alpha is not None else DEFAULT_ALPHA,
            'CBF gain recorded in the effective scenario (/scenario); the filter has its own',
            unit='1/s', low=1e-6, high=alpha_limit(rate_hz), read_only=True,
        )
        duration = declare(
            self, 'duration', loaded.duration if loaded.duration is not None else 0.0,
            'Run length recorded in /scenario; 0 keeps the default (path time + 2 s)',
            unit='s', low=0.0, high=MAX_DURATION_S, read_only=True,
        )
        trail_period = declare(
            self, 'trail_period', DEFAULT_TRAIL_PERIOD_S,
            'Period of the tip trail updates on /markers', unit='s', low=0.01, high=60.0,
            read_only=True,
        )
        trail_points = declare(
            self, 'trail_points', DEFAULT_TRAIL_POINTS,
            'Tip trail length on /markers (older points are dropped)', low=2, high=100000,
            read_only=True,
        )
        guard.validate('reference', reference_choice)
        reference = declare(
            self, 'reference', '',
            "How the reference moves: 'time' (at the path speed, the default) or 'progress' "
            "(never more than a bounded lead ahead of the tip); '' keeps the scenario's",
            read_only=True,
        )
        self.scenario = loaded.with_overrides(
            alpha=alpha, duration=duration if duration > 0.0 else None,
            reference=ReferenceMode(reference) if reference else None,
        )
        self.stage = PlannerStage(self.scenario, kp=kp)
        guard.apply('kp', self.stage.set_kp)

        self._scenario_pub = CountedPublisher(self, String, SCENARIO)
        self._path_pub = CountedPublisher(self, Path, REFERENCE_PATH)
        self._markers_pub = CountedPublisher(self, MarkerArray, MARKERS)
        self._reference_pub = CountedPublisher(self, PointStamped, REFERENCE)
        self._desired_pub = CountedPublisher(self, TwistStamped, DESIRED_TWIST)
        self._diagnostics = DiagnosticsReporter(self, period_s=self.settings.diagnostics_period_s)
        guard.apply('diagnostics_period', self._diagnostics.set_period)
        self.publishers_by_topic = {
            pub.topic: pub for pub in (self._scenario_pub, self._path_pub, self._markers_pub,
                                       self._reference_pub, self._desired_pub,
                                       self._diagnostics.publisher)
        }
        realtime = self.settings.realtime
        self._pose_input = GuardedInput(
            self, PoseStamped, EE_POSE, self.on_ee_pose,
            subscription_qos(EE_POSE, realtime=realtime),
        )

        self._reference_msg = PointStamped()
        self._reference_msg.header.frame_id = BASE_FRAME
        self._desired_msg = TwistStamped()
        self._desired_msg.header.frame_id = BASE_FRAME
        self._trail_stamp = TimeMsg()
        self._trail_period_ns = round(trail_period * NS_PER_S)
        self._next_trail_ns: int | None = None
        self._pose = LatestInput(EE_POSE)
        self._rejections = RejectionCounter(self)
        self._start_ns: int | None = None
        self._elapsed = 0.0
        self._stale_ticks = 0
        self._markers = ScenarioMarkers(
            self.scenario, self.cut_planner, self.get_clock().now().to_msg(),
            max_trail_points=trail_points,
        )
        self.publish_static()
        self._timer = realtime_timer(self, self.settings, self.on_timer)
        guard.activate()
        unsafe = self.cut_planner.unsafe_marking_points
        self.get_logger().info(
            f'scenario {self.scenario.name!r}: {len(self.cut_planner.marking_points)} marking '
            f'points ({len(unsafe)} unsafe), path {self.cut_planner.path.total_time:.2f} s, '
            f'{self.mode.value}'
        )

    @property
    def timer(self) -> FixedRateTimer | None:
        """:return: the realtime timer (None in lockstep)."""
        return self._timer

    @property
    def cut_planner(self) -> CutPlanner:
        """:return: the planner in effect (a new one, same path, after a kp change)."""
        return self.stage.planner

    def publish_static(self) -> None:
        """Publish the latched topics: effective scenario, reference path and markers."""
        self._scenario_pub.publish(String(data=self.scenario.to_yaml()))
        stamp = self.get_clock().now().to_msg()
        self._path_pub.publish(reference_path_message(self.cut_planner.path.waypoints, stamp))
        self._markers_pub.publish(self._markers.message())

    def on_ee_pose(self, msg: PoseStamped) -> None:
        """Take the tip pose; in lockstep compute this tick's desired velocity at once."""
        stamp_ns = stamp_to_ns(msg.header.stamp)
        lockstep = self.mode is RunMode.LOCKSTEP
        try:
            self._pose_input.check()
            if not lockstep:
                check_stamp(stamp_ns, self.get_clock().now().nanoseconds, EE_POSE)
            position = read_pose_position(msg, EE_POSE, BASE_FRAME)
        except InvalidMessageError as err:
            # A corrupt pose must not become a motion: no motion until a valid one arrives.
            self._rejections.count(err)
            self._pose.reject()
            if lockstep:
                self._publish_desired(stamp_ns, None)
            return
        self._pose.set(position, stamp_ns)
        if self._start_ns is None:
            self._start_ns = stamp_ns
        if lockstep:
            self._publish_desired(stamp_ns, position)
            self._update_trail(stamp_ns, position)
            if self._diagnostics.due(stamp_ns):
                self._report(stamp_ns)

    def on_timer(self, now_ns: int) -> None:
        """
        Realtime: the desired velocity from the latest pose, or zero when it is not fresh.

        :param now_ns: the tick's time on the node clock (ns).
        """
        if self._start_ns is not None:
            state = self._pose.state(now_ns, self.settings.input_timeout_ns)
            if state is InputState.FRESH:
                position = self._pose.value
                self._publish_desired(now_ns, position)
                self._update_trail(now_ns, position)
            else:
                self._stale_ticks += 1
                self._publish_desired(now_ns, None)
        if self._diagnostics.due(now_ns):
            self._report(now_ns)

    def _publish_desired(self, stamp_ns: int, position: np.ndarray | None) -> None:
        if position is None or self._start_ns is None:
            fill_twist(self._desired_msg, stamp_ns, ZERO_VELOCITY)
            self._desired_pub.publish(self._desired_msg)
            return
        self._elapsed = seconds(stamp_ns - self._start_ns)
        reference, desired = self.stage(self._elapsed, position)
        fill_point(self._reference_msg, stamp_ns, reference)
        self._reference_pub.publish(self._reference_msg)
        fill_twist(self._desired_msg, stamp_ns, desired)
        self._desired_pub.publish(self._desired_msg)

    def _update_trail(self, stamp_ns: int, position: np.ndarray) -> None:
        if self._next_trail_ns is not None and stamp_ns < self._next_trail_ns:
            return
        self._next_trail_ns = stamp_ns + self._trail_period_ns
        self._markers.add_trail_point(position.tolist())
        if self._markers.trail_length >= 2:
            set_stamp(self._trail_stamp, stamp_ns)
            self._markers_pub.publish(self._markers.message(self._trail_stamp))

    def _report(self, now_ns: int) -> None:
        level = DiagnosticStatus.OK if self._rejections.total == 0 else DiagnosticStatus.WARN
        message = 'tracking the reference path'
        values: dict[str, object] = {
            'mode': self.mode.value,
            'scenario': self.scenario.name,
            'kp': self.cut_planner.kp,
            'path_time_s': f'{self._elapsed:.3f}',
            'path_total_s': f'{self.cut_planner.path.total_time:.3f}',
            'poses_received': self._pose.received,
            'poses_rejected': self._rejections.total,
            'rejected_inputs': self._rejections.total,
            'foreign_messages': self._pose_input.refused,
            'trail_points': self._markers.trail_length,
        }
        if self._timer is not None:
            pose = self._pose.state(now_ns, self.settings.input_timeout_ns)
            if pose is not InputState.FRESH:
                level = worst_level(level, DiagnosticStatus.WARN)
                message = f'{pose.value} /ee_pose: zero desired velocity'
            values.update(self._timer.monitor.report(now_ns))
            values.update({
                'rate_hz': self.settings.rate_hz,
                'pose': pose.value,
                'pose_age_ms': self._pose.age_ms(now_ns),
                'stale_ticks': self._stale_ticks,
            })
        values.update(self._rejections.counts)
        self._diagnostics.publish(now_ns, level, message, values)

    def final_report(self) -> None:
        """Publish the final /diagnostics report (at the stop, after the node's last message)."""
        self._diagnostics.publish_final(self.get_clock().now().nanoseconds)


def main(args: Sequence[str] | None = None) -> int:
    """Run the planner node (``ros2 run esd_ros planner``)."""
    return run_node(PlannerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

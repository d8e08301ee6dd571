"""
planner node: scenario -> marking points, reference path and the desired tip velocity.

Publishes the effective scenario (/scenario), the reference path and markers once (latched), and
on every /ee_pose the reference point and desired twist with the same stamp, so the rest of the
tick is driven by that event. Time along the path is measured from the first /ee_pose received.
"""

from __future__ import annotations

from collections.abc import Sequence

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PointStamped, PoseStamped, TwistStamped
from nav_msgs.msg import Path
from rclpy.node import Node
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from esd_ros.messages import (
    all_finite,
    fill_point,
    fill_twist,
    pose_position,
    stamp_to_ns,
)
from esd_ros.model.defaults import DEFAULT_ALPHA
from esd_ros.model.planner import DEFAULT_KP, CutPlanner
from esd_ros.model.scenario import load_scenario
from esd_ros.model.timebase import seconds
from esd_ros.nodes.common import (
    DEFAULT_DIAGNOSTICS_PERIOD_S,
    DEFAULT_SCENARIO,
    MAX_GAIN,
    DiagnosticsReporter,
    declare,
    run_node,
)
from esd_ros.topics import (
    BASE_FRAME,
    DESIRED_TWIST,
    EE_POSE,
    MARKERS,
    PLANNER,
    REFERENCE,
    REFERENCE_PATH,
    SCENARIO,
    topic_qos,
)
from esd_ros.visualization import reference_path_message, scenario_markers


class PlannerNode(Node):
    """Reference trajectory of the cut and the desired velocity along it."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__(PLANNER, **kwargs)
        scenario_name = declare(
            self, 'scenario', DEFAULT_SCENARIO,
            'Scenario file path or bundled name (scenario1..scenario4)', read_only=True,
        )
        loaded = load_scenario(scenario_name)
        self._kp = declare(
            self, 'kp', DEFAULT_KP, 'Position feedback gain of the desired velocity',
            unit='1/s', low=0.0, high=MAX_GAIN, read_only=True,
        )
        alpha = declare(
            self, 'alpha', loaded.alpha if loaded.alpha is not None else DEFAULT_ALPHA,
            'CBF gain recorded in the effective scenario (/scenario); the filter has its own',
            unit='1/s', low=1e-6, high=MAX_GAIN, read_only=True,
        )
        duration = declare(
            self, 'duration', loaded.duration if loaded.duration is not None else 0.0,
            'Run length recorded in /scenario; 0 keeps the default (path time + 2 s)',
            unit='s', low=0.0, high=1e6, read_only=True,
        )
        diagnostics_period = declare(
            self, 'diagnostics_period', DEFAULT_DIAGNOSTICS_PERIOD_S,
            'Minimum time between /diagnostics reports', unit='s', low=0.01, high=3600.0,
        )
        self.scenario = loaded.with_overrides(
            alpha=alpha, duration=duration if duration > 0.0 else None
        )
        self.cut_planner = CutPlanner(self.scenario, kp=self._kp)

        self._scenario_pub = self.create_publisher(String, SCENARIO, topic_qos(SCENARIO))
        self._path_pub = self.create_publisher(Path, REFERENCE_PATH, topic_qos(REFERENCE_PATH))
        self._markers_pub = self.create_publisher(MarkerArray, MARKERS, topic_qos(MARKERS))
        self._reference_pub = self.create_publisher(PointStamped, REFERENCE, topic_qos(REFERENCE))
        self._desired_pub = self.create_publisher(
            TwistStamped, DESIRED_TWIST, topic_qos(DESIRED_TWIST)
        )
        self._diagnostics = DiagnosticsReporter(self, period_s=diagnostics_period)
        self.create_subscription(PoseStamped, EE_POSE, self.on_ee_pose, topic_qos(EE_POSE))

        self._reference_msg = PointStamped()
        self._reference_msg.header.frame_id = BASE_FRAME
        self._desired_msg = TwistStamped()
        self._desired_msg.header.frame_id = BASE_FRAME
        self._start_ns: int | None = None
        self._poses_received = 0
        self._poses_rejected = 0
        self.publish_static()
        unsafe = self.cut_planner.unsafe_marking_points
        self.get_logger().info(
            f'scenario {self.scenario.name!r}: {len(self.cut_planner.marking_points)} marking '
            f'points ({len(unsafe)} unsafe), path {self.cut_planner.path.total_time:.2f} s'
        )

    def publish_static(self) -> None:
        """Publish the latched topics: effective scenario, reference path and markers."""
        self._scenario_pub.publish(String(data=self.scenario.to_yaml()))
        stamp = self.get_clock().now().to_msg()
        self._path_pub.publish(reference_path_message(self.cut_planner.path.waypoints, stamp))
        self._markers_pub.publish(scenario_markers(self.scenario, self.cut_planner, stamp))

    def on_ee_pose(self, msg: PoseStamped) -> None:
        """Compute the desired velocity for this tick's tip pose."""
        stamp_ns = stamp_to_ns(msg.header.stamp)
        self._poses_received += 1
        position = pose_position(msg)
        if not all_finite(position):
            # A corrupt pose must not become a motion: ask for no motion this tick.
            self._poses_rejected += 1
            self.get_logger().error(f'/ee_pose with non-finite position {list(position)}')
            fill_twist(self._desired_msg, stamp_ns, (0.0, 0.0, 0.0))
            self._desired_pub.publish(self._desired_msg)
            return
        if self._start_ns is None:
            self._start_ns = stamp_ns
        elapsed = seconds(stamp_ns - self._start_ns)
        reference, _, desired = self.cut_planner.desired_velocity(elapsed, position)
        fill_point(self._reference_msg, stamp_ns, reference)
        self._reference_pub.publish(self._reference_msg)
        fill_twist(self._desired_msg, stamp_ns, desired)
        self._desired_pub.publish(self._desired_msg)
        if self._diagnostics.due(stamp_ns):
            self._report(stamp_ns, elapsed)

    def _report(self, stamp_ns: int, elapsed: float) -> None:
        level = DiagnosticStatus.OK if self._poses_rejected == 0 else DiagnosticStatus.WARN
        self._diagnostics.publish(
            stamp_ns,
            level,
            'tracking the reference path',
            {
                'scenario': self.scenario.name,
                'path_time_s': f'{elapsed:.3f}',
                'path_total_s': f'{self.cut_planner.path.total_time:.3f}',
                'poses_received': self._poses_received,
                'poses_rejected': self._poses_rejected,
            },
        )


def main(args: Sequence[str] | None = None) -> int:
    """Run the planner node (``ros2 run esd_ros planner``)."""
    return run_node(PlannerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

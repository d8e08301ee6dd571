"""
endoscope_plant node: the simulated 3-DOF endoscope, M q'' + C q' + g = tau, at a fixed rate.

lockstep: publishes /clock, /joint_states, /ee_twist and /ee_pose for tick k, then steps to k+1
only when the /joint_command of tick k has arrived, so the graph runs as fast as it can and two
runs give the same messages. realtime: a wall-clock timer steps with the latest command.
"""

from __future__ import annotations

from collections.abc import Sequence

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped, TwistStamped
import numpy as np
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from esd_ros.messages import all_finite, fill_pose, fill_twist, set_stamp
from esd_ros.model.defaults import DEFAULT_RATE_HZ
from esd_ros.model.planner import CutPlanner
from esd_ros.model.plant import EndoscopePlant
from esd_ros.model.robot import JOINT_NAMES
from esd_ros.model.scenario import load_scenario
from esd_ros.model.timebase import NANOSECONDS_PER_SECOND, period_ns, tick_count
from esd_ros.nodes.common import (
    DEFAULT_DIAGNOSTICS_PERIOD_S,
    DEFAULT_SCENARIO,
    DiagnosticsReporter,
    RunMode,
    declare,
    run_node,
)
from esd_ros.topics import (
    BASE_FRAME,
    CLOCK,
    EE_POSE,
    EE_TWIST,
    ENDOSCOPE_PLANT,
    JOINT_COMMAND,
    JOINT_STATES,
    topic_qos,
)

AUTOSTART_POLL_S = 0.05  # s, wall time between checks that the graph is connected
ZERO_EFFORT = np.zeros(len(JOINT_NAMES))


class EndoscopePlantNode(Node):
    """Simulated endoscope dynamics, publishing its state every tick."""

    def __init__(self, **kwargs: object) -> None:
        super().__init__(ENDOSCOPE_PLANT, **kwargs)
        scenario_name = declare(
            self, 'scenario', DEFAULT_SCENARIO,
            'Scenario file path or bundled name; the tip starts at its `start`', read_only=True,
        )
        self.mode = RunMode.parse(declare(
            self, 'mode', RunMode.REALTIME.value,
            'lockstep (simulated time, steps on each command) or realtime (wall-clock timer)',
            read_only=True,
        ))
        rate_hz = declare(
            self, 'rate_hz', DEFAULT_RATE_HZ, 'Plant integration and publication rate',
            unit='Hz', low=1.0, high=100000.0, read_only=True,
        )
        duration = declare(
            self, 'duration', 0.0,
            'Lockstep run length; 0 = the scenario duration (default: path time + 2 s)',
            unit='s', low=0.0, high=1e6, read_only=True,
        )
        self.autostart = declare(
            self, 'autostart', True,
            'Lockstep: start ticking once /ee_pose has subscribers and /joint_command a '
            'publisher', read_only=True,
        )
        diagnostics_period = declare(
            self, 'diagnostics_period', DEFAULT_DIAGNOSTICS_PERIOD_S,
            'Minimum time between /diagnostics reports', unit='s', low=0.01, high=3600.0,
        )
        scenario = load_scenario(scenario_name)
        self.period_ns = period_ns(rate_hz)
        run_s = duration if duration > 0.0 else CutPlanner(scenario).duration
        self.final_tick = tick_count(run_s, self.period_ns)
        self.plant = EndoscopePlant.at_tip_position(scenario.start, self.period_ns)

        self._clock_pub = self.create_publisher(Clock, CLOCK, topic_qos(CLOCK))
        self._joint_pub = self.create_publisher(JointState, JOINT_STATES, topic_qos(JOINT_STATES))
        self._twist_pub = self.create_publisher(TwistStamped, EE_TWIST, topic_qos(EE_TWIST))
        self._pose_pub = self.create_publisher(PoseStamped, EE_POSE, topic_qos(EE_POSE))
        self._diagnostics = DiagnosticsReporter(self, period_s=diagnostics_period)
        self.create_subscription(
            Float64MultiArray, JOINT_COMMAND, self.on_joint_command, topic_qos(JOINT_COMMAND)
        )

        self._clock_msg = Clock()
        self._joint_msg = JointState()
        self._joint_msg.name = list(JOINT_NAMES)
        self._twist_msg = TwistStamped()
        self._twist_msg.header.frame_id = BASE_FRAME
        self._pose_msg = PoseStamped()
        self._pose_msg.header.frame_id = BASE_FRAME
        self._command = ZERO_EFFORT.copy()
        self._rejected_commands = 0
        self.started = False
        self.finished = False
        self._startup_timer = None
        if self.mode is RunMode.LOCKSTEP:
            if self.autostart:
                self._startup_timer = self.create_timer(AUTOSTART_POLL_S, self.on_startup_poll)
        else:
            self._step_timer = self.create_timer(
                self.period_ns / NANOSECONDS_PER_SECOND, self.on_step_timer
            )
            self.started = True
        self.get_logger().info(
            f'{self.mode.value} at {rate_hz:g} Hz from tip {list(scenario.start)}'
            + (f', {self.final_tick} ticks' if self.mode is RunMode.LOCKSTEP else '')
        )

    @property
    def tick(self) -> int:
        """:return: index of the state last published (0 is the initial state)."""
        return self.plant.tick

    def graph_connected(self) -> bool:
        """:return: whether the loop is closed: someone reads the state and sends commands."""
        return (
            self._pose_pub.get_subscription_count() > 0
            and self._joint_pub.get_subscription_count() > 0
            and self.count_publishers(JOINT_COMMAND) > 0
        )

    def on_startup_poll(self) -> None:
        """Lockstep autostart: begin once the control loop is connected."""
        if self.graph_connected():
            self.destroy_timer(self._startup_timer)
            self._startup_timer = None
            self.start()

    def start(self) -> None:
        """Lockstep: publish the initial state (tick 0), which drives the whole graph."""
        if self.started:
            return
        self.started = True
        self._publish_state()

    def on_joint_command(self, msg: Float64MultiArray) -> None:
        """Take the effort command; in lockstep it is this tick's, so step and publish."""
        effort = np.asarray(msg.data, dtype=float)
        if effort.shape != (len(JOINT_NAMES),) or not all_finite(effort):
            # A corrupt command is never applied: the joints get zero effort instead.
            self._rejected_commands += 1
            self.get_logger().error(
                f'/joint_command must be {len(JOINT_NAMES)} finite efforts '
                f'({", ".join(JOINT_NAMES)}), got {list(msg.data)}',
                throttle_duration_sec=1.0,
            )
            effort = ZERO_EFFORT
        self._command = effort
        if self.mode is not RunMode.LOCKSTEP or not self.started or self.finished:
            return
        if self.plant.tick >= self.final_tick:
            self.finished = True  # the final tick's command has been received: nothing is lost
            return
        self.plant.step(self._command)
        self._publish_state()

    def on_step_timer(self) -> None:
        """Realtime: step with the latest command (zero-order hold) and publish."""
        self.plant.step(self._command)
        self._publish_state()

    def _publish_state(self) -> None:
        stamp_ns = self.plant.time_ns
        if self.mode is RunMode.LOCKSTEP:
            set_stamp(self._clock_msg.clock, stamp_ns)
            self._clock_pub.publish(self._clock_msg)
        else:
            stamp_ns = self.get_clock().now().nanoseconds
        state = self.plant.state
        set_stamp(self._joint_msg.header.stamp, stamp_ns)
        self._joint_msg.position = state.joint_positions
        self._joint_msg.velocity = state.joint_velocities
        self._joint_msg.effort = state.applied_effort
        self._joint_pub.publish(self._joint_msg)
        fill_twist(self._twist_msg, stamp_ns, state.tip_velocity, state.tip_angular_velocity)
        self._twist_pub.publish(self._twist_msg)
        fill_pose(self._pose_msg, stamp_ns, state.tip_position, state.tip_quaternion)
        self._pose_pub.publish(self._pose_msg)
        if self._diagnostics.due(stamp_ns):
            level = DiagnosticStatus.OK if self._rejected_commands == 0 else DiagnosticStatus.WARN
            self._diagnostics.publish(
                stamp_ns, level, f'tick {self.plant.tick}',
                {'tick': self.plant.tick, 'final_tick': self.final_tick,
                 'rejected_commands': self._rejected_commands},
            )


def main(args: Sequence[str] | None = None) -> int:
    """Run the endoscope_plant node (``ros2 run esd_ros endoscope_plant``)."""
    return run_node(EndoscopePlantNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

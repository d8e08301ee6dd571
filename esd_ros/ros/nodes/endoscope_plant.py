"""
endoscope_plant node: the simulated 3-DOF endoscope, M q'' + C q' + g = tau, at a fixed rate.

lockstep: publishes /clock, /joint_states, /ee_twist and /ee_pose for tick k, then steps to k+1
only when the /joint_command of tick k has arrived, so the graph runs as fast as it can and two
runs give the same messages. With ``autostart`` it begins once every contract subscription is
matched (and, with ``wait_for_recorder``, a recorder listens), so nothing of tick 0 is lost; in
realtime too, unless ``wait_for_graph`` is false (then at once).

realtime: a timer of the node clock at ``rate_hz`` on the clock's grid (phase 0 of the period).
Each tick integrates every period that has elapsed on the clock since the previous one (normally
one; after a stall of the process up to MAX_CATCHUP_S of them, each published: the physics
never falls behind the clock and every state reaches the bag). State stamps are the physics
times, on the clock's grid. A command acts from the first step after it arrived for at most
``command_hold`` (two periods): a damping effort held for many periods would overshoot (the
velocity loop converges at 130-455 1/s).

Like a robot's drive, the plant has its own fail-safe: whenever it holds no fresh, valid command
from velocity_controller (none yet, older than ``input_timeout`` by its receive time on the node
clock, malformed, or sent while another publisher is matched on /joint_command), it brakes with
:class:`esd_ros.core.brake.JointBrake` (joint damping at the default controller gains, scaled
to be stable at ``rate_hz``): the joint velocities decay at 127-455 1/s, so a tip at 2 mm/s
stops within ~16 um after the brake acts. Between a command's hold and its timeout the joints
coast (a late command, not a missing one); the stopping bound of docs/safety.md counts that
window. Zero effort is never the answer to a fault. The joints' effort, velocity and position
limits are enforced in every step (esd_ros/core/limits.py): the actuator saturates, the
velocity is clipped, the hard stops stop.
"""

from __future__ import annotations

import collections
from collections.abc import Sequence

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseStamped, TwistStamped
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.subscription import Subscription
from rclpy.timer import Timer
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, UInt64

from esd_ros.contract.modes import ReferenceMode, RunMode
from esd_ros.contract.registry import (
    ANY_NODE,
    NODE_NAMES,
    expected_endpoints,
    missing_links,
)
from esd_ros.contract.topics import (
    BASE_FRAME,
    CLOCK,
    EE_POSE,
    EE_TWIST,
    ENDOSCOPE_PLANT,
    JOINT_COMMAND,
    JOINT_STATES,
    PUBLISHER_HISTORY_DEPTH,
    RECORDER,
    RECORDER_CREDIT,
    TOPICS,
    Cadence,
    node_topic,
)
from esd_ros.contract.units import NS_PER_S
from esd_ros.core.backpressure import TickGate
from esd_ros.core.bounds import MAX_DURATION_S
from esd_ros.core.brake import JointBrake
from esd_ros.core.defaults import DEFAULT_SCENARIO
from esd_ros.core.disturbance import disturbance_bound, parse_disturbance
from esd_ros.core.limits import JointLimitedRobot, saturate_effort
from esd_ros.core.planner import CutPlanner
from esd_ros.core.robot import JOINT_NAMES
from esd_ros.core.scenario import load_scenario
from esd_ros.core.stages import PlantStage
from esd_ros.core.timebase import tick_count
from esd_ros.core.watchdog import InputState, LatestInput
from esd_ros.ros.diagnostics import CountedPublisher, DiagnosticsReporter, worst_level
from esd_ros.ros.discovery import graph_endpoints
from esd_ros.ros.guards import GuardedInput, RejectionCounter
from esd_ros.ros.lifecycle import run_node
from esd_ros.ros.messages import (
    InvalidMessageError,
    fill_pose,
    fill_twist,
    read_effort_command,
    set_stamp,
)
from esd_ros.ros.parameters import (
    ParameterGuard,
    declare,
    declare_loop_settings,
    in_range,
    reference_choice,
)
from esd_ros.ros.qos import subscription_qos, topic_qos
from esd_ros.ros.timing import PLANT_PHASE, FixedRateTimer
from esd_ros.ros.tracing import open_command_trace

AUTOSTART_POLL_S = 0.05  # s, steady time between checks that the graph is connected
AUTOSTART_LOG_PERIOD_S = 2.0  # s between "waiting for" logs
AUTOSTART_SETTLE_S = 0.5  # s the loop must stay connected before the autostart
# Realtime: the most elapsed periods one tick integrates after a stall (beyond it the physics
# skips time, counted as dropped periods): bounds the burst the rest of the graph must absorb.
MAX_CATCHUP_S = 0.1
# Realtime: a command acts for at most this many periods after it arrived (the controller's
# next command is due after one): 2 ms at 1 kHz. The upper bound keeps an old command from
# acting longer than the watchdog would let it (docs/safety.md counts the hold in its bound).
COMMAND_HOLD_PERIODS = 2
DEFAULT_COMMAND_HOLD_S = 0.002   # at the default 1 kHz
MIN_COMMAND_HOLD_S = 1e-4
MAX_COMMAND_HOLD_S = 0.05
COAST_EFFORT = (0.0, 0.0, 0.0)
# Commands kept with their receive times: enough to find the one in force at the start of each
# step of a catch-up burst after a short stall.
COMMAND_HISTORY = 16   # between a command's hold and its timeout: late, not missing


class EndoscopePlantNode(Node):
    """Simulated endoscope dynamics, publishing its state every tick."""

    def __init__(self, *, context: Context | None = None,
                 parameter_overrides: list[Parameter] | None = None) -> None:
        super().__init__(ENDOSCOPE_PLANT, context=context,
                         parameter_overrides=parameter_overrides)
        guard = ParameterGuard(self)
        scenario_name = declare(
            self, 'scenario', DEFAULT_SCENARIO,
            'Scenario file path or bundled name; the tip starts at its `start`', read_only=True,
        )
        self.settings = declare_loop_settings(
            self, guard, phase=PLANT_PHASE,
            rate_description='Plant integration and publication rate',
            autostart_description='Start once every contract subscription is matched (realtime '
            'with wait_for_graph false: at once); false: the in-process graph starts it',
        )
        self.mode = self.settings.mode
        duration = declare(
            self, 'duration', 0.0,
            'Run length; 0 = lockstep: the scenario duration (default: path time + 2 s), '
            'realtime: until stopped', unit='s', low=0.0, high=MAX_DURATION_S, read_only=True,
        )
        guard.validate('command_hold', in_range(MIN_COMMAND_HOLD_S, MAX_COMMAND_HOLD_S))
        default_hold = min(COMMAND_HOLD_PERIODS / self.settings.rate_hz,
                           self.settings.input_timeout_ns / NS_PER_S,
                           MAX_COMMAND_HOLD_S)
        command_hold = declare(
            self, 'command_hold', max(MIN_COMMAND_HOLD_S, default_hold),
            'Realtime: longest a command acts after it arrived (default: two periods); then '
            'the joints coast until it is input_timeout old, then the plant brakes', unit='s',
            low=MIN_COMMAND_HOLD_S, high=MAX_COMMAND_HOLD_S, read_only=True,
        )
        self._hold_ns = round(command_hold * NS_PER_S)
        self._wait_for_recorder = declare(
            self, 'wait_for_recorder', False,
            'autostart: also wait until a recorder subscribes to every per-tick topic',
            read_only=True,
        )
        wait_for_graph = declare(
            self, 'wait_for_graph', True,
            'realtime autostart: start once the control loop is connected, so the bag and the '
            'planner see the first state (false: at once; lockstep always waits)',
            read_only=True,
        )
        disturbance_spec = declare(
            self, 'disturbance', '',
            'Disturbance SPEC (esd_ros/core/disturbance.py): external torque, sensor noise, '
            'Bouc-Wen hysteresis, command delay; empty = the nominal plant', read_only=True,
        )
        self.disturbance = parse_disturbance(disturbance_spec)
        guard.validate('reference', reference_choice)
        reference = declare(
            self, 'reference', '',
            "How the planner's reference moves ('time' or 'progress'; '' keeps the "
            "scenario's): a progress run's default length is longer", read_only=True,
        )
        scenario = load_scenario(scenario_name).with_overrides(
            reference=ReferenceMode(reference) if reference else None)
        self.period_ns = self.settings.period_ns
        if duration > 0.0:
            self.final_tick: int | None = tick_count(duration, self.period_ns)
        elif self.mode is RunMode.LOCKSTEP:
            self.final_tick = tick_count(CutPlanner(scenario).duration, self.period_ns)
        else:
            self.final_tick = None
        self._robot = JointLimitedRobot()
        self._limits = self._robot.limits
        self.stage = PlantStage.at_start(scenario, self.period_ns, self.disturbance,
                                         self._robot)
        self.plant = self.stage.plant

        self._max_catchup = max(1, round(MAX_CATCHUP_S * NS_PER_S
                                         / self.period_ns))
        # A catch-up burst publishes up to MAX_CATCHUP_S of states at once: the writers keep
        # them all until a recorder in another process has them (reliable, keep-last).
        burst = max(PUBLISHER_HISTORY_DEPTH, self._max_catchup + 1)
        # /clock only in lockstep: a realtime graph runs on wall time, and an advertised /clock
        # with no messages would make tools (ros2 bag, Foxglove) wait for sim time.
        self._clock_pub = (CountedPublisher(self, ClockMsg, CLOCK)
                           if self.mode is RunMode.LOCKSTEP else None)
        self._joint_pub = CountedPublisher(self, JointState, JOINT_STATES, depth=burst)
        self._twist_pub = CountedPublisher(self, TwistStamped, EE_TWIST, depth=burst)
        self._pose_pub = CountedPublisher(self, PoseStamped, EE_POSE, depth=burst)
        self._diagnostics = DiagnosticsReporter(self, period_s=self.settings.diagnostics_period_s)
        guard.apply('diagnostics_period', self._diagnostics.set_period)
        self.publishers_by_topic = {
            pub.topic: pub for pub in (self._clock_pub, self._joint_pub, self._twist_pub,
                                       self._pose_pub, self._diagnostics.publisher)
            if pub is not None
        }
        self._command_input = GuardedInput(
            self, Float64MultiArray, JOINT_COMMAND, self.on_joint_command,
            subscription_qos(JOINT_COMMAND, realtime=self.settings.realtime),
        )
        # Lockstep with a recorder in another process: publish a tick only within its grant.
        self._recorder_gate: TickGate | None = None
        self._credit_subscription: Subscription | None = None
        self._deferred_tick = False
        if self.mode is RunMode.LOCKSTEP and self._wait_for_recorder:
            # Grants arrive from the moment the recorder matches (latched), before the start.
            self._recorder_gate = TickGate()
            self._credit_subscription = self.create_subscription(
                UInt64, node_topic(RECORDER_CREDIT), self.on_recorder_credit,
                topic_qos(RECORDER_CREDIT))
        per_tick = [name for name, spec in TOPICS.items() if spec.cadence is Cadence.PER_TICK]
        self._expected_links = expected_endpoints(
            [name for name in NODE_NAMES if name != RECORDER],
            recorded=per_tick if self._wait_for_recorder else (), recorder=ANY_NODE,
            sim_clock=self.mode is RunMode.LOCKSTEP,
        )
        self.brake = JointBrake.for_rate(self.settings.rate_hz, self._limits)

        self._clock_msg = ClockMsg()
        self._joint_msg = JointState()
        self._joint_msg.name = list(JOINT_NAMES)
        self._twist_msg = TwistStamped()
        self._twist_msg.header.frame_id = BASE_FRAME
        self._pose_msg = PoseStamped()
        self._pose_msg.header.frame_id = BASE_FRAME
        self._command = LatestInput(JOINT_COMMAND)
        self._trace = open_command_trace(self)
        # Newest first: (receive time, saturated effort or None for a rejected command).
        self._received: collections.deque[tuple[int, np.ndarray | None]] = collections.deque(
            maxlen=COMMAND_HISTORY)
        self._rejections = RejectionCounter(self)
        self._brake_steps = 0
        self._coast_steps = 0
        self._saturated_commands = 0
        self.started = False
        self.finished = False
        # realtime: physics time = self._start_ns + tick * period on the node clock
        self._start_ns = 0
        self._initial_published = False
        self._dropped_periods = 0
        self._startup_timer: Timer | None = None
        self._connected_polls = 0
        self._step_timer: FixedRateTimer | None = None
        guard.activate()
        if self.mode is RunMode.REALTIME:
            self._step_timer = FixedRateTimer(
                self, self.period_ns, self.settings.phase, self.on_step_timer
            )
        if self.settings.autostart:
            if self.mode is RunMode.REALTIME and not wait_for_graph:
                self.start()
            else:
                # Steady time: with use_sim_time the node clock is the /clock this node
                # publishes, which stands still until it starts.
                self._startup_timer = self.create_timer(
                    AUTOSTART_POLL_S, self.on_startup_poll,
                    clock=Clock(clock_type=ClockType.STEADY_TIME),
                )
        self.get_logger().info(
            f'{self.mode.value} at {self.settings.rate_hz:g} Hz from tip {list(scenario.start)}'
            + (f', {self.final_tick} ticks' if self.final_tick is not None else '')
        )

    @property
    def tick(self) -> int:
        """:return: index of the state last published (0 is the initial state)."""
        return self.plant.tick

    @property
    def dropped_periods(self) -> int:
        """:return: realtime periods skipped after stalls longer than MAX_CATCHUP_S."""
        return self._dropped_periods

    @property
    def timer(self) -> FixedRateTimer | None:
        """:return: the realtime timer (None in lockstep)."""
        return self._step_timer

    def _realtime_timer(self) -> FixedRateTimer:
        if self._step_timer is None:
            raise RuntimeError(f'{ENDOSCOPE_PLANT}: no realtime timer in {self.mode.value}')
        return self._step_timer

    def missing_connections(self) -> list[str]:
        """
        List what the autostart still waits for.

        :return: one line per missing endpoint of the registry's graph (every contract node but
            the recorder; with ``wait_for_recorder``, a recorder of any name on every per-tick
            topic); for this node's own publishers the subscriptions must be matched, not only
            known.
        """
        expected = self._expected_links
        seen = graph_endpoints(self, expected)
        matched = {topic: publisher.get_subscription_count()
                   for topic, publisher in self.publishers_by_topic.items() if topic in expected}
        return [str(link) for link in missing_links(expected, seen, matched)]

    def graph_connected(self) -> bool:
        """:return: whether the control loop is closed (autostart)."""
        return not self.missing_connections()

    def on_startup_poll(self) -> None:
        """Autostart: begin once the control loop has been connected for the settle time."""
        if self.started:
            return  # an event of the cancelled poll timer still in the queue
        missing = self.missing_connections()
        if missing:
            self._connected_polls = 0
            self.get_logger().info(f'{self.mode.value}: waiting for {", ".join(missing)}',
                                   throttle_duration_sec=AUTOSTART_LOG_PERIOD_S)
            return
        # Another node's writer matches its readers shortly after they are discovered: give
        # the matching time, so that nothing of the first ticks is lost.
        self._connected_polls += 1
        if self._connected_polls * AUTOSTART_POLL_S >= AUTOSTART_SETTLE_S:
            # Cancelled, not destroyed, from inside its own callback: the EventsExecutor may
            # still dispatch an event of it, and one of a destroyed timer crashed the process
            # ("Unable to convert call argument '0'", seen once in CI). The node destroys it.
            if self._startup_timer is not None:
                self._startup_timer.cancel()
            self.start()

    def start(self) -> None:
        """Start: lockstep publishes tick 0 (which drives the graph), realtime starts the timer."""
        if self.started:
            return
        self.started = True
        if self._step_timer is None:  # lockstep
            if (self._credit_subscription is None
                    or self._credit_subscription.get_publisher_count() == 0):
                self._recorder_gate = None   # no recorder that grants: run ungated
            self._publish_within_grant()
        else:
            self._step_timer.start()

    def stop(self) -> None:
        """Realtime: stop stepping (the state stays where it is); lockstep: nothing to stop."""
        if self._step_timer is not None:
            self._step_timer.stop()

    def on_joint_command(self, msg: Float64MultiArray) -> None:
        """Take the effort command; in lockstep it is this tick's, so step and publish."""
        if self._trace is not None:
            self._trace.received(msg.data, self.get_clock().now().nanoseconds)
        lockstep = self.mode is RunMode.LOCKSTEP
        try:
            self._command_input.check()
            effort = read_effort_command(msg, self._limits.effort, JOINT_COMMAND)
        except InvalidMessageError as err:
            # A corrupt or foreign command is never applied: the plant brakes instead.
            self._rejections.count(err)
            self._command.reject()
        else:
            self._command.set(effort, 0 if lockstep else self.get_clock().now().nanoseconds)
        if not lockstep:
            # The latest commands (None: a rejected one) with their receive times.
            value = self._command.value
            received = (self.get_clock().now().nanoseconds if value is None
                        else self._command.stamp_ns)
            held = None if value is None else self._saturated(value)
            self._received.appendleft((received, held))
            return
        if not self.started or self.finished:
            return
        if self.final_tick is None or self.plant.tick >= self.final_tick:  # (never None here)
            self.finished = True  # the final tick's command has been received: nothing is lost
            return
        command = self._command.value
        self.stage(self._brake_effort() if command is None else self._saturated(command))
        self._publish_within_grant()

    def on_recorder_credit(self, msg: UInt64) -> None:
        """Lockstep: take the recorder's grant; publish a tick that was waiting for it."""
        if self._recorder_gate is None:
            return
        self._recorder_gate.grant(int(msg.data))
        if (self.started and self._deferred_tick
                and self._recorder_gate.allows(self.plant.tick)):
            self._deferred_tick = False
            self._publish_state(self.plant.time_ns)

    def _publish_within_grant(self) -> None:
        """Lockstep: publish the current tick's state now, or once the recorder allows it."""
        gate = self._recorder_gate
        if gate is None or gate.allows(self.plant.tick):
            self._publish_state(self.plant.time_ns)
            return
        gate.waits += 1
        self._deferred_tick = True

    def _effort_at(self, step_ns: int) -> np.ndarray | tuple[float, float, float] | None:
        """
        Pick the effort of the step that starts at a time (zero-order hold with a limit).

        A command acts from the first step that starts after it arrived, for at most
        ``command_hold``: holding a damping effort for many periods would overshoot (the
        velocity loop converges at 130-455 1/s). Past the hold, while the command is not yet
        ``input_timeout`` old, the joints coast (the next command is late, not missing: a
        loaded machine delays ticks by milliseconds); from then on, the plant brakes.

        :param step_ns: the step's start on the node clock (ns).
        :return: the saturated effort, zero effort to coast, or None when the plant must brake.
        """
        if not self._received:
            return None
        # The newest command that arrived before the step started; when every command held
        # arrived during it (a catch-up after a stall of this process), the oldest of them, the
        # freshest word on this step, a fraction of a period early.
        received_ns, effort = next(
            (entry for entry in self._received if entry[0] <= step_ns),
            (step_ns, self._received[-1][1]))
        age_ns = step_ns - received_ns
        if effort is None or age_ns > self.settings.input_timeout_ns:
            return None
        if age_ns > self._hold_ns:
            self._coast_steps += 1
            return COAST_EFFORT
        return effort

    def _saturated(self, command: np.ndarray) -> np.ndarray:
        effort, saturated = saturate_effort(command, self._limits)
        if saturated:
            self._saturated_commands += 1
        return effort

    def on_step_timer(self, now_ns: int) -> None:
        """
        Realtime: integrate the periods elapsed on the clock with the held command, publish each.

        :param now_ns: the tick's time on the node clock (ns).
        """
        if not self._initial_published:
            # The first tick publishes the initial state; physics time starts here, on the grid.
            self._initial_published = True
            offset_ns = self._realtime_timer().offset_ns
            self._start_ns = now_ns - (now_ns - offset_ns) % self.period_ns
            self._publish_state(self._start_ns)
            return
        due = (now_ns - self._start_ns) // self.period_ns - self.plant.tick
        if due <= 0:
            return
        if due > self._max_catchup:
            self._dropped_periods += due - self._max_catchup
            self._start_ns += (due - self._max_catchup) * self.period_ns
            due = self._max_catchup
        fresh = self._command.state(now_ns, self.settings.input_timeout_ns) is InputState.FRESH
        for _ in range(due):
            step_ns = self._start_ns + self.plant.tick * self.period_ns
            effort = self._effort_at(step_ns) if fresh else None
            self.stage(self._brake_effort() if effort is None else effort)
            self._publish_state(step_ns + self.period_ns)
            if self.final_tick is not None and self.plant.tick >= self.final_tick:
                self.finished = True
                self.stop()
                break
        if self._diagnostics.due(now_ns):
            self._report(now_ns)

    def _brake_effort(self) -> tuple[float, float, float]:
        """:return: the brake's effort for the next step (no command to apply)."""
        self._brake_steps += 1
        return self.brake.effort(self.plant.true_joint_velocities)

    def close(self) -> None:
        """Close the latency trace, if any (idempotent)."""
        if self._trace is not None:
            self._trace.close()

    def _publish_state(self, stamp_ns: int) -> None:
        if self._clock_pub is not None:
            set_stamp(self._clock_msg.clock, stamp_ns)
            self._clock_pub.publish(self._clock_msg)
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
        if self.mode is RunMode.LOCKSTEP and self._diagnostics.due(stamp_ns):
            self._report(stamp_ns)

    def _report(self, now_ns: int) -> None:
        warn = (self._rejections.total or self._robot.limit_events or self._dropped_periods
                or self._saturated_commands)
        level = DiagnosticStatus.WARN if warn else DiagnosticStatus.OK
        values: dict[str, object] = {
            'mode': self.mode.value,
            'rate_hz': self.settings.rate_hz,
            'tick': self.plant.tick,
            'final_tick': self.final_tick if self.final_tick is not None else '-',
            'commands_received': self._command.received,
            'rejected_commands': self._rejections.total,
            'brake_ticks': self._brake_steps,
            'coast_ticks': self._coast_steps,
            'foreign_messages': self._command_input.refused,
            'saturated_commands': self._saturated_commands,
            'limit_events': self._robot.limit_events,
            # Lockstep: ticks that waited for a slower recorder (back-pressure, not a fault).
            'recorder_waits': self._recorder_gate.waits if self._recorder_gate else 0,
            # Recorded with the bag, so offline verification knows the disturbance bound.
            'disturbance': self.disturbance.to_spec(),
            'disturbance_torque_bound': disturbance_bound(self.disturbance),
        }
        message = f'tick {self.plant.tick}'
        if self.mode is RunMode.REALTIME:
            command = self._command.state(now_ns, self.settings.input_timeout_ns)
            if command is not InputState.FRESH and self.plant.tick > 0:
                level = worst_level(level, DiagnosticStatus.ERROR)
                message = f'{command.value} /joint_command: braking'
            values.update(self._realtime_timer().monitor.report(now_ns))
            values.update({
                'physics_rate_hz': self.settings.rate_hz,
                'dropped_periods': self._dropped_periods,
                'command': command.value,
                'command_age_ms': self._command.age_ms(now_ns),
                'command_hold_s': self._hold_ns / NS_PER_S,
                'input_timeout_s': self.settings.input_timeout_ns / NS_PER_S,
            })
        values.update(self._rejections.counts)
        self._diagnostics.publish(now_ns, level, message, values)

    def final_report(self) -> None:
        """Publish the final /diagnostics report (at the stop, after the node's last message)."""
        # Lockstep reports carry the physics time, realtime ones the node clock.
        now_ns = (self.plant.time_ns if self.mode is RunMode.LOCKSTEP
                  else self.get_clock().now().nanoseconds)
        self._diagnostics.publish_final(now_ns)


def main(args: Sequence[str] | None = None) -> int:
    """Run the endoscope_plant node (``ros2 run esd_ros endoscope_plant``)."""
    return run_node(EndoscopePlantNode, args)


if __name__ == '__main__':
    raise SystemExit(main())

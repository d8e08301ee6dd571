"""
Fail safe means stopped: the pure watchdog and brake decisions, the gain bounds, and the nodes.

The first half needs no rclpy (esd_ros.core.watchdog, .brake, .bounds); the second runs nodes:
parameter attacks refused with a reason (the node keeps running), a foreign publisher on each
command and state topic held off while the graph keeps h >= 0.
"""

from __future__ import annotations

import math
import time

from geometry_msgs.msg import PoseStamped, TwistStamped
import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from esd_ros.core.bounds import (
    ALPHA_LOOP_FRACTION,
    MAX_DIAGNOSTICS_PERIOD_S,
    alpha_limit,
    check_alpha,
    check_gains,
    loop_rate_floor,
    stable_gains,
    velocity_loop_rates,
)
from esd_ros.core.brake import JointBrake, stopping_distance
from esd_ros.core.controller import DEFAULT_KD
from esd_ros.core.robot import JointLimits
from esd_ros.core.watchdog import (
    MAX_FUTURE_SKEW_NS,
    InputState,
    LatestInput,
    PublisherGate,
    PublisherIdentity,
    future_stamp_reason,
)

OURS = PublisherIdentity('safety_filter', '/')
STRANGER = PublisherIdentity('intruder', '/')


class FakeGraph:
    """The two graph queries a PublisherGate makes, with a call count for the costly one."""

    def __init__(self, *publishers: PublisherIdentity) -> None:
        self.publishers = list(publishers)
        self.queries = 0
        self.known = True   # False: matched, but not yet in the graph cache

    def count(self) -> int:
        return len(self.publishers)

    def identities(self) -> list[PublisherIdentity]:
        self.queries += 1
        return list(self.publishers) if self.known else []


def _gate(graph: FakeGraph) -> PublisherGate:
    return PublisherGate('/safe_twist', OURS, graph.count, graph.identities)


def test_gate_accepts_the_registry_publisher_and_looks_it_up_once() -> None:
    graph = FakeGraph(OURS)
    gate = _gate(graph)
    assert all(gate.reason() is None for _ in range(100))
    assert graph.queries == 1 and gate.refused == 0


def test_gate_refuses_everything_while_a_second_publisher_is_matched() -> None:
    graph = FakeGraph(OURS)
    gate = _gate(graph)
    assert gate.reason() is None
    graph.publishers.append(STRANGER)
    reason = gate.reason()
    assert reason is not None and '2 publishers' in reason and '/intruder' in reason
    assert gate.reason() is not None and gate.refused == 2
    graph.publishers.remove(STRANGER)
    assert gate.reason() is None


@pytest.mark.parametrize('publishers', [
    (STRANGER,), (PublisherIdentity('safety_filter', '/arm2'),), ()])
def test_gate_refuses_a_lone_stranger_a_wrong_namespace_and_no_publisher(publishers) -> None:
    gate = _gate(FakeGraph(*publishers))
    assert gate.reason() is not None


def test_gate_opens_once_the_graph_knows_the_lone_sender_is_ours() -> None:
    """A writer matched before the graph cache names it is refused, then accepted."""
    graph = FakeGraph(OURS)
    graph.known = False
    gate = _gate(graph)
    assert 'not yet known' in gate.reason()
    graph.known = True
    assert gate.reason() is None


def test_future_stamps_beyond_the_skew_are_refused() -> None:
    now = 10_000_000_000
    assert future_stamp_reason(now, now) is None
    assert future_stamp_reason(now + MAX_FUTURE_SKEW_NS, now) is None
    assert 'in the future' in future_stamp_reason(now + MAX_FUTURE_SKEW_NS + 1, now)
    # The old rule accepted up to the 50 ms input timeout: 5 ms ahead is refused now.
    assert future_stamp_reason(now + 5_000_000, now) is not None


def test_latest_input_states() -> None:
    slot = LatestInput('/ee_pose')
    assert slot.state(0, 10) is InputState.MISSING
    slot.set((1.0, 2.0, 3.0), 100)
    assert slot.state(110, 10) is InputState.FRESH
    assert slot.state(111, 10) is InputState.STALE
    slot.reject()
    assert slot.state(100, 10) is InputState.INVALID


def test_loop_rates_cover_the_grid_to_one_percent() -> None:
    coarse = velocity_loop_rates(DEFAULT_KD)
    fine = velocity_loop_rates(DEFAULT_KD, grid_points=49)
    assert 0.0 < coarse.minimum < coarse.maximum
    assert coarse.minimum == pytest.approx(fine.minimum, rel=0.01)
    assert coarse.maximum == pytest.approx(fine.maximum, rel=0.01)


@pytest.mark.parametrize('alpha', [300.0, 65.0, 5000.0, math.nan, math.inf, -1.0, 0.0])
def test_alpha_that_breaks_the_guarantee_is_refused(alpha: float) -> None:
    assert check_alpha(alpha) is not None


@pytest.mark.parametrize('alpha', [0.1, 0.4, 1.5, 10.0])
def test_the_papers_alphas_are_allowed(alpha: float) -> None:
    assert check_alpha(alpha) is None


def test_alpha_bound_is_a_fraction_of_the_slowest_loop_the_controller_accepts() -> None:
    for rate_hz in (100.0, 250.0, 1000.0):
        assert alpha_limit(rate_hz) <= ALPHA_LOOP_FRACTION * loop_rate_floor(rate_hz)
        # No gains the controller accepts converge slower than the floor.
        gains = stable_gains(DEFAULT_KD, rate_hz)
        assert check_gains(gains, rate_hz) is None
        assert velocity_loop_rates(gains).minimum >= loop_rate_floor(rate_hz)
        assert velocity_loop_rates(gains).maximum <= rate_hz * (1 + 1e-12)


@pytest.mark.parametrize('kd', [
    [0.2, 1e-3, 1e-3],          # the issue's: loop unstable, 60-84 mm/s
    [0.0, 0.0, 0.0],            # open loop: coasting
    [0.2, 0.0, 1.2e-5],
    [0.02, 4.5e-6, 1.2e-6],     # 10x softer: slower than the alpha bound assumes
])
def test_gains_that_break_the_loop_are_refused(kd) -> None:
    assert check_gains(kd, 1000.0) is not None


def test_default_gains_are_too_stiff_below_the_loop_rate_and_get_scaled() -> None:
    assert check_gains(DEFAULT_KD, 1000.0) is None
    assert 'too stiff' in check_gains(DEFAULT_KD, 250.0)
    assert stable_gains(DEFAULT_KD, 1000.0) == tuple(DEFAULT_KD)


def test_brake_opposes_the_motion_and_saturates() -> None:
    limits = JointLimits()
    brake = JointBrake.for_rate(1000.0, limits)
    effort = brake.effort((1e-3, -0.1, 0.0))
    assert effort[0] < 0.0 < effort[1] and effort[2] == 0.0
    fast = brake.effort((1e3, -1e5, 1e5))
    assert fast == (-limits.effort[0], limits.effort[1], -limits.effort[2])
    slowest, fastest = brake.decay_rates()
    assert 100.0 < slowest < fastest <= 1000.0


def test_plant_brake_stops_the_joints_at_its_decay_rate() -> None:
    """Integrate the plant with only the brake: the velocity decays, the tip stops in bound."""
    from esd_ros.core.limits import JointLimitedRobot
    from esd_ros.core.plant import EndoscopePlant

    robot = JointLimitedRobot()
    plant = EndoscopePlant(robot, (0.003, 0.2, -0.2), 1_000_000,
                           joint_velocities=(2e-3, 0.05, -0.05))
    brake = JointBrake.for_rate(1000.0, robot.limits)
    start = plant.state.tip_position.copy()
    speed = float(np.linalg.norm(plant.state.tip_velocity))
    travel = 0.0
    for _ in range(200):
        before = plant.state.tip_position.copy()
        plant.step(brake.effort(plant.true_joint_velocities))
        travel += float(np.linalg.norm(plant.state.tip_position - before))
    assert np.linalg.norm(plant.state.tip_velocity) < 1e-6 * speed
    bound = stopping_distance(speed, 0.0, brake.decay_rates()[0])
    assert 0.0 < travel <= bound.total_m
    assert np.linalg.norm(plant.state.tip_position - start) <= travel + 1e-15


# --- nodes --------------------------------------------------------------------------------

LOCKSTEP = Parameter('mode', value='lockstep')


def _set(node, name: str, value):
    return node.set_parameters([Parameter(name, value=value)])[0]


@pytest.mark.parametrize(('factory', 'name', 'value', 'reason'), [
    # rclpy checks the descriptor's range (the same bound) before the node's own check
    ('safety_filter', 'alpha', 300.0, 'out of range'),
    ('safety_filter', 'alpha', 20.0, 'out of range'),
    ('velocity_controller', 'kd', [0.2, 1e-3, 1e-3], 'too stiff'),
    ('velocity_controller', 'kd', [0.0, 0.0, 0.0], 'finite and in'),
    ('velocity_controller', 'kd', [0.02, 4.5e-6, 1.2e-6], 'too soft'),
    ('planner', 'diagnostics_period', 3600.0, 'out of range'),
    ('safety_filter', 'use_sim_time', True, 'is fixed once the node runs'),
    ('endoscope_plant', 'use_sim_time', True, 'is fixed once the node runs'),
])
def test_parameter_attacks_are_refused_and_the_node_goes_on(context, factory: str, name: str,
                                                             value, reason: str) -> None:
    from esd_ros.ros.nodes.endoscope_plant import EndoscopePlantNode
    from esd_ros.ros.nodes.planner import PlannerNode
    from esd_ros.ros.nodes.safety_filter import SafetyFilterNode
    from esd_ros.ros.nodes.velocity_controller import VelocityControllerNode

    node_class = {'safety_filter': SafetyFilterNode, 'velocity_controller': VelocityControllerNode,
                  'planner': PlannerNode, 'endoscope_plant': EndoscopePlantNode}[factory]
    node = node_class(context=context, parameter_overrides=[
        Parameter('autostart', value=False)])
    try:
        before = node.get_parameter(name).value
        result = _set(node, name, value)
        assert not result.successful
        assert name in result.reason and reason in result.reason, result.reason
        assert node.get_parameter(name).value == before
        assert context.ok()
    finally:
        node.destroy_node()


def test_diagnostics_period_is_bounded_by_the_liveness_it_serves() -> None:
    assert MAX_DIAGNOSTICS_PERIOD_S <= 5.0


def test_realtime_node_on_sim_time_does_not_start(context) -> None:
    """Any /clock publisher would own a realtime node's watchdog: refused at start."""
    from esd_ros.ros.nodes.velocity_controller import VelocityControllerNode

    with pytest.raises(ValueError, match='use_sim_time'):
        VelocityControllerNode(context=context,
                               parameter_overrides=[Parameter('use_sim_time', value=True)])


def test_gate_with_real_publishers_refuses_a_stranger(context) -> None:
    """The sender check on a live subscription: ours accepted, a stranger's refused."""
    from esd_ros.contract.topics import SAFE_TWIST
    from esd_ros.ros.executors import ExecutorKind, make_executor
    from esd_ros.ros.nodes.velocity_controller import VelocityControllerNode
    from esd_ros.ros.qos import topic_qos

    controller = VelocityControllerNode(context=context, parameter_overrides=[
        Parameter('autostart', value=False)])
    ours = rclpy.create_node('safety_filter', context=context)
    stranger = rclpy.create_node('intruder', context=context)
    executor = make_executor(ExecutorKind.EVENTS, context=context)
    for node in (controller, ours, stranger):
        executor.add_node(node)
    gate = controller._safe_input.gate
    twist = TwistStamped()
    twist.header.frame_id = 'base_link'
    try:
        ours.create_publisher(TwistStamped, SAFE_TWIST, topic_qos(SAFE_TWIST))
        deadline = time.monotonic() + 10.0
        while gate.reason() is not None:
            assert time.monotonic() < deadline, gate.reason()
            executor.spin_once(timeout_sec=0.01)
        forged = stranger.create_publisher(TwistStamped, SAFE_TWIST, topic_qos(SAFE_TWIST))
        while controller._safe_input.subscription.get_publisher_count() < 2:
            assert time.monotonic() < deadline
            executor.spin_once(timeout_sec=0.01)
        before = controller._safe.received
        forged.publish(twist)
        while controller._safe.received == before:
            assert time.monotonic() < deadline
            executor.spin_once(timeout_sec=0.01)
        assert controller._safe.invalid
        assert controller._rejections.counts.get('rejected_safe_twist_foreign', 0) >= 1
        assert controller._safe_input.refused >= 1
    finally:
        for node in (controller, ours, stranger):
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()


FORGED_TIP = (0.02, 0.02, 0.05)   # m: a forged /ee_pose far from every tumor


def _forger(topic: str):
    """Build a message factory for a forged message on a topic at the graph's current tick."""
    from esd_ros.core.robot import JOINT_NAMES
    from esd_ros.ros.messages import fill_pose, fill_twist, set_stamp

    def toward_target(graph) -> np.ndarray:
        target = np.array(graph.safety_filter.scenario.tumors[0].center)
        tip = graph.plant.plant.state.tip_position
        direction = target - tip
        return 5e-3 * direction / np.linalg.norm(direction)   # 5 mm/s into the tumor

    def make(graph):
        stamp_ns = graph.plant.plant.time_ns
        if topic in ('/safe_twist', '/desired_twist'):
            msg = TwistStamped()
            fill_twist(msg, stamp_ns, toward_target(graph))
            msg.header.frame_id = 'base_link'
        elif topic == '/joint_command':
            msg = Float64MultiArray()
            msg.data = [0.05, 0.005, 0.005]
        elif topic == '/ee_pose':
            msg = PoseStamped()
            fill_pose(msg, stamp_ns, FORGED_TIP, (0.0, 0.0, 0.0, 1.0))  # far: "safe"
            msg.header.frame_id = 'base_link'
        else:
            msg = JointState()
            set_stamp(msg.header.stamp, stamp_ns)
            msg.name = list(JOINT_NAMES)
            msg.position, msg.velocity = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
        return msg

    return make


@pytest.mark.parametrize('topic', ['/desired_twist', '/safe_twist', '/joint_command', '/ee_pose',
                                   '/joint_states'])
def test_a_foreign_publisher_is_held_off_and_h_stays_positive(esd_graph, topic: str) -> None:
    """Forge well-formed, fresh messages toward the tumor from 0.5 s on: refused, h >= 0."""
    from esd_ros.bags.reader import BagReader, Keep, stamped_vectors
    from esd_ros.contract.topics import EE_POSE
    from esd_ros.testing import foreign_publisher

    forger = foreign_publisher(topic, _forger(topic), at_s=0.5)   # one per tick, stamped with it
    result = esd_graph('scenario4', duration=2.0, faults=[forger])
    assert forger.published > 1000
    refused = sum(counters.get('foreign_messages', 0.0)
                  for counters in result.report['faults'].values())
    assert refused > 0, result.report['faults']
    # Every constraint from the moment it is enforced (the depth shell from the tip's first
    # instant inside it), as verify reads the bag.
    assert min(result.min_h.values()) >= -1e-6, result
    # The forgery started while the tip was moving: it stopped (the brake), it was not pushed.
    contents = BagReader(result.bag).read(
        lambda info: Keep.DATA if info.name == EE_POSE else Keep.NOTHING)
    _, poses = stamped_vectors(contents.topics[EE_POSE].data, 'geometry_msgs/msg/PoseStamped',
                               topic=EE_POSE)
    # The bag holds what every publisher sent: the plant's states without the forged ones.
    tips = poses[~np.all(np.isclose(poses[:, :3], FORGED_TIP), axis=1), :3]
    speeds = np.linalg.norm(np.diff(tips, axis=0), axis=1) * 1000.0   # m/s per tick
    assert speeds[-100:].max() < 1e-5, speeds[-100:].max()


@pytest.fixture(scope='module')
def scenario4_nominal():
    from esd_ros.core.scenario import load_scenario
    from esd_ros.core.sim import simulate

    scenario = load_scenario('scenario4')
    return scenario, simulate(scenario)


@pytest.mark.parametrize('stage', ['planner', 'safety_filter', 'velocity_controller'])
def test_a_stage_stalled_at_any_moment_leaves_h_positive(scenario4_nominal, stage: str) -> None:
    """The fault sweep (pure loop, the nodes' default timeouts): h >= 0, travel within bound."""
    from esd_ros.core.faults import FaultStage, fault_sweep

    scenario, nominal = scenario4_nominal
    outcomes = fault_sweep(scenario, FaultStage(stage), nominal=nominal, every_ticks=97)
    assert len(outcomes) > 150
    assert min(outcome.min_h for outcome in outcomes) >= 0.0
    for outcome in outcomes:
        assert outcome.travel_m <= outcome.travel_bound_m, outcome
        assert outcome.stop_s < 0.15, outcome

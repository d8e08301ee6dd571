"""
The control tick's stage objects (esd_ros.core.stages) and the registry's graph links.

The stages are what simulate(), the bench and the four nodes call; these tests pin that they
compute exactly the floats of the core objects they wrap, and that the one "is the graph
connected" function of esd_ros.contract.registry says what is missing.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from esd_ros.contract.modes import ConstraintRule
from esd_ros.contract.registry import (
    ANY_NODE,
    NODE_NAMES,
    EndpointKind,
    Endpoints,
    MissingLink,
    expected_endpoints,
    missing_links,
    node_spec,
)
from esd_ros.contract.topics import (
    CLOCK,
    DIAGNOSTICS,
    EE_POSE,
    ENDOSCOPE_PLANT,
    JOINT_COMMAND,
    PARAMETER_EVENTS,
    PLANNER,
    RECORDER,
    REFERENCE,
    SAFETY_FILTER,
    TOPICS,
    VELOCITY_CONTROLLER,
    QosClass,
    topic_spec,
)
from esd_ros.core.cbf_filter import CbfSafetyFilter, SolverKind
from esd_ros.core.controller import DEFAULT_KD, VelocityController
from esd_ros.core.defaults import ZERO_VELOCITY
from esd_ros.core.disturbance import Disturbance, parse_disturbance
from esd_ros.core.limits import JointLimitedRobot, guard_effort
from esd_ros.core.planner import CutPlanner
from esd_ros.core.plant import EndoscopePlant
from esd_ros.core.safe_set import ConstraintActivation, SafeSet
from esd_ros.core.scenario import load_scenario
from esd_ros.core.sim import SimConfig, closed_loop, effective_alpha, simulate
from esd_ros.core.stages import ControllerStage, PlannerStage, SafetyStage
from esd_ros.core.timebase import period_ns, seconds, tick_count

CONFIGS = {  # scenario 4 has the depth shell
    'default': SimConfig(duration=1.5),
    'tuned': SimConfig(duration=1.0, alpha=0.8, kp=3.0, kd=(0.1, 3e-5, 1e-5),
                       solver=SolverKind.OSQP, issf_epsilon=50.0, disturbance_margin=1e-4,
                       constraints=ConstraintRule.CLOSEST),
    'disturbed': SimConfig(duration=1.0, rate_hz=500.0,
                           disturbance=parse_disturbance('noise=1e-6,1e-5;seed=2')),
}


def _primitive_loop(scenario, config: SimConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the closed loop written out with the core objects only (simulate() before stages)."""
    robot = JointLimitedRobot()
    planner = CutPlanner(scenario, kp=config.kp)
    safe_set = SafeSet.from_scenario(scenario)
    activation = ConstraintActivation(safe_set)
    cbf = CbfSafetyFilter(
        safe_set.size, alpha=effective_alpha(scenario, config.alpha),
        velocity_scale=config.velocity_scale, check_tolerance=config.check_tolerance,
        solver=config.solver, issf_epsilon=config.issf_epsilon,
        disturbance_margin=config.disturbance_margin,
    )
    controller = VelocityController(robot, config.kd)
    tick_period_ns = period_ns(config.rate_hz)
    disturbance = None
    if config.disturbance is not None and not config.disturbance.is_zero:
        disturbance = Disturbance(config.disturbance, seconds(tick_period_ns))
    plant = EndoscopePlant.at_tip_position(scenario.start, tick_period_ns, robot,
                                           disturbance=disturbance)
    final_tick = tick_count(config.duration, tick_period_ns)
    tips, efforts, values_rows = [], [], []
    for tick in range(final_tick + 1):
        state = plant.state
        _, _, desired = planner.desired_velocity(seconds(state.time_ns), state.tip_position)
        values, gradients = safe_set.evaluate(state.tip_position)
        active = activation.update(values)
        if config.constraints is ConstraintRule.CLOSEST and active.any():
            # the enforced barrier of smallest h only
            nearest = np.flatnonzero(active)[np.argmin(values[active])]
            active = np.arange(len(values)) == nearest
        result = cbf.filter(desired, values, gradients, active)
        effort, _ = guard_effort(
            state.joint_positions, state.joint_velocities,
            controller.effort(state.joint_positions, state.joint_velocities,
                              result.safe_velocity),
            robot.limits,
        )
        tips.append(state.tip_position.copy())
        efforts.append(effort)
        values_rows.append(values.copy())
        if tick < final_tick:
            plant.step(effort)
    return np.array(tips), np.array(efforts), np.array(values_rows)


@pytest.mark.parametrize('scenario_name', ['scenario3', 'scenario4'])
@pytest.mark.parametrize('name', sorted(CONFIGS))
def test_simulate_computes_the_floats_of_the_core_objects(name: str, scenario_name: str) -> None:
    """simulate() through the stages equals the loop written with the core objects, bit for bit."""
    scenario = load_scenario(scenario_name)
    config = CONFIGS[name]
    tips, efforts, values = _primitive_loop(scenario, config)
    trajectory = simulate(scenario, config)
    assert np.array_equal(trajectory.tip_positions, tips)
    assert np.array_equal(trajectory.efforts, efforts)
    assert np.array_equal(trajectory.barrier_values, values)


def test_closed_loop_ticks_step_the_plant_unless_told_not_to() -> None:
    """One tick computes on the current state, then steps; the final one does not step."""
    loop = closed_loop(load_scenario('scenario1'), SimConfig())
    state, output = loop.tick()
    assert state.tick == 0 and loop.state.tick == 1
    *_, effort = output
    assert np.array_equal(effort, loop.state.applied_effort)
    state, _ = loop.tick(step=False)
    assert state.tick == 1 and loop.state.tick == 1


def test_planner_stage_keeps_its_path_when_kp_changes() -> None:
    """A new kp gives the same reference, a desired velocity with the new feedback."""
    scenario = load_scenario('scenario1')
    stage = PlannerStage(scenario, kp=2.0)
    position = np.array(scenario.start) + np.array([1e-4, 0.0, 0.0])
    reference, desired = stage(0.5, position)
    stage.set_kp(4.0)
    assert stage.kp == 4.0
    reference_after, desired_after = stage(0.5, position)
    assert np.array_equal(reference, reference_after)
    _, velocity, _ = CutPlanner(scenario).desired_velocity(0.5, position)
    assert np.allclose(desired_after - velocity, 2.0 * (desired - velocity))
    with pytest.raises(ValueError, match='kp'):
        stage.set_kp(-1.0)


def test_safety_stage_hold_still_latches_the_depth_shell() -> None:
    """observe() updates the depth latch as a filtered tick does, without filtering."""
    scenario = load_scenario('scenario4')
    stage = SafetyStage.from_scenario(scenario, alpha=0.4)
    twin = SafetyStage.from_scenario(scenario, alpha=0.4)
    depth = np.flatnonzero(stage.safe_set.latched)
    assert depth.size == 1
    # A tip inside the shell, outside the tumor's margin.
    tumor = next(t for t in scenario.tumors if t.name == scenario.depth.tumor)
    inside = np.array(tumor.center) + np.array(
        [(tumor.margin + scenario.depth.radius) / 2.0, 0.0, 0.0])
    values = stage.observe(inside)
    _, twin_values = twin(inside, np.zeros(3))
    assert np.array_equal(values, twin_values)
    assert np.array_equal(stage.activation.active, twin.activation.active)
    assert stage.activation.active[depth[0]]


def test_safety_stage_refuses_a_filter_of_another_size() -> None:
    """The QP must have one row per constraint of the safe set."""
    safe_set = SafeSet.from_scenario(load_scenario('scenario3'))
    with pytest.raises(ValueError, match='rows'):
        SafetyStage(safe_set, CbfSafetyFilter(safe_set.size + 1, alpha=0.4))


def test_safety_stage_alpha_is_the_filters() -> None:
    """The runtime alpha goes to the QP, validated."""
    stage = SafetyStage.from_scenario(load_scenario('scenario1'), alpha=0.4)
    stage.alpha = 0.2
    assert stage.cbf.alpha == 0.2
    with pytest.raises(ValueError, match='alpha'):
        stage.alpha = -1.0


def test_controller_stage_brakes_by_tracking_zero_velocity() -> None:
    """The brake is the control law at zero velocity through the limiter."""
    robot = JointLimitedRobot()
    stage = ControllerStage(robot, DEFAULT_KD)
    q, qd = np.array([0.01, 0.2, -0.1]), np.array([1e-3, 0.05, -0.02])
    effort, limited = stage(q, qd, ZERO_VELOCITY)
    expected, expected_limited = guard_effort(
        q, qd, VelocityController(robot, DEFAULT_KD).effort(q, qd, np.zeros(3)), robot.limits)
    assert np.array_equal(effort, expected) and limited == expected_limited
    stage.kd = (0.1, 1e-5, 1e-5)
    assert np.array_equal(stage.kd, [0.1, 1e-5, 1e-5])


# --- the registry's graph links ----------------------------------------------------------------

LOCKSTEP_READERS = tuple(name for name in NODE_NAMES if name != ENDOSCOPE_PLANT)


def test_expected_endpoints_follow_the_topic_table() -> None:
    """Each contract topic: its publisher, its subscribers, the recorder; /diagnostics from all."""
    expected = expected_endpoints(NODE_NAMES, clock_readers=LOCKSTEP_READERS)
    for name, spec in TOPICS.items():
        assert expected[name].publishers == (spec.publisher,)
        readers = (*spec.subscribers, RECORDER)
        if name == CLOCK:
            readers += LOCKSTEP_READERS
        assert sorted(expected[name].subscribers) == sorted(readers), name
    assert sorted(expected[DIAGNOSTICS].publishers) == sorted(LOCKSTEP_READERS[1:]
                                                               + (ENDOSCOPE_PLANT,))
    assert expected[DIAGNOSTICS].subscribers == (RECORDER,)
    assert PARAMETER_EVENTS not in expected
    # Without the recorder, a topic nobody reads still has its publisher.
    alone = expected_endpoints([PLANNER])
    assert alone[REFERENCE] == Endpoints((PLANNER,), ())
    assert alone[EE_POSE] == Endpoints((), (PLANNER,))
    with pytest.raises(KeyError, match='no node'):
        expected_endpoints(['rviz'])


def test_a_graph_with_every_endpoint_is_connected() -> None:
    """Exactly the expected endpoints (or more) leave nothing missing."""
    expected = expected_endpoints(NODE_NAMES, clock_readers=LOCKSTEP_READERS)
    assert missing_links(expected, expected) == []
    more = {topic: Endpoints(ends.publishers + ('rviz',), ends.subscribers + ('rviz',))
            for topic, ends in expected.items()}
    assert missing_links(expected, more) == []


def test_missing_links_name_each_absent_endpoint() -> None:
    """A subscription or publisher not there is named, in the order of the expected topics."""
    expected = expected_endpoints(NODE_NAMES)
    seen = dict(expected)
    seen[EE_POSE] = Endpoints((ENDOSCOPE_PLANT,), (SAFETY_FILTER, RECORDER))
    seen[JOINT_COMMAND] = Endpoints((), (ENDOSCOPE_PLANT, RECORDER))
    missing = missing_links(expected, seen)
    assert [str(link) for link in missing] == [  # the topic table lists /joint_command first
        f'{JOINT_COMMAND}: no publisher of {VELOCITY_CONTROLLER}',
        f'{EE_POSE}: no subscription of {PLANNER}',
    ]
    # A topic left out of `seen` has no endpoint at all.
    del seen[EE_POSE]
    assert MissingLink(EE_POSE, EndpointKind.PUBLISHER, ENDOSCOPE_PLANT) in missing_links(
        expected, seen)


def test_a_node_named_twice_needs_two_endpoints() -> None:
    """The lockstep recorder both records /clock and reads it for its clock: two subscriptions."""
    expected = expected_endpoints(NODE_NAMES, clock_readers=LOCKSTEP_READERS)
    assert expected[CLOCK].subscribers.count(RECORDER) == 2
    seen = dict(expected)
    seen[CLOCK] = Endpoints((ENDOSCOPE_PLANT,), tuple(
        name for name in expected[CLOCK].subscribers if name != RECORDER) + (RECORDER,))
    missing = missing_links(expected, seen)
    assert missing == [MissingLink(CLOCK, EndpointKind.SUBSCRIPTION, RECORDER, 1, none=False)]
    assert str(missing[0]) == f'{CLOCK}: 1 more subscription(s) of {RECORDER}'


def test_any_node_is_filled_by_a_node_not_named_there() -> None:
    """A recorder of any name (the plant's wait_for_recorder) counts, a named one does not."""
    nodes = [name for name in NODE_NAMES if name != RECORDER]
    expected = expected_endpoints(nodes, recorded=[EE_POSE], recorder=ANY_NODE)
    assert expected[EE_POSE].subscribers == (PLANNER, SAFETY_FILTER, ANY_NODE)
    seen = dict(expected)
    seen[EE_POSE] = Endpoints((ENDOSCOPE_PLANT,), (PLANNER, SAFETY_FILTER))
    assert [str(link) for link in missing_links(expected, seen)] == [
        f'{EE_POSE}: 1 more subscription(s) of any node']
    seen[EE_POSE] = Endpoints((ENDOSCOPE_PLANT,), (PLANNER, SAFETY_FILTER, SAFETY_FILTER))
    assert len(missing_links(expected, seen)) == 1  # a second filter is not a recorder
    seen[EE_POSE] = Endpoints((ENDOSCOPE_PLANT,), (PLANNER, SAFETY_FILTER, 'rosbag2_recorder'))
    assert missing_links(expected, seen) == []


def test_own_writers_need_matched_subscriptions() -> None:
    """Known subscriptions are not enough on the caller's own writer: they must be matched."""
    expected = expected_endpoints(NODE_NAMES)
    readers = len(expected[EE_POSE].subscribers)
    assert missing_links(expected, expected, {EE_POSE: readers}) == []
    missing = missing_links(expected, expected, {EE_POSE: readers - 2})
    assert missing == [MissingLink(EE_POSE, EndpointKind.SUBSCRIPTION, ANY_NODE, 2,
                                   unmatched=True)]
    assert str(missing[0]) == f'{EE_POSE}: 2 subscription(s) not matched yet'


def test_expected_endpoints_are_the_launchers() -> None:
    """The launcher expects exactly the registry's endpoints, its sim-time nodes on /clock."""
    from esd_ros.contract.modes import RunMode
    from esd_ros.launch.launcher import expected_endpoints as launcher_endpoints

    for started in (NODE_NAMES, NODE_NAMES[:-1], (RECORDER, PLANNER)):
        for mode in RunMode:
            readers = ([name for name in started if name != ENDOSCOPE_PLANT]
                       if mode is RunMode.LOCKSTEP else [])
            recorded = None
            if mode is RunMode.REALTIME and RECORDER in started:
                # Measured state is recorded once its publisher (the plant) is there.
                recorded = [topic for topic in node_spec(RECORDER).inputs
                            if topic_spec(topic).qos_class is not QosClass.STATE
                            or ENDOSCOPE_PLANT in started]
            ours = expected_endpoints(started, recorded=recorded, clock_readers=readers,
                                      sim_clock=mode is RunMode.LOCKSTEP)
            assert launcher_endpoints(started, mode) == ours, (started, mode)


def test_simulate_config_fields_are_all_exercised() -> None:
    """Every SimConfig field differs from its default in some case above (none goes untested)."""
    default = SimConfig()
    changed = {field.name for config in CONFIGS.values() for field in dataclasses.fields(config)
               if getattr(config, field.name) != getattr(default, field.name)}
    assert changed == {field.name for field in dataclasses.fields(SimConfig)} - {
        'velocity_scale', 'check_tolerance'}

"""
The closed loop in pure numpy, step by step, calling the stage objects the nodes call.

Per tick k, in the node graph's order (esd_ros/core/stages.py): the plant's state at t_k ->
planner (desired velocity) -> safety filter (safe set, activation, QP) -> velocity controller
(effort, joint limiter) -> plant step to k+1 (with the joint limits, esd_ros/core/limits.py).
The node graph and this loop produce the same floats (the tests compare them).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from esd_ros.contract.modes import ConstraintRule
from esd_ros.contract.units import NS_PER_S
from esd_ros.core.cbf_filter import DEFAULT_SOLVER, FilterStatus, SolverKind
from esd_ros.core.controller import DEFAULT_KD
from esd_ros.core.defaults import (
    DEFAULT_ALPHA,
    DEFAULT_CHECK_TOLERANCE,
    DEFAULT_RATE_HZ,
    DEFAULT_VELOCITY_SCALE,
)
from esd_ros.core.disturbance import DisturbanceSpec
from esd_ros.core.limits import JointLimitedRobot
from esd_ros.core.planner import DEFAULT_KP
from esd_ros.core.scenario import Scenario
from esd_ros.core.stages import (
    ClosedLoop,
    ControllerStage,
    ControlTick,
    PlannerStage,
    PlantStage,
    SafetyStage,
)
from esd_ros.core.timebase import period_ns, tick_count

# The 3-vectors simulate() records per tick, in its recording order.
_VECTOR_COLUMNS = ('q', 'qd', 'x', 'xd_meas', 'ref', 'desired', 'safe', 'effort')


@dataclass(frozen=True)
class SimConfig:
    rate_hz: float = DEFAULT_RATE_HZ
    duration: float | None = None   # s; None: the scenario's (default path time + 2 s)
    alpha: float | None = None      # 1/s; None: the scenario's, else DEFAULT_ALPHA
    kp: float = DEFAULT_KP
    kd: Sequence[float] = DEFAULT_KD
    velocity_scale: float = DEFAULT_VELOCITY_SCALE
    check_tolerance: float = DEFAULT_CHECK_TOLERANCE
    disturbance: DisturbanceSpec | None = None  # None: the nominal plant
    solver: SolverKind = DEFAULT_SOLVER  # the safety_filter node's default too
    issf_epsilon: float | None = None  # s/m; None: no ISSf term (CbfSafetyFilter)
    disturbance_margin: float = 0.0  # m/s; 0: no robust margin (CbfSafetyFilter)
    constraints: ConstraintRule = ConstraintRule.ALL  # the filter's rows: all, or the closest


@dataclass(frozen=True)
class SimTrajectory:
    """One row per plant tick 0..N (the command row N is computed but not applied)."""

    labels: tuple[str, ...]
    time_ns: np.ndarray            # (N+1,)
    joint_positions: np.ndarray    # (N+1, 3)
    joint_velocities: np.ndarray   # (N+1, 3)
    tip_positions: np.ndarray      # (N+1, 3)
    tip_velocities: np.ndarray     # (N+1, 3)
    references: np.ndarray         # (N+1, 3)
    desired_velocities: np.ndarray  # (N+1, 3)
    safe_velocities: np.ndarray    # (N+1, 3)
    efforts: np.ndarray            # (N+1, 3)
    barrier_values: np.ndarray     # (N+1, m)
    statuses: np.ndarray           # (N+1,) FilterStatus values

    @property
    def times(self) -> np.ndarray:
        """:return: tick times (s)."""
        return self.time_ns / NS_PER_S


def effective_alpha(scenario: Scenario, alpha: float | None) -> float:
    """
    Return the CBF gain in effect.

    :param scenario: the scenario.
    :param alpha: an override, or None.
    :return: the CBF gain in effect (1/s).
    """
    if alpha is not None:
        return alpha
    return scenario.alpha if scenario.alpha is not None else DEFAULT_ALPHA


def closed_loop(scenario: Scenario, config: SimConfig | None = None) -> ClosedLoop:
    """
    Build the stages of a scenario's closed loop, as the nodes build theirs.

    :param scenario: the validated scenario.
    :param config: rates, gains and overrides.
    :return: the loop at the scenario's start, path time 0 at the plant's first state.
    """
    config = config or SimConfig()
    robot = JointLimitedRobot()  # the plant's hard stops, velocity and effort limits
    safety = SafetyStage.from_scenario(
        scenario,
        alpha=effective_alpha(scenario, config.alpha),
        velocity_scale=config.velocity_scale,
        check_tolerance=config.check_tolerance,
        solver=config.solver,
        issf_epsilon=config.issf_epsilon,
        disturbance_margin=config.disturbance_margin,
        constraints=config.constraints,
    )
    plant = PlantStage.at_start(scenario, period_ns(config.rate_hz), config.disturbance, robot)
    control = ControlTick(PlannerStage(scenario, kp=config.kp), safety,
                          ControllerStage(robot, config.kd), plant.plant.time_ns)
    return ClosedLoop(control, plant)


def simulate(scenario: Scenario, config: SimConfig | None = None) -> SimTrajectory:
    """
    Run the closed loop of a scenario.

    :param scenario: the validated scenario.
    :param config: rates, gains and overrides.
    :return: the trajectory, one row per plant tick.
    """
    config = config or SimConfig()
    loop = closed_loop(scenario, config)
    safe_set = loop.control.safety.safe_set
    run_s = config.duration if config.duration is not None else loop.control.planner.duration
    final_tick = tick_count(run_s, loop.plant.plant.period_ns)

    rows = final_tick + 1
    # Recorded as flat Python floats, one array conversion at the end: ~0.1 us per vector per
    # tick instead of ~0.3 us for a numpy row assignment.
    vectors: list[float] = []  # per tick: the _VECTOR_COLUMNS, 3 floats each
    barrier_rows: list[float] = []
    time_ns: list[int] = []
    statuses: list[int] = []
    run_tick = loop.tick
    for tick in range(rows):
        # The final tick's command is computed (and recorded) but not applied.
        state, (reference, desired, result, values, effort) = run_tick(step=tick < final_tick)
        time_ns.append(state.time_ns)
        vectors += state.joint_positions.tolist()
        vectors += state.joint_velocities.tolist()
        vectors += state.tip_position.tolist()
        vectors += state.tip_velocity.tolist()
        vectors += reference.tolist()
        vectors += desired.tolist()
        vectors += result.safe_velocity.tolist()
        vectors += effort.tolist()
        barrier_rows += values.tolist()
        statuses.append(int(result.status))
    table = np.array(vectors, dtype=np.float64).reshape(rows, len(_VECTOR_COLUMNS), 3)
    columns = {name: np.ascontiguousarray(table[:, index])
               for index, name in enumerate(_VECTOR_COLUMNS)}
    return SimTrajectory(
        labels=safe_set.labels,
        time_ns=np.array(time_ns, dtype=np.int64),
        joint_positions=columns['q'],
        joint_velocities=columns['qd'],
        tip_positions=columns['x'],
        tip_velocities=columns['xd_meas'],
        references=columns['ref'],
        desired_velocities=columns['desired'],
        safe_velocities=columns['safe'],
        efforts=columns['effort'],
        barrier_values=np.array(barrier_rows, dtype=np.float64).reshape(rows, safe_set.size),
        statuses=np.array(statuses, dtype=np.int64),
    )


def hold_count(trajectory: SimTrajectory) -> int:
    """:return: ticks where the filter held zero velocity (infeasible, check failed, bad input)."""
    holds = (FilterStatus.HOLD_INFEASIBLE, FilterStatus.HOLD_CHECK_FAILED,
             FilterStatus.INVALID_INPUT)
    return int(np.isin(trajectory.statuses, [int(status) for status in holds]).sum())

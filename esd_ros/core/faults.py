"""
What a stalled or dead stage costs, at every moment of a run: the fault sweep.

For each fault time ``t_k`` of a nominal run (the pure loop, :func:`esd_ros.core.sim.simulate`)
the loop is restarted from the joint state of tick k with one stage gone quiet, following what
the nodes do in realtime mode:

- ``planner``: the filter keeps filtering the last desired velocity at the fresh tip position
  until it is ``input_timeout`` old, then holds zero velocity; the controller tracks that;
- ``safety_filter``: the controller keeps tracking the last safe velocity until it is
  ``input_timeout`` old, then brakes (tracks zero velocity, ``u = -kd J^+ x'``);
- ``velocity_controller``: the plant applies the last effort for ``command_hold``, lets the
  joints coast until the command is ``input_timeout`` old, then brakes on its own
  (:class:`esd_ros.core.brake.JointBrake`).

A stalled plant freezes the (simulated) world, and the recorder takes no part in the control:
neither moves the tip. A stall that ends resumes the nominal loop from fresh inputs (old inputs
are stale by then), so a stall and a kill are the same fault up to the moment it ends. The sweep
reports, per fault time, the smallest barrier value on every enforced constraint until the tip
has stopped, and how far it went: measured on the model, at the fault times sampled.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
import enum
import math

import numpy as np

from esd_ros.contract.units import NS_PER_S
from esd_ros.core.brake import JointBrake, stopping_distance
from esd_ros.core.cbf_filter import CbfSafetyFilter
from esd_ros.core.controller import VelocityController
from esd_ros.core.defaults import DEFAULT_INPUT_TIMEOUT_S, ZERO_VELOCITY
from esd_ros.core.limits import JointLimitedRobot, guard_effort
from esd_ros.core.plant import EndoscopePlant
from esd_ros.core.safe_set import ConstraintActivation, SafeSet
from esd_ros.core.scenario import Scenario
from esd_ros.core.sim import SimConfig, SimTrajectory, effective_alpha, simulate
from esd_ros.core.timebase import period_ns

DEFAULT_COMMAND_HOLD_S = 0.002   # the plant's default (esd_ros/ros/nodes/endoscope_plant.py)
STOPPED_SPEED = 1e-7             # m/s: below this the tip counts as stopped
MAX_HORIZON_S = 1.0              # s after the fault at most (the brake stops it in ~0.1 s)


class FaultStage(enum.Enum):
    PLANNER = 'planner'
    SAFETY_FILTER = 'safety_filter'
    VELOCITY_CONTROLLER = 'velocity_controller'


@dataclass(frozen=True)
class FaultOutcome:
    """One fault time of the sweep."""

    stage: FaultStage
    fault_s: float            # when the stage went quiet (s)
    speed_at_fault: float     # tip speed then (m/s)
    min_h: float              # smallest h on the enforced constraints until stopped (m)
    h_at_fault: float         # the same minimum at the fault instant (m)
    travel_m: float           # path length of the tip until stopped (m)
    travel_bound_m: float     # :func:`esd_ros.core.brake.stopping_distance` for it (m)
    stop_s: float             # time from the fault until stopped (s)


def _enforced(values: np.ndarray, activation: ConstraintActivation) -> float:
    """
    Latch the constraints the tip is now inside and take the smallest h over those in force.

    :param values: barrier values (m,) at the tip (m).
    :param activation: the latches so far (the filter's rule: a latched row once entered),
        updated with ``values``.
    :return: the smallest h over the constraints in force (m), inf when none is.
    """
    in_force = activation.update(values)
    return float(values[in_force].min()) if in_force.any() else math.inf


def fault_sweep(
    scenario: Scenario,
    stage: FaultStage,
    *,
    config: SimConfig | None = None,
    every_ticks: int = 10,
    input_timeout_s: float = DEFAULT_INPUT_TIMEOUT_S,
    command_hold_s: float = DEFAULT_COMMAND_HOLD_S,
    nominal: SimTrajectory | None = None,
) -> list[FaultOutcome]:
    """
    Stall one stage at every ``every_ticks``-th tick of a nominal run and follow the tip.

    :param scenario: the scenario.
    :param stage: the stage that goes quiet.
    :param config: the loop's settings (rate, gains), as for :func:`simulate`.
    :param every_ticks: the fault times' spacing (ticks).
    :param input_timeout_s: the watchdogs' timeout (s).
    :param command_hold_s: the plant's command hold (s).
    :param nominal: the nominal run, if already computed with the same config.
    :return: one outcome per fault time.
    """
    config = config or SimConfig()
    nominal = nominal if nominal is not None else simulate(scenario, config)
    robot = JointLimitedRobot()
    limits = robot.limits
    safe_set = SafeSet.from_scenario(scenario)
    controller = VelocityController(robot, config.kd)
    brake = JointBrake.for_rate(config.rate_hz, limits)
    slowest_decay = min(brake.decay_rates()[0],
                        JointBrake(config.kd, limits).decay_rates()[0])
    tick_ns = period_ns(config.rate_hz)
    dt = tick_ns / NS_PER_S
    timeout_ticks = math.floor(input_timeout_s / dt + 1e-9)
    hold_ticks = math.floor(command_hold_s / dt + 1e-9)
    horizon_ticks = round(MAX_HORIZON_S / dt)
    cbf = CbfSafetyFilter(safe_set.size, alpha=effective_alpha(scenario, config.alpha),
                          velocity_scale=config.velocity_scale,
                          check_tolerance=config.check_tolerance, solver=config.solver)
    detect_s = (timeout_ticks + 1) * dt
    outcomes = []
    # What the nominal run has latched up to each fault time; each fault continues from a copy.
    nominal_activation = ConstraintActivation(safe_set)
    barrier = nominal.barrier_values
    for fault_tick in range(1, len(nominal.time_ns) - 1):
        nominal_activation.update(barrier[fault_tick])
        if fault_tick % every_ticks:
            continue
        last = fault_tick - 1   # the stage's last output was for this tick
        plant = EndoscopePlant(robot, nominal.joint_positions[fault_tick], tick_ns,
                               joint_velocities=nominal.joint_velocities[fault_tick])
        activation = copy.deepcopy(nominal_activation)
        state = plant.state
        speed0 = float(np.linalg.norm(state.tip_velocity))
        # The tip can speed up towards the last command before the brake: the stalled stage's
        # last output bounds that (the QP is a projection onto a convex set holding 0, so the
        # safe velocity is never faster than the desired one).
        commanded = {
            FaultStage.PLANNER: nominal.desired_velocities[last],
            FaultStage.SAFETY_FILTER: nominal.safe_velocities[last],
            FaultStage.VELOCITY_CONTROLLER: nominal.safe_velocities[last],
        }[stage]
        bound_speed = max(speed0, float(np.linalg.norm(commanded)))
        h0 = _enforced(safe_set.evaluate(state.tip_position)[0], activation)
        min_h, travel, stop_ticks = h0, 0.0, horizon_ticks
        for step in range(horizon_ticks):
            state = plant.state
            q, qd = state.joint_positions, state.joint_velocities
            effort: np.ndarray | tuple[float, float, float]
            safe: np.ndarray | tuple[float, float, float]
            if stage is FaultStage.VELOCITY_CONTROLLER:
                if step < hold_ticks:
                    effort = nominal.efforts[last]
                elif step < timeout_ticks:
                    effort = ZERO_VELOCITY   # zero effort: a late command, the joints coast
                else:
                    effort = brake.effort(plant.true_joint_velocities)
            else:
                if step >= timeout_ticks:
                    safe = ZERO_VELOCITY
                elif stage is FaultStage.SAFETY_FILTER:
                    safe = nominal.safe_velocities[last]
                else:
                    values, gradients = safe_set.evaluate(state.tip_position)
                    safe = cbf.filter(nominal.desired_velocities[last], values, gradients,
                                      activation.active).safe_velocity
                effort, _ = guard_effort(q, qd, controller.effort(q, qd, safe), limits)
            before = state.tip_position
            plant.step(effort)
            after = plant.state
            travel += float(np.linalg.norm(after.tip_position - before))
            min_h = min(min_h, _enforced(safe_set.evaluate(after.tip_position)[0], activation))
            if step >= timeout_ticks and np.linalg.norm(after.tip_velocity) < STOPPED_SPEED:
                stop_ticks = step + 1
                break
        outcomes.append(FaultOutcome(
            stage=stage,
            fault_s=nominal.time_ns[fault_tick] / NS_PER_S,
            speed_at_fault=speed0,
            min_h=min_h,
            h_at_fault=h0,
            travel_m=travel,
            travel_bound_m=stopping_distance(bound_speed, detect_s, slowest_decay).total_m,
            stop_s=stop_ticks * dt,
        ))
    return outcomes

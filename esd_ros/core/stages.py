"""
The control tick as pure stage objects: what simulate(), the bench and the four nodes call.

One stage per node of the graph: :class:`PlannerStage` (planner), :class:`SafetyStage`
(safety_filter), :class:`ControllerStage` (velocity_controller) and :class:`PlantStage`
(endoscope_plant). Each holds the state its node keeps between ticks (the depth latch, the
gains) and computes one tick from plain values, so the node graph and the pure loop compute the
same floats by construction: a node only unpacks its messages, calls its stage and publishes.
:class:`ControlTick` chains planner -> safety -> controller on one plant state, and
:class:`ClosedLoop` closes it through the plant (the order of one tick of the graph).

Stage calls return the arrays they computed without copying: callers must not change them.
They return plain tuples and call bound methods they keep: the 1 kHz tick is ~50 us, and a
named tuple or an attribute chain per call would cost ~1 % of it each.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from esd_ros.contract.modes import ConstraintRule, ReferenceMode
from esd_ros.core.cbf_filter import DEFAULT_SOLVER, CbfSafetyFilter, FilterResult
from esd_ros.core.controller import VelocityController
from esd_ros.core.defaults import DEFAULT_CHECK_TOLERANCE, DEFAULT_VELOCITY_SCALE
from esd_ros.core.disturbance import Disturbance, DisturbanceSpec
from esd_ros.core.limits import JointLimitedRobot, guard_effort
from esd_ros.core.planner import DEFAULT_KP, CutPlanner, ProgressReference
from esd_ros.core.plant import EndoscopePlant, PlantState
from esd_ros.core.qp_backends import SolverId, SolverKind
from esd_ros.core.robot import ArrayLike3, EndoscopeRobot
from esd_ros.core.safe_set import ConstraintActivation, SafeSet
from esd_ros.core.scenario import Scenario
from esd_ros.core.timebase import seconds

# The velocity the controller tracks to brake: zero tip velocity, u = -kd J^+ x'.


class PlannerStage:
    """The planner's tick: time along the path and tip position -> reference, desired velocity."""

    def __init__(self, scenario: Scenario, *, kp: float = DEFAULT_KP) -> None:
        """
        Plan a scenario.

        :param scenario: the validated (effective) scenario.
        :param kp: position feedback gain (1/s), >= 0.
        """
        planner = CutPlanner(scenario, kp=kp)
        # A progress reference keeps state from tick to tick (how far the tip has come).
        self.progress: ProgressReference | None = (
            ProgressReference(planner.path)
            if scenario.reference is ReferenceMode.PROGRESS else None)
        self._set_planner(planner)

    def _set_planner(self, planner: CutPlanner) -> None:
        self.planner = planner
        self._desired_velocity = planner.desired_velocity
        self._desired_at = planner.desired_at

    @property
    def kp(self) -> float:
        """:return: the position feedback gain in effect (1/s)."""
        return self.planner.kp

    @property
    def duration(self) -> float:
        """:return: the run length (s): the scenario's, or path time + 2 s."""
        return self.planner.duration

    def set_kp(self, kp: float) -> None:
        """
        Change the position feedback gain: the same path, the next tick uses it.

        :param kp: the new gain (1/s), >= 0.
        :raises ValueError: when it is not finite and >= 0.
        """
        self._set_planner(CutPlanner(self.planner.scenario, kp=kp))

    def __call__(self, elapsed_s: float, position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Compute the reference point and the desired velocity ``p_ref'(t) + kp (p_ref(t) - x)``.

        :param elapsed_s: time since the start of the run (s).
        :param position: the tip position x (m), (3,).
        :return: (p_ref (m), xd' (m/s)).
        """
        if self.progress is None:
            reference, _, desired = self._desired_velocity(elapsed_s, position)
        else:
            point, velocity = self.progress.sample(elapsed_s, position)
            reference, _, desired = self._desired_at(point, velocity, position)
        return reference, desired


# One tick of the safety filter: (the filter's result: safe velocity, status, slacks, solver;
# h_i(x) of every constraint (m,), in the safe set's label order).
SafetyOutput = tuple[FilterResult, np.ndarray]


class SafetyStage:
    """The safety filter's tick: tip position and desired velocity -> the closest safe one."""

    def __init__(self, safe_set: SafeSet, cbf: CbfSafetyFilter, *,
                 constraints: ConstraintRule = ConstraintRule.ALL) -> None:
        """
        Filter over a safe set.

        :param safe_set: the barriers.
        :param cbf: the QP, sized for ``safe_set``.
        :param constraints: every enforced barrier, or only the closest (smallest h).
        :raises ValueError: when the filter's size is not the safe set's.
        """
        if cbf.num_constraints != safe_set.size:
            raise ValueError(f'safety stage: the filter has {cbf.num_constraints} rows, the safe '
                             f'set {safe_set.size} constraints')
        self.safe_set = safe_set
        self.activation = ConstraintActivation(safe_set)
        self.cbf = cbf
        self._evaluate = safe_set.evaluate
        self._latch = self.activation.update
        self._filter = cbf.filter
        self.constraints = constraints

    def _rows(self, values: np.ndarray) -> np.ndarray:
        """
        Choose the QP's rows: the latched activation, or its barrier of smallest h.

        :param values: h_i(x) of every barrier (m,).
        :return: the boolean mask of the rows to enforce.
        """
        enforced = self._latch(values)
        if self.constraints is ConstraintRule.ALL or not enforced.any():
            return enforced
        closest = np.zeros_like(enforced)
        closest[np.flatnonzero(enforced)[np.argmin(values[enforced])]] = True
        return closest

    @classmethod
    def from_scenario(
        cls,
        scenario: Scenario,
        *,
        alpha: float,
        velocity_scale: float = DEFAULT_VELOCITY_SCALE,
        check_tolerance: float = DEFAULT_CHECK_TOLERANCE,
        solver: SolverKind | str = DEFAULT_SOLVER,
        issf_epsilon: float | None = None,
        disturbance_margin: float = 0.0,
        constraints: ConstraintRule = ConstraintRule.ALL,
    ) -> SafetyStage:
        """
        Build the filter of a scenario's safe set (the parameters are CbfSafetyFilter's).

        :param scenario: the validated scenario.
        :param alpha: the CBF gain (1/s).
        :param velocity_scale: the velocity unit the QP is solved in (m/s).
        :param check_tolerance: the largest constraint violation accepted (m/s).
        :param solver: the QP backend asked first.
        :param issf_epsilon: the ISSf term's epsilon (s/m), None: off.
        :param disturbance_margin: the bounded-disturbance margin (m/s), 0: off.
        :param constraints: every enforced barrier, or only the closest (smallest h).
        :return: the stage.
        """
        safe_set = SafeSet.from_scenario(scenario)
        cbf = CbfSafetyFilter(
            safe_set.size,
            alpha=alpha,
            velocity_scale=velocity_scale,
            check_tolerance=check_tolerance,
            solver=solver,
            issf_epsilon=issf_epsilon,
            disturbance_margin=disturbance_margin,
        )
        return cls(safe_set, cbf, constraints=constraints)

    @property
    def alpha(self) -> float:
        """:return: the CBF gain in effect (1/s)."""
        return self.cbf.alpha

    @alpha.setter
    def alpha(self, alpha: float) -> None:
        self.cbf.alpha = alpha  # validating setter; the next tick's QP uses it

    @property
    def solver(self) -> SolverId:
        """:return: the QP backend asked first."""
        return self.cbf.solver

    def __call__(self, position: np.ndarray, desired: ArrayLike3) -> SafetyOutput:
        """
        Filter: barriers at the tip, the depth latch, then the QP.

        :param position: the tip position x (m), (3,).
        :param desired: the desired velocity (m/s), (3,).
        :return: the filter's result and the barrier values.
        """
        values, gradients = self._evaluate(position)
        return self._filter(desired, values, gradients, self._rows(values)), values

    def observe(self, position: np.ndarray) -> np.ndarray:
        """
        Evaluate the barriers and update the depth latch without filtering (a hold's tick).

        :param position: the tip position x (m), (3,).
        :return: the barrier values (m,).
        """
        values, _ = self._evaluate(position)
        self._latch(values)
        return values


class ControllerStage:
    """The velocity controller's tick: joint state and safe velocity -> the limited effort."""

    def __init__(self, robot: EndoscopeRobot, kd: Sequence[float]) -> None:
        """
        Control a robot.

        :param robot: its kinematics (the Jacobian) and joint limits.
        :param kd: per-joint damping gains [N s/m, N m s/rad, N m s/rad].
        """
        self.controller = VelocityController(robot, kd)
        self.limits = robot.parameters.joint_limits
        self._effort = self.controller.effort

    @property
    def kd(self) -> np.ndarray:
        """:return: a copy of the gains in effect."""
        return self.controller.kd

    @kd.setter
    def kd(self, kd: Sequence[float]) -> None:
        self.controller.kd = kd  # validating setter; the next tick uses it

    def __call__(self, joint_positions: np.ndarray, joint_velocities: np.ndarray,
                 safe_velocity: ArrayLike3) -> tuple[np.ndarray, bool]:
        """
        Compute ``u = -kd J^+(q) (x' - xs')`` through the joint limiter.

        :param joint_positions: q [m, rad, rad].
        :param joint_velocities: q' [m/s, rad/s, rad/s].
        :param safe_velocity: xs' (m/s); :data:`esd_ros.core.defaults.ZERO_VELOCITY` brakes.
        :return: the efforts [N, N m, N m] and whether a joint limit changed any of them.
        """
        return guard_effort(
            joint_positions, joint_velocities,
            self._effort(joint_positions, joint_velocities, safe_velocity),
            self.limits,
        )


class PlantStage:
    """The plant's tick: the measured state, and one step with a held effort."""

    def __init__(self, plant: EndoscopePlant) -> None:
        """
        Wrap a plant.

        :param plant: the simulated endoscope.
        """
        self.plant = plant
        self.step = plant.step

    @classmethod
    def at_start(
        cls,
        scenario: Scenario,
        period_ns: int,
        disturbance: DisturbanceSpec | None = None,
        robot: JointLimitedRobot | None = None,
    ) -> PlantStage:
        """
        Put the endoscope at rest at the scenario's start, with its joint limits.

        :param scenario: the validated scenario (its ``start`` tip position).
        :param period_ns: the integration period (ns).
        :param disturbance: the disturbance (None or a zero one: the nominal plant).
        :param robot: the robot (default: a JointLimitedRobot of the default parameters).
        :return: the stage.
        :raises UnreachableError: when the start is outside the workspace.
        """
        robot = robot if robot is not None else JointLimitedRobot()
        model = None
        if disturbance is not None and not disturbance.is_zero:
            model = Disturbance(disturbance, seconds(period_ns))
        return cls(EndoscopePlant.at_tip_position(scenario.start, period_ns, robot,
                                                  disturbance=model))

    @property
    def state(self) -> PlantState:
        """:return: the measured state at the current tick."""
        return self.plant.state

    def __call__(self, effort: ArrayLike3) -> PlantState:
        """
        Step one period with the effort held.

        :param effort: joint efforts [N, N m, N m], finite.
        :return: the new state.
        """
        return self.step(effort)


# Everything one control tick computed from one plant state: (p_ref (m), xd' (m/s), the safety
# filter's result, h_i(x) (m,), the limited effort: the plant's next command).
TickOutput = tuple[np.ndarray, np.ndarray, FilterResult, np.ndarray, np.ndarray]


class ControlTick:
    """planner -> safety filter -> velocity controller on one plant state (stages fixed)."""

    def __init__(self, planner: PlannerStage, safety: SafetyStage, controller: ControllerStage,
                 start_ns: int) -> None:
        """
        Chain the stages.

        :param planner: the planner stage.
        :param safety: the safety stage.
        :param controller: the controller stage.
        :param start_ns: the time of the run's first state (path time 0), ns.
        """
        self.planner = planner
        self.safety = safety
        self.controller = controller
        self.start_ns = start_ns
        self._plan, self._filter, self._control = (planner.__call__, safety.__call__,
                                                   controller.__call__)

    def __call__(self, state: PlantState) -> TickOutput:
        """
        Compute one tick, as the node graph does on the state's messages.

        :param state: the plant's measured state.
        :return: what each stage computed.
        """
        position = state.tip_position
        reference, desired = self._plan(seconds(state.time_ns - self.start_ns), position)
        result, values = self._filter(position, desired)
        effort, _ = self._control(state.joint_positions, state.joint_velocities,
                                  result.safe_velocity)
        return reference, desired, result, values, effort


class ClosedLoop:
    """A control tick closed through the plant."""

    def __init__(self, control: ControlTick, plant: PlantStage) -> None:
        """
        Close the loop.

        :param control: planner, filter and controller.
        :param plant: the plant.
        """
        self.control = control
        self.plant = plant
        self._control = control.__call__
        self._plant, self._step = plant.plant, plant.step

    @property
    def state(self) -> PlantState:
        """:return: the plant's current measured state."""
        return self.plant.state

    def tick(self, *, step: bool = True) -> tuple[PlantState, TickOutput]:
        """
        Run one tick: the control on the current state, then (unless told not to) the step.

        :param step: apply the effort (False: the final tick, whose command is not applied).
        :return: the state the tick computed from, and what it computed.
        """
        state = self._plant.state
        output = self._control(state)
        if step:
            self._step(output[-1])
        return state, output

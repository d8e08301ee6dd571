"""
The simulated endoscope: joint state, fixed-rate integration and everything it measures.

Shared by the endoscope_plant node and the pure-numpy closed loop, so both integrate the same
floats in the same order.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
import math

import numpy as np

from esd_ros.model.disturbance import Disturbance
from esd_ros.model.robot import EndoscopeRobot
from esd_ros.model.timebase import seconds

JOINT_COUNT = 3


def tip_angular_velocity(q: Sequence[float], qd: Sequence[float]) -> np.ndarray:
    """
    Angular velocity of the tip frame ``Rx(theta2) Ry(theta3)`` in base_link.

    :param q: joint positions [m, rad, rad].
    :param qd: joint velocities [m/s, rad/s, rad/s].
    :return: omega = theta2' e_x + theta3' Rx(theta2) e_y (rad/s).
    """
    theta2 = q[1]
    return np.array(
        (qd[1], qd[2] * math.cos(theta2), qd[2] * math.sin(theta2)), dtype=float
    )


@dataclass(frozen=True)
class PlantState:
    """What the plant measures at one tick (the content of its state messages)."""

    tick: int
    time_ns: int
    joint_positions: np.ndarray      # [m, rad, rad], as measured (with any sensor noise)
    joint_velocities: np.ndarray     # [m/s, rad/s, rad/s], as measured
    applied_effort: np.ndarray       # [N, N m, N m] the joints felt over the tick that led here
    tip_position: np.ndarray         # m, FK(q) of the true q (an external tracker's view)
    tip_quaternion: tuple[float, float, float, float]  # (x, y, z, w)
    tip_velocity: np.ndarray         # m/s, J(q) q'
    tip_angular_velocity: np.ndarray  # rad/s


class EndoscopePlant:
    """Integrates the endoscope dynamics at a fixed period with zero-order-hold efforts."""

    def __init__(
        self,
        robot: EndoscopeRobot,
        joint_positions: Sequence[float],
        period_ns: int,
        *,
        joint_velocities: Sequence[float] = (0.0, 0.0, 0.0),
        disturbance: Disturbance | None = None,
    ) -> None:
        """
        Create the plant at a joint state.

        :param robot: kinematics and dynamics.
        :param joint_positions: initial q [m, rad, rad].
        :param period_ns: integration period (ns).
        :param joint_velocities: initial q' [m/s, rad/s, rad/s].
        :param disturbance: external torque, hysteresis, delay and sensor noise (None: nominal).
        """
        if period_ns <= 0:
            raise ValueError(f'plant period must be > 0 ns, got {period_ns}')
        self._robot = robot
        self._q = np.array(joint_positions, dtype=float)
        self._qd = np.array(joint_velocities, dtype=float)
        if self._q.shape != (JOINT_COUNT,) or self._qd.shape != (JOINT_COUNT,):
            raise ValueError('joint positions and velocities must have 3 entries each')
        self._period_ns = period_ns
        self._dt = seconds(period_ns)
        self._tick = 0
        self._effort = np.zeros(JOINT_COUNT)
        self._state: PlantState | None = None
        self._disturbance = disturbance

    @classmethod
    def at_tip_position(
        cls,
        tip_position: Sequence[float],
        period_ns: int,
        robot: EndoscopeRobot | None = None,
        *,
        disturbance: Disturbance | None = None,
    ) -> EndoscopePlant:
        """
        Create a plant at rest with its tip at a given position (inverse kinematics).

        :param tip_position: (x, y, z) in m.
        :param period_ns: integration period (ns).
        :param robot: the robot (default parameters if None).
        :param disturbance: see :meth:`__init__`.
        :return: the plant.
        :raises UnreachableError: when the position is outside the workspace.
        """
        robot = robot or EndoscopeRobot()
        return cls(
            robot, robot.inverse_kinematics(tip_position), period_ns, disturbance=disturbance
        )

    @property
    def robot(self) -> EndoscopeRobot:
        """:return: the robot model."""
        return self._robot

    @property
    def tick(self) -> int:
        """:return: number of steps taken (0 = initial state)."""
        return self._tick

    @property
    def time_ns(self) -> int:
        """:return: simulated time of the current state (ns)."""
        return self._tick * self._period_ns

    @property
    def period_ns(self) -> int:
        """:return: the integration period (ns)."""
        return self._period_ns

    @property
    def state(self) -> PlantState:
        """:return: the measured state at the current tick (computed once per tick)."""
        if self._state is None:
            q, qd = self._q, self._qd
            measured_q, measured_qd = q, qd
            if self._disturbance is not None:
                measured_q, measured_qd = self._disturbance.measure(q, qd)
            self._state = PlantState(
                tick=self._tick,
                time_ns=self.time_ns,
                joint_positions=measured_q.copy(),
                joint_velocities=measured_qd.copy(),
                applied_effort=self._effort.copy(),
                tip_position=self._robot.forward_kinematics(q),
                tip_quaternion=self._robot.tip_quaternion(q),
                tip_velocity=self._robot.jacobian(q) @ qd,
                tip_angular_velocity=tip_angular_velocity(q, qd),
            )
        return self._state

    def step(self, effort: Sequence[float]) -> PlantState:
        """
        Advance one period with a constant effort.

        :param effort: joint efforts [N, N m, N m], already validated finite.
        :return: the new state.
        """
        self._effort = np.array(effort, dtype=float)
        if self._disturbance is not None:
            self._effort = self._disturbance.applied_effort(self._effort, seconds(self.time_ns))
        self._q, self._qd = self._robot.step(self._q, self._qd, self._effort, self._dt)
        self._tick += 1
        self._state = None
        return self.state

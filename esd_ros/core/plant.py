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

from esd_ros.core.disturbance import Disturbance
from esd_ros.core.robot import ArrayLike3, EndoscopeRobot
from esd_ros.core.timebase import seconds

JOINT_COUNT = 3


def tip_angular_velocity(q: Sequence[float], qd: Sequence[float]) -> np.ndarray:
    """
    Angular velocity of the tip frame ``Rx(theta2) Ry(theta3)`` in base_link.

    :param q: joint positions [m, rad, rad].
    :param qd: joint velocities [m/s, rad/s, rad/s].
    :return: omega = theta2' e_x + theta3' Rx(theta2) e_y (rad/s).
    """
    return np.array(_angular_velocity(q[1], qd[1], qd[2]), dtype=float)


def _angular_velocity(theta2: float, theta2_rate: float, theta3_rate: float,
                      ) -> tuple[float, float, float]:
    """
    Evaluate :func:`tip_angular_velocity` on floats.

    :param theta2: theta2 (rad).
    :param theta2_rate: theta2' (rad/s).
    :param theta3_rate: theta3' (rad/s).
    :return: omega (rad/s).
    """
    return (theta2_rate, theta3_rate * math.cos(theta2), theta3_rate * math.sin(theta2))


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


_new_object = object.__new__


def _make_state(
    tick: int,
    time_ns: int,
    joint_positions: np.ndarray,
    joint_velocities: np.ndarray,
    applied_effort: np.ndarray,
    tip_position: np.ndarray,
    tip_quaternion: tuple[float, float, float, float],
    tip_velocity: np.ndarray,
    tip_angular_velocity: np.ndarray,
) -> PlantState:
    """
    Build a :class:`PlantState` without the frozen dataclass ``__init__``.

    That ``__init__`` sets every field through ``object.__setattr__`` (~0.9 us for the nine, at
    1 kHz); filling the instance dict directly gives the same object (PlantState has no
    ``__post_init__``; a test checks the result equals the constructor's).

    :param tick: see :class:`PlantState`, field by field.
    :param time_ns: simulated time (ns).
    :param joint_positions: measured q.
    :param joint_velocities: measured q'.
    :param applied_effort: the effort the joints felt.
    :param tip_position: FK(q).
    :param tip_quaternion: tip orientation (x, y, z, w).
    :param tip_velocity: J(q) q'.
    :param tip_angular_velocity: omega.
    :return: the state.
    """
    state = _new_object(PlantState)
    state.__dict__.update(
        tick=tick, time_ns=time_ns, joint_positions=joint_positions,
        joint_velocities=joint_velocities, applied_effort=applied_effort,
        tip_position=tip_position, tip_quaternion=tip_quaternion, tip_velocity=tip_velocity,
        tip_angular_velocity=tip_angular_velocity,
    )
    return state


class EndoscopePlant:
    """Integrates the endoscope dynamics at a fixed period with zero-order-hold efforts."""

    def __init__(
        self,
        robot: EndoscopeRobot,
        joint_positions: Sequence[float] | np.ndarray,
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
        q = np.array(joint_positions, dtype=float)
        qd = np.array(joint_velocities, dtype=float)
        if q.shape != (JOINT_COUNT,) or qd.shape != (JOINT_COUNT,):
            raise ValueError('joint positions and velocities must have 3 entries each')
        # The true joint state as Python floats: the 1 kHz step and the state's kinematics run
        # on floats (numpy costs ~0.5 us per operation on 3 elements).
        self._q: Sequence[float] = q.tolist()
        self._qd: Sequence[float] = qd.tolist()
        self._period_ns = period_ns
        self._dt = seconds(period_ns)
        self._tick = 0
        # Replaced (never changed in place) every step, so the state can hand it out uncopied.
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
    def true_joint_velocities(self) -> Sequence[float]:
        """:return: the true q' (no sensor noise): what the drive's own brake acts on."""
        return self._qd

    @property
    def state(self) -> PlantState:
        """:return: the measured state at the current tick (computed once per tick)."""
        if self._state is None:
            q, qd = self._q, self._qd
            d1, t2, t3 = q
            v0, v1, v2 = qd
            if self._disturbance is None:
                measured_q, measured_qd = np.array(q), np.array(qd)
            else:
                # Fresh arrays in, so what comes back is the state's own (no copy needed).
                measured_q, measured_qd = self._disturbance.measure(np.array(q), np.array(qd))
            position, quaternion, velocity = self._robot._tip_motion(d1, t2, t3, v0, v1, v2)
            self._state = _make_state(
                self._tick, self._tick * self._period_ns, measured_q, measured_qd, self._effort,
                np.array(position), quaternion, np.array(velocity),
                np.array(_angular_velocity(t2, v1, v2)),
            )
        return self._state

    def step(self, effort: ArrayLike3) -> PlantState:
        """
        Advance one period with a constant effort.

        :param effort: joint efforts [N, N m, N m], already validated finite.
        :return: the new state.
        :raises ValueError: if the effort does not have 3 entries.
        """
        applied = np.array(effort, dtype=float)
        if self._disturbance is not None:
            applied = self._disturbance.applied_effort(applied, seconds(self.time_ns))
        if applied.shape != (JOINT_COUNT,):
            raise ValueError(f'effort must have {JOINT_COUNT} entries, got shape {applied.shape}')
        self._effort = applied
        # The robot's float path (what its public step() validates into): JointLimitedRobot
        # adds its limits there, so node, sim and robot.step() integrate the same floats.
        self._q, self._qd = self._robot._step_floats(
            self._q, self._qd, applied.tolist(), self._dt
        )
        self._tick += 1
        self._state = None
        return self.state

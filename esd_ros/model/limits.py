"""
Joint limit enforcement: position, velocity and effort limits of the endoscope's joints.

The numbers are :class:`esd_ros.model.robot.JointLimits` (the same as the ``<limit>`` tags of
``urdf/esd_endoscope.urdf``: d1 in [-0.02, 0.06] m, 0.05 m/s, 1 N; theta2 and theta3 in
[-1.4, 1.4] rad, 2 rad/s, 0.1 N m). Two places enforce them, as on a real robot:

* the controller side (:func:`guard_effort`, called by the velocity_controller node and the
  pure-numpy loop right after the control law): no effort component pushes a joint further
  past a position limit or accelerates it beyond its velocity limit, and every component is
  saturated to the effort limit;
* the plant side (:class:`JointLimitedRobot`, the endoscope_plant node's and the pure-numpy
  loop's robot): the actuator saturates the effort (:func:`saturate_effort`), the velocity is
  clipped to the limit and the joint stops at its hard stops (:func:`enforce_state`).

Inside the limits every function returns its input values unchanged (the same floats), so a run
that reaches no limit, like every paper scenario, is bit for bit the run without them.
Pure numpy: no ROS.
"""

from __future__ import annotations

import numpy as np

from esd_ros.model.robot import ArrayLike3, EndoscopeRobot, JointLimits, RobotParameters

JOINT_COUNT = 3


def saturate_effort(
    effort: ArrayLike3, limits: JointLimits
) -> tuple[np.ndarray, bool]:
    """
    Saturate each effort to its joint's limit, ``|u_i| <= effort_i``.

    :param effort: joint efforts [N, N m, N m], finite.
    :param limits: the joint limits.
    :return: the saturated efforts and whether any component was changed.
    """
    values = [float(u) for u in effort]
    engaged = False
    for i, bound in enumerate(limits.effort):
        if values[i] > bound:
            values[i], engaged = bound, True
        elif values[i] < -bound:
            values[i], engaged = -bound, True
    return np.array(values), engaged


def guard_effort(
    q: ArrayLike3, qd: ArrayLike3, effort: ArrayLike3, limits: JointLimits
) -> tuple[np.ndarray, bool]:
    """
    Limit a commanded effort the way a joint limiter in the controller does.

    A component is zeroed when it pushes a joint at or beyond a position limit further out
    (``q_i >= upper_i`` and ``u_i > 0``, or ``q_i <= lower_i`` and ``u_i < 0``), or when it
    pushes a joint at or beyond its velocity limit faster in the same direction
    (``|qd_i| >= velocity_i`` and ``u_i qd_i > 0``); then every component is saturated to the
    effort limit. Nothing brakes actively: the plant's hard stops end a coast past a limit.

    :param q: joint positions [m, rad, rad].
    :param qd: joint velocities [m/s, rad/s, rad/s].
    :param effort: the control law's efforts [N, N m, N m], finite.
    :param limits: the joint limits.
    :return: the efforts to send and whether a limit changed any component.
    """
    values = [float(u) for u in effort]
    engaged = False
    for i in range(JOINT_COUNT):
        position, velocity, u = float(q[i]), float(qd[i]), values[i]
        outward = (position >= limits.upper[i] and u > 0.0) or (
            position <= limits.lower[i] and u < 0.0
        )
        overspeed = abs(velocity) >= limits.velocity[i] and u * velocity > 0.0
        if outward or overspeed:
            values[i], engaged = 0.0, True
    saturated, clipped = saturate_effort(values, limits)
    return saturated, engaged or clipped


def enforce_state(
    q_before: ArrayLike3,
    q: ArrayLike3,
    qd: ArrayLike3,
    dt: float,
    limits: JointLimits,
) -> tuple[np.ndarray, np.ndarray, bool]:
    """
    Apply the velocity limit and the hard stops to the state after one integration step.

    A velocity beyond its limit is clipped to it and that joint's position is re-integrated
    with the clipped velocity (semi-implicit Euler: ``q+ = q + dt qd+``); a position beyond a
    hard stop is put on the stop and the velocity into the stop is removed (an inelastic stop).

    :param q_before: joint positions at the start of the step.
    :param q: joint positions after the step.
    :param qd: joint velocities after the step.
    :param dt: the step length (s).
    :param limits: the joint limits.
    :return: the limited (positions, velocities) and whether any limit acted.
    """
    positions = [float(v) for v in q]
    velocities = [float(v) for v in qd]
    engaged = False
    for i in range(JOINT_COUNT):
        bound = limits.velocity[i]
        if abs(velocities[i]) > bound:
            velocities[i] = bound if velocities[i] > 0.0 else -bound
            positions[i] = float(q_before[i]) + dt * velocities[i]
            engaged = True
        if positions[i] > limits.upper[i]:
            positions[i], engaged = limits.upper[i], True
            velocities[i] = min(velocities[i], 0.0)
        elif positions[i] < limits.lower[i]:
            positions[i], engaged = limits.lower[i], True
            velocities[i] = max(velocities[i], 0.0)
    return np.array(positions), np.array(velocities), engaged


class JointLimitedRobot(EndoscopeRobot):
    """The endoscope whose integration step respects its joint limits (what a plant simulates)."""

    def __init__(self, parameters: RobotParameters | None = None) -> None:
        """
        Create the model.

        :param parameters: robot parameters (their ``joint_limits`` are enforced); defaults.
        """
        super().__init__(parameters)
        self._limits = self.parameters.joint_limits
        self.limit_events = 0  # steps in which a limit acted (effort, velocity or stop)

    @property
    def limits(self) -> JointLimits:
        """:return: the enforced joint limits."""
        return self._limits

    def step(self, q: ArrayLike3, qd: ArrayLike3, tau: ArrayLike3, dt: float,
             ) -> tuple[np.ndarray, np.ndarray]:
        """
        Advance one step with the actuator's effort saturation, velocity limit and hard stops.

        :param q: joint positions ``(d1, theta2, theta3)``.
        :param qd: joint velocities.
        :param tau: joint force / torques held over the step (saturated here).
        :param dt: step length in s (> 0).
        :return: ``(q+, qd+)`` within the limits.
        """
        effort, saturated = saturate_effort(tau, self._limits)
        q_next, qd_next = super().step(q, qd, effort, dt)
        q_next, qd_next, stopped = enforce_state(q, q_next, qd_next, dt, self._limits)
        if saturated or stopped:
            self.limit_events += 1
        return q_next, qd_next


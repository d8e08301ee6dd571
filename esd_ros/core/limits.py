"""
Joint limit enforcement: position, velocity and effort limits of the endoscope's joints.

The numbers are :class:`esd_ros.core.robot.JointLimits` (the same as the ``<limit>`` tags of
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

from collections.abc import Sequence

import numpy as np

from esd_ros.core.robot import (
    ArrayLike3,
    EndoscopeRobot,
    JointLimits,
    RobotParameters,
    _as_float3,
)

JOINT_COUNT = 3


def _saturate(values: Sequence[float], bounds: Sequence[float]) -> tuple[list[float], bool]:
    """
    Saturate efforts, ``|u_i| <= bound_i``, on floats.

    :param values: efforts (3 floats).
    :param bounds: the effort limits.
    :return: the saturated efforts and whether any component was changed.
    """
    u0, u1, u2 = values
    b0, b1, b2 = bounds
    if -b0 <= u0 <= b0 and -b1 <= u1 <= b1 and -b2 <= u2 <= b2:
        return [u0, u1, u2], False  # the common case, decided in one expression
    saturated = []
    engaged = False
    for value, bound in zip(values, bounds, strict=True):
        if value > bound:
            value, engaged = bound, True
        elif value < -bound:
            value, engaged = -bound, True
        saturated.append(value)
    return saturated, engaged


def saturate_effort(
    effort: ArrayLike3, limits: JointLimits
) -> tuple[np.ndarray, bool]:
    """
    Saturate each effort to its joint's limit, ``|u_i| <= effort_i``.

    :param effort: joint efforts [N, N m, N m], finite.
    :param limits: the joint limits.
    :return: the saturated efforts and whether any component was changed.
    :raises ValueError: if the effort does not hold 3 numbers.
    """
    values, engaged = _saturate(_as_float3(effort, 'effort'), limits.effort)
    return np.array(values), engaged


def _guard(q: Sequence[float], qd: Sequence[float], efforts: Sequence[float],
           limits: JointLimits) -> tuple[list[float], bool]:
    """
    Apply :func:`guard_effort` on floats.

    :param q: joint positions (3 floats).
    :param qd: joint velocities (3 floats).
    :param efforts: the control law's efforts (3 floats).
    :param limits: the joint limits.
    :return: the efforts to send and whether a limit changed any component.
    """
    (q0, q1, q2), (v0, v1, v2), (u0, u1, u2) = q, qd, efforts
    (l0, l1, l2), (h0, h1, h2) = limits.lower, limits.upper
    (s0, s1, s2), (b0, b1, b2) = limits.velocity, limits.effort
    # The common case in one expression: strictly inside the position and velocity limits and
    # within the effort limit, where the loop below changes nothing (NaN fails and goes there).
    if (l0 < q0 < h0 and l1 < q1 < h1 and l2 < q2 < h2
            and abs(v0) < s0 and abs(v1) < s1 and abs(v2) < s2
            and -b0 <= u0 <= b0 and -b1 <= u1 <= b1 and -b2 <= u2 <= b2):
        return [u0, u1, u2], False
    kept = []
    zeroed = False
    for position, velocity, value, lower, upper, speed in zip(
        q, qd, efforts, limits.lower, limits.upper, limits.velocity, strict=True
    ):
        outward = (position >= upper and value > 0.0) or (position <= lower and value < 0.0)
        overspeed = abs(velocity) >= speed and value * velocity > 0.0
        if outward or overspeed:
            value, zeroed = 0.0, True
        kept.append(value)
    # A zeroed effort is within its limit: saturating after zeroing changes nothing there.
    guarded, saturated = _saturate(kept, limits.effort)
    return guarded, zeroed or saturated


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
    :raises ValueError: if an argument does not hold 3 numbers.
    """
    values, engaged = _guard(_as_float3(q, 'q'), _as_float3(qd, 'qd'),
                             _as_float3(effort, 'effort'), limits)
    return np.array(values), engaged


def _enforce(
    q_before: Sequence[float],
    q: Sequence[float],
    qd: Sequence[float],
    dt: float,
    limits: JointLimits,
) -> tuple[list[float], list[float], bool]:
    """
    Apply :func:`enforce_state` on floats.

    :param q_before: joint positions at the start of the step (3 floats).
    :param q: joint positions after the step (3 floats).
    :param qd: joint velocities after the step (3 floats).
    :param dt: the step length (s).
    :param limits: the joint limits.
    :return: the limited (positions, velocities) and whether any limit acted.
    """
    (q0, q1, q2), (v0, v1, v2) = q, qd
    (l0, l1, l2), (h0, h1, h2) = limits.lower, limits.upper
    s0, s1, s2 = limits.velocity
    # The common case in one expression (see _guard).
    if (abs(v0) <= s0 and abs(v1) <= s1 and abs(v2) <= s2
            and l0 <= q0 <= h0 and l1 <= q1 <= h1 and l2 <= q2 <= h2):
        return [q0, q1, q2], [v0, v1, v2], False
    positions = []
    velocities = []
    engaged = False
    for before, position, velocity, lower, upper, speed in zip(
        q_before, q, qd, limits.lower, limits.upper, limits.velocity, strict=True
    ):
        if abs(velocity) > speed:
            velocity = speed if velocity > 0.0 else -speed
            position = before + dt * velocity
            engaged = True
        if position > upper:
            position, engaged = upper, True
            velocity = min(velocity, 0.0)
        elif position < lower:
            position, engaged = lower, True
            velocity = max(velocity, 0.0)
        positions.append(position)
        velocities.append(velocity)
    return positions, velocities, engaged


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
    :raises ValueError: if an argument does not hold 3 numbers.
    """
    positions, velocities, engaged = _enforce(
        _as_float3(q_before, 'q_before'), _as_float3(q, 'q'), _as_float3(qd, 'qd'), dt, limits
    )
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

    def _step_floats(
        self,
        q: Sequence[float],
        qd: Sequence[float],
        tau: Sequence[float],
        dt: float,
    ) -> tuple[Sequence[float], Sequence[float]]:
        """
        Advance one step with the actuator's effort saturation, velocity limit and hard stops.

        :meth:`step` (the public, validating entry) and the plant's fast path both integrate
        through this.

        :param q: joint positions ``(d1, theta2, theta3)``, floats.
        :param qd: joint velocities, floats.
        :param tau: joint force / torques held over the step (saturated here), floats.
        :param dt: step length in s, finite and > 0.
        :return: ``(q+, qd+)`` within the limits, as floats.
        """
        limits = self._limits
        effort, saturated = _saturate(tau, limits.effort)
        q_next, qd_next = EndoscopeRobot._step_floats(self, q, qd, effort, dt)
        positions, velocities, stopped = _enforce(q, q_next, qd_next, dt, limits)
        if saturated or stopped:
            self.limit_events += 1
        return positions, velocities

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
        return super().step(q, qd, tau, dt)  # validates, then integrates via _step_floats

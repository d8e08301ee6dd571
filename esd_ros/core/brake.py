"""
The brake every stage falls back to: fail safe means stopped, never coasting.

The plant has no friction, so zero effort keeps the joints at the velocity they had: a stalled
controller would let the tip coast into a tumor. Every fault is therefore answered with an active
brake, a joint damping effort ``tau = -K q'`` (saturated at the effort limits):

- the velocity controller, on a stale, invalid or foreign safe twist, tracks zero velocity:
  ``u = -kd J^+ x'`` (= ``-kd q'`` where J is regular), with its own gains;
- the plant (like a robot's drive) brakes on its own whenever it holds no fresh command, with
  :data:`esd_ros.core.controller.DEFAULT_KD` scaled to be stable at its rate.

The brake's deceleration: the joint velocities decay like ``exp(-lambda t)`` with ``lambda`` the
eigenvalues of ``M^-1 K`` (127-455 1/s for the default gains over the operating box, see
:mod:`esd_ros.core.bounds`) until an effort limit saturates. :func:`stopping_distance` bounds
how far the tip travels from the moment a fault starts.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from esd_ros.core.bounds import stable_gains, velocity_loop_rates
from esd_ros.core.controller import DEFAULT_KD
from esd_ros.core.robot import JointLimits


class JointBrake:
    """Joint damping brake ``tau = -K q'``, saturated at the joints' effort limits."""

    def __init__(self, gains: Sequence[float], limits: JointLimits) -> None:
        """
        Create the brake.

        :param gains: per-joint damping [N s/m, N m s/rad, N m s/rad], each > 0.
        :param limits: the joints' limits (effort).
        :raises ValueError: for gains that are not three numbers > 0.
        """
        self.gains = tuple(float(gain) for gain in gains)
        if len(self.gains) != 3 or not all(gain > 0.0 for gain in self.gains):
            raise ValueError(f'brake gains must be 3 numbers > 0, got {list(gains)!r}')
        self._negative = tuple(-gain for gain in self.gains)
        self._effort_limits = tuple(limits.effort)

    @classmethod
    def for_rate(cls, rate_hz: float, limits: JointLimits) -> JointBrake:
        """
        Make the plant's brake: the default gains, scaled to stay stable at a rate.

        :param rate_hz: the plant's integration rate (Hz).
        :param limits: the joints' limits.
        :return: the brake.
        """
        return cls(stable_gains(DEFAULT_KD, rate_hz), limits)

    def effort(self, joint_velocities: Sequence[float]) -> tuple[float, float, float]:
        """
        Give the braking effort.

        :param joint_velocities: q' [m/s, rad/s, rad/s].
        :return: saturated efforts [N, N m, N m].
        """
        v0, v1, v2 = joint_velocities
        k0, k1, k2 = self._negative
        e0, e1, e2 = self._effort_limits
        return (min(e0, max(-e0, k0 * v0)), min(e1, max(-e1, k1 * v1)),
                min(e2, max(-e2, k2 * v2)))

    def decay_rates(self) -> tuple[float, float]:
        """:return: the slowest and fastest velocity decay rate over the operating box (1/s)."""
        rates = velocity_loop_rates(self.gains)
        return rates.minimum, rates.maximum


@dataclass(frozen=True)
class StoppingBound:
    """How far the tip can go after a fault begins, and what that costs a barrier."""

    detect_s: float          # time until a stage brakes (s)
    coast_m: float           # distance at most covered before it does (m)
    brake_m: float           # distance at most covered while braking (m)

    @property
    def total_m(self) -> float:
        """:return: the whole stopping distance (m)."""
        return self.coast_m + self.brake_m


def stopping_distance(tip_speed: float, detect_s: float, decay_rate: float) -> StoppingBound:
    """
    Bound the tip's travel after a fault.

    Until the fault is detected the tip keeps at most its speed (no effort accelerates it
    beyond what was commanded); then the brake's exponential decay adds at most
    ``speed / decay_rate`` (the integral of ``v exp(-lambda t)``).

    :param tip_speed: the tip's speed when the fault starts (m/s).
    :param detect_s: the longest time until a brake acts (s).
    :param decay_rate: the brake's slowest decay rate (1/s).
    :return: the bound.
    """
    return StoppingBound(detect_s, tip_speed * detect_s, tip_speed / decay_rate)

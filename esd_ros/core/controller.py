"""
The model-free velocity controller of the paper (eq. 24): ``u = -kd J^+(q) (x' - xs')``.

It uses no model term (no M, C or g): only the Jacobian to map the Cartesian velocity error into
joint space. ``kd`` is a diagonal gain, one entry per joint, because the joints have different
units (N s/m for the prismatic d1, N m s/rad for the bending joints).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from esd_ros.core.robot import ArrayLike3, EndoscopeRobot, _as_float3

JOINT_COUNT = 3
# det J = r lend cos(theta2) cos(theta3) (m^2): ~4.6e-4 in the cutting workspace, ~1e-5 at the
# joint limits; below this the Jacobian is treated as singular (pseudo-inverse).
SINGULAR_DETERMINANT = 1e-9
# Per-joint gains [N s/m, N m s/rad, N m s/rad]: about 200 1/s times the diagonal of M(q) in the
# cutting workspace, so the velocity loop converges at lambda ~ 130..400 1/s (eigenvalues of
# M^-1 kd there), far above any alpha the scenarios use (Theorem 3 needs lambda > alpha) and
# well inside the stability limit 2/dt of a 1 kHz zero-order-hold loop.
DEFAULT_KD: tuple[float, float, float] = (0.2, 4.5e-5, 1.2e-5)


class VelocityController:
    """Track a safe Cartesian tip velocity with joint efforts."""

    def __init__(self, robot: EndoscopeRobot, kd: Sequence[float]) -> None:
        """
        Create the controller.

        :param robot: kinematics (Jacobian) of the endoscope.
        :param kd: per-joint damping gains [N s/m, N m s/rad, N m s/rad], each >= 0 and finite.
        """
        self._robot = robot
        self.kd = kd

    @staticmethod
    def _validated_gains(kd: Sequence[float]) -> np.ndarray:
        gains = np.asarray(kd, dtype=float)
        if gains.shape != (JOINT_COUNT,) or not np.all(np.isfinite(gains)) or np.any(gains < 0):
            raise ValueError(f'kd must be {JOINT_COUNT} finite gains >= 0, got {list(kd)!r}')
        return gains

    @property
    def kd(self) -> np.ndarray:
        """:return: a copy of the per-joint gains."""
        return self._kd.copy()

    @kd.setter
    def kd(self, kd: Sequence[float]) -> None:
        self._kd = self._validated_gains(kd)
        self._negative_kd = tuple((-self._kd).tolist())

    def tip_velocity(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """
        Compute the measured tip velocity.

        :param q: joint positions.
        :param qd: joint velocities.
        :return: measured tip velocity ``x' = J(q) q'`` (m/s).
        """
        return self._robot.jacobian(q) @ np.asarray(qd, dtype=float)

    def effort(self, q: np.ndarray, qd: np.ndarray,
               safe_velocity: ArrayLike3) -> np.ndarray:
        """
        Joint efforts that drive the tip velocity towards the safe velocity.

        :param q: joint positions [m, rad, rad].
        :param qd: joint velocities [m/s, rad/s, rad/s].
        :param safe_velocity: xs', the safety filter's output (m/s).
        :return: efforts [N, N m, N m].
        """
        _, t2, t3 = _as_float3(q, 'q')
        v0, v1, v2 = _as_float3(qd, 'qd')
        s0, s1, s2 = _as_float3(safe_velocity, 'safe_velocity')
        rows = self._robot._jacobian_rows(t2, t3)
        (a, b, c), (d, e, f), (g, h, i) = rows
        # J q' - xs' on floats, each row's sum left to right.
        x = a * v0 + b * v1 + c * v2 - s0
        y = d * v0 + e * v1 + f * v2 - s1
        z = g * v0 + h * v1 + i * v2 - s2
        minor_a, minor_b, minor_c = e * i - f * h, d * i - f * g, d * h - e * g
        determinant = a * minor_a - b * minor_b + c * minor_c
        if abs(determinant) <= SINGULAR_DETERMINANT:
            joint_error = (np.linalg.pinv(np.array(rows)) @ np.array((x, y, z))).tolist()
        else:
            # J^-1 v by Cramer's rule (the SVD behind np.linalg.pinv costs ~30 us).
            joint_error = (
                (minor_a * x - (b * i - c * h) * y + (b * f - c * e) * z) / determinant,
                (-minor_b * x + (a * i - c * g) * y - (a * f - c * d) * z) / determinant,
                (minor_c * x - (a * h - b * g) * y + (a * e - b * d) * z) / determinant,
            )
        k0, k1, k2 = self._negative_kd
        return np.array((k0 * joint_error[0], k1 * joint_error[1], k2 * joint_error[2]))


"""
Barrier functions of the safe set (paper eq. 23) and which of them are enforced.

Every constraint is a sphere around a tumor centre ``P``:

* ``TUMOR`` (keep out of the margin sphere of radius ``r``): ``h(x) = ||x - P|| - r``,
  gradient ``(x - P) / ||x - P||``;
* ``DEPTH`` (stay inside an outer sphere of radius ``R`` around a removed tumor):
  ``h(x) = R - ||x - P||``, gradient ``-(x - P) / ||x - P||``.

``h >= 0`` is safe. A ``DEPTH`` constraint is only enforced from the first instant the tip is
inside the shell, then stays enforced (latched) until reset: before the tip reaches the shell,
enforcing it would drag the tip towards the tumor from anywhere in the workspace.

Units are metres throughout. Nothing here depends on ROS.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
import enum
import math
import numbers
from typing import Any

import numpy as np

SPACE_DIM = 3  # the tip moves in 3-D Cartesian space
TUMOR_LABEL_PREFIX = 'tumor/'
DEPTH_LABEL_PREFIX = 'depth/'
_ZERO_ROW = (0.0, 0.0, 0.0)


class ConstraintKind(enum.Enum):
    """What a barrier keeps the tip out of (``TUMOR``) or inside (``DEPTH``)."""

    TUMOR = 'tumor'  # keep out of a margin sphere
    DEPTH = 'depth'  # keep inside an outer sphere once entered


# Sign that turns ``||x - P|| - radius`` into ``h``: +1 keeps out, -1 keeps in.
_KIND_SIGN = {ConstraintKind.TUMOR: 1.0, ConstraintKind.DEPTH: -1.0}


@dataclass(frozen=True)
class BarrierSpec:
    """
    One spherical barrier.

    :param label: Unique name, ``'tumor/<tumor name>'`` or ``'depth/<tumor name>'``.
    :param kind: Keep-out (``TUMOR``) or keep-in (``DEPTH``).
    :param center: Sphere centre ``P`` in the base frame, m.
    :param radius: Sphere radius (margin ``r`` or shell radius ``R``), m, > 0.
    """

    label: str
    kind: ConstraintKind
    center: tuple[float, float, float]
    radius: float


class SafeSet:
    """
    An ordered set of spherical barriers, evaluated together.

    The order of :attr:`specs` is the row order of every array this class returns and of the
    constraint rows of the safety filter.
    """

    def __init__(self, specs: Sequence[BarrierSpec]) -> None:
        """
        Validate and store the barriers.

        :param specs: The barriers, in row order (may be empty).
        :raises TypeError: If an element is not a :class:`BarrierSpec` or has a wrong field type.
        :raises ValueError: If a label is empty or repeated, a centre is not 3 finite numbers or
            a radius is not finite and > 0.
        """
        specs = tuple(specs)
        seen: set[str] = set()
        for index, spec in enumerate(specs):
            _validate_spec(index, spec)
            if spec.label in seen:
                raise ValueError(f'barrier {index}: duplicate label {spec.label!r}')
            seen.add(spec.label)
        self._specs: tuple[BarrierSpec, ...] = specs
        self._labels: tuple[str, ...] = tuple(spec.label for spec in specs)
        count = len(specs)
        # Contiguous per-axis copies so that the single-sample and the vectorised paths run the
        # very same elementwise arithmetic and therefore agree bitwise.
        self._centers = np.array([spec.center for spec in specs], dtype=np.float64).reshape(
            count, SPACE_DIM
        )
        self._radii = np.array([spec.radius for spec in specs], dtype=np.float64)
        self._signs = np.array([_KIND_SIGN[spec.kind] for spec in specs], dtype=np.float64)
        self._rows = tuple(
            (*map(float, center), float(radius), float(sign))
            for center, radius, sign in zip(self._centers, self._radii, self._signs, strict=True)
        )
        self._is_depth = np.array(
            [spec.kind is ConstraintKind.DEPTH for spec in specs], dtype=bool
        )

    @classmethod
    def from_scenario(cls, scenario: Any) -> SafeSet:
        """
        Build the safe set of a scenario.

        Duck-typed: ``scenario.tumors`` is a sequence of objects with ``.name``, ``.center`` and
        ``.margin``; ``scenario.depth`` is ``None`` or has ``.tumor`` (a tumor name) and
        ``.radius``.

        :param scenario: The scenario (e.g. :class:`esd_ros.core.scenario.Scenario`).
        :return: One ``TUMOR`` barrier per tumor in file order, then the ``DEPTH`` barrier if any.
        :raises ValueError: If the depth shell names an unknown tumor, or a barrier is invalid.
        """
        specs: list[BarrierSpec] = []
        centers: dict[str, tuple[float, float, float]] = {}
        for tumor in scenario.tumors:
            center = _as_center(tumor.center)
            specs.append(
                BarrierSpec(
                    label=TUMOR_LABEL_PREFIX + str(tumor.name),
                    kind=ConstraintKind.TUMOR,
                    center=center,
                    radius=float(tumor.margin),
                )
            )
            centers[str(tumor.name)] = center
        depth = getattr(scenario, 'depth', None)
        if depth is not None:
            name = str(depth.tumor)
            if name not in centers:
                raise ValueError(
                    f'depth shell refers to unknown tumor {name!r} '
                    f'(known: {", ".join(sorted(centers)) or "none"})'
                )
            specs.append(
                BarrierSpec(
                    label=DEPTH_LABEL_PREFIX + name,
                    kind=ConstraintKind.DEPTH,
                    center=centers[name],
                    radius=float(depth.radius),
                )
            )
        return cls(specs)

    @property
    def specs(self) -> tuple[BarrierSpec, ...]:
        """:return: The barriers in row order."""
        return self._specs

    @property
    def labels(self) -> tuple[str, ...]:
        """:return: The barrier labels in row order."""
        return self._labels

    @property
    def size(self) -> int:
        """:return: The number of barriers ``m``."""
        return len(self._specs)

    @property
    def is_depth(self) -> np.ndarray:
        """:return: Boolean mask (m,), True for ``DEPTH`` rows (a copy)."""
        return self._is_depth.copy()

    def evaluate(self, position: Any) -> tuple[np.ndarray, np.ndarray]:
        """
        Barrier values and gradients at one tip position.

        Non-finite positions are not rejected: they give non-finite values and gradients, which
        the safety filter turns into a zero-velocity ``INVALID_INPUT`` hold.

        :param position: Tip position (3,), m.
        :return: ``(values, gradients)`` with shapes (m,) in m and (m, 3), unitless. Where the
            tip is exactly at a centre the direction is undefined and the gradient row is zero.
        :raises ValueError: If ``position`` does not have shape (3,).
        """
        point = np.asarray(position, dtype=np.float64)
        if point.shape != (SPACE_DIM,):
            raise ValueError(f'position must have shape (3,), got {point.shape}')
        # Plain floats: a handful of rows at 1 kHz, where numpy's per-call overhead dominates.
        # The same operations in the same order as values(), so both are bitwise equal.
        x, y, z = point.tolist()
        values = []
        components = []  # row-major (m, 3), built as one list: one array conversion
        for cx, cy, cz, radius, sign in self._rows:
            dx, dy, dz = x - cx, y - cy, z - cz
            distance = math.sqrt(dx * dx + dy * dy + dz * dz)
            values.append(sign * (distance - radius))
            # Zero where the distance is zero: any unit vector would be an arbitrary choice.
            if distance != 0.0:  # NaN divides, giving NaN
                components += (dx / distance * sign, dy / distance * sign, dz / distance * sign)
            else:
                components += _ZERO_ROW
        # Lists of floats (or empty) convert to float64 without a dtype argument (~40 ns less).
        return np.array(values), np.array(components).reshape(len(values), SPACE_DIM)

    def values(self, position: Any) -> np.ndarray:
        """
        Barrier values only, for one position or a whole trajectory.

        :param position: Tip position (3,) or positions (N, 3), m.
        :return: Values (m,) for a single position, (N, m) for N positions; m. Bitwise equal to
            the values of :meth:`evaluate` sample by sample.
        :raises ValueError: If ``position`` has neither shape (3,) nor (N, 3).
        """
        points = np.asarray(position, dtype=np.float64)
        single = points.ndim == 1
        if single:
            points = points[np.newaxis, :]
        if points.ndim != 2 or points.shape[1] != SPACE_DIM:
            raise ValueError(f'position must have shape (3,) or (N, 3), got {np.shape(position)}')
        # (N, 1) - (m,) broadcasts to (N, m) per axis: memory stays O(N m), not O(N m 3).
        dx = points[:, 0:1] - self._centers[:, 0]
        dy = points[:, 1:2] - self._centers[:, 1]
        dz = points[:, 2:3] - self._centers[:, 2]
        distance = np.sqrt(dx * dx + dy * dy + dz * dz)
        result = self._signs * (distance - self._radii)
        return result[0] if single else result


class ConstraintActivation:
    """
    Which constraints are enforced.

    ``TUMOR`` always; ``DEPTH`` from the first sample with ``h >= 0`` on (latched until
    :meth:`reset`).
    """

    def __init__(self, safe_set: SafeSet) -> None:
        """
        Start with every ``DEPTH`` constraint not yet entered (inactive).

        :param safe_set: The barriers whose activation is tracked.
        """
        self._is_depth = safe_set.is_depth
        self._entered = np.zeros(safe_set.size, dtype=bool)
        # The DEPTH rows not entered yet, and the current mask: update() only has to look at
        # those rows and copy the mask (numpy costs ~0.3 us per operation at this size).
        self._pending: list[int] = []
        self._active = self._is_depth.copy()
        self._sync()

    def _sync(self) -> None:
        """Recompute the pending rows and the active mask from the latches."""
        self._pending = np.flatnonzero(self._is_depth & ~self._entered).tolist()
        self._active = ~self._is_depth | self._entered

    def update(self, values: Any) -> np.ndarray:
        """
        Latch the ``DEPTH`` constraints the tip is now inside and return the active mask.

        A non-finite value never latches (``nan >= 0`` is false).

        :param values: Barrier values (m,) at the current sample, m.
        :return: Boolean mask (m,) of the constraints to enforce at this sample.
        :raises ValueError: If ``values`` does not have shape (m,).
        """
        current = np.asarray(values, dtype=np.float64)
        if current.shape != self._entered.shape:
            raise ValueError(
                f'values must have shape {self._entered.shape}, got {current.shape}'
            )
        if self._pending:
            entered = [row for row in self._pending if current[row] >= 0.0]
            if entered:
                self._entered[entered] = True
                self._sync()
        return self._active.copy()

    @property
    def active(self) -> np.ndarray:
        """:return: Boolean mask (m,) of the constraints currently enforced (a copy)."""
        return ~self._is_depth | self._entered

    def reset(self) -> None:
        """Forget every entry: ``DEPTH`` constraints are inactive again until re-entered."""
        self._entered[:] = False
        self._sync()


def activation_mask_over_time(safe_set: SafeSet, values_over_time: Any) -> np.ndarray:
    """
    Apply the :class:`ConstraintActivation` rule to a whole recorded trajectory at once.

    Equivalent to feeding every row to :meth:`ConstraintActivation.update` of a fresh instance.

    :param safe_set: The barriers.
    :param values_over_time: Barrier values (N, m), one row per sample in time order, m.
    :return: Boolean mask (N, m) of the constraints enforced at each sample.
    :raises ValueError: If ``values_over_time`` does not have shape (N, m).
    """
    values = np.asarray(values_over_time, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] != safe_set.size:
        raise ValueError(
            f'values_over_time must have shape (N, {safe_set.size}), got {values.shape}'
        )
    # The latch is a running OR over time of "inside the shell".
    entered = np.logical_or.accumulate(values >= 0.0, axis=0)
    is_depth = safe_set.is_depth
    return ~is_depth | (is_depth & entered)


def _as_center(center: Any) -> tuple[float, float, float]:
    """
    Convert a centre to a tuple of 3 floats.

    :param center: Any 3-element sequence of numbers.
    :return: The centre as ``(x, y, z)``.
    :raises ValueError: If it does not have exactly 3 elements.
    """
    values = tuple(float(c) for c in center)
    if len(values) != SPACE_DIM:
        raise ValueError(f'centre must have 3 coordinates, got {len(values)}')
    return values  # type: ignore[return-value]


def _validate_spec(index: int, spec: Any) -> None:
    """
    Check one barrier for :class:`SafeSet`.

    :param index: Row of the barrier, for the error message.
    :param spec: The barrier.
    :raises TypeError: If it is not a :class:`BarrierSpec` or a field has the wrong type.
    :raises ValueError: If a field has an invalid value.
    """
    if not isinstance(spec, BarrierSpec):
        raise TypeError(f'barrier {index}: expected BarrierSpec, got {type(spec).__name__}')
    if not isinstance(spec.label, str) or not spec.label:
        raise ValueError(f'barrier {index}: label must be a non-empty string, got {spec.label!r}')
    if not isinstance(spec.kind, ConstraintKind):
        raise TypeError(
            f'barrier {spec.label!r}: kind must be a ConstraintKind, got {spec.kind!r}'
        )
    try:
        center = _as_center(spec.center)
    except (TypeError, ValueError) as error:
        raise ValueError(
            f'barrier {spec.label!r}: invalid centre {spec.center!r}: {error}'
        ) from None
    if not all(math.isfinite(c) for c in center):
        raise ValueError(f'barrier {spec.label!r}: centre must be finite, got {spec.center!r}')
    if isinstance(spec.radius, bool) or not isinstance(spec.radius, numbers.Real):
        raise TypeError(f'barrier {spec.label!r}: radius must be a number, got {spec.radius!r}')
    if not math.isfinite(spec.radius) or spec.radius <= 0.0:
        raise ValueError(
            f'barrier {spec.label!r}: radius must be finite and > 0, got {spec.radius!r}'
        )

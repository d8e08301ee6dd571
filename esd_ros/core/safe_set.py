"""
The safe set (paper eqs. 20-21): an ordered set of barriers and which of them are enforced.

Each barrier is a :class:`esd_ros.core.barriers.Barrier` (geometry, keep out / keep in, latch
rule); see :mod:`esd_ros.core.barriers` for the ones there are. A tumor margin is the paper's
barrier of eq. 22, ``h = ||x - P_n|| - r_n``; the depth shell its keep-in ``h = R - ||x - P_n||``
(unnumbered, in its Results). The QP these barriers constrain is eq. 23
(:mod:`esd_ros.core.cbf_filter`). The order of the barriers is the row order of every array this
module returns and of the constraint rows of the safety filter.

``h >= 0`` is safe. A barrier with :attr:`~esd_ros.core.barriers.LatchRule.FROM_FIRST_INSIDE`
(the depth shell) is only enforced from the first sample with ``h >= 0``, then stays enforced
(latched) until reset; one with ``ALWAYS`` (a tumor margin) at every sample.

Units are metres throughout. Nothing here depends on ROS.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from esd_ros.core.barriers import (
    DEPTH_LABEL_PREFIX,
    SPACE_DIM,
    TUMOR_LABEL_PREFIX,
    Barrier,
    BarrierBatch,
    BarrierKind,
    BarrierTypeError,
    InvalidBarrierError,
    LatchRule,
    barriers_from_scenario,
    batch_factory,
    check_label,
)

__all__ = [
    'ConstraintActivation', 'DEPTH_LABEL_PREFIX', 'SafeSet', 'SPACE_DIM', 'TUMOR_LABEL_PREFIX',
    'activation_mask_over_time',
]

# SafeSet.evaluate's numpy, as module globals: one lookup each instead of two.
_FLOAT64 = np.dtype(np.float64)
_NDARRAY = np.ndarray
_array = np.array
_asarray = np.asarray
PointFunction = Callable[[float, float, float], tuple[list[float], list[float]]]


def _as_barrier(index: int, element: Any) -> Barrier:
    """
    Check one element of a :class:`SafeSet`.

    :param index: Row of the element, for the error message.
    :param element: A :class:`Barrier`.
    :return: The barrier.
    :raises BarrierTypeError: If it is not a :class:`Barrier`, or a field has the wrong type.
    :raises InvalidBarrierError: If a field has an invalid value.
    """
    try:
        if not isinstance(element, Barrier):
            raise BarrierTypeError(f'expected a Barrier, got {type(element).__name__}')
        check_label(element.label)
        if not isinstance(element.kind, BarrierKind) or not isinstance(element.latch, LatchRule):
            raise BarrierTypeError(
                f'kind and latch must be a BarrierKind and a LatchRule, got {element.kind!r} '
                f'and {element.latch!r}'
            )
    except BarrierTypeError as error:
        raise BarrierTypeError(f'barrier {index}: {error}') from error
    except InvalidBarrierError as error:
        raise InvalidBarrierError(f'barrier {index}: {error}') from error
    return element


class SafeSet:
    """
    An ordered set of barriers, evaluated together.

    The order of :attr:`barriers` is the row order of every array this class returns and of the
    constraint rows of the safety filter. Barriers that share a batch
    (:func:`esd_ros.core.barriers.register_batch`; every sphere does) are evaluated together;
    when one batch holds every row in order, its results are returned as they are.
    """

    def __init__(self, barriers: Sequence[Barrier]) -> None:
        """
        Validate and store the barriers.

        :param barriers: The barriers, in row order (may be empty).
        :raises BarrierTypeError: If an element is not a :class:`Barrier`, or has a wrong field
            type (a ``TypeError``).
        :raises InvalidBarrierError: If a label is empty or repeated, a centre is not 3 finite
            numbers or a radius is not finite and > 0 (a ``ValueError``).
        """
        checked = tuple(_as_barrier(index, element) for index, element in enumerate(barriers))
        seen: set[str] = set()
        for index, barrier in enumerate(checked):
            if barrier.label in seen:
                raise InvalidBarrierError(f'barrier {index}: duplicate label {barrier.label!r}')
            seen.add(barrier.label)
        self._barriers: tuple[Barrier, ...] = checked
        self._labels: tuple[str, ...] = tuple(barrier.label for barrier in checked)
        self._latched = np.array(
            [barrier.latch is LatchRule.FROM_FIRST_INSIDE for barrier in checked], dtype=bool
        )
        # Rows per batch, in order of first appearance; the order within a batch is row order.
        grouped: dict[Any, list[int]] = {}
        for row, barrier in enumerate(checked):
            grouped.setdefault(batch_factory(barrier), []).append(row)
        self._batches: tuple[tuple[list[int], BarrierBatch], ...] = tuple(
            (rows, factory([checked[row] for row in rows])) for factory, rows in grouped.items()
        )
        # The common case (one batch, rows in order) returns the batch's lists as they are.
        self._single = len(self._batches) == 1
        self._point: PointFunction = (
            self._batches[0][1].point if self._single else self._scattered_point
        )
        self._gradient_shape = (len(checked), SPACE_DIM)

    @classmethod
    def from_scenario(cls, scenario: Any) -> SafeSet:
        """
        Build the safe set of a scenario (:func:`esd_ros.core.barriers.barriers_from_scenario`).

        :param scenario: The scenario (e.g. :class:`esd_ros.core.scenario.Scenario`).
        :return: One tumor margin per tumor in file order, then the depth shell if any.
        :raises InvalidBarrierError: If the depth shell names an unknown tumor, or a barrier is
            invalid.
        """
        return cls(barriers_from_scenario(scenario))

    @property
    def barriers(self) -> tuple[Barrier, ...]:
        """:return: The barriers in row order."""
        return self._barriers

    @property
    def labels(self) -> tuple[str, ...]:
        """:return: The barrier labels in row order."""
        return self._labels

    @property
    def size(self) -> int:
        """:return: The number of barriers ``m``."""
        return len(self._barriers)

    @property
    def latched(self) -> np.ndarray:
        """:return: Boolean mask (m,), True for rows enforced from the first sample inside."""
        return self._latched.copy()

    def evaluate(self, position: Any) -> tuple[np.ndarray, np.ndarray]:
        """
        Barrier values and gradients at one tip position.

        Non-finite positions are not rejected: they give non-finite values and gradients, which
        the safety filter turns into a zero-velocity ``INVALID_INPUT`` hold.

        :param position: Tip position (3,), m.
        :return: ``(values, gradients)`` with shapes (m,) in m and (m, 3), unitless. Where the
            tip is exactly at a sphere's centre the direction is undefined and the gradient row
            is zero.
        :raises InvalidBarrierError: If ``position`` does not have shape (3,) (a ``ValueError``).
        """
        # Called at 1 kHz, where every numpy call costs ~0.1 us: the callers there pass a float64
        # array, which needs no conversion; numpy is reached through module globals.
        point = (position if type(position) is _NDARRAY and position.dtype is _FLOAT64
                 else _asarray(position, dtype=_FLOAT64))
        # Plain floats: a handful of rows, where numpy's per-call overhead dominates. The shape
        # check is the unpacking: exactly 3 floats come out of a (3,) array only (a (3, k)
        # array gives lists, any other length fails to unpack, a 0-d one is not iterable).
        try:
            x, y, z = point.tolist()
        except (TypeError, ValueError):
            x = None
        if type(x) is not float:
            raise InvalidBarrierError(f'position must have shape (3,), got {point.shape}')
        values, components = self._point(x, y, z)
        # Lists of floats (or empty) convert to float64 without a dtype argument (~40 ns less);
        # setting the shape of the fresh, contiguous array is ~0.1 us cheaper than reshape().
        gradients = _array(components)
        gradients.shape = self._gradient_shape
        return _array(values), gradients

    def _scattered_point(self, x: float, y: float, z: float) -> tuple[list[float], list[float]]:
        """
        Evaluate every batch at one point and put each row in its place.

        :param x: Tip x, m.
        :param y: Tip y, m.
        :param z: Tip z, m.
        :return: ``(values, components)`` in row order: m values, 3m gradient components.
        """
        values = [0.0] * len(self._barriers)
        components = [0.0] * (SPACE_DIM * len(self._barriers))
        for rows, batch in self._batches:
            batch_values, batch_components = batch.point(x, y, z)
            for index, row in enumerate(rows):
                values[row] = batch_values[index]
                start = SPACE_DIM * row
                components[start:start + SPACE_DIM] = batch_components[
                    SPACE_DIM * index:SPACE_DIM * (index + 1)
                ]
        return values, components

    def values(self, position: Any) -> np.ndarray:
        """
        Barrier values only, for one position or a whole trajectory.

        :param position: Tip position (3,) or positions (N, 3), m.
        :return: Values (m,) for a single position, (N, m) for N positions; m. Bitwise equal to
            the values of :meth:`evaluate` sample by sample.
        :raises InvalidBarrierError: If ``position`` has neither shape (3,) nor (N, 3).
        """
        points = np.asarray(position, dtype=np.float64)
        single = points.ndim == 1
        if single:
            points = points[np.newaxis, :]
        if points.ndim != 2 or points.shape[1] != SPACE_DIM:
            raise InvalidBarrierError(
                f'position must have shape (3,) or (N, 3), got {np.shape(position)}'
            )
        if self._single:
            result = self._batches[0][1].values(points)
        else:
            result = np.empty((len(points), len(self._barriers)))
            for rows, batch in self._batches:
                result[:, rows] = batch.values(points)
        return result[0] if single else result


class ConstraintActivation:
    """
    Which constraints are enforced.

    ``ALWAYS`` rows at every sample; ``FROM_FIRST_INSIDE`` rows from the first sample with
    ``h >= 0`` on (latched until :meth:`reset`).
    """

    def __init__(self, safe_set: SafeSet) -> None:
        """
        Start with every latched constraint not yet entered (inactive).

        :param safe_set: The barriers whose activation is tracked.
        """
        self._latched = safe_set.latched
        self._entered = np.zeros(safe_set.size, dtype=bool)
        # The latched rows not entered yet, and the current mask: update() only has to look at
        # those rows and copy the mask (numpy costs ~0.3 us per operation at this size).
        self._pending: list[int] = []
        self._active = ~self._latched
        self._sync()

    def _sync(self) -> None:
        """Recompute the pending rows and the active mask from the latches."""
        self._pending = np.flatnonzero(self._latched & ~self._entered).tolist()
        self._active = ~self._latched | self._entered

    def update(self, values: Any) -> np.ndarray:
        """
        Latch the constraints the tip is now inside and return the active mask.

        A non-finite value never latches (``nan >= 0`` is false).

        :param values: Barrier values (m,) at the current sample, m.
        :return: Boolean mask (m,) of the constraints to enforce at this sample.
        :raises InvalidBarrierError: If ``values`` does not have shape (m,) (a ``ValueError``).
        """
        current = np.asarray(values, dtype=np.float64)
        if current.shape != self._entered.shape:
            raise InvalidBarrierError(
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
        return ~self._latched | self._entered

    def reset(self) -> None:
        """Forget every entry: latched constraints are inactive again until re-entered."""
        self._entered[:] = False
        self._sync()


def activation_mask_over_time(safe_set: SafeSet, values_over_time: Any) -> np.ndarray:
    """
    Apply the :class:`ConstraintActivation` rule to a whole recorded trajectory at once.

    Equivalent to feeding every row to :meth:`ConstraintActivation.update` of a fresh instance.

    :param safe_set: The barriers.
    :param values_over_time: Barrier values (N, m), one row per sample in time order, m.
    :return: Boolean mask (N, m) of the constraints enforced at each sample.
    :raises InvalidBarrierError: If ``values_over_time`` does not have shape (N, m) (a
        ``ValueError``).
    """
    values = np.asarray(values_over_time, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] != safe_set.size:
        raise InvalidBarrierError(
            f'values_over_time must have shape (N, {safe_set.size}), got {values.shape}'
        )
    # The latch is a running OR over time of "inside".
    entered = np.logical_or.accumulate(values >= 0.0, axis=0)
    latched = safe_set.latched
    result: np.ndarray = ~latched | (latched & entered)
    return result

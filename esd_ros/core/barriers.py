"""
The barrier protocol: one constraint ``h(x) >= 0`` of the safe set, whatever its geometry.

A :class:`Barrier` has a unique label, a :class:`BarrierKind` (keep the tip out of a region or
inside it), a :class:`LatchRule` (enforced always, or from the first sample inside and then
latched), ``h`` and its gradient at one point, ``h`` and gradients over (N, 3) points, and a
:attr:`~Barrier.shape` that describes the region's boundary for drawing (markers and plots switch
on the shape's type, never on the kind).

Implementations here:

* :class:`SphereBarrier`, the boundary ``||x - P|| = r``: keep out gives
  ``h(x) = ||x - P|| - r``, gradient ``(x - P) / ||x - P||``; keep in gives
  ``h(x) = r - ||x - P||`` (computed as ``-1 * (||x - P|| - r)``), gradient
  ``-(x - P) / ||x - P||``;
* :class:`TumorMarginBarrier`, a tumor's margin sphere: keep out, always enforced;
* :class:`DepthShellBarrier`, the depth shell around a removed tumor: keep in, enforced from
  the first sample inside (before the tip reaches the shell, enforcing it would drag the tip
  towards the tumor from anywhere in the workspace).

Evaluating many barriers one by one at 1 kHz costs a Python call per barrier, so barriers are
evaluated in batches: :func:`register_batch` maps a barrier class to a :class:`BarrierBatch`
factory that evaluates all the barriers of that class together (:class:`SphereBatch` for every
sphere). A barrier class with no batch registered still works, through :class:`SingleBatch`,
which calls its methods one barrier at a time. Adding a barrier kind (say a keep-out plane) is a
new class here, its batch registered, a branch in :func:`barriers_from_scenario` and, for a new
shape, its drawing in the visual layers.

:func:`barriers_from_scenario` is the one place that turns a scenario into barriers.

Units are metres throughout. Nothing here depends on ROS.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
import enum
import math
import numbers
from typing import Any, Protocol, runtime_checkable

import numpy as np

from esd_ros.contract.errors import EsdError

SPACE_DIM = 3  # the tip moves in 3-D Cartesian space
TUMOR_LABEL_PREFIX = 'tumor/'
DEPTH_LABEL_PREFIX = 'depth/'
_ZERO_ROW = (0.0, 0.0, 0.0)

Point = tuple[float, float, float]


class InvalidBarrierError(EsdError, ValueError):
    """A barrier (or the scenario it is built from) has an invalid value."""


class BarrierTypeError(EsdError, TypeError):
    """A barrier field, or an element of a safe set, has the wrong type."""


class BarrierKind(enum.Enum):
    """Which side of its boundary a barrier keeps the tip on (``h >= 0`` there)."""

    KEEP_OUT = 'keep_out'  # outside the region (a tumor's margin)
    KEEP_IN = 'keep_in'  # inside the region (the depth shell)


class LatchRule(enum.Enum):
    """When a barrier is enforced."""

    ALWAYS = 'always'  # at every sample
    FROM_FIRST_INSIDE = 'from_first_inside'  # from the first sample with h >= 0, then latched


@dataclass(frozen=True)
class Sphere:
    """
    A sphere, for drawing a barrier's boundary.

    :param center: Centre in the base frame, m.
    :param radius: Radius, m.
    """

    center: Point
    radius: float


# Every shape a barrier may have; a new shape joins this union (and the visual layers' tables).
Shape = Sphere


@runtime_checkable
class Barrier(Protocol):
    """One barrier function ``h`` of the safe set (``h >= 0`` is safe)."""

    @property
    def label(self) -> str:
        """:return: Unique name within a safe set, e.g. ``'tumor/target'``."""
        ...

    @property
    def kind(self) -> BarrierKind:
        """:return: Whether the tip is kept out of or inside the region."""
        ...

    @property
    def latch(self) -> LatchRule:
        """:return: When the barrier is enforced."""
        ...

    @property
    def shape(self) -> Shape:
        """:return: The region's boundary (``h = 0``), for drawing."""
        ...

    def value(self, point: Sequence[float]) -> float:
        """
        Compute ``h`` at one point.

        :param point: Tip position (3,), m.
        :return: ``h``, m.
        """
        ...

    def gradient(self, point: Sequence[float]) -> np.ndarray:
        """
        Compute ``grad h`` at one point.

        :param point: Tip position (3,), m.
        :return: ``grad h`` (3,), unitless.
        """
        ...

    def values(self, points: np.ndarray) -> np.ndarray:
        """
        Compute ``h`` at many points.

        :param points: Tip positions (N, 3) float64, m.
        :return: ``h`` (N,), m, bitwise equal to :meth:`value` point by point.
        """
        ...

    def gradients(self, points: np.ndarray) -> np.ndarray:
        """
        Compute ``grad h`` at many points.

        :param points: Tip positions (N, 3) float64, m.
        :return: ``grad h`` (N, 3), bitwise equal to :meth:`gradient` point by point.
        """
        ...


class BarrierBatch(Protocol):
    """Several barriers evaluated together (built once per safe set by a registered factory)."""

    def point(self, x: float, y: float, z: float) -> tuple[list[float], list[float]]:
        """
        Evaluate every barrier of the batch at one point.

        :param x: Tip x, m.
        :param y: Tip y, m.
        :param z: Tip z, m.
        :return: ``(values, components)``: k values in m and the k gradient rows flattened
            row-major (3k), unitless, in the batch's order; bitwise equal to each barrier's
            :meth:`Barrier.value` and :meth:`Barrier.gradient`.
        """
        ...

    def values(self, points: np.ndarray) -> np.ndarray:
        """
        Evaluate the values of every barrier of the batch at many points.

        :param points: Tip positions (N, 3) float64, m.
        :return: Values (N, k), m, bitwise equal to each barrier's :meth:`Barrier.values`.
        """
        ...


BatchFactory = Callable[[Sequence[Barrier]], BarrierBatch]


def _sign(kind: BarrierKind) -> float:
    """
    Sign that turns the signed distance to a boundary (> 0 outside) into ``h``.

    :param kind: Keep out or keep in.
    :return: +1 keeps out, -1 keeps in.
    """
    return 1.0 if kind is BarrierKind.KEEP_OUT else -1.0


def as_point(point: Any, what: str) -> Point:
    """
    Convert a centre or position to a tuple of 3 floats.

    :param point: Any 3-element sequence of numbers.
    :param what: What the point is, for the error message.
    :return: The point as ``(x, y, z)``.
    :raises InvalidBarrierError: If it is not a sequence of exactly 3 numbers.
    """
    try:
        coordinates = tuple(float(c) for c in point)
    except (TypeError, ValueError) as error:
        raise InvalidBarrierError(f'{what}: expected 3 numbers, got {point!r}: {error}') from error
    if len(coordinates) != SPACE_DIM:
        raise InvalidBarrierError(
            f'{what}: expected 3 coordinates, got {len(coordinates)} ({point!r})'
        )
    return coordinates[0], coordinates[1], coordinates[2]


def check_label(label: Any) -> str:
    """
    Check a barrier label.

    :param label: The label.
    :return: The label.
    :raises InvalidBarrierError: If it is not a non-empty string.
    """
    if not isinstance(label, str) or not label:
        raise InvalidBarrierError(f'barrier label must be a non-empty string, got {label!r}')
    return label


@dataclass(frozen=True)
class SphereBarrier:
    """
    A barrier whose boundary is a sphere.

    :param label: Unique name within a safe set.
    :param center: Sphere centre ``P`` in the base frame, m (any 3 finite numbers; stored as a
        tuple of floats).
    :param radius: Sphere radius, m, finite and > 0.
    :param kind: Keep out of (``h = ||x - P|| - r``) or inside (``h = r - ||x - P||``) the
        sphere.
    :param latch: When it is enforced.
    :raises InvalidBarrierError: If the label is empty, the centre is not 3 finite numbers or the
        radius is not finite and > 0.
    :raises BarrierTypeError: If the radius is not a number, or kind or latch not the enums.
    """

    label: str
    center: Point
    radius: float
    kind: BarrierKind
    latch: LatchRule

    def __post_init__(self) -> None:
        """Validate the fields and store the centre and radius as floats."""
        check_label(self.label)
        center = as_point(self.center, f'barrier {self.label!r}: centre')
        if not all(math.isfinite(c) for c in center):
            raise InvalidBarrierError(
                f'barrier {self.label!r}: centre must be finite, got {self.center!r}'
            )
        radius = self.radius
        if isinstance(radius, bool) or not isinstance(radius, numbers.Real):
            raise BarrierTypeError(
                f'barrier {self.label!r}: radius must be a number, got {radius!r}'
            )
        if not math.isfinite(radius) or radius <= 0.0:
            raise InvalidBarrierError(
                f'barrier {self.label!r}: radius must be finite and > 0, got {radius!r}'
            )
        if not isinstance(self.kind, BarrierKind):
            raise BarrierTypeError(
                f'barrier {self.label!r}: kind must be a BarrierKind, got {self.kind!r}'
            )
        if not isinstance(self.latch, LatchRule):
            raise BarrierTypeError(
                f'barrier {self.label!r}: latch must be a LatchRule, got {self.latch!r}'
            )
        # Frozen: the normalised values are set once, here.
        object.__setattr__(self, 'center', center)
        object.__setattr__(self, 'radius', float(radius))

    @property
    def shape(self) -> Sphere:
        """:return: The boundary sphere."""
        return Sphere(self.center, self.radius)

    @property
    def sign(self) -> float:
        """:return: +1 for keep out, -1 for keep in (``h = sign (||x - P|| - r)``)."""
        return _sign(self.kind)

    def value(self, point: Sequence[float]) -> float:
        """
        Compute ``h`` at one point (the arithmetic of :class:`SphereBatch`, so bitwise equal).

        :param point: Tip position (3,), m.
        :return: ``h``, m.
        """
        return self._point(point)[0]

    def gradient(self, point: Sequence[float]) -> np.ndarray:
        """
        Compute ``grad h`` at one point; zero where the tip is exactly at the centre.

        :param point: Tip position (3,), m.
        :return: ``grad h`` (3,), unitless.
        """
        return np.array(self._point(point)[1])

    def _point(self, point: Sequence[float]) -> tuple[float, list[float]]:
        """
        Compute ``h`` and ``grad h`` at one point on floats.

        :param point: Tip position (3,), m.
        :return: ``(h, [dh/dx, dh/dy, dh/dz])``.
        """
        values, components = _sphere_kernel(((*self.center, self.radius, self.sign),))(
            *as_point(point, 'position')
        )
        return values[0], components

    def values(self, points: np.ndarray) -> np.ndarray:
        """
        Compute ``h`` at many points.

        :param points: Tip positions (N, 3) float64, m.
        :return: ``h`` (N,), m.
        """
        offsets = _points(points) - np.array(self.center)
        # The arithmetic of SphereBatch.values for one column, so bitwise equal to it.
        distance = np.sqrt(
            offsets[:, 0] * offsets[:, 0] + offsets[:, 1] * offsets[:, 1]
            + offsets[:, 2] * offsets[:, 2]
        )
        result: np.ndarray = self.sign * (distance - self.radius)
        return result

    def gradients(self, points: np.ndarray) -> np.ndarray:
        """
        Compute ``grad h`` at many points; zero rows where a point is exactly at the centre.

        :param points: Tip positions (N, 3) float64, m.
        :return: ``grad h`` (N, 3).
        """
        offsets = _points(points) - np.array(self.center)
        distance = np.sqrt(
            offsets[:, 0] * offsets[:, 0] + offsets[:, 1] * offsets[:, 1]
            + offsets[:, 2] * offsets[:, 2]
        )[:, np.newaxis]
        # Divided then signed, in the order of SphereBatch.point, so bitwise equal to it; rows
        # at the centre stay +0.0 (a signed zero would differ from point()'s). NaN != 0 is
        # True, so NaN rows divide and give NaN, as point()'s do.
        divides = distance != 0.0
        gradient = np.divide(offsets, distance, out=np.zeros_like(offsets), where=divides)
        np.multiply(gradient, self.sign, out=gradient, where=divides)
        return gradient


@dataclass(frozen=True)
class TumorMarginBarrier(SphereBarrier):
    """A tumor's margin sphere of radius ``r``: keep out, always enforced."""

    kind: BarrierKind = field(default=BarrierKind.KEEP_OUT, init=False)
    latch: LatchRule = field(default=LatchRule.ALWAYS, init=False)


@dataclass(frozen=True)
class DepthShellBarrier(SphereBarrier):
    """The depth shell of radius ``R`` around a removed tumor: keep in, latched on entry."""

    kind: BarrierKind = field(default=BarrierKind.KEEP_IN, init=False)
    latch: LatchRule = field(default=LatchRule.FROM_FIRST_INSIDE, init=False)


def _points(points: Any) -> np.ndarray:
    """
    Check an array of points.

    :param points: Tip positions, expected (N, 3).
    :return: Them as a float64 array (N, 3).
    :raises InvalidBarrierError: If the shape is not (N, 3).
    """
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != SPACE_DIM:
        raise InvalidBarrierError(f'points must have shape (N, 3), got {np.shape(points)}')
    return array


def _sphere_kernel(
    rows: tuple[tuple[float, ...], ...],
) -> Callable[[float, float, float], tuple[list[float], list[float]]]:
    """
    Build the single-point evaluation of sphere barriers as a closure over their rows.

    A closure reads its rows and helpers from cells, cheaper than attribute lookups on an
    object at 1 kHz.

    :param rows: ``(cx, cy, cz, radius, sign)`` per barrier, m (sign +1 keeps out, -1 in).
    :return: The function ``(x, y, z) -> (values, components)`` of :meth:`BarrierBatch.point`.
    """
    sqrt = math.sqrt
    zero_row = _ZERO_ROW

    def point(x: float, y: float, z: float) -> tuple[list[float], list[float]]:
        values: list[float] = []
        append = values.append
        components: list[float] = []  # row-major (k, 3), one list: one array conversion
        for cx, cy, cz, radius, sign in rows:
            dx, dy, dz = x - cx, y - cy, z - cz
            distance = sqrt(dx * dx + dy * dy + dz * dz)
            append(sign * (distance - radius))
            # Zero where the distance is zero: any unit vector would be an arbitrary choice.
            if distance != 0.0:  # NaN divides, giving NaN
                components += (dx / distance * sign, dy / distance * sign, dz / distance * sign)
            else:
                components += zero_row
        return values, components

    return point


class SphereBatch:
    """
    Every sphere barrier of a safe set, evaluated in one loop (single point) or one broadcast.

    The rows are plain float tuples for the single point (a handful of rows at 1 kHz, where
    numpy's per-call overhead dominates) and contiguous per-axis arrays for many points; both run
    the same elementwise operations in the same order, so they agree bitwise.
    """

    def __init__(self, barriers: Sequence[Barrier]) -> None:
        """
        Build the rows.

        :param barriers: Sphere barriers (instances of :class:`SphereBarrier`), in batch order.
        :raises BarrierTypeError: If one is not a :class:`SphereBarrier`.
        """
        spheres: list[SphereBarrier] = []
        for barrier in barriers:
            if not isinstance(barrier, SphereBarrier):
                raise BarrierTypeError(
                    f'SphereBatch: barrier {barrier.label!r} is a {type(barrier).__name__}, '
                    'not a SphereBarrier'
                )
            spheres.append(barrier)
        count = len(spheres)
        self._centers = np.array([s.center for s in spheres], dtype=np.float64).reshape(
            count, SPACE_DIM
        )
        self._radii = np.array([s.radius for s in spheres], dtype=np.float64)
        self._signs = np.array([s.sign for s in spheres], dtype=np.float64)
        self._rows = tuple(
            (*map(float, center), float(radius), float(sign))
            for center, radius, sign in zip(self._centers, self._radii, self._signs, strict=True)
        )
        self.point = _sphere_kernel(self._rows)

    def values(self, points: np.ndarray) -> np.ndarray:
        """
        Evaluate every sphere's values at many points.

        :param points: Tip positions (N, 3) float64, m.
        :return: Values (N, k), m.
        """
        # (N, 1) - (k,) broadcasts to (N, k) per axis: memory stays O(N k), not O(N k 3).
        dx = points[:, 0:1] - self._centers[:, 0]
        dy = points[:, 1:2] - self._centers[:, 1]
        dz = points[:, 2:3] - self._centers[:, 2]
        distance = np.sqrt(dx * dx + dy * dy + dz * dz)
        result: np.ndarray = self._signs * (distance - self._radii)
        return result


class SingleBatch:
    """Barriers with no batch of their own, evaluated one by one through the protocol."""

    def __init__(self, barriers: Sequence[Barrier]) -> None:
        """
        Keep the barriers.

        :param barriers: Any barriers, in batch order.
        """
        self._barriers = tuple(barriers)

    def point(self, x: float, y: float, z: float) -> tuple[list[float], list[float]]:
        """
        Evaluate every barrier at one point (see :meth:`BarrierBatch.point`).

        :param x: Tip x, m.
        :param y: Tip y, m.
        :param z: Tip z, m.
        :return: ``(values, components)``.
        """
        position = (x, y, z)
        values: list[float] = []
        components: list[float] = []
        for barrier in self._barriers:
            values.append(float(barrier.value(position)))
            components += np.asarray(barrier.gradient(position), dtype=np.float64).tolist()
        return values, components

    def values(self, points: np.ndarray) -> np.ndarray:
        """
        Evaluate every barrier's values at many points (see :meth:`BarrierBatch.values`).

        :param points: Tip positions (N, 3) float64, m.
        :return: Values (N, k), m.
        """
        columns = [np.asarray(b.values(points), dtype=np.float64) for b in self._barriers]
        if not columns:
            return np.zeros((len(points), 0))
        return np.stack(columns, axis=1)


# Barrier class -> the factory of its batch. Looked up along the class's MRO, so subclasses
# (TumorMarginBarrier) share their base's batch, and one batch evaluates them all together.
_BATCHES: dict[type, BatchFactory] = {SphereBarrier: SphereBatch}


def register_batch(barrier_type: type, factory: BatchFactory) -> None:
    """
    Make ``factory`` evaluate every barrier of ``barrier_type`` (and its subclasses) together.

    :param barrier_type: A class implementing :class:`Barrier`.
    :param factory: Builds a :class:`BarrierBatch` from barriers of that class.
    :raises BarrierTypeError: If ``barrier_type`` is not a class.
    """
    if not isinstance(barrier_type, type):
        raise BarrierTypeError(f'register_batch: expected a class, got {barrier_type!r}')
    _BATCHES[barrier_type] = factory


def batch_factory(barrier: Barrier) -> BatchFactory:
    """
    Find the batch that evaluates a barrier.

    :param barrier: Any barrier.
    :return: The factory registered for its class or nearest base, else :class:`SingleBatch`.
    """
    for cls in type(barrier).__mro__:
        factory = _BATCHES.get(cls)
        if factory is not None:
            return factory
    return SingleBatch


def tumor_label(name: str) -> str:
    """
    Label of a tumor's margin barrier.

    :param name: The tumor's name.
    :return: ``'tumor/<name>'``.
    """
    return TUMOR_LABEL_PREFIX + name


def depth_label(name: str) -> str:
    """
    Label of the depth shell barrier around a tumor.

    :param name: The tumor's name.
    :return: ``'depth/<name>'``.
    """
    return DEPTH_LABEL_PREFIX + name


def barriers_from_scenario(scenario: Any) -> tuple[Barrier, ...]:
    """
    Build the barriers of a scenario: the one place that knows which scenario field is which.

    Duck-typed: ``scenario.tumors`` is a sequence of objects with ``.name``, ``.center`` and
    ``.margin``; ``scenario.depth`` is ``None`` (or absent) or has ``.tumor`` (a tumor name) and
    ``.radius``.

    :param scenario: The scenario (e.g. :class:`esd_ros.core.scenario.Scenario`).
    :return: One :class:`TumorMarginBarrier` per tumor in file order, then the
        :class:`DepthShellBarrier` if any.
    :raises InvalidBarrierError: If the depth shell names an unknown tumor, or a barrier is
        invalid.
    """
    barriers: list[Barrier] = []
    centers: dict[str, Point] = {}
    for tumor in scenario.tumors:
        name = str(tumor.name)
        margin = TumorMarginBarrier(tumor_label(name), tumor.center, float(tumor.margin))
        barriers.append(margin)
        centers[name] = margin.center
    depth = getattr(scenario, 'depth', None)
    if depth is not None:
        name = str(depth.tumor)
        if name not in centers:
            raise InvalidBarrierError(
                f'depth shell refers to unknown tumor {name!r} '
                f'(known: {", ".join(sorted(centers)) or "none"})'
            )
        barriers.append(DepthShellBarrier(depth_label(name), centers[name], float(depth.radius)))
    return tuple(barriers)

"""
Marking points, the reference cut path and the desired tip velocity (paper section III-A).

The reference path is the linear interpolation of ``start`` and the marking points of every
removed tumor (each loop closed back to its first point), traversed at constant ``speed``. The
desired velocity is ``xd' = p_ref'(t) + kp (p_ref(t) - x)``. Unsafe marking points (inside some
margin) are expected input: the planner reports them and the safety filter deals with them.
"""

from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass
import math

import numpy as np

from esd_ros.core.defaults import ZERO_VELOCITY
from esd_ros.core.scenario import Scenario, Tumor, Vector3

DEFAULT_KP = 2.0  # 1/s, position feedback of the desired velocity
PATH_TAIL_S = 2.0  # s, default run length beyond the end of the path
# A segment shorter than this (m) is a repeated point and is merged away.
_GEOMETRY_EPSILON = 1e-12
# +x projected on the circle plane shorter than this means the normal is along x: use +y.
_BASIS_EPSILON = 1e-9
_FLOAT64 = np.dtype(np.float64)


@dataclass(frozen=True)
class MarkingPoint:
    """One marking point of a removed tumor, as the path visits it."""

    tumor: str
    position: Vector3
    unsafe: bool           # inside the margin of some tumor
    inserted: bool         # an `unsafe:` insertion, not one of the `count` auto points
    inside_tumors: tuple[str, ...]  # the tumors whose margin it is inside


def circle_basis(normal: Vector3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Orthonormal basis of the marking circle's plane.

    :param normal: plane normal (any length > 0).
    :return: (e1, e2, n): e1 is +x projected on the plane (+y if the normal is along x),
        e2 = n x e1.
    """
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    for axis in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        projected = axis - float(axis @ n) * n
        norm = float(np.linalg.norm(projected))
        if norm > _BASIS_EPSILON:
            e1 = projected / norm
            break
    e2 = np.cross(n, e1)
    return e1, e2, n


def marking_plane_normal(tumor: Tumor) -> np.ndarray:
    """
    Compute the normal of the plane the tip cuts in around a removed tumor.

    :param tumor: a tumor with a marking spec.
    :return: the circle's normal for `count`; for explicit points the best-fit plane normal
        (smallest singular vector), oriented towards +z. Unit length.
    """
    marking = tumor.marking
    if marking is None:
        raise ValueError(f'tumor {tumor.name!r} has no marking spec (remove: false)')
    if marking.points is None:
        normal = np.asarray(marking.normal, dtype=float)
    else:
        points = np.asarray(marking.points, dtype=float)
        _, _, vt = np.linalg.svd(points - points.mean(axis=0))
        normal = vt[-1]
        if normal[2] < 0.0:
            normal = -normal
    return normal / np.linalg.norm(normal)


def tumor_marking_positions(tumor: Tumor) -> tuple[list[Vector3], list[bool]]:
    """
    List the marking point positions of one removed tumor, in path order.

    :param tumor: a tumor with a marking spec.
    :return: (positions, inserted flags).
    """
    marking = tumor.marking
    if marking is None:
        raise ValueError(f'tumor {tumor.name!r} has no marking spec (remove: false)')
    if marking.points is not None:
        return list(marking.points), [False] * len(marking.points)
    assert marking.count is not None
    e1, e2, _ = circle_basis(marking.normal)
    center = np.asarray(tumor.center, dtype=float)
    radius = tumor.margin + marking.clearance
    positions: list[Vector3] = []
    inserted: list[bool] = []
    for index in range(marking.count):
        angle = 2.0 * math.pi * index / marking.count
        point = center + radius * (math.cos(angle) * e1 + math.sin(angle) * e2)
        positions.append((float(point[0]), float(point[1]), float(point[2])))
        inserted.append(False)
        for insertion in marking.unsafe:
            if insertion.after == index:
                positions.append(insertion.point)
                inserted.append(True)
    return positions, inserted


def marking_points(scenario: Scenario) -> tuple[MarkingPoint, ...]:
    """
    Every marking point of every removed tumor, classified safe/unsafe against all margins.

    :param scenario: the scenario.
    :return: the marking points in path order (tumors in file order).
    """
    points: list[MarkingPoint] = []
    for tumor in scenario.removed_tumors:
        positions, inserted = tumor_marking_positions(tumor)
        for position, was_inserted in zip(positions, inserted, strict=True):
            inside = tuple(
                other.name
                for other in scenario.tumors
                if math.dist(position, other.center) < other.margin
            )
            points.append(
                MarkingPoint(
                    tumor=tumor.name,
                    position=position,
                    unsafe=bool(inside),
                    inserted=was_inserted,
                    inside_tumors=inside,
                )
            )
    return tuple(points)


@dataclass(frozen=True)
class LoopWindow:
    """When the reference runs around one removed tumor: first marking point and back."""

    tumor: str
    start_time: float  # s
    end_time: float    # s


class ReferencePath:
    """Piecewise-linear path traversed at constant speed; p_ref(t) and p_ref'(t)."""

    def __init__(self, waypoints: np.ndarray, speed: float) -> None:
        """
        Build the path.

        :param waypoints: (N, 3) points in order (N >= 1); repeated consecutive points are merged.
        :param speed: traversal speed (m/s), > 0.
        """
        if not math.isfinite(speed) or speed <= 0.0:
            raise ValueError(f'reference speed must be finite and > 0, got {speed!r}')
        points = np.asarray(waypoints, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise ValueError(f'waypoints must be an (N, 3) array, got shape {points.shape}')
        self._speed = float(speed)
        self._waypoints = points.copy()
        self._waypoints.setflags(write=False)
        lengths = np.linalg.norm(np.diff(points, axis=0), axis=1)
        # Per segment: start point, velocity (unit * speed) and start time, as Python floats:
        # sampling is then a few float operations (the same ones numpy did elementwise).
        self._segments: list[tuple[Vector3, Vector3, float]] = []
        self._segment_starts: list[float] = []
        elapsed = 0.0
        for index, length in enumerate(lengths):
            if length <= _GEOMETRY_EPSILON:
                continue
            unit = (points[index + 1] - points[index]) / length
            start = tuple(points[index].tolist())
            velocity = tuple((unit * self._speed).tolist())
            self._segments.append((start, velocity, elapsed))
            self._segment_starts.append(elapsed)
            elapsed += float(length) / self._speed
        self._total_time = elapsed
        self._end: Vector3 = tuple(points[-1].tolist())

    @property
    def waypoints(self) -> np.ndarray:
        """:return: (N, 3) waypoints (read-only)."""
        return self._waypoints

    @property
    def speed(self) -> float:
        """:return: traversal speed (m/s)."""
        return self._speed

    @property
    def total_time(self) -> float:
        """:return: time to traverse the whole path (s)."""
        return self._total_time

    def time_at_waypoint(self, index: int) -> float:
        """
        Time at which the reference reaches a waypoint.

        :param index: waypoint index.
        :return: arrival time (s).
        """
        lengths = np.linalg.norm(np.diff(self._waypoints[: index + 1], axis=0), axis=1)
        return float(np.sum(lengths)) / self._speed

    def sample(self, time: float) -> tuple[np.ndarray, np.ndarray]:
        """
        Sample the reference position and velocity.

        :param time: time since the start of the run (s); before 0 the path start is held.
        :return: (p_ref (m), p_ref' (m/s)); after the end the last point with zero velocity.
        """
        position, velocity = self._sample(time)
        return np.array(position), np.array(velocity)

    def _sample(self, time: float) -> tuple[Vector3, Vector3]:
        """
        Sample the reference on floats (see :meth:`sample`).

        :param time: time since the start of the run (s).
        :return: (p_ref (m), p_ref' (m/s)) as float tuples.
        """
        if not self._segments or time >= self._total_time:
            return self._end, ZERO_VELOCITY
        if time < 0.0:
            return self._segments[0][0], ZERO_VELOCITY
        index = bisect_right(self._segment_starts, time) - 1
        (x, y, z), velocity, t_start = self._segments[index]
        elapsed = time - t_start
        vx, vy, vz = velocity
        return (x + vx * elapsed, y + vy * elapsed, z + vz * elapsed), velocity


def reference_waypoints(scenario: Scenario) -> np.ndarray:
    """
    Build the reference path of docs/design.md section 5.

    :param scenario: the scenario.
    :return: (N, 3): start, then each removed tumor's marking points and back to its first.
    """
    waypoints: list[Vector3] = [scenario.start]
    for tumor in scenario.removed_tumors:
        positions, _ = tumor_marking_positions(tumor)
        waypoints.extend(positions)
        waypoints.append(positions[0])
    return np.asarray(waypoints, dtype=float)


def loop_windows(scenario: Scenario, path: ReferencePath) -> tuple[LoopWindow, ...]:
    """
    When the reference is on each removed tumor's loop.

    :param scenario: the scenario the path was built from.
    :param path: its reference path.
    :return: one window per removed tumor, in file order.
    """
    windows: list[LoopWindow] = []
    index = 1  # waypoint 0 is the start
    for tumor in scenario.removed_tumors:
        positions, _ = tumor_marking_positions(tumor)
        first = index
        last = index + len(positions)  # the closing return to the first point
        windows.append(
            LoopWindow(
                tumor=tumor.name,
                start_time=path.time_at_waypoint(first),
                end_time=path.time_at_waypoint(last),
            )
        )
        index = last + 1
    return tuple(windows)


def run_duration(scenario: Scenario, path: ReferencePath) -> float:
    """
    Return the run length of a scenario.

    :param scenario: the scenario.
    :param path: its reference path.
    :return: the scenario's duration, or the path time plus a 2 s tail by default (s).
    """
    if scenario.duration is not None:
        return scenario.duration
    return path.total_time + PATH_TAIL_S


class CutPlanner:
    """The planner: reference path of a scenario and the desired velocity along it."""

    def __init__(self, scenario: Scenario, *, kp: float = DEFAULT_KP) -> None:
        """
        Plan a scenario.

        :param scenario: the validated scenario.
        :param kp: position feedback gain (1/s), >= 0.
        """
        if not math.isfinite(kp) or kp < 0.0:
            raise ValueError(f'kp must be finite and >= 0, got {kp!r}')
        self._scenario = scenario
        self._kp = float(kp)
        self._path = ReferencePath(reference_waypoints(scenario), scenario.speed)
        self._marking_points = marking_points(scenario)
        self._loop_windows = loop_windows(scenario, self._path)

    @property
    def scenario(self) -> Scenario:
        """:return: the planned scenario."""
        return self._scenario

    @property
    def path(self) -> ReferencePath:
        """:return: the reference path."""
        return self._path

    @property
    def marking_points(self) -> tuple[MarkingPoint, ...]:
        """:return: marking points with their safe/unsafe classification."""
        return self._marking_points

    @property
    def unsafe_marking_points(self) -> tuple[MarkingPoint, ...]:
        """:return: the marking points inside some tumor's margin."""
        return tuple(point for point in self._marking_points if point.unsafe)

    @property
    def loop_windows(self) -> tuple[LoopWindow, ...]:
        """:return: when the reference is on each removed tumor's loop."""
        return self._loop_windows

    @property
    def kp(self) -> float:
        """:return: position feedback gain (1/s)."""
        return self._kp

    @property
    def duration(self) -> float:
        """:return: run length (s): the scenario's, or path time + 2 s."""
        return run_duration(self._scenario, self._path)

    def desired_velocity(
        self, time: float, position: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Desired tip velocity ``xd' = p_ref'(t) + kp (p_ref(t) - x)``.

        :param time: time since the start of the run (s).
        :param position: current tip position x (m).
        :return: (p_ref (m), p_ref' (m/s), xd' (m/s)).
        """
        reference, reference_velocity = self._path._sample(time)
        if type(position) is np.ndarray and position.dtype is _FLOAT64 and position.shape == (3,):
            # The same elementwise operations as below, on floats.
            kp = self._kp
            (rx, ry, rz), (vx, vy, vz) = reference, reference_velocity
            x, y, z = position.tolist()
            desired = np.array((vx + kp * (rx - x), vy + kp * (ry - y), vz + kp * (rz - z)))
            return np.array(reference), np.array(reference_velocity), desired
        reference_array, velocity_array = np.array(reference), np.array(reference_velocity)
        desired = velocity_array + self._kp * (reference_array - position)
        return reference_array, velocity_array, desired

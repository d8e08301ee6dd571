"""
Marking points, the reference cut path and the desired tip velocity (paper section III-A).

The reference path is the linear interpolation of ``start`` and the marking points of every
removed tumor (each loop closed back to its first point), traversed at constant ``speed``. The
desired velocity is ``xd' = p_ref'(t) + kp (p_ref(t) - x)``. Unsafe marking points (inside some
margin) are expected input: the planner reports them and the safety filter deals with them.
"""

from __future__ import annotations

from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
import math

import numpy as np

from esd_ros.contract.modes import ReferenceMode
from esd_ros.core.defaults import DEFAULT_ALPHA, ZERO_VELOCITY
from esd_ros.core.scenario import Scenario, Tumor, Vector3

DEFAULT_KP = 2.0  # 1/s, position feedback of the desired velocity
PATH_TAIL_S = 2.0  # s, default run length beyond the end of the path
# m: how far along the path a progress reference may run ahead of the tip. The time reference
# leads a tracking tip by speed / kp (1 mm at 2 mm/s and the default kp): twice that leaves a
# cut the filter does not slow as it is, and waits for one it does.
DEFAULT_PROGRESS_LEAD_M = 2.0e-3
# A progress run's default length: this many times the path time, plus the CBF's approach
# time and the tail. Measured (scenarios 2-4, alpha 0.05 to 10): the tip reaches the path's end
# at path time + approach time + 1.5 s at most; 1.5x leaves 5 s or more beyond that.
PROGRESS_TIME_FACTOR = 1.5
# m: a first marking point closer to (or inside) the margin counts as this far outside it
APPROACH_FLOOR_M = 0.1e-3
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
    start_arc: float = 0.0  # m along the path (where a progress run's loop starts)
    end_arc: float = 0.0    # m along the path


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
        # Per segment by arc length (the progress reference): start point, unit, length, s0.
        self._arcs: list[tuple[Vector3, Vector3, float, float]] = []
        elapsed = 0.0
        arc = 0.0
        for index, length in enumerate(lengths):
            if length <= _GEOMETRY_EPSILON:
                continue
            unit = (points[index + 1] - points[index]) / length
            start = tuple(points[index].tolist())
            velocity = tuple((unit * self._speed).tolist())
            self._segments.append((start, velocity, elapsed))
            self._segment_starts.append(elapsed)
            self._arcs.append((start, tuple(unit.tolist()), float(length), arc))
            elapsed += float(length) / self._speed
            arc += float(length)
        self._total_time = elapsed
        self._length = arc
        self._arc_starts = [segment[3] for segment in self._arcs]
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

    @property
    def length(self) -> float:
        """:return: the path's arc length (m)."""
        return self._length

    def arc_at_waypoint(self, index: int) -> float:
        """
        Arc length from the start to a waypoint.

        :param index: waypoint index.
        :return: the arc length (m).
        """
        return self.time_at_waypoint(index) * self._speed

    def point_at(self, arc: float) -> tuple[np.ndarray, np.ndarray]:
        """
        Locate a point by its arc length.

        :param arc: arc length from the start (m), clipped to the path.
        :return: (the point (m), the unit tangent there; zero at the end or on a point path).
        """
        point, tangent = self._point_at(arc)
        return np.array(point), np.array(tangent)

    def _point_at(self, arc: float) -> tuple[Vector3, Vector3]:
        """Locate a point by its arc length, on floats (see :meth:`point_at`)."""
        if not self._arcs or arc >= self._length:
            return self._end, ZERO_VELOCITY
        arc = max(arc, 0.0)
        (x, y, z), unit, _, arc_start = self._arcs[bisect_right(self._arc_starts, arc) - 1]
        along = arc - arc_start
        ux, uy, uz = unit
        return (x + ux * along, y + uy * along, z + uz * along), unit

    def project(self, position: np.ndarray | Sequence[float], low: float, high: float) -> float:
        """
        Find the arc length of the path point nearest to a position, within an arc window.

        :param position: the position (m).
        :param low: the window's start (m of arc).
        :param high: its end (m of arc), >= low.
        :return: the nearest point's arc length in [low, high] (the first on a tie).
        """
        px, py, pz = (float(value) for value in position)
        best_arc, best_distance = low, math.inf
        first = max(0, bisect_right(self._arc_starts, low) - 1)
        # On floats, as _sample: a few segments per tick, ~1 us each instead of ~10 in numpy.
        for (sx, sy, sz), (ux, uy, uz), length, arc_start in self._arcs[first:]:
            if arc_start > high:
                break
            lower, upper = max(low - arc_start, 0.0), min(high - arc_start, length)
            if upper < lower:
                continue
            dx, dy, dz = px - sx, py - sy, pz - sz
            along = min(max(dx * ux + dy * uy + dz * uz, lower), upper)
            ex, ey, ez = dx - ux * along, dy - uy * along, dz - uz * along
            distance = ex * ex + ey * ey + ez * ez   # squared: only compared
            if distance < best_distance:
                best_arc, best_distance = arc_start + along, distance
        return best_arc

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


class ProgressReference:
    """
    A reference point that moves at the path speed but waits for a tip the filter slows.

    Each tick the tip's progress is its nearest path point, searched from its last progress to
    the reference (so a path that passes near itself is not jumped along); the reference then
    advances by speed * dt, but never beyond ``lead`` of arc ahead of the tip's progress and
    never backwards. Its velocity is the arc rate it moved at, along the path's tangent.
    """

    def __init__(self, path: ReferencePath, *, lead: float = DEFAULT_PROGRESS_LEAD_M) -> None:
        """
        Start at the path's start.

        :param path: the reference path.
        :param lead: the largest arc (m) the reference may run ahead of the tip, > 0.
        """
        if not math.isfinite(lead) or lead <= 0.0:
            raise ValueError(f'progress lead must be finite and > 0, got {lead!r}')
        self._path = path
        self._lead = float(lead)
        self.reference_arc = 0.0   # m along the path: where the reference is
        self.tip_arc = 0.0         # m along the path: how far the tip has come
        self._last_time: float | None = None
        self._last: tuple[Vector3, Vector3] = (path._point_at(0.0)[0], ZERO_VELOCITY)

    @property
    def lead(self) -> float:
        """:return: the largest lead of the reference over the tip (m of arc)."""
        return self._lead

    @property
    def finished(self) -> bool:
        """:return: whether the reference has reached the path's end."""
        return self.reference_arc >= self._path.length

    def sample(self, time: float, position: np.ndarray) -> tuple[Vector3, Vector3]:
        """
        Advance to a tick and sample the reference.

        :param time: time since the start of the run (s); before 0 the path start is held.
        :param position: the tip position x (m).
        :return: (p_ref (m), p_ref' (m/s)) as float tuples; a repeated or earlier time returns
            the last sample.
        """
        if time <= 0.0 or self._last_time is None:
            self._last_time = max(time, 0.0)
            return self._last
        elapsed = time - self._last_time
        if elapsed <= 0.0:
            return self._last
        path = self._path
        self._last_time = time
        window_end = min(path.length, self.reference_arc + self._lead)
        self.tip_arc = max(self.tip_arc, path.project(position, self.tip_arc, window_end))
        arc = min(path.length, self.reference_arc + path.speed * elapsed,
                  self.tip_arc + self._lead)
        arc = max(arc, self.reference_arc)
        rate = (arc - self.reference_arc) / elapsed
        self.reference_arc = arc
        point, (tx, ty, tz) = path._point_at(arc)
        self._last = (point, (tx * rate, ty * rate, tz * rate))
        return self._last


def tip_progress(path: ReferencePath, positions: np.ndarray, *,
                 lead: float = DEFAULT_PROGRESS_LEAD_M) -> np.ndarray:
    """
    Follow a recorded tip along the path, as a progress reference does, without its reference.

    :param path: the reference path.
    :param positions: (N, 3) tip positions in time order (m).
    :param lead: the reference's lead (m): each search reaches twice as far ahead, as far as
        the reference's own could.
    :return: (N,) the tip's progress (m of arc), non-decreasing.
    """
    progress = np.empty(len(positions))
    arc = 0.0
    for index, position in enumerate(np.asarray(positions, dtype=float).tolist()):
        arc = max(arc, path.project(position, arc, min(path.length, arc + 2.0 * lead)))
        progress[index] = arc
    return progress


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
                start_arc=path.arc_at_waypoint(first),
                end_arc=path.arc_at_waypoint(last),
            )
        )
        index = last + 1
    return tuple(windows)


def run_duration(scenario: Scenario, path: ReferencePath) -> float:
    """
    Return the run length of a scenario.

    :param scenario: the scenario.
    :param path: its reference path.
    :return: the scenario's duration, or by default the path time plus a 2 s tail (s), with a
        progress reference PROGRESS_TIME_FACTOR times the path time plus the tail.
    """
    if scenario.duration is not None:
        return scenario.duration
    if scenario.reference is ReferenceMode.PROGRESS:
        return (PROGRESS_TIME_FACTOR * path.total_time + approach_time(scenario)
                + PATH_TAIL_S)
    return path.total_time + PATH_TAIL_S


def approach_time(scenario: Scenario) -> float:
    """
    Estimate how long the CBF lets the tip take to close in on each loop it cuts.

    ``h' >= -alpha h`` lets h fall no faster than exponentially: from h0 to h1 takes at least
    ``ln(h0 / h1) / alpha``. Each removed tumor is approached from where the path comes from
    (the start, or the previous loop's end) to its first marking point; a point inside the
    margin counts as APPROACH_FLOOR_M outside it (the tip then slides along the margin).

    :param scenario: the scenario (its alpha, else the default).
    :return: the sum over the removed tumors (s).
    """
    alpha = scenario.alpha if scenario.alpha is not None else DEFAULT_ALPHA
    total = 0.0
    origin = np.asarray(scenario.start, dtype=float)
    for tumor in scenario.removed_tumors:
        positions, _ = tumor_marking_positions(tumor)
        center = np.asarray(tumor.center, dtype=float)
        start_h = float(np.linalg.norm(origin - center)) - tumor.margin
        first_h = float(np.linalg.norm(np.asarray(positions[0]) - center)) - tumor.margin
        low = max(first_h, APPROACH_FLOOR_M)
        if start_h > low:
            total += math.log(start_h / low) / alpha
        origin = np.asarray(positions[0], dtype=float)  # each loop ends where it began
    return total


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
        return self.desired_at(reference, reference_velocity, position)

    @property
    def reference_mode(self) -> ReferenceMode:
        """:return: how the reference moves (the scenario's)."""
        return self._scenario.reference

    def desired_at(
        self, reference: Vector3, reference_velocity: Vector3, position: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Desired tip velocity ``xd' = p_ref' + kp (p_ref - x)`` at a reference sample.

        :param reference: p_ref (m).
        :param reference_velocity: p_ref' (m/s).
        :param position: current tip position x (m).
        :return: (p_ref (m), p_ref' (m/s), xd' (m/s)).
        """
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

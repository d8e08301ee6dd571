"""RViz / Foxglove views of a scenario: reference path, tumor/marking markers, tip trail."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence

from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Path
import numpy as np
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from esd_ros.contract.topics import BASE_FRAME
from esd_ros.core.barriers import (
    Barrier,
    BarrierKind,
    BarrierTypeError,
    Shape,
    Sphere,
    barriers_from_scenario,
    tumor_label,
)
from esd_ros.core.planner import CutPlanner
from esd_ros.core.scenario import Scenario

MARKER_NAMESPACE = 'esd'
MARKING_POINT_DIAMETER = 0.0004  # m
PATH_LINE_WIDTH = 0.0001         # m
TARGET_COLOR = ColorRGBA(r=0.85, g=0.3, b=0.2, a=0.5)
PRESERVED_COLOR = ColorRGBA(r=0.2, g=0.7, b=0.3, a=0.5)
DEPTH_COLOR = ColorRGBA(r=0.6, g=0.9, b=0.6, a=0.15)
SAFE_POINT_COLOR = ColorRGBA(r=0.1, g=0.3, b=0.95, a=1.0)
UNSAFE_POINT_COLOR = ColorRGBA(r=0.95, g=0.1, b=0.1, a=1.0)
PATH_COLOR = ColorRGBA(r=0.9, g=0.2, b=0.2, a=0.9)
TRAIL_COLOR = ColorRGBA(r=1.0, g=0.8, b=0.1, a=1.0)
TRAIL_LINE_WIDTH = 0.00015       # m
TRAIL_NAMESPACE = 'esd_tip_trail'
DEFAULT_TRAIL_POINTS = 600       # a minute of trail at 10 Hz


def reference_path_message(waypoints: np.ndarray, stamp: TimeMsg) -> Path:
    """
    Build the reference path message.

    :param waypoints: (N, 3) reference path vertices (m).
    :param stamp: header stamp.
    :return: the nav_msgs/Path in base_link.
    """
    path = Path()
    path.header.frame_id = BASE_FRAME
    path.header.stamp = stamp
    for waypoint in waypoints:
        pose = PoseStamped()
        pose.header = path.header
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (
            float(v) for v in waypoint
        )
        pose.pose.orientation.w = 1.0
        path.poses.append(pose)
    return path


def _sphere(marker_id: int, center: tuple[float, ...], diameter: float, color: ColorRGBA,
            stamp: TimeMsg) -> Marker:
    marker = Marker()
    marker.header.frame_id = BASE_FRAME
    marker.header.stamp = stamp
    marker.ns = MARKER_NAMESPACE
    marker.id = marker_id
    marker.type = Marker.SPHERE
    marker.action = Marker.ADD
    marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = (
        float(v) for v in center
    )
    marker.pose.orientation.w = 1.0
    marker.scale.x = marker.scale.y = marker.scale.z = float(diameter)
    marker.color = color
    return marker


def _sphere_shape_marker(marker_id: int, shape: Shape, color: ColorRGBA,
                         stamp: TimeMsg) -> Marker:
    """
    Draw a sphere boundary.

    :param marker_id: the marker's id.
    :param shape: a :class:`Sphere`.
    :param color: its colour.
    :param stamp: header stamp.
    :return: a SPHERE marker of the sphere's diameter.
    """
    return _sphere(marker_id, shape.center, 2.0 * shape.radius, color, stamp)


# How each barrier shape is drawn: a new shape adds its function here (keyed by its type).
SHAPE_MARKERS: dict[type, Callable[[int, Shape, ColorRGBA, TimeMsg], Marker]] = {
    Sphere: _sphere_shape_marker,
}


def barrier_marker(marker_id: int, barrier: Barrier, color: ColorRGBA,
                   stamp: TimeMsg) -> Marker:
    """
    Draw a barrier's boundary from its shape (whatever its kind).

    :param marker_id: the marker's id.
    :param barrier: the barrier.
    :param color: its colour.
    :param stamp: header stamp.
    :return: the marker.
    :raises BarrierTypeError: if no drawing is registered in :data:`SHAPE_MARKERS` for its
        shape (a ``TypeError``).
    """
    shape = barrier.shape
    draw = SHAPE_MARKERS.get(type(shape))
    if draw is None:
        raise BarrierTypeError(
            f'barrier {barrier.label!r}: no marker for shape {type(shape).__name__} '
            f'(known: {", ".join(sorted(cls.__name__ for cls in SHAPE_MARKERS))})'
        )
    return draw(marker_id, shape, color, stamp)


def _barrier_color(barrier: Barrier, targets: set[str]) -> ColorRGBA:
    """
    Pick a barrier's colour.

    :param barrier: the barrier.
    :param targets: labels of the barriers around the tumors to remove.
    :return: target or preserved colour for what the tip stays out of, the faint shell colour
        for what it stays inside.
    """
    if barrier.kind is BarrierKind.KEEP_IN:
        return DEPTH_COLOR
    return TARGET_COLOR if barrier.label in targets else PRESERVED_COLOR


def scenario_markers(scenario: Scenario, planner: CutPlanner, stamp: TimeMsg) -> MarkerArray:
    """
    Build the scenario markers.

    Every barrier of the scenario drawn from its shape (tumor margins in target vs preserved
    colours, the depth shell faint), the marking points (blue safe, red unsafe) and the
    reference path as a line strip.

    :param scenario: the effective scenario.
    :param planner: its planner (marking points and path).
    :param stamp: header stamp.
    :return: the markers.
    """
    markers: list[Marker] = []
    targets = {tumor_label(tumor.name) for tumor in scenario.removed_tumors}
    for barrier in barriers_from_scenario(scenario):
        markers.append(
            barrier_marker(len(markers), barrier, _barrier_color(barrier, targets), stamp)
        )
    for point in planner.marking_points:
        color = UNSAFE_POINT_COLOR if point.unsafe else SAFE_POINT_COLOR
        markers.append(
            _sphere(len(markers), point.position, MARKING_POINT_DIAMETER, color, stamp)
        )
    line = Marker()
    line.header.frame_id = BASE_FRAME
    line.header.stamp = stamp
    line.ns = MARKER_NAMESPACE
    line.id = len(markers)
    line.type = Marker.LINE_STRIP
    line.action = Marker.ADD
    line.pose.orientation.w = 1.0
    line.scale.x = PATH_LINE_WIDTH
    line.color = PATH_COLOR
    line.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))
                   for p in planner.path.waypoints]
    markers.append(line)
    return MarkerArray(markers=markers)


class ScenarioMarkers:
    """
    The /markers content: the scenario markers (built once) plus a trail of tip positions.

    /markers is transient-local with depth 1, so a late joiner gets the last message only:
    every message carries the static markers and the whole trail (bounded in length).
    """

    def __init__(self, scenario: Scenario, planner: CutPlanner, stamp: TimeMsg, *,
                 max_trail_points: int = DEFAULT_TRAIL_POINTS) -> None:
        """
        Build the static markers and an empty trail.

        :param scenario: the effective scenario.
        :param planner: its planner.
        :param stamp: header stamp of the static markers.
        :param max_trail_points: trail length; older points are dropped.
        """
        self._array = scenario_markers(scenario, planner, stamp)
        trail = Marker()
        trail.header.frame_id = BASE_FRAME
        trail.header.stamp = stamp
        trail.ns = TRAIL_NAMESPACE
        trail.id = 0
        trail.type = Marker.LINE_STRIP
        trail.action = Marker.ADD
        trail.pose.orientation.w = 1.0
        trail.scale.x = TRAIL_LINE_WIDTH
        trail.color = TRAIL_COLOR
        self._trail = trail
        self._points: deque[Point] = deque(maxlen=max_trail_points)

    @property
    def trail_length(self) -> int:
        """:return: points in the trail."""
        return len(self._points)

    def add_trail_point(self, position: Sequence[float]) -> None:
        """
        Append a tip position to the trail.

        :param position: (x, y, z) in m.
        """
        self._points.append(Point(x=float(position[0]), y=float(position[1]),
                                  z=float(position[2])))

    def message(self, stamp: TimeMsg | None = None) -> MarkerArray:
        """
        Return the whole marker array (static markers, then the trail once it has 2 points).

        :param stamp: the trail's header stamp (None: keep the previous one).
        :return: the array (the same object every call; rclpy serializes on publish).
        """
        if stamp is not None:
            self._trail.header.stamp = stamp
        self._trail.points = list(self._points)
        markers = self._array.markers
        has_trail = bool(markers) and markers[-1] is self._trail
        if len(self._points) >= 2 and not has_trail:
            markers.append(self._trail)
        return self._array

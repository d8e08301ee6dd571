"""RViz / Foxglove views of a scenario: the reference path and the tumor/marking markers."""

from __future__ import annotations

from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Path
import numpy as np
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from esd_ros.model.planner import CutPlanner
from esd_ros.model.scenario import Scenario
from esd_ros.topics import BASE_FRAME

MARKER_NAMESPACE = 'esd'
MARKING_POINT_DIAMETER = 0.0004  # m
PATH_LINE_WIDTH = 0.0001         # m
TARGET_COLOR = ColorRGBA(r=0.85, g=0.3, b=0.2, a=0.5)
PRESERVED_COLOR = ColorRGBA(r=0.2, g=0.7, b=0.3, a=0.5)
DEPTH_COLOR = ColorRGBA(r=0.6, g=0.9, b=0.6, a=0.15)
SAFE_POINT_COLOR = ColorRGBA(r=0.1, g=0.3, b=0.95, a=1.0)
UNSAFE_POINT_COLOR = ColorRGBA(r=0.95, g=0.1, b=0.1, a=1.0)
PATH_COLOR = ColorRGBA(r=0.9, g=0.2, b=0.2, a=0.9)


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


def scenario_markers(scenario: Scenario, planner: CutPlanner, stamp: TimeMsg) -> MarkerArray:
    """
    Build the scenario markers.

    Tumor margin spheres (target vs preserved colours), the depth shell, the marking points
    (blue safe, red unsafe) and the reference path as a line strip.

    :param scenario: the effective scenario.
    :param planner: its planner (marking points and path).
    :param stamp: header stamp.
    :return: the markers.
    """
    markers: list[Marker] = []
    for tumor in scenario.tumors:
        color = TARGET_COLOR if tumor.remove else PRESERVED_COLOR
        markers.append(_sphere(len(markers), tumor.center, 2.0 * tumor.margin, color, stamp))
    if scenario.depth is not None:
        shell_center = scenario.tumor(scenario.depth.tumor).center
        markers.append(
            _sphere(len(markers), shell_center, 2.0 * scenario.depth.radius, DEPTH_COLOR, stamp)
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

"""
Packing and unpacking of the contract's messages (no math, no rclpy nodes).

Node files call these so that every node fills a message the same way, and reuse one message
object per publisher: rclpy serializes on publish, so mutating it afterwards is safe and saves an
allocation on the 1 kHz path.
"""

from __future__ import annotations

from collections.abc import Sequence
import math

from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import PointStamped, PoseStamped, TwistStamped
import numpy as np
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from esd_ros.model.timebase import NANOSECONDS_PER_SECOND

LABEL_SEPARATOR = ','


def stamp_to_ns(stamp: TimeMsg) -> int:
    """
    Convert a stamp to integer nanoseconds.

    :param stamp: a builtin_interfaces/Time.
    :return: the same time in integer nanoseconds.
    """
    return stamp.sec * NANOSECONDS_PER_SECOND + stamp.nanosec


def set_stamp(stamp: TimeMsg, time_ns: int) -> None:
    """
    Set a stamp from integer nanoseconds.

    :param stamp: the builtin_interfaces/Time to fill.
    :param time_ns: the time in integer nanoseconds (>= 0).
    """
    stamp.sec, stamp.nanosec = divmod(time_ns, NANOSECONDS_PER_SECOND)


def vector_of(msg_vector: object) -> np.ndarray:
    """
    Read a message vector as an array.

    :param msg_vector: a geometry_msgs Vector3 or Point.
    :return: its (x, y, z) as a float array.
    """
    return np.array((msg_vector.x, msg_vector.y, msg_vector.z), dtype=float)


def set_vector(msg_vector: object, values: Sequence[float]) -> None:
    """
    Fill a message vector.

    :param msg_vector: a geometry_msgs Vector3 or Point to fill.
    :param values: (x, y, z).
    """
    msg_vector.x, msg_vector.y, msg_vector.z = (float(v) for v in values)


def pose_position(msg: PoseStamped) -> np.ndarray:
    """:return: the position of a PoseStamped (m)."""
    return vector_of(msg.pose.position)


def fill_pose(
    msg: PoseStamped,
    time_ns: int,
    position: Sequence[float],
    quaternion: Sequence[float],
) -> None:
    """
    Fill a PoseStamped in place.

    :param msg: the PoseStamped to fill.
    :param time_ns: header stamp (ns).
    :param position: (x, y, z) in m.
    :param quaternion: (x, y, z, w).
    """
    set_stamp(msg.header.stamp, time_ns)
    set_vector(msg.pose.position, position)
    orientation = msg.pose.orientation
    orientation.x, orientation.y, orientation.z, orientation.w = (float(v) for v in quaternion)


def fill_twist(
    msg: TwistStamped,
    time_ns: int,
    linear: Sequence[float],
    angular: Sequence[float] = (0.0, 0.0, 0.0),
) -> None:
    """
    Fill a TwistStamped in place.

    :param msg: the TwistStamped to fill.
    :param time_ns: header stamp (ns).
    :param linear: linear velocity (m/s).
    :param angular: angular velocity (rad/s).
    """
    set_stamp(msg.header.stamp, time_ns)
    set_vector(msg.twist.linear, linear)
    set_vector(msg.twist.angular, angular)


def fill_point(msg: PointStamped, time_ns: int, point: Sequence[float]) -> None:
    """
    Fill a PointStamped in place.

    :param msg: the PointStamped to fill.
    :param time_ns: header stamp (ns).
    :param point: (x, y, z) in m.
    """
    set_stamp(msg.header.stamp, time_ns)
    set_vector(msg.point, point)


def labelled_array(labels: Sequence[str]) -> Float64MultiArray:
    """
    Make a 1-D Float64MultiArray whose single dimension names its entries.

    :param labels: one label per entry; joined with commas in ``layout.dim[0].label``.
    :return: the message, data zero-filled.
    """
    for label in labels:
        if LABEL_SEPARATOR in label:
            raise ValueError(f'label {label!r} must not contain {LABEL_SEPARATOR!r}')
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(
            label=LABEL_SEPARATOR.join(labels), size=len(labels), stride=len(labels)
        )
    ]
    msg.data = [0.0] * len(labels)
    return msg


def array_labels(msg: Float64MultiArray) -> list[str]:
    """:return: the entry labels of an array made by :func:`labelled_array` (or [])."""
    if not msg.layout.dim or not msg.layout.dim[0].label:
        return []
    return msg.layout.dim[0].label.split(LABEL_SEPARATOR)


def all_finite(values: Sequence[float]) -> bool:
    """:return: whether every value is a finite float."""
    return all(math.isfinite(v) for v in values)

"""
Packing, unpacking and checking of the contract's messages (no math, no rclpy nodes).

Node files call these so that every node fills a message the same way, and reuse one message
object per publisher: rclpy serializes on publish, so mutating it afterwards is safe and saves an
allocation on the 1 kHz path.

Labelled arrays (/barrier: one h per constraint; /joint_command: one effort per joint). A
std_msgs/MultiArrayLayout describes the dimensions of an array, not its entries, so there is no
field for one name per entry; :func:`labelled_array` writes the n values as an n x 1 x ... x 1
array, one dimension per entry after the first:

    dim[0]     = {label: DIMENSION_LABEL ('entries'), size: n, stride: n}
    dim[1 + i] = {label: <name of entry i>, size: 1, stride: 1}

Why this layout. Foxglove and PlotJuggler plot a MultiArray's values by index (``data[0]``,
``data.0``) whatever its layout; what they show of the names is the message itself, in their
message inspector (Foxglove's Raw Message panel, PlotJuggler's topic tree). There each name is
now a string of its own, ``layout.dim[1 + i].label`` next to ``data[i]``, instead of one
comma-joined string to split by eye, and a name may hold a comma. The layout stays a valid
MultiArrayLayout for any reader that follows the definition: ``dim[0].stride`` (n) is the
number of values, each stride is the product of the sizes from its dimension on, and a reader
that reshapes by the sizes (a numpy conversion) gets n values, the trailing dimensions of size 1
changing nothing. One dimension per entry alone (n dims of size 1) would read as a single value,
and a label per index has nowhere else to go in a Float64MultiArray. The values are unchanged.

:func:`array_labels` reads both this layout and the previous one (a single dimension whose label
joins the names with LABEL_SEPARATOR), so older bags still name their entries.
"""

from __future__ import annotations

from collections.abc import Sequence
import enum
import math

from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import Point, PointStamped, PoseStamped, TwistStamped, Vector3
import numpy as np
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from esd_ros.contract.errors import EsdError
from esd_ros.contract.units import NS_PER_S

# The previous layout's separator: one dimension, its label the names joined (older bags).
LABEL_SEPARATOR = ','
# The label of the first dimension of a labelled array (the one that holds the n values).
DIMENSION_LABEL = 'entries'


def stamp_to_ns(stamp: TimeMsg) -> int:
    """
    Convert a stamp to integer nanoseconds.

    :param stamp: a builtin_interfaces/Time.
    :return: the same time in integer nanoseconds.
    """
    return stamp.sec * NS_PER_S + stamp.nanosec


def set_stamp(stamp: TimeMsg, time_ns: int) -> None:
    """
    Set a stamp from integer nanoseconds.

    :param stamp: the builtin_interfaces/Time to fill.
    :param time_ns: the time in integer nanoseconds (>= 0).
    """
    stamp.sec, stamp.nanosec = divmod(time_ns, NS_PER_S)


# What the fill_* helpers take: a numpy vector or a sequence of floats.
FloatVector = Sequence[float] | np.ndarray


def vector_of(msg_vector: Vector3 | Point) -> np.ndarray:
    """
    Read a message vector as an array.

    :param msg_vector: a geometry_msgs Vector3 or Point.
    :return: its (x, y, z) as a float array.
    """
    return np.array((msg_vector.x, msg_vector.y, msg_vector.z), dtype=float)


def set_vector(msg_vector: Vector3 | Point, values: FloatVector) -> None:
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
    position: FloatVector,
    quaternion: FloatVector,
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
    linear: FloatVector,
    angular: FloatVector = (0.0, 0.0, 0.0),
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


def fill_point(msg: PointStamped, time_ns: int, point: FloatVector) -> None:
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
    Make a Float64MultiArray of one value per label, each named by a dimension of its own.

    :param labels: one label per entry: ``layout.dim[1 + i].label`` names ``data[i]`` (the
        layout is in the module docstring).
    :return: the message, data zero-filled.
    """
    count = len(labels)
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label=DIMENSION_LABEL, size=count, stride=count),
        *(MultiArrayDimension(label=str(label), size=1, stride=1) for label in labels),
    ]
    msg.data = [0.0] * count
    return msg


def layout_labels(dims: Sequence[MultiArrayDimension]) -> list[str]:
    """
    Read the entry labels of a MultiArrayLayout, in either layout :func:`labelled_array` wrote.

    :param dims: ``layout.dim`` of the message (rclpy or rosbags: label and size are read).
    :return: one label per entry: ``dim[1:]``'s labels when the first dimension holds n values
        and n dimensions of size 1 follow; the first label split at LABEL_SEPARATOR when it is
        the only dimension (the previous layout); else [] (not a labelled array).
    """
    if not dims:
        return []
    head, tail = dims[0], dims[1:]
    if len(tail) == head.size and all(dim.size == 1 for dim in tail):
        return [dim.label for dim in tail]
    if not tail and head.label:
        return head.label.split(LABEL_SEPARATOR)
    return []


def array_labels(msg: Float64MultiArray) -> list[str]:
    """:return: the entry labels of an array made by :func:`labelled_array` (or [])."""
    return layout_labels(msg.layout.dim)


def all_finite(values: FloatVector) -> bool:
    """:return: whether every value is a finite float."""
    return all(math.isfinite(v) for v in values)


# Plausibility bounds of the inputs (SI units): far beyond anything the endoscope can do (a
# 27 mm arm moving at mm/s), so only corrupt or absurd messages exceed them.
MAX_ABS_POSITION_M = 1.0          # tip coordinates
MAX_ABS_SPEED_M_S = 1.0           # tip velocities (the cut runs at 2 mm/s)
MAX_ABS_JOINT_POSITION = 10.0     # m or rad
MAX_ABS_JOINT_VELOCITY = 100.0    # m/s or rad/s
# An effort beyond this multiple of its joint's effort limit is corrupt (rejected); a smaller
# excess is a command to saturate.
ABSURD_EFFORT_FACTOR = 100.0


class Rejection(enum.Enum):
    """Why an input message was rejected (the key it is counted under in /diagnostics)."""

    NON_FINITE = 'non_finite'      # NaN or inf in a field
    ABSURD = 'absurd'              # beyond the plausibility bound of the field
    LENGTH = 'length'              # wrong array length
    JOINT_NAMES = 'joint_names'    # unknown, missing or repeated joint names
    FRAME = 'frame'                # header.frame_id is not the expected frame
    STAMP = 'stamp'                # header stamp ahead of the node clock beyond the skew
    FOREIGN = 'foreign'            # sent while a publisher other than the registry's is matched


class InvalidMessageError(EsdError, ValueError):
    """An input message that must not be used; the node answers with its safe output."""

    def __init__(self, topic: str, rejection: Rejection, detail: str) -> None:
        """
        Describe the rejection.

        :param topic: the topic it came on.
        :param rejection: why.
        :param detail: what exactly is wrong (field and value).
        """
        super().__init__(f'{topic}: {detail}')
        self.topic = topic
        self.rejection = rejection


def _checked(values: Sequence[float], bound: float, topic: str, field: str) -> None:
    for value in values:
        if not math.isfinite(value):
            raise InvalidMessageError(topic, Rejection.NON_FINITE,
                                      f'{field} must be finite, got {list(values)}')
        if abs(value) > bound:
            raise InvalidMessageError(topic, Rejection.ABSURD,
                                      f'{field} must be within +-{bound:g}, got {list(values)}')


def _checked_frame(frame_id: str, expected: str, topic: str) -> None:
    if frame_id != expected:
        raise InvalidMessageError(topic, Rejection.FRAME,
                                  f'header.frame_id must be {expected!r}, got {frame_id!r}')


def read_pose_position(msg: PoseStamped, topic: str, frame: str) -> np.ndarray:
    """
    Read and check the position of a PoseStamped.

    :param msg: the message.
    :param topic: its topic (for the error).
    :param frame: the frame it must be expressed in.
    :return: (x, y, z) in m.
    :raises InvalidMessageError: wrong frame, non-finite or absurd position.
    """
    _checked_frame(msg.header.frame_id, frame, topic)
    point = msg.pose.position
    values = (point.x, point.y, point.z)
    _checked(values, MAX_ABS_POSITION_M, topic, 'pose.position')
    return np.array(values)


def read_twist_linear(msg: TwistStamped, topic: str, frame: str) -> np.ndarray:
    """
    Read and check the linear velocity of a TwistStamped.

    :param msg: the message.
    :param topic: its topic (for the error).
    :param frame: the frame it must be expressed in.
    :return: (vx, vy, vz) in m/s.
    :raises InvalidMessageError: wrong frame, non-finite or absurd velocity.
    """
    _checked_frame(msg.header.frame_id, frame, topic)
    linear = msg.twist.linear
    values = (linear.x, linear.y, linear.z)
    _checked(values, MAX_ABS_SPEED_M_S, topic, 'twist.linear')
    return np.array(values)


def read_joint_state(
    msg: JointState, joint_names: Sequence[str], topic: str
) -> tuple[np.ndarray, np.ndarray]:
    """
    Read and check the positions and velocities of a JointState, in ``joint_names`` order.

    :param msg: the message.
    :param joint_names: the joints expected, exactly these (any order).
    :param topic: its topic (for the error).
    :return: (positions, velocities) in joint_names order.
    :raises InvalidMessageError: unknown/missing/repeated names, wrong lengths, non-finite or
        absurd values.
    """
    names = msg.name
    if len(names) != len(joint_names) or set(names) != set(joint_names):
        raise InvalidMessageError(topic, Rejection.JOINT_NAMES,
                                  f'name must be {list(joint_names)} (any order), got '
                                  f'{list(names)}')
    if len(msg.position) != len(names) or len(msg.velocity) != len(names):
        raise InvalidMessageError(topic, Rejection.LENGTH,
                                  f'position and velocity need {len(names)} entries, got '
                                  f'{len(msg.position)} and {len(msg.velocity)}')
    if list(names) == list(joint_names):
        position, velocity = list(msg.position), list(msg.velocity)
    else:
        order = [list(names).index(name) for name in joint_names]
        position = [msg.position[i] for i in order]
        velocity = [msg.velocity[i] for i in order]
    _checked(position, MAX_ABS_JOINT_POSITION, topic, 'position')
    _checked(velocity, MAX_ABS_JOINT_VELOCITY, topic, 'velocity')
    return np.array(position), np.array(velocity)


def read_effort_command(
    msg: Float64MultiArray, effort_limits: Sequence[float], topic: str
) -> np.ndarray:
    """
    Read and check an effort command (one entry per joint, in joint order).

    :param msg: the message.
    :param effort_limits: each joint's effort limit; more than ABSURD_EFFORT_FACTOR times it
        is rejected (less is saturated by whoever applies it).
    :param topic: its topic (for the error).
    :return: the efforts.
    :raises InvalidMessageError: wrong length, non-finite or absurd effort.
    """
    data = msg.data
    if len(data) != len(effort_limits):
        raise InvalidMessageError(topic, Rejection.LENGTH,
                                  f'data needs {len(effort_limits)} efforts, got {list(data)}')
    values = list(data)
    for value, limit in zip(values, effort_limits, strict=True):
        _checked((value,), ABSURD_EFFORT_FACTOR * limit, topic, 'data')
    return np.array(values)

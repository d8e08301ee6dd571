"""
The one table of topics, message types and QoS, as data (no rclpy).

Nodes, the recorder, the in-process graph and the offline tools all read it, so a topic's name,
type, QoS and how its freshness is judged are written down exactly once.

QoS: reliable keep-last for the control topics (readers depth 10, writers a 1000-message
history so a slow reader in another process loses nothing); reliable transient-local depth 1 for
/scenario, /reference_path and /markers, so a late joiner (RViz, Foxglove, a recorder started
late) gets the last value; /clock as rclpy's time source reads it.

Staleness is *not* a DDS deadline. It is judged in the node, on its own timer, from the age of
each input on the node clock: ``now - header.stamp`` for stamped messages, ``now - receive
time`` for /joint_command (a Float64MultiArray has no header), as ros2_control and MoveIt Servo
do (column ``freshness`` below). Measured on this stack (Fast DDS, 50 ms deadline): set on both
sides, the first missed-deadline event came 48 ms after the publisher stopped and every publish
cost 16 us instead of 12; requested by the subscriber only, the endpoints are incompatible and
0 of 50 messages arrived (what a third-party publisher with default QoS would get); QoS event
callbacks are where the EventsExecutor deadlocks or crashes (rmw_fastrtps #890, rclpy #1644);
and a DDS deadline runs on wall time, meaningless in lockstep. The in-node check needs no rmw
support, reacts on the first tick after the timeout (test_watchdog.py: zero output within the
timeout plus two periods), and makes the watchdog's action (zero output) part of that tick.
"""

from __future__ import annotations

from dataclasses import dataclass
import enum

BASE_FRAME = 'base_link'
CONTROL_QUEUE_DEPTH = 10
# The recorder must never drop a message in lockstep bursts: it is the evidence.
RECORDER_QUEUE_DEPTH = 1000
# A reliable writer drops what its keep-last history no longer holds: a recorder in another
# process that falls 10 messages behind would lose them. Writers keep this much history.
PUBLISHER_HISTORY_DEPTH = 1000


class QosClass(enum.Enum):
    CONTROL = 'control'    # reliable keep-last: state, references and commands
    LATCHED = 'latched'    # reliable transient-local depth 1: late joiners get the last value
    CLOCK = 'clock'        # /clock: reliable publisher, compatible with rclpy's best-effort reader
    # /parameter_events as rclpy publishes it (qos_profile_parameter_events): reliable volatile
    # keep-last 1000, so a burst of parameter declarations at startup is not dropped.
    PARAMETER_EVENTS = 'parameter_events'


class Cadence(enum.Enum):
    ONCE = 'once'          # published once per run (at start)
    PER_TICK = 'per_tick'  # one message per plant tick in lockstep
    PERIODIC = 'periodic'  # at a lower rate of its own (diagnostics, the markers' tip trail)


class Freshness(enum.Enum):
    """How a subscriber judges the age of this topic's latest message (its watchdog)."""

    NOT_WATCHED = 'not_watched'
    HEADER_STAMP = 'header_stamp'    # now - header.stamp, on the subscriber's node clock
    RECEIVE_TIME = 'receive_time'    # now - the time it was received (no header)


@dataclass(frozen=True)
class TopicSpec:
    name: str
    type_name: str         # ROS 2 type name, e.g. 'geometry_msgs/msg/PoseStamped'
    qos_class: QosClass
    publisher: str         # node that publishes it
    subscribers: tuple[str, ...]  # contract nodes that subscribe to it (recorder not listed)
    cadence: Cadence = Cadence.PER_TICK
    freshness: Freshness = Freshness.NOT_WATCHED



PLANNER = 'planner'
SAFETY_FILTER = 'safety_filter'
VELOCITY_CONTROLLER = 'velocity_controller'
ENDOSCOPE_PLANT = 'endoscope_plant'
RECORDER = 'recorder'
CONTRACT_NODES = (PLANNER, SAFETY_FILTER, VELOCITY_CONTROLLER, ENDOSCOPE_PLANT, RECORDER)

SCENARIO = '/scenario'
REFERENCE_PATH = '/reference_path'
REFERENCE = '/reference'
DESIRED_TWIST = '/desired_twist'
MARKERS = '/markers'
SAFE_TWIST = '/safe_twist'
BARRIER = '/barrier'
JOINT_COMMAND = '/joint_command'
JOINT_STATES = '/joint_states'
EE_POSE = '/ee_pose'
EE_TWIST = '/ee_twist'
CLOCK = '/clock'
DIAGNOSTICS = '/diagnostics'
PARAMETER_EVENTS = '/parameter_events'

TOPICS: dict[str, TopicSpec] = {
    spec.name: spec
    for spec in (
        TopicSpec(SCENARIO, 'std_msgs/msg/String', QosClass.LATCHED, PLANNER, (),
                  Cadence.ONCE),
        TopicSpec(REFERENCE_PATH, 'nav_msgs/msg/Path', QosClass.LATCHED, PLANNER, (),
                  Cadence.ONCE),
        TopicSpec(REFERENCE, 'geometry_msgs/msg/PointStamped', QosClass.CONTROL, PLANNER, ()),
        TopicSpec(DESIRED_TWIST, 'geometry_msgs/msg/TwistStamped', QosClass.CONTROL, PLANNER,
                  (SAFETY_FILTER,), freshness=Freshness.HEADER_STAMP),
        # The static scenario markers plus the tip trail, republished whole at the trail rate:
        # a transient-local late joiner gets the last message only, so it must hold everything.
        TopicSpec(MARKERS, 'visualization_msgs/msg/MarkerArray', QosClass.LATCHED, PLANNER, (),
                  Cadence.PERIODIC),
        TopicSpec(SAFE_TWIST, 'geometry_msgs/msg/TwistStamped', QosClass.CONTROL,
                  SAFETY_FILTER, (VELOCITY_CONTROLLER,), freshness=Freshness.HEADER_STAMP),
        TopicSpec(BARRIER, 'std_msgs/msg/Float64MultiArray', QosClass.CONTROL, SAFETY_FILTER, ()),
        TopicSpec(JOINT_COMMAND, 'std_msgs/msg/Float64MultiArray', QosClass.CONTROL,
                  VELOCITY_CONTROLLER, (ENDOSCOPE_PLANT,), freshness=Freshness.RECEIVE_TIME),
        TopicSpec(JOINT_STATES, 'sensor_msgs/msg/JointState', QosClass.CONTROL,
                  ENDOSCOPE_PLANT, (VELOCITY_CONTROLLER,), freshness=Freshness.HEADER_STAMP),
        TopicSpec(EE_POSE, 'geometry_msgs/msg/PoseStamped', QosClass.CONTROL, ENDOSCOPE_PLANT,
                  (PLANNER, SAFETY_FILTER), freshness=Freshness.HEADER_STAMP),
        TopicSpec(EE_TWIST, 'geometry_msgs/msg/TwistStamped', QosClass.CONTROL,
                  ENDOSCOPE_PLANT, ()),
        TopicSpec(CLOCK, 'rosgraph_msgs/msg/Clock', QosClass.CLOCK, ENDOSCOPE_PLANT, ()),
    )
}
# /diagnostics has one publisher per node; it is recorded like the rest.
DIAGNOSTICS_SPEC = TopicSpec(
    DIAGNOSTICS, 'diagnostic_msgs/msg/DiagnosticArray', QosClass.CONTROL, '*', (),
    Cadence.PERIODIC,
)
# Every node's rclpy publishes rcl_interfaces/ParameterEvent here when a parameter is declared
# or set (`ros2 param set`): recorded, so the verifier knows the alpha in force at each tick.
PARAMETER_EVENTS_SPEC = TopicSpec(
    PARAMETER_EVENTS, 'rcl_interfaces/msg/ParameterEvent', QosClass.PARAMETER_EVENTS, '*', (),
    Cadence.PERIODIC,
)
PARAMETER_EVENTS_DEPTH = 1000
_NODE_WIDE_SPECS = {spec.name: spec for spec in (DIAGNOSTICS_SPEC, PARAMETER_EVENTS_SPEC)}
RECORDED_TOPICS: tuple[TopicSpec, ...] = (
    *TOPICS.values(), DIAGNOSTICS_SPEC, PARAMETER_EVENTS_SPEC,
)


@dataclass(frozen=True)
class QosSpec:
    """A topic's QoS as data (esd_ros.ros.qos turns it into an rclpy profile)."""

    reliable: bool
    transient_local: bool
    depth: int


def qos_spec(qos_class: QosClass, *, depth: int | None = None) -> QosSpec:
    """
    Give the QoS of a topic class.

    :param qos_class: the topic's class.
    :param depth: keep-last depth override (the recorder reads with a deeper queue).
    :return: the QoS (always keep-last, reliable).
    """
    if qos_class is QosClass.PARAMETER_EVENTS:
        return QosSpec(True, False, PARAMETER_EVENTS_DEPTH if depth is None else depth)
    if qos_class is QosClass.LATCHED:
        return QosSpec(True, True, 1 if depth is None else depth)
    return QosSpec(True, False, CONTROL_QUEUE_DEPTH if depth is None else depth)


def topic_spec(name: str) -> TopicSpec:
    """
    Look a recorded topic up (the contract's topics plus the node-wide ones).

    :param name: the topic.
    :return: its spec.
    :raises KeyError: for a topic outside the contract.
    """
    return _NODE_WIDE_SPECS.get(name) or TOPICS[name]


def publisher_qos_spec(name: str, *, depth: int | None = None) -> QosSpec:
    """
    Give the QoS a node publishes a contract topic with.

    :param name: a topic of the contract.
    :param depth: keep-last depth override (default: a deep history, except latched topics).
    :return: the writer side's QoS.
    """
    spec = topic_spec(name)
    if depth is None and spec.qos_class is not QosClass.LATCHED:
        depth = PUBLISHER_HISTORY_DEPTH
    return qos_spec(spec.qos_class, depth=depth)


# One message per plant tick on each of these in lockstep (the drain and the tests count them),
# in the causal order of a tick.
PER_TICK_TOPICS = (
    CLOCK, JOINT_STATES, EE_TWIST, EE_POSE, REFERENCE, DESIRED_TWIST, SAFE_TWIST, BARRIER,
    JOINT_COMMAND,
)
# Transient-local topics published exactly once per run (/markers is latched but periodic).
LATCHED_TOPICS = tuple(
    name for name, spec in TOPICS.items()
    if spec.qos_class is QosClass.LATCHED and spec.cadence is Cadence.ONCE
)

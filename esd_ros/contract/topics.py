"""
The one table of topics, message types and QoS, as data (no rclpy).

Nodes, the recorder, the in-process graph and the offline tools all read it, so a topic's name,
type, QoS and how its freshness is judged are written down exactly once.

QoS, each side (column ``qos_class`` below; esd_ros.ros.qos builds the profiles):

============  ==================================  =========================================
class         writers offer                       readers request
============  ==================================  =========================================
CONTROL       reliable, volatile, keep-last 1000  reliable, keep-last 10
STATE         reliable, volatile, keep-last 1000  realtime: best-effort, keep-last 10;
                                                  lockstep: reliable, keep-last 10
LATCHED       reliable, transient-local, depth 1  reliable, transient-local, depth 1
CLOCK         reliable, keep-last 1000            best-effort depth 1 (rclpy's time source)
============  ==================================  =========================================

Why: commands and references (CONTROL) are reliable, and writers keep a deep history so a slow
reader in another process (the recorder) loses nothing. Measured state (STATE: /joint_states,
/ee_pose) is what a robot driver publishes, and most drivers (and ``ros2 topic pub
--qos-reliability best_effort``) offer best-effort: a reliable reader is incompatible with them
and hears nothing, a best-effort reader matches reliable and best-effort writers alike. In
realtime the newest state is what counts, so readers take state best-effort; in lockstep every
state message is a tick the loop must see (a lost one stalls it), the plant is the simulated one
and offers reliable, so readers stay reliable. /scenario, /reference_path and /markers are
latched so a late joiner (RViz, Foxglove, a recorder started late) gets the last value.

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
import re

from esd_ros.contract.errors import EsdError

BASE_FRAME = 'base_link'
CONTROL_QUEUE_DEPTH = 10
# The recorder must never drop a message in lockstep bursts: it is the evidence.
RECORDER_QUEUE_DEPTH = 1000
# A reliable writer drops what its keep-last history no longer holds: a recorder in another
# process that falls 10 messages behind would lose them. Writers keep this much history.
PUBLISHER_HISTORY_DEPTH = 1000


class QosClass(enum.Enum):
    CONTROL = 'control'    # reliable keep-last: references and commands
    # Measured state: written reliable, read best-effort in realtime (robot drivers offer it)
    STATE = 'state'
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
        TopicSpec(JOINT_STATES, 'sensor_msgs/msg/JointState', QosClass.STATE,
                  ENDOSCOPE_PLANT, (VELOCITY_CONTROLLER,), freshness=Freshness.HEADER_STAMP),
        TopicSpec(EE_POSE, 'geometry_msgs/msg/PoseStamped', QosClass.STATE, ENDOSCOPE_PLANT,
                  (PLANNER, SAFETY_FILTER), freshness=Freshness.HEADER_STAMP),
        TopicSpec(EE_TWIST, 'geometry_msgs/msg/TwistStamped', QosClass.STATE,
                  ENDOSCOPE_PLANT, ()),
        TopicSpec(CLOCK, 'rosgraph_msgs/msg/Clock', QosClass.CLOCK, ENDOSCOPE_PLANT, ()),
    )
}
# /diagnostics has one publisher per node; it is recorded like the rest.
DIAGNOSTICS_SPEC = TopicSpec(
    DIAGNOSTICS, 'diagnostic_msgs/msg/DiagnosticArray', QosClass.CONTROL, '*', (),
    Cadence.PERIODIC,
)
# Every /diagnostics report carries, per topic its node publishes (by its table name), the
# messages sent so far under this key prefix; the node's final report (at its stop, after its
# last message) is marked with the final key, so a verifier can count what a bag lacks.
DIAGNOSTICS_SENT_PREFIX = 'sent:'
DIAGNOSTICS_FINAL_KEY = 'final'
# Every node's rclpy publishes rcl_interfaces/ParameterEvent here when a parameter is declared
# or set (`ros2 param set`): recorded, so the verifier knows the alpha in force at each tick.
PARAMETER_EVENTS_SPEC = TopicSpec(
    PARAMETER_EVENTS, 'rcl_interfaces/msg/ParameterEvent', QosClass.PARAMETER_EVENTS, '*', (),
    Cadence.PERIODIC,
)
PARAMETER_EVENTS_DEPTH = 1000
# metadata.yaml custom_data key: the topics (comma-separated table names) of which the recorder
# wrote only every N-th message (its decimate_topics parameter).
DECIMATED_TOPICS_KEY = 'esd_ros.decimated_topics'
# Lockstep back-pressure (esd_ros.core.backpressure): the recorder grants the plant the highest
# tick it may publish (std_msgs/UInt64). Latched, so the plant gets the latest grant whenever it
# matches. Flow control, not a command (it can only hold the plant's lockstep back): not
# recorded and not part of the connectivity check; a plant with no grant publisher runs ungated.
RECORDER_CREDIT = '/recorder_credit'
RECORDER_CREDIT_SPEC = TopicSpec(
    RECORDER_CREDIT, 'std_msgs/msg/UInt64', QosClass.LATCHED, RECORDER, (), Cadence.PERIODIC,
)
_NODE_WIDE_SPECS = {spec.name: spec for spec in (DIAGNOSTICS_SPEC, PARAMETER_EVENTS_SPEC,
                                                  RECORDER_CREDIT_SPEC)}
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


def subscription_qos_spec(name: str, *, realtime: bool,
                          depth: int | None = None) -> QosSpec:
    """
    Give the QoS a contract node subscribes to a topic with.

    :param name: a topic of the contract.
    :param realtime: whether the node runs in realtime (state is then read best-effort).
    :param depth: keep-last depth override.
    :return: the reader side's QoS.
    """
    spec = topic_spec(name)
    base = qos_spec(spec.qos_class, depth=depth)
    if spec.qos_class is QosClass.STATE and realtime:
        return QosSpec(False, base.transient_local, base.depth)
    return base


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


ROOT_NAMESPACE = '/'
# Names that stay absolute in a namespaced graph: rclpy's time source reads /clock and every
# node's rclpy publishes /parameter_events there, whatever the node's namespace.
GLOBAL_TOPICS = frozenset({CLOCK, PARAMETER_EVENTS})


class NamespaceError(EsdError, ValueError):
    """A ROS namespace that is not valid (it names the namespace and the rule it breaks)."""


_NAMESPACE_TOKEN = re.compile(r'[A-Za-z_][A-Za-z0-9_]*')


def parse_namespace(text: str) -> str:
    """
    Check a ROS 2 node namespace, as rcl's validation would.

    :param text: ``/arm1`` or ``arm1`` (made absolute), ``/`` for the root.
    :return: the absolute namespace, with no trailing slash (``/`` stays ``/``).
    :raises NamespaceError: for an empty token, a token starting with a digit or holding
        characters other than letters, digits and underscores.
    """
    namespace = text if text.startswith('/') else f'/{text}'
    if namespace == ROOT_NAMESPACE:
        return namespace
    tokens = namespace[1:].removesuffix('/').split('/')
    for token in tokens:
        if not _NAMESPACE_TOKEN.fullmatch(token):
            raise NamespaceError(
                f'namespace {text!r}: {token!r} is not a valid name token (letters, digits and '
                'underscores, not starting with a digit, separated by single slashes)')
    return '/' + '/'.join(tokens)


def node_topic(name: str) -> str:
    """
    Give the name a node creates its endpoint with: relative, so the node's namespace applies.

    The table's names are those of a graph in the root namespace (and of its bag); nodes
    publish and subscribe with the relative form, as ros2/demos does, so ``-r __ns:=/arm1``
    moves a node's topics with it and two graphs run side by side in /arm1 and /arm2.

    :param name: a topic of the table (``/ee_pose``).
    :return: ``ee_pose``; /clock and /parameter_events unchanged.
    """
    return name if name in GLOBAL_TOPICS else name.lstrip('/')


def namespaced(name: str, namespace: str) -> str:
    """
    Give a table topic's full name in a namespace (what a recorder there writes in its bag).

    :param name: a topic of the table (``/ee_pose``).
    :param namespace: a node namespace (``/``, ``/arm1``).
    :return: ``/arm1/ee_pose``; /clock and /parameter_events unchanged.
    """
    if name in GLOBAL_TOPICS or namespace in ('', ROOT_NAMESPACE):
        return name
    return f'{namespace.rstrip("/")}/{name.lstrip("/")}'


def split_namespace(name: str) -> tuple[str, str] | None:
    """
    Split a recorded topic name into a namespace and the table's name of the topic.

    :param name: a full topic name from a bag (``/arm1/ee_pose``, ``/ee_pose``).
    :return: (namespace, table name), e.g. ('/arm1', '/ee_pose') or ('/', '/ee_pose'); None
        for a topic that is not the table's in any namespace (and for the global ones).
    """
    for table_name in _NAMESPACED_NAMES:
        if name == table_name:
            return ROOT_NAMESPACE, table_name
        if name.endswith(table_name):
            prefix = name[:-len(table_name)]
            if prefix.startswith('/'):
                try:
                    return parse_namespace(prefix), table_name
                except NamespaceError:
                    continue
    return None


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

# The table's topics that follow a graph's namespace in a bag, longest first (so
# '/reference_path' is matched before a shorter name it ends with could be): /clock too, which a
# namespaced lockstep graph remaps into its namespace; not /parameter_events.
_NAMESPACED_NAMES = tuple(sorted(
    (spec.name for spec in (*RECORDED_TOPICS, RECORDER_CREDIT_SPEC)
     if spec.name != PARAMETER_EVENTS),
    key=len, reverse=True,
))

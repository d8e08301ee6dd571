"""
The whole node graph in one process on one executor (what `esd sim` and the tests run).

The nodes are the registry's (esd_ros/contract/registry.py: which, their classes, the run
settings each takes, their timers' phases), built in its order on one explicit rclpy context.
The plant starts only when every subscription of
the contract has matched, so the recorder sees tick 0. lockstep: the run ends when the command
of the final tick has reached the plant. realtime: the nodes' fixed-rate timers (in the causal
order of their phases, see esd_ros/ros/timing.py) run on wall time, the executor driven by
spin_once, until the plant has integrated the run duration; then every timer stops, the plant's
first. Either way (and on Ctrl-C, with a deadline) the recorder is then drained until it holds
every message the nodes published, the plant's last state included, and closed.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib import import_module
from pathlib import Path
import signal
import threading
import time
from types import FrameType
from typing import Any, Protocol, TypeVar, cast

import rclpy
from rclpy.clock import ROSClock
from rclpy.context import Context
from rclpy.executors import Executor
from rclpy.logging import LoggingSeverity
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rclpy.time_source import TimeSource

from esd_ros.contract.errors import EsdError
from esd_ros.contract.modes import ReferenceMode, RunMode
from esd_ros.contract.registry import (
    LOOP_CHAIN,
    NODES,
    Endpoints,
    NodeSpec,
    RunParameter,
    expected_endpoints,
    missing_links,
    node_spec,
)
from esd_ros.contract.topics import (
    CLOCK,
    EE_POSE,
    ENDOSCOPE_PLANT,
    PLANNER,
    RECORDER,
    SAFETY_FILTER,
    VELOCITY_CONTROLLER,
    node_topic,
)
from esd_ros.contract.units import NS_PER_S
from esd_ros.ros.diagnostics import CountedPublisher, PublishTap
from esd_ros.ros.discovery import graph_endpoints
from esd_ros.ros.executors import ExecutorKind, make_executor
from esd_ros.ros.nodes.endoscope_plant import EndoscopePlantNode
from esd_ros.ros.nodes.planner import PlannerNode
from esd_ros.ros.nodes.recorder import RecorderNode
from esd_ros.ros.nodes.safety_filter import SafetyFilterNode
from esd_ros.ros.nodes.velocity_controller import VelocityControllerNode
from esd_ros.ros.parameters import LoopSettings
from esd_ros.ros.timing import FixedRateTimer

SPIN_TIMEOUT_S = 0.05
# s the recorder must receive nothing new before a replacement's topics count as drained
REPLACEMENT_QUIET_S = 0.2
DEFAULT_CONNECT_TIMEOUT_S = 15.0
DEFAULT_STALL_TIMEOUT_S = 10.0
# How often the run looks for publishers outside the process on topics recorded at the
# publishers (a graph query): lockstep every this many ticks, at most every period of wall time.
FOREIGN_CHECK_TICKS = 100
FOREIGN_CHECK_PERIOD_S = 0.5


class GraphError(EsdError, RuntimeError):
    """The in-process graph could not connect, or stopped making progress."""


class NodeFactory(Protocol):
    """A registry node's class: it names itself, and takes its context and parameters."""

    def __call__(self, *, context: Context | None = None,
                 parameter_overrides: list[Parameter] | None = None) -> Node: ...


# The stages a test may swap for its own node; the graph drives the plant and the recorder.
REPLACEABLE_NODES = (PLANNER, SAFETY_FILTER, VELOCITY_CONTROLLER)


@dataclass(frozen=True)
class GraphOptions:
    scenario: str                      # path or bundled name, as the nodes' `scenario` parameter
    bag: Path
    mode: RunMode = RunMode.LOCKSTEP
    executor: ExecutorKind = ExecutorKind.EVENTS
    rate_hz: float = 1000.0            # plant rate; the other nodes' default rate too
    duration: float | None = None      # s; None: the scenario's run duration
    alpha: float | None = None         # 1/s; None: the scenario's
    reference: ReferenceMode | None = None  # None: the scenario's
    node_parameters: dict[str, dict[str, Any]] = field(default_factory=dict)
    log_level: str = 'warn'            # rcutils severity for the nodes' loggers
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S
    stall_timeout_s: float = DEFAULT_STALL_TIMEOUT_S
    # Record the per-tick topics at their publishers (and, in lockstep, set every node's clock
    # from the plant's /clock in the process) instead of through DDS subscriptions: the same
    # bag for ~25 % less work per tick. A topic that also has a publisher outside the process
    # at the start stays on its subscription; off: every topic does.
    record_at_publishers: bool = True
    # Registry name -> a callable building the node to run instead of ours (a user's own
    # planner, filter or controller): called as our node class is, with ``context`` and
    # ``parameter_overrides``; the node must take the same name and the contract's topics.
    replace: Mapping[str, NodeFactory] = field(default_factory=dict)


@dataclass(frozen=True)
class LoopReport:
    """How one node's realtime timer kept its rate (from its TickMonitor)."""

    node: str
    rate_hz: float                # configured
    achieved_rate_hz: float       # callbacks per second over the run
    ticks: int
    late_ticks: int               # started more than half a period after their slot
    missed_periods: int           # slots without a callback (the timer skips them)

    @property
    def late_share(self) -> float:
        """:return: late ticks over all ticks."""
        return self.late_ticks / self.ticks if self.ticks else 0.0


@dataclass(frozen=True)
class GraphRunResult:
    bag: Path
    ticks: int                  # plant steps taken
    sim_seconds: float
    wall_seconds: float         # from the plant's start to the last tick
    message_counts: dict[str, int]
    interrupted: bool
    loops: tuple[LoopReport, ...] = ()   # realtime: one per timer-driven node
    dropped_periods: int = 0    # realtime: plant periods skipped after stalls beyond its catch-up
    # Recorded at the publishers, yet published from outside the process too (found during the
    # run): the bag lacks those outside messages.
    unrecorded_foreign_topics: tuple[str, ...] = ()
    # The header stamp of the last state the plant published (/ee_pose), and how many it
    # published: the bag ends with that state once the recorder is drained.
    last_state_stamp_ns: int | None = None
    states_published: int = 0
    drained: bool = True        # False: the recorder still missed messages at the deadline

    @property
    def speed_factor(self) -> float:
        """:return: simulated seconds per wall-clock second."""
        return self.sim_seconds / self.wall_seconds if self.wall_seconds > 0 else float('inf')


def _severity(level: str) -> LoggingSeverity:
    """
    Read an rcutils severity name.

    :param level: e.g. 'warn' (any case).
    :return: the severity.
    :raises GraphError: for a name rcutils does not have.
    """
    try:
        return LoggingSeverity[level.upper()]
    except KeyError as err:
        names = ', '.join(severity.name.lower() for severity in LoggingSeverity)
        raise GraphError(f'log_level: {level!r} is not one of {names}') from err


def _own_endpoints(node: Node) -> tuple[set[str], set[str]]:
    """:return: the resolved topic names a node publishes and subscribes to, from the node."""
    return ({publisher.topic_name for publisher in node.publishers},
            {subscription.topic_name for subscription in node.subscriptions})


def _overrides(values: dict[str, Any]) -> list[Parameter]:
    return [Parameter(name, value=value) for name, value in values.items()]


def _record_tap(record: Callable[[bytes], None]) -> PublishTap:
    def tap(msg: Any, serialized: bytes) -> None:
        record(serialized)

    return tap


def _stamp_ns(msg: Any) -> int:
    stamp = msg.header.stamp
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def _clock_tap(clock_source: TimeSource, record: Callable[[bytes], None] | None) -> PublishTap:
    # The clocks move before /clock itself is recorded: it is recorded at its own time.
    set_clocks = clock_source.clock_callback

    def tap(msg: Any, serialized: bytes) -> None:
        set_clocks(msg)
        if record is not None:
            record(serialized)

    return tap


NodeT = TypeVar('NodeT', bound=Node)
_BUILD_ORDER = (*(spec for spec in NODES if spec.name == RECORDER),
                *reversed([spec for spec in NODES if spec.name != RECORDER]))
# The registry's timer-driven nodes, in causal order (phase 0 first).
_TIMED_SPECS = tuple(node_spec(name) for name in LOOP_CHAIN)


class TimedNode(Protocol):
    """A node that runs on a realtime timer of its own (the registry gives it a phase)."""

    settings: LoopSettings

    @property
    def timer(self) -> FixedRateTimer | None: ...

    def get_name(self) -> str: ...


# What signal.signal() returns: a handler, SIG_DFL/SIG_IGN (ints), or None.
SignalHandler = Callable[[int, FrameType | None], Any] | int | None


def node_class(spec: NodeSpec) -> NodeFactory:
    """
    Import a registry node's class.

    :param spec: its registry entry (module and class as data).
    :return: the rclpy Node subclass.
    :raises GraphError: when the entry does not name one.
    """
    factory = getattr(import_module(spec.module), spec.class_name, None)
    if not (isinstance(factory, type) and issubclass(factory, Node)):
        raise GraphError(f'node registry: {spec.module}.{spec.class_name} (node {spec.name!r}) '
                         'is not an rclpy Node class')
    # Node's own constructor takes the node name first; each registry class fixes its own.
    return cast(NodeFactory, factory)


def _timer(node: TimedNode) -> FixedRateTimer:
    """
    Return a timer-driven node's realtime timer.

    :param node: the node.
    :return: its timer.
    :raises GraphError: when it has none (not in realtime).
    """
    timer = node.timer
    if timer is None:
        raise GraphError(f'{node.get_name()} has no realtime timer')
    return timer


def run_parameters(spec: NodeSpec, options: GraphOptions,
                   plant_duration_s: float | None) -> dict[str, Any]:
    """
    Choose the parameters the graph gives one node: the run settings the registry says it takes.

    :param spec: the node's registry entry.
    :param options: the run.
    :param plant_duration_s: the run length the plant runs (None: the scenario's, lockstep).
    :return: parameter name -> value, the run's ``node_parameters`` of the node last.
    """
    lockstep = options.mode is RunMode.LOCKSTEP
    parameters: dict[str, Any] = {}
    if spec.takes(RunParameter.SIM_TIME):
        parameters['use_sim_time'] = lockstep
    if spec.takes(RunParameter.LOOP):
        # Every node in the graph's mode at the graph's rate; realtime timers start when the
        # graph is connected (autostart false), the plant's first.
        parameters.update(mode=options.mode.value, rate_hz=float(options.rate_hz),
                          autostart=False)
    if spec.takes(RunParameter.SCENARIO):
        parameters['scenario'] = options.scenario
    if spec.takes(RunParameter.ALPHA) and options.alpha is not None:
        parameters['alpha'] = float(options.alpha)
    if spec.takes(RunParameter.REFERENCE) and options.reference is not None:
        parameters['reference'] = options.reference.value
    if spec.takes(RunParameter.DURATION):
        # The plant runs the run length (realtime: it must have one); the others only record
        # an override of it.
        duration = plant_duration_s if spec.name == ENDOSCOPE_PLANT else options.duration
        if duration is not None:
            parameters['duration'] = float(duration)
    if spec.takes(RunParameter.BAG):
        parameters['bag'] = str(options.bag)
    parameters.update(options.node_parameters.get(spec.name, {}))
    return parameters


class InProcessGraph:
    """The registry's nodes (recorder, planner, filter, controller, plant) in one process."""

    def __init__(self, options: GraphOptions, *, context: Context | None = None) -> None:
        """
        Create the context, the nodes and the executor (nothing moves until :meth:`run`).

        :param options: what to run.
        :param context: an initialised context to build the nodes in (a test's; the caller
            shuts it down); None: the graph creates and shuts down its own.
        :raises GraphError: for a ``replace`` entry that is not a replaceable stage, a
            replacement of the wrong name, or a context that is not initialised.
        """
        unknown = sorted(set(options.replace) - set(REPLACEABLE_NODES))
        if unknown:
            raise GraphError(f'replace: {", ".join(unknown)} cannot be replaced (the graph '
                             f'drives the plant and the recorder itself); replaceable: '
                             f'{", ".join(REPLACEABLE_NODES)}')
        if context is not None and not context.ok():
            raise GraphError('the context given to the in-process graph is not initialised '
                             '(rclpy.init(context=...) first)')
        self.options = options
        self._owns_context = context is None
        self.context = Context() if context is None else context
        if self._owns_context:
            # rclpy's own SIGINT handler would only shut the context down (the run went on
            # here); with it off, run() handles SIGINT/SIGTERM itself and closes the bag.
            rclpy.init(
                args=['--ros-args', '--log-level', options.log_level],
                context=self.context,
                signal_handler_options=SignalHandlerOptions.NO,
            )
        self.nodes: list[Node] = []
        self.nodes_by_name: dict[str, Node] = {}
        self._executor: Executor | None = None
        self._clock_readers: tuple[str, ...] = ()
        self._tapped: dict[str, list[CountedPublisher]] = {}
        self._unrecorded_foreign: list[str] = []
        self._next_foreign_check = 0.0
        self._stop_requested = False
        self._last_state_stamp_ns: int | None = None
        try:
            self._create_nodes()
        except BaseException:
            self.close()
            raise

    @property
    def executor(self) -> Executor:
        """:return: the executor spinning every node."""
        if self._executor is None:
            raise GraphError('the in-process graph has no executor (closed, or not built)')
        return self._executor

    def _create_nodes(self) -> None:
        options = self.options
        lockstep = options.mode is RunMode.LOCKSTEP
        plant_duration_s = options.duration
        if plant_duration_s is None and not lockstep:
            from esd_ros.core.planner import CutPlanner
            from esd_ros.core.scenario import load_scenario

            plant_duration_s = CutPlanner(load_scenario(options.scenario).with_overrides(
                alpha=options.alpha, reference=options.reference)).duration
        # The recorder first, so it is there before anything is published (the planner's
        # latched topics are, while it is built); then the others plant first, the reverse of
        # the registry's start order. A writer hands a message to its readers here in the order
        # it matched them: built this way the recorder's /clock subscription comes after its
        # own TimeSource's, so a bag recorded by subscription has the record times of one
        # recorded at the publishers (test_graph compares the two).
        for spec in _BUILD_ORDER:
            overrides = _overrides(run_parameters(spec, options, plant_duration_s))
            factory = options.replace.get(spec.name) or node_class(spec)
            if not self._owns_context:
                # The context's --log-level is its owner's: the run's level per node instead,
                # set by name before the node logs its first line.
                rclpy.logging.set_logger_level(spec.name, _severity(options.log_level))
            node = factory(context=self.context, parameter_overrides=overrides)
            self._check_built(spec.name, node)
            self.nodes.append(node)
            self.nodes_by_name[spec.name] = node
        self.recorder = self._node(RECORDER, RecorderNode)
        self.plant = self._node(ENDOSCOPE_PLANT, EndoscopePlantNode)
        if lockstep:
            # Each sim-time node's TimeSource subscribes to /clock (unless they share one).
            self._clock_readers = tuple(spec.name for spec in NODES
                                        if spec.takes(RunParameter.SIM_TIME))
        if options.record_at_publishers:
            self._record_at_publishers()
        self._executor = make_executor(options.executor, context=self.context)
        for node in self.nodes:
            self._executor.add_node(node)

    def _check_built(self, name: str, node: object) -> None:
        """
        Check that a factory built a node of the registry's name in the graph's context.

        :param name: the registry name.
        :param node: what the factory returned.
        :raises GraphError: naming what is wrong (the node is destroyed).
        """
        problem = None
        if not isinstance(node, Node):
            problem = f'returned a {type(node).__name__}, not an rclpy Node'
        elif node.get_name() != name:
            problem = (f"built a node named {node.get_name()!r}: the graph and the other nodes' "
                       f'publisher checks know it as {name!r}')
        elif node.context is not self.context:
            problem = "built its node in another context than the graph's"
        if problem is None:
            return
        if isinstance(node, Node):
            node.destroy_node()
        raise GraphError(f'replace[{name!r}] {problem}')

    @property
    def replaced(self) -> tuple[str, ...]:
        """:return: the stages this graph runs a replacement for."""
        return tuple(name for name in REPLACEABLE_NODES if name in self.options.replace)

    @property
    def planner(self) -> PlannerNode:
        """:return: our planner node (GraphError when it was replaced)."""
        return self._node(PLANNER, PlannerNode)

    @property
    def safety_filter(self) -> SafetyFilterNode:
        """:return: our safety filter node (GraphError when it was replaced)."""
        return self._node(SAFETY_FILTER, SafetyFilterNode)

    @property
    def controller(self) -> VelocityControllerNode:
        """:return: our velocity controller node (GraphError when it was replaced)."""
        return self._node(VELOCITY_CONTROLLER, VelocityControllerNode)

    def _node(self, name: str, kind: type[NodeT]) -> NodeT:
        """
        Look up a node the graph drives directly, by its registry name.

        :param name: the registry name.
        :param kind: the class the graph drives it as.
        :return: the node.
        :raises GraphError: when the registry built something else under that name.
        """
        node = self.nodes_by_name.get(name)
        if not isinstance(node, kind):
            raise GraphError(f'node registry: {name!r} must be a {kind.__name__}, got '
                             f'{type(node).__name__}')
        return node

    def _record_at_publishers(self) -> None:
        """
        Record every topic whose publishers here have sent nothing yet at those publishers.

        The latched topics (published while the nodes were built) stay on their subscriptions.
        In lockstep the plant's /clock then also sets the clocks of the other nodes directly,
        through one rclpy TimeSource, instead of one /clock delivery per node and tick; each
        clock changes at the same point of the tick's causal order as with its own subscription
        (before anything computed from the new state), so stamps and record times are the same.
        """
        publishers: dict[str, list[CountedPublisher]] = {}
        for node in self.nodes:
            for topic, publisher in getattr(node, 'publishers_by_topic', {}).items():
                publishers.setdefault(topic, []).append(publisher)
        clock_untouched = CLOCK in publishers and not any(
            sender.count for sender in publishers[CLOCK])
        shared_clock = (self._share_sim_clock()
                        if self.options.mode is RunMode.LOCKSTEP and clock_untouched else None)
        for topic, senders in publishers.items():
            if any(sender.count for sender in senders):
                continue
            record = self.recorder.record_at_publisher(topic)
            if topic == CLOCK and shared_clock is not None:
                tap = _clock_tap(shared_clock, record)
            elif record is None:
                continue
            else:
                tap = _record_tap(record)
            if topic == EE_POSE:
                tap = self._state_witness(tap)
            for sender in senders:
                sender.set_tap(tap)
            self._tapped[topic] = senders

    def _state_witness(self, then: PublishTap | None = None) -> PublishTap:
        """
        Wrap a tap of the plant's /ee_pose so that it also notes the stamp of each state.

        :param then: the tap that records the state (None: only note it).
        :return: the tap to set.
        """
        def tap(msg: Any, serialized: bytes) -> None:
            self._last_state_stamp_ns = _stamp_ns(msg)
            if then is not None:
                then(msg, serialized)

        return tap

    def _witness_plant_states(self) -> None:
        """Before the run: note the plant's states where /ee_pose is recorded by subscription."""
        if EE_POSE not in self._tapped:
            self.plant.publishers_by_topic[EE_POSE].set_tap(self._state_witness())

    def _share_sim_clock(self) -> TimeSource | None:
        """
        Move the sim-time nodes' clocks from their own /clock subscriptions to one TimeSource.

        :return: the TimeSource the /clock tap feeds, or None where this rclpy has no per-node
            TimeSource to detach (each node then keeps its subscription).
        """
        moved: list[tuple[TimeSource, ROSClock]] = []
        for node in self.nodes:
            if node is self.plant:
                continue
            source, clock = getattr(node, '_time_source', None), node.get_clock()
            if not isinstance(source, TimeSource) or not isinstance(clock, ROSClock):
                return None
            moved.append((source, clock))
        shared = TimeSource()  # no node: it subscribes to nothing, the /clock tap feeds it
        shared.ros_time_is_active = True
        for source, clock in moved:
            # rclpy has no public accessor for a node's TimeSource; detach_node() destroys its
            # /clock subscription and leaves the clock on sim time (use_sim_time stays true).
            source.detach_node()
            shared.attach_clock(clock)
        self._clock_readers = ()
        return shared

    def missing_links(self) -> list[str]:
        """
        Compare the ROS graph with the registry's, as this graph runs it.

        The recorder's subscriptions are those it still has (a topic recorded at its publishers
        has none); in lockstep every sim-time node's TimeSource subscribes to /clock, unless
        they share one.

        :return: one line per missing publisher or subscription; empty: connected.
        """
        expected = self._without_absent_replacement_ends(expected_endpoints(
            self.nodes_by_name, recorded=self.recorder.subscribed_topics,
            clock_readers=self._clock_readers, sim_clock=self.options.mode is RunMode.LOCKSTEP))
        seen = graph_endpoints(self.plant, expected)
        return [str(link) for link in missing_links(expected, seen)]

    def _without_absent_replacement_ends(
            self, expected: dict[str, Endpoints]) -> dict[str, Endpoints]:
        """
        Expect of a replacement only the contract endpoints it created.

        A user's stage need not publish everything ours does (a pass-through filter has no
        /barrier): waiting for it would never connect. What it lacks is in
        :meth:`replacement_gaps`; every endpoint it has must still match.

        :param expected: the registry's endpoints.
        :return: them without the replacements' absent ones.
        """
        if not self.replaced:
            return expected
        trimmed = dict(expected)
        for name in self.replaced:
            publishes, subscribes = _own_endpoints(self.nodes_by_name[name])
            node = self.nodes_by_name[name]
            for topic, ends in trimmed.items():
                resolved = node.resolve_topic_name(node_topic(topic))
                trimmed[topic] = Endpoints(
                    tuple(end for end in ends.publishers
                          if end != name or resolved in publishes),
                    tuple(end for end in ends.subscribers
                          if end != name or resolved in subscribes))
        return trimmed

    def replacement_gaps(self) -> dict[str, list[str]]:
        """
        Say which of its registry endpoints each replacement does not have.

        :return: stage name -> e.g. ['no publisher of /barrier'] (only stages with gaps).
        """
        gaps: dict[str, list[str]] = {}
        registry = expected_endpoints(self.replaced, recorded=(),
                                      sim_clock=self.options.mode is RunMode.LOCKSTEP)
        for name in self.replaced:
            node = self.nodes_by_name[name]
            publishes, subscribes = _own_endpoints(node)
            for topic, ends in registry.items():
                resolved = node.resolve_topic_name(node_topic(topic))
                if name in ends.publishers and resolved not in publishes:
                    gaps.setdefault(name, []).append(f'no publisher of {topic}')
                if name in ends.subscribers and resolved not in subscribes:
                    gaps.setdefault(name, []).append(f'no subscription of {topic}')
        return gaps

    def _foreign_topics(self) -> list[str]:
        """:return: the topics recorded at the publishers that also have other publishers."""
        return [topic for topic, senders in self._tapped.items()
                if self.plant.count_publishers(node_topic(topic)) > len(senders)]

    def _subscribe_foreign_topics(self) -> bool:
        """
        Before the run: record a topic someone outside this process publishes by subscription.

        :return: whether a topic was moved (its subscription has yet to match).
        :raises GraphError: for /clock in lockstep: a second sim clock on the domain.
        """
        foreign = self._foreign_topics()
        for topic in foreign:
            if topic == CLOCK and self.options.mode is RunMode.LOCKSTEP:
                raise GraphError('another process publishes /clock on this ROS domain: a lockstep '
                                 'graph must be the only sim clock (use another ROS_DOMAIN_ID)')
            for sender in self._tapped.pop(topic):
                sender.clear_tap()
            self.recorder.record_by_subscription(topic)
        return bool(foreign)

    def _check_foreign_publishers(self) -> None:
        """During the run: say so when a topic recorded at the publishers gets another one."""
        now = time.monotonic()
        if now < self._next_foreign_check:
            return
        self._next_foreign_check = now + FOREIGN_CHECK_PERIOD_S
        for topic in self._foreign_topics():
            if topic not in self._unrecorded_foreign:
                self._unrecorded_foreign.append(topic)
                self.recorder.get_logger().error(
                    f'{topic} has a publisher outside this process since the run started: its '
                    'messages are not in the bag (record_at_publishers=False records them)')

    def connected(self) -> bool:
        """:return: whether every topic has all the publishers and subscriptions expected."""
        return not self.missing_links()

    def wait_until_connected(self) -> None:
        """
        Spin until every subscription has matched.

        :raises GraphError: after the connect timeout, naming the endpoints still missing.
        """
        deadline = time.monotonic() + self.options.connect_timeout_s
        while self._subscribe_foreign_topics() or not self.connected():
            if self._stop_requested:
                raise KeyboardInterrupt
            if time.monotonic() > deadline:
                raise GraphError(f'graph not connected after '
                                 f'{self.options.connect_timeout_s} s: '
                                 f'{"; ".join(self.missing_links())}')
            self.executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)

    def run(self, on_spin: Callable[[], None] | None = None) -> GraphRunResult:
        """
        Run to the end of the scenario (lockstep) or of its duration (realtime), then drain.

        :param on_spin: called between executor spins (tests act on the running graph with it).
        :return: what ran. On Ctrl-C the bag is still closed with all that was received.
        :raises GraphError: when the graph does not connect or stalls.
        """
        interrupted = False
        previous_handlers: dict[signal.Signals, SignalHandler] = {}
        if threading.current_thread() is threading.main_thread():
            # SIGINT too: a shell starts background jobs with SIGINT ignored, and a launcher
            # that stops us with SIGINT must still get a closed bag.
            for signum in (signal.SIGINT, signal.SIGTERM):
                previous_handlers[signum] = signal.signal(signum, self._on_stop_signal)
        wall_start = time.monotonic()
        wall_end = wall_start
        drained = True
        try:
            self.wait_until_connected()
            self._witness_plant_states()
            wall_start = time.monotonic()
            if self.options.mode is RunMode.LOCKSTEP:
                self._run_lockstep(on_spin)
            else:
                self._run_realtime(on_spin)
            wall_end = time.monotonic()
            self._stop_timers()
            self._final_reports()
            self._drain()
        except KeyboardInterrupt:
            interrupted = True
            wall_end = time.monotonic()
            # The plant takes no further step (lockstep steps on each command): what it has
            # published is everything the bag must hold.
            self.plant.finished = True
            self._stop_timers()
            try:
                self._final_reports()
                self._drain()
            except (GraphError, KeyboardInterrupt):
                drained = False
        finally:
            self.recorder.close()
            for signum, handler in previous_handlers.items():
                signal.signal(signum, handler)
        return GraphRunResult(
            bag=self.recorder.bag_path,
            ticks=self.plant.tick,
            sim_seconds=self.plant.tick * self.plant.period_ns / NS_PER_S,
            wall_seconds=wall_end - wall_start,
            message_counts=dict(self.recorder.message_counts),
            interrupted=interrupted,
            loops=self.loop_reports(wall_end - wall_start),
            dropped_periods=self.plant.dropped_periods,
            unrecorded_foreign_topics=tuple(self._unrecorded_foreign),
            last_state_stamp_ns=self._last_state_stamp_ns,
            states_published=self.plant.publishers_by_topic[EE_POSE].count,
            drained=drained,
        )

    def _run_lockstep(self, on_spin: Callable[[], None] | None) -> None:
        self.plant.start()
        last_tick, last_progress = -1, time.monotonic()
        while not self.plant.finished:
            self.executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
            if self._stop_requested:
                raise KeyboardInterrupt
            if on_spin is not None:
                on_spin()
            tick = self.plant.tick
            if tick != last_tick:
                last_tick, last_progress = tick, time.monotonic()
                if self._tapped and tick % FOREIGN_CHECK_TICKS == 0:
                    self._check_foreign_publishers()
            elif time.monotonic() - last_progress > self.options.stall_timeout_s:
                raise GraphError(
                    f'lockstep stalled at tick {tick}: no command for '
                    f'{self.options.stall_timeout_s} s'
                )

    def _run_realtime(self, on_spin: Callable[[], None] | None) -> None:
        # The plant first (its first tick publishes the initial state), then the stages
        # downstream; each timer puts itself on its phase of the period.
        self.plant.start()
        for node in self.timed_nodes[1:]:
            _timer(node).start()
        spin_once = self.executor.spin_once
        while not self.plant.finished:
            spin_once(timeout_sec=SPIN_TIMEOUT_S)
            if self._stop_requested:
                raise KeyboardInterrupt
            if on_spin is not None:
                on_spin()
            if self._tapped:
                self._check_foreign_publishers()

    @property
    def timed_nodes(self) -> tuple[TimedNode, ...]:
        """
        List the realtime timer-driven nodes: those the registry gives a phase.

        :return: them in causal order, by phase (empty in lockstep).
        """
        if self.options.mode is RunMode.LOCKSTEP:
            return ()
        # A node with a phase runs a FixedRateTimer on it (declare_loop_settings); a
        # replacement keeps its own timing.
        return tuple(cast(TimedNode, self.nodes_by_name[spec.name]) for spec in _TIMED_SPECS
                     if spec.name not in self.options.replace)

    def _stop_timers(self) -> None:
        # In causal order: the plant's first, so nothing moves once the others stop.
        for node in self.timed_nodes:
            _timer(node).stop()

    def loop_reports(self, wall_seconds: float) -> tuple[LoopReport, ...]:
        """
        Summarise how each realtime timer kept its rate.

        :param wall_seconds: how long the timers ran.
        :return: one report per timer-driven node (none in lockstep).
        """
        reports = []
        for node in self.timed_nodes:
            monitor = _timer(node).monitor
            reports.append(LoopReport(
                node=node.get_name(),
                rate_hz=node.settings.rate_hz,
                achieved_rate_hz=monitor.ticks / wall_seconds if wall_seconds > 0 else 0.0,
                ticks=monitor.ticks,
                late_ticks=monitor.late_ticks,
                missed_periods=monitor.missed_periods,
            ))
        return tuple(reports)

    def request_stop(self) -> None:
        """Stop the run after the current callback; the bag is closed with all received."""
        self._stop_requested = True

    def _on_stop_signal(self, signum: int, frame: FrameType | None) -> None:
        # Only a flag: raising inside a callback would go through the executor (and the
        # EventsExecutor is known to crash when a callback raises).
        self.request_stop()

    def _final_reports(self) -> None:
        """Each node's final /diagnostics: its sent counts, after its last message."""
        for node in self.nodes:
            final_report = getattr(node, 'final_report', None)
            if final_report is not None:
                final_report()

    def published_counts(self) -> dict[str, int]:
        """:return: messages the graph's nodes have published, per topic."""
        counts: dict[str, int] = {}
        for node in self.nodes:
            for topic, publisher in getattr(node, 'publishers_by_topic', {}).items():
                counts[topic] = counts.get(topic, 0) + publisher.count
        return counts

    def _drain(self) -> None:
        """
        Spin until the recorder holds every message the nodes published (the plant stopped).

        :raises GraphError: naming the topics still short after the stall timeout.
        """
        counts = self.recorder.received_counts
        deadline = time.monotonic() + self.options.stall_timeout_s
        while True:
            expected = {topic: n for topic, n in self.published_counts().items()
                        if topic in counts}
            missing = {topic: f'{counts[topic]}/{n}' for topic, n in expected.items()
                       if counts[topic] < n}
            if not missing:
                break
            if time.monotonic() > deadline:
                raise GraphError(f'recorder missing messages after the run: {missing}')
            self.executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
        if self.replaced:
            self._drain_uncounted(deadline)

    def _drain_uncounted(self, deadline: float) -> None:
        """
        Spin until the recorder has received nothing new for a while (replacements' topics).

        A replacement's publishers count nothing: the recorder is drained of them once its
        counts stay still for REPLACEMENT_QUIET_S (in one process a message takes ~1 ms).

        :param deadline: monotonic time to give up at (the counted drain's).
        """
        counts = self.recorder.received_counts
        last, still_since = dict(counts), time.monotonic()
        while time.monotonic() - still_since < REPLACEMENT_QUIET_S:
            if time.monotonic() > deadline:
                return
            self.executor.spin_once(timeout_sec=SPIN_TIMEOUT_S / 5)
            if counts != last:
                last, still_since = dict(counts), time.monotonic()

    def close(self) -> None:
        """Destroy the nodes and the executor, shut its own context down; idempotent."""
        for node in self.nodes:
            close = getattr(node, 'close', None)
            if close is not None:
                close()
            if self._executor is not None:
                self._executor.remove_node(node)
            node.destroy_node()
        self.nodes.clear()
        self.nodes_by_name.clear()
        if self._executor is not None:
            self._executor.shutdown()
            self._executor = None
        if self._owns_context and self.context.ok():
            rclpy.shutdown(context=self.context)

    def __enter__(self) -> InProcessGraph:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

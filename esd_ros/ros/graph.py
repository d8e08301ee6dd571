"""
The whole node graph in one process on one executor (what `esd sim` and the tests run).

All five nodes share an explicit rclpy context. The plant starts only when every subscription of
the contract has matched, so the recorder sees tick 0. lockstep: the run ends when the command
of the final tick has reached the plant. realtime: the nodes' fixed-rate timers (in the causal
order of their phases, see esd_ros/ros/nodes/common.py) run on wall time, the executor driven by
spin_once, until the plant has integrated the run duration; then every timer stops, the plant's
first. Either way (and on Ctrl-C, with a deadline) the recorder is then drained until it holds
every message the nodes published, the plant's last state included, and closed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
import signal
import threading
import time
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from rclpy.time_source import TimeSource

from esd_ros.contract.topics import CLOCK, DIAGNOSTICS, EE_POSE, TOPICS
from esd_ros.ros.executors import ExecutorKind, make_executor
from esd_ros.ros.nodes.common import CountedPublisher, PublishTap, RunMode
from esd_ros.ros.nodes.endoscope_plant import EndoscopePlantNode
from esd_ros.ros.nodes.planner import PlannerNode
from esd_ros.ros.nodes.recorder import RecorderNode
from esd_ros.ros.nodes.safety_filter import SafetyFilterNode
from esd_ros.ros.nodes.velocity_controller import VelocityControllerNode

SPIN_TIMEOUT_S = 0.05
DEFAULT_CONNECT_TIMEOUT_S = 15.0
DEFAULT_STALL_TIMEOUT_S = 10.0
# How often the run looks for publishers outside the process on topics recorded at the
# publishers (a graph query): lockstep every this many ticks, at most every period of wall time.
FOREIGN_CHECK_TICKS = 100
FOREIGN_CHECK_PERIOD_S = 0.5


class GraphError(RuntimeError):
    """The in-process graph could not connect, or stopped making progress."""


@dataclass(frozen=True)
class GraphOptions:
    scenario: str                      # path or bundled name, as the nodes' `scenario` parameter
    bag: Path
    mode: RunMode = RunMode.LOCKSTEP
    executor: ExecutorKind = ExecutorKind.EVENTS
    rate_hz: float = 1000.0            # plant rate; the other nodes' default rate too
    duration: float | None = None      # s; None: the scenario's run duration
    alpha: float | None = None         # 1/s; None: the scenario's
    node_parameters: dict[str, dict[str, Any]] = field(default_factory=dict)
    log_level: str = 'warn'            # rcutils severity for the nodes' loggers
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S
    stall_timeout_s: float = DEFAULT_STALL_TIMEOUT_S
    # Record the per-tick topics at their publishers (and, in lockstep, set every node's clock
    # from the plant's /clock in the process) instead of through DDS subscriptions: the same
    # bag for ~25 % less work per tick. A topic that also has a publisher outside the process
    # at the start stays on its subscription; off: every topic does.
    record_at_publishers: bool = True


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


def _overrides(values: dict[str, Any]) -> list[Parameter]:
    return [Parameter(name, value=value) for name, value in values.items()]


def _record_tap(record: Callable[[bytes], None]) -> PublishTap:
    def tap(msg: Any, serialized: bytes) -> None:
        record(serialized)

    return tap


def _stamp_ns(msg: Any) -> int:
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _clock_tap(clock_source: TimeSource, record: Callable[[bytes], None] | None) -> PublishTap:
    # The clocks move before /clock itself is recorded: it is recorded at its own time.
    set_clocks = clock_source.clock_callback

    def tap(msg: Any, serialized: bytes) -> None:
        set_clocks(msg)
        if record is not None:
            record(serialized)

    return tap


class InProcessGraph:
    """planner, safety_filter, velocity_controller, endoscope_plant and recorder in one process."""

    def __init__(self, options: GraphOptions) -> None:
        """
        Create the context, the nodes and the executor (nothing moves until :meth:`run`).

        :param options: what to run.
        """
        self.options = options
        self.context = Context()
        # rclpy's own SIGINT handler would only shut the context down (the run went on here);
        # with it off, run() handles SIGINT/SIGTERM itself and closes the bag.
        rclpy.init(
            args=['--ros-args', '--log-level', options.log_level],
            context=self.context,
            signal_handler_options=SignalHandlerOptions.NO,
        )
        self.nodes: list[Node] = []
        self.executor = None
        self._clock_subscribers = 0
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

    def _create_nodes(self) -> None:
        options = self.options
        lockstep = options.mode is RunMode.LOCKSTEP
        # Every node in the graph's mode at the graph's rate; realtime timers start when the
        # graph is connected (autostart false), the plant's first.
        common = {'use_sim_time': lockstep, 'mode': options.mode.value,
                  'rate_hz': float(options.rate_hz), 'autostart': False}
        scenario = {'scenario': options.scenario}
        alpha = {} if options.alpha is None else {'alpha': float(options.alpha)}
        duration_s = options.duration
        if duration_s is None and not lockstep:
            from esd_ros.core.planner import CutPlanner
            from esd_ros.core.scenario import load_scenario

            duration_s = CutPlanner(load_scenario(options.scenario)).duration
        duration = {} if duration_s is None else {'duration': float(duration_s)}
        extra = options.node_parameters

        def build(factory: type[Node], parameters: dict[str, Any], name: str) -> Node:
            parameters = {**parameters, **extra.get(name, {})}
            node = factory(context=self.context, parameter_overrides=_overrides(parameters))
            self.nodes.append(node)
            return node

        # The recorder first, so it is there before anything is published.
        self.recorder = build(
            RecorderNode, {'use_sim_time': lockstep, 'bag': str(options.bag)}, 'recorder'
        )
        self.plant = build(
            EndoscopePlantNode,
            {**scenario, **duration, 'mode': options.mode.value, 'rate_hz': float(options.rate_hz),
             'autostart': False},
            'endoscope_plant',
        )
        self.controller = build(VelocityControllerNode, common, 'velocity_controller')
        self.safety_filter = build(
            SafetyFilterNode, {**common, **scenario, **alpha}, 'safety_filter'
        )
        planner_duration = {} if options.duration is None else duration
        self.planner = build(
            PlannerNode, {**common, **scenario, **alpha, **planner_duration}, 'planner'
        )
        if lockstep:
            self._clock_subscribers = len(self.nodes) - 1  # all but the plant are on sim time
        if options.record_at_publishers:
            self._record_at_publishers()
        self.executor = make_executor(options.executor, context=self.context)
        for node in self.nodes:
            self.executor.add_node(node)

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
        sources = [getattr(node, '_time_source', None) for node in self.nodes
                   if node is not self.plant]
        if any(not isinstance(source, TimeSource) for source in sources):
            return None
        shared = TimeSource()  # no node: it subscribes to nothing, the /clock tap feeds it
        shared.ros_time_is_active = True
        for node, source in zip(
            [node for node in self.nodes if node is not self.plant], sources, strict=True
        ):
            # rclpy has no public accessor for a node's TimeSource; detach_node() destroys its
            # /clock subscription and leaves the clock on sim time (use_sim_time stays true).
            source.detach_node()
            shared.attach_clock(node.get_clock())
        self._clock_subscribers = 0
        return shared

    def _expected_subscriptions(self) -> dict[str, int]:
        recorded = set(self.recorder.subscribed_topics)
        expected = {
            name: len(spec.subscribers) + (name in recorded) for name, spec in TOPICS.items()
        }
        if self.options.mode is RunMode.LOCKSTEP:
            # every sim-time node's TimeSource subscribes to /clock, unless they share one
            expected[CLOCK] += self._clock_subscribers
        expected[DIAGNOSTICS] = int(DIAGNOSTICS in recorded)
        return expected

    def _foreign_topics(self) -> list[str]:
        """:return: the topics recorded at the publishers that also have other publishers."""
        return [topic for topic, senders in self._tapped.items()
                if self.plant.count_publishers(topic) > len(senders)]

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
        """:return: whether every topic has all the subscriptions the graph expects."""
        return all(
            self.plant.count_subscribers(topic) >= count
            for topic, count in self._expected_subscriptions().items()
        )

    def wait_until_connected(self) -> None:
        """
        Spin until every subscription has matched.

        :raises GraphError: after the connect timeout, naming the topics still missing readers.
        """
        deadline = time.monotonic() + self.options.connect_timeout_s
        while self._subscribe_foreign_topics() or not self.connected():
            if self._stop_requested:
                raise KeyboardInterrupt
            if time.monotonic() > deadline:
                missing = {
                    topic: f'{self.plant.count_subscribers(topic)}/{count}'
                    for topic, count in self._expected_subscriptions().items()
                    if self.plant.count_subscribers(topic) < count
                }
                raise GraphError(f'graph not connected after '
                                 f'{self.options.connect_timeout_s} s: {missing}')
            self.executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)

    def run(self, on_spin: Callable[[], None] | None = None) -> GraphRunResult:
        """
        Run to the end of the scenario (lockstep) or of its duration (realtime), then drain.

        :param on_spin: called between executor spins (tests act on the running graph with it).
        :return: what ran. On Ctrl-C the bag is still closed with all that was received.
        :raises GraphError: when the graph does not connect or stalls.
        """
        interrupted = False
        previous_handlers: dict[int, object] = {}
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
            self._drain()
        except KeyboardInterrupt:
            interrupted = True
            wall_end = time.monotonic()
            # The plant takes no further step (lockstep steps on each command): what it has
            # published is everything the bag must hold.
            self.plant.finished = True
            self._stop_timers()
            try:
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
            sim_seconds=self.plant.tick * self.plant.period_ns * 1e-9,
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
            node.timer.start()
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
    def timed_nodes(self) -> tuple[Node, ...]:
        """:return: the realtime timer-driven nodes, in causal order (empty in lockstep)."""
        if self.options.mode is RunMode.LOCKSTEP:
            return ()
        return (self.plant, self.planner, self.safety_filter, self.controller)

    def _stop_timers(self) -> None:
        # In causal order: the plant's first, so nothing moves once the others stop.
        for node in self.timed_nodes:
            node.timer.stop()

    def loop_reports(self, wall_seconds: float) -> tuple[LoopReport, ...]:
        """
        Summarise how each realtime timer kept its rate.

        :param wall_seconds: how long the timers ran.
        :return: one report per timer-driven node (none in lockstep).
        """
        reports = []
        for node in self.timed_nodes:
            monitor = node.timer.monitor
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

    def _on_stop_signal(self, signum: int, frame: object) -> None:
        # Only a flag: raising inside a callback would go through the executor (and the
        # EventsExecutor is known to crash when a callback raises).
        self.request_stop()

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

    def close(self) -> None:
        """Destroy the nodes and the executor, shut the context down; idempotent."""
        for node in self.nodes:
            close = getattr(node, 'close', None)
            if close is not None:
                close()
            if self.executor is not None:
                self.executor.remove_node(node)
            node.destroy_node()
        self.nodes.clear()
        if self.executor is not None:
            self.executor.shutdown()
            self.executor = None
        if self.context.ok():
            rclpy.shutdown(context=self.context)

    def __enter__(self) -> InProcessGraph:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

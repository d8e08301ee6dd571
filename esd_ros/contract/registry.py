"""
The node registry: which nodes make the graph, what each runs, reads, writes and is told.

One entry per node. setup.py's console scripts, the in-process graph, the multi-process
launcher, the ROS 2 launch file and the parameter-file check all read this table, so adding a
node is one entry here plus its module under esd_ros/ros/nodes/. Inputs and outputs come from
the topic table (esd_ros.contract.topics): a topic's publisher and subscribers are written once.
Pure data: no rclpy (setup.py imports it before anything is installed).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
import enum

from esd_ros.contract.topics import (
    CLOCK,
    DESIRED_TWIST,
    DIAGNOSTICS,
    ENDOSCOPE_PLANT,
    JOINT_COMMAND,
    JOINT_STATES,
    PLANNER,
    RECORDED_TOPICS,
    RECORDER,
    SAFE_TWIST,
    SAFETY_FILTER,
    TOPICS,
    VELOCITY_CONTROLLER,
)


class RunParameter(enum.Enum):
    """The run settings a node takes from the runner (on top of its parameter file)."""

    SCENARIO = 'scenario'        # loads the scenario file itself
    ALPHA = 'alpha'              # the CBF gain override
    DURATION = 'duration'        # the run length override
    LOOP = 'loop'                # mode and rate_hz: it runs the graph's loop
    SIM_TIME = 'sim_time'        # use_sim_time in lockstep (lives on the plant's /clock)
    BAG = 'bag'                  # where to record
    REFERENCE = 'reference'      # how the reference moves (time or progress) override


@dataclass(frozen=True)
class NodeSpec:
    """One node of the graph."""

    name: str                    # node name, executable name and params.yaml block
    module: str                  # its module (one node per file), which has ``main()``
    class_name: str              # the rclpy Node subclass in that module
    phase: float | None          # realtime timer phase (fraction of the period); None: no timer
    run_parameters: frozenset[RunParameter]
    description: str
    # The output it publishes once per tick (what shows it ran); None: no per-tick output.
    tick_output: str | None = None

    @property
    def entry_point(self) -> str:
        """:return: the console-script target, ``module:main``."""
        return f'{self.module}:main'

    @property
    def inputs(self) -> tuple[str, ...]:
        """:return: the contract topics it subscribes to (the recorder: every recorded one)."""
        if self.name == RECORDER:
            return tuple(spec.name for spec in RECORDED_TOPICS)
        return tuple(name for name, spec in TOPICS.items() if self.name in spec.subscribers)

    @property
    def outputs(self) -> tuple[str, ...]:
        """:return: the contract topics it publishes (besides /diagnostics)."""
        return tuple(name for name, spec in TOPICS.items() if spec.publisher == self.name)

    def takes(self, parameter: RunParameter) -> bool:
        """
        Tell whether the runner passes it a run setting.

        :param parameter: the setting.
        :return: whether this node takes it.
        """
        return parameter in self.run_parameters


_NODES_PACKAGE = 'esd_ros.ros.nodes'

# In start order: the recorder first (it must hear everything), the plant last (its first state
# starts the run). Phases give one period the causal order plant -> planner -> filter ->
# controller.
NODES: tuple[NodeSpec, ...] = (
    NodeSpec(RECORDER, f'{_NODES_PACKAGE}.recorder', 'RecorderNode', None,
             frozenset({RunParameter.SIM_TIME, RunParameter.BAG}),
             'records every contract topic to a rosbag2 MCAP bag'),
    NodeSpec(PLANNER, f'{_NODES_PACKAGE}.planner', 'PlannerNode', 0.25,
             frozenset({RunParameter.SCENARIO, RunParameter.ALPHA, RunParameter.DURATION,
                        RunParameter.LOOP, RunParameter.SIM_TIME, RunParameter.REFERENCE}),
             'marking points, the reference path and the desired velocity',
             tick_output=DESIRED_TWIST),
    NodeSpec(SAFETY_FILTER, f'{_NODES_PACKAGE}.safety_filter', 'SafetyFilterNode', 0.5,
             frozenset({RunParameter.SCENARIO, RunParameter.ALPHA, RunParameter.LOOP,
                        RunParameter.SIM_TIME}),
             'the CBF QP: the closest safe velocity', tick_output=SAFE_TWIST),
    NodeSpec(VELOCITY_CONTROLLER, f'{_NODES_PACKAGE}.velocity_controller',
             'VelocityControllerNode', 0.75,
             frozenset({RunParameter.LOOP, RunParameter.SIM_TIME}),
             'model-free joint efforts tracking the safe velocity', tick_output=JOINT_COMMAND),
    NodeSpec(ENDOSCOPE_PLANT, f'{_NODES_PACKAGE}.endoscope_plant', 'EndoscopePlantNode', 0.0,
             frozenset({RunParameter.SCENARIO, RunParameter.DURATION, RunParameter.LOOP,
                        RunParameter.REFERENCE}),
             'the simulated endoscope (swap it for a robot driver)', tick_output=JOINT_STATES),
)
NODE_NAMES: tuple[str, ...] = tuple(spec.name for spec in NODES)
# The nodes of one control period in causal order (by timer phase): plant -> ... -> controller.
LOOP_CHAIN: tuple[str, ...] = tuple(
    spec.name for spec in sorted((spec for spec in NODES if spec.phase is not None),
                                 key=lambda spec: spec.phase or 0.0))
# Each ticking node's per-tick output topic, in the loop's order.
TICK_OUTPUTS: dict[str, str] = {
    spec.name: spec.tick_output
    for spec in sorted(NODES, key=lambda spec: LOOP_CHAIN.index(spec.name)
                       if spec.name in LOOP_CHAIN else len(LOOP_CHAIN))
    if spec.tick_output is not None
}
_BY_NAME = {spec.name: spec for spec in NODES}


def node_spec(name: str) -> NodeSpec:
    """
    Look a node up.

    :param name: a node name.
    :return: its entry.
    :raises KeyError: naming the nodes there are.
    """
    try:
        return _BY_NAME[name]
    except KeyError as err:
        raise KeyError(f'no node {name!r} (nodes: {", ".join(NODE_NAMES)})') from err


def console_scripts() -> list[str]:
    """:return: setup.py's console-script lines, one per node."""
    return [f'{spec.name} = {spec.entry_point}' for spec in NODES]


# --- What a connected graph looks like ---------------------------------------------------------

# An expected endpoint that any node may fill (a recorder the graph does not name, e.g.
# ``ros2 bag record``): counted, not looked up by name.
ANY_NODE = '*'


class EndpointKind(enum.Enum):
    PUBLISHER = 'publisher'
    SUBSCRIPTION = 'subscription'


@dataclass(frozen=True)
class Endpoints:
    """The nodes at the two ends of one topic, a node's name once per endpoint it has there."""

    publishers: tuple[str, ...] = ()
    subscribers: tuple[str, ...] = ()


@dataclass(frozen=True)
class MissingLink:
    """One expected endpoint of a topic that the graph does not have (yet)."""

    topic: str
    kind: EndpointKind
    node: str                # the node expected there, or ANY_NODE
    count: int = 1           # how many more of its endpoints are needed
    none: bool = True        # a named node: it has none of them (else some are missing)
    unmatched: bool = False  # every subscription is known, but not all matched to the writer

    def __str__(self) -> str:
        if self.unmatched:
            return f'{self.topic}: {self.count} {self.kind.value}(s) not matched yet'
        if self.node == ANY_NODE:
            return f'{self.topic}: {self.count} more {self.kind.value}(s) of any node'
        if self.none:
            return f'{self.topic}: no {self.kind.value} of {self.node}'
        return f'{self.topic}: {self.count} more {self.kind.value}(s) of {self.node}'


def expected_endpoints(
    nodes: Collection[str],
    *,
    recorded: Collection[str] | None = None,
    recorder: str = RECORDER,
    clock_readers: Collection[str] = (),
    sim_clock: bool = True,
) -> dict[str, Endpoints]:
    """
    List the publishers and subscriptions a set of registry nodes creates, per topic.

    From each node's registry outputs and inputs, plus /diagnostics (every node but the recorder
    publishes it). The node-wide /parameter_events (rclpy's, on every node) is not a link.

    :param nodes: the registry nodes running.
    :param recorded: the topics the recorder subscribes to (None: with RECORDER among ``nodes``,
        its registry inputs, else none).
    :param recorder: the node expected on ``recorded``; ANY_NODE: any node may be it.
    :param clock_readers: the nodes whose clock reads /clock (lockstep: use_sim_time).
    :param sim_clock: whether the plant publishes /clock (lockstep); in realtime it does not,
        and /clock is no link.
    :return: topic -> its expected endpoints, only topics with any; contract topics in the
        topic table's order, then /diagnostics.
    :raises KeyError: for a node the registry does not have.
    """
    specs = [node_spec(name) for name in nodes]
    if recorded is None:
        recorded = node_spec(RECORDER).inputs if RECORDER in nodes else ()
    linked = tuple(topic for topic in (*TOPICS, DIAGNOSTICS) if sim_clock or topic != CLOCK)
    publishers: dict[str, list[str]] = {topic: [] for topic in linked}
    subscribers: dict[str, list[str]] = {topic: [] for topic in linked}
    for spec in specs:
        if spec.name == RECORDER:
            continue  # its subscriptions are ``recorded``
        for topic in spec.outputs:
            if topic in publishers:
                publishers[topic].append(spec.name)
        for topic in spec.inputs:
            if topic in subscribers:
                subscribers[topic].append(spec.name)
        publishers[DIAGNOSTICS].append(spec.name)
    for topic in recorded:
        if topic in subscribers:
            subscribers[topic].append(recorder)
    if sim_clock:
        subscribers[CLOCK] += clock_readers
    return {
        topic: Endpoints(tuple(publishers[topic]), tuple(subscribers[topic]))
        for topic in linked if publishers[topic] or subscribers[topic]
    }


def _missing_ends(topic: str, kind: EndpointKind, wanted: tuple[str, ...],
                  present: Sequence[str]) -> list[MissingLink]:
    missing = []
    for node, count in Counter(wanted).items():
        if node == ANY_NODE:
            continue
        short = count - present.count(node)
        if short > 0:
            missing.append(MissingLink(topic, kind, node, short, short == count))
    anonymous = wanted.count(ANY_NODE)
    others = sum(1 for node in present if node not in wanted)
    if anonymous > others:
        missing.append(MissingLink(topic, kind, ANY_NODE, anonymous - others))
    return missing


def missing_links(
    expected: Mapping[str, Endpoints],
    seen: Mapping[str, Endpoints],
    matched_subscriptions: Mapping[str, int] | None = None,
) -> list[MissingLink]:
    """
    Compare a graph with what is expected of it: which publisher and subscription are missing.

    Each named endpoint must be there under its node's name (a node named twice needs two);
    the ANY_NODE ones are filled by endpoints of nodes not named on that end.

    :param expected: from :func:`expected_endpoints`.
    :param seen: topic -> the endpoints the graph has (node names, from the ROS graph), for
        every expected topic (a topic left out has none).
    :param matched_subscriptions: topic -> subscriptions matched to the caller's own writer,
        for the topics it publishes: known subscribers are not enough there (the middleware
        matches a writer with its readers shortly after discovering them).
    :return: every missing link, in the order of ``expected``; empty: the graph is connected.
    """
    missing: list[MissingLink] = []
    for topic, wanted in expected.items():
        have = seen.get(topic, Endpoints())
        missing += _missing_ends(topic, EndpointKind.PUBLISHER, wanted.publishers,
                                 have.publishers)
        readers = _missing_ends(topic, EndpointKind.SUBSCRIPTION, wanted.subscribers,
                                have.subscribers)
        missing += readers
        if readers or matched_subscriptions is None or topic not in matched_subscriptions:
            continue
        short = len(wanted.subscribers) - matched_subscriptions[topic]
        if short > 0:
            missing.append(MissingLink(topic, EndpointKind.SUBSCRIPTION, ANY_NODE, short,
                                       unmatched=True))
    return missing

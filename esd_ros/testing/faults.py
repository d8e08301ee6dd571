"""
Faults to inject into an in-process graph run: stalls, dropped or corrupted output, forgers.

Each fault acts over a window of the run's time: the plant's physics time since its first state
(s), the clock every node of the graph stamps with, in lockstep and realtime alike. Pass them to
:func:`esd_ros.testing.run_graph` (or the ``esd_graph`` fixture) as ``faults=[...]``; the run
attaches each before the plant starts, calls it between executor spins, and detaches it
afterwards, also when the run fails. After the run a fault says what it did (``.dropped``,
``.corrupted``, ``.published``, ``.stalled_s``), so a test can check that it acted.

Output faults act on the graph's own nodes' publishers (esd_ros's planner, filter, controller
and plant): they wrap the publish of the node's counted publisher, so the bag holds what the
subscribers received (nothing, or the corrupted message).
"""

from __future__ import annotations

import abc
from collections.abc import Callable
import copy
from dataclasses import dataclass, field
import math
import re
from typing import TYPE_CHECKING, Any

from esd_ros.contract.errors import EsdError
from esd_ros.contract.modes import RunMode
from esd_ros.contract.topics import (
    CONTRACT_NODES,
    ENDOSCOPE_PLANT,
    RECORDER,
    TOPICS,
)
from esd_ros.contract.units import NS_PER_S

if TYPE_CHECKING:
    from rclpy.node import Node

    from esd_ros.ros.diagnostics import CountedPublisher
    from esd_ros.ros.graph import InProcessGraph

# A forged message, built at the moment it is sent (the graph: read its time or tip from it).
MessageFactory = Callable[['InProcessGraph'], Any]
# A corrupted field's new value: a constant, or computed from the value the node set.
FieldValue = Any

_FIELD_STEP = re.compile(r'(?P<name>[A-Za-z_]\w*)(?:\[(?P<index>\d+)\])?$')


class FaultError(EsdError, ValueError):
    """A fault that cannot act as asked (the message names the fault and the reason)."""


def graph_time_s(graph: InProcessGraph) -> float:
    """
    Read the run's time.

    :param graph: the running graph.
    :return: the plant's physics time since its first state (s).
    """
    plant = graph.plant
    return plant.tick * plant.period_ns / NS_PER_S


@dataclass
class GraphFault(abc.ABC):
    """A fault acting from ``at_s`` for ``for_s`` seconds of the run's time (None: to the end)."""

    at_s: float
    for_s: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.at_s) and self.at_s >= 0.0):
            raise FaultError(f'{self.describe()}: at_s must be a finite time >= 0 s, '
                             f'got {self.at_s!r}')
        if self.for_s is not None and not (math.isfinite(self.for_s) and self.for_s > 0.0):
            raise FaultError(f'{self.describe()}: for_s must be a finite duration > 0 s, '
                             f'got {self.for_s!r}')

    def active(self, now_s: float) -> bool:
        """
        Say whether the fault acts at a moment.

        :param now_s: the run's time (s).
        :return: whether ``at_s <= now_s < at_s + for_s``.
        """
        return self.at_s <= now_s and (self.for_s is None or now_s < self.at_s + self.for_s)

    def attach(self, graph: InProcessGraph) -> None:  # noqa: B027 (an optional hook)
        """
        Prepare, before the plant starts.

        :param graph: the built graph.
        :raises FaultError: when the fault cannot act on this graph.
        """

    def on_spin(self, graph: InProcessGraph) -> None:  # noqa: B027 (an optional hook)
        """
        Act, between two executor spins.

        :param graph: the running graph.
        """

    def detach(self, graph: InProcessGraph) -> None:  # noqa: B027 (an optional hook)
        """
        Undo what the fault changed (idempotent).

        :param graph: the graph.
        """

    @abc.abstractmethod
    def describe(self) -> str:
        """:return: e.g. 'drop safety_filter /safe_twist at 1 s for 0.2 s'."""

    def _window(self) -> str:
        return f'at {self.at_s:g} s' + ('' if self.for_s is None else f' for {self.for_s:g} s')


def _ours(graph: InProcessGraph, node: str, fault: GraphFault) -> Node:
    """:return: the graph's node of that name, if it is esd_ros's (not a replacement)."""
    if node not in CONTRACT_NODES or node == RECORDER:
        raise FaultError(f'{fault.describe()}: {node!r} is not a node a fault can act on '
                         f'(one of {", ".join(n for n in CONTRACT_NODES if n != RECORDER)})')
    if node in graph.options.replace:
        raise FaultError(f'{fault.describe()}: {node} is a replacement: output faults act on '
                         "esd_ros's nodes (fault your own node inside it)")
    return graph.nodes_by_name[node]


def _refuse_frozen_lockstep(graph: InProcessGraph, fault: GraphFault) -> None:
    if graph.options.mode is RunMode.LOCKSTEP:
        raise FaultError(f"{fault.describe()}: in lockstep each tick waits for every stage's "
                         'message (the plant steps on the command), so this would stop the '
                         "run's clock and the fault would never end; use mode='realtime'")


def _consumed(topic: str) -> bool:
    """:return: whether a node of the loop (not the recorder) subscribes to the topic."""
    from esd_ros.contract.registry import NODES

    return any(topic in spec.inputs for spec in NODES if spec.name != RECORDER)


@dataclass
class _OutputFault(GraphFault):
    """A fault that wraps one of the graph's publishers."""

    node: str = ''
    topic: str = ''
    _publisher: CountedPublisher | None = field(default=None, init=False, repr=False)
    # whether the fault keeps messages from the loop (lockstep cannot go on without them)
    _withholds = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.topic not in TOPICS:
            raise FaultError(f'{self.describe()}: {self.topic!r} is not a contract topic')

    def attach(self, graph: InProcessGraph) -> None:
        node = _ours(graph, self.node, self)
        publisher = getattr(node, 'publishers_by_topic', {}).get(self.topic)
        if publisher is None:
            raise FaultError(f'{self.describe()}: {self.node} does not publish {self.topic}')
        if self._withholds and _consumed(self.topic):
            _refuse_frozen_lockstep(graph, self)
        send = publisher.publish

        def publish(msg: Any) -> None:
            if self.active(graph_time_s(graph)):
                self._act(msg, send)
            else:
                send(msg)

        # An instance attribute: deleting it in detach() brings the class's publish back.
        publisher.publish = publish
        self._publisher = publisher

    def detach(self, graph: InProcessGraph) -> None:
        if self._publisher is not None:
            del self._publisher.publish
            self._publisher = None

    @abc.abstractmethod
    def _act(self, msg: Any, send: Callable[[Any], None]) -> None:
        """Do the fault to one message the node publishes in the window."""


@dataclass
class DropOutput(_OutputFault):
    """The node's messages on a topic are not sent in the window (as if lost on the wire)."""

    dropped: int = field(default=0, init=False)
    _withholds = True

    def _act(self, msg: Any, send: Callable[[Any], None]) -> None:
        self.dropped += 1

    def describe(self) -> str:
        return f'drop {self.node} {self.topic} {self._window()}'


def _set_field(msg: Any, path: str, value: FieldValue) -> None:
    """
    Set a field of a message by its dotted path (``twist.linear.x``, ``position[1]``).

    :raises FaultError: for a path the message does not have or a value its type refuses.
    """
    steps = path.split('.')
    target = msg
    for number, step in enumerate(steps):
        match = _FIELD_STEP.match(step)
        if match is None or not hasattr(target, match['name']):
            raise FaultError(f'field {path!r}: {type(msg).__name__} has no '
                             f'{".".join(steps[:number + 1])!r}')
        name, index = match['name'], match['index']
        last = number == len(steps) - 1
        if index is None and last:
            new = value(getattr(target, name)) if callable(value) else value
            try:
                setattr(target, name, new)
            except (AssertionError, TypeError, ValueError) as err:
                raise FaultError(f'field {path!r}: {new!r} refused: {err}') from err
            return
        if index is None:
            target = getattr(target, name)
            continue
        items = list(getattr(target, name))
        position = int(index)
        if position >= len(items):
            raise FaultError(f'field {path!r}: {name} has {len(items)} items')
        if not last:
            target = items[position]
            continue
        items[position] = value(items[position]) if callable(value) else value
        try:
            setattr(target, name, items)
        except (AssertionError, TypeError, ValueError) as err:
            raise FaultError(f'field {path!r}: {items[position]!r} refused: {err}') from err
        return


@dataclass
class CorruptField(_OutputFault):
    """One field of the node's messages on a topic is overwritten in the window."""

    field_path: str = ''
    value: FieldValue = None
    corrupted: int = field(default=0, init=False)

    def _act(self, msg: Any, send: Callable[[Any], None]) -> None:
        # A copy: the nodes reuse their message objects, and a field they set only once
        # (frame_id) would stay corrupted after the window.
        forged = copy.deepcopy(msg)
        _set_field(forged, self.field_path, self.value)
        self.corrupted += 1
        send(forged)

    def attach(self, graph: InProcessGraph) -> None:
        from esd_ros.ros.qos import message_class

        # Refuse a bad path now, not at the first message of the run.
        _set_field(message_class(TOPICS[self.topic].type_name)(), self.field_path, self.value)
        super().attach(graph)

    def describe(self) -> str:
        return f'corrupt {self.node} {self.topic} {self.field_path} {self._window()}'


@dataclass
class StallNode(GraphFault):
    """The node runs no callback in the window (as if SIGSTOPped); its inputs queue up."""

    node: str = ''
    stalled_s: float = field(default=0.0, init=False)
    _removed_at_s: float | None = field(default=None, init=False, repr=False)
    _done: bool = field(default=False, init=False, repr=False)

    def attach(self, graph: InProcessGraph) -> None:
        _ours(graph, self.node, self)
        _refuse_frozen_lockstep(graph, self)
        if self.node == ENDOSCOPE_PLANT:
            raise FaultError(f'{self.describe()}: the graph drives the plant; stall a stage')

    def on_spin(self, graph: InProcessGraph) -> None:
        if self._done:
            return
        now_s = graph_time_s(graph)
        node = graph.nodes_by_name[self.node]
        if self._removed_at_s is None and self.active(now_s):
            graph.executor.remove_node(node)
            self._removed_at_s = now_s
        elif self._removed_at_s is not None and not self.active(now_s):
            self._resume(graph, now_s)

    def _resume(self, graph: InProcessGraph, now_s: float) -> None:
        if self._removed_at_s is None:
            return
        if self.node in graph.nodes_by_name:
            graph.executor.add_node(graph.nodes_by_name[self.node])
        self.stalled_s += now_s - self._removed_at_s
        self._removed_at_s, self._done = None, True

    def detach(self, graph: InProcessGraph) -> None:
        if self._removed_at_s is not None and graph.nodes_by_name:
            self._resume(graph, graph_time_s(graph))

    def describe(self) -> str:
        return f'stall {self.node} {self._window()}'


@dataclass
class ForeignPublisher(GraphFault):
    """A node outside the registry publishes forged messages on a topic, one per plant tick."""

    topic: str = ''
    make_message: MessageFactory | None = None
    node_name: str = 'intruder'
    published: int = field(default=0, init=False)
    _node: Node | None = field(default=None, init=False, repr=False)
    _publisher: Any = field(default=None, init=False, repr=False)
    _last_tick: int = field(default=-1, init=False, repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.topic not in TOPICS:
            raise FaultError(f'{self.describe()}: {self.topic!r} is not a contract topic')
        if self.make_message is None:
            raise FaultError(f'{self.describe()}: make_message is required')

    def attach(self, graph: InProcessGraph) -> None:
        from rclpy.node import Node

        from esd_ros.contract.topics import node_topic
        from esd_ros.ros.qos import message_class, publisher_qos

        self._node = Node(self.node_name, context=graph.context)
        self._publisher = self._node.create_publisher(
            message_class(TOPICS[self.topic].type_name), node_topic(self.topic),
            publisher_qos(self.topic))

    def on_spin(self, graph: InProcessGraph) -> None:
        tick = graph.plant.tick
        if tick == self._last_tick or self._publisher is None:
            return
        self._last_tick = tick
        if self.active(graph_time_s(graph)) and self.make_message is not None:
            self._publisher.publish(self.make_message(graph))
            self.published += 1

    def detach(self, graph: InProcessGraph) -> None:
        if self._node is not None:
            self._node.destroy_node()
            self._node, self._publisher = None, None

    def describe(self) -> str:
        return f'foreign {self.node_name} on {self.topic} {self._window()}'


def drop_output(node: str, topic: str, *, at_s: float, for_s: float | None = None) -> DropOutput:
    """
    Drop what one of the graph's nodes publishes on a topic for a while.

    A topic the loop consumes can be dropped in realtime only (in lockstep each tick waits for
    it).

    :param node: registry name (planner, safety_filter, velocity_controller, endoscope_plant).
    :param topic: one of its contract outputs, e.g. '/safe_twist'.
    :param at_s: start (s of the run's time).
    :param for_s: how long (None: to the end).
    :return: the fault (its ``dropped`` counts the messages not sent).
    """
    return DropOutput(at_s, for_s, node=node, topic=topic)


def corrupt_field(node: str, topic: str, field_path: str, value: FieldValue, *, at_s: float,
                  for_s: float | None = None) -> CorruptField:
    """
    Overwrite one field of what a node publishes on a topic for a while.

    :param node: registry name.
    :param topic: one of its contract outputs.
    :param field_path: dotted, with [i] for an array item: 'twist.linear.x', 'data[1]',
        'header.frame_id'.
    :param value: the new value, or a callable taking the value the node set.
    :param at_s: start (s of the run's time).
    :param for_s: how long (None: to the end).
    :return: the fault (its ``corrupted`` counts the messages changed).
    """
    return CorruptField(at_s, for_s, node=node, topic=topic, field_path=field_path, value=value)


def stall_node(node: str, *, at_s: float, for_s: float | None = None) -> StallNode:
    """
    Stop a stage's callbacks for a while (its timers and subscriptions wait, as under SIGSTOP).

    :param node: planner, safety_filter or velocity_controller (realtime only: in lockstep a
        stalled stage stops the run's clock).
    :param at_s: start (s of the run's time).
    :param for_s: how long (None: to the end).
    :return: the fault (its ``stalled_s`` is how long it was stalled).
    """
    return StallNode(at_s, for_s, node=node)


def foreign_publisher(topic: str, make_message: MessageFactory, *, at_s: float,
                      for_s: float | None = None, node_name: str = 'intruder'
                      ) -> ForeignPublisher:
    """
    Publish forged messages on a contract topic from a node the registry does not know.

    :param topic: the topic, e.g. '/safe_twist'.
    :param make_message: called with the graph once per plant tick in the window; returns
        the message to send.
    :param at_s: start (s of the run's time).
    :param for_s: how long (None: to the end).
    :param node_name: the forger's node name.
    :return: the fault (its ``published`` counts the forged messages).
    """
    return ForeignPublisher(at_s, for_s, topic=topic, make_message=make_message,
                            node_name=node_name)

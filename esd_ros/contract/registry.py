"""
The node registry: which nodes make the graph, what each runs, reads, writes and is told.

One entry per node. setup.py's console scripts, the in-process graph, the multi-process
launcher, the ROS 2 launch file and the parameter-file check all read this table, so adding a
node is one entry here plus its module under esd_ros/ros/nodes/. Inputs and outputs come from
the topic table (esd_ros.contract.topics): a topic's publisher and subscribers are written once.
Pure data: no rclpy (setup.py imports it before anything is installed).
"""

from __future__ import annotations

from dataclasses import dataclass
import enum

from esd_ros.contract.topics import (
    ENDOSCOPE_PLANT,
    PLANNER,
    RECORDED_TOPICS,
    RECORDER,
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


@dataclass(frozen=True)
class NodeSpec:
    """One node of the graph."""

    name: str                    # node name, executable name and params.yaml block
    module: str                  # its module (one node per file), which has ``main()``
    class_name: str              # the rclpy Node subclass in that module
    phase: float | None          # realtime timer phase (fraction of the period); None: no timer
    run_parameters: frozenset[RunParameter]
    description: str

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
                        RunParameter.LOOP, RunParameter.SIM_TIME}),
             'marking points, the reference path and the desired velocity'),
    NodeSpec(SAFETY_FILTER, f'{_NODES_PACKAGE}.safety_filter', 'SafetyFilterNode', 0.5,
             frozenset({RunParameter.SCENARIO, RunParameter.ALPHA, RunParameter.LOOP,
                        RunParameter.SIM_TIME}),
             'the CBF QP: the closest safe velocity'),
    NodeSpec(VELOCITY_CONTROLLER, f'{_NODES_PACKAGE}.velocity_controller',
             'VelocityControllerNode', 0.75,
             frozenset({RunParameter.LOOP, RunParameter.SIM_TIME}),
             'model-free joint efforts tracking the safe velocity'),
    NodeSpec(ENDOSCOPE_PLANT, f'{_NODES_PACKAGE}.endoscope_plant', 'EndoscopePlantNode', 0.0,
             frozenset({RunParameter.SCENARIO, RunParameter.DURATION, RunParameter.LOOP}),
             'the simulated endoscope (swap it for a robot driver)'),
)
NODE_NAMES: tuple[str, ...] = tuple(spec.name for spec in NODES)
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

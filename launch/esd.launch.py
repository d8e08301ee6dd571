"""
The esd_ros node graph for a ROS 2 installation: ``ros2 launch esd_ros esd.launch.py bag:=DIR``.

The same five processes as ``esd launch`` (esd_ros/launch/launcher.py), with the same parameters:
config/params.yaml, then the scenario, mode and rate given here. Arguments: ``scenario``
(bundled name or file path, default scenario3), ``mode`` (realtime | lockstep, default realtime),
``rate_hz`` (default 1000.0; ``250`` is taken as 250.0), ``namespace`` (default none: the root;
``arm1`` puts every node and topic under /arm1, and a lockstep /clock too) and ``bag`` (output
directory, must not exist; required).

The values reach the nodes typed (a double rate, a string mode), and a node that exits with a
non-zero status (it refused its parameters, or failed) fails the whole launch: ``ros2 launch``
then stops every node and exits 1 instead of 0.

Unlike ``esd launch``, ``ros2 launch`` neither waits for the graph to connect before starting the
plant nor stops the recorder last: in lockstep the plant's autostart waits for every subscription
(and, with ``wait_for_recorder``, the recorder), and the whole launch ends when the plant exits
after its last tick; in realtime it runs until Ctrl-C. It does not watch the nodes' liveness
either (``esd launch`` stops the graph when a node goes quiet, and drains the recorder at the
stop): a node that hangs here is met only by the watchdogs downstream, which brake. Verify the bag
with ``esd verify DIR``.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.events.process import ProcessExited
from launch.launch_context import LaunchContext
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

from esd_ros.contract.registry import NODE_NAMES, RunParameter
from esd_ros.contract.registry import NODES as NODE_SPECS
from launch import LaunchDescription

PACKAGE = 'esd_ros'
PARAMS_FILE = ('config', 'params.yaml')     # under share/esd_ros
# The node registry's start order, as esd launch: the recorder first so it hears everything, the
# plant last.
NODES = NODE_NAMES
SCENARIO_NODES = tuple(spec.name for spec in NODE_SPECS if spec.takes(RunParameter.SCENARIO))
DEFAULT_SCENARIO = 'scenario3'
DEFAULT_MODE = 'realtime'
DEFAULT_RATE_HZ = '1000.0'


class NodeFailedError(RuntimeError):
    """A node process of the graph exited with a non-zero status: the launch fails."""


def _fail_on_error(event: ProcessExited, context: LaunchContext) -> list:
    """
    Fail the launch when a node exits with a non-zero status.

    ``ros2 launch`` exits 0 after a Shutdown event, whatever its processes returned, and 1 only
    when an action raises; a node that refused its parameters must not look like a clean run.

    :param event: the process exit.
    :param context: the launch context.
    :return: no further actions.
    :raises NodeFailedError: naming the node and its status.
    """
    if event.returncode != 0:
        raise NodeFailedError(f'{event.action.name} exited with status {event.returncode} '
                              '(see its log above): the esd_ros graph cannot run')
    return []


def generate_launch_description() -> LaunchDescription:
    """Describe the five node processes of the esd_ros graph."""
    params_file = os.path.join(get_package_share_directory(PACKAGE), *PARAMS_FILE)
    scenario = LaunchConfiguration('scenario')
    mode = LaunchConfiguration('mode')
    rate_hz = LaunchConfiguration('rate_hz')
    bag = LaunchConfiguration('bag')
    namespace = LaunchConfiguration('namespace')
    lockstep = ParameterValue(PythonExpression(["'", mode, "' == 'lockstep'"]), value_type=bool)
    arguments = [
        DeclareLaunchArgument('scenario', default_value=DEFAULT_SCENARIO,
                              description='bundled scenario name or scenario file path'),
        DeclareLaunchArgument('mode', default_value=DEFAULT_MODE,
                              choices=['realtime', 'lockstep'],
                              description='realtime: wall-clock timers; lockstep: sim time'),
        DeclareLaunchArgument('rate_hz', default_value=DEFAULT_RATE_HZ,
                              description='loop rate of every node (Hz)'),
        DeclareLaunchArgument('namespace', default_value='',
                              description='ROS namespace of every node and topic (default: '
                              'the root); graphs in different namespaces share a domain'),
        DeclareLaunchArgument('bag', description='output bag directory (must not exist)'),
    ]
    nodes = {}
    for name in NODES:
        overrides = {}
        if name != 'endoscope_plant':
            overrides['use_sim_time'] = lockstep   # the plant publishes /clock in lockstep
        if name != 'recorder':
            overrides['mode'] = ParameterValue(mode, value_type=str)
            overrides['rate_hz'] = ParameterValue(rate_hz, value_type=float)
        if name in SCENARIO_NODES:
            overrides['scenario'] = ParameterValue(scenario, value_type=str)
        if name == 'endoscope_plant':
            overrides['wait_for_recorder'] = True   # its first tick waits for the recorder
        if name == 'recorder':
            overrides['bag'] = ParameterValue(bag, value_type=str)
        nodes[name] = Node(
            package=PACKAGE,
            executable=name,
            name=name,
            namespace=namespace,
            output='screen',
            emulate_tty=True,
            parameters=[params_file, overrides],
            # rclpy's time source reads /clock absolute: a relative replacement keeps a lockstep
            # graph's sim clock in its namespace (the root namespace: /clock itself).
            remappings=[('/clock', 'clock')],
        )
    # Lockstep: the plant exits after its last tick, and with it the launch.
    end_with_plant = RegisterEventHandler(OnProcessExit(
        target_action=nodes['endoscope_plant'],
        on_exit=[EmitEvent(event=Shutdown(reason='endoscope_plant finished'))],
    ))
    fail_on_error = [RegisterEventHandler(OnProcessExit(target_action=node,
                                                        on_exit=_fail_on_error))
                     for node in nodes.values()]
    return LaunchDescription([*arguments, *nodes.values(), end_with_plant, *fail_on_error])

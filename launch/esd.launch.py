"""
The esd_ros node graph for a ROS 2 installation: ``ros2 launch esd_ros esd.launch.py bag:=DIR``.

The same five processes as ``esd launch`` (esd_ros/launch/launcher.py), with the same parameters:
config/params.yaml, then the scenario, mode and rate given here. Arguments: ``scenario``
(bundled name or file path, default scenario3), ``mode`` (realtime | lockstep, default realtime),
``rate_hz`` (default 1000.0) and ``bag`` (output directory, must not exist; required).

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
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node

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


def generate_launch_description() -> LaunchDescription:
    """Describe the five node processes of the esd_ros graph."""
    params_file = os.path.join(get_package_share_directory(PACKAGE), *PARAMS_FILE)
    scenario = LaunchConfiguration('scenario')
    mode = LaunchConfiguration('mode')
    rate_hz = LaunchConfiguration('rate_hz')
    bag = LaunchConfiguration('bag')
    lockstep = PythonExpression(["'", mode, "' == 'lockstep'"])
    arguments = [
        DeclareLaunchArgument('scenario', default_value=DEFAULT_SCENARIO,
                              description='bundled scenario name or scenario file path'),
        DeclareLaunchArgument('mode', default_value=DEFAULT_MODE,
                              choices=['realtime', 'lockstep'],
                              description='realtime: wall-clock timers; lockstep: sim time'),
        DeclareLaunchArgument('rate_hz', default_value=DEFAULT_RATE_HZ,
                              description='loop rate of every node (Hz)'),
        DeclareLaunchArgument('bag', description='output bag directory (must not exist)'),
    ]
    nodes = {}
    for name in NODES:
        overrides = {}
        if name != 'endoscope_plant':
            overrides['use_sim_time'] = lockstep   # the plant publishes /clock in lockstep
        if name != 'recorder':
            overrides['mode'] = mode
            overrides['rate_hz'] = rate_hz
        if name in SCENARIO_NODES:
            overrides['scenario'] = scenario
        if name == 'endoscope_plant':
            overrides['wait_for_recorder'] = True   # its first tick waits for the recorder
        if name == 'recorder':
            overrides['bag'] = bag
        nodes[name] = Node(
            package=PACKAGE,
            executable=name,
            name=name,
            output='screen',
            emulate_tty=True,
            parameters=[params_file, overrides],
        )
    # Lockstep: the plant exits after its last tick, and with it the launch.
    end_with_plant = RegisterEventHandler(OnProcessExit(
        target_action=nodes['endoscope_plant'],
        on_exit=[EmitEvent(event=Shutdown(reason='endoscope_plant finished'))],
    ))
    return LaunchDescription([*arguments, *nodes.values(), end_with_plant])

"""
Parameters: validated on every set (at start and at runtime), the gains changeable at runtime.

Also: config/params.yaml configures every node, as `esd launch` starts them
(``--ros-args --params-file config/params.yaml -p scenario:=...``).
"""

from __future__ import annotations

import importlib
import math
import os
import signal
import subprocess
import sys
import time

from conftest import REPO_ROOT
from geometry_msgs.msg import TwistStamped
import pytest
import rclpy
from rclpy.context import Context
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
import yaml

from esd_ros.contract.modes import RunMode
from esd_ros.contract.registry import NODE_NAMES, RunParameter
from esd_ros.contract.registry import NODES as NODE_SPECS
from esd_ros.contract.topics import RECORDER, SAFE_TWIST
from esd_ros.core.resources import parameter_blocks
from esd_ros.ros.executors import ExecutorKind, make_executor
from esd_ros.ros.nodes.endoscope_plant import EndoscopePlantNode
from esd_ros.ros.nodes.planner import PlannerNode
from esd_ros.ros.nodes.safety_filter import SafetyFilterNode
from esd_ros.ros.nodes.velocity_controller import VelocityControllerNode
from esd_ros.ros.qos import topic_qos

PARAMS_FILE = REPO_ROOT / 'config' / 'params.yaml'
LOCKSTEP = Parameter('mode', value=RunMode.LOCKSTEP.value)
DEADLINE_S = 20.0
# Every node of the registry, by its module and class (what setup.py and the launcher start).
NODES = {spec.name: getattr(importlib.import_module(spec.module), spec.class_name)
         for spec in NODE_SPECS}


def _set(node: Node, name: str, value: object):  # noqa: ANN202 - SetParametersResult
    return node.set_parameters([Parameter(name, value=value)])[0]


@pytest.mark.parametrize('value', [-1.0, 0.0, math.nan, math.inf, 2000.0])
def test_filter_rejects_a_bad_alpha_with_a_reason(context, value: float) -> None:
    """Refuse alpha <= 0, non-finite or beyond the range; the filter keeps its gain."""
    node = SafetyFilterNode(context=context, parameter_overrides=[LOCKSTEP])
    try:
        result = _set(node, 'alpha', value)
        assert not result.successful
        assert 'alpha' in result.reason
        assert node.get_parameter('alpha').value == 0.4
        assert node.alpha == 0.4
    finally:
        node.destroy_node()


def test_gains_change_at_runtime(context) -> None:
    """Apply alpha, kp and kd set at runtime to the model objects the next tick uses."""
    nodes = [SafetyFilterNode(context=context, parameter_overrides=[LOCKSTEP]),
             PlannerNode(context=context, parameter_overrides=[LOCKSTEP]),
             VelocityControllerNode(context=context, parameter_overrides=[LOCKSTEP])]
    safety_filter, planner, controller = nodes
    try:
        assert _set(safety_filter, 'alpha', 1.25).successful
        assert safety_filter.alpha == 1.25
        assert _set(planner, 'kp', 3.5).successful
        assert planner.cut_planner.kp == 3.5
        assert _set(controller, 'kd', [0.3, 6e-5, 2e-5]).successful
        assert list(controller.kd) == [0.3, 6e-5, 2e-5]
        assert _set(planner, 'diagnostics_period', 0.25).successful
        assert planner._diagnostics._period_ns == 250_000_000
        assert not _set(planner, 'diagnostics_period', 0.0).successful
    finally:
        for node in nodes:
            node.destroy_node()


@pytest.mark.parametrize(
    ('value', 'reason'),
    [
        ([0.1, 2e-5], 'needs 3 gains'),
        ([0.1, -2e-5, 1e-5], 'finite and in'),
        ([0.1, math.nan, 1e-5], 'finite and in'),
        ([0.1, 2e-5, 1e9], 'finite and in'),
    ],
)
def test_controller_rejects_bad_gains(context, value: list[float], reason: str) -> None:
    """Refuse a kd of the wrong length, negative, non-finite or absurd; keep the old gains."""
    node = VelocityControllerNode(context=context, parameter_overrides=[LOCKSTEP])
    try:
        before = list(node.kd)
        result = _set(node, 'kd', value)
        assert not result.successful
        assert 'kd' in result.reason and reason in result.reason
        assert list(node.kd) == before
    finally:
        node.destroy_node()


def test_planner_rejects_a_negative_kp_and_read_only_parameters_stay(context) -> None:
    """Refuse kp < 0, and changes of the read-only parameters (mode, rate, timeout)."""
    node = PlannerNode(context=context, parameter_overrides=[LOCKSTEP])
    try:
        result = _set(node, 'kp', -1.0)
        assert not result.successful and 'kp' in result.reason
        assert node.cut_planner.kp == 2.0
        for name, value in (('mode', 'realtime'), ('rate_hz', 500.0),
                            ('input_timeout', 1.0), ('scenario', 'scenario1')):
            assert not _set(node, name, value).successful, name
    finally:
        node.destroy_node()


def test_a_bad_override_at_start_is_refused_with_the_same_reason(context) -> None:
    """Refuse to start with alpha:=-1 (the node executable exits 2 with the reason)."""
    with pytest.raises(InvalidParameterValueException, match='alpha'):
        SafetyFilterNode(context=context, parameter_overrides=[Parameter('alpha', value=-1.0)])
    with pytest.raises(InvalidParameterValueException, match='kd'):
        VelocityControllerNode(context=context,
                               parameter_overrides=[Parameter('kd', value=[1.0, 2.0])])


def test_node_executable_exits_2_on_a_bad_parameter(capsys) -> None:
    """Exit the safety_filter executable with status 2 and the parameter named on stderr."""
    from esd_ros.ros.nodes.safety_filter import main

    assert main(['safety_filter', '--ros-args', '-p', 'alpha:=-1.0']) == 2
    assert 'alpha' in capsys.readouterr().err


def test_parameter_service_applies_and_refuses(context) -> None:
    """Set alpha through the parameter service (what `ros2 param set` does)."""
    node = SafetyFilterNode(context=context, parameter_overrides=[LOCKSTEP])
    caller = Node('caller', context=context)
    executor = make_executor(ExecutorKind.EVENTS, context=context)
    executor.add_node(node)
    executor.add_node(caller)
    try:
        client = AsyncParameterClient(caller, 'safety_filter')

        def call(value: float):  # noqa: ANN202 - SetParametersResult
            future = client.set_parameters([Parameter('alpha', value=value)])
            deadline = time.monotonic() + DEADLINE_S
            while not future.done():
                assert time.monotonic() < deadline, 'no answer from the parameter service'
                executor.spin_once(timeout_sec=0.05)
            return future.result().results[0]

        deadline = time.monotonic() + DEADLINE_S
        while not client.services_are_ready():
            assert time.monotonic() < deadline, 'parameter services not discovered'
            executor.spin_once(timeout_sec=0.05)
        assert call(1).successful     # `ros2 param set /safety_filter alpha 1`: an INTEGER
        assert node.alpha == 1.0
        assert call(0.9).successful
        assert node.alpha == 0.9
        refused = call(-3.0)
        assert not refused.successful and 'alpha' in refused.reason
        assert node.alpha == 0.9
    finally:
        executor.remove_node(node)
        executor.remove_node(caller)
        node.destroy_node()
        caller.destroy_node()
        executor.shutdown()




def test_params_file_has_one_block_per_registered_node() -> None:
    """config/params.yaml configures exactly the registry's nodes: none missing, none unknown."""
    blocks = parameter_blocks(yaml.safe_load(PARAMS_FILE.read_text(encoding='utf-8')))
    assert sorted(blocks) == sorted(NODE_NAMES)


@pytest.mark.parametrize('name', NODE_NAMES)
def test_params_file_configures_each_node(name: str, tmp_path) -> None:
    """Start each registered node from config/params.yaml: every key is a parameter it has."""
    spec = next(spec for spec in NODE_SPECS if spec.name == name)
    expected = parameter_blocks(yaml.safe_load(PARAMS_FILE.read_text(encoding='utf-8')))[name]
    overrides = ['-p', 'autostart:=false']
    if spec.takes(RunParameter.SCENARIO):
        overrides += ['-p', 'scenario:=scenario1']
    if spec.takes(RunParameter.BAG):
        overrides += ['-p', f'bag:={tmp_path / "bag"}']
    context = Context()
    rclpy.init(args=['--ros-args', '--params-file', str(PARAMS_FILE), *overrides],
               context=context)
    try:
        node = NODES[name](context=context)
        try:
            for key, value in expected.items():
                if key in ('scenario', 'autostart', 'bag'):
                    continue
                assert node.has_parameter(key), f'{name}: params.yaml sets unknown {key!r}'
                actual = node.get_parameter(key).value
                assert list(actual) == value if isinstance(value, list) else actual == value, key
            if spec.takes(RunParameter.LOOP):
                assert node.settings.mode is RunMode.REALTIME
            if spec.takes(RunParameter.SCENARIO):
                assert node.get_parameter('scenario').value == 'scenario1'
            if name == RECORDER:
                node.close()
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def test_lockstep_plant_autostarts_only_once_the_loop_is_connected() -> None:
    """Wait (lockstep, use_sim_time, params file) until every contract subscription matched."""
    context = Context()
    rclpy.init(args=['--ros-args', '--params-file', str(PARAMS_FILE),
                     '-p', 'scenario:=scenario1', '-p', 'mode:=lockstep',
                     '-p', 'use_sim_time:=true', '-p', 'wait_for_recorder:=false'],
               context=context)
    executor = make_executor(ExecutorKind.EVENTS, context=context)
    nodes: list[Node] = []
    try:
        plant = EndoscopePlantNode(context=context)
        nodes.append(plant)
        executor.add_node(plant)
        assert plant.missing_connections()
        for _ in range(10):   # the poll runs on steady time, even with the sim clock at 0
            executor.spin_once(timeout_sec=0.02)
        assert not plant.started
        for factory in (PlannerNode, SafetyFilterNode, VelocityControllerNode):
            node = factory(context=context)
            nodes.append(node)
            executor.add_node(node)
        deadline = time.monotonic() + DEADLINE_S
        while plant.tick < 5:   # started, and the lockstep graph steps
            assert time.monotonic() < deadline, plant.missing_connections()
            executor.spin_once(timeout_sec=0.05)
    finally:
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)


def test_node_executable_runs_realtime_from_the_params_file() -> None:
    """Run `safety_filter --ros-args --params-file ... -p scenario:=...` until SIGINT: exit 0."""
    process = subprocess.Popen(
        [sys.executable, '-m', 'esd_ros.ros.nodes.safety_filter', '--ros-args',
         '--params-file', str(PARAMS_FILE), '-p', 'scenario:=scenario1',
         '--log-level', 'info'],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ),
    )
    context = Context()
    rclpy.init(context=context)
    listener = Node('listener', context=context)
    executor = make_executor(ExecutorKind.EVENTS, context=context)
    executor.add_node(listener)
    received: list = []
    listener.create_subscription(TwistStamped, SAFE_TWIST, received.append,
                                 topic_qos(SAFE_TWIST))
    try:
        deadline = time.monotonic() + DEADLINE_S
        while len(received) < 20:   # no inputs at all: zero velocity, every tick
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline, 'no /safe_twist from the node'
            executor.spin_once(timeout_sec=0.05)
        assert all(msg.twist.linear.x == 0.0 for msg in received)
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=DEADLINE_S)
        assert process.returncode == 0, err
        assert 'realtime' in err
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
        executor.remove_node(listener)
        listener.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)

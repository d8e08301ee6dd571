"""
Whole numbers for floating-point parameters are taken as doubles, their range still applied.

``-p alpha:=2``, ``rate_hz: 250`` in a params file and ``ros2 param set ... alpha 1`` are what
users type.
"""

from __future__ import annotations

import importlib
import itertools
import math
from pathlib import Path

import pytest
from rcl_interfaces.msg import ParameterDescriptor, ParameterType
import rclpy
from rclpy.context import Context
from rclpy.exceptions import InvalidParameterValueException
from rclpy.node import Node
from rclpy.parameter import Parameter
import yaml

from esd_ros.contract.registry import NODES as NODE_SPECS
from esd_ros.contract.registry import NodeSpec, RunParameter
from esd_ros.ros.nodes.safety_filter import SafetyFilterNode
from esd_ros.ros.parameters import declare

FLOAT_TYPES = (ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_DOUBLE_ARRAY)
# rclpy's own parameters, not declared by the nodes.
RCLPY_PARAMETERS = ('use_sim_time', 'start_type_description_service')
_BAG_NUMBERS = itertools.count()   # the recorder refuses a bag path that exists


def _base_arguments(spec: NodeSpec, bag_root: Path) -> list[str]:
    arguments = ['-p', 'autostart:=false']
    if spec.takes(RunParameter.SCENARIO):
        arguments += ['-p', 'scenario:=scenario1']
    if spec.takes(RunParameter.BAG):
        arguments += ['-p', f'bag:={bag_root / f"bag{next(_BAG_NUMBERS)}"}']
    return arguments


def _build(spec: NodeSpec, arguments: list[str]) -> tuple[Context, Node]:
    context = Context()
    rclpy.init(args=['--ros-args', *arguments], context=context)
    node_class = getattr(importlib.import_module(spec.module), spec.class_name)
    try:
        return context, node_class(context=context)
    except BaseException:
        rclpy.shutdown(context=context)
        raise


def _close(context: Context, node: Node) -> None:
    try:
        close = getattr(node, 'close', None)
        if close is not None:
            close()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def _whole_number(default: float, descriptor: ParameterDescriptor) -> int | None:
    """:return: a whole number in the parameter's range, near its default (None: there is none)."""
    candidates = [round(default), math.floor(default), math.ceil(default)]
    low, high = -math.inf, math.inf
    if descriptor.floating_point_range:
        bounds = descriptor.floating_point_range[0]
        low, high = bounds.from_value, bounds.to_value
        candidates.append(math.ceil(low))
    # Zero last: a gain of 0 is out of range for some parameters whose range says [0, ...].
    candidates.sort(key=lambda value: value == 0)
    return next((int(value) for value in candidates if low <= value <= high), None)


def _float_parameters(spec: NodeSpec, bag: Path) -> dict[str, tuple[object, bool]]:
    """:return: each floating-point parameter's whole-number value and whether it is writable."""
    context, node = _build(spec, _base_arguments(spec, bag))
    try:
        values: dict[str, tuple[object, bool]] = {}
        for name in node._parameters:
            if name in RCLPY_PARAMETERS:
                continue
            descriptor = node.describe_parameter(name)
            if descriptor.type not in FLOAT_TYPES:
                continue
            default = node.get_parameter(name).value
            if descriptor.type == ParameterType.PARAMETER_DOUBLE:
                value: object = _whole_number(default, descriptor)
            else:
                items = [_whole_number(item, descriptor) for item in default]
                value = None if None in items else items
            if value is not None:   # e.g. input_timeout in [0.001, 0.5] holds no whole number
                values[name] = (value, not descriptor.read_only)
    finally:
        _close(context, node)
    return {name: entry for name, entry in values.items() if _accepted_as_double(spec, bag, name,
                                                                             entry[0])}


def _accepted_as_double(spec: NodeSpec, bag: Path, name: str, value: object) -> bool:
    """
    Tell whether the node takes the value written as a double (``2.0``).

    A whole number the node refuses as a double too (kd = [1, 1, 1] is too stiff for 1 kHz) is
    refused for its value, not its type: it says nothing about integers.
    """
    double = [float(item) for item in value] if isinstance(value, list) else float(value)
    try:
        context, node = _build(spec, [*_base_arguments(spec, bag), '-p', f'{name}:={double}'])
    except InvalidParameterValueException:
        return False
    _close(context, node)
    return True


@pytest.fixture(scope='module')
def float_parameters(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    """Every registry node's floating-point parameters with a whole number in range for each."""
    bag_root = tmp_path_factory.mktemp('float_parameters')
    return {spec.name: _float_parameters(spec, bag_root / spec.name) for spec in NODE_SPECS}


def _assert_doubles(node: Node, values: dict[str, tuple[object, bool]]) -> None:
    for name, (value, _) in values.items():
        actual = node.get_parameter(name)
        expected = [float(item) for item in value] if isinstance(value, list) else float(value)
        assert actual.type_ in (Parameter.Type.DOUBLE, Parameter.Type.DOUBLE_ARRAY), name
        got = list(actual.value) if isinstance(expected, list) else actual.value
        assert got == expected, name


def test_every_node_has_floating_point_parameters_to_check(float_parameters) -> None:
    """The check below covers something: the gains, rates and timeouts are doubles."""
    assert 'alpha' in float_parameters['safety_filter']
    assert 'rate_hz' in float_parameters['endoscope_plant']
    assert all(float_parameters[spec.name] for spec in NODE_SPECS
               if spec.takes(RunParameter.LOOP))


@pytest.mark.parametrize('spec', NODE_SPECS, ids=[spec.name for spec in NODE_SPECS])
def test_whole_numbers_on_the_command_line(spec: NodeSpec, float_parameters,
                                           tmp_path: Path) -> None:
    """`--ros-args -p name:=2` for every floating-point parameter of the node at once."""
    values = float_parameters[spec.name]
    arguments = _base_arguments(spec, tmp_path)
    for name, (value, _) in values.items():
        text = '[' + ', '.join(map(str, value)) + ']' if isinstance(value, list) else str(value)
        arguments += ['-p', f'{name}:={text}']
    context, node = _build(spec, arguments)
    try:
        _assert_doubles(node, values)
    finally:
        _close(context, node)


@pytest.mark.parametrize('spec', NODE_SPECS, ids=[spec.name for spec in NODE_SPECS])
def test_whole_numbers_in_a_params_file(spec: NodeSpec, float_parameters,
                                        tmp_path: Path) -> None:
    """A params file with `rate_hz: 250` (a YAML integer) for every floating-point parameter."""
    values = float_parameters[spec.name]
    params_file = tmp_path / 'params.yaml'
    params_file.write_text(yaml.safe_dump(
        {spec.name: {'ros__parameters': {name: value for name, (value, _) in values.items()}}}))
    context, node = _build(spec, ['--params-file', str(params_file),
                                  *_base_arguments(spec, tmp_path)])
    try:
        _assert_doubles(node, values)
    finally:
        _close(context, node)


@pytest.mark.parametrize('spec', NODE_SPECS, ids=[spec.name for spec in NODE_SPECS])
def test_whole_numbers_set_at_runtime(spec: NodeSpec, float_parameters, tmp_path: Path) -> None:
    """A runtime set (what `ros2 param set` asks for) of each writable floating-point parameter."""
    writable = {name: entry for name, entry in float_parameters[spec.name].items() if entry[1]}
    context, node = _build(spec, _base_arguments(spec, tmp_path))
    try:
        for name, (value, _) in writable.items():
            result = node.set_parameters([Parameter(name, value=value)])[0]
            assert result.successful, f'{name}: {result.reason}'
        _assert_doubles(node, writable)
    finally:
        _close(context, node)


def test_the_range_still_applies_to_a_whole_number(context) -> None:
    """alpha:=2000 is refused at start and at runtime as 2000.0 would be; a string still is."""
    with pytest.raises(InvalidParameterValueException, match='alpha'):
        SafetyFilterNode(context=context, parameter_overrides=[Parameter('alpha', value=2000)])
    node = SafetyFilterNode(context=context)
    try:
        assert node.set_parameters([Parameter('alpha', value=2)])[0].successful
        assert node.alpha == 2.0
        assert not node.set_parameters([Parameter('alpha', value=-1)])[0].successful
        assert not node.set_parameters([Parameter('alpha', value='fast')])[0].successful
        assert node.alpha == 2.0
    finally:
        node.destroy_node()


def test_a_whole_number_array_for_a_floating_point_array() -> None:
    """`-p gains:=[1, 2]` (an integer array) for a double array, and at runtime; range kept."""
    context = Context()
    rclpy.init(args=['--ros-args', '-p', 'gains:=[1, 2]'], context=context)
    node = Node('array_parameters', context=context)
    try:
        assert declare(node, 'gains', [0.5, 0.5], 'gains', array_of=float,
                       low=0.0, high=5.0) == [1.0, 2.0]
        assert node.describe_parameter('gains').type == ParameterType.PARAMETER_DOUBLE_ARRAY
        assert node.set_parameters([Parameter('gains', value=[3, 4])])[0].successful
        assert list(node.get_parameter('gains').value) == [3.0, 4.0]
        assert not node.set_parameters([Parameter('gains', value=['a', 'b'])])[0].successful
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)

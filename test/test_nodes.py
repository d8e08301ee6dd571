"""Node shells: parameters with descriptors, bad input answered with a safe output."""

from __future__ import annotations

import math

from geometry_msgs.msg import PoseStamped, TwistStamped
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from esd_ros.messages import fill_pose, fill_twist
from esd_ros.model.scenario import ScenarioError
from esd_ros.nodes.common import RunMode
from esd_ros.nodes.endoscope_plant import EndoscopePlantNode
from esd_ros.nodes.planner import PlannerNode
from esd_ros.nodes.safety_filter import SafetyFilterNode
from esd_ros.nodes.velocity_controller import VelocityControllerNode


@pytest.fixture
def context():
    """Give each test its own rclpy context, shut down afterwards."""
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.shutdown(context=ctx)


def _capture(publisher) -> list:
    sent: list = []
    publisher.publish = sent.append
    return sent


@pytest.mark.parametrize(
    ('factory', 'name', 'unit'),
    [
        (PlannerNode, 'kp', '1/s'),
        (SafetyFilterNode, 'alpha', '1/s'),
        (VelocityControllerNode, 'kd', 'N s/m, N m s/rad, N m s/rad'),
        (EndoscopePlantNode, 'rate_hz', 'Hz'),
    ],
)
def test_parameters_have_descriptors_with_units_and_ranges(context, factory, name, unit) -> None:
    """Describe each gain/rate parameter with its unit and a numeric range."""
    node = factory(context=context)
    try:
        descriptor = node.describe_parameter(name)
        assert descriptor.description
        assert descriptor.additional_constraints == f'unit: {unit}'
        assert descriptor.floating_point_range
    finally:
        node.destroy_node()


def test_filter_alpha_defaults_to_the_scenario_and_can_be_overridden(context) -> None:
    """Take alpha from the scenario file unless the parameter overrides it."""
    node = SafetyFilterNode(context=context,
                            parameter_overrides=[Parameter('scenario', value='scenario4')])
    overridden = SafetyFilterNode(
        context=context,
        parameter_overrides=[Parameter('scenario', value='scenario4'),
                             Parameter('alpha', value=0.9)],
    )
    try:
        assert node.get_parameter('alpha').value == 1.5
        assert overridden.get_parameter('alpha').value == 0.9
        assert node.safe_set.labels == ('tumor/target', 'tumor/preserved', 'depth/target')
    finally:
        node.destroy_node()
        overridden.destroy_node()


def test_bad_scenario_parameter_is_a_clear_error(context, tmp_path) -> None:
    """Raise a ScenarioError naming the missing file instead of starting."""
    missing = tmp_path / 'missing.yaml'
    with pytest.raises(ScenarioError, match='missing.yaml'):
        PlannerNode(context=context, parameter_overrides=[Parameter('scenario',
                                                                    value=str(missing))])


def test_node_executable_exits_2_on_a_bad_scenario(tmp_path, capsys) -> None:
    """Exit the planner executable with status 2 and the error on stderr."""
    from esd_ros.nodes.planner import main

    missing = tmp_path / 'missing.yaml'
    assert main(['planner', '--ros-args', '-p', f'scenario:={missing}']) == 2
    assert 'missing.yaml' in capsys.readouterr().err


def test_plant_never_applies_a_corrupt_command(context) -> None:
    """Apply zero effort instead of a NaN or wrong-length command, and keep stepping."""
    plant = EndoscopePlantNode(
        context=context,
        parameter_overrides=[Parameter('mode', value=RunMode.LOCKSTEP.value),
                             Parameter('autostart', value=False)],
    )
    try:
        plant.start()
        for data in ([math.nan, 0.0, 0.0], [1.0, 2.0]):
            plant.on_joint_command(Float64MultiArray(data=data))
            assert list(plant.plant.state.applied_effort) == [0.0, 0.0, 0.0]
        assert plant.tick == 2
        plant.on_joint_command(Float64MultiArray(data=[1e-4, 0.0, 0.0]))
        assert list(plant.plant.state.applied_effort) == [1e-4, 0.0, 0.0]
    finally:
        plant.destroy_node()


def test_controller_answers_a_bad_joint_state_with_zero_effort(context) -> None:
    """Publish zero effort when /joint_states names unknown joints."""
    controller = VelocityControllerNode(context=context)
    try:
        sent = _capture(controller._command_pub)
        state = JointState(name=['a', 'b', 'c'], position=[0.0] * 3, velocity=[0.0] * 3)
        controller.on_joint_states(state)
        assert len(sent) == 1
        assert list(sent[0].data) == [0.0, 0.0, 0.0]
    finally:
        controller.destroy_node()


def test_filter_holds_zero_velocity_on_a_non_finite_pose(context) -> None:
    """Publish zero safe velocity when the tip pose is NaN, never the desired one."""
    node = SafetyFilterNode(context=context)
    try:
        sent = _capture(node._safe_pub)
        _capture(node._barrier_pub)
        pose = PoseStamped()
        fill_pose(pose, 1000, (math.nan, 0.0, 0.03), (0.0, 0.0, 0.0, 1.0))
        desired = TwistStamped()
        fill_twist(desired, 1000, (1e-3, 0.0, 0.0))
        node.on_ee_pose(pose)
        node.on_desired_twist(desired)
        assert len(sent) == 1
        linear = sent[0].twist.linear
        assert (linear.x, linear.y, linear.z) == (0.0, 0.0, 0.0)
    finally:
        node.destroy_node()


def test_filter_pairs_pose_and_desired_twist_by_stamp(context) -> None:
    """Filter once per stamp, only when pose and desired twist of that stamp are both in."""
    node = SafetyFilterNode(context=context, parameter_overrides=[
        Parameter('scenario', value='scenario1')])
    try:
        sent = _capture(node._safe_pub)
        _capture(node._barrier_pub)
        pose = PoseStamped()
        fill_pose(pose, 2000, (0.0075, 0.0, 0.032), (0.0, 0.0, 0.0, 1.0))
        desired = TwistStamped()
        fill_twist(desired, 1000, (-1e-3, 0.0, 0.0))
        node.on_ee_pose(pose)
        node.on_desired_twist(desired)   # older stamp: not paired
        assert sent == []
        fill_twist(desired, 2000, (-1e-3, 0.0, 0.0))
        node.on_desired_twist(desired)
        node.on_desired_twist(desired)   # the same stamp again: no second output
        assert len(sent) == 1
        assert sent[0].twist.linear.x == -1e-3  # 4.5 mm from the margin: already safe
    finally:
        node.destroy_node()

"""
A user's integration tests: the whole esd_ros graph in-process, one stage swapped for our own.

Nothing here imports esd_ros's own test code: the ``esd_graph`` fixture comes from the pytest
plugin esd_ros installs, and the contract (topic names, QoS) from the package. Run with
``pytest examples/user_tests`` in any project where esd_ros is installed.
"""

from __future__ import annotations

from typing import Any

from geometry_msgs.msg import TwistStamped
from rclpy.node import Node

from esd_ros.contract.topics import DESIRED_TWIST, SAFE_TWIST, node_topic
from esd_ros.ros.qos import publisher_qos, subscription_qos


class PassThroughFilter(Node):
    """A 'safety filter' that filters nothing: the desired twist goes out as the safe twist."""

    def __init__(self, **kwargs: Any) -> None:
        # context and parameter_overrides, as the graph builds esd_ros's own safety_filter
        super().__init__('safety_filter', **kwargs)
        self._safe_twist = self.create_publisher(TwistStamped, node_topic(SAFE_TWIST),
                                                 publisher_qos(SAFE_TWIST))
        self.create_subscription(TwistStamped, node_topic(DESIRED_TWIST), self.on_desired_twist,
                                 subscription_qos(DESIRED_TWIST, realtime=False))

    def on_desired_twist(self, desired_twist: TwistStamped) -> None:
        self._safe_twist.publish(desired_twist)   # same stamp, same frame


def test_the_cbf_filter_keeps_scenario1_safe(esd_graph) -> None:
    result = esd_graph('scenario1')
    assert result.verdict == 'SAFE', result
    assert result.exit_code == 0
    assert min(result.min_h.values()) >= 0.0


def test_without_the_filter_the_tip_enters_the_target_margin(esd_graph) -> None:
    # 5 s of the cut: unfiltered, the reference takes the tip 1 mm into the target's margin.
    result = esd_graph('scenario1', duration=5.0, replace={'safety_filter': PassThroughFilter})
    assert result.verdict == 'UNSAFE', result
    assert result.exit_code == 1
    assert result.min_h['tumor/target'] < 0.0
    assert 'no publisher of /barrier' in result.replacement_gaps['safety_filter']

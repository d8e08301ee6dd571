"""
What the ROS graph has, as one node sees it: the endpoints of each topic, by node name.

The other half of the registry's connectivity check (esd_ros.contract.registry: what a connected
graph must have, and what is missing); the plant's autostart, the in-process graph and the
multi-process launcher all compare through it.
"""

from __future__ import annotations

from collections.abc import Iterable

from rclpy.node import Node

from esd_ros.contract.registry import Endpoints
from esd_ros.contract.topics import node_topic


def graph_endpoints(node: Node, topics: Iterable[str]) -> dict[str, Endpoints]:
    """
    Read the publishers and subscriptions the graph has on some topics.

    :param node: the node whose graph cache is read.
    :param topics: the topics to look at (table names, looked up in the node's namespace).
    :return: topic -> its endpoints' node names (one per endpoint, so a node with two
        subscriptions on a topic is named twice).
    """
    return {
        topic: Endpoints(
            tuple(info.node_name
                  for info in node.get_publishers_info_by_topic(node_topic(topic))),
            tuple(info.node_name
                  for info in node.get_subscriptions_info_by_topic(node_topic(topic))),
        )
        for topic in topics
    }

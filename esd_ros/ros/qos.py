"""
The contract's QoS as rclpy profiles, and message classes from their type names.

esd_ros.contract.topics holds what each topic's QoS is (data, no rclpy); this module is the one
place that turns it into rclpy objects, for nodes, the graph, the launcher and replay alike.
"""

from __future__ import annotations

import importlib

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

from esd_ros.contract.topics import (
    QosClass,
    QosSpec,
    publisher_qos_spec,
    qos_spec,
    subscription_qos_spec,
    topic_spec,
)


def profile(spec: QosSpec) -> QoSProfile:
    """
    Build the rclpy profile of a QoS.

    :param spec: the QoS as data.
    :return: a new profile.
    """
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=spec.depth,
        reliability=(ReliabilityPolicy.RELIABLE if spec.reliable
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if spec.transient_local
                    else DurabilityPolicy.VOLATILE),
    )


def qos_profile(qos_class: QosClass, *, depth: int | None = None) -> QoSProfile:
    """
    Build the QoS profile of a topic class.

    :param qos_class: the topic's class.
    :param depth: keep-last depth override (the recorder reads with a deeper queue).
    :return: a new profile.
    """
    return profile(qos_spec(qos_class, depth=depth))


def publisher_qos(name: str, *, depth: int | None = None) -> QoSProfile:
    """
    Return the QoS a node publishes a contract topic with.

    :param name: a topic of the contract.
    :param depth: keep-last depth override (default: a deep history, except latched topics).
    :return: its QoS profile for the writer side.
    """
    return profile(publisher_qos_spec(name, depth=depth))


def topic_qos(name: str, *, depth: int | None = None) -> QoSProfile:
    """
    Return the QoS profile of a contract topic.

    :param name: a topic of the contract.
    :param depth: keep-last depth override.
    :return: its QoS profile.
    """
    return qos_profile(topic_spec(name).qos_class, depth=depth)


def subscription_qos(name: str, *, realtime: bool, depth: int | None = None) -> QoSProfile:
    """
    Return the QoS a contract node subscribes to a topic with.

    :param name: a topic of the contract.
    :param realtime: whether the node runs in realtime (measured state is then best-effort).
    :param depth: keep-last depth override.
    :return: its QoS profile for the reader side.
    """
    return profile(subscription_qos_spec(name, realtime=realtime, depth=depth))


def message_class(type_name: str) -> type:
    """
    Import a message class from its ROS 2 type name.

    :param type_name: e.g. 'geometry_msgs/msg/PoseStamped'.
    :return: the class.
    """
    package, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)

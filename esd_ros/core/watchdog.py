"""
The watchdog's decisions without ROS: is an input fresh, its stamp believable, its sender ours.

Every stage of the graph judges each input before it uses it, and answers anything but a fresh,
valid message from the registry's publisher with its safe output (the brake). These classes
hold the decisions so they can be tested without rclpy; the node shells only feed them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
import enum
from typing import Any

from esd_ros.contract.units import NS_PER_S
from esd_ros.core.bounds import MAX_FUTURE_SKEW_S

MAX_FUTURE_SKEW_NS = round(MAX_FUTURE_SKEW_S * NS_PER_S)


class InputState(enum.Enum):
    FRESH = 'fresh'
    MISSING = 'missing'    # nothing valid received yet
    STALE = 'stale'        # older than the input timeout
    INVALID = 'invalid'    # the latest message was rejected (malformed, future, foreign)


class LatestInput:
    """The latest valid sample of one input, its stamp and its rejections (a watchdog slot)."""

    __slots__ = ('topic', 'value', 'stamp_ns', 'invalid', 'received')

    def __init__(self, topic: str) -> None:
        """
        Create an empty slot.

        :param topic: the input's topic.
        """
        self.topic = topic
        self.value: Any = None
        self.stamp_ns = 0
        self.invalid = False
        self.received = 0

    def set(self, value: Any, stamp_ns: int) -> None:
        """
        Hold a valid sample.

        :param value: the unpacked sample.
        :param stamp_ns: its header stamp, or its receive time on the node clock (ns).
        """
        self.value = value
        self.stamp_ns = stamp_ns
        self.invalid = False
        self.received += 1

    def reject(self) -> None:
        """Drop the held sample: the latest message was invalid."""
        self.value = None
        self.invalid = True
        self.received += 1

    def state(self, now_ns: int, timeout_ns: int) -> InputState:
        """
        Judge the held sample.

        :param now_ns: now on the node clock (ns).
        :param timeout_ns: the largest acceptable age (ns).
        :return: FRESH, or why the sample must not be used.
        """
        if self.value is None:
            return InputState.INVALID if self.invalid else InputState.MISSING
        if now_ns - self.stamp_ns > timeout_ns:
            return InputState.STALE
        return InputState.FRESH

    def age_ms(self, now_ns: int) -> str:
        """:return: the held sample's age in ms (or '-' when none is held), for diagnostics."""
        if self.value is None:
            return '-'
        return f'{(now_ns - self.stamp_ns) / 1e6:.1f}'


def future_stamp_reason(stamp_ns: int, now_ns: int, skew_ns: int = MAX_FUTURE_SKEW_NS,
                        ) -> str | None:
    """
    Judge a header stamp against the receiver's clock.

    A stamp ahead of the clock would make a message look fresh for longer than the input timeout
    (a stamp ``timeout`` ahead doubles the watchdog's window), so only the clock skew between
    processes is tolerated.

    :param stamp_ns: the message's header stamp (ns).
    :param now_ns: now on the receiver's clock (ns).
    :param skew_ns: the tolerated skew (ns).
    :return: None for a believable stamp, else the reason.
    """
    ahead_ns = stamp_ns - now_ns
    if ahead_ns > skew_ns:
        return (f'header.stamp {stamp_ns} ns is {ahead_ns / 1e6:.1f} ms in the future (more '
                f'than the {skew_ns / 1e6:g} ms clock skew allowed)')
    return None


@dataclass(frozen=True)
class PublisherIdentity:
    """Who publishes on a topic, as the ROS graph tells it."""

    node_name: str
    node_namespace: str


class PublisherGate:
    """
    Accept a topic's messages only while its one publisher is the registry's node.

    The middleware matches a writer before it delivers any of its data, so counting the
    subscription's matched publishers when a message is taken sees every sender that could
    have sent it: a second publisher (a forger, a replay, a stale copy of a node) makes every
    message on the topic a fault until it leaves. Identities are looked up only when the count
    changes (the graph query costs ~100 us, the count ~2 us). Without DDS-Security a forger can
    still name its node like ours and replace it: that is stated in docs/safety.md.
    """

    def __init__(
        self,
        topic: str,
        expected: PublisherIdentity,
        count_publishers: Callable[[], int],
        identities: Callable[[], Sequence[PublisherIdentity]],
    ) -> None:
        """
        Create the gate.

        :param topic: the topic (for the reasons).
        :param expected: the registry's publisher.
        :param count_publishers: the subscription's matched publisher count.
        :param identities: the publishers the graph knows on the topic.
        """
        self.topic = topic
        self.expected = expected
        self._count_publishers = count_publishers
        self._identities = identities
        self._seen_count = -1
        self._reason: str | None = None
        self.refused = 0

    def reason(self) -> str | None:
        """
        Judge the sender of the message being taken.

        :return: None when the only publisher is the registry's, else why not.
        """
        count = self._count_publishers()
        if count != self._seen_count or (count == 1 and self._reason is not None):
            # A lone sender refused because the graph did not know it yet is judged again on
            # every message, so the gate opens as soon as the graph shows it is the registry's.
            self._seen_count = count
            self._reason = self._judge(count)
        if self._reason is not None:
            self.refused += 1
        return self._reason

    def _judge(self, count: int) -> str | None:
        expected = self.expected
        if count != 1:
            names = ', '.join(sorted(_qualified(identity) for identity in self._identities()))
            return (f'{count} publishers ({names or "none known"}); only '
                    f'{_qualified(expected)} may publish it')
        identities = list(self._identities())
        if identities and all(identity == expected for identity in identities):
            return None
        # The graph cache may lag the match by a discovery round; an unknown sender is refused
        # until it is known to be ours.
        names = ', '.join(_qualified(identity) for identity in identities) or 'not yet known'
        return f'published by {names}, not {_qualified(expected)}'


def _qualified(identity: PublisherIdentity) -> str:
    namespace = identity.node_namespace.rstrip('/')
    return f'{namespace}/{identity.node_name}'

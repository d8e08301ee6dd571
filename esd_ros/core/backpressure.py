"""
Lockstep back-pressure: the plant never runs further ahead of a recorder than it can hold.

In lockstep every plant tick makes one message on each per-tick topic, and the loop runs as
fast as its four nodes can, however slow a recorder in another process is. Each reader and
writer keeps a bounded history (keep-last): a recorder that falls further behind than that
loses messages, which the bag then lacks (INCOMPLETE). So the recorder grants the plant credit:
"you may publish up to tick N", with N = the ticks it has completely written (one message on
every per-tick topic it records) plus a window smaller than its queues; the plant publishes the
state of tick k only once k <= N and otherwise waits for the next grant. Nothing is lost
however slow the recorder, and a fast recorder never stalls the loop (the grant stays a window
ahead). Realtime needs none of this: the plant runs on the clock, and what a recorder misses
there is reported as a gap.
"""

from __future__ import annotations

from collections.abc import Iterable

# How far ahead the plant may run, as a share of the recorder's smallest queue: half, so a
# tick's messages still fit while the grant that covers them is on its way.
WINDOW_SHARE = 0.5
# A new grant is sent once the credit has grown by this share of the window (not per tick).
GRANT_STEP_SHARE = 0.25


class RecorderCredit:
    """The recorder's side: from the messages written per topic, the credit to grant."""

    def __init__(self, queue_depth: int) -> None:
        """
        Size the window from the recorder's queues.

        :param queue_depth: the recorder's per-topic queue depth (messages).
        :raises ValueError: for a depth below 1.
        """
        if queue_depth < 1:
            raise ValueError(f'recorder credit: queue depth must be >= 1, got {queue_depth}')
        self.window = max(1, int(queue_depth * WINDOW_SHARE))
        self._step = max(1, int(self.window * GRANT_STEP_SHARE))
        self.granted: int | None = None

    def grant(self, written_per_topic: Iterable[int]) -> int | None:
        """
        Tell whether a new grant is due, and which.

        :param written_per_topic: messages written so far on each per-tick topic that has a
            publisher (ticks completely written = the smallest).
        :return: the highest tick the plant may publish, when it should be sent now; else None.
        """
        counts = list(written_per_topic)
        # Tick k is the (k + 1)-th message of a topic: complete ticks 0 .. min - 1.
        complete = min(counts) if counts else 0
        credit = complete - 1 + self.window
        if self.granted is None or credit >= self.granted + self._step:
            self.granted = credit
            return credit
        return None


class TickGate:
    """The plant's side: publish the state of a tick only within the latest grant."""

    def __init__(self) -> None:
        """Start with no grant: every tick waits until the first one arrives."""
        self.granted: int | None = None
        self.waits = 0          # ticks that had to wait for a grant

    def grant(self, credit: int) -> None:
        """
        Take a grant (grants only grow: an older one arriving late changes nothing).

        :param credit: the highest tick the plant may publish.
        """
        if self.granted is None or credit > self.granted:
            self.granted = credit

    def allows(self, tick: int) -> bool:
        """
        Tell whether the state of a tick may be published now.

        :param tick: the tick (0 = the initial state).
        :return: whether it is within the grant.
        """
        return self.granted is not None and tick <= self.granted

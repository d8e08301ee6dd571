"""Lockstep back-pressure as plain classes: the recorder's grant and the plant's gate."""

from __future__ import annotations

import pytest

from esd_ros.core.backpressure import RecorderCredit, TickGate


def test_the_first_grant_is_a_window_below_the_queue() -> None:
    """Nothing written yet: ticks 0 .. window - 1 may go, half the recorder's queue."""
    credit = RecorderCredit(1000)
    assert credit.window == 500
    assert credit.grant([0, 0, 0]) == 499


def test_a_grant_follows_the_slowest_topic_in_steps() -> None:
    """The credit is the least-written topic's ticks plus the window, sent every quarter window."""
    credit = RecorderCredit(8)      # window 4, a new grant once it has grown by 1
    assert credit.grant([0, 0]) == 3
    assert credit.grant([5, 0]) is None          # one topic is still at nothing
    assert credit.grant([5, 1]) == 4
    assert credit.grant([5, 1]) is None          # no growth, nothing to send
    coarse = RecorderCredit(1000)   # window 500: a grant every 125 ticks, not every tick
    coarse.grant([0])
    assert coarse.grant([124]) is None
    assert coarse.grant([125]) == 624


def test_the_gate_holds_a_tick_until_it_is_granted() -> None:
    """No grant yet: nothing goes; a grant lets ticks through up to it; it never shrinks."""
    gate = TickGate()
    assert not gate.allows(0)
    gate.grant(3)
    assert gate.allows(0) and gate.allows(3) and not gate.allows(4)
    gate.grant(2)                   # an older grant delivered late
    assert gate.allows(3)


def test_the_plant_never_outruns_the_queue() -> None:
    """Simulated: a recorder writing one tick per ten the plant offers never has more waiting."""
    depth = 20
    credit, gate = RecorderCredit(depth), TickGate()
    written = 0
    granted = credit.grant([written])
    gate.grant(granted)
    published = 0
    for step in range(2000):
        if gate.allows(published):
            published += 1
        if step % 10 == 0 and written < published:
            written += 1
            new = credit.grant([written])
            if new is not None:
                gate.grant(new)
        assert published - written <= depth
    assert written > 100


def test_a_queue_below_one_is_refused() -> None:
    """A recorder with no queue cannot grant anything."""
    with pytest.raises(ValueError, match='queue depth'):
        RecorderCredit(0)

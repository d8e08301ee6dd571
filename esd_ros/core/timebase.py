"""
Simulated time: ticks of a fixed-rate plant in integer nanoseconds.

Every part of the system derives time from the same integer stamps, so the pure-numpy sim and the
node graph compute bitwise-identical trajectories (floats never accumulate a drifting clock).
"""

from __future__ import annotations

from esd_ros.contract.units import NS_PER_S

# A rate whose period is not a whole number of ns (to this relative error) would drift.
_PERIOD_RELATIVE_TOLERANCE = 1e-6


def period_ns(rate_hz: float) -> int:
    """
    Tick period of a fixed-rate loop.

    :param rate_hz: loop rate (Hz), > 0, dividing one second into whole nanoseconds.
    :return: the period (ns).
    :raises ValueError: for a non-positive rate or one that is not a whole number of ns.
    """
    if not rate_hz > 0.0:
        raise ValueError(f'rate must be > 0 Hz, got {rate_hz!r}')
    period = round(NS_PER_S / rate_hz)
    mismatch = abs(period * rate_hz - NS_PER_S)
    if period <= 0 or mismatch > _PERIOD_RELATIVE_TOLERANCE * NS_PER_S:
        raise ValueError(f'rate {rate_hz!r} Hz does not give a whole-nanosecond period')
    return period


def seconds(stamp_ns: int) -> float:
    """
    Convert integer nanoseconds to seconds.

    :param stamp_ns: a time in integer nanoseconds.
    :return: the same time in seconds (the one conversion everything uses).
    """
    return stamp_ns / NS_PER_S


def tick_count(duration_s: float, tick_period_ns: int) -> int:
    """
    Count the plant steps of a run.

    :param duration_s: run length (s).
    :param tick_period_ns: plant period (ns).
    :return: the number of plant steps that cover the duration (the last state is at >= duration).
    """
    return max(1, -(-round(duration_s * NS_PER_S) // tick_period_ns))

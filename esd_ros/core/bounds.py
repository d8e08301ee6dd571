"""
The ranges that keep the guarantees: one place for the limits that nodes, CLI and scenarios share.

Two kinds of bound live here:

- run bounds (rate, duration, timeouts): beyond them a run cannot be what it claims to be (a
  Python plant does not integrate at 1 MHz, a 1e300 s run never ends);
- gain bounds, derived from the velocity loop. With the model-free controller
  ``u = -kd J^+ (x' - xs')`` the closed joint loop is ``q'' = -M(q)^-1 kd (q' - J^+ xs')``, so
  it converges at the eigenvalues ``lambda`` of ``M(q)^-1 diag(kd)``. Theorem 3 of the paper
  needs ``lambda > alpha``; measured on the node graph, h dips below zero from
  ``alpha ~ 0.3 lambda`` (the damping loop has no feedforward of the changing safe velocity),
  so alpha is bounded by ``ALPHA_LOOP_FRACTION * lambda_min``. The discrete loop (one period
  from measurement to effort in realtime) is stable only while ``lambda dt < 1``, so kd is
  bounded by ``LOOP_STABILITY_MARGIN / dt`` on ``lambda_max``.

``lambda_min`` and ``lambda_max`` are measured on a grid of the operating joint box (every
configuration a valid scenario can reach, see :data:`OPERATING_BENDING_LIMIT`), not proven over
the continuum; the grid is dense enough that the extrema change by < 1 % when it is doubled
(test_bounds.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
import functools
import math

import numpy as np

from esd_ros.core.controller import DEFAULT_KD
from esd_ros.core.defaults import DEFAULT_RATE_HZ
from esd_ros.core.robot import EndoscopeRobot

# Run bounds, shared by node parameters, `esd sim/launch` arguments and the scenario check.
MIN_RATE_HZ = 10.0              # Hz: below, one period of coasting is already 0.1 s
MAX_RATE_HZ = 10_000.0          # Hz: far above what a Python node sustains (1 kHz here)
MAX_DURATION_S = 3600.0         # s: one hour of simulated cutting
MIN_INPUT_TIMEOUT_S = 1e-3      # s
MAX_INPUT_TIMEOUT_S = 0.5       # s: the watchdog must fire before a tip at 2 mm/s moves 1 mm
MIN_DIAGNOSTICS_PERIOD_S = 0.01  # s
MAX_DIAGNOSTICS_PERIOD_S = 5.0  # s: /diagnostics is also the liveness signal of a node
# Watchdog: a stamp ahead of the node clock by more than this is refused (clock skew between
# processes on one machine is microseconds; across machines NTP keeps it under a millisecond).
MAX_FUTURE_SKEW_S = 0.002

# Gain bounds.
MAX_ALPHA = 30.0                # 1/s: hard cap, whatever the rate allows
ALPHA_LOOP_FRACTION = 0.25      # alpha <= this * lambda_min (h < 0 measured from ~0.3 lambda)
# Accepted gains converge at least this fraction as fast as the default gains (at the rate).
LOOP_RATE_FLOOR_FRACTION = 0.5
LOOP_STABILITY_MARGIN = 1.0     # lambda_max * dt <= this (the delayed loop's limit is 1)
MIN_GAIN = 1e-12                # kd entries must be > 0: kd = 0 is an open loop (coasting)
# The operating joint box: |theta2|, |theta3| <= this (rad). Every bundled scenario stays within
# 0.46 rad; the scenario check refuses points outside it, so the loop rates below hold there.
OPERATING_BENDING_LIMIT = 0.6
_GRID_POINTS = 25               # per bending joint (d1 does not enter M)


@dataclass(frozen=True)
class LoopRates:
    """The velocity loop's convergence rates over the operating box (1/s)."""

    minimum: float
    maximum: float


@functools.lru_cache(maxsize=64)
def _loop_rates(gains: tuple[float, float, float], grid_points: int) -> LoopRates:
    robot = EndoscopeRobot()
    kd = np.diag(gains)
    angles = np.linspace(-OPERATING_BENDING_LIMIT, OPERATING_BENDING_LIMIT, grid_points)
    lowest, highest = math.inf, 0.0
    for theta2 in angles:
        for theta3 in angles:
            mass = robot.mass_matrix((0.0, float(theta2), float(theta3)))
            # M^-1 kd is similar to the symmetric kd^1/2 M^-1 kd^1/2: real, positive eigenvalues.
            rates = np.linalg.eigvals(np.linalg.solve(mass, kd)).real
            lowest = min(lowest, float(rates.min()))
            highest = max(highest, float(rates.max()))
    return LoopRates(lowest, highest)


def velocity_loop_rates(kd: Sequence[float], *, grid_points: int = _GRID_POINTS) -> LoopRates:
    """
    Measure the velocity loop's rates ``eig(M(q)^-1 diag(kd))`` over the operating box.

    :param kd: per-joint gains [N s/m, N m s/rad, N m s/rad], each > 0.
    :param grid_points: grid points per bending joint.
    :return: the smallest and largest rate (1/s).
    :raises ValueError: for gains that are not three finite numbers > 0.
    """
    gains = tuple(float(gain) for gain in kd)
    if len(gains) != 3 or not all(math.isfinite(g) and g >= MIN_GAIN for g in gains):
        raise ValueError(f'kd must be 3 finite gains > 0, got {list(kd)!r}')
    return _loop_rates(gains, grid_points)


def loop_rate_floor(rate_hz: float = DEFAULT_RATE_HZ) -> float:
    """
    Give the slowest velocity loop the graph accepts at a control rate.

    The reference is the default gains, scaled down where a slow rate needs it
    (:func:`stable_gains`); any gains a controller accepts converge at least half as fast as
    those (:func:`check_gains`), and alpha is bounded against that floor (:func:`alpha_limit`),
    so the two nodes keep ``alpha <= ALPHA_LOOP_FRACTION * lambda_min`` without knowing each
    other's parameters.

    :param rate_hz: the control rate (Hz).
    :return: the floor on ``lambda_min`` (1/s).
    """
    return LOOP_RATE_FLOOR_FRACTION * velocity_loop_rates(
        stable_gains(DEFAULT_KD, rate_hz)).minimum


def alpha_limit(rate_hz: float = DEFAULT_RATE_HZ) -> float:
    """
    Give the largest alpha the guarantees allow at a control rate.

    :param rate_hz: the control rate (Hz).
    :return: ``min(MAX_ALPHA, ALPHA_LOOP_FRACTION * loop_rate_floor(rate_hz))`` (1/s).
    """
    return min(MAX_ALPHA, ALPHA_LOOP_FRACTION * loop_rate_floor(rate_hz))


def check_alpha(alpha: object, rate_hz: float = DEFAULT_RATE_HZ) -> str | None:
    """
    Check a CBF gain against the velocity loop.

    :param alpha: the CBF gain (1/s).
    :param rate_hz: the control rate (Hz).
    :return: None when allowed, else the reason.
    """
    if isinstance(alpha, bool) or not isinstance(alpha, float | int) or not (
            math.isfinite(alpha) and alpha > 0.0):
        return f'must be a finite number > 0, got {alpha!r:.40}'
    limit = alpha_limit(rate_hz)
    if alpha > limit:
        return (f'must be <= {limit:.3g} 1/s at {rate_hz:g} Hz, got {alpha:g}: the velocity '
                f'loop converges at >= {loop_rate_floor(rate_hz):.0f} 1/s and safety needs '
                f'alpha <= {ALPHA_LOOP_FRACTION:g} of that')
    return None


def check_gains(kd: Sequence[float], rate_hz: float = DEFAULT_RATE_HZ) -> str | None:
    """
    Check velocity gains: > 0, stable at ``rate_hz``, and at least as fast as the floor.

    :param kd: the per-joint gains.
    :param rate_hz: the control rate (Hz).
    :return: None when allowed, else the reason.
    """
    try:
        rates = velocity_loop_rates(kd)
    except ValueError as err:
        return str(err)
    limit = LOOP_STABILITY_MARGIN * rate_hz
    if rates.maximum > limit:
        return (f'too stiff for {rate_hz:g} Hz: the loop rate reaches {rates.maximum:.0f} 1/s, '
                f'the discrete limit is {limit:.0f} 1/s; scale kd by <= '
                f'{limit / rates.maximum:.3g}')
    floor = loop_rate_floor(rate_hz)
    if rates.minimum < floor:
        return (f'too soft: the loop converges at {rates.minimum:.0f} 1/s at worst, below the '
                f'{floor:.0f} 1/s that the alpha bound assumes; scale kd by >= '
                f'{floor / rates.minimum:.3g}')
    return None


def stable_gains(kd: Sequence[float], rate_hz: float) -> tuple[float, float, float]:
    """
    Scale gains down, if needed, to the stability limit at a rate (the plant's brake).

    :param kd: the nominal gains.
    :param rate_hz: the loop rate (Hz).
    :return: ``kd`` times ``min(1, LOOP_STABILITY_MARGIN rate / lambda_max)``.
    """
    rates = velocity_loop_rates(kd)
    scale = min(1.0, LOOP_STABILITY_MARGIN * rate_hz / rates.maximum)
    return (float(kd[0]) * scale, float(kd[1]) * scale, float(kd[2]) * scale)


# Scenario bounds (esd_ros.core.scenario): what a scenario may ask for, checked before a run.
# The file and its YAML: a scenario is a few kB (the bundled ones < 2 kB); the caps keep a
# hostile file (an alias bomb, a deep nest) from taking memory or the stack.
MAX_SCENARIO_FILE_BYTES = 1 << 20   # 1 MiB
MAX_YAML_DEPTH = 32                 # nesting levels (the schema needs 8)
# Nodes after alias expansion: PyYAML composes ~15k nodes/s, so a refused document costs < 2 s
# (a bundled scenario has ~100 nodes; 2,000 explicit marking points fit).
MAX_YAML_NODES = 20_000
# Geometry: every coordinate within +-this of the base frame's origin (the tip reaches at most
# d1 + l1 + l2 + lend = 0.09 m along z), and every length (margin, clearance, shell) below it.
WORKSPACE_HALF_WIDTH_M = 0.1
MIN_MARGIN_M = 1e-4                 # m: 100x the verifier's 1 um tolerance
# Reference speed: at 10 um/s the bundled paths take ~45 min (within MAX_DURATION_S); above the
# insertion joint's velocity limit (0.05 m/s) the tip cannot follow the reference.
MIN_SPEED_M_S = 1e-5
MAX_SPEED_M_S = 0.05
MAX_TUMORS = 16                     # each is a row of the filter's QP, solved every tick
MAX_MARKING_POINTS = 360            # per removed tumor: `count`, `points` and `unsafe` each
# A marking point closer to a tumor's centre than this fraction of its margin is a placement
# error, not a deliberately unsafe point (the paper's are 1 mm inside a 3 mm margin): the barrier
# gradient (x - P)/||x - P|| is undefined at the centre.
CENTRE_EXCLUSION_FRACTION = 0.1
# A loop of marking points whose RMS distance from its best-fit line is below this encloses
# nothing: all points at one place or on one line (m; 10x the verifier's tolerance).
MIN_LOOP_SPREAD_M = 1e-5
MAX_NAME_LENGTH = 64                # characters of a scenario or tumor name
MAX_DESCRIPTION_LENGTH = 1000       # characters

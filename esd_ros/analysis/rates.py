"""
The velocity loop's convergence rate lambda, measured from a bag: one estimator for every tool.

The paper's Theorem 3 needs the velocity loop to track the safe velocity faster than the CBF
gain: the tip velocity ``x'`` converges to ``xs'`` with rate ``lambda > alpha``. ``esd verify``
judges that precondition and ``esd sweep`` tabulates lambda against alpha; both call
:func:`velocity_loop_rate`, so they report the same lambda for the same bag.

Which definition, and why. Two estimators existed and disagreed on the same full-rate bag
(``esd sim scenario1 --duration 4``): verify 252.5 1/s least squares and 208.0 1/s 5th
percentile; sweep 215.8 1/s minimum and 219.6 1/s median. With ``e_k = x'_k - xs'_k``, one
period of the model-free loop ``u = -kd J^+ e`` gives

    x'_{k+1} - xs'_k = F e_k + c_k,    F ~ exp(-A dt),  A = J M^-1 kd J^+,

where ``c_k`` is the part of the update that does not depend on the error: the change of the
Jacobian along the motion, Coriolis terms, gravity and any disturbance. lambda is the rate of
``F`` alone, the homogeneous error dynamics the theorem's ``|e(t)| <= |e(0)| exp(-lambda t)`` is
about, and the worst case of it: the slowest mode. ``A`` is similar to ``M^-1 kd``, whose
eigenvalues along that run are 149-167, 195-208 and 220-270 1/s: both former estimators read
the fast mode and overstated the rate the theorem needs.

* The former verify estimator fitted ``x'_{k+1} - xs'_k`` against ``e_k`` directly, so ``c``
  entered the ratio (its least-squares fit read 252.5 1/s, faster than any mode).
* The former sweep estimator differenced two consecutive updates, ``b_k = F a_k`` with
  ``a_k = e_k - e_{k-1}`` and ``b_k = (x'_{k+1} - xs'_k) - (x'_k - xs'_{k-1})``, which removes a
  slowly varying ``c``, and took the norm ratio ``|b_k| / |a_k|``, the contraction of ``|e|``
  itself (a projection ``<b, a> / |a|^2`` reads a rotated ``F a`` as faster). That definition is
  kept. Its fixed threshold (``|a| > 1e-6 m/s``) was not: it kept only the large steps of the
  safe velocity, right after which the fast modes dominate ``a``, and dropped the ticks after
  them, where the slow mode is what is left (and every tick of a smooth synthetic loop).

So, per tick with ``k-1``, ``k``, ``k+1`` one plant period apart (a decimated bag has none and
gets no rate, never a rate over ten periods of commands the bag does not hold): the rate
``-ln(|b_k| / |a_k|) / dt``, over the ticks whose ``|a_k|`` is at least LAMBDA_NOISE_FACTOR
times the noise floor, the LAMBDA_NOISE_PERCENTILE of the residual of the least-squares linear
map ``b = F a`` (a matrix: modes of different rates are not noise; smaller changes are dominated
by what the loop does not explain). Reported: the least-squares scalar rate ``-ln(rho) / dt``,
the LAMBDA_LOW_PERCENTILE of the per-tick rates (the conservative value judged against alpha)
and their median. On the bag above: 142.6 1/s (5th percentile, just under the slowest mode's
149 1/s) and 219.6 1/s (median). Only the directions the run excites are measured: the slowest
mode of ``A`` over the whole workspace may be slower.

Realtime bags. Each node stamps its output with its own clock when its timer fires, so /ee_twist
(on the plant's tick grid) and /safe_twist never share a stamp: each /ee_twist sample is paired
with the latest /safe_twist at or before it, no older than the controller's input timeout (an
older one the controller does not track: it brakes). The per-tick rates then stop meaning what
they mean in lockstep: the realtime plant applies a command from the first step after it
arrived, holds it for at most two periods, then coasts, and on a loaded machine a third to a
half of the periods get no new command; a tick where the loop did not act reads a rate of 0 (the
error did not change), one where a held command overshot a negative rate, and the
LAMBDA_LOW_PERCENTILE picks those. Measured on six 2 s runs of ``esd sim scenario1 --mode
realtime`` on the 2-core VM: 5th percentiles -309 to -686 1/s and medians of about 0 over 33-71
informative ticks, least-squares fits 46-223 1/s. So on realtime bags the least-squares rate is
the one judged (``judge_fit``): the error's contraction per period over every tick, the periods
the loop skipped counted as no contraction. It is less conservative than the lockstep judgement
(the fit weighs the fast modes, see above); the percentiles are still reported.

A rate is judged only from at least MIN_INFORMATIVE_TICKS informative ticks: with fewer, the
LAMBDA_LOW_PERCENTILE is one tick's rate, and the report says lambda cannot be measured rather
than compare it with alpha.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import math

import numpy as np

from esd_ros.bags.signals import TimeSeries, latest_at_or_before
from esd_ros.contract.units import NS_PER_S

# Per-tick rates only from ticks whose differenced error is at least this many times the
# LAMBDA_NOISE_PERCENTILE of the fit residual; the judged rate is the LAMBDA_LOW_PERCENTILE.
LAMBDA_NOISE_FACTOR = 10.0
LAMBDA_NOISE_PERCENTILE = 95.0
LAMBDA_LOW_PERCENTILE = 5.0
# A one-tick contraction at or below this means "converged within the tick": the rate saturates
# at -ln(floor)/dt instead of going to infinity.
RHO_FLOOR = 1e-6
# Below this many informative ticks the LAMBDA_LOW_PERCENTILE is the smallest rate, one tick's
# (1 / 0.05 = 20): lambda is then reported as not measurable, not compared with alpha.
MIN_INFORMATIVE_TICKS = round(100.0 / LAMBDA_LOW_PERCENTILE)
# How /ee_twist and /safe_twist samples were paired (TrackingReport.pairing).
PAIRED_BY_EQUAL_STAMPS = 'equal stamps'
PAIRED_BY_LATEST = 'latest /safe_twist at or before each /ee_twist'


@dataclass(frozen=True)
class TrackingReport:
    """The velocity loop's convergence rate lambda (Theorem 3 needs lambda > alpha)."""

    alpha: float                   # 1/s (the largest in force)
    pairs: int                     # ticks k with k-1 and k+1 one period apart, x' and xs'
    lambda_fit: float | None       # 1/s, -ln of the least-squares contraction over all of them
    lambda_low: float | None       # 1/s, LAMBDA_LOW_PERCENTILE of the per-tick rates
    lambda_median: float | None    # 1/s, median of the per-tick rates
    informative_pairs: int         # ticks whose differenced error is well above the noise floor
    noise_floor: float             # m/s, LAMBDA_NOISE_PERCENTILE of the fit residual
    precondition_met: bool | None  # judged > alpha; None when lambda is not measurable
    paired: int = 0                # /ee_twist samples paired with a /safe_twist
    samples: int = 0               # /ee_twist samples
    pairing: str = PAIRED_BY_EQUAL_STAMPS
    max_age: float | None = None   # s, the oldest /safe_twist paired (PAIRED_BY_LATEST)
    judged_by_fit: bool = False    # lambda_fit is judged, not lambda_low (realtime)
    min_informative: int = MIN_INFORMATIVE_TICKS

    @property
    def judged(self) -> float | None:
        """:return: the rate judged against alpha: lambda_low, or lambda_fit (1/s)."""
        if self.judged_by_fit or self.lambda_low is None:
            return self.lambda_fit
        return self.lambda_low

    @property
    def measurable(self) -> bool:
        """:return: whether enough ticks were informative to judge lambda against alpha."""
        return self.informative_pairs >= self.min_informative


def velocity_loop_rate(
    measured: TimeSeries,
    safe: TimeSeries,
    alpha: float,
    period_ns: int,
    *,
    max_age_ns: int | None = None,
    judge_fit: bool = False,
) -> TrackingReport:
    """
    Measure lambda from the recorded tip velocity and safe velocity (see the module docstring).

    :param measured: tip velocity, /ee_twist linear (m/s), unique increasing stamps.
    :param safe: commanded safe velocity, /safe_twist linear (m/s), unique increasing stamps.
    :param alpha: CBF gain the rate is judged against (1/s).
    :param period_ns: the plant period (ns): only ticks one period apart are used.
    :param max_age_ns: None: pair samples of equal stamps (lockstep); else pair each /ee_twist
        with the latest /safe_twist at or before it, at most this much older (ns, realtime).
    :param judge_fit: judge the least-squares rate, not the LAMBDA_LOW_PERCENTILE (realtime).
    :return: the report (no rate when the bag has no three consecutive ticks of both topics).
    """
    empty = TrackingReport(
        alpha, 0, None, None, None, 0, 0.0, None,
        pairing=PAIRED_BY_EQUAL_STAMPS if max_age_ns is None else PAIRED_BY_LATEST,
        max_age=None if max_age_ns is None else max_age_ns / NS_PER_S,
        judged_by_fit=judge_fit,
        samples=len(measured),
    )
    if period_ns <= 0:
        return empty
    if max_age_ns is None:
        common, measured_index, safe_index = np.intersect1d(
            measured.stamps_ns, safe.stamps_ns, assume_unique=True, return_indices=True)
    else:
        latest = latest_at_or_before(measured.stamps_ns, safe.stamps_ns, max_age_ns)
        measured_index = np.flatnonzero(latest >= 0)
        common, safe_index = measured.stamps_ns[measured_index], latest[measured_index]
    empty = replace(empty, paired=int(common.size))
    if common.size < 3:
        return empty
    step = np.diff(common) == period_ns
    middle = np.flatnonzero(step[:-1] & step[1:]) + 1   # k with k-1 and k+1 recorded
    v = measured.values[measured_index]
    vs = safe.values[safe_index]
    # A non-finite sample says nothing about the loop (verify reports it on its own): every
    # triple that touches one is left out, so one NaN cannot poison the fit.
    finite = np.isfinite(v).all(axis=1) & np.isfinite(vs).all(axis=1)
    middle = middle[finite[middle - 1] & finite[middle] & finite[middle + 1]]
    if middle.size == 0:
        return empty
    before = (v[middle] - vs[middle]) - (v[middle - 1] - vs[middle - 1])     # a_k
    after = (v[middle + 1] - vs[middle]) - (v[middle] - vs[middle - 1])      # b_k
    energy = np.einsum('ij,ij->i', before, before)
    total = float(energy.sum())
    if total == 0.0:
        return replace(empty, pairs=int(middle.size))
    period_s = period_ns / NS_PER_S
    rho = float(np.einsum('ij,ij->i', after, before).sum()) / total
    lambda_fit = -math.log(max(rho, RHO_FLOOR)) / period_s
    # What the loop does not explain: the residual of the best linear one-tick map b = F a
    # (a matrix, so that modes of different rates are not counted as noise).
    transposed = np.linalg.lstsq(before, after, rcond=None)[0]
    residual = np.linalg.norm(after - before @ transposed, axis=1)
    noise = float(np.percentile(residual, LAMBDA_NOISE_PERCENTILE))
    size_before = np.sqrt(energy)
    informative = (size_before > 0.0) & (size_before >= LAMBDA_NOISE_FACTOR * noise)
    low = median = None
    if np.any(informative):
        ratios = np.maximum(np.linalg.norm(after[informative], axis=1)
                            / size_before[informative], RHO_FLOOR)
        rates = -np.log(ratios) / period_s
        low = float(np.percentile(rates, LAMBDA_LOW_PERCENTILE))
        median = float(np.median(rates))
    report = replace(
        empty,
        pairs=int(middle.size),
        lambda_fit=lambda_fit,
        lambda_low=low,
        lambda_median=median,
        informative_pairs=int(informative.sum()),
        noise_floor=noise,
    )
    judged = report.judged
    if not report.measurable or judged is None:
        return report
    return replace(report, precondition_met=bool(judged > alpha))


__all__ = [
    'MIN_INFORMATIVE_TICKS',
    'PAIRED_BY_EQUAL_STAMPS',
    'PAIRED_BY_LATEST',
    'TrackingReport',
    'velocity_loop_rate',
]

"""
The paper's Theorem 3 against a recorded run: which of its preconditions the bag establishes.

What the theorem says (the paper, Sec. II, after Molnar et al. 2021). For the robot
``M(q) q'' + C(q, q') q' + g(q) = u`` and a safe set ``S_q = {h_q(q) >= 0}``:

* Assumption 1: ``||dh_q/dq|| <= C_h`` on ``S_q``;
* Assumption 2: the velocity controller is exponentially stable: a Lyapunov function
  ``V(q, e')`` of the joint-velocity tracking error ``e' = q' - q'_d`` with
  ``k1 ||e'|| <= V <= k2 ||e'||`` and ``V' <= -lambda V`` (for any desired velocity ``q'_d``);
* Theorem 3: if the controller tracks a safe velocity ``q'_s`` with
  ``dh_q/dq q'_s >= -alpha h_q``, ``lambda > alpha`` and the initial condition lies in
  ``S_V = {h_V = -V + alpha_e h_q >= 0}``, ``alpha_e = k1 (lambda - alpha) / C_h``, then the
  system is safe with respect to ``S_q``.

Its proof: ``h' = dh/dq (q'_s + e') >= -alpha h - C_h ||e'|| >= -alpha h - (C_h / k1) V``,
and with ``V' <= -lambda V`` this gives ``h_V' >= -alpha h_V``: ``h_V >= 0`` is kept, and with
it ``h >= V / alpha_e >= 0``.

Here ``q = (d1, theta2, theta3)``, ``h_q(q) = h(x(q))`` per barrier, so ``dh_q/dq = grad h^T
J(q)`` and ``C_h = max sigma_max(J) * max |grad h|``; the filter commands ``xs'`` in task space,
``q'_s = J^+ xs'`` and ``e' = J^+ (x' - xs')``. For the model-free law ``u = -kd e'`` the
natural Lyapunov function is the error's kinetic-energy norm ``V = sqrt(e'^T M(q) e')`` (so
``k1 = sqrt(min eig M)``): along the loop ``V V' = -e'^T kd e' - e'^T w`` with
``w = M q''_s + C q'_s + g``, hence ``V' <= -lambda V + |M^-1/2 w|``, ``lambda = min eig
(M^-1 kd)``. The law has no feedforward of ``q''_s``: Assumption 2 holds only while the safe
velocity is constant; in general the loop is only input-to-state stable (ISS) with respect to
the changing safe velocity, and then the theorem's conclusion degrades to the ISSf one: with
``grad h . (x' - xs') >= -delta`` the barrier keeps only ``h >= -delta / alpha``.

What a bag can and cannot say, and what this module reports (:func:`judge_theorem`):

* ``lambda > alpha``: the rate estimated from consecutive plant ticks
  (:mod:`esd_ros.analysis.rates`); "cannot be measured", with the reason, when the bag has too
  few informative ticks (a decimated bag has none). The robot model's range of
  ``eig M(q)^-1 kd`` over the operating box is printed next to it, marked as not measured.
* the ``S_V`` initial-condition test, per barrier at its first enforced sample with both
  velocities: ``V`` from the recorded tip position (inverse kinematics), ``x'`` and ``xs'``;
  ``h`` from the tip; ``k1`` and ``C_h`` from the robot model over the operating box; ``lambda``
  the model's slowest rate for the recorded gains (or the measured one when slower); ``alpha``
  the largest in force. Every constant is printed with its source.
* Assumption 2 is a property of the controller over every state and desired velocity: one bag
  cannot establish it. The bag can refute it: its consequence the proof uses,
  ``grad h . (x' - xs') >= -(C_h / k1) V(t0) exp(-lambda (t - t0))``, is checked on every
  enforced sample with both velocities.
* the ISS gap: per barrier the most negative ``grad h . (x' - xs')`` (m/s: how much faster than
  commanded the tip closed on the boundary), the most negative ``h' + alpha h = grad h . x' +
  alpha h`` (the gap less what the filter's slack absorbed) and, from that deficit ``delta``,
  the ISSf bound ``h >= -delta / alpha`` (m), next to the measured minimum of h.
* the safe-velocity condition ``grad h . xs' >= -alpha h`` (verify's per-sample check).

The conclusion says the theorem guarantees the run's safety only when every precondition holds;
otherwise that safety is measured (``h >= -tolerance`` on the judged samples), not proven.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
import functools
import math
import re

import numpy as np

from esd_ros.analysis.rates import LAMBDA_LOW_PERCENTILE, TrackingReport
from esd_ros.bags.signals import TimeSeries
from esd_ros.contract.topics import EE_POSE, EE_TWIST, SAFE_TWIST
from esd_ros.contract.units import MM_PER_M, MS_PER_S, NS_PER_S, UM_PER_M
from esd_ros.core.barriers import Barrier
from esd_ros.core.bounds import (
    MIN_GAIN,
    OPERATING_BENDING_LIMIT,
    stable_gains,
    velocity_loop_rates,
)
from esd_ros.core.controller import DEFAULT_KD
from esd_ros.core.defaults import DEFAULT_CHECK_TOLERANCE, DEFAULT_RATE_HZ
from esd_ros.core.robot import EndoscopeRobot, UnreachableError

# A precondition's status (the strings are in the JSON report).
HOLDS = 'holds'
FAILS = 'fails'
NOT_MEASURABLE = 'cannot be measured'
NOT_ESTABLISHED = 'not established'
# The model's constants over the operating box, on this grid per bending joint (d1 enters
# neither M nor J); core/bounds.py measures the loop rates on the same grid (extrema within 1 %
# of a doubled grid).
MODEL_GRID_POINTS = 25
# A sample is below Assumption 2's envelope when it is more than this under it (m/s): the
# filter's own check tolerance, far below the um/s lags measured.
ENVELOPE_TOLERANCE = DEFAULT_CHECK_TOLERANCE
# The bag records no robot parameters: every model constant is the default robot's.
MODEL_SOURCE = 'assumed: the robot model (default parameters, not in the bag)'
LYAPUNOV = "V = sqrt(e'^T M(q) e'), e' = J^+(q) (x' - xs')"
# A number in a recorded gain list such as '[0.2, 4.5e-05, 1.2e-05]' or, as older controllers
# wrote it, '[np.float64(0.2), ...]' (the lookbehind skips the 64 of float64).
_NUMBER = re.compile(r'(?<![\w.])[-+]?(?:\d+\.\d*|\.\d+|\d+)(?:[eE][-+]?\d+)?')
GAIN_COUNT = 3

Gains = tuple[float, float, float]


@dataclass(frozen=True)
class TheoremConstant:
    """One constant the S_V test uses, with where its value comes from."""

    name: str
    value: float | None
    unit: str
    source: str


@dataclass(frozen=True)
class RatePrecondition:
    """``lambda > alpha``: the measured rate against the CBF gain."""

    status: str                    # HOLDS, FAILS or NOT_MEASURABLE
    alpha: float                   # 1/s, the largest in force
    measured: float | None         # 1/s, the judged estimate (None: not measurable)
    detail: str                    # how it was judged, or why it cannot be
    model_min: float               # 1/s, slowest eig M(q)^-1 kd over the operating box
    model_max: float               # 1/s, fastest
    gains: tuple[Gains, ...]       # the kd the model rates are for
    gains_source: str


@dataclass(frozen=True)
class InitialCondition:
    """``(q0, e'0) in S_V`` for one barrier, at its first enforced sample with both velocities."""

    constraint: str
    status: str                    # HOLDS, FAILS or NOT_MEASURABLE
    time: float | None             # s since the run's start, the sample tested
    first_enforced_time: float | None  # s
    h: float | None                # m
    lyapunov: float | None         # V(q0, e'0), J^1/2
    bound: float | None            # alpha_e h, J^1/2: in S_V when V <= bound
    h_v: float | None              # -V + alpha_e h, J^1/2
    detail: str


@dataclass(frozen=True)
class TrackingAssumption:
    """Assumption 2 along the run: refuted, or consistent with the samples (never established)."""

    status: str                    # FAILS, NOT_ESTABLISHED or NOT_MEASURABLE
    start_time: float | None       # s, t0: the first sample with both velocities
    lyapunov_start: float | None   # V(t0), J^1/2
    rate: float | None             # 1/s, the lambda of the envelope
    samples: int                   # enforced samples with both velocities, over every barrier
    outside: int                   # of them, below the envelope by more than the tolerance
    first_outside_time: float | None  # s
    worst_excess: float | None     # m/s, min of grad h . e + envelope (< 0: below it)
    detail: str


@dataclass(frozen=True)
class IssGap:
    """
    What the tip did against what the filter commanded, in the direction of ``grad h``.

    ``h' + alpha h = (grad h . xs' + alpha h) + grad h . (x' - xs')``: the filter's slack (>= 0,
    its promise) plus the gap. Where the sum is below zero the gap ate the slack, and with
    ``h' >= -alpha h - delta`` (``delta`` the largest such deficit) h stays above
    ``-delta / alpha`` (the ISSf bound, on the samples: between them nothing is recorded).
    """

    constraint: str
    samples: int                   # enforced samples with both velocities
    worst: float | None            # m/s, min grad h . (x' - xs') (< 0: closing faster)
    worst_time: float | None       # s
    h_at_worst: float | None       # m
    net_worst: float | None        # m/s, min of grad h . x' + alpha h (the tip's CBF condition)
    net_worst_time: float | None   # s
    issf_bound: float | None       # m, -max(0, -net_worst) / min alpha: the lowest h it keeps
    min_h: float | None            # m, measured over every enforced tip sample


@dataclass(frozen=True)
class SafeVelocityCondition:
    """``grad h . xs' >= -alpha h`` on the recorded samples (what the filter promised)."""

    status: str                    # HOLDS, FAILS or NOT_MEASURABLE
    samples: int
    violations: int
    detail: str


@dataclass(frozen=True)
class TheoremReport:
    """Theorem 3's preconditions on one bag, and what follows from them."""

    rate: RatePrecondition
    constants: tuple[TheoremConstant, ...]
    alpha_e: float | None          # J^1/2 per m, k1 (lambda - alpha) / C_h
    initial_condition: str         # the status over every barrier
    initial_conditions: tuple[InitialCondition, ...]
    assumption2: TrackingAssumption
    iss_gaps: tuple[IssGap, ...]
    safe_velocity: SafeVelocityCondition
    established: bool              # every precondition holds: the theorem applies
    conclusion: str


@dataclass(frozen=True)
class ModelBounds:
    """The robot model's constants over the operating box."""

    k1: float                      # sqrt(min eig M(q)): k1 |e'| <= V
    jacobian_norm: float           # max sigma_max(J(q))


@dataclass(frozen=True)
class VelocityPairs:
    """The tip samples that have both velocities, and the tracking error there."""

    tip_index: np.ndarray          # (K,) into the tip samples
    errors: np.ndarray             # (K, 3) x' - xs' (m/s)
    velocities: np.ndarray         # (K, 3) x' (m/s)


@functools.lru_cache(maxsize=4)
def model_bounds(grid_points: int = MODEL_GRID_POINTS) -> ModelBounds:
    """
    Bound the robot model's inertia and Jacobian over the operating box.

    :param grid_points: grid points per bending joint, over +-OPERATING_BENDING_LIMIT.
    :return: ``k1`` of ``V = sqrt(e'^T M e')`` and the largest singular value of ``J``.
    """
    robot = EndoscopeRobot()
    angles = np.linspace(-OPERATING_BENDING_LIMIT, OPERATING_BENDING_LIMIT, grid_points)
    grid = [(0.0, float(theta2), float(theta3)) for theta2 in angles for theta3 in angles]
    # One batched decomposition per quantity: a few ms for the whole grid.
    inertia = np.linalg.eigvalsh(np.array([robot.mass_matrix(q) for q in grid]))
    stretch = np.linalg.svd(np.array([robot.jacobian(q) for q in grid]), compute_uv=False)
    return ModelBounds(math.sqrt(float(inertia[:, 0].min())), float(stretch[:, 0].max()))


def parse_gains(text: str) -> Gains | None:
    """
    Read a velocity controller's gains as it reports them in /diagnostics or a parameter event.

    :param text: e.g. ``'[0.2, 4.5e-05, 1.2e-05]'`` or ``'[np.float64(0.2), ...]'``.
    :return: the three gains, None unless the text holds exactly three finite numbers of at
        least MIN_GAIN (what a controller accepts and the loop rates are defined for).
    """
    numbers = [float(item) for item in _NUMBER.findall(text)]
    if len(numbers) != GAIN_COUNT or not all(math.isfinite(n) and n >= MIN_GAIN
                                             for n in numbers):
        return None
    return numbers[0], numbers[1], numbers[2]


def velocity_pairs(
    tip_ns: np.ndarray, measured: TimeSeries, safe: TimeSeries, max_age_ns: int | None = None
) -> VelocityPairs:
    """
    Find the tip samples with a recorded tip velocity and safe velocity.

    :param tip_ns: (N,) tip sample stamps (ns), increasing.
    :param measured: /ee_twist linear (m/s), unique increasing stamps (the plant's, as the tip).
    :param safe: /safe_twist linear (m/s), unique increasing stamps.
    :param max_age_ns: None: the /safe_twist of the same stamp (lockstep); else the latest at
        or before, at most this much older (realtime).
    :return: the samples (finite errors only), ``x' - xs'`` and ``x'`` there.
    """
    has_measured, tip_velocity = measured.at(tip_ns)
    if max_age_ns is None:
        has_safe, safe_velocity = safe.at(tip_ns)
    else:
        has_safe, safe_velocity = safe.latest(tip_ns, max_age_ns)
    both = has_measured & has_safe
    velocities = tip_velocity[both[has_measured]]
    errors = velocities - safe_velocity[both[has_safe]]
    index = np.flatnonzero(both)
    finite = np.isfinite(errors).all(axis=1)
    return VelocityPairs(index[finite], errors[finite], velocities[finite])


def tracking_lyapunov(robot: EndoscopeRobot, position: np.ndarray, error: np.ndarray
                      ) -> float | None:
    """
    Evaluate ``V = sqrt(e'^T M(q) e')`` at a tip position and a tip-velocity error.

    :param robot: the model (inverse kinematics, Jacobian, inertia).
    :param position: tip position (3,), m.
    :param error: ``x' - xs'`` (3,), m/s.
    :return: V (J^1/2), None when the position has no joint solution.
    """
    try:
        q = robot.inverse_kinematics(position)
    except UnreachableError:
        return None
    joint_error = np.linalg.pinv(robot.jacobian(q)) @ np.asarray(error, dtype=float)
    return math.sqrt(max(float(joint_error @ robot.mass_matrix(q) @ joint_error), 0.0))


def rate_precondition(
    tracking: TrackingReport | None,
    alpha: float,
    gains: Sequence[Gains],
    gains_source: str,
    *,
    measured: TimeSeries | None = None,
    period_ns: int = 0,
) -> RatePrecondition:
    """
    Judge ``lambda > alpha`` from the bag's rate estimate (never from too few ticks).

    :param tracking: the estimate (None: the bag has no /ee_twist or no /safe_twist).
    :param alpha: the largest CBF gain in force (1/s).
    :param gains: the controller gains the model rates are for (at least one).
    :param gains_source: where they come from.
    :param measured: /ee_twist, to say how often it was recorded when no ticks are consecutive.
    :param period_ns: the plant period (ns).
    :return: the precondition.
    """
    rates = [velocity_loop_rates(kd) for kd in gains]
    model_min = min(rate.minimum for rate in rates)
    model_max = max(rate.maximum for rate in rates)
    judged = None if tracking is None else tracking.judged
    status = NOT_MEASURABLE
    if tracking is None:
        detail = f'no {EE_TWIST} or no {SAFE_TWIST} in the bag'
    elif tracking.pairs == 0:
        detail = (f'no three consecutive plant ticks with both {EE_TWIST} and {SAFE_TWIST}'
                  + _recording_step(measured, period_ns))
    elif tracking.lambda_fit is None:
        detail = 'no tracking error in the bag'
    elif not tracking.measurable or tracking.precondition_met is None or judged is None:
        detail = (f'{tracking.informative_pairs} informative ticks of {tracking.pairs} (at least '
                  f'{tracking.min_informative} needed)')
    else:
        how = ('least-squares fit' if tracking.judged_by_fit or tracking.lambda_low is None
               else f'p{LAMBDA_LOW_PERCENTILE:g} of {tracking.informative_pairs} ticks')
        status = HOLDS if tracking.precondition_met else FAILS
        relation = '>' if tracking.precondition_met else '<='
        detail = f'measured {judged:.1f} 1/s ({how}) {relation} alpha {alpha:g} 1/s'
    return RatePrecondition(
        status=status,
        alpha=alpha,
        measured=judged if status != NOT_MEASURABLE else None,
        detail=detail,
        model_min=model_min,
        model_max=model_max,
        gains=tuple(gains),
        gains_source=gains_source,
    )


def _recording_step(measured: TimeSeries | None, period_ns: int) -> str:
    """:return: e.g. ' (/ee_twist is recorded every 10 plant periods)', or ''."""
    if measured is None or len(measured) < 2 or period_ns <= 0:
        return ''
    step = float(np.median(np.diff(measured.stamps_ns))) / period_ns
    return f' ({EE_TWIST} is recorded every {step:g} plant periods)' if step > 1.0 else ''


def safe_velocity_condition(
    checked: Sequence[tuple[int, int]] | None, reason: str = ''
) -> SafeVelocityCondition:
    """
    Summarise the filter's promise ``grad h . xs' >= -alpha h`` over the barriers.

    :param checked: per barrier (samples checked, violations); None when it was not checked.
    :param reason: why it was not checked.
    :return: the condition.
    """
    if checked is None:
        return SafeVelocityCondition(NOT_MEASURABLE, 0, 0, reason)
    samples = sum(count for count, _ in checked)
    violations = sum(bad for _, bad in checked)
    if samples == 0:
        return SafeVelocityCondition(NOT_MEASURABLE, 0, 0,
                                     reason or f'no {SAFE_TWIST} at an enforced sample')
    status = FAILS if violations else HOLDS
    return SafeVelocityCondition(status, samples, violations,
                                 f'{violations} violations on {samples} samples (measured)')


def conclude(
    preconditions: Sequence[tuple[str, str]],
    judged: int,
    violations: int,
    min_h: float | None,
    tolerance: float,
) -> tuple[bool, str]:
    """
    Say what follows for the run: a guarantee only when every precondition holds.

    :param preconditions: (name, status) of each precondition.
    :param judged: tip samples judged.
    :param violations: of them, below ``-tolerance`` on an enforced barrier.
    :param min_h: the lowest enforced h measured (m), None when none was enforced.
    :param tolerance: the violation threshold (m).
    :return: whether the theorem applies, and the one-line conclusion.
    """
    lowest = 'n/a' if min_h is None else f'{min_h * UM_PER_M:.4g} um'
    measured = (f'min h {lowest}, {violations} of {judged} samples below -{tolerance:g} m')
    groups = [(status, [name for name, value in preconditions if value == status])
              for status in (FAILS, NOT_MEASURABLE, NOT_ESTABLISHED)]
    open_items = '; '.join(f'{status}: {", ".join(names)}' for status, names in groups if names)
    if not open_items and preconditions:
        return True, (f'every precondition of Theorem 3 holds on this run: it guarantees '
                      f'h >= 0 for the model and constants above (measured: {measured})')
    return False, (f'Theorem 3 does not establish this run ({open_items or "no precondition"}):'
                   f' safety here is measured, not proven: {measured}')


def judge_theorem(
    barriers: Sequence[Barrier],
    tip_ns: np.ndarray,
    start_ns: int,
    positions: np.ndarray,
    values: np.ndarray,
    enforced: np.ndarray,
    *,
    measured: TimeSeries | None,
    safe: TimeSeries | None,
    alpha: float,
    alpha_source: str,
    tracking: TrackingReport | None,
    period_ns: int,
    alphas: np.ndarray | None = None,
    gains: Sequence[Gains] = (),
    gains_source: str = '',
    safe_velocity: SafeVelocityCondition | None = None,
    tolerance: float,
    max_age_ns: int | None = None,
    robot: EndoscopeRobot | None = None,
) -> TheoremReport:
    """
    Judge Theorem 3's preconditions on a recorded run (see the module docstring).

    :param barriers: the safe set's barriers, the columns of ``values`` and ``enforced``.
    :param tip_ns: (N,) the judged /ee_pose stamps (ns), increasing.
    :param start_ns: the run's start (ns).
    :param positions: (N, 3) the tip there (m).
    :param values: (N, B) h of each barrier there (m).
    :param enforced: (N, B) whether each barrier is enforced there.
    :param measured: /ee_twist linear (m/s), None when not recorded.
    :param safe: /safe_twist linear (m/s), None when not recorded.
    :param alpha: the largest CBF gain in force (1/s).
    :param alpha_source: where it comes from.
    :param tracking: the bag's lambda estimate (None: no velocities).
    :param period_ns: the plant period (ns).
    :param alphas: (N,) the gain in force at each sample (1/s; None: ``alpha`` throughout).
    :param gains: the controller gains the bag records (empty: the default is assumed).
    :param gains_source: where they come from.
    :param safe_velocity: the filter's promise on the samples (None: not checked).
    :param tolerance: the violation threshold (m).
    :param max_age_ns: pair each /ee_twist with the latest /safe_twist at most this much older
        (realtime); None: by equal stamps.
    :param robot: the model (default: the default robot).
    :return: the report.
    """
    robot = robot or EndoscopeRobot()
    if not gains:
        rate_hz = NS_PER_S / period_ns if period_ns > 0 else DEFAULT_RATE_HZ
        gains = (stable_gains(DEFAULT_KD, rate_hz),)
        gains_source = (f'assumed: the controller default at {rate_hz:g} Hz (no kd in the '
                        'bag)')
    rate = rate_precondition(tracking, alpha, gains, gains_source, measured=measured,
                             period_ns=period_ns)
    bounds = model_bounds()
    times = (np.asarray(tip_ns, dtype=np.int64) - start_ns) / NS_PER_S
    gradient_norm = _gradient_norm(barriers, positions, enforced)
    c_h = bounds.jacobian_norm * gradient_norm
    rate_used, rate_source = rate.model_min, (
        f'{MODEL_SOURCE}, slowest eig M(q)^-1 kd over the operating box, kd {rate.gains_source}')
    if rate.measured is not None and rate.measured < rate_used:
        rate_used, rate_source = rate.measured, 'measured from the bag (slower than the model)'
    alpha_e = bounds.k1 * (rate_used - alpha) / c_h if c_h > 0.0 else None
    constants = (
        TheoremConstant('alpha', alpha, '1/s', alpha_source),
        TheoremConstant('lambda', rate_used, '1/s', rate_source),
        TheoremConstant('k1', bounds.k1, "J^1/2 per unit |e'|",
                        f'{MODEL_SOURCE}, sqrt of min eig M(q) over the operating box'),
        TheoremConstant('C_h', c_h, 'm per joint unit',
                        f'{MODEL_SOURCE}, max sigma(J) {bounds.jacobian_norm:.6g} over the '
                        f'operating box, x max |grad h| {gradient_norm:.6g} on the samples'),
    )
    pairs = (velocity_pairs(tip_ns, measured, safe, max_age_ns)
             if measured is not None and safe is not None else None)
    initial = tuple(
        _initial_condition(robot, barrier.label, column, pairs, times, positions, values,
                           enforced, alpha_e)
        for column, barrier in enumerate(barriers) if np.any(enforced[:, column]))
    statuses = {item.status for item in initial}
    initial_status = (FAILS if FAILS in statuses else NOT_MEASURABLE
                      if NOT_MEASURABLE in statuses or not initial else HOLDS)
    in_force = np.full(len(times), alpha) if alphas is None else np.asarray(alphas, float)
    gaps = tuple(_iss_gap(barrier, column, pairs, times, positions, values, enforced, in_force)
                 for column, barrier in enumerate(barriers))
    assumption = _tracking_assumption(robot, barriers, pairs, times, positions, enforced,
                                      rate_used, c_h, bounds.k1)
    condition = safe_velocity or safe_velocity_condition(None, 'not checked')
    enforced_values = values[enforced]
    min_h = float(enforced_values.min()) if enforced_values.size else None
    violations = int(np.sum(np.any(enforced & (values < -tolerance), axis=1)))
    established, conclusion = conclude(
        (('lambda > alpha', rate.status), ('S_V initial condition', initial_status),
         ('Assumption 2', assumption.status), ('safe velocity condition', condition.status)),
        len(tip_ns), violations, min_h, tolerance)
    return TheoremReport(
        rate=rate,
        constants=constants,
        alpha_e=alpha_e,
        initial_condition=initial_status,
        initial_conditions=initial,
        assumption2=assumption,
        iss_gaps=gaps,
        safe_velocity=condition,
        established=established,
        conclusion=conclusion,
    )


def _gradient_norm(barriers: Sequence[Barrier], positions: np.ndarray,
                   enforced: np.ndarray) -> float:
    """:return: the largest |grad h| over the enforced samples (1 for distance barriers)."""
    largest = 0.0
    for column, barrier in enumerate(barriers):
        mask = enforced[:, column]
        if np.any(mask):
            norms = np.linalg.norm(barrier.gradients(positions[mask]), axis=1)
            largest = max(largest, float(np.max(norms)))
    return largest


def _initial_condition(
    robot: EndoscopeRobot,
    label: str,
    column: int,
    pairs: VelocityPairs | None,
    times: np.ndarray,
    positions: np.ndarray,
    values: np.ndarray,
    enforced: np.ndarray,
    alpha_e: float | None,
) -> InitialCondition:
    """Test ``(q0, e'0) in S_V`` at a barrier's first enforced sample with both velocities."""
    first = int(np.argmax(enforced[:, column]))
    first_time = float(times[first])
    empty = InitialCondition(label, NOT_MEASURABLE, None, first_time, None, None, None, None,
                             f'no {EE_TWIST} and {SAFE_TWIST} at or after its first enforced '
                             'sample')
    if pairs is None:
        return empty
    candidates = np.flatnonzero((pairs.tip_index >= first)
                                & enforced[pairs.tip_index, column])
    if candidates.size == 0:
        return empty
    pair = int(candidates[0])
    index = int(pairs.tip_index[pair])
    h = float(values[index, column])
    lyapunov = tracking_lyapunov(robot, positions[index], pairs.errors[pair])
    time = float(times[index])
    late = ('' if index == first else
            f'; tested {(time - first_time) * MS_PER_S:g} ms after it was first enforced, at the '
            'first sample with both velocities')
    if lyapunov is None:
        return InitialCondition(label, NOT_MEASURABLE, time, first_time, h, None, None, None,
                                f'the tip at t = {time:.3f} s has no joint solution' + late)
    if alpha_e is None or alpha_e <= 0.0:
        return InitialCondition(label, FAILS, time, first_time, h, lyapunov, None, None,
                                'alpha_e <= 0: lambda is not above alpha' + late)
    bound = alpha_e * h
    h_v = bound - lyapunov
    status = HOLDS if h_v >= 0.0 else FAILS
    return InitialCondition(label, status, time, first_time, h, lyapunov, bound, h_v,
                            f'V {"<=" if h_v >= 0.0 else ">"} alpha_e h' + late)


def _barrier_errors(
    barrier: Barrier, column: int, pairs: VelocityPairs, positions: np.ndarray,
    enforced: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Project the tracking error on a barrier's gradient where it is enforced.

    :return: the mask of the pairs used, grad h at them (K, 3) and grad h . (x' - xs') (m/s).
    """
    mask = enforced[pairs.tip_index, column]
    if not np.any(mask):
        return mask, np.zeros((0, 3)), np.zeros(0)
    gradient = barrier.gradients(positions[pairs.tip_index[mask]])
    return mask, gradient, np.einsum('ij,ij->i', gradient, pairs.errors[mask])


def _iss_gap(
    barrier: Barrier,
    column: int,
    pairs: VelocityPairs | None,
    times: np.ndarray,
    positions: np.ndarray,
    values: np.ndarray,
    enforced: np.ndarray,
    alphas: np.ndarray,
) -> IssGap:
    """Measure the most negative ``grad h . (x' - xs')`` of a barrier and its ISSf bound."""
    column_values = values[enforced[:, column], column]
    min_h = float(column_values.min()) if column_values.size else None
    empty = IssGap(barrier.label, 0, None, None, None, None, None, None, min_h)
    if pairs is None:
        return empty
    mask, gradient, gap = _barrier_errors(barrier, column, pairs, positions, enforced)
    if not gap.size:
        return empty
    index = pairs.tip_index[mask]
    net = (np.einsum('ij,ij->i', gradient, pairs.velocities[mask])
           + alphas[index] * values[index, column])
    worst, net_worst = int(np.argmin(gap)), int(np.argmin(net))
    deficit = max(0.0, -float(net[net_worst]))
    slowest = float(alphas[index].min())
    return IssGap(
        constraint=barrier.label,
        samples=int(gap.size),
        worst=float(gap[worst]),
        worst_time=float(times[index[worst]]),
        h_at_worst=float(values[index[worst], column]),
        net_worst=float(net[net_worst]),
        net_worst_time=float(times[index[net_worst]]),
        issf_bound=(-deficit / slowest if deficit > 0.0 else 0.0) if slowest > 0.0 else None,
        min_h=min_h,
    )


def _tracking_assumption(
    robot: EndoscopeRobot,
    barriers: Sequence[Barrier],
    pairs: VelocityPairs | None,
    times: np.ndarray,
    positions: np.ndarray,
    enforced: np.ndarray,
    rate: float,
    c_h: float,
    k1: float,
) -> TrackingAssumption:
    """Check Assumption 2's consequence ``grad h . e >= -(C_h/k1) V(t0) e^(-lambda (t-t0))``."""
    empty = TrackingAssumption(NOT_MEASURABLE, None, None, rate, 0, 0, None, None,
                               f'no tip sample with both {EE_TWIST} and {SAFE_TWIST}')
    if pairs is None or not pairs.tip_index.size:
        return empty
    start = int(pairs.tip_index[0])
    start_time = float(times[start])
    lyapunov = tracking_lyapunov(robot, positions[start], pairs.errors[0])
    if lyapunov is None or k1 <= 0.0:
        return TrackingAssumption(NOT_MEASURABLE, start_time, None, rate, 0, 0, None, None,
                                  f'the tip at t = {start_time:.3f} s ({EE_POSE}) has no joint '
                                  'solution')
    samples = outside = 0
    first_outside: float | None = None
    worst_excess: float | None = None
    for column, barrier in enumerate(barriers):
        mask, _, gap = _barrier_errors(barrier, column, pairs, positions, enforced)
        if not gap.size:
            continue
        index = pairs.tip_index[mask]
        envelope = c_h / k1 * lyapunov * np.exp(-rate * (times[index] - start_time))
        excess = gap + envelope
        below = excess < -ENVELOPE_TOLERANCE
        samples += int(gap.size)
        outside += int(below.sum())
        if np.any(below):
            when = float(times[index][below][0])
            first_outside = when if first_outside is None else min(first_outside, when)
        lowest = float(excess.min())
        worst_excess = lowest if worst_excess is None else min(worst_excess, lowest)
    if samples == 0:
        return replace(empty, start_time=start_time, lyapunov_start=lyapunov,
                       detail='no enforced sample with both velocities')
    if outside:
        depth = -(worst_excess or 0.0) * UM_PER_M
        detail = (f'refuted on this run: below the envelope on {outside} of {samples} samples '
                  f'from t = {first_outside:.3f} s (by up to {depth:.3g} um/s): the damping law '
                  "u = -kd J^+ (x' - xs') has no feedforward of the changing safe velocity, so "
                  'it is only ISS with respect to it')
        status = FAILS
    else:
        detail = (f'within the envelope on all {samples} samples; a bag shows one trajectory, '
                  'the assumption is about every state and desired velocity')
        status = NOT_ESTABLISHED
    return TrackingAssumption(status, start_time, lyapunov, rate, samples, outside,
                              first_outside, worst_excess, detail)


# --- Text ---------------------------------------------------------------------------------------


def _number(value: float | None, spec: str = '.3g', scale: float = 1.0) -> str:
    return 'n/a' if value is None or not math.isfinite(value) else f'{value * scale:{spec}}'


def _gains(gains: Sequence[Gains]) -> str:
    return ', '.join('[' + ', '.join(f'{gain:g}' for gain in kd) + ']' for kd in gains)


def format_theorem(report: TheoremReport) -> list[str]:
    """
    Format the Theorem 3 section of the text report.

    :param report: the section.
    :return: its lines, the conclusion last.
    """
    rate = report.rate
    lines = [
        "Theorem 3 (model-free CBF: safe if lambda > alpha, (q0, e'0) in S_V and Assumption 2; "
        'judged from this bag):',
        f'  lambda > alpha: {rate.status}: {rate.detail}; robot model, not measured: '
        f'eig M(q)^-1 kd {rate.model_min:.1f}-{rate.model_max:.1f} 1/s over the operating box '
        f'(kd {_gains(rate.gains)}, {rate.gains_source})',
        f'  S_V initial condition h_V = alpha_e h - V >= 0, {LYAPUNOV} and h measured from the '
        f'recorded {EE_POSE}, {EE_TWIST} and {SAFE_TWIST}, alpha_e = k1 (lambda - alpha) / C_h = '
        f'{_number(report.alpha_e, ".4g")} J^1/2/m: {report.initial_condition}',
    ]
    lines.extend(f'    constant {c.name} {_number(c.value, ".6g")} {c.unit}: {c.source}'
                 for c in report.constants)
    for item in report.initial_conditions:
        lines.append(
            f'    {item.constraint} at t = {_number(item.time, ".3f")} s: h '
            f'{_number(item.h, ".4f", MM_PER_M)} mm, V {_number(item.lyapunov)} J^1/2, alpha_e h '
            f'{_number(item.bound)} J^1/2: {item.status} ({item.detail})')
    assumption = report.assumption2
    lines.append(
        "  Assumption 2 (V' <= -lambda V for every state and desired velocity: a bag can refute "
        'it, never establish it; checked: its consequence grad h . '
        "(x' - xs') >= -(C_h/k1) V(t0) exp(-lambda (t - t0)), V(t0) "
        f'{_number(assumption.lyapunov_start)} J^1/2 at t0 = '
        f'{_number(assumption.start_time, ".3f")} s): {assumption.status}: {assumption.detail}')
    lines.append("  ISS gap, on the enforced samples with both velocities: min grad h . "
                 "(x' - xs') (what the tip did against what the filter commanded) and min "
                 "h' + alpha h = grad h . x' + alpha h (the gap plus the slack the filter left), "
                 'whose deficit delta gives the ISSf bound h >= -delta/alpha:')
    for gap in report.iss_gaps:
        if gap.worst is None:
            lines.append(f'    {gap.constraint}: no enforced sample with both velocities')
            continue
        lines.append(
            f'    {gap.constraint}: gap {gap.worst * UM_PER_M:.4g} um/s at t = '
            f'{gap.worst_time:.3f} s (h {_number(gap.h_at_worst, ".4f", MM_PER_M)} mm); '
            f"h' + alpha h {_number(gap.net_worst, '.4g', UM_PER_M)} um/s at t = "
            f'{_number(gap.net_worst_time, ".3f")} s; ISSf keeps h >= '
            f'{_number(gap.issf_bound, ".4g", UM_PER_M)} um; measured min h '
            f'{_number(gap.min_h, ".4g", UM_PER_M)} um ({gap.samples} samples)')
    condition = report.safe_velocity
    lines.append(f"  safe velocity grad h . xs' >= -alpha h: {condition.status}: "
                 f'{condition.detail}')
    lines.append(f'  conclusion: {report.conclusion}')
    return lines


__all__ = [
    'FAILS',
    'HOLDS',
    'NOT_ESTABLISHED',
    'NOT_MEASURABLE',
    'InitialCondition',
    'IssGap',
    'ModelBounds',
    'RatePrecondition',
    'SafeVelocityCondition',
    'TheoremConstant',
    'TheoremReport',
    'TrackingAssumption',
    'VelocityPairs',
    'conclude',
    'format_theorem',
    'judge_theorem',
    'model_bounds',
    'parse_gains',
    'rate_precondition',
    'safe_velocity_condition',
    'tracking_lyapunov',
    'velocity_pairs',
]

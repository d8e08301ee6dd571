"""
Offline verification of a recorded run, from the bag alone.

What is judged, and from which topics (only /scenario and /ee_pose are required; every other
topic is used when it is there, and its section is empty, with a warning, when it is not):

* **safety** (/ee_pose): per constraint the minimum of ``h`` over the samples where it is
  enforced (tumor margins always, a depth shell from the first sample inside it), when, and how
  many samples are below ``-tolerance``. This alone decides the verdict and the exit status.
* **CBF condition** (/ee_pose): ``h' >= -alpha h`` along the recorded trajectory, checked on each
  interval between consecutive samples in its integral form (see :func:`cbf_condition`), and the
  filter's own promise ``grad h(x_k) . xs'_k >= -alpha h(x_k)`` per sample (/safe_twist).
* **velocity loop** (/ee_twist, /safe_twist): the convergence rate ``lambda`` of the tracking
  error ``x' - xs'`` estimated from the data, model-free, and whether ``lambda > alpha`` (the
  precondition of the paper's Theorem 3). See :func:`tracking_rate`.
* **the cut** (/ee_pose, /reference_path): degrees swept around each removed tumor, clearance to
  its margin, deviation from the reference path during its loop.
* **conservatism** (/safe_twist, /desired_twist, /reference): how often the filter changed the
  desired velocity and how far the tip then was from the reference.
* **completeness** (every topic): messages per topic, stamps monotonic, gaps against the plant
  rate, and whether the bag is truncated (then what was read is judged).

Physics uses header stamps, never record times.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
import math
from pathlib import Path
from typing import Any

import numpy as np

from esd_ros.bag_reader import (
    BagContents,
    BagReader,
    BagReadError,
    Keep,
    TopicInfo,
    TopicRecords,
    first_string,
    leading_stamps_ns,
    stamped_vectors,
)
from esd_ros.exit_codes import EXIT_SAFE, EXIT_UNSAFE
from esd_ros.model.defaults import DEFAULT_ALPHA, DEFAULT_CHECK_TOLERANCE
from esd_ros.model.disturbance import NOMINAL_SPEC
from esd_ros.model.planner import CutPlanner, circle_basis, marking_plane_normal
from esd_ros.model.safe_set import ConstraintKind, SafeSet, activation_mask_over_time
from esd_ros.model.scenario import Scenario, ScenarioError, parse_scenario
from esd_ros.topics import (
    DESIRED_TWIST,
    DIAGNOSTICS,
    EE_POSE,
    EE_TWIST,
    REFERENCE,
    REFERENCE_PATH,
    SAFE_TWIST,
    SCENARIO,
)

SAFETY_TOLERANCE_M = 1e-6  # a sample with h < -1e-6 m is a violation
NS_PER_S = 1e9
# "Filter active" is not on a topic: a tick is active when the safe velocity differs from the
# desired one of the same stamp by more than this (m/s). NOMINAL ticks return the desired
# velocity bit for bit, so any correction the QP makes is far above it.
FILTER_ACTIVE_TOLERANCE = 1e-9
# The filter certifies grad h . xs' >= -alpha h to this (m/s) before publishing.
COMMAND_CHECK_TOLERANCE = DEFAULT_CHECK_TOLERANCE
# CBF condition on the trajectory (see cbf_condition): tolerance = factor * alpha dt^2 / 12 *
# max|h''| (the trapezoid rule's error bound, doubled because max|h''| comes from second
# differences, which average h'' over two intervals) + a floating-point floor (m/s).
CBF_TOLERANCE_FACTOR = 2.0
CBF_TOLERANCE_FLOOR = 1e-12
# A tick interval is a gap when it is longer than this many plant periods.
GAP_FACTOR = 1.5
# A topic runs at the plant rate when its median period is within this fraction of the plant's.
PLANT_RATE_MATCH = 0.1
# Velocity-loop rate: per-tick rates only from ticks whose tracking error is at least this many
# times the 95th percentile of the one-tick fit residual (elsewhere the ratio is noise), and the
# conservative rate is this percentile of them.
LAMBDA_NOISE_FACTOR = 10.0
LAMBDA_NOISE_PERCENTILE = 95.0
LAMBDA_LOW_PERCENTILE = 5.0
# A one-tick error ratio at or below this means "converged within the tick": the rate saturates
# at -ln(floor)/dt instead of going to infinity.
RHO_FLOOR = 1e-6
# Points x segments evaluated at once when measuring the distance to the reference path.
_DISTANCE_BLOCK = 1_000_000
POSE_TYPE = 'geometry_msgs/msg/PoseStamped'
TWIST_TYPE = 'geometry_msgs/msg/TwistStamped'
POINT_TYPE = 'geometry_msgs/msg/PointStamped'
PATH_TYPE = 'nav_msgs/msg/Path'
DIAGNOSTICS_TYPE = 'diagnostic_msgs/msg/DiagnosticArray'
# Topics verification decodes whole; the others are only counted (and their stamps read).
DECODED_TOPICS = (
    SCENARIO, EE_POSE, EE_TWIST, SAFE_TWIST, DESIRED_TWIST, REFERENCE, REFERENCE_PATH,
    DIAGNOSTICS,  # ~1 message per node per second: the plant's reports name its disturbance
)
PLANT_STATUS_NAME = 'esd_ros/endoscope_plant'
DISTURBANCE_KEY = 'disturbance'
DISTURBANCE_BOUND_KEY = 'disturbance_torque_bound'


# --- Report -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CbfConditionReport:
    """``h' >= -alpha h`` on the recorded trajectory, interval by interval."""

    intervals: int                 # consecutive enforced sample pairs checked
    tolerance: float               # m/s, discretisation tolerance at the median sample period
    max_h_second_derivative: float  # m/s^2, from second differences (sets the tolerance)
    violations: int                # intervals with residual < -tolerance
    worst_residual: float | None   # m/s, min of (h1 - h0)/dt + alpha (h0 + h1)/2
    worst_time: float | None       # s, start of that interval


@dataclass(frozen=True)
class CommandConditionReport:
    """``grad h(x_k) . xs'_k >= -alpha h(x_k)``: what the filter promised at each sample."""

    samples: int
    tolerance: float               # m/s
    violations: int
    worst_residual: float | None   # m/s, min of grad h . xs' + alpha h
    worst_time: float | None       # s


@dataclass(frozen=True)
class ConstraintReport:
    label: str
    enforced_samples: int
    min_value: float | None        # m, over the enforced samples (None if never enforced)
    min_time: float | None         # s since the first sample
    violations: int                # enforced samples with h < -tolerance
    kind: str = ConstraintKind.TUMOR.value
    first_enforced_time: float | None = None  # s: 0 for tumors, entry into a depth shell
    cbf_condition: CbfConditionReport | None = None
    command_condition: CommandConditionReport | None = None


@dataclass(frozen=True)
class CutReport:
    tumor: str
    swept_degrees: float           # angle range covered around the tumor during its loop
    median_clearance: float        # m, median h of the tumor's margin during its loop
    max_clearance: float           # m
    samples: int
    median_path_deviation: float | None = None   # m, distance to the reference path
    max_path_deviation: float | None = None      # m
    path_source: str | None = None               # '/reference_path' or 'scenario'


@dataclass(frozen=True)
class TrackingReport:
    """The velocity loop's convergence rate lambda (Theorem 3 needs lambda > alpha)."""

    alpha: float                   # 1/s
    pairs: int                     # tick pairs (k, k+1) with x'_k, x'_{k+1} and xs'_k
    lambda_fit: float | None       # 1/s, least squares over all pairs
    lambda_low: float | None       # 1/s, LAMBDA_LOW_PERCENTILE of the per-tick rates
    lambda_median: float | None    # 1/s, median of the per-tick rates
    informative_pairs: int         # pairs whose error is well above the noise floor
    noise_floor: float             # m/s, LAMBDA_NOISE_PERCENTILE of the fit residual
    precondition_met: bool | None  # lambda_low (lambda_fit without informative pairs) > alpha


@dataclass(frozen=True)
class ConservatismReport:
    ticks: int                     # samples with /safe_twist and /desired_twist
    active_ticks: int              # ||xs' - xd'|| > tolerance
    active_fraction: float
    active_time: float             # s
    tolerance: float               # m/s
    integrated_deviation: float | None   # m s, integral of ||x - p_ref|| over the active ticks
    mean_active_deviation: float | None  # m, that integral / active time
    reference_source: str | None   # '/reference' or 'scenario'


@dataclass(frozen=True)
class TopicCompleteness:
    topic: str
    type_name: str
    messages: int
    stamp_source: str              # 'header' (leading stamp) or 'record' (record time)
    record_backsteps: int          # record times going backwards
    stamp_backsteps: int | None    # header stamps going backwards (None: no header)
    duplicate_stamps: int
    median_period: float | None    # s
    at_plant_rate: bool
    gaps: int                      # intervals > GAP_FACTOR plant periods (plant-rate topics)
    largest_interval: float | None  # s, longest interval between stamps (plant-rate topics)
    missing_ticks: int             # ticks those gaps skipped


@dataclass(frozen=True)
class CompletenessReport:
    layout: str
    truncated: bool
    truncation: str | None
    plant_rate_hz: float | None
    messages: int
    topics: tuple[TopicCompleteness, ...]

    @property
    def monotonic(self) -> bool:
        """:return: True when no topic's stamps (header, else record) go backwards."""
        return all(
            (topic.stamp_backsteps if topic.stamp_backsteps is not None
             else topic.record_backsteps) == 0
            for topic in self.topics
        )

    @property
    def complete(self) -> bool:
        """:return: not truncated, monotonic, and no gap on any plant-rate topic."""
        return (not self.truncated and self.monotonic
                and all(topic.gaps == 0 for topic in self.topics))


@dataclass(frozen=True)
class VerificationReport:
    source: str
    scenario: str
    samples: int
    duration: float                # s covered by the samples
    tolerance: float               # m
    constraints: tuple[ConstraintReport, ...]
    cuts: tuple[CutReport, ...]
    message_counts: dict[str, int]
    alpha: float = DEFAULT_ALPHA   # 1/s, the scenario's (or the default when it has none)
    alpha_source: str = 'default'
    scenario_source: str = SCENARIO
    tracking: TrackingReport | None = None
    conservatism: ConservatismReport | None = None
    completeness: CompletenessReport | None = None
    warnings: tuple[str, ...] = field(default_factory=tuple)
    disturbance: str | None = None              # the plant's disturbance SPEC, when recorded
    disturbance_torque_bound: float | None = None  # its ||d||_inf (N | N m)

    @property
    def safe(self) -> bool:
        """:return: True when no enforced sample of any constraint is below -tolerance."""
        return self.samples > 0 and all(c.violations == 0 for c in self.constraints)

    @property
    def truncated(self) -> bool:
        """:return: whether the bag was cut short (what was read is judged)."""
        return self.completeness is not None and self.completeness.truncated

    @property
    def exit_code(self) -> int:
        """:return: 0 safe, 1 unsafe."""
        return EXIT_SAFE if self.safe else EXIT_UNSAFE

    def to_dict(self) -> dict[str, Any]:
        """:return: a JSON-able dict (non-finite numbers as None), with the verdict."""
        data = asdict(self)
        data['safe'] = self.safe
        data['verdict'] = 'SAFE' if self.safe else 'UNSAFE'
        data['truncated'] = self.truncated
        if self.completeness is not None:
            data['completeness']['monotonic'] = self.completeness.monotonic
            data['completeness']['complete'] = self.completeness.complete
        return _json_safe(data)


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(item) for item in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return _json_safe(value.item())
    return value


# --- Signals ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StampedSeries:
    """Samples of a vector signal at unique, increasing header stamps."""

    stamps_ns: np.ndarray          # (N,) int64, strictly increasing
    values: np.ndarray             # (N, k)

    @classmethod
    def from_samples(cls, stamps_ns: np.ndarray, values: np.ndarray) -> StampedSeries:
        """
        Sort by stamp and keep the first sample of each repeated stamp.

        :param stamps_ns: (N,) stamps in any order.
        :param values: (N, k) values.
        :return: the series.
        """
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        unique, first = np.unique(stamps, return_index=True)
        return cls(unique, np.asarray(values, dtype=float).reshape(len(stamps), -1)[first])

    def at(self, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Look the series up at given stamps.

        :param stamps_ns: (M,) stamps.
        :return: a mask (M,) of the stamps the series has, and the values (mask.sum(), k).
        """
        index = np.searchsorted(self.stamps_ns, stamps_ns)
        index = np.minimum(index, max(len(self.stamps_ns) - 1, 0))
        if len(self.stamps_ns) == 0:
            return np.zeros(len(stamps_ns), dtype=bool), np.zeros((0, self.values.shape[1]))
        mask = self.stamps_ns[index] == stamps_ns
        return mask, self.values[index[mask]]


@dataclass(frozen=True)
class RunSignals:
    """The optional signals of a run (None: the topic is not in the bag)."""

    measured_velocity: StampedSeries | None = None   # /ee_twist linear, m/s
    safe_velocity: StampedSeries | None = None       # /safe_twist linear, m/s
    desired_velocity: StampedSeries | None = None    # /desired_twist linear, m/s
    reference: StampedSeries | None = None           # /reference point, m
    reference_path: np.ndarray | None = None         # (M, 3) /reference_path waypoints, m


# --- Analyses (pure numpy) ----------------------------------------------------------------------


def swept_degrees(angles: np.ndarray) -> float:
    """
    Measure the angle swept around a centre.

    :param angles: polar angles (rad) of consecutive samples around a centre.
    :return: the range covered by the unwrapped angle, in degrees, at most 360.
    """
    if angles.size == 0:
        return 0.0
    unwrapped = np.unwrap(angles)
    return float(min(360.0, math.degrees(float(unwrapped.max() - unwrapped.min()))))


def cbf_condition(
    times: np.ndarray, values: np.ndarray, enforced: np.ndarray, alpha: float
) -> CbfConditionReport:
    """
    Check ``h' >= -alpha h`` between consecutive samples.

    If ``h' + alpha h >= 0`` holds at every instant of ``[t0, t1]``, integrating it gives
    ``(h1 - h0) / dt + alpha * mean(h) >= 0`` exactly. The mean is taken with the trapezoid rule,
    whose error is at most ``dt^2 / 12 max|h''|``; so a residual
    ``(h1 - h0)/dt + alpha (h0 + h1)/2`` below ``-alpha dt^2/12 max|h''|`` (here doubled, see
    CBF_TOLERANCE_FACTOR, plus a floating-point floor) is a real violation of the continuous
    condition somewhere in the interval, not a finite-difference artefact.

    :param times: (N,) sample times (s), increasing.
    :param values: (N,) h at the samples (m).
    :param enforced: (N,) whether the constraint is enforced at each sample.
    :param alpha: CBF gain (1/s).
    :return: the report (intervals where both ends are enforced).
    """
    dt = np.diff(times)
    pairs = enforced[:-1] & enforced[1:] & (dt > 0.0)
    if not np.any(pairs):
        return CbfConditionReport(0, CBF_TOLERANCE_FLOOR, 0.0, 0, None, None)
    h0, h1, step = values[:-1][pairs], values[1:][pairs], dt[pairs]
    residual = (h1 - h0) / step + alpha * 0.5 * (h0 + h1)
    second = 0.0
    if len(values) >= 3:
        triples = enforced[:-2] & enforced[1:-1] & enforced[2:] & (dt[:-1] > 0) & (dt[1:] > 0)
        if np.any(triples):
            left, right = dt[:-1][triples], dt[1:][triples]
            slope_right = (values[2:][triples] - values[1:-1][triples]) / right
            slope_left = (values[1:-1][triples] - values[:-2][triples]) / left
            second = float(np.max(np.abs(2.0 * (slope_right - slope_left) / (left + right))))
    bound = CBF_TOLERANCE_FACTOR * alpha * second / 12.0
    tolerance = bound * step**2 + CBF_TOLERANCE_FLOOR
    worst = int(np.argmin(residual))
    return CbfConditionReport(
        intervals=int(pairs.sum()),
        tolerance=float(bound * float(np.median(step)) ** 2 + CBF_TOLERANCE_FLOOR),
        max_h_second_derivative=second,
        violations=int(np.sum(residual < -tolerance)),
        worst_residual=float(residual[worst]),
        worst_time=float(times[:-1][pairs][worst]),
    )


def tracking_rate(
    measured: StampedSeries, safe: StampedSeries, alpha: float
) -> TrackingReport:
    """
    Estimate the velocity loop's convergence rate lambda, model-free, from the data.

    In a tick the controller drives the tip velocity ``x'`` towards the safe velocity ``xs'_k``
    it was given. With ``e_k = x'_k - xs'_k``, a loop converging at rate lambda leaves
    ``x'_{k+1} - xs'_k = exp(-lambda dt) e_k`` after one tick. The fit is the least-squares
    ratio ``rho = sum <x'_{k+1} - xs'_k, e_k> / sum |e_k|^2``, ``lambda = -ln(rho) / dt``; the
    per-tick ratios give a distribution whose low percentile is the conservative estimate
    (Theorem 3 needs the worst-case rate), taken only over ticks whose error is well above the
    fit's residual (what the loop does not explain: Coriolis terms, disturbances, noise).

    :param measured: tip velocity /ee_twist (m/s).
    :param safe: commanded safe velocity /safe_twist (m/s), same stamps.
    :param alpha: CBF gain (1/s).
    :return: the report.
    """
    stamps = measured.stamps_ns
    has_safe, safe_values = safe.at(stamps[:-1]) if len(stamps) > 1 else (np.zeros(0, bool), None)
    empty = TrackingReport(alpha, 0, None, None, None, 0, 0.0, None)
    if len(stamps) < 2 or not np.any(has_safe):
        return empty
    dt_all = np.diff(stamps) / NS_PER_S
    period = float(np.median(dt_all))
    # Only one-tick steps: across a gap the loop ran with commands the bag does not hold.
    regular = has_safe & (np.abs(dt_all - period) <= PLANT_RATE_MATCH * period)
    safe_full = np.zeros((len(stamps) - 1, measured.values.shape[1]))
    safe_full[has_safe] = safe_values
    error = (measured.values[:-1] - safe_full)[regular]
    after = (measured.values[1:] - safe_full)[regular]
    dt = dt_all[regular]
    if len(error) == 0:
        return empty
    energy = np.einsum('ij,ij->i', error, error)
    total = float(energy.sum())
    if total == 0.0:
        return TrackingReport(alpha, len(error), None, None, None, 0, 0.0, None)
    projection = np.einsum('ij,ij->i', after, error)
    rho = float(projection.sum()) / total
    lambda_fit = -math.log(max(rho, RHO_FLOOR)) / period
    residual = np.linalg.norm(after - rho * error, axis=1)
    noise = float(np.percentile(residual, LAMBDA_NOISE_PERCENTILE))
    informative = (energy > 0.0) & (np.sqrt(energy) >= LAMBDA_NOISE_FACTOR * noise)
    low = median = None
    if np.any(informative):
        ratios = np.maximum(projection[informative] / energy[informative], RHO_FLOOR)
        rates = -np.log(ratios) / dt[informative]
        low = float(np.percentile(rates, LAMBDA_LOW_PERCENTILE))
        median = float(np.median(rates))
    judged = low if low is not None else lambda_fit
    return TrackingReport(
        alpha=alpha,
        pairs=len(error),
        lambda_fit=lambda_fit,
        lambda_low=low,
        lambda_median=median,
        informative_pairs=int(informative.sum()),
        noise_floor=noise,
        precondition_met=bool(judged > alpha),
    )


def distance_to_polyline(points: np.ndarray, waypoints: np.ndarray) -> np.ndarray:
    """
    Distance from points to a piecewise-linear path.

    :param points: (N, 3) points (m).
    :param waypoints: (M, 3) path vertices (m), M >= 1.
    :return: (N,) distances (m).
    """
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    vertices = np.asarray(waypoints, dtype=float).reshape(-1, 3)
    if len(vertices) == 1:
        return np.linalg.norm(points - vertices[0], axis=1)
    starts, directions = vertices[:-1], np.diff(vertices, axis=0)
    lengths = np.einsum('ij,ij->i', directions, directions)
    lengths = np.where(lengths > 0.0, lengths, 1.0)   # a repeated vertex: its start point
    result = np.empty(len(points))
    block = max(1, _DISTANCE_BLOCK // len(starts))
    for first in range(0, len(points), block):
        chunk = points[first:first + block]
        offsets = chunk[:, None, :] - starts[None, :, :]
        along = np.clip(np.einsum('nmk,mk->nm', offsets, directions) / lengths, 0.0, 1.0)
        nearest = starts[None, :, :] + along[:, :, None] * directions[None, :, :]
        result[first:first + block] = np.min(
            np.linalg.norm(chunk[:, None, :] - nearest, axis=2), axis=1
        )
    return result


def _command_condition(
    safe_set: SafeSet,
    stamps: np.ndarray,
    times: np.ndarray,
    positions: np.ndarray,
    values: np.ndarray,
    enforced: np.ndarray,
    safe: StampedSeries,
    alpha: float,
) -> list[CommandConditionReport]:
    has, velocities = safe.at(stamps)
    reports = []
    for column, spec in enumerate(safe_set.specs):
        mask = has & enforced[:, column]
        sign = 1.0 if spec.kind is ConstraintKind.TUMOR else -1.0
        offsets = positions[mask] - np.asarray(spec.center)
        distance = np.linalg.norm(offsets, axis=1)
        gradient = sign * np.divide(
            offsets, distance[:, None], out=np.zeros_like(offsets), where=distance[:, None] > 0
        )
        residual = (np.einsum('ij,ij->i', gradient, velocities[enforced[has, column]])
                    + alpha * values[mask, column])
        if residual.size:
            worst = int(np.argmin(residual))
            worst_value, worst_time = float(residual[worst]), float(times[mask][worst])
        else:
            worst_value = worst_time = None
        reports.append(CommandConditionReport(
            samples=int(mask.sum()),
            tolerance=COMMAND_CHECK_TOLERANCE,
            violations=int(np.sum(residual < -COMMAND_CHECK_TOLERANCE)),
            worst_residual=worst_value,
            worst_time=worst_time,
        ))
    return reports


def _conservatism(
    scenario: Scenario,
    stamps: np.ndarray,
    times: np.ndarray,
    positions: np.ndarray,
    signals: RunSignals,
) -> ConservatismReport | None:
    if signals.safe_velocity is None or signals.desired_velocity is None:
        return None
    has_safe, safe = signals.safe_velocity.at(stamps)
    has_desired, desired = signals.desired_velocity.at(stamps)
    both = has_safe & has_desired
    safe_both = safe[both[has_safe]]
    desired_both = desired[both[has_desired]]
    active_local = np.linalg.norm(safe_both - desired_both, axis=1) > FILTER_ACTIVE_TOLERANCE
    active = np.zeros(len(stamps), dtype=bool)
    active[both] = active_local
    steps = np.diff(times)
    period = float(np.median(steps)) if steps.size else 0.0
    durations = np.append(steps, period)     # each tick lasts until the next sample
    active_time = float(durations[active].sum())
    integrated = mean = None
    source = None
    if np.any(active):
        if signals.reference is not None:
            has_reference, reference = signals.reference.at(stamps[active])
            deviation = np.linalg.norm(positions[active][has_reference] - reference, axis=1)
            weights = durations[active][has_reference]
            source = REFERENCE
        else:
            path = CutPlanner(scenario).path
            reference = np.array([path.sample(float(t))[0] for t in times[active]])
            deviation = np.linalg.norm(positions[active] - reference, axis=1)
            weights = durations[active]
            source = 'scenario'
        integrated = float(np.sum(deviation * weights))
        covered = float(weights.sum())
        mean = integrated / covered if covered > 0 else None
    ticks = int(both.sum())
    return ConservatismReport(
        ticks=ticks,
        active_ticks=int(active.sum()),
        active_fraction=float(active.sum()) / ticks if ticks else 0.0,
        active_time=active_time,
        tolerance=FILTER_ACTIVE_TOLERANCE,
        integrated_deviation=integrated,
        mean_active_deviation=mean,
        reference_source=source,
    )


def verify_trajectory(
    scenario: Scenario,
    time_ns: np.ndarray,
    positions: np.ndarray,
    *,
    tolerance: float = SAFETY_TOLERANCE_M,
    source: str = '<trajectory>',
    message_counts: dict[str, int] | None = None,
    signals: RunSignals | None = None,
    completeness: CompletenessReport | None = None,
    scenario_source: str = SCENARIO,
    notes: Sequence[str] = (),
) -> VerificationReport:
    """
    Judge a tip trajectory (and whatever else was recorded) against a scenario.

    :param scenario: the scenario that ran.
    :param time_ns: (N,) sample stamps (ns).
    :param positions: (N, 3) tip positions (m).
    :param tolerance: violation threshold (m).
    :param source: what is judged, for the report.
    :param message_counts: per-topic message counts, reported as they are.
    :param signals: the optional recorded signals (velocities, reference).
    :param completeness: the bag's completeness, reported as it is.
    :param scenario_source: where the scenario came from.
    :param notes: warnings found before (reading the bag), kept first.
    :return: the report.
    """
    signals = signals or RunSignals()
    warnings = list(notes)
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    order = np.argsort(np.asarray(time_ns, dtype=np.int64), kind='stable')
    time_ns = np.asarray(time_ns, dtype=np.int64)[order]
    positions = positions[order]
    times = (time_ns - time_ns[0]) / NS_PER_S if time_ns.size else np.zeros(0)
    alpha = float(scenario.alpha) if scenario.alpha is not None else DEFAULT_ALPHA
    alpha_source = 'scenario' if scenario.alpha is not None else 'default'
    safe_set = SafeSet.from_scenario(scenario)
    values = safe_set.values(positions) if len(positions) else np.zeros((0, safe_set.size))
    enforced = activation_mask_over_time(safe_set, values)

    commands: list[CommandConditionReport | None] = [None] * safe_set.size
    if signals.safe_velocity is not None and len(positions):
        commands = list(_command_condition(
            safe_set, time_ns, times, positions, values, enforced, signals.safe_velocity, alpha
        ))
    constraints = []
    for column, spec in enumerate(safe_set.specs):
        mask = enforced[:, column]
        column_values = values[mask, column]
        if column_values.size:
            index = int(np.argmin(column_values))
            min_value = float(column_values[index])
            min_time = float(times[mask][index])
            first_time = float(times[mask][0])
        else:
            min_value = min_time = first_time = None
        command = commands[column]
        if command is not None and command.violations:
            warnings.append(
                f"{spec.label}: the safe velocity breaks grad h . xs' >= -alpha h on "
                f'{command.violations} samples (worst {command.worst_residual:.3g} m/s at '
                f't = {command.worst_time:.3f} s)'
            )
        constraints.append(ConstraintReport(
            label=spec.label,
            enforced_samples=int(mask.sum()),
            min_value=min_value,
            min_time=min_time,
            violations=int((column_values < -tolerance).sum()),
            kind=spec.kind.value,
            first_enforced_time=first_time,
            cbf_condition=cbf_condition(times, values[:, column], mask, alpha),
            command_condition=command,
        ))

    planner = CutPlanner(scenario)
    path_points, path_source = planner.path.waypoints, 'scenario'
    if signals.reference_path is not None and len(signals.reference_path):
        path_points, path_source = signals.reference_path, REFERENCE_PATH
    cuts = []
    for window in planner.loop_windows:
        tumor = scenario.tumor(window.tumor)
        in_window = (times >= window.start_time) & (times <= window.end_time)
        relative = positions[in_window] - np.asarray(tumor.center)
        e1, e2, _ = circle_basis(tuple(marking_plane_normal(tumor)))
        angles = np.arctan2(relative @ e2, relative @ e1)
        clearance = np.linalg.norm(relative, axis=1) - tumor.margin
        deviation = distance_to_polyline(positions[in_window], path_points)
        cuts.append(CutReport(
            tumor=tumor.name,
            swept_degrees=swept_degrees(angles),
            median_clearance=float(np.median(clearance)) if clearance.size else math.nan,
            max_clearance=float(clearance.max()) if clearance.size else math.nan,
            samples=int(in_window.sum()),
            median_path_deviation=float(np.median(deviation)) if deviation.size else None,
            max_path_deviation=float(deviation.max()) if deviation.size else None,
            path_source=path_source,
        ))

    tracking = None
    if signals.measured_velocity is not None and signals.safe_velocity is not None:
        tracking = tracking_rate(signals.measured_velocity, signals.safe_velocity, alpha)
        if tracking.precondition_met is False:
            warnings.append(
                f'velocity loop: lambda {_rate(tracking)} 1/s is not above alpha {alpha:g} 1/s: '
                'the precondition of Theorem 3 does not hold'
            )
        elif tracking.precondition_met is None:
            warnings.append('velocity loop: no tracking error in the bag: lambda not estimated')
    else:
        warnings.append(f'no {EE_TWIST} or no {SAFE_TWIST}: lambda not estimated')
    conservatism = _conservatism(scenario, time_ns, times, positions, signals)
    if conservatism is None:
        warnings.append(f'no {SAFE_TWIST} or no {DESIRED_TWIST}: filter activity not measured')
    if completeness is not None:
        warnings.extend(_completeness_warnings(completeness))
    return VerificationReport(
        source=source,
        scenario=scenario.name,
        samples=int(len(positions)),
        duration=float(times[-1]) if times.size else 0.0,
        tolerance=tolerance,
        constraints=tuple(constraints),
        cuts=tuple(cuts),
        message_counts=dict(message_counts or {}),
        alpha=alpha,
        alpha_source=alpha_source,
        scenario_source=scenario_source,
        tracking=tracking,
        conservatism=conservatism,
        completeness=completeness,
        warnings=tuple(warnings),
    )


def _rate(tracking: TrackingReport) -> str:
    value = tracking.lambda_low if tracking.lambda_low is not None else tracking.lambda_fit
    return f'{value:.1f}' if value is not None else 'n/a'


def _completeness_warnings(report: CompletenessReport) -> list[str]:
    warnings = []
    for topic in report.topics:
        backsteps = (topic.stamp_backsteps if topic.stamp_backsteps is not None
                     else topic.record_backsteps)
        if backsteps:
            warnings.append(f'{topic.topic}: {topic.stamp_source} stamps go backwards '
                            f'{backsteps} times')
        if topic.gaps:
            warnings.append(f'{topic.topic}: {topic.gaps} gaps against the plant rate '
                            f'({topic.missing_ticks} ticks missing, largest '
                            f'{topic.largest_interval:.4f} s)')
    return warnings


# --- From a bag ---------------------------------------------------------------------------------


def _keep_policy(reader: BagReader):
    def keep(info: TopicInfo) -> Keep:
        if info.name in DECODED_TOPICS:
            return Keep.DATA
        return Keep.HEAD if reader.has_leading_stamp(info.type_name) else Keep.NOTHING
    return keep


def _typed_records(
    contents: BagContents, topic: str, type_name: str, notes: list[str]
) -> TopicRecords | None:
    """Return an optional topic's records; None (and a note) when absent or of another type."""
    records = contents.topics.get(topic)
    if records is None or not records.data:
        return None
    if records.info.type_name != type_name:
        notes.append(f'{topic}: expected {type_name}, the bag has '
                     f'{records.info.type_name or "an untyped channel"}: not used')
        return None
    return records


def _series(
    contents: BagContents, topic: str, type_name: str, notes: list[str]
) -> StampedSeries | None:
    """Decode an optional stamped vector topic; None (and a note) when absent or unusable."""
    records = _typed_records(contents, topic, type_name, notes)
    if records is None:
        return None
    try:
        stamps, values = stamped_vectors(records.data, type_name, topic=topic)
    except BagReadError as err:
        notes.append(f'{err}: {topic} not used')
        return None
    return StampedSeries.from_samples(stamps, values[:, :3])


def _reference_path(contents: BagContents, notes: list[str]) -> np.ndarray | None:
    """Decode the last /reference_path; None (and a note) when absent or unusable."""
    records = _typed_records(contents, REFERENCE_PATH, PATH_TYPE, notes)
    if records is None:
        return None
    try:
        message = contents.deserialize(REFERENCE_PATH, records.data[-1])
    except BagReadError as err:
        notes.append(f'{err}: {REFERENCE_PATH} not used')
        return None
    points = [(p.pose.position.x, p.pose.position.y, p.pose.position.z) for p in message.poses]
    return np.asarray(points, dtype=float).reshape(-1, 3) if points else None


def completeness_report(contents: BagContents, plant_period_s: float | None) -> CompletenessReport:
    """
    Count, check the order of and look for gaps in every topic of a read bag.

    :param contents: the bag as read (heads or whole messages kept for stamped topics).
    :param plant_period_s: the plant period (s), from /ee_pose stamps; None if unknown.
    :return: the report.
    """
    topics = []
    reader = contents.reader
    for name in sorted(contents.topics):
        records = contents.topics[name]
        record_times = records.log_times_ns
        stamped = (records.count > 0 and len(records.data) == records.count
                   and reader.has_leading_stamp(records.info.type_name))
        stamps = leading_stamps_ns(records.data, topic=name) if stamped else record_times
        steps = np.diff(stamps)
        unique = np.unique(stamps)
        periods = np.diff(unique) / NS_PER_S
        median = float(np.median(periods)) if periods.size else None
        at_rate = bool(
            plant_period_s and median is not None
            and abs(median - plant_period_s) <= PLANT_RATE_MATCH * plant_period_s
        )
        gaps, largest, missing = 0, None, 0
        if at_rate:
            long = periods[periods > GAP_FACTOR * plant_period_s]
            gaps = int(long.size)
            largest = float(periods.max())
            missing = int(np.sum(np.round(long / plant_period_s) - 1))
        topics.append(TopicCompleteness(
            topic=name,
            type_name=records.info.type_name,
            messages=records.count,
            stamp_source='header' if stamped else 'record',
            record_backsteps=int(np.sum(np.diff(record_times) < 0)),
            stamp_backsteps=int(np.sum(steps < 0)) if stamped else None,
            duplicate_stamps=int(np.sum(steps == 0)),
            median_period=median,
            at_plant_rate=at_rate,
            gaps=gaps,
            largest_interval=largest,
            missing_ticks=missing,
        ))
    return CompletenessReport(
        layout=contents.layout.value,
        truncated=contents.truncated,
        truncation=contents.truncation,
        plant_rate_hz=1.0 / plant_period_s if plant_period_s else None,
        messages=contents.message_count,
        topics=tuple(topics),
    )


def verify_bag(
    path: Path | str,
    *,
    tolerance: float = SAFETY_TOLERANCE_M,
    scenario: Scenario | None = None,
) -> VerificationReport:
    """
    Verify a recorded run from the bag alone.

    :param path: bag directory or .mcap file (closed, or cut short by a crash).
    :param tolerance: violation threshold (m).
    :param scenario: judge against this scenario instead of the bag's /scenario.
    :return: the report.
    :raises BagReadError: when the bag is unreadable, says nothing of what ran, or has no
        /ee_pose message.
    """
    reader = BagReader(path)
    contents = reader.read(_keep_policy(reader))
    notes: list[str] = []
    recorded = _recorded_scenario(contents)
    scenario_source = SCENARIO
    if scenario is not None:
        scenario_source = scenario.source
        if recorded is not None and recorded.to_dict() != scenario.to_dict():
            notes.append(f"the scenario given ({scenario.source}) differs from the bag's "
                         f'{SCENARIO} ({recorded.name}): judged against the one given')
    elif recorded is None:
        raise BagReadError(
            f'{path}: no {SCENARIO} message: the bag does not say what ran '
            '(give the scenario file with --scenario)'
        )
    else:
        scenario = recorded
    poses = contents.topics.get(EE_POSE)
    if poses is None or not poses.data:
        raise BagReadError(f'{path}: no {EE_POSE} message: nothing to verify')
    if poses.info.type_name != POSE_TYPE:
        raise BagReadError(f'{path}: {EE_POSE}: expected {POSE_TYPE}, the bag has '
                           f'{poses.info.type_name or "an untyped channel"}')
    stamps, values = stamped_vectors(poses.data, POSE_TYPE, topic=f'{path}: {EE_POSE}')
    unique = np.unique(stamps)
    plant_period = float(np.median(np.diff(unique))) / NS_PER_S if unique.size > 1 else None
    signals = RunSignals(
        measured_velocity=_series(contents, EE_TWIST, TWIST_TYPE, notes),
        safe_velocity=_series(contents, SAFE_TWIST, TWIST_TYPE, notes),
        desired_velocity=_series(contents, DESIRED_TWIST, TWIST_TYPE, notes),
        reference=_series(contents, REFERENCE, POINT_TYPE, notes),
        reference_path=_reference_path(contents, notes),
    )
    report = verify_trajectory(
        scenario,
        stamps,
        values[:, :3],
        tolerance=tolerance,
        source=str(path),
        message_counts=contents.message_counts,
        signals=signals,
        completeness=completeness_report(contents, plant_period),
        scenario_source=scenario_source,
        notes=notes,
    )
    spec, bound = _recorded_disturbance(contents)
    return replace(report, disturbance=spec, disturbance_torque_bound=bound)


def _recorded_disturbance(contents: BagContents) -> tuple[str | None, float | None]:
    """Read the plant's disturbance SPEC and bound from its /diagnostics reports."""
    records = contents.topics.get(DIAGNOSTICS)
    if records is None or records.info.type_name != DIAGNOSTICS_TYPE:
        return None, None
    for data in records.data:
        try:
            message = contents.deserialize(DIAGNOSTICS, data)
        except BagReadError:
            continue
        for status in message.status:
            if status.name != PLANT_STATUS_NAME:
                continue
            values = {item.key: item.value for item in status.values}
            if DISTURBANCE_KEY in values:
                bound = values.get(DISTURBANCE_BOUND_KEY)
                return values[DISTURBANCE_KEY], float(bound) if bound is not None else None
    return None, None


def _recorded_scenario(contents: BagContents) -> Scenario | None:
    text = first_string(contents, SCENARIO)
    if text is None:
        return None
    try:
        return parse_scenario(text, source=f'{contents.path}:{SCENARIO}')
    except ScenarioError as err:
        raise BagReadError(str(err)) from err


# --- Text ---------------------------------------------------------------------------------------


def _mm(value: float | None, digits: int = 3) -> str:
    return 'n/a' if value is None or not math.isfinite(value) else f'{value * 1e3:.{digits}f}'


def format_report(report: VerificationReport) -> str:
    """
    Format a report as the human-readable verdict table.

    :param report: a verification report.
    :return: the human-readable verdict table.
    """
    lines = [
        f'{report.source}: scenario {report.scenario}, {report.samples} tip samples over '
        f'{report.duration:.3f} s',
        f'{"constraint":<24}{"min h (mm)":>12}{"at t (s)":>10}{"enforced":>10}'
        f'{"h < -" + format(report.tolerance, "g") + " m":>18}',
    ]
    for constraint in report.constraints:
        if constraint.min_value is None:
            lines.append(f'{constraint.label:<24}{"never entered":>12}')
            continue
        lines.append(
            f'{constraint.label:<24}{constraint.min_value * 1e3:>12.4f}'
            f'{constraint.min_time:>10.3f}{constraint.enforced_samples:>10}'
            f'{constraint.violations:>18}'
        )
    for constraint in report.constraints:
        if constraint.kind == ConstraintKind.DEPTH.value and constraint.min_value is not None:
            lines.append(f'{constraint.label}: enforced from t = '
                         f'{constraint.first_enforced_time:.3f} s (first sample inside the shell)')
    lines.append(f"CBF condition h' >= -alpha h, alpha {report.alpha:g} 1/s "
                 f'({report.alpha_source}), on each sample interval (trapezoidal):')
    for constraint in report.constraints:
        cbf = constraint.cbf_condition
        if cbf is None or cbf.intervals == 0:
            continue
        line = (f'  {constraint.label}: {cbf.violations} of {cbf.intervals} intervals below '
                f'-{cbf.tolerance:.2g} m/s, worst {cbf.worst_residual:.3g} m/s at '
                f't = {cbf.worst_time:.3f} s')
        command = constraint.command_condition
        if command is not None:
            line += f"; commanded grad h . xs' : {command.violations} violations"
        lines.append(line)
    tracking = report.tracking
    if tracking is not None and tracking.lambda_fit is not None:
        low = ('n/a' if tracking.lambda_low is None
               else f'{tracking.lambda_low:.1f} 1/s (p{LAMBDA_LOW_PERCENTILE:g} of '
               f'{tracking.informative_pairs} ticks)')
        lines.append(
            f'velocity loop: lambda {tracking.lambda_fit:.1f} 1/s (fit), {low}; '
            f'lambda > alpha: {"yes" if tracking.precondition_met else "NO"} (Theorem 3)'
        )
    for cut in report.cuts:
        lines.append(
            f'cut around {cut.tumor}: {cut.swept_degrees:.1f} deg swept, clearance to the margin '
            f'median {_mm(cut.median_clearance)} mm, max {_mm(cut.max_clearance)} mm; '
            f'from the reference path ({cut.path_source}) median '
            f'{_mm(cut.median_path_deviation)} mm, max {_mm(cut.max_path_deviation)} mm'
        )
    conservatism = report.conservatism
    if conservatism is not None:
        integral = ('' if conservatism.integrated_deviation is None else
                    f', integral of |x - p_ref| while active '
                    f'{conservatism.integrated_deviation * 1e3:.4f} mm s (mean '
                    f'{_mm(conservatism.mean_active_deviation)} mm)')
        lines.append(
            f'filter active on {conservatism.active_fraction * 100:.1f} % of '
            f"{conservatism.ticks} ticks (|xs' - xd'| > {conservatism.tolerance:g} m/s)"
            f'{integral}'
        )
    completeness = report.completeness
    if completeness is not None:
        rate = ('n/a' if completeness.plant_rate_hz is None
                else f'{completeness.plant_rate_hz:.1f} Hz')
        status = 'complete' if completeness.complete else 'INCOMPLETE'
        lines.append(
            f'bag: {completeness.messages} messages on {len(completeness.topics)} topics, '
            f'plant rate {rate}, {status}'
        )
    if report.truncated:
        lines.append(f'TRUNCATED: {report.completeness.truncation}; judged on the '
                     f'{report.completeness.messages} messages read')
    if report.disturbance not in (None, NOMINAL_SPEC):
        lines.append(f'disturbance (recorded by the plant): {report.disturbance} '
                     f'(||d||_inf {report.disturbance_torque_bound:g})')
    for warning in report.warnings:
        lines.append(f'warning: {warning}')
    lines.append(f'verdict: {"SAFE" if report.safe else "UNSAFE"}')
    return '\n'.join(lines)


__all__ = [
    'BagReadError',
    'CbfConditionReport',
    'CommandConditionReport',
    'CompletenessReport',
    'ConservatismReport',
    'ConstraintReport',
    'CutReport',
    'RunSignals',
    'StampedSeries',
    'TopicCompleteness',
    'TrackingReport',
    'VerificationReport',
    'cbf_condition',
    'completeness_report',
    'distance_to_polyline',
    'format_report',
    'swept_degrees',
    'tracking_rate',
    'verify_bag',
    'verify_trajectory',
]

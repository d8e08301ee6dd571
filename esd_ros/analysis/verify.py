"""
Offline verification of a recorded run, from the bag alone: a certificate, or why there is none.

What is judged, and from which topics (only /scenario and /ee_pose are required; every other
topic is used when it is there, and its section is empty, with a warning, when it is not):

* **safety** (/ee_pose): per constraint the minimum of ``h`` over the samples where it is
  enforced (tumor margins always, a depth shell from the first sample inside it), when, and how
  many samples are below ``-tolerance``. A violation makes the verdict UNSAFE, whatever else.
* **the samples themselves** (/ee_pose): a non-finite position, one farther than
  MAX_PLAUSIBLE_POSITION_M from the base, or a stamp not after the one recorded before it, is
  never ignored: such a sample is not judged, and the verdict is UNVERIFIABLE (unless a judged
  sample violates).
* **coverage** (/ee_pose, /diagnostics, the plant's other topics): the samples must cover the
  run the bag claims. Its length is the recorded /scenario's ``duration`` (``esd sim`` and
  ``esd launch`` write ``--duration`` there), else the planner's default (path time + 2 s), which
  is where the plant stops when it is given no duration; a plant that reports no final tick in
  /diagnostics (``final_tick: -``: realtime, run until stopped) and a /scenario without a
  duration claim no length, so only the start and the gaps are judged. The plant period is the
  plant's /diagnostics ``rate_hz``, else the median step of the /ee_pose stamps. The first
  sample must be within COVERAGE_GAP_PERIODS plant periods (at least COVERAGE_GAP_MIN_S) of the
  run's start (the earliest stamp of /ee_pose, /ee_twist, /joint_states, /clock), the last as
  near the claimed end, and no two consecutive samples further apart, except for the periods
  the plant reports as dropped (its physics skipped them). Otherwise, or when the bag is
  truncated, the verdict is INCOMPLETE.
* **the scenario** (/scenario, ``--scenario``): every different /scenario message, and a
  scenario file given that differs from them, is a candidate; the run is judged against each
  and the strictest verdict is kept, at least UNVERIFIABLE when they conflict.
* **integrity** (the MCAP file): a chunk or data-section CRC that disagrees with the bytes is
  UNVERIFIABLE (a CRC of 0, as rosbags writes, is reported as not recorded).
* **the task**: a tip that never moved (path < MIN_PATH_LENGTH_M) or a cut not made (less than
  MIN_SWEPT_DEGREES around a removed tumor) is TASK_NOT_DONE when nothing worse applies.
* **CBF condition** (/ee_pose, /parameter_events): ``h' >= -alpha h`` along the recorded
  trajectory, checked on each interval between consecutive samples in its integral form (see
  :func:`cbf_condition`), and the filter's own promise ``grad h(x_k) . xs'_k >= -alpha h(x_k)``
  per sample (/safe_twist; not on a realtime bag, whose /safe_twist stamps do not say which
  /ee_pose it was computed at), with the alpha in force at each sample: the scenario's until the
  safety filter's ``alpha`` parameter is declared or changed (a recorded ParameterEvent, in force
  for the samples stamped after it). Every recorded parameter change is listed.
* **velocity loop** (/ee_twist, /safe_twist): the convergence rate ``lambda`` of the tracking
  error ``x' - xs'`` estimated from the data, model-free, over consecutive plant ticks, and
  whether ``lambda > alpha`` (the precondition of the paper's Theorem 3), or that it cannot be
  measured (too few informative ticks). See :func:`esd_ros.analysis.rates.velocity_loop_rate`
  (``esd sweep`` reports the same). In lockstep the two topics are paired by equal stamps; in
  realtime (the plant's recorded ``mode``; without one, a /safe_twist stamped at no plant tick)
  each /ee_twist with the latest /safe_twist at or before it, within the velocity controller's
  input timeout.
* **Theorem 3** (/ee_pose, /ee_twist, /safe_twist, the controller's kd in /diagnostics): each
  precondition of the paper's safety theorem as the bag establishes it, refutes it, or cannot
  measure it: ``lambda > alpha`` (the estimate above), the ``S_V`` initial-condition test with
  its constants and their sources, Assumption 2 (refutable, never established, from one bag),
  the ISS gap ``grad h . (x' - xs')`` with its ISSf bound, the filter's own promise; and a
  conclusion that claims the theorem's guarantee only when every precondition holds (see
  :mod:`esd_ros.analysis.theorem`). It does not change the verdict: safety is what is measured.
* **the cut** (/ee_pose, /reference_path): degrees swept around each removed tumor, clearance to
  its margin, deviation from the reference path during its loop.
* **conservatism** (/safe_twist, /desired_twist, /reference): how often the filter changed the
  desired velocity and how far the tip then was from the reference. Each /safe_twist is compared
  with the /desired_twist it was computed from: of the same stamp in lockstep, the latest at or
  before it (within the filter's input timeout) in realtime, with the number paired.
* **completeness** (every topic): messages per topic, stamps monotonic (a topic several nodes
  publish, each with its own clock, per publisher when its messages name it, else only its
  record times), gaps against the plant rate, and whether the bag is truncated (then what was
  read is judged).
* **faults** (/diagnostics): per node, the largest ``foreign_messages``, ``brake_ticks`` and
  ``rejected_inputs`` counter reported (they do not change the verdict).

The verdict is the strictest that applies: UNSAFE > UNVERIFIABLE > INCOMPLETE > TASK_NOT_DONE >
SAFE (exit statuses in :mod:`esd_ros.contract.exit_codes`), with every reason found.

Physics uses header stamps, never record times.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
import enum
import functools
import math
from pathlib import Path
from typing import Any

import numpy as np

from esd_ros.analysis.rates import (
    LAMBDA_LOW_PERCENTILE,
    PAIRED_BY_EQUAL_STAMPS,
    TrackingReport,
    velocity_loop_rate,
)
from esd_ros.analysis.theorem import (
    Gains,
    TheoremReport,
    format_theorem,
    judge_theorem,
    parse_gains,
    safe_velocity_condition,
)
from esd_ros.bags.reader import (
    BagContents,
    BagReader,
    BagReadError,
    Integrity,
    Keep,
    TopicInfo,
    leading_stamps_ns,
)
from esd_ros.bags.signals import (
    SIGNAL_TOPICS,
    RunSignals,
    TimeSeries,
    latest_at_or_before,
    load_signals,
    typed_records,
)
from esd_ros.contract.exit_codes import (
    EXIT_INCOMPLETE,
    EXIT_SAFE,
    EXIT_TASK_NOT_DONE,
    EXIT_UNSAFE,
    EXIT_UNVERIFIABLE,
)
from esd_ros.contract.modes import ReferenceMode, RunMode
from esd_ros.contract.topics import (
    CLOCK,
    DESIRED_TWIST,
    DIAGNOSTICS,
    DIAGNOSTICS_FINAL_KEY,
    DIAGNOSTICS_SENT_PREFIX,
    EE_POSE,
    EE_TWIST,
    ENDOSCOPE_PLANT,
    JOINT_STATES,
    PARAMETER_EVENTS,
    REFERENCE,
    REFERENCE_PATH,
    ROOT_NAMESPACE,
    SAFE_TWIST,
    SAFETY_FILTER,
    SCENARIO,
    VELOCITY_CONTROLLER,
    topic_spec,
)
from esd_ros.contract.units import MM_PER_M, MS_PER_S, NS_PER_S
from esd_ros.core.barriers import Barrier, BarrierKind, LatchRule, tumor_label
from esd_ros.core.defaults import DEFAULT_ALPHA, DEFAULT_CHECK_TOLERANCE, DEFAULT_INPUT_TIMEOUT_S
from esd_ros.core.disturbance import NOMINAL_SPEC
from esd_ros.core.planner import (
    DEFAULT_PROGRESS_LEAD_M,
    CutPlanner,
    circle_basis,
    marking_plane_normal,
    tip_progress,
)
from esd_ros.core.safe_set import SafeSet, activation_mask_over_time
from esd_ros.core.scenario import Scenario, ScenarioError, parse_recorded_scenario

SAFETY_TOLERANCE_M = 1e-6  # a sample with h < -1e-6 m is a violation
# A constraint's ``kind`` in the report, a contract users parse: 'tumor' for what the tip is
# kept out of (a margin), 'depth' for what it is kept inside (a shell), whatever the geometry.
REPORT_KINDS = {BarrierKind.KEEP_OUT: 'tumor', BarrierKind.KEEP_IN: 'depth'}
# "Filter active" is not on a topic: a tick is active when the safe velocity differs from the
# desired one it was computed from (of the same stamp in lockstep; in realtime from each it may
# have been, see _conservatism_latest) by more than this (m/s). NOMINAL ticks return the desired
# velocity bit for bit, so any correction the QP makes is far above it.
FILTER_ACTIVE_TOLERANCE = 1e-9
PAIRED_WITH_LATEST_DESIRED = 'latest /desired_twist at or before each /safe_twist'
# The filter certifies grad h . xs' >= -alpha h to this (m/s) before publishing.
COMMAND_CHECK_TOLERANCE = DEFAULT_CHECK_TOLERANCE
# CBF condition on the trajectory (see cbf_condition): tolerance = factor * alpha dt^2 / 12 *
# max|h''| (the trapezoid rule's error bound, doubled because max|h''| comes from second
# differences, which average h'' over two intervals) + a floating-point floor (m/s).
CBF_TOLERANCE_FACTOR = 2.0
CBF_TOLERANCE_FLOOR = 1e-12
# A tick interval of a plant-rate topic other than /ee_pose is reported as a gap when it is
# longer than this many plant periods (a warning: only /ee_pose decides coverage).
GAP_FACTOR = 1.5
# A topic runs at the plant rate when its median period is within this fraction of the plant's.
PLANT_RATE_MATCH = 0.1
# Coverage of /ee_pose: its first and last samples must be this close to the run's start and
# claimed end, and consecutive samples no further apart, than this many plant periods or this
# long, whichever is longer (s).
COVERAGE_GAP_PERIODS = 5
COVERAGE_GAP_MIN_S = 0.01
# The endoscope's workspace is a few centimetres: a tip sample farther than this from the base
# frame's origin (m) is not a measurement.
MAX_PLAUSIBLE_POSITION_M = 1.0
# The task: a tip path shorter than this (m) never moved; a cut sweeping fewer degrees than this
# around a removed tumor was not made (full runs sweep ~359 deg; the margin is what the filter
# may take off the closing of the loop).
MIN_PATH_LENGTH_M = 1e-4
MIN_SWEPT_DEGREES = 330.0
# m: a progress run's tip this close to the path's end has finished it
PROGRESS_END_TOLERANCE_M = 0.05e-3
# s: a progress run's tip that came no further for this long was held (not merely slow)
PROGRESS_STALL_S = 2.0
# Points x segments evaluated at once when measuring the distance to the reference path.
_DISTANCE_BLOCK = 1_000_000
STRING_TYPE = 'std_msgs/msg/String'
DIAGNOSTICS_TYPE = 'diagnostic_msgs/msg/DiagnosticArray'
PARAMETER_EVENT_TYPE = 'rcl_interfaces/msg/ParameterEvent'
# Topics verification decodes whole; the others are only counted (and their stamps read).
DECODED_TOPICS = (
    *SIGNAL_TOPICS,  # /scenario, /ee_pose, the velocities, /reference and /reference_path
    DIAGNOSTICS,  # ~1 message per node per second: the plant's reports name its disturbance
    PARAMETER_EVENTS,  # declarations at startup, then one per `ros2 param set`
)
# A contract topic whose publisher is this is published by every node (each with its own clock).
EVERY_NODE = '*'
# How each message of a topic with several publishers names its publisher (see
# _publisher_stamps): /diagnostics by the DiagnosticStatus names and hardware ids it carries,
# /parameter_events by its node.
PUBLISHER_NAMED_TOPICS = (DIAGNOSTICS, PARAMETER_EVENTS)
# TopicCompleteness.stamp_source: header (leading) stamps, one publisher's or checked per
# publisher, or record times (no stamp, or several publishers the bag does not tell apart).
STAMPS_HEADER = 'header'
STAMPS_PER_PUBLISHER = 'header, per publisher'
STAMPS_RECORD = 'record'
# The plant publishes these with the stamp of each tick: the earliest is the run's start.
PLANT_TICK_TOPICS = (EE_POSE, EE_TWIST, JOINT_STATES, CLOCK)
STATUS_NAME_PREFIX = 'esd_ros/'   # a node's DiagnosticStatus name: the prefix and its name
PLANT_STATUS_NAME = STATUS_NAME_PREFIX + ENDOSCOPE_PLANT
CONTROLLER_STATUS_NAME = STATUS_NAME_PREFIX + VELOCITY_CONTROLLER
FILTER_STATUS_NAME = STATUS_NAME_PREFIX + SAFETY_FILTER
FILTER_RULE_KEY = 'constraints'    # the safety filter's QP rows rule, in its /diagnostics
GAINS_KEY = 'kd'               # the velocity controller's gains, in /diagnostics and a parameter
MODE_KEY = 'mode'
INPUT_TIMEOUT_KEY = 'input_timeout_s'
DISTURBANCE_KEY = 'disturbance'
DISTURBANCE_BOUND_KEY = 'disturbance_torque_bound'
PLANT_RATE_KEY = 'rate_hz'
FINAL_TICK_KEY = 'final_tick'
UNTIL_STOPPED = '-'          # the plant's final_tick when it runs until stopped
DROPPED_PERIODS_KEY = 'dropped_periods'
# Fault counters the nodes report in /diagnostics; the largest value seen is reported per node.
FAULT_KEYS = ('foreign_messages', 'brake_ticks', 'rejected_inputs')
ALPHA_PARAMETER = 'alpha'
# rcl_interfaces/ParameterValue.type (ParameterType.msg).
PARAMETER_BOOL, PARAMETER_INTEGER, PARAMETER_DOUBLE, PARAMETER_STRING = 1, 2, 3, 4
PARAMETER_ARRAY_FIELDS = {
    5: 'byte_array_value', 6: 'bool_array_value', 7: 'integer_array_value',
    8: 'double_array_value', 9: 'string_array_value',
}


# --- Verdict ------------------------------------------------------------------------------------


class Verdict(enum.Enum):
    """What a bag certifies, in increasing severity (the report's verdict is the strictest)."""

    SAFE = 'SAFE'
    TASK_NOT_DONE = 'TASK_NOT_DONE'    # safe, but the tip never moved or the cut was not made
    INCOMPLETE = 'INCOMPLETE'          # the samples do not cover the run the bag claims
    UNVERIFIABLE = 'UNVERIFIABLE'      # the evidence cannot be trusted as it stands
    UNSAFE = 'UNSAFE'                  # a judged sample violates a constraint

    @property
    def exit_code(self) -> int:
        """:return: the exit status of `esd verify` for this verdict."""
        return VERDICT_EXIT_CODES[self]

    @property
    def rank(self) -> int:
        """:return: the severity, 0 for SAFE."""
        return VERDICT_ORDER.index(self)


VERDICT_ORDER = tuple(Verdict)
VERDICT_EXIT_CODES = {
    Verdict.SAFE: EXIT_SAFE,
    Verdict.TASK_NOT_DONE: EXIT_TASK_NOT_DONE,
    Verdict.INCOMPLETE: EXIT_INCOMPLETE,
    Verdict.UNVERIFIABLE: EXIT_UNVERIFIABLE,
    Verdict.UNSAFE: EXIT_UNSAFE,
}


@dataclass(frozen=True)
class Finding:
    """One reason the verdict is not SAFE: the verdict it calls for at least, and why."""

    verdict: str                   # a Verdict value
    reason: str


def _finding(verdict: Verdict, reason: str) -> Finding:
    return Finding(verdict.value, reason)


def strictest(findings: Sequence[Finding]) -> Verdict:
    """
    Take the strictest verdict findings call for.

    :param findings: the findings.
    :return: the most severe of their verdicts, SAFE when there is none.
    """
    return max((Verdict(item.verdict) for item in findings), key=lambda v: v.rank,
               default=Verdict.SAFE)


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
    min_time: float | None         # s since the run's start
    violations: int                # enforced samples with h < -tolerance
    kind: str = REPORT_KINDS[BarrierKind.KEEP_OUT]   # report_kind() of the barrier
    first_enforced_time: float | None = None  # s: 0 for tumors, entry into a depth shell
    cbf_condition: CbfConditionReport | None = None
    command_condition: CommandConditionReport | None = None
    # When the barrier is enforced; the text report says when a latched one was entered. Not in
    # to_dict(): the JSON keys are a contract, and its kind already tells the rule.
    latch: LatchRule = LatchRule.ALWAYS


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
class ConservatismReport:
    ticks: int                     # /safe_twist samples paired with a /desired_twist
    active_ticks: int              # ||xs' - xd'|| > tolerance
    active_fraction: float
    active_time: float             # s
    tolerance: float               # m/s
    integrated_deviation: float | None   # m s, integral of ||x - p_ref|| over the active ticks
    mean_active_deviation: float | None  # m, that integral / active time
    reference_source: str | None   # '/reference' or 'scenario'
    pairing: str = PAIRED_BY_EQUAL_STAMPS   # or PAIRED_WITH_LATEST_DESIRED (realtime)
    safe_samples: int | None = None  # /safe_twist samples (PAIRED_WITH_LATEST_DESIRED)
    max_age: float | None = None   # s, the oldest /desired_twist paired (the filter's timeout)


@dataclass(frozen=True)
class RecordingLoss:
    """Messages a node sent on a topic that the bag does not hold (from its final report)."""

    topic: str
    sent: int
    recorded: int


@dataclass(frozen=True)
class TopicCompleteness:
    topic: str
    type_name: str
    messages: int
    stamp_source: str              # STAMPS_HEADER, STAMPS_PER_PUBLISHER or STAMPS_RECORD
    record_backsteps: int          # record times going backwards
    stamp_backsteps: int | None    # header stamps going backwards (None: not checked)
    duplicate_stamps: int          # of the stamps checked (per publisher when so checked)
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
    # From the nodes' final /diagnostics reports (what each sent per topic): the topics whose
    # sent counts are known, what the bag lacks of them, and the nodes that reported sent
    # counts but no final report (stopped without one: their last messages are not counted).
    accounted_topics: tuple[str, ...] = ()
    losses: tuple[RecordingLoss, ...] = ()
    unaccounted_nodes: tuple[str, ...] = ()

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
        """:return: not truncated, monotonic, no gap on a plant-rate topic, nothing lost."""
        return (not self.truncated and self.monotonic and not self.losses
                and all(topic.gaps == 0 for topic in self.topics))


@dataclass(frozen=True)
class SampleCheckReport:
    """/ee_pose samples that cannot be judged (never silently dropped)."""

    samples: int                   # /ee_pose messages
    judged: int                    # finite positions within MAX_PLAUSIBLE_POSITION_M
    non_finite: int                # a NaN or infinite coordinate
    non_finite_first_time: float | None   # s since the run's start
    implausible: int               # finite, farther than MAX_PLAUSIBLE_POSITION_M from the base
    implausible_first_time: float | None
    stamp_backsteps: int           # stamped at or before the sample recorded before (or < 0)
    stamp_backstep_first_time: float | None

    @property
    def problems(self) -> list[str]:
        """:return: one line per kind of sample that cannot be trusted."""
        lines = []
        for count, what, first in (
            (self.non_finite, 'non-finite (NaN or inf) positions', self.non_finite_first_time),
            (self.implausible, f'positions farther than {MAX_PLAUSIBLE_POSITION_M:g} m from '
             'the base', self.implausible_first_time),
            (self.stamp_backsteps, 'stamps at or before the sample recorded before them',
             self.stamp_backstep_first_time),
        ):
            if count:
                lines.append(f'{count} of {self.samples} {EE_POSE} samples have {what}, '
                             f'first at t = {first:.3f} s')
        return lines


@dataclass(frozen=True)
class CoverageReport:
    """Whether the judged /ee_pose samples cover the run the bag claims."""

    claimed_duration: float | None  # s; None: the run claims no length (realtime until stopped)
    duration_source: str
    run_start_source: str          # the topic whose first stamp is the run's start
    first_time: float | None       # s since the run's start, first judged sample
    last_time: float | None        # s
    plant_period: float | None     # s
    period_source: str             # '/diagnostics rate_hz' or '/ee_pose median step'
    sample_period: float | None    # s, median step of the judged /ee_pose stamps
    tolerance: float               # s: the largest allowed gap, start and end offset
    gaps: int                      # intervals longer than the tolerance
    largest_gap: float | None      # s, longest interval between judged samples
    largest_gap_time: float | None  # s, where it starts
    dropped_periods: int           # periods the plant reports it skipped (its clock jumped)
    problems: tuple[str, ...] = ()

    @property
    def complete(self) -> bool:
        """:return: True when nothing of the claimed run is missing."""
        return not self.problems


@dataclass(frozen=True)
class TaskReport:
    """Whether the run did its job: the tip moved and every removed tumor was cut around."""

    path_length: float             # m, along the judged /ee_pose samples
    min_path_length: float         # m
    min_swept_degrees: float       # deg, per removed tumor
    problems: tuple[str, ...] = ()

    @property
    def done(self) -> bool:
        """:return: True when the tip moved and every cut was made."""
        return not self.problems


@dataclass(frozen=True)
class IntegrityReport:
    """What the MCAP file's CRCs say (see :class:`esd_ros.bags.reader.Integrity`)."""

    chunks: int
    chunks_with_crc: int
    data_sections: int
    data_sections_with_crc: int
    description: str
    problems: tuple[str, ...] = ()

    @classmethod
    def from_integrity(cls, integrity: Integrity) -> IntegrityReport:
        """
        Copy what a read found.

        :param integrity: the reader's record of one pass.
        :return: the report.
        """
        return cls(integrity.chunks, integrity.chunks_with_crc, integrity.data_sections,
                   integrity.data_sections_with_crc, integrity.describe(),
                   tuple(integrity.problems))


@dataclass(frozen=True)
class ParameterEventRecord:
    """One parameter of a recorded rcl_interfaces/ParameterEvent."""

    stamp_ns: int                  # the event's stamp (its record time when unstamped)
    node: str                      # as recorded, e.g. '/safety_filter'
    name: str
    value: str                     # the new value, as text
    number: float | None           # the new value of an integer or double parameter
    declared: bool                 # new_parameters (declared), not changed_parameters
    deleted: bool = False


@dataclass(frozen=True)
class ParameterChange:
    """A parameter set while the node ran, as recorded on /parameter_events."""

    node: str
    name: str
    old: str | None                # None: not known from the bag
    new: str
    time: float                    # s since the run's start
    declared: bool = False         # the declaration, when it differs from the scenario's value

    def describe(self) -> str:
        """:return: e.g. 'alpha 0.4 -> 1 at t = 3.000 s by /safety_filter'."""
        change = f'{self.old} -> {self.new}' if self.old is not None else f'set to {self.new}'
        how = ' (declared)' if self.declared else ''
        return f'{self.name} {change} at t = {self.time:.3f} s by {self.node}{how}'


@dataclass(frozen=True)
class ScenarioCandidate:
    """One scenario the run was judged against (several when the bag's /scenario conflict)."""

    label: str                     # e.g. "/scenario #1 (record time 0.000 s)"
    scenario: str                  # its name
    verdict: str
    min_value: float | None        # m, min h over every enforced constraint
    violations: int


@dataclass(frozen=True)
class RecordingFacts:
    """What the bag says about the run apart from the tip and the scenario."""

    run_start_ns: int | None = None        # earliest stamp of PLANT_TICK_TOPICS
    run_start_source: str = EE_POSE
    plant_rate_hz: float | None = None     # the plant's /diagnostics rate_hz
    until_stopped: bool = False            # the plant reported no final tick
    dropped_periods: int = 0               # the largest the plant reported
    parameter_events: tuple[ParameterEventRecord, ...] = ()
    parameter_events_recorded: bool = False
    run_mode: str | None = None            # the plant's /diagnostics mode (a RunMode value)
    # Per DiagnosticStatus name, the input_timeout_s the node reported (realtime nodes do).
    input_timeouts: dict[str, float] = field(default_factory=dict)
    # Every distinct kd the velocity controller reported (/diagnostics) or was set to
    # (/parameter_events), in order: Theorem 3's model constants are for these gains.
    controller_gains: tuple[Gains, ...] = ()
    controller_gains_source: str = ''      # the topics they were read from
    filter_rule: str | None = None          # the safety filter's constraints rule, if reported

    def input_timeout_ns(self, node: str) -> int:
        """
        Give the input timeout a node ran with.

        :param node: a node of the registry, e.g. 'safety_filter'.
        :return: its reported input timeout, else the default one (ns).
        """
        seconds = self.input_timeouts.get(STATUS_NAME_PREFIX + node, DEFAULT_INPUT_TIMEOUT_S)
        return round(seconds * NS_PER_S)


@dataclass(frozen=True)
class VerificationReport:
    source: str
    scenario: str
    samples: int
    duration: float                # s covered by the judged samples
    tolerance: float               # m
    constraints: tuple[ConstraintReport, ...]
    cuts: tuple[CutReport, ...]
    message_counts: dict[str, int]
    alpha: float = DEFAULT_ALPHA   # 1/s, in force at the start (the scenario's, or the default)
    alpha_source: str = 'default'
    scenario_source: str = SCENARIO
    tracking: TrackingReport | None = None
    theorem: TheoremReport | None = None   # Theorem 3's preconditions on this bag
    conservatism: ConservatismReport | None = None
    completeness: CompletenessReport | None = None
    warnings: tuple[str, ...] = field(default_factory=tuple)
    disturbance: str | None = None              # the plant's disturbance SPEC, when recorded
    disturbance_torque_bound: float | None = None  # its ||d||_inf (N | N m)
    namespace: str | None = None   # the graph's ROS namespace, when not the root
    sample_check: SampleCheckReport | None = None
    coverage: CoverageReport | None = None
    task: TaskReport | None = None
    integrity: IntegrityReport | None = None
    scenario_candidates: tuple[ScenarioCandidate, ...] = ()
    parameter_changes: tuple[ParameterChange, ...] = ()
    faults: dict[str, dict[str, float]] = field(default_factory=dict)
    findings: tuple[Finding, ...] = ()

    @property
    def safe(self) -> bool:
        """:return: True when samples were judged and none violates (the safety part only)."""
        judged = self.sample_check.judged if self.sample_check is not None else self.samples
        return judged > 0 and all(c.violations == 0 for c in self.constraints)

    @property
    def truncated(self) -> bool:
        """:return: whether the bag was cut short (what was read is judged)."""
        return self.completeness is not None and self.completeness.truncated

    @property
    def verdict(self) -> Verdict:
        """:return: the strictest verdict the findings call for (SAFE when there is none)."""
        return strictest(self.findings)

    @property
    def reasons(self) -> list[str]:
        """:return: every finding's reason, the most severe first."""
        ordered = sorted(self.findings, key=lambda item: -Verdict(item.verdict).rank)
        return [item.reason for item in ordered]

    @property
    def exit_code(self) -> int:
        """:return: 0 SAFE, 1 UNSAFE, 4 INCOMPLETE, 5 UNVERIFIABLE, 6 TASK_NOT_DONE."""
        return self.verdict.exit_code

    def to_dict(self) -> dict[str, Any]:
        """:return: a JSON-able dict (non-finite numbers as None), with the verdict."""
        data = asdict(self)
        for constraint in data['constraints']:
            del constraint['latch']
        data['safe'] = self.safe
        data['verdict'] = self.verdict.value
        data['exit_code'] = self.exit_code
        data['reasons'] = self.reasons
        data['truncated'] = self.truncated
        if self.completeness is not None:
            data['completeness']['monotonic'] = self.completeness.monotonic
            data['completeness']['complete'] = self.completeness.complete
        if self.coverage is not None:
            data['coverage']['complete'] = self.coverage.complete
        if self.task is not None:
            data['task']['done'] = self.task.done
        if self.sample_check is not None:
            data['sample_check']['problems'] = self.sample_check.problems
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
    times: np.ndarray, values: np.ndarray, enforced: np.ndarray, alpha: float | np.ndarray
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
    :param alpha: CBF gain (1/s): one value, or (N,) the gain in force at each sample (an
        interval is judged with the gain at its start).
    :return: the report (intervals where both ends are enforced).
    """
    dt = np.diff(times)
    pairs = enforced[:-1] & enforced[1:] & (dt > 0.0)
    if not np.any(pairs):
        return CbfConditionReport(0, CBF_TOLERANCE_FLOOR, 0.0, 0, None, None)
    h0, h1, step = values[:-1][pairs], values[1:][pairs], dt[pairs]
    if np.ndim(alpha):
        alpha = np.asarray(alpha, dtype=float)[:-1][pairs]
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
        tolerance=float(np.median(bound) * float(np.median(step)) ** 2 + CBF_TOLERANCE_FLOOR),
        max_h_second_derivative=second,
        violations=int(np.sum(residual < -tolerance)),
        worst_residual=float(residual[worst]),
        worst_time=float(times[:-1][pairs][worst]),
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


def report_kind(barrier: Barrier) -> str:
    """
    Name a barrier's kind as the report does.

    :param barrier: a barrier of the safe set.
    :return: ``'tumor'`` for a keep-out barrier, ``'depth'`` for a keep-in one (the JSON
        report's ``kind``, unchanged since the constraints were only those two).
    """
    return REPORT_KINDS[barrier.kind]


def _command_condition(
    safe_set: SafeSet,
    stamps: np.ndarray,
    times: np.ndarray,
    positions: np.ndarray,
    values: np.ndarray,
    enforced: np.ndarray,
    safe: TimeSeries,
    alpha: np.ndarray,
) -> list[CommandConditionReport]:
    has, velocities = safe.at(stamps)
    reports = []
    for column, barrier in enumerate(safe_set.barriers):
        mask = has & enforced[:, column]
        gradient = barrier.gradients(positions[mask])
        residual = (np.einsum('ij,ij->i', gradient, velocities[enforced[has, column]])
                    + alpha[mask] * values[mask, column])
        worst_value: float | None = None
        worst_time: float | None = None
        if residual.size:
            worst = int(np.argmin(residual))
            worst_value, worst_time = float(residual[worst]), float(times[mask][worst])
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
        integrated, mean = _weighted_deviation(deviation, weights)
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


def _conservatism_latest(
    scenario: Scenario,
    start_ns: int,
    tip_ns: np.ndarray,
    positions: np.ndarray,
    signals: RunSignals,
    max_age_ns: int,
) -> ConservatismReport | None:
    """
    Measure filter activity where no two topics share a stamp (realtime).

    Each /safe_twist is paired with the /desired_twist the filter used: the latest one at or
    before it, at most ``max_age_ns`` older (an older one the filter does not use: it holds zero
    velocity). On a loaded machine the filter may not have received that one yet and filtered
    an earlier one (measured: on 177 of the 382 nominal ticks of a 7 s run at 1 kHz), so a tick
    is active when the /safe_twist differs from every /desired_twist of that timeout window
    (a nominal tick passes the one it used through bit for bit). A command is in force until the
    next; the deviation while active is that of the latest tip sample and /reference at or
    before it.

    :param scenario: the scenario (its path when there is no /reference).
    :param start_ns: the run's start (ns).
    :param tip_ns: (N,) the judged /ee_pose stamps, increasing (ns).
    :param positions: (N, 3) their positions (m).
    :param signals: the recorded signals.
    :param max_age_ns: the safety filter's input timeout (ns).
    :return: the report, None without /safe_twist or /desired_twist.
    """
    if signals.safe_velocity is None or signals.desired_velocity is None:
        return None
    safe, desired = signals.safe_velocity, signals.desired_velocity
    latest = latest_at_or_before(safe.stamps_ns, desired.stamps_ns, max_age_ns)
    paired = latest >= 0
    # The earliest /desired_twist of each window (at most max_age_ns before the /safe_twist).
    earliest = np.searchsorted(desired.stamps_ns, safe.stamps_ns - max_age_ns, side='left')
    closest = np.full(len(safe), np.inf)
    for back in range(int(np.max(latest - earliest + 1, initial=0))):
        candidate = latest - back
        inside = paired & (candidate >= earliest)
        distance = np.linalg.norm(safe.values[inside] - desired.values[candidate[inside]],
                                  axis=1)
        closest[inside] = np.minimum(closest[inside], distance)
    active = paired & (closest > FILTER_ACTIVE_TOLERANCE)
    times = safe.seconds(start_ns)
    steps = np.diff(times)
    durations = np.append(steps, float(np.median(steps)) if steps.size else 0.0)
    integrated = mean = None
    source = None
    if np.any(active):
        stamps = safe.stamps_ns[active]
        tip_index = latest_at_or_before(stamps, tip_ns, max_age_ns)
        if signals.reference is not None:
            has_reference, reference = signals.reference.latest(stamps, max_age_ns)
            source = REFERENCE
        else:
            path = CutPlanner(scenario).path
            has_reference = np.ones(len(stamps), dtype=bool)
            reference = np.array([path.sample(float(t))[0] for t in times[active]])
            source = 'scenario'
        found = (tip_index >= 0) & has_reference
        deviation = np.linalg.norm(positions[tip_index[found]]
                                   - reference[found[has_reference]], axis=1)
        weights = durations[active][found]
        integrated, mean = _weighted_deviation(deviation, weights)
    ticks = int(paired.sum())
    return ConservatismReport(
        ticks=ticks,
        active_ticks=int(active.sum()),
        active_fraction=float(active.sum()) / ticks if ticks else 0.0,
        active_time=float(durations[active].sum()),
        tolerance=FILTER_ACTIVE_TOLERANCE,
        integrated_deviation=integrated,
        mean_active_deviation=mean,
        reference_source=source,
        pairing=PAIRED_WITH_LATEST_DESIRED,
        safe_samples=len(safe),
        max_age=max_age_ns / NS_PER_S,
    )


def _stamped_apart(facts: RecordingFacts, signals: RunSignals, tip_ns: np.ndarray) -> bool:
    """
    Tell whether the nodes stamped their outputs with their own clocks (realtime).

    :param facts: what the bag says of the run (the plant's recorded mode).
    :param signals: the recorded signals.
    :param tip_ns: the /ee_pose stamps.
    :return: the plant's recorded mode is realtime; without one, some /safe_twist is stamped
        at no plant tick (in lockstep each is stamped with the tick it was computed for).
    """
    if facts.run_mode is not None:
        return facts.run_mode == RunMode.REALTIME.value
    safe = signals.safe_velocity
    if safe is None or not len(safe):
        return False
    return not bool(np.all(np.isin(safe.stamps_ns, tip_ns)))


# --- Judging a trajectory -----------------------------------------------------------------------


def _screen_samples(
    stamps_ns: np.ndarray, positions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return masks of non-finite, implausibly far and out-of-order samples (recording order)."""
    non_finite = ~np.all(np.isfinite(positions), axis=1)
    with np.errstate(invalid='ignore', over='ignore'):
        far = np.linalg.norm(np.where(non_finite[:, None], 0.0, positions), axis=1)
    implausible = ~non_finite & (far > MAX_PLAUSIBLE_POSITION_M)
    previous = np.maximum.accumulate(stamps_ns)[:-1] if stamps_ns.size else stamps_ns
    backsteps = stamps_ns < 0
    backsteps[1:] |= stamps_ns[1:] <= previous
    return non_finite, implausible, backsteps


def _first_time(stamps_ns: np.ndarray, mask: np.ndarray, start_ns: int) -> float | None:
    """:return: the time (s since start) of the first sample in mask, in recording order."""
    if not np.any(mask):
        return None
    return float(stamps_ns[int(np.argmax(mask))] - start_ns) / NS_PER_S


def _is_filter_alpha(event: ParameterEventRecord) -> bool:
    node = event.node.rsplit('/', 1)[-1]
    return (node == SAFETY_FILTER and event.name == ALPHA_PARAMETER and not event.deleted
            and event.number is not None and math.isfinite(event.number) and event.number > 0.0)


def alpha_in_force(
    stamps_ns: np.ndarray,
    initial: float,
    events: Sequence[tuple[int, float]],
    period_ns: int = 0,
) -> np.ndarray:
    """
    Give the CBF gain the safety filter used at each sample.

    A parameter set takes effect on the filter's next tick, and its event is stamped with the
    node clock at the set: a sample stamped after the event used the new value. Which value the
    ticks within one period before the event (and at it) used depends on when in the tick the
    set came; for those samples the larger gain is taken (``h' >= -alpha h`` is then the weaker
    condition, so a change is never mistaken for a broken promise).

    :param stamps_ns: (N,) sample stamps (ns).
    :param initial: the gain before the first event (1/s).
    :param events: (stamp ns, gain) of the filter's alpha declarations and changes.
    :param period_ns: the plant period (ns): how far before an event a tick is ambiguous.
    :return: (N,) gains (1/s).
    """
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    if not events:
        return np.full(len(stamps_ns), float(initial))
    event_stamps = np.array([stamp for stamp, _ in events], dtype=np.int64)
    order = np.argsort(event_stamps, kind='stable')
    event_stamps = event_stamps[order]
    values = np.concatenate(([float(initial)], np.array([v for _, v in events])[order]))
    before = values[np.searchsorted(event_stamps, stamps_ns, side='left')]
    after = values[np.searchsorted(event_stamps, stamps_ns + int(period_ns), side='right')]
    return np.maximum(before, after)


def _parameter_changes(
    events: Sequence[ParameterEventRecord], alpha: float, start_ns: int
) -> list[ParameterChange]:
    """List the recorded parameter changes (and an alpha declared unlike the scenario's)."""
    last: dict[tuple[str, str], str] = {}
    changes = []
    for event in events:
        key = (event.node, event.name)
        time = (event.stamp_ns - start_ns) / NS_PER_S
        previous = last.get(key)
        if previous is None and _is_filter_alpha(event):
            previous = f'{alpha:g}'
        if event.deleted:
            changes.append(ParameterChange(event.node, event.name, last.pop(key, None),
                                           'deleted', time))
            continue
        last[key] = event.value
        if event.declared:
            if _is_filter_alpha(event) and event.number != alpha:
                changes.append(ParameterChange(event.node, event.name, previous, event.value,
                                               time, declared=True))
            continue
        changes.append(ParameterChange(event.node, event.name, previous, event.value, time))
    return changes


def _coverage(
    stamps_ns: np.ndarray,
    start_ns: int,
    start_source: str,
    scenario: Scenario,
    planner: CutPlanner,
    facts: RecordingFacts,
) -> CoverageReport:
    """Judge whether the judged samples (sorted stamps) cover the run the bag claims."""
    if scenario.duration is not None:
        claimed, claim = float(scenario.duration), f'{SCENARIO} duration'
    elif facts.until_stopped:
        claimed = None
        claim = (f'no length claimed: no duration in {SCENARIO}, the plant ran until stopped '
                 f'({FINAL_TICK_KEY} {UNTIL_STOPPED})')
    else:
        claimed, claim = planner.duration, "the planner's default (path time + 2 s)"
    unique = np.unique(stamps_ns)
    steps = np.diff(unique) / NS_PER_S
    sample_period = float(np.median(steps)) if steps.size else None
    period: float | None
    if facts.plant_rate_hz:
        period, period_source = 1.0 / facts.plant_rate_hz, f'{DIAGNOSTICS} {PLANT_RATE_KEY}'
    else:
        period, period_source = sample_period, f'{EE_POSE} median step'
    allowed = max(COVERAGE_GAP_PERIODS * period, COVERAGE_GAP_MIN_S) if period else \
        COVERAGE_GAP_MIN_S
    problems: list[str] = []
    first = last = largest = largest_at = None
    gaps = 0
    if unique.size == 0:
        problems.append(f'no {EE_POSE} sample can be judged')
    else:
        first = float(unique[0] - start_ns) / NS_PER_S
        last = float(unique[-1] - start_ns) / NS_PER_S
        if first > allowed:
            problems.append(f'{EE_POSE} starts at t = {first:.3f} s: the run started at the '
                            f'first {start_source} stamp')
        if claimed is not None and last < claimed - allowed:
            problems.append(f'{EE_POSE} covers {first:.3f}-{last:.3f} s of {claimed:.3f} s '
                            f'({claim})')
        if steps.size:
            index = int(np.argmax(steps))
            largest = float(steps[index])
            largest_at = float(unique[index] - start_ns) / NS_PER_S
            long = steps[steps > allowed]
            gaps = int(long.size)
            missing = int(np.sum(np.round(long / period)) - long.size) if period else 0
            if gaps and missing > facts.dropped_periods:
                more = f' ({gaps} gaps longer than {allowed:.3f} s)' if gaps > 1 else ''
                problems.append(f'gap of {largest:.3f} s at t = {largest_at:.3f} s in '
                                f'{EE_POSE}{more}')
        if (facts.plant_rate_hz and sample_period is not None and period is not None
                and sample_period > (1.0 + PLANT_RATE_MATCH) * period):
            problems.append(f'{EE_POSE} at {1.0 / sample_period:.1f} Hz, the plant ran at '
                            f'{facts.plant_rate_hz:.1f} Hz ({period_source}): most of its '
                            'samples are not in the bag')
    return CoverageReport(
        claimed_duration=claimed,
        duration_source=claim,
        run_start_source=start_source,
        first_time=first,
        last_time=last,
        plant_period=period,
        period_source=period_source,
        sample_period=sample_period,
        tolerance=allowed,
        gaps=gaps,
        largest_gap=largest,
        largest_gap_time=largest_at,
        dropped_periods=facts.dropped_periods,
        problems=tuple(problems),
    )


def progress_stall(planner: CutPlanner, times: np.ndarray, progress: np.ndarray) -> str:
    """
    Say why a progress run's tip did not get to the end of the path.

    :param planner: the run's planner (its path).
    :param times: (N,) sample times (s).
    :param progress: (N,) the tip's progress along the path (m, :func:`tip_progress`).
    :return: where its progress stopped, and whether it was still moving at the end.
    """
    path = planner.path
    if not progress.size:
        return 'no tip sample'
    last = float(progress[-1])
    if last >= path.length - PROGRESS_END_TOLERANCE_M:
        return f'the tip reached the end of the path ({path.length * MM_PER_M:.3f} mm)'
    moving = np.flatnonzero(progress < last - PROGRESS_END_TOLERANCE_M)
    since = float(times[moving[-1] + 1]) if moving.size else float(times[0])
    where = (f'the tip got {last * MM_PER_M:.3f} of {path.length * MM_PER_M:.3f} mm along the '
             'path')
    if float(times[-1]) - since >= PROGRESS_STALL_S:
        return (f'{where}, and came no further from t = {since:.3f} s to the end '
                f'({float(times[-1]):.3f} s): held against a margin, the reference (at most '
                f'{DEFAULT_PROGRESS_LEAD_M * MM_PER_M:g} mm ahead) could not pull it on')
    return f'{where}, still advancing when the run ended: the run was too short'


def _task(positions: np.ndarray, cuts: Sequence[CutReport], *,
          progress_note: str | None = None) -> TaskReport:
    """Judge whether the tip moved and every removed tumor was cut around."""
    length = float(np.sum(np.linalg.norm(np.diff(positions, axis=0), axis=1))) \
        if len(positions) > 1 else 0.0
    problems = []
    if length < MIN_PATH_LENGTH_M:
        problems.append(f'the tip never moved: its path is {length * MM_PER_M:.4f} mm long '
                        f'(at least {MIN_PATH_LENGTH_M * MM_PER_M:g} mm expected)')
    for cut in cuts:
        if not cut.swept_degrees >= MIN_SWEPT_DEGREES:
            problems.append(f'the cut around {cut.tumor} was not made: {cut.swept_degrees:.1f} '
                            f'deg swept (at least {MIN_SWEPT_DEGREES:g} deg expected)'
                            + ('' if progress_note is None else f'; {progress_note}'))
    return TaskReport(length, MIN_PATH_LENGTH_M, MIN_SWEPT_DEGREES, tuple(problems))


def _cuts(
    scenario: Scenario, safe_set: SafeSet, planner: CutPlanner, times: np.ndarray,
    positions: np.ndarray, signals: RunSignals, progress: np.ndarray | None,
) -> list[CutReport]:
    """
    Measure each loop's cut: its samples by time, or (progress run) by the tip's progress.

    :param progress: the tip's progress along the path (m) of a progress run, else None.
    """
    path_points, path_source = planner.path.waypoints, 'scenario'
    if signals.reference_path is not None and len(signals.reference_path):
        path_points, path_source = signals.reference_path, REFERENCE_PATH
    by_label = {barrier.label: barrier for barrier in safe_set.barriers}
    cuts = []
    for window in planner.loop_windows:
        tumor = scenario.tumor(window.tumor)
        if progress is None:
            in_window = (times >= window.start_time) & (times <= window.end_time)
        else:
            # From within the lead of the loop's first point: a first point inside the margin
            # is never reached, and the tip's progress passes it only once it slides on.
            in_window = ((progress >= window.start_arc - DEFAULT_PROGRESS_LEAD_M)
                         & (progress <= window.end_arc))
        relative = positions[in_window] - np.asarray(tumor.center)
        e1, e2, _ = circle_basis(tuple(marking_plane_normal(tumor)))
        angles = np.arctan2(relative @ e2, relative @ e1)
        # The clearance is h of the tumor's margin: what the filter keeps >= 0.
        clearance = by_label[tumor_label(tumor.name)].values(positions[in_window])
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
    return cuts


def _quiet_overflow(function: Callable[..., VerificationReport]) -> Callable[..., Any]:
    """Run an analysis with numpy's overflow and invalid-value warnings off."""
    @functools.wraps(function)
    def quiet(*args: Any, **kwargs: Any) -> VerificationReport:
        # Only /ee_pose is screened sample by sample: a damaged velocity elsewhere overflows to
        # inf, which the report shows as such; numpy's warning would only repeat it on stderr.
        with np.errstate(over='ignore', invalid='ignore'):
            return function(*args, **kwargs)
    return quiet


@_quiet_overflow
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
    recording: RecordingFacts | None = None,
    findings: Sequence[Finding] = (),
) -> VerificationReport:
    """
    Judge a tip trajectory (and whatever else was recorded) against a scenario.

    :param scenario: the scenario that ran.
    :param time_ns: (N,) sample stamps (ns), in recording order.
    :param positions: (N, 3) tip positions (m).
    :param tolerance: violation threshold (m).
    :param source: what is judged, for the report.
    :param message_counts: per-topic message counts, reported as they are.
    :param signals: the optional recorded signals (velocities, reference).
    :param completeness: the bag's completeness, reported as it is.
    :param scenario_source: where the scenario came from.
    :param notes: warnings found before (reading the bag), kept first.
    :param recording: what the bag says of the run besides the tip (start, plant rate,
        parameter events); without it the run starts at the first sample, the plant period is
        the median step and alpha is the scenario's throughout.
    :param findings: findings made before (reading the bag), kept first.
    :return: the report.
    """
    signals = signals or RunSignals()
    facts = recording or RecordingFacts()
    warnings = list(notes)
    all_ns = np.asarray(time_ns, dtype=np.int64).reshape(-1)
    all_positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    non_finite, implausible, backsteps = _screen_samples(all_ns, all_positions)
    judged = ~(non_finite | implausible)
    order = np.argsort(all_ns[judged], kind='stable')
    time_ns = all_ns[judged][order]
    positions = all_positions[judged][order]
    start_ns, start_source = (int(time_ns[0]), EE_POSE) if time_ns.size else \
        (int(all_ns.min()) if all_ns.size else 0, EE_POSE)
    if facts.run_start_ns is not None and (not time_ns.size or facts.run_start_ns < start_ns):
        start_ns, start_source = facts.run_start_ns, facts.run_start_source
    times = (time_ns - start_ns) / NS_PER_S
    sample_check = SampleCheckReport(
        samples=int(all_ns.size),
        judged=int(judged.sum()),
        non_finite=int(non_finite.sum()),
        non_finite_first_time=_first_time(all_ns, non_finite, start_ns),
        implausible=int(implausible.sum()),
        implausible_first_time=_first_time(all_ns, implausible, start_ns),
        stamp_backsteps=int(backsteps.sum()),
        stamp_backstep_first_time=_first_time(all_ns, backsteps, start_ns),
    )

    alpha = float(scenario.alpha) if scenario.alpha is not None else DEFAULT_ALPHA
    alpha_source = 'scenario' if scenario.alpha is not None else 'default'
    # _is_filter_alpha keeps only events with a finite number.
    alpha_events = [(event.stamp_ns, float(event.number or 0.0))
                    for event in facts.parameter_events if _is_filter_alpha(event)]
    steps = np.diff(np.unique(time_ns))
    period_ns = (round(NS_PER_S / facts.plant_rate_hz) if facts.plant_rate_hz
                 else int(np.median(steps)) if steps.size else 0)
    alphas = alpha_in_force(time_ns, alpha, alpha_events, period_ns)
    if alpha_events:
        alpha_source += (f', then as {SAFETY_FILTER} declared or set it ({len(alpha_events)} '
                         f'{PARAMETER_EVENTS} events)')
    elif recording is not None and not facts.parameter_events_recorded:
        alpha_source += f'; no {PARAMETER_EVENTS} in the bag: assumed constant'
    safe_set = SafeSet.from_scenario(scenario)
    values = safe_set.values(positions) if len(positions) else np.zeros((0, safe_set.size))
    enforced = activation_mask_over_time(safe_set, values)

    # Realtime: the nodes stamp with their own clocks, so no two topics share a stamp; each
    # output is paired with the latest input at or before it, within the node's input timeout.
    realtime = _stamped_apart(facts, signals, all_ns)
    commands: list[CommandConditionReport | None] = [None] * safe_set.size
    if signals.safe_velocity is not None and len(positions) and realtime:
        # The filter's stamp is its clock, not the /ee_pose it filtered at, and on a loaded
        # machine that is not always the latest one before it (measured: the one before on 576
        # of 1472 ticks of a 1 kHz run): at the wrong pose its promise reads as broken by um/s.
        warnings.append(f"{SAFE_TWIST}: the filter's promise grad h . xs' >= -alpha h is not "
                        f'checked: realtime stamps do not say which {EE_POSE} it was computed at')
    elif signals.safe_velocity is not None and len(positions):
        commands = list(_command_condition(
            safe_set, time_ns, times, positions, values, enforced, signals.safe_velocity, alphas
        ))
    constraints = []
    own: list[Finding] = []
    for column, barrier in enumerate(safe_set.barriers):
        mask = enforced[:, column]
        column_values = values[mask, column]
        min_value: float | None = None
        min_time: float | None = None
        first_time: float | None = None
        if column_values.size:
            index = int(np.argmin(column_values))
            min_value = float(column_values[index])
            min_time = float(times[mask][index])
            first_time = float(times[mask][0])
        command = commands[column]
        if command is not None and command.violations:
            closest_only = ('' if facts.filter_rule != 'closest' else
                            ' (the filter ran with constraints: closest, which promises it only '
                            'for the enforced barrier of smallest h)')
            warnings.append(
                f"{barrier.label}: the safe velocity breaks grad h . xs' >= -alpha h on "
                f'{command.violations} samples (worst {command.worst_residual:.3g} m/s at '
                f't = {command.worst_time:.3f} s){closest_only}'
            )
        violations = int((column_values < -tolerance).sum())
        if violations and min_value is not None:
            own.append(_finding(Verdict.UNSAFE, (
                f'{barrier.label}: {violations} samples with h < -{tolerance:g} m, min '
                f'{min_value * MM_PER_M:.4f} mm at t = {min_time:.3f} s')))
        constraints.append(ConstraintReport(
            label=barrier.label,
            enforced_samples=int(mask.sum()),
            min_value=min_value,
            min_time=min_time,
            violations=violations,
            kind=report_kind(barrier),
            first_enforced_time=first_time,
            cbf_condition=cbf_condition(times, values[:, column], mask, alphas),
            command_condition=command,
            latch=barrier.latch,
        ))
    for problem in sample_check.problems:
        own.append(_finding(Verdict.UNVERIFIABLE, f'{problem}: not judged'))
    if all_ns.size and not sample_check.judged:
        own.append(_finding(Verdict.UNVERIFIABLE,
                            f'none of the {all_ns.size} {EE_POSE} samples can be judged'))

    planner = CutPlanner(scenario)
    # A progress reference reaches each loop when the tip does: its loops are judged by the
    # tip's progress along the path, and a missed cut says where and why the tip stopped.
    progress = (tip_progress(planner.path, positions)
                if scenario.reference is ReferenceMode.PROGRESS else None)
    cuts = _cuts(scenario, safe_set, planner, times, positions, signals, progress)
    progress_note = (progress_stall(planner, times, progress)
                     if progress is not None
                     and any(not cut.swept_degrees >= MIN_SWEPT_DEGREES for cut in cuts)
                     else None)
    task = _task(positions, cuts, progress_note=progress_note)
    coverage = _coverage(time_ns, start_ns, start_source, scenario, planner, facts)
    own.extend(_finding(Verdict.INCOMPLETE, problem) for problem in coverage.problems)
    own.extend(_finding(Verdict.TASK_NOT_DONE, problem) for problem in task.problems)

    tracking = None
    if signals.measured_velocity is not None and signals.safe_velocity is not None:
        largest_alpha = float(alphas.max()) if alphas.size else alpha
        if realtime:
            tracking = velocity_loop_rate(
                signals.measured_velocity, signals.safe_velocity, largest_alpha, period_ns,
                max_age_ns=facts.input_timeout_ns(VELOCITY_CONTROLLER), judge_fit=True)
        else:
            tracking = velocity_loop_rate(signals.measured_velocity, signals.safe_velocity,
                                          largest_alpha, period_ns)
        if tracking.precondition_met is False:
            warnings.append(
                f'velocity loop: lambda {_rate(tracking)} 1/s is not above alpha '
                f'{largest_alpha:g} 1/s: the precondition of Theorem 3 does not hold'
            )
        elif tracking.pairs == 0 and realtime:
            warnings.append(
                f'velocity loop: no three consecutive plant ticks of {EE_TWIST} paired with a '
                f'{SAFE_TWIST} at most {_ms(tracking.max_age)} ms older: lambda not estimated')
        elif tracking.pairs == 0:
            warnings.append(f'velocity loop: no three consecutive plant ticks with {EE_TWIST} '
                            f'and {SAFE_TWIST} (a decimated bag?): lambda not estimated')
        elif tracking.lambda_fit is None:
            warnings.append('velocity loop: no tracking error in the bag: lambda not estimated')
    else:
        warnings.append(f'no {EE_TWIST} or no {SAFE_TWIST}: lambda not estimated')
    theorem = _theorem(safe_set, time_ns, start_ns, positions, values, enforced, signals,
                       alphas, alpha, alpha_source, tracking, period_ns, commands, facts,
                       tolerance, realtime)
    if realtime:
        conservatism = _conservatism_latest(scenario, start_ns, time_ns, positions, signals,
                                            facts.input_timeout_ns(SAFETY_FILTER))
    else:
        conservatism = _conservatism(scenario, time_ns, times, positions, signals)
    if conservatism is None:
        warnings.append(f'no {SAFE_TWIST} or no {DESIRED_TWIST}: filter activity not measured')
    if completeness is not None:
        warnings.extend(_completeness_warnings(completeness))
    return VerificationReport(
        source=source,
        scenario=scenario.name,
        samples=int(all_ns.size),
        duration=float(times[-1]) if times.size else 0.0,
        tolerance=tolerance,
        constraints=tuple(constraints),
        cuts=tuple(cuts),
        message_counts=dict(message_counts or {}),
        alpha=alpha,
        alpha_source=alpha_source,
        scenario_source=scenario_source,
        tracking=tracking,
        theorem=theorem,
        conservatism=conservatism,
        completeness=completeness,
        warnings=tuple(warnings),
        sample_check=sample_check,
        coverage=coverage,
        task=task,
        parameter_changes=tuple(_parameter_changes(facts.parameter_events, alpha, start_ns)),
        findings=(*findings, *own),
    )


def _theorem(
    safe_set: SafeSet,
    time_ns: np.ndarray,
    start_ns: int,
    positions: np.ndarray,
    values: np.ndarray,
    enforced: np.ndarray,
    signals: RunSignals,
    alphas: np.ndarray,
    alpha: float,
    alpha_source: str,
    tracking: TrackingReport | None,
    period_ns: int,
    commands: Sequence[CommandConditionReport | None],
    facts: RecordingFacts,
    tolerance: float,
    realtime: bool,
) -> TheoremReport | None:
    """Judge Theorem 3's preconditions on the judged samples (None: no sample judged)."""
    if not len(positions):
        return None
    largest = float(alphas.max()) if alphas.size else alpha
    source = alpha_source if largest == alpha else f'{alpha_source}; the largest in force'
    if signals.safe_velocity is None:
        condition = safe_velocity_condition(None, f'no {SAFE_TWIST} in the bag')
    elif realtime:
        condition = safe_velocity_condition(None, f'realtime stamps do not say which {EE_POSE} '
                                            'each was computed at')
    else:
        condition = safe_velocity_condition(
            [(item.samples, item.violations) for item in commands if item is not None])
    return judge_theorem(
        safe_set.barriers, time_ns, start_ns, positions, values, enforced,
        measured=signals.measured_velocity,
        safe=signals.safe_velocity,
        alpha=largest,
        alpha_source=source,
        tracking=tracking,
        period_ns=period_ns,
        alphas=alphas,
        gains=facts.controller_gains,
        gains_source=facts.controller_gains_source,
        safe_velocity=condition,
        tolerance=tolerance,
        max_age_ns=facts.input_timeout_ns(VELOCITY_CONTROLLER) if realtime else None,
    )


def _rate(tracking: TrackingReport) -> str:
    value = tracking.judged
    return f'{value:.1f}' if value is not None else 'n/a'


def _completeness_warnings(report: CompletenessReport) -> list[str]:
    warnings = []
    for topic in report.topics:
        backsteps = (topic.stamp_backsteps if topic.stamp_backsteps is not None
                     else topic.record_backsteps)
        if backsteps and topic.stamp_source == STAMPS_PER_PUBLISHER:
            warnings.append(f'{topic.topic}: header stamps go backwards {backsteps} times '
                            "within one publisher's messages")
        elif backsteps:
            warnings.append(f'{topic.topic}: {topic.stamp_source} stamps go backwards '
                            f'{backsteps} times')
        if topic.gaps:
            warnings.append(f'{topic.topic}: {topic.gaps} gaps against the plant rate '
                            f'({topic.missing_ticks} ticks missing, largest '
                            f'{topic.largest_interval:.4f} s)')
    for loss in report.losses:
        warnings.append(f'{loss.topic}: the bag lacks {loss.sent - loss.recorded} of the '
                        f'{loss.sent} messages its publisher sent (its final /diagnostics)')
    if report.unaccounted_nodes:
        warnings.append('no final /diagnostics from ' + ', '.join(report.unaccounted_nodes)
                        + ' (stopped without one): losses of their last messages are not known')
    return warnings


def _keep_policy(reader: BagReader) -> Callable[[TopicInfo], Keep]:
    def keep(info: TopicInfo) -> Keep:
        if info.name in DECODED_TOPICS:
            return Keep.DATA
        return Keep.HEAD if reader.has_leading_stamp(info.type_name) else Keep.NOTHING
    return keep


def _weighted_deviation(deviation: np.ndarray,
                        weights: np.ndarray) -> tuple[float, float | None]:
    """:return: the integral of the deviation over the weights (time) and its mean (None: none)."""
    integrated = float(np.sum(deviation * weights))
    covered = float(weights.sum())
    return integrated, (integrated / covered if covered > 0 else None)


def publisher_order(stamps_ns: np.ndarray, publishers: Sequence[str]) -> tuple[int, int]:
    """
    Check the stamps of a topic several publishers share, each publisher's on its own.

    Each publisher stamps with its own clock, so their messages interleave in any order; only
    one publisher's stamps going backwards (in recording order) is a fault.

    :param stamps_ns: (N,) stamps in recording order (ns).
    :param publishers: (N,) which publisher sent each message.
    :return: (steps backwards, repeated stamps), summed over the publishers.
    :raises ValueError: when the two lengths differ.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    if stamps.size != len(publishers):
        raise ValueError(f'publisher_order: {stamps.size} stamps, {len(publishers)} publishers')
    if stamps.size < 2:
        return 0, 0
    _, codes = np.unique(np.asarray(publishers, dtype=object), return_inverse=True)
    order = np.argsort(codes, kind='stable')      # by publisher, each in recording order
    same = codes[order][1:] == codes[order][:-1]
    steps = np.diff(stamps[order])[same]
    return int(np.sum(steps < 0)), int(np.sum(steps == 0))


def _several_publishers(name: str, info: TopicInfo) -> bool:
    """:return: whether a topic is published by every node, or the bag saw several offers."""
    try:
        every_node = topic_spec(name).publisher == EVERY_NODE
    except KeyError:
        every_node = False
    # rosbag2 records one offered QoS profile per publisher it saw (ours: the recorder's one).
    return every_node or len(info.offered_qos) > 1


def _publisher_stamps(contents: BagContents, name: str) -> tuple[np.ndarray, list[str]] | None:
    """
    Read the stamp and the publisher of every message of a topic that names its publisher.

    :param contents: the bag as read (the topic's messages kept whole).
    :param name: the topic.
    :return: stamps (ns) and publishers in recording order; None when the topic does not name
        them (see PUBLISHER_NAMED_TOPICS) or a message cannot be decoded.
    """
    records = contents.topics[name]
    if name not in PUBLISHER_NAMED_TOPICS or len(records.data) != records.count:
        return None
    stamps: list[int] = []
    publishers: list[str] = []
    for data in records.data:
        try:
            message = contents.deserialize(name, data)
        except BagReadError:
            return None
        if name == DIAGNOSTICS:
            stamp = message.header.stamp
            publisher = ','.join(sorted(f'{status.hardware_id}:{status.name}'
                                        for status in message.status))
        else:
            stamp, publisher = message.stamp, str(message.node)
        stamps.append(int(stamp.sec) * NS_PER_S + int(stamp.nanosec))
        publishers.append(publisher)
    return np.array(stamps, dtype=np.int64), publishers


def completeness_report(
    contents: BagContents,
    plant_period_s: float | None,
    *,
    sent: SentCounts | None = None,
) -> CompletenessReport:
    """
    Count, check the order of and look for gaps in every topic of a read bag.

    Header stamps are checked in recording order: those of a topic with one publisher as one
    sequence, those of a topic several publishers share per publisher when its messages say
    which (/diagnostics, /parameter_events), else not at all (each publisher stamps with its own
    clock). Record times are the recorder's, one sequence whoever published.

    :param contents: the bag as read (heads or whole messages kept for stamped topics).
    :param plant_period_s: the plant period (s), from /ee_pose stamps; None if unknown.
    :param sent: what the nodes reported they sent (their /diagnostics), if known.
    :return: the report.
    """
    topics = []
    reader = contents.reader
    for name in sorted(contents.topics):
        records = contents.topics[name]
        record_times = records.log_times_ns
        whole = records.count > 0 and len(records.data) == records.count
        several = _several_publishers(name, records.info)
        per_publisher = _publisher_stamps(contents, name) if whole and several else None
        source = STAMPS_RECORD
        if per_publisher is not None:
            source = STAMPS_PER_PUBLISHER
            stamps = per_publisher[0]
            backsteps, duplicates = publisher_order(*per_publisher)
        elif whole and not several and reader.has_leading_stamp(records.info.type_name):
            source = STAMPS_HEADER
            stamps = leading_stamps_ns(records.data, topic=name)
        else:
            stamps = record_times
        if source != STAMPS_PER_PUBLISHER:
            steps = np.diff(stamps)
            backsteps, duplicates = int(np.sum(steps < 0)), int(np.sum(steps == 0))
        unique = np.unique(stamps)
        periods = np.diff(unique) / NS_PER_S
        median = float(np.median(periods)) if periods.size else None
        at_rate = bool(
            plant_period_s and median is not None
            and abs(median - plant_period_s) <= PLANT_RATE_MATCH * plant_period_s
        )
        gaps, largest, missing = 0, None, 0
        if at_rate and plant_period_s:
            long = periods[periods > GAP_FACTOR * plant_period_s]
            gaps = int(long.size)
            largest = float(periods.max())
            missing = int(np.sum(np.round(long / plant_period_s) - 1))
        topics.append(TopicCompleteness(
            topic=name,
            type_name=records.info.type_name,
            messages=records.count,
            stamp_source=source,
            record_backsteps=int(np.sum(np.diff(record_times) < 0)),
            stamp_backsteps=None if source == STAMPS_RECORD else backsteps,
            duplicate_stamps=duplicates,
            median_period=median,
            at_plant_rate=at_rate,
            gaps=gaps,
            largest_interval=largest,
            missing_ticks=missing,
        ))
    sent = sent if sent is not None else SentCounts()
    counts = contents.message_counts
    losses = tuple(
        RecordingLoss(topic, count, counts.get(topic, 0))
        for topic, count in sorted(sent.final.items())
        if counts.get(topic, 0) < count and topic not in contents.decimated_topics
    )
    return CompletenessReport(
        layout=contents.layout.value,
        truncated=contents.truncated,
        truncation=contents.truncation,
        plant_rate_hz=1.0 / plant_period_s if plant_period_s else None,
        messages=contents.message_count,
        topics=tuple(topics),
        accounted_topics=tuple(sorted(sent.final)),
        losses=losses,
        unaccounted_nodes=sent.unfinished,
    )


def verify_bag(
    path: Path | str,
    *,
    tolerance: float = SAFETY_TOLERANCE_M,
    scenario: Scenario | None = None,
    namespace: str | None = None,
) -> VerificationReport:
    """
    Verify a recorded run from the bag alone.

    :param path: bag directory or .mcap file (closed, or cut short by a crash).
    :param tolerance: violation threshold (m).
    :param scenario: also judge against this scenario (a file given on the command line): when
        it differs from the bag's /scenario the run is judged against both.
    :param namespace: the graph to judge, for a bag that holds graphs of several namespaces
        (None: the bag's one graph; several without a choice are UNVERIFIABLE).
    :return: the report, judged against the strictest scenario candidate.
    :raises BagReadError: when the bag is unreadable, says nothing of what ran, or has no
        /ee_pose message.
    """
    reader = BagReader(path, namespace=namespace)
    contents = reader.read(_keep_policy(reader))
    damage = ''.join(f' (damaged: {problem})' for problem in contents.integrity.problems[:1])
    notes: list[str] = []
    common: list[Finding] = []
    others = sorted(reader.namespaces - {reader.namespace})
    if others and namespace is None:
        # Two graphs' topics in one bag (two /scenario): which one ran is not the bag's to say.
        common.append(_finding(Verdict.UNVERIFIABLE, (
            f'the bag holds the graphs of {len(others) + 1} namespaces ({reader.namespace}, '
            f'{", ".join(others)}): judged {reader.namespace}; choose with --namespace')))

    try:
        candidates = _scenario_candidates(contents, scenario, common)
    except BagReadError as err:
        raise BagReadError(f'{err}{damage}') from err
    poses = contents.topics.get(EE_POSE)
    if poses is None or not poses.data:
        raise BagReadError(f'{path}: no {EE_POSE} message: nothing to verify{damage}')
    loaded = load_signals(contents)
    tip = loaded.tip_positions
    stamps = loaded.pose_stamps_ns
    diagnostics = _recorded_diagnostics(contents)
    events, events_recorded = _parameter_events(contents, notes)
    run_start, run_start_source = _run_start(contents)
    gains, gains_source = _controller_gains(diagnostics.gains, events)
    facts = RecordingFacts(
        run_start_ns=run_start,
        run_start_source=run_start_source,
        plant_rate_hz=diagnostics.plant_rate_hz,
        until_stopped=diagnostics.until_stopped,
        dropped_periods=diagnostics.dropped_periods,
        parameter_events=tuple(events),
        parameter_events_recorded=events_recorded,
        run_mode=diagnostics.run_mode,
        input_timeouts=diagnostics.input_timeouts,
        controller_gains=gains,
        controller_gains_source=gains_source,
        filter_rule=diagnostics.filter_rule,
    )
    integrity = contents.integrity
    common.extend(_finding(Verdict.UNVERIFIABLE, f'integrity: {problem}')
                  for problem in integrity.problems)
    if contents.truncated:
        common.append(_finding(Verdict.INCOMPLETE, (
            f'TRUNCATED: {contents.truncation}; judged on the {contents.message_count} '
            'messages read')))
    plant_period: float | None
    if diagnostics.plant_rate_hz:
        plant_period = 1.0 / diagnostics.plant_rate_hz
    else:
        unique = np.unique(stamps)
        plant_period = float(np.median(np.diff(unique))) / NS_PER_S if unique.size > 1 else None
    notes.extend(loaded.notes)
    completeness = completeness_report(contents, plant_period, sent=diagnostics.sent)
    reports = [
        verify_trajectory(
            candidate,
            stamps,
            tip,
            tolerance=tolerance,
            source=str(path),
            message_counts=contents.message_counts,
            signals=loaded,
            completeness=completeness,
            scenario_source=label,
            notes=notes,
            recording=facts,
        )
        for label, candidate in candidates
    ]
    report = _strictest_candidate(reports, common)
    return replace(
        report,
        disturbance=diagnostics.disturbance,
        disturbance_torque_bound=diagnostics.disturbance_torque_bound,
        integrity=IntegrityReport.from_integrity(integrity),
        faults=diagnostics.faults,
        namespace=reader.namespace if reader.namespace != ROOT_NAMESPACE else None,
    )


def _strictest_candidate(
    reports: Sequence[VerificationReport], common: Sequence[Finding]
) -> VerificationReport:
    """Keep the report of the strictest scenario, with every candidate's findings."""
    primary = max(reports, key=lambda report: report.verdict.rank)  # the first on a tie
    if len(reports) == 1:
        return replace(primary, findings=(*common, *primary.findings))
    shared = set.intersection(*({item.reason for item in r.findings} for r in reports))
    findings = list(common)
    for item in primary.findings:
        if item.reason in shared:
            findings.append(item)
    summaries = []
    for report in reports:
        findings.extend(
            Finding(item.verdict, f'under {report.scenario_source} ({report.scenario}): '
                    f'{item.reason}')
            for item in report.findings if item.reason not in shared
        )
        minima = [c.min_value for c in report.constraints if c.min_value is not None]
        summaries.append(ScenarioCandidate(
            label=report.scenario_source,
            scenario=report.scenario,
            verdict=report.verdict.value,
            min_value=min(minima) if minima else None,
            violations=sum(c.violations for c in report.constraints),
        ))
    return replace(primary, findings=tuple(findings), scenario_candidates=tuple(summaries))


def _scenario_candidates(
    contents: BagContents, given: Scenario | None, findings: list[Finding]
) -> list[tuple[str, Scenario]]:
    """
    Collect the scenarios to judge against: the one given, and every different /scenario.

    :param contents: the bag as read.
    :param given: the scenario file given, if any.
    :param findings: where a conflict or an unreadable /scenario is added (UNVERIFIABLE).
    :return: (label, scenario) per candidate, the given one first.
    :raises BagReadError: when there is none, or /scenario is not a std_msgs/String.
    """
    records = contents.topics.get(SCENARIO)
    recorded: list[tuple[str, Scenario]] = []
    unreadable: list[str] = []
    if records is not None and records.data:
        if records.info.type_name != STRING_TYPE:
            raise BagReadError(f'{contents.path}: {SCENARIO}: expected {STRING_TYPE}, the bag '
                               f'has {records.info.type_name or "an untyped channel"}')
        count = len(records.data)
        for index, data in enumerate(records.data):
            label = SCENARIO if count == 1 else f'{SCENARIO} #{index + 1} of {count}'
            try:
                text = str(contents.deserialize(SCENARIO, data).data)
                recorded.append(
                    (label, parse_recorded_scenario(text, source=f'{contents.path}:{label}')))
            except (BagReadError, ScenarioError) as err:
                unreadable.append(str(err))
    if not recorded and given is None:
        if unreadable:
            raise BagReadError(unreadable[0])
        raise BagReadError(
            f'{contents.path}: no {SCENARIO} message: the bag does not say what ran '
            '(give the scenario file with --scenario)'
        )
    distinct: list[tuple[str, Scenario]] = []
    for label, candidate in recorded:
        if all(candidate.to_dict() != other.to_dict() for _, other in distinct):
            distinct.append((label, candidate))
    findings.extend(_finding(Verdict.UNVERIFIABLE, f'{problem}: not judged against')
                    for problem in unreadable)
    if len(distinct) > 1:
        names = ', '.join(f'{label}: {candidate.name}' for label, candidate in distinct)
        findings.append(_finding(Verdict.UNVERIFIABLE, (
            f'{len(distinct)} different {SCENARIO} messages ({names}): the run is judged '
            'against each, the strictest verdict kept')))
    if given is None:
        return distinct
    differing = [(label, candidate) for label, candidate in distinct
                 if candidate.to_dict() != given.to_dict()]
    if differing:
        names = ', '.join(f'{label} ({candidate.name})' for label, candidate in differing)
        findings.append(_finding(Verdict.UNVERIFIABLE, (
            f"the scenario given ({given.source}) differs from the bag's {names}: the run is "
            'judged against each, the strictest verdict kept')))
    return [(given.source, given), *differing]


@dataclass(frozen=True)
class SentCounts:
    """What the nodes said they sent, per topic, in their final /diagnostics reports."""

    final: dict[str, int] = field(default_factory=dict)   # topic -> messages sent in all
    unfinished: tuple[str, ...] = ()   # nodes with sent counts but no final report


@dataclass(frozen=True)
class _DiagnosticsFacts:
    disturbance: str | None = None
    disturbance_torque_bound: float | None = None
    plant_rate_hz: float | None = None
    until_stopped: bool = False
    dropped_periods: int = 0
    faults: dict[str, dict[str, float]] = field(default_factory=dict)
    run_mode: str | None = None
    input_timeouts: dict[str, float] = field(default_factory=dict)
    sent: SentCounts = field(default_factory=SentCounts)
    gains: tuple[Gains, ...] = ()     # the velocity controller's kd reports, distinct, in order
    filter_rule: str | None = None    # the safety filter's constraints rule ('all' / 'closest')


def _number(text: str | None) -> float | None:
    try:
        value = float(text) if text is not None else None
    except ValueError:
        return None
    return value if value is not None and math.isfinite(value) else None


def _recorded_diagnostics(contents: BagContents) -> _DiagnosticsFacts:
    """Read what the nodes reported in /diagnostics: the plant's settings, fault counters."""
    records = contents.topics.get(DIAGNOSTICS)
    if records is None or records.info.type_name != DIAGNOSTICS_TYPE:
        return _DiagnosticsFacts()
    disturbance = bound = rate = None
    until_stopped = False
    dropped = 0
    faults: dict[str, dict[str, float]] = {}
    mode: str | None = None
    timeouts: dict[str, float] = {}
    final_sent: dict[str, dict[str, int]] = {}    # node -> its final report's sent counts
    gains: list[Gains] = []
    filter_rule: str | None = None
    reporting: set[str] = set()                   # nodes whose reports carry sent counts
    for data in records.data:
        try:
            message = contents.deserialize(DIAGNOSTICS, data)
        except BagReadError:
            continue
        for status in message.status:
            values = {item.key: item.value for item in status.values}
            for key in FAULT_KEYS:
                count = _number(values.get(key))
                if count is not None:
                    node = faults.setdefault(status.name, {})
                    node[key] = max(node.get(key, count), count)
            timeout = _number(values.get(INPUT_TIMEOUT_KEY))
            if timeout is not None and timeout > 0.0:
                timeouts.setdefault(status.name, timeout)
            sent = {key.removeprefix(DIAGNOSTICS_SENT_PREFIX): int(_number(value) or 0)
                    for key, value in values.items() if key.startswith(DIAGNOSTICS_SENT_PREFIX)}
            if sent:
                reporting.add(status.name)
                if values.get(DIAGNOSTICS_FINAL_KEY) == str(True):
                    final_sent[status.name] = sent
            if status.name == FILTER_STATUS_NAME and FILTER_RULE_KEY in values:
                filter_rule = filter_rule or values[FILTER_RULE_KEY]
            if status.name == CONTROLLER_STATUS_NAME and GAINS_KEY in values:
                reported = parse_gains(values[GAINS_KEY])
                if reported is not None and reported not in gains:
                    gains.append(reported)
            if status.name != PLANT_STATUS_NAME:
                continue
            mode = mode or values.get(MODE_KEY)
            if disturbance is None and DISTURBANCE_KEY in values:
                disturbance = values[DISTURBANCE_KEY]
                bound = _number(values.get(DISTURBANCE_BOUND_KEY))
            rate = rate or _number(values.get(PLANT_RATE_KEY))
            until_stopped = until_stopped or values.get(FINAL_TICK_KEY) == UNTIL_STOPPED
            dropped = max(dropped, int(_number(values.get(DROPPED_PERIODS_KEY)) or 0))
    totals: dict[str, int] = {}
    for counts in final_sent.values():
        for topic, count in counts.items():
            totals[topic] = totals.get(topic, 0) + count
    sent_counts = SentCounts(totals, tuple(sorted(reporting - set(final_sent))))
    return _DiagnosticsFacts(disturbance, bound, rate if rate and rate > 0 else None,
                             until_stopped, dropped, faults, mode, timeouts, sent_counts,
                             tuple(gains), filter_rule)


def _controller_gains(reported: Sequence[Gains],
                      events: Sequence[ParameterEventRecord]) -> tuple[tuple[Gains, ...], str]:
    """:return: the distinct kd the controller reported or was set to, and the topics said so."""
    gains = list(reported)
    topics = [DIAGNOSTICS] if gains else []
    for event in events:
        if event.node.rsplit('/', 1)[-1] != VELOCITY_CONTROLLER or event.name != GAINS_KEY:
            continue
        value = parse_gains(event.value)
        if value is not None and value not in gains:
            gains.append(value)
            if PARAMETER_EVENTS not in topics:
                topics.append(PARAMETER_EVENTS)
    source = f'as {VELOCITY_CONTROLLER} reported it in {" and ".join(topics)}' if topics else ''
    return tuple(gains), source


def _parameter_value(value: Any) -> tuple[str, float | None]:
    """:return: a ParameterValue as text, and its number for an integer or double."""
    kind = int(value.type)
    if kind == PARAMETER_BOOL:
        return ('true' if value.bool_value else 'false'), None
    if kind == PARAMETER_INTEGER:
        return str(int(value.integer_value)), float(value.integer_value)
    if kind == PARAMETER_DOUBLE:
        return f'{float(value.double_value):g}', float(value.double_value)
    if kind == PARAMETER_STRING:
        return repr(str(value.string_value)), None
    array = PARAMETER_ARRAY_FIELDS.get(kind)
    if array is None:
        return 'not set', None
    items = getattr(value, array)
    return '[' + ', '.join(f'{item:g}' if isinstance(item, float | np.floating) else str(item)
                           for item in list(items)) + ']', None


def _parameter_events(
    contents: BagContents, notes: list[str]
) -> tuple[list[ParameterEventRecord], bool]:
    """
    Read the recorded parameter declarations, changes and deletions, in stamp order.

    :param contents: the bag as read.
    :param notes: where an undecodable event is noted.
    :return: the events, and whether /parameter_events was recorded at all.
    """
    recorded = PARAMETER_EVENTS in contents.topics
    records = typed_records(contents, PARAMETER_EVENTS, PARAMETER_EVENT_TYPE, notes)
    if records is None:
        return [], recorded
    events = []
    for data, log_time in zip(records.data, records.log_times_ns, strict=True):
        try:
            message = contents.deserialize(PARAMETER_EVENTS, data)
        except BagReadError as err:
            notes.append(f'{err}: the event is not used')
            continue
        stamp = int(message.stamp.sec) * int(NS_PER_S) + int(message.stamp.nanosec)
        # An unstamped event (another publisher's) is placed at its record time.
        stamp = stamp or int(log_time)
        for group, declared in ((message.new_parameters, True),
                                (message.changed_parameters, False)):
            for parameter in group:
                text, number = _parameter_value(parameter.value)
                events.append(ParameterEventRecord(stamp, str(message.node), str(parameter.name),
                                                   text, number, declared))
        for parameter in message.deleted_parameters:
            events.append(ParameterEventRecord(stamp, str(message.node), str(parameter.name),
                                               'deleted', None, False, deleted=True))
    events.sort(key=lambda event: event.stamp_ns)
    return events, recorded


def _run_start(contents: BagContents) -> tuple[int | None, str]:
    """:return: the earliest stamp of the plant's other per-tick topics, and which topic."""
    earliest: tuple[int | None, str] = (None, EE_POSE)
    for topic in PLANT_TICK_TOPICS:
        records = contents.topics.get(topic)
        if topic == EE_POSE or records is None or not records.data:
            continue
        if not contents.reader.has_leading_stamp(records.info.type_name):
            continue
        try:
            stamps = leading_stamps_ns(records.data, topic=topic)
        except BagReadError:
            continue
        stamps = stamps[stamps >= 0]
        if stamps.size and (earliest[0] is None or int(stamps.min()) < earliest[0]):
            earliest = (int(stamps.min()), topic)
    return earliest


# --- Text ---------------------------------------------------------------------------------------


def _mm(value: float | None, digits: int = 3) -> str:
    return 'n/a' if value is None or not math.isfinite(value) else f'{value * MM_PER_M:.{digits}f}'


def _seconds(value: float | None) -> str:
    return 'n/a' if value is None else f'{value:.3f}'


def _ms(seconds: float | None) -> str:
    return 'n/a' if seconds is None else f'{seconds * MS_PER_S:g}'


def _count(value: float) -> str:
    return f'{value:.0f}' if float(value).is_integer() else f'{value:g}'


def _coverage_line(coverage: CoverageReport) -> str:
    claimed = ('no length claimed' if coverage.claimed_duration is None
               else f'of {coverage.claimed_duration:.3f} s')
    period = ('n/a' if coverage.plant_period is None
              else f'{coverage.plant_period * MS_PER_S:.3f} ms')
    gap = ('' if coverage.largest_gap is None else
           f', largest gap {coverage.largest_gap * MS_PER_S:.3f} ms at t = '
           f'{coverage.largest_gap_time:.3f} s')
    dropped = (f', {coverage.dropped_periods} periods the plant dropped'
               if coverage.dropped_periods else '')
    status = 'complete' if coverage.complete else 'INCOMPLETE'
    return (f'coverage: {EE_POSE} {_seconds(coverage.first_time)}-'
            f'{_seconds(coverage.last_time)} s {claimed} ({coverage.duration_source}), plant '
            f'period {period} ({coverage.period_source}){gap}{dropped}; {status}')


def format_report(report: VerificationReport) -> str:
    """
    Format a report as the human-readable verdict table.

    :param report: a verification report.
    :return: the human-readable verdict table, the verdict and its reasons last.
    """
    lines = [
        f'{report.source}: scenario {report.scenario}'
        + (f' (namespace {report.namespace})' if report.namespace else '')
        + f', {report.samples} tip samples over '
        f'{report.duration:.3f} s',
        f'{"constraint":<24}{"min h (mm)":>12}{"at t (s)":>10}{"enforced":>10}'
        f'{"h < -" + format(report.tolerance, "g") + " m":>18}',
    ]
    for constraint in report.constraints:
        if constraint.min_value is None:
            lines.append(f'{constraint.label:<24}{"never entered":>12}')
            continue
        lines.append(
            f'{constraint.label:<24}{constraint.min_value * MM_PER_M:>12.4f}'
            f'{constraint.min_time:>10.3f}{constraint.enforced_samples:>10}'
            f'{constraint.violations:>18}'
        )
    for constraint in report.constraints:
        if (constraint.latch is LatchRule.FROM_FIRST_INSIDE
                and constraint.min_value is not None):
            lines.append(f'{constraint.label}: enforced from t = '
                         f'{constraint.first_enforced_time:.3f} s (first sample inside the shell)')
    if report.sample_check is not None:
        lines.extend(f'samples: {problem} (not judged)'
                     for problem in report.sample_check.problems)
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
    lines.extend(f'parameter change ({PARAMETER_EVENTS}): {change.describe()}'
                 for change in report.parameter_changes)
    tracking = report.tracking
    if tracking is not None and tracking.lambda_fit is not None:
        lines.append(_tracking_line(tracking))
    if report.theorem is not None:
        lines.extend(format_theorem(report.theorem))
    for cut in report.cuts:
        lines.append(
            f'cut around {cut.tumor}: {cut.swept_degrees:.1f} deg swept, clearance to the margin '
            f'median {_mm(cut.median_clearance)} mm, max {_mm(cut.max_clearance)} mm; '
            f'from the reference path ({cut.path_source}) median '
            f'{_mm(cut.median_path_deviation)} mm, max {_mm(cut.max_path_deviation)} mm'
        )
    task = report.task
    if task is not None:
        lines.append(
            f'task: tip path {task.path_length * MM_PER_M:.3f} mm, each cut >= '
            f'{task.min_swept_degrees:g} deg: {"done" if task.done else "NOT DONE"}'
        )
    conservatism = report.conservatism
    if conservatism is not None:
        integral = ('' if conservatism.integrated_deviation is None else
                    f', integral of |x - p_ref| while active '
                    f'{conservatism.integrated_deviation * MM_PER_M:.4f} mm s (mean '
                    f'{_mm(conservatism.mean_active_deviation)} mm)')
        if conservatism.pairing == PAIRED_BY_EQUAL_STAMPS:
            ticks = f'{conservatism.ticks} ticks'
        else:
            ticks = (f'{conservatism.ticks} {SAFE_TWIST} (of {conservatism.safe_samples}) '
                     f'paired with the {DESIRED_TWIST} the filter used (the latest at or '
                     f'before, at most {_ms(conservatism.max_age)} ms older; active: unlike '
                     'each of that window)')
        lines.append(
            f'filter active on {conservatism.active_fraction * 100:.1f} % of '
            f"{ticks} (|xs' - xd'| > {conservatism.tolerance:g} m/s)"
            f'{integral}'
        )
    if report.coverage is not None:
        lines.append(_coverage_line(report.coverage))
    completeness = report.completeness
    if completeness is not None:
        rate = ('n/a' if completeness.plant_rate_hz is None
                else f'{completeness.plant_rate_hz:.1f} Hz')
        status = 'complete' if completeness.complete else 'gaps or disorder (see warnings)'
        lines.append(
            f'bag: {completeness.messages} messages on {len(completeness.topics)} topics, '
            f'plant rate {rate}, {status}'
        )
        if completeness.accounted_topics:
            lost = sum(loss.sent - loss.recorded for loss in completeness.losses)
            lines.append(
                f'recording: {"nothing" if not lost else lost} lost of what the nodes sent on '
                f'{len(completeness.accounted_topics)} topics (their final /diagnostics)'
                + ('' if not completeness.unaccounted_nodes else
                   f'; {len(completeness.unaccounted_nodes)} node(s) sent no final report'))
    if report.integrity is not None:
        lines.append(f'integrity: {report.integrity.description}')
    if report.truncated and report.completeness is not None:
        lines.append(f'TRUNCATED: {report.completeness.truncation}; judged on the '
                     f'{report.completeness.messages} messages read')
    for candidate in report.scenario_candidates:
        lines.append(
            f'scenario candidate {candidate.label}: {candidate.scenario}, min h '
            f'{_mm(candidate.min_value, 4)} mm, {candidate.violations} violations: '
            f'{candidate.verdict}'
        )
    if report.disturbance not in (None, NOMINAL_SPEC):
        bound = ('n/a' if report.disturbance_torque_bound is None
                 else f'{report.disturbance_torque_bound:g}')
        lines.append(f'disturbance (recorded by the plant): {report.disturbance} '
                     f'(||d||_inf {bound})')
    if report.faults:
        raised = [f'{node}: ' + ', '.join(f'{key} {_count(value)}'
                                          for key, value in sorted(counters.items()) if value)
                  for node, counters in sorted(report.faults.items()) if any(counters.values())]
        counted = (f'the largest {", ".join(FAULT_KEYS)} each node reported in {DIAGNOSTICS}')
        lines.append(f'faults ({counted}): ' + ('; '.join(raised) + ' (the others 0)' if raised
                     else f'all 0 on {len(report.faults)} nodes'))
    for warning in report.warnings:
        lines.append(f'warning: {warning}')
    lines.append(format_verdict(report))
    return '\n'.join(lines)


def _tracking_line(tracking: TrackingReport) -> str:
    """:return: the velocity-loop line: lambda against alpha, or why it cannot be judged."""
    paired = ''
    if tracking.pairing != PAIRED_BY_EQUAL_STAMPS:
        paired = (f'; {tracking.paired} of {tracking.samples} {EE_TWIST} paired with the '
                  f'latest {SAFE_TWIST} at or before, at most {_ms(tracking.max_age)} ms older')
    if not tracking.measurable:
        return (f'velocity loop: lambda cannot be measured: {tracking.informative_pairs} '
                f'informative ticks of {tracking.pairs} (at least {tracking.min_informative} '
                f'needed; the fit, {tracking.lambda_fit:.1f} 1/s, is not judged){paired}')
    low = ('n/a' if tracking.lambda_low is None
           else f'{tracking.lambda_low:.1f} 1/s (p{LAMBDA_LOW_PERCENTILE:g} of '
           f'{tracking.informative_pairs} ticks)')
    if tracking.judged_by_fit:
        # Realtime: the fit is judged, the per-tick percentile read where the loop skipped a
        # period (esd_ros/analysis/rates.py).
        fit, low = f'{tracking.lambda_fit:.1f} 1/s (fit, judged)', f'{low} not judged'
    else:
        fit = f'{tracking.lambda_fit:.1f} 1/s (fit)'
    return (f'velocity loop: lambda {fit}, {low}; '
            f'lambda > alpha: {"yes" if tracking.precondition_met else "NO"} (one of '
            f"Theorem 3's preconditions, below){paired}")


def format_verdict(report: VerificationReport) -> str:
    """
    Format the verdict line.

    :param report: a verification report.
    :return: e.g. ``verdict: SAFE`` or ``verdict: INCOMPLETE (reason; reason)``.
    """
    reasons = report.reasons
    return f'verdict: {report.verdict.value}' + (f' ({"; ".join(reasons)})' if reasons else '')


__all__ = [
    'PAIRED_WITH_LATEST_DESIRED',
    'STAMPS_HEADER',
    'STAMPS_PER_PUBLISHER',
    'STAMPS_RECORD',
    'BagReadError',
    'CbfConditionReport',
    'CommandConditionReport',
    'CompletenessReport',
    'ConservatismReport',
    'ConstraintReport',
    'CoverageReport',
    'CutReport',
    'Finding',
    'IntegrityReport',
    'ParameterChange',
    'RecordingFacts',
    'RunSignals',
    'SampleCheckReport',
    'ScenarioCandidate',
    'TaskReport',
    'TopicCompleteness',
    'TrackingReport',
    'Verdict',
    'VerificationReport',
    'alpha_in_force',
    'cbf_condition',
    'completeness_report',
    'distance_to_polyline',
    'format_report',
    'format_verdict',
    'publisher_order',
    'strictest',
    'swept_degrees',
    'velocity_loop_rate',
    'verify_bag',
    'verify_trajectory',
]

"""
Offline safety verification: ``h(x) >= 0`` along a recorded tip trajectory, from the bag alone.

Per constraint: the minimum of h over the samples where it is enforced (tumor margins always,
a depth shell from the first sample inside it) and how many samples are below ``-tolerance``.
Per removed tumor: how far the tip went around it and how close to its margin it cut.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
import math
from pathlib import Path
from typing import Any

import numpy as np

from esd_ros.bag_reader import BagReadError, read_run
from esd_ros.exit_codes import EXIT_SAFE, EXIT_UNSAFE
from esd_ros.model.planner import CutPlanner, circle_basis, marking_plane_normal
from esd_ros.model.safe_set import SafeSet, activation_mask_over_time
from esd_ros.model.scenario import Scenario, ScenarioError, parse_scenario
from esd_ros.topics import EE_POSE, SCENARIO

SAFETY_TOLERANCE_M = 1e-6  # a sample with h < -1e-6 m is a violation


@dataclass(frozen=True)
class ConstraintReport:
    label: str
    enforced_samples: int
    min_value: float | None        # m, over the enforced samples (None if never enforced)
    min_time: float | None         # s since the first sample
    violations: int                # enforced samples with h < -tolerance


@dataclass(frozen=True)
class CutReport:
    tumor: str
    swept_degrees: float           # angle range covered around the tumor during its loop
    median_clearance: float        # m, median h of the tumor's margin during its loop
    max_clearance: float           # m
    samples: int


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

    @property
    def safe(self) -> bool:
        """:return: True when no enforced sample of any constraint is below -tolerance."""
        return self.samples > 0 and all(c.violations == 0 for c in self.constraints)

    @property
    def exit_code(self) -> int:
        """:return: 0 safe, 1 unsafe."""
        return EXIT_SAFE if self.safe else EXIT_UNSAFE

    def to_dict(self) -> dict[str, Any]:
        """:return: a JSON-able dict, with the verdict."""
        data = asdict(self)
        data['safe'] = self.safe
        data['verdict'] = 'SAFE' if self.safe else 'UNSAFE'
        return data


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


def verify_trajectory(
    scenario: Scenario,
    time_ns: np.ndarray,
    positions: np.ndarray,
    *,
    tolerance: float = SAFETY_TOLERANCE_M,
    source: str = '<trajectory>',
    message_counts: dict[str, int] | None = None,
) -> VerificationReport:
    """
    Judge a tip trajectory against a scenario's safe set.

    :param scenario: the scenario that ran.
    :param time_ns: (N,) sample stamps (ns).
    :param positions: (N, 3) tip positions (m).
    :param tolerance: violation threshold (m).
    :param source: what is judged, for the report.
    :param message_counts: per-topic message counts, reported as they are.
    :return: the report.
    """
    positions = np.asarray(positions, dtype=float).reshape(-1, 3)
    time_ns = np.asarray(time_ns, dtype=np.int64)
    times = (time_ns - time_ns[0]) / 1e9 if time_ns.size else np.zeros(0)
    safe_set = SafeSet.from_scenario(scenario)
    values = safe_set.values(positions) if len(positions) else np.zeros((0, safe_set.size))
    enforced = activation_mask_over_time(safe_set, values)
    constraints = []
    for column, label in enumerate(safe_set.labels):
        mask = enforced[:, column]
        column_values = values[mask, column]
        if column_values.size:
            index = int(np.argmin(column_values))
            min_value = float(column_values[index])
            min_time = float(times[mask][index])
        else:
            min_value = min_time = None
        constraints.append(ConstraintReport(
            label=label,
            enforced_samples=int(mask.sum()),
            min_value=min_value,
            min_time=min_time,
            violations=int((column_values < -tolerance).sum()),
        ))

    cuts = []
    planner = CutPlanner(scenario)
    for window in planner.loop_windows:
        tumor = scenario.tumor(window.tumor)
        in_window = (times >= window.start_time) & (times <= window.end_time)
        relative = positions[in_window] - np.asarray(tumor.center)
        e1, e2, _ = circle_basis(tuple(marking_plane_normal(tumor)))
        angles = np.arctan2(relative @ e2, relative @ e1)
        clearance = np.linalg.norm(relative, axis=1) - tumor.margin
        cuts.append(CutReport(
            tumor=tumor.name,
            swept_degrees=swept_degrees(angles),
            median_clearance=float(np.median(clearance)) if clearance.size else math.nan,
            max_clearance=float(clearance.max()) if clearance.size else math.nan,
            samples=int(in_window.sum()),
        ))
    return VerificationReport(
        source=source,
        scenario=scenario.name,
        samples=int(len(positions)),
        duration=float(times[-1]) if times.size else 0.0,
        tolerance=tolerance,
        constraints=tuple(constraints),
        cuts=tuple(cuts),
        message_counts=dict(message_counts or {}),
    )


def verify_bag(path: Path | str, *, tolerance: float = SAFETY_TOLERANCE_M) -> VerificationReport:
    """
    Verify a recorded run from the bag alone.

    :param path: bag directory.
    :param tolerance: violation threshold (m).
    :return: the report.
    :raises BagReadError: when the bag is unreadable, has no /scenario or no /ee_pose.
    """
    run = read_run(path)
    if run.scenario_text is None:
        raise BagReadError(f'{path}: no {SCENARIO} message: the bag does not say what ran')
    if len(run.tip_positions) == 0:
        raise BagReadError(f'{path}: no {EE_POSE} message: nothing to verify')
    try:
        scenario = parse_scenario(run.scenario_text, source=f'{path}:{SCENARIO}')
    except ScenarioError as err:
        raise BagReadError(str(err)) from err
    return verify_trajectory(
        scenario,
        run.pose_stamps_ns,
        run.tip_positions,
        tolerance=tolerance,
        source=str(path),
        message_counts=run.message_counts,
    )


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
    for cut in report.cuts:
        lines.append(
            f'cut around {cut.tumor}: {cut.swept_degrees:.1f} deg swept, clearance to the margin '
            f'median {cut.median_clearance * 1e3:.3f} mm, max {cut.max_clearance * 1e3:.3f} mm'
        )
    lines.append(f'verdict: {"SAFE" if report.safe else "UNSAFE"}')
    return '\n'.join(lines)


__all__ = [
    'BagReadError',
    'ConstraintReport',
    'CutReport',
    'VerificationReport',
    'format_report',
    'verify_bag',
    'verify_trajectory',
]

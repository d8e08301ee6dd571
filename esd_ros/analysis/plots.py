"""
The paper's figures (Fig. 6/7) from recorded bags: tip path, h per constraint, velocity tracking.

Everything comes from the bag: the geometry from ``/scenario`` (tumors, margins, marking points,
depth shell, reference path, all re-derived with the planner the nodes use), the tip from the
``/ee_pose`` header stamps, the velocities from ``/desired_twist``, ``/safe_twist`` and
``/ee_twist``. ``h`` is evaluated on the recorded tip with the same safe set and activation rule
the verifier uses, so the curve is exactly what ``esd verify`` judged (``/barrier`` may be
decimated in small bags; ``/ee_pose`` is the evidence).

Several bags of the same scenario overlay (an alpha sweep, the paper's middle column): one colour
per bag, ordered by alpha. The velocity panel shows the first bag given.

matplotlib is used through :class:`matplotlib.figure.Figure` with the Agg canvas only (no pyplot,
no display, no global state), so plotting works headless and in worker processes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
import math
from pathlib import Path

import numpy as np

from esd_ros.analysis.verify import VerificationReport, verify_trajectory
from esd_ros.bags.reader import BagReader, BagReadError
from esd_ros.contract.topics import (
    DESIRED_TWIST,
    EE_POSE,
    EE_TWIST,
    REFERENCE,
    SAFE_TWIST,
    SCENARIO,
)
from esd_ros.core.planner import CutPlanner
from esd_ros.core.safe_set import SafeSet, activation_mask_over_time
from esd_ros.core.scenario import Scenario, ScenarioError, parse_recorded_scenario
from esd_ros.core.sim import effective_alpha

MM_PER_M = 1e3
UM_PER_M = 1e6
MS_PER_S = 1e3
NS_PER_S = 1e9
# The dip figure shows this long either side of each run's minimum of h (s).
DIP_HALF_WINDOW_S = 0.03
DIP_ZOOM = 1.6  # axis range of the dip figure, relative to the largest value shown
AXIS_NAMES = ('x', 'y', 'z')
FIGURE_SIZE_IN = (19.0, 10.5)
FIGURE_DPI = 100
# Sphere wireframes in the 3-D view: meridians x parallels.
SPHERE_MESH = (25, 13)
# The 3-D view looks obliquely down on the cut plane.
VIEW_ELEVATION_DEG = 28.0
VIEW_AZIMUTH_DEG = -62.0
# Margin around the drawn geometry in the path views (fraction of its extent).
VIEW_PAD = 0.08
# Colours: the paper's conventions (reference red dashed, marking points blue/red, safe-set
# boundary green dashed, depth shell pale green).
REFERENCE_COLOR = 'tab:red'
SAFE_POINT_COLOR = 'tab:blue'
UNSAFE_POINT_COLOR = 'tab:red'
MARGIN_COLOR = 'tab:green'
DEPTH_FILL_COLOR = '#c9ecc3'
SINGLE_RUN_COLOR = 'black'
OVERLAY_COLORMAP = 'viridis'
OVERLAY_COLORMAP_SPAN = 0.9  # of the colormap: its bright yellow end is unreadable on white
VELOCITY_STYLES = {   # signal -> (label, colour, line style, width): safe wide under current
    'desired': ('$V_d$ desired', 'tab:gray', '--', 1.1),
    'safe': ('$V_{safe}$ safe', 'tab:blue', '-', 2.6),
    'current': ('$V_{curr}$ current', 'tab:orange', '-', 1.0),
}


class PlotError(ValueError):
    """Bags that cannot be plotted together (or at all); the message names the bag."""


@dataclass(frozen=True)
class TimeSeries:
    """A 3-vector signal: times (s since the run's first /ee_pose) and values (N, 3), SI."""

    times: np.ndarray
    values: np.ndarray

    @classmethod
    def from_lists(cls, stamps_ns: list[int], values: list[tuple[float, float, float]],
                   t0_ns: int) -> TimeSeries:
        """
        Build a series from header stamps.

        :param stamps_ns: header stamps (ns).
        :param values: one 3-vector per stamp.
        :param t0_ns: the run's time zero (ns).
        :return: the series, sorted by time.
        """
        times = (np.asarray(stamps_ns, dtype=np.int64) - t0_ns) / NS_PER_S
        array = np.asarray(values, dtype=float).reshape(-1, 3)
        order = np.argsort(times, kind='stable')
        return cls(times=times[order], values=array[order])


@dataclass(frozen=True)
class RunSeries:
    """What the figures need from one bag."""

    path: Path
    scenario: Scenario
    alpha: float                    # 1/s, the effective CBF gain of the run
    pose_stamps_ns: np.ndarray      # (N,) /ee_pose header stamps
    tip: TimeSeries                 # /ee_pose positions (m)
    reference: TimeSeries           # /reference (m)
    desired: TimeSeries             # /desired_twist linear (m/s)
    safe: TimeSeries                # /safe_twist linear (m/s)
    current: TimeSeries             # /ee_twist linear (m/s)
    labels: tuple[str, ...]         # constraint labels, safe-set row order
    barrier: np.ndarray             # (N, m) h on the recorded tip (m)
    enforced: np.ndarray            # (N, m) where each constraint is enforced
    report: VerificationReport      # the verdict on the same samples

    @property
    def name(self) -> str:
        """:return: the bag directory's name."""
        return self.path.name


def _stamp_ns(header: object) -> int:
    stamp = header.stamp
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _vector(msg_vector: object) -> tuple[float, float, float]:
    return (float(msg_vector.x), float(msg_vector.y), float(msg_vector.z))


def read_series(path: Path | str) -> RunSeries:
    """
    Read everything the figures and the sweep table need from one bag.

    A figure of part of a run, or of positions that are not measurements, would pass for
    evidence: a truncated bag and non-finite or implausible /ee_pose positions are refused
    (``esd verify`` says what it can of such a bag).

    :param path: bag directory.
    :return: the run's signals, its scenario, h on its tip and the verdict.
    :raises BagReadError: when the bag is unreadable, truncated, has no /scenario or no
        /ee_pose, or positions that cannot be drawn.
    """
    bag = Path(path)
    reader = BagReader(bag)
    scenario_text: str | None = None
    stamps: dict[str, list[int]] = {topic: [] for topic in (
        EE_POSE, REFERENCE, DESIRED_TWIST, SAFE_TWIST, EE_TWIST)}
    values: dict[str, list[tuple[float, float, float]]] = {topic: [] for topic in stamps}
    try:
        for raw in reader.messages({SCENARIO, *stamps}):
            topic = raw.topic
            message = reader.deserialize(raw.data, reader.topics[topic].type_name, topic=topic)
            if topic == SCENARIO:
                if scenario_text is None:
                    scenario_text = message.data
                continue
            stamps[topic].append(_stamp_ns(message.header))
            if topic == EE_POSE:
                values[topic].append(_vector(message.pose.position))
            elif topic == REFERENCE:
                values[topic].append(_vector(message.point))
            else:
                values[topic].append(_vector(message.twist.linear))
    except (AttributeError, KeyError, TypeError, ValueError) as err:
        raise BagReadError(f'{bag}: unexpected message content: {err}') from err
    if reader.truncated:
        raise BagReadError(f'{bag}: truncated ({reader.truncation}): a figure would show part '
                           'of the run (esd verify judges what was read)')
    if scenario_text is None:
        raise BagReadError(f'{bag}: no {SCENARIO} message: the bag does not say what ran')
    if not stamps[EE_POSE]:
        raise BagReadError(f'{bag}: no {EE_POSE} message: no tip path to plot')
    try:
        scenario = parse_recorded_scenario(scenario_text, source=f'{bag}:{SCENARIO}')
    except ScenarioError as err:
        raise BagReadError(str(err)) from err
    t0_ns = min(stamps[EE_POSE])
    series = {topic: TimeSeries.from_lists(stamps[topic], values[topic], t0_ns)
              for topic in stamps}
    tip = series[EE_POSE]
    pose_stamps = np.sort(np.asarray(stamps[EE_POSE], dtype=np.int64))
    report = verify_trajectory(scenario, pose_stamps, tip.values, source=str(bag))
    check = report.sample_check
    if check.non_finite or check.implausible:
        # problems lists non-finite, then implausible positions: the first names the worst.
        raise BagReadError(f'{bag}: {check.problems[0]}: no tip path to draw (esd verify says '
                           'UNVERIFIABLE)')
    safe_set = SafeSet.from_scenario(scenario)
    barrier = safe_set.values(tip.values)
    return RunSeries(
        path=bag,
        scenario=scenario,
        alpha=effective_alpha(scenario, None),
        pose_stamps_ns=pose_stamps,
        tip=tip,
        reference=series[REFERENCE],
        desired=series[DESIRED_TWIST],
        safe=series[SAFE_TWIST],
        current=series[EE_TWIST],
        labels=safe_set.labels,
        barrier=barrier,
        enforced=activation_mask_over_time(safe_set, barrier),
        report=report,
    )


def _geometry_key(scenario: Scenario) -> tuple:
    """:return: what must agree for runs to share one drawing of the scene."""
    return (scenario.start, scenario.tumors, scenario.depth)


def check_overlay(runs: Sequence[RunSeries]) -> None:
    """
    Check that runs can share one figure (same tumors, marking points, start and depth shell).

    :param runs: the runs, at least one.
    :raises PlotError: naming the first bag whose geometry differs.
    """
    if not runs:
        raise PlotError('no bag to plot')
    first = _geometry_key(runs[0].scenario)
    for run in runs[1:]:
        if _geometry_key(run.scenario) != first:
            raise PlotError(
                f'{run.path}: scenario {run.scenario.name!r} has a different geometry from '
                f'{runs[0].path} ({runs[0].scenario.name!r}): overlay bags of one scenario'
            )


def run_colors(runs: Sequence[RunSeries]) -> list[str | tuple[float, ...]]:
    """
    Choose one colour per run: black alone, else a colormap ordered by alpha.

    :param runs: the runs.
    :return: a matplotlib colour per run, in the order given.
    """
    if len(runs) == 1:
        return [SINGLE_RUN_COLOR]
    from matplotlib import colormaps

    cmap = colormaps[OVERLAY_COLORMAP]
    ranks = {index: rank for rank, index in enumerate(
        sorted(range(len(runs)), key=lambda i: (runs[i].alpha, i)))}
    span = max(len(runs) - 1, 1)
    return [cmap(OVERLAY_COLORMAP_SPAN * ranks[index] / span) for index in range(len(runs))]


def _run_label(run: RunSeries, overlay: bool) -> str:
    minimum = min((c.min_value for c in run.report.constraints if c.min_value is not None),
                  default=math.nan)
    verdict = 'safe' if run.report.safe else 'UNSAFE'
    prefix = f'alpha = {run.alpha:g} 1/s' if overlay else 'tip path'
    return f'{prefix} (min h {minimum * MM_PER_M:.3f} mm, {verdict})'


def _sphere_mesh(center: Sequence[float], radius: float) -> tuple[np.ndarray, ...]:
    meridians, parallels = SPHERE_MESH
    u = np.linspace(0.0, 2.0 * math.pi, meridians)
    v = np.linspace(0.0, math.pi, parallels)
    x = center[0] + radius * np.outer(np.cos(u), np.sin(v))
    y = center[1] + radius * np.outer(np.sin(u), np.sin(v))
    z = center[2] + radius * np.outer(np.ones_like(u), np.cos(v))
    return x * MM_PER_M, y * MM_PER_M, z * MM_PER_M


def _scene_limits(runs: Sequence[RunSeries]) -> tuple[np.ndarray, np.ndarray]:
    """:return: (low, high) corners (mm) of a cube holding the scene and every tip path."""
    scenario = runs[0].scenario
    points = [np.asarray(scenario.start)]
    for tumor in scenario.tumors:
        radius = tumor.margin
        if scenario.depth is not None and scenario.depth.tumor == tumor.name:
            radius = max(radius, scenario.depth.radius)
        points += [np.asarray(tumor.center) - radius, np.asarray(tumor.center) + radius]
    points += [run.tip.values.min(axis=0) for run in runs]
    points += [run.tip.values.max(axis=0) for run in runs]
    stacked = np.vstack(points) * MM_PER_M
    low, high = stacked.min(axis=0), stacked.max(axis=0)
    center = (low + high) / 2.0
    half = (high - low).max() / 2.0 * (1.0 + VIEW_PAD)
    return center - half, center + half


def _draw_top_view(ax: object, runs: Sequence[RunSeries], colors: list) -> None:
    from matplotlib.patches import Circle, Wedge

    scenario = runs[0].scenario
    planner = CutPlanner(scenario)
    if scenario.depth is not None:
        shell = scenario.tumor(scenario.depth.tumor)
        center = np.asarray(shell.center[:2]) * MM_PER_M
        ax.add_patch(Wedge(
            tuple(center), scenario.depth.radius * MM_PER_M, 0.0, 360.0,
            width=(scenario.depth.radius - shell.margin) * MM_PER_M,
            facecolor=DEPTH_FILL_COLOR, edgecolor=MARGIN_COLOR, linewidth=0.8,
            label=f'depth shell R = {scenario.depth.radius * MM_PER_M:g} mm',
        ))
    for index, tumor in enumerate(scenario.tumors):
        center = np.asarray(tumor.center[:2]) * MM_PER_M
        ax.add_patch(Circle(
            tuple(center), tumor.margin * MM_PER_M, fill=False, edgecolor=MARGIN_COLOR,
            linestyle='--', linewidth=1.6,
            label='margin, h = 0 (safe-set boundary)' if index == 0 else None,
        ))
        ax.plot(*center, marker='+', color=MARGIN_COLOR, markersize=10)
        role = 'remove' if tumor.remove else 'preserve'
        ax.annotate(f'{tumor.name} ({role})\nr = {tumor.margin * MM_PER_M:g} mm', center,
                    textcoords='offset points', xytext=(0, -30), ha='center', fontsize=8,
                    color='darkgreen')
    waypoints = planner.path.waypoints * MM_PER_M
    ax.plot(waypoints[:, 0], waypoints[:, 1], color=REFERENCE_COLOR, linestyle='--',
            linewidth=1.0, label='$P_{ref}$ reference')
    _draw_marking_points(ax, planner, three_d=False)
    for run, color in zip(runs, colors, strict=True):
        tip = run.tip.values * MM_PER_M
        ax.plot(tip[:, 0], tip[:, 1], color=color, linewidth=1.4,
                label=_run_label(run, len(runs) > 1))
    start = np.asarray(scenario.start) * MM_PER_M
    ax.plot(start[0], start[1], marker='>', color='black', markersize=8, linestyle='none',
            label='start')
    low, high = _scene_limits(runs)
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_aspect('equal')
    ax.set_xlabel('x (mm)')
    ax.set_ylabel('y (mm)')
    ax.set_title('(a) tip path, top view')
    ax.grid(True, alpha=0.3)
    # Below the axes: inside, it would hide part of the scene whatever the corner.
    ax.legend(loc='upper center', bbox_to_anchor=(0.5, -0.13), ncols=2, fontsize=7,
              frameon=False)


def _draw_marking_points(ax: object, planner: CutPlanner, *, three_d: bool) -> None:
    for unsafe, color, label in ((False, SAFE_POINT_COLOR, 'safe marking point'),
                                 (True, UNSAFE_POINT_COLOR, 'unsafe marking point')):
        points = np.array([p.position for p in planner.marking_points if p.unsafe == unsafe])
        if points.size == 0:
            continue
        points = points * MM_PER_M
        coords = (points[:, 0], points[:, 1], points[:, 2]) if three_d else (
            points[:, 0], points[:, 1])
        ax.scatter(*coords, s=36, color=color, edgecolors='black', linewidths=0.5, zorder=5,
                   label=label)


def _draw_3d_view(ax: object, runs: Sequence[RunSeries], colors: list) -> None:
    scenario = runs[0].scenario
    planner = CutPlanner(scenario)
    for tumor in scenario.tumors:
        ax.plot_wireframe(*_sphere_mesh(tumor.center, tumor.margin), color=MARGIN_COLOR,
                          linewidth=0.4, alpha=0.45)
    if scenario.depth is not None:
        shell = scenario.tumor(scenario.depth.tumor)
        ax.plot_wireframe(*_sphere_mesh(shell.center, scenario.depth.radius),
                          color=DEPTH_FILL_COLOR, linewidth=0.5, alpha=0.9)
    waypoints = planner.path.waypoints * MM_PER_M
    ax.plot(waypoints[:, 0], waypoints[:, 1], waypoints[:, 2], color=REFERENCE_COLOR,
            linestyle='--', linewidth=1.0)
    _draw_marking_points(ax, planner, three_d=True)
    for run, color in zip(runs, colors, strict=True):
        tip = run.tip.values * MM_PER_M
        ax.plot(tip[:, 0], tip[:, 1], tip[:, 2], color=color, linewidth=1.2)
    low, high = _scene_limits(runs)
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_zlim(low[2], high[2])
    ax.set_box_aspect((1.0, 1.0, 1.0))
    ax.view_init(elev=VIEW_ELEVATION_DEG, azim=VIEW_AZIMUTH_DEG)
    ax.set_xlabel('x (mm)')
    ax.set_ylabel('y (mm)')
    ax.set_zlabel('z (mm)')
    ax.set_title('(a) tip path, 3-D')


def _draw_barrier(ax: object, runs: Sequence[RunSeries], colors: list, column: int) -> None:
    label = runs[0].labels[column]
    for run, color in zip(runs, colors, strict=True):
        times = run.tip.times
        values = run.barrier[:, column] * MM_PER_M
        enforced = run.enforced[:, column]
        if not enforced.all():
            # Before the tip first enters a depth shell the constraint is not enforced.
            ax.plot(times, np.where(enforced, np.nan, values), color=color, linewidth=0.8,
                    linestyle=':')
        shown = np.where(enforced, values, np.nan)
        constraint = run.report.constraints[column]
        if constraint.min_value is None:
            text = 'never enforced'
        else:
            text = f'min {constraint.min_value * MM_PER_M:.3f} mm at {constraint.min_time:.2f} s'
        prefix = f'alpha = {run.alpha:g}: ' if len(runs) > 1 else ''
        ax.plot(times, shown, color=color, linewidth=1.3, label=prefix + text)
        if constraint.min_value is not None:
            ax.plot(constraint.min_time, constraint.min_value * MM_PER_M, marker='v',
                    color=color, markersize=6)
    ax.axhline(0.0, color='tab:red', linewidth=1.0, label='h = 0')
    ax.set_ylabel('h (mm)')
    note = ' (dotted: not yet enforced)' if not runs[0].enforced[:, column].all() else ''
    ax.set_title(f'(b) h for {label}{note}', fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(loc='best', fontsize=7, framealpha=0.85)


def _draw_velocity(ax: object, run: RunSeries, axis: int) -> None:
    for key, series in (('desired', run.desired), ('safe', run.safe),
                        ('current', run.current)):
        label, color, style, width = VELOCITY_STYLES[key]
        if series.times.size:
            ax.plot(series.times, series.values[:, axis] * MM_PER_M, color=color,
                    linestyle=style, linewidth=width, label=label)
    ax.set_ylabel(f'$v_{AXIS_NAMES[axis]}$ (mm/s)')
    ax.grid(True, alpha=0.3)
    if axis == 0:
        ax.set_title(f'(c) velocity tracking, alpha = {run.alpha:g} 1/s ({run.name})',
                     fontsize=10)
        ax.legend(loc='upper right', fontsize=7, framealpha=0.85, ncols=3)


def expected_axes_count(runs: Sequence[RunSeries]) -> int:
    """
    Count the axes :func:`build_figure` draws.

    :param runs: the runs.
    :return: 2 path views + one h panel per constraint + 3 velocity components.
    """
    return 2 + len(runs[0].labels) + len(AXIS_NAMES)


def figure_title(runs: Sequence[RunSeries]) -> str:
    """
    Title the figure: scenario, verdicts and what is overlaid.

    :param runs: the runs.
    :return: one line.
    """
    scenario = runs[0].scenario
    if len(runs) == 1:
        run = runs[0]
        verdict = 'SAFE' if run.report.safe else 'UNSAFE'
        return (f'{scenario.name}: alpha = {run.alpha:g} 1/s, {verdict} '
                f'({run.report.samples} tip samples, {run.report.duration:.2f} s) - {run.name}')
    alphas = ', '.join(f'{run.alpha:g}' for run in sorted(runs, key=lambda r: r.alpha))
    unsafe = sum(not run.report.safe for run in runs)
    return (f'{scenario.name}: {len(runs)} runs, alpha = {alphas} 1/s; '
            f'{unsafe} unsafe (h < -{runs[0].report.tolerance * 1e6:g} um)')


def build_figure(runs: Sequence[RunSeries]) -> object:
    """
    Draw the paper's figure for one run, or several runs of one scenario overlaid.

    :param runs: the runs (the velocity panel shows the first).
    :return: a :class:`matplotlib.figure.Figure` (Agg canvas).
    :raises PlotError: when the runs do not share one scenario geometry.
    """
    check_overlay(runs)
    from matplotlib.figure import Figure
    import mpl_toolkits.mplot3d  # noqa: F401 - registers the '3d' projection

    first = runs[0]
    # Paths and h in alpha order (legends read as a sweep); velocities of the first run given.
    runs = sorted(runs, key=lambda run: run.alpha)
    colors = run_colors(runs)
    figure = Figure(figsize=FIGURE_SIZE_IN, dpi=FIGURE_DPI, layout='constrained')
    columns = figure.add_gridspec(1, 3, width_ratios=(1.0, 1.15, 1.15))
    left = columns[0].subgridspec(2, 1, height_ratios=(1.0, 0.9))
    _draw_top_view(figure.add_subplot(left[0]), runs, colors)
    _draw_3d_view(figure.add_subplot(left[1], projection='3d'), runs, colors)

    constraint_count = len(runs[0].labels)
    middle = columns[1].subgridspec(constraint_count, 1)
    barrier_axes = []
    for column in range(constraint_count):
        ax = figure.add_subplot(middle[column],
                                sharex=barrier_axes[0] if barrier_axes else None)
        _draw_barrier(ax, runs, colors, column)
        barrier_axes.append(ax)
    barrier_axes[-1].set_xlabel('time (s)')

    right = columns[2].subgridspec(len(AXIS_NAMES), 1)
    velocity_axes = []
    for axis in range(len(AXIS_NAMES)):
        ax = figure.add_subplot(right[axis],
                                sharex=velocity_axes[0] if velocity_axes else None)
        _draw_velocity(ax, first, axis)
        velocity_axes.append(ax)
    velocity_axes[-1].set_xlabel('time (s)')
    figure.suptitle(figure_title(runs), fontsize=13)
    return figure


def _lowest(run: RunSeries) -> tuple[int, int]:
    """:return: (constraint column, sample index) of the run's smallest enforced h."""
    values = np.where(run.enforced, run.barrier, np.inf)
    index, column = np.unravel_index(int(np.argmin(values)), values.shape)
    return int(column), int(index)


def build_dip_figure(runs: Sequence[RunSeries], *, half_window_s: float = DIP_HALF_WINDOW_S
                     ) -> object:
    """
    Zoom on where h is smallest: why a large alpha undershoots the boundary.

    Left: h (um) of each run's lowest constraint around its own minimum (time aligned there).
    Right, for the first run given: the velocity along the constraint's gradient, current
    (n . x') against safe (n . xs') and the CBF bound -alpha h: the velocity loop lags behind
    the deceleration the filter commands.

    :param runs: the runs (full-rate twists for the right panel).
    :param half_window_s: half width of the window around each minimum (s).
    :return: a :class:`matplotlib.figure.Figure`.
    """
    check_overlay(runs)
    from matplotlib.figure import Figure

    first = runs[0]
    ordered = sorted(runs, key=lambda run: run.alpha)
    colors = run_colors(ordered)
    figure = Figure(figsize=(14.0, 5.0), dpi=FIGURE_DPI, layout='constrained')
    dips, normal = figure.subplots(1, 2)
    tolerance_um = first.report.tolerance * UM_PER_M
    for run, color in zip(ordered, colors, strict=True):
        column, index = _lowest(run)
        times = run.tip.times - run.tip.times[index]
        near = np.abs(times) <= half_window_s
        dips.plot(times[near] * MS_PER_S, run.barrier[near, column] * UM_PER_M, color=color,
                  marker='.', markersize=3, linewidth=1.0,
                  label=f'alpha = {run.alpha:g}: min {run.barrier[index, column] * UM_PER_M:.2f}'
                  f' um ({run.labels[column]})')
    lowest_um = min(float(run.barrier[index, column]) for run in runs
                    for column, index in [_lowest(run)]) * UM_PER_M
    # The approach is tens of um tall: zoom on the undershoot itself.
    dips.set_ylim(min(lowest_um, -tolerance_um) * DIP_ZOOM - tolerance_um,
                  max(abs(lowest_um), tolerance_um) * DIP_ZOOM)
    dips.axhline(0.0, color='black', linewidth=0.8)
    dips.axhline(-tolerance_um, color='tab:red', linestyle='--', linewidth=1.0,
                 label=f'verifier tolerance -{tolerance_um:g} um')
    dips.set_xlabel('time from the minimum (ms)')
    dips.set_ylabel('h (um)')
    dips.set_title('h around its minimum (each run aligned at its own)')
    dips.grid(True, alpha=0.3)
    dips.legend(fontsize=7)

    column, index = _lowest(first)
    spec = SafeSet.from_scenario(first.scenario).specs[column]
    tip_at = {int(t): i for i, t in enumerate(first.pose_stamps_ns - first.pose_stamps_ns[0])}
    for key, series in (('safe', first.safe), ('current', first.current)):
        offsets = np.round(series.times * NS_PER_S).astype(np.int64)
        rows = np.array([tip_at.get(int(t), -1) for t in offsets])
        keep = (rows >= 0) & (np.abs(series.times - first.tip.times[index]) <= half_window_s)
        if not keep.any():
            continue
        positions = first.tip.values[rows[keep]]
        gradient = positions - np.asarray(spec.center)
        gradient /= np.linalg.norm(gradient, axis=1, keepdims=True)
        if spec.kind.value == 'depth':
            gradient = -gradient
        along = np.sum(gradient * series.values[keep], axis=1)
        label, color, style, width = VELOCITY_STYLES[key]
        normal.plot((series.times[keep] - first.tip.times[index]) * MS_PER_S,
                    along * MM_PER_M, color=color, linestyle=style, linewidth=width,
                    marker='.', markersize=3, label=f'{label} along grad h')
    near = np.abs(first.tip.times - first.tip.times[index]) <= half_window_s
    normal.plot((first.tip.times[near] - first.tip.times[index]) * MS_PER_S,
                -first.alpha * first.barrier[near, column] * MM_PER_M, color='tab:green',
                linestyle='--', linewidth=1.2, label='CBF bound -alpha h')
    speeds = [abs(v) for line in normal.get_lines()[:-1] for v in line.get_ydata()]
    if speeds:  # the bound -alpha h runs off far below: keep the velocities readable
        normal.set_ylim(-DIP_ZOOM * max(speeds), DIP_ZOOM * max(speeds))
    normal.axhline(0.0, color='black', linewidth=0.8)
    normal.set_xlabel('time from the minimum (ms)')
    normal.set_ylabel('velocity along grad h (mm/s)')
    normal.set_title(f'alpha = {first.alpha:g} 1/s: the velocity loop lags the safe velocity')
    normal.grid(True, alpha=0.3)
    normal.legend(fontsize=8)
    figure.suptitle(f'{first.scenario.name}: where h is smallest')
    return figure


def plot_bags(bags: Sequence[Path | str], output: Path | str) -> Path:
    """
    Read bags and write their figure as PNG.

    :param bags: bag directories (one, or several of the same scenario to overlay).
    :param output: PNG file to write (its directory is created).
    :return: the written file.
    :raises BagReadError: when a bag is unreadable.
    :raises PlotError: when the bags cannot share one figure.
    """
    runs = [read_series(bag) for bag in bags]
    return save_figure(build_figure(runs), output)


def save_figure(figure: object, output: Path | str) -> Path:
    """
    Write a figure as PNG.

    :param figure: a figure from :func:`build_figure`.
    :param output: the PNG path (its directory is created).
    :return: the path.
    :raises PlotError: when the file cannot be written.
    """
    path = Path(output)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        figure.savefig(path, format='png')
    except OSError as err:
        raise PlotError(f'{path}: cannot write the figure: {err}') from err
    return path


__all__ = [
    'PlotError',
    'RunSeries',
    'TimeSeries',
    'build_dip_figure',
    'build_figure',
    'check_overlay',
    'expected_axes_count',
    'plot_bags',
    'read_series',
    'save_figure',
]

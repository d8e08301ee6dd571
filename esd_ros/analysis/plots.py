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

from collections.abc import Callable, Sequence
from dataclasses import dataclass
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from esd_ros.analysis.verify import VerificationReport, verify_trajectory
from esd_ros.bags.reader import BagReadError
from esd_ros.bags.signals import RunSignals, TimeSeries, load_signals
from esd_ros.contract.errors import EsdError
from esd_ros.contract.topics import EE_POSE, SCENARIO
from esd_ros.contract.units import MM_PER_M, MS_PER_S, UM_PER_M
from esd_ros.core.barriers import (
    DEPTH_LABEL_PREFIX,
    Barrier,
    BarrierKind,
    BarrierTypeError,
    Shape,
    Sphere,
    barriers_from_scenario,
    tumor_label,
)
from esd_ros.core.planner import CutPlanner
from esd_ros.core.safe_set import SafeSet, activation_mask_over_time
from esd_ros.core.scenario import Scenario, ScenarioError, parse_recorded_scenario
from esd_ros.core.sim import effective_alpha

if TYPE_CHECKING:  # matplotlib is imported where a figure is drawn, never at module import
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d import Axes3D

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
MARGIN_LEGEND = 'margin, h = 0 (safe-set boundary)'
DEPTH_SHELL_NAME = 'depth shell'
# The paper's symbols for a boundary's size: r for a tumor's margin, R for the depth shell.
SIZE_SYMBOLS = {BarrierKind.KEEP_OUT: 'r', BarrierKind.KEEP_IN: 'R'}
CAPTION_OFFSET_PT = (0, -30)  # a tumor's name, below its centre
VELOCITY_STYLES = {   # signal -> (label, colour, line style, width): safe wide under current
    'desired': ('$V_d$ desired', 'tab:gray', '--', 1.1),
    'safe': ('$V_{safe}$ safe', 'tab:blue', '-', 2.6),
    'current': ('$V_{curr}$ current', 'tab:orange', '-', 1.0),
}


class PlotError(EsdError, ValueError):
    """Bags that cannot be plotted together (or at all); the message names the bag."""


@dataclass(frozen=True)
class RunSeries:
    """What the figures need from one bag: its signals, sorted by stamp, and h on its tip."""

    path: Path
    scenario: Scenario
    alpha: float                    # 1/s, the effective CBF gain of the run
    tip: TimeSeries                 # /ee_pose positions (m)
    reference: TimeSeries           # /reference (m)
    desired: TimeSeries             # /desired_twist linear (m/s)
    safe: TimeSeries                # /safe_twist linear (m/s)
    current: TimeSeries             # /ee_twist linear (m/s)
    labels: tuple[str, ...]         # constraint labels, safe-set row order
    barrier: np.ndarray             # (N, m) h on the recorded tip (m)
    enforced: np.ndarray            # (N, m) where each constraint is enforced
    report: VerificationReport      # the verdict on the same samples
    signals: RunSignals             # everything read from the bag

    @property
    def name(self) -> str:
        """:return: the bag directory's name."""
        return self.path.name

    @property
    def pose_stamps_ns(self) -> np.ndarray:
        """:return: (N,) the /ee_pose header stamps, sorted."""
        return self.tip.stamps_ns

    @property
    def t0_ns(self) -> int:
        """:return: the run's time zero, its first /ee_pose stamp (ns)."""
        return int(self.tip.stamps_ns[0])

    def seconds(self, series: TimeSeries) -> np.ndarray:
        """
        Express a series' stamps as the figures' time axis.

        :param series: one of the run's series.
        :return: (N,) seconds since the run's first /ee_pose.
        """
        return series.seconds(self.t0_ns)

    @property
    def tip_times(self) -> np.ndarray:
        """:return: (N,) the tip samples' times (s since the first)."""
        return self.seconds(self.tip)


def _or_empty(series: TimeSeries | None) -> TimeSeries:
    return series if series is not None else TimeSeries.empty()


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
    signals = load_signals(bag)
    if signals.truncated:
        raise BagReadError(f'{bag}: truncated ({signals.truncation}): a figure would show part '
                           'of the run (esd verify judges what was read)')
    if signals.scenario_text is None:
        raise BagReadError(f'{bag}: no {SCENARIO} message: the bag does not say what ran')
    if signals.tip is None or not len(signals.tip):
        raise BagReadError(f'{bag}: no {EE_POSE} message: no tip path to plot')
    try:
        scenario = parse_recorded_scenario(signals.scenario_text, source=f'{bag}:{SCENARIO}')
    except ScenarioError as err:
        raise BagReadError(str(err)) from err
    tip = signals.tip.sorted()
    report = verify_trajectory(scenario, tip.stamps_ns, tip.values, source=str(bag))
    check = report.sample_check
    if check is not None and (check.non_finite or check.implausible):
        # problems lists non-finite, then implausible positions: the first names the worst.
        raise BagReadError(f'{bag}: {check.problems[0]}: no tip path to draw (esd verify says '
                           'UNVERIFIABLE)')
    safe_set = SafeSet.from_scenario(scenario)
    barrier = safe_set.values(tip.values)
    return RunSeries(
        path=bag,
        scenario=scenario,
        alpha=effective_alpha(scenario, None),
        tip=tip,
        reference=_or_empty(signals.reference),
        desired=_or_empty(signals.desired_velocity),
        safe=_or_empty(signals.safe_velocity),
        current=_or_empty(signals.measured_velocity),
        labels=safe_set.labels,
        barrier=barrier,
        enforced=activation_mask_over_time(safe_set, barrier),
        report=report,
        signals=signals,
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


@dataclass(frozen=True)
class BarrierLook:
    """
    How one barrier is drawn in the path views, whatever its shape.

    A barrier the tip stays out of is an outline (dashed, its centre marked); one it stays
    inside is a filled region, between its boundary and ``hole`` when it surrounds another
    barrier (the depth shell around its tumor's margin).
    """

    kind: BarrierKind
    legend: str | None = None      # the legend entry, if any
    caption: str | None = None     # annotated below the shape (a tumor's name and role)
    hole: Shape | None = None      # the inner boundary of a filled region

    @property
    def outline(self) -> bool:
        """:return: True for an outline (keep out), False for a filled region (keep in)."""
        return self.kind is BarrierKind.KEEP_OUT


def _sphere_extent(shape: Shape) -> tuple[np.ndarray, np.ndarray]:
    """:return: (low, high) corners (m) of the sphere's bounding box."""
    center = np.asarray(shape.center)
    return center - shape.radius, center + shape.radius


def _sphere_size(shape: Shape) -> str:
    """:return: the sphere's radius as text, e.g. ``'2.5 mm'``."""
    return f'{shape.radius * MM_PER_M:g} mm'


def _draw_sphere_top(ax: Axes, shape: Shape, look: BarrierLook) -> None:
    """Draw a sphere seen from above: its outline circle, or a filled disc or ring."""
    from matplotlib.patches import Circle, Wedge

    center = np.asarray(shape.center[:2]) * MM_PER_M
    if look.outline:
        ax.add_patch(Circle(
            tuple(center), shape.radius * MM_PER_M, fill=False, edgecolor=MARGIN_COLOR,
            linestyle='--', linewidth=1.6, label=look.legend,
        ))
        ax.plot(*center, marker='+', color=MARGIN_COLOR, markersize=10)
    else:
        # A ring when it surrounds a concentric sphere (a full disc, width None, otherwise).
        inner = look.hole
        width = ((shape.radius - inner.radius) * MM_PER_M
                 if isinstance(inner, Sphere) and inner.center == shape.center else None)
        ax.add_patch(Wedge(
            tuple(center), shape.radius * MM_PER_M, 0.0, 360.0, width=width,
            facecolor=DEPTH_FILL_COLOR, edgecolor=MARGIN_COLOR, linewidth=0.8,
            label=look.legend,
        ))
    if look.caption is not None:
        ax.annotate(look.caption, (float(center[0]), float(center[1])),
                    textcoords='offset points', xytext=CAPTION_OFFSET_PT, ha='center',
                    fontsize=8, color='darkgreen')


def _draw_sphere_3d(ax: Axes3D, shape: Shape, look: BarrierLook) -> None:
    """Draw a sphere as a wireframe: faint for a margin, pale green for the shell."""
    mesh = _sphere_mesh(shape.center, shape.radius)
    if look.outline:
        ax.plot_wireframe(*mesh, color=MARGIN_COLOR, linewidth=0.4, alpha=0.45)
    else:
        ax.plot_wireframe(*mesh, color=DEPTH_FILL_COLOR, linewidth=0.5, alpha=0.9)


@dataclass(frozen=True)
class ShapeDrawing:
    """How one shape type is drawn in the path views."""

    top: Callable[[Axes, Shape, BarrierLook], None]       # the top view (x, y)
    three_d: Callable[[Axes3D, Shape, BarrierLook], None]  # the 3-D view
    extent: Callable[[Shape], tuple[np.ndarray, np.ndarray]]  # bounding box (m)
    size: Callable[[Shape], str]                          # its size as text, for labels


# How each barrier shape is drawn: a new shape adds its drawing here (keyed by its type), as in
# esd_ros.ros.visualization.SHAPE_MARKERS.
SHAPE_DRAWINGS: dict[type, ShapeDrawing] = {
    Sphere: ShapeDrawing(_draw_sphere_top, _draw_sphere_3d, _sphere_extent, _sphere_size),
}


def shape_drawing(barrier: Barrier) -> ShapeDrawing:
    """
    Find how a barrier's shape is drawn.

    :param barrier: the barrier.
    :return: its entry in :data:`SHAPE_DRAWINGS`.
    :raises BarrierTypeError: if no drawing is registered for its shape (a ``TypeError``).
    """
    drawing = SHAPE_DRAWINGS.get(type(barrier.shape))
    if drawing is None:
        raise BarrierTypeError(
            f'barrier {barrier.label!r}: no drawing for shape {type(barrier.shape).__name__} '
            f'(known: {", ".join(sorted(cls.__name__ for cls in SHAPE_DRAWINGS))})'
        )
    return drawing


def _enclosed_label(label: str) -> str | None:
    """:return: the label of the tumor margin a depth shell surrounds, None for other labels."""
    if label.startswith(DEPTH_LABEL_PREFIX):
        return tumor_label(label.removeprefix(DEPTH_LABEL_PREFIX))
    return None


def barrier_looks(scenario: Scenario) -> list[tuple[Barrier, BarrierLook]]:
    """
    Decide how each barrier of a scenario is drawn.

    :param scenario: the scenario.
    :return: ``(barrier, look)`` in safe-set order: the first margin carries the legend entry,
        each tumor's margin its name and role, a shell its size and its tumor's margin as hole.
    :raises BarrierTypeError: if a barrier's shape has no drawing.
    """
    barriers = barriers_from_scenario(scenario)
    by_label = {barrier.label: barrier for barrier in barriers}
    roles = {tumor_label(tumor.name): f'{tumor.name} ({"remove" if tumor.remove else "preserve"})'
             for tumor in scenario.tumors}
    looks = []
    legend_given = False
    for barrier in barriers:
        size = f'{SIZE_SYMBOLS[barrier.kind]} = {shape_drawing(barrier).size(barrier.shape)}'
        if barrier.kind is BarrierKind.KEEP_OUT:
            role = roles.get(barrier.label)
            look = BarrierLook(barrier.kind, legend=None if legend_given else MARGIN_LEGEND,
                               caption=None if role is None else f'{role}\n{size}')
            legend_given = True
        else:
            enclosed = by_label.get(_enclosed_label(barrier.label) or '')
            name = DEPTH_SHELL_NAME if enclosed is not None else barrier.label
            look = BarrierLook(barrier.kind, legend=f'{name} {size}',
                               hole=None if enclosed is None else enclosed.shape)
        looks.append((barrier, look))
    return looks


def _scene_limits(runs: Sequence[RunSeries]) -> tuple[np.ndarray, np.ndarray]:
    """:return: (low, high) corners (mm) of a cube holding the scene and every tip path."""
    scenario = runs[0].scenario
    points = [np.asarray(scenario.start)]
    for barrier in barriers_from_scenario(scenario):
        points += list(shape_drawing(barrier).extent(barrier.shape))
    points += [run.tip.values.min(axis=0) for run in runs]
    points += [run.tip.values.max(axis=0) for run in runs]
    stacked = np.vstack(points) * MM_PER_M
    low, high = stacked.min(axis=0), stacked.max(axis=0)
    center = (low + high) / 2.0
    half = (high - low).max() / 2.0 * (1.0 + VIEW_PAD)
    return center - half, center + half


def _draw_top_view(ax: Axes, runs: Sequence[RunSeries], colors: list) -> None:
    scenario = runs[0].scenario
    planner = CutPlanner(scenario)
    # Filled regions first (a stable sort keeps safe-set order otherwise): outlines on top.
    looks = sorted(barrier_looks(scenario), key=lambda item: item[1].outline)
    for barrier, look in looks:
        shape_drawing(barrier).top(ax, barrier.shape, look)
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


def _draw_marking_points(ax: Axes | Axes3D, planner: CutPlanner, *, three_d: bool) -> None:
    from mpl_toolkits.mplot3d import Axes3D

    for unsafe, color, label in ((False, SAFE_POINT_COLOR, 'safe marking point'),
                                 (True, UNSAFE_POINT_COLOR, 'unsafe marking point')):
        points = np.array([p.position for p in planner.marking_points if p.unsafe == unsafe])
        if points.size == 0:
            continue
        points = points * MM_PER_M
        if three_d and isinstance(ax, Axes3D):
            ax.scatter(points[:, 0], points[:, 1], points[:, 2], s=36, color=color,
                       edgecolors='black', linewidths=0.5, zorder=5, label=label)
        else:
            ax.scatter(points[:, 0], points[:, 1], s=36, color=color, edgecolors='black',
                       linewidths=0.5, zorder=5, label=label)


def _draw_3d_view(ax: Axes3D, runs: Sequence[RunSeries], colors: list) -> None:
    scenario = runs[0].scenario
    planner = CutPlanner(scenario)
    for barrier, look in barrier_looks(scenario):
        shape_drawing(barrier).three_d(ax, barrier.shape, look)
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


def _draw_barrier(ax: Axes, runs: Sequence[RunSeries], colors: list, column: int) -> None:
    label = runs[0].labels[column]
    for run, color in zip(runs, colors, strict=True):
        times = run.tip_times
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
        if constraint.min_value is not None and constraint.min_time is not None:
            ax.plot(constraint.min_time, constraint.min_value * MM_PER_M, marker='v',
                    color=color, markersize=6)
    ax.axhline(0.0, color='tab:red', linewidth=1.0, label='h = 0')
    ax.set_ylabel('h (mm)')
    note = ' (dotted: not yet enforced)' if not runs[0].enforced[:, column].all() else ''
    ax.set_title(f'(b) h for {label}{note}', fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(loc='best', fontsize=7, framealpha=0.85)


def _draw_velocity(ax: Axes, run: RunSeries, axis: int) -> None:
    for key, series in (('desired', run.desired), ('safe', run.safe),
                        ('current', run.current)):
        label, color, style, width = VELOCITY_STYLES[key]
        if len(series):
            ax.plot(run.seconds(series), series.values[:, axis] * MM_PER_M, color=color,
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
            f'{unsafe} unsafe (h < -{runs[0].report.tolerance * UM_PER_M:g} um)')


def build_figure(runs: Sequence[RunSeries]) -> Figure:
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
    barrier_axes: list[Axes] = []
    for column in range(constraint_count):
        ax = figure.add_subplot(middle[column],
                                sharex=barrier_axes[0] if barrier_axes else None)
        _draw_barrier(ax, runs, colors, column)
        barrier_axes.append(ax)
    barrier_axes[-1].set_xlabel('time (s)')

    right = columns[2].subgridspec(len(AXIS_NAMES), 1)
    velocity_axes: list[Axes] = []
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
                     ) -> Figure:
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
        times = run.tip_times - run.tip_times[index]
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
    barrier = SafeSet.from_scenario(first.scenario).barriers[column]
    tip_at = {int(t): i for i, t in enumerate(first.pose_stamps_ns)}
    tip_times = first.tip_times
    for key, series in (('safe', first.safe), ('current', first.current)):
        rows = np.array([tip_at.get(int(t), -1) for t in series.stamps_ns], dtype=np.int64)
        series_times = first.seconds(series)
        keep = (rows >= 0) & (np.abs(series_times - tip_times[index]) <= half_window_s)
        if not keep.any():
            continue
        gradient = barrier.gradients(first.tip.values[rows[keep]])
        along = np.sum(gradient * series.values[keep], axis=1)
        label, color, style, width = VELOCITY_STYLES[key]
        normal.plot((series_times[keep] - tip_times[index]) * MS_PER_S,
                    along * MM_PER_M, color=color, linestyle=style, linewidth=width,
                    marker='.', markersize=3, label=f'{label} along grad h')
    near = np.abs(tip_times - tip_times[index]) <= half_window_s
    normal.plot((tip_times[near] - tip_times[index]) * MS_PER_S,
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


def save_figure(figure: Figure, output: Path | str) -> Path:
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
    'SHAPE_DRAWINGS',
    'BarrierLook',
    'PlotError',
    'RunSeries',
    'ShapeDrawing',
    'barrier_looks',
    'build_dip_figure',
    'build_figure',
    'check_overlay',
    'expected_axes_count',
    'plot_bags',
    'read_series',
    'save_figure',
    'shape_drawing',
]

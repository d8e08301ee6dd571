"""
Alpha sweeps: lockstep node-graph runs of one scenario in parallel processes, one bag each.

Each run is a fresh process (multiprocessing 'spawn', one task per process) with its own rclpy
context, its own DDS domain id derived from the parent's, and automatic discovery off
(``ROS_AUTOMATIC_DISCOVERY_RANGE=OFF``): the five nodes of a run share one participant and still
match, while two runs (or anyone else on the machine) can never hear each other. The child
judges its own bag (the work parallelises); the parent prints a progress line and the table, and
writes the figures.

Per run the table says: the smallest h over the enforced constraints, how far the tip went around
each removed tumor, the median clearance to its margin (conservatism), the RMS distance of the tip
to the reference, and the velocity loop's convergence rate ``lambda`` measured from the bag
(Theorem 3 of the paper needs ``lambda > alpha``), with the estimator ``esd verify`` uses.

Nothing here imports rclpy at module level: a child sets its environment before the graph (and
with it rclpy) is imported.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
import json
import math
import multiprocessing
import os
from pathlib import Path
import queue
import sys
import threading
import time
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from esd_ros.analysis.rates import velocity_loop_rate
from esd_ros.bags.signals import TimeSeries
from esd_ros.contract.units import MM_PER_M, UM_PER_M

if TYPE_CHECKING:  # plots imports matplotlib's types only when drawing; this is for the hints
    from esd_ros.analysis.plots import RunSeries

DOMAIN_ID_ENV = 'ROS_DOMAIN_ID'
DISCOVERY_RANGE_ENV = 'ROS_AUTOMATIC_DISCOVERY_RANGE'
# Valid ROS 2 domain ids on Linux are 0..101 (the DDS port mapping runs out above that).
DOMAIN_ID_COUNT = 102
# How often a child reports its plant tick to the parent (s).
PROGRESS_PERIOD_S = 0.25
PROGRESS_BAR_WIDTH = 28
# Without a terminal the progress line is printed at most this often (s).
PLAIN_PROGRESS_PERIOD_S = 5.0
# The key sweep.json files written before the estimator was shared with verify used for lambda.
LEGACY_LAMBDA_KEY = 'lambda_min'
# The min-h-against-alpha figure: linear within +-0.1 um, logarithmic outside.
SYMLOG_LINEAR_UM = 0.1
SYMLOG_TICKS_UM = (-10.0, -1.0, -0.1, 0.0, 0.1, 1.0, 10.0, 100.0, 1000.0)


def tracking_rms(tip: TimeSeries, reference: TimeSeries) -> float | None:
    """
    RMS distance of the tip to the reference over the stamps both have.

    :param tip: /ee_pose positions (m), unique stamps.
    :param reference: /reference points (m), unique stamps.
    :return: the RMS distance (m), or None when no stamp is common to both.
    """
    _, tip_index, reference_index = np.intersect1d(tip.stamps_ns, reference.stamps_ns,
                                                   return_indices=True)
    if tip_index.size == 0:
        return None
    error = tip.values[tip_index] - reference.values[reference_index]
    return float(np.sqrt(np.mean(np.sum(error * error, axis=1))))


@dataclass(frozen=True)
class SweepRow:
    """One run of a sweep, as the table shows it (SI units)."""

    alpha: float                                # 1/s
    bag: str
    error: str | None = None                    # why the run has no result (None: it ran)
    safe: bool = False
    min_h: float | None = None                  # m, over every enforced constraint
    min_h_label: str = ''
    violations: int = 0                         # enforced samples with h < -tolerance
    tolerance: float = 0.0                      # m
    swept_degrees: tuple[float, ...] = ()       # per removed tumor
    median_clearance: tuple[float, ...] = ()    # m, per removed tumor
    tracking_rms: float | None = None           # m
    lambda_low: float | None = None             # 1/s, the judged (5th percentile) rate
    lambda_median: float | None = None          # 1/s
    ticks: int = 0
    wall_seconds: float = 0.0

    @property
    def verdict(self) -> str:
        """:return: SAFE, UNSAFE (with the violation count) or FAILED (with the reason)."""
        if self.error is not None:
            return f'FAILED: {self.error}'
        if self.safe:
            return 'SAFE'
        return f'UNSAFE ({self.violations} samples h < -{self.tolerance * UM_PER_M:g} um)'

    def to_dict(self) -> dict[str, Any]:
        """:return: a JSON-able dict, with the verdict."""
        data = asdict(self)
        data['verdict'] = self.verdict
        return data


def row_from_series(alpha: float, series: RunSeries, *, ticks: int = 0,
                    wall_seconds: float = 0.0) -> SweepRow:
    """
    Summarise one recorded run for the table.

    lambda is :func:`esd_ros.analysis.rates.velocity_loop_rate` over the run's /ee_twist and
    /safe_twist, the plant period the median /ee_pose step: what ``esd verify`` reports.

    :param alpha: the run's CBF gain (1/s).
    :param series: the run read with :func:`esd_ros.analysis.plots.read_series`.
    :param ticks: plant ticks the run took.
    :param wall_seconds: how long it ran.
    :return: the row.
    """
    report = series.report
    enforced = [c for c in report.constraints if c.min_value is not None]
    lowest = min(enforced, key=lambda c: c.min_value or 0.0, default=None)
    tip = series.tip.unique()
    rate = None
    if len(tip) > 1:
        period_ns = int(np.median(np.diff(tip.stamps_ns)))
        rate = velocity_loop_rate(series.current, series.safe, float(alpha), period_ns)
    return SweepRow(
        alpha=float(alpha),
        bag=str(series.path),
        safe=report.safe,
        min_h=None if lowest is None else lowest.min_value,
        min_h_label='' if lowest is None else lowest.label,
        violations=sum(c.violations for c in report.constraints),
        tolerance=report.tolerance,
        swept_degrees=tuple(cut.swept_degrees for cut in report.cuts),
        median_clearance=tuple(cut.median_clearance for cut in report.cuts),
        tracking_rms=tracking_rms(tip, series.reference),
        lambda_low=None if rate is None else rate.lambda_low,
        lambda_median=None if rate is None else rate.lambda_median,
        ticks=ticks,
        wall_seconds=wall_seconds,
    )


def _number(value: float | None, scale: float, digits: int) -> str:
    if value is None or not math.isfinite(value):
        return 'n/a'
    return f'{value * scale:.{digits}f}'


TABLE_COLUMNS = (   # header, width
    ('alpha (1/s)', 11), ('min h (um)', 12), ('swept (deg)', 12), ('clearance (mm)', 15),
    ('tracking (mm)', 14), ('lambda p5/med (1/s)', 21), ('alpha/lambda', 13),
)


def build_table(rows: Sequence[SweepRow]) -> str:
    """
    Format the sweep table, rows in alpha order.

    Columns: alpha; the smallest h over the enforced constraints (um); degrees swept around
    each removed tumor; the median clearance to its margin (mm, conservatism); the RMS distance
    of the tip to the reference (mm); the measured velocity-loop rate lambda, slowest and
    median (1/s, :func:`esd_ros.analysis.rates.velocity_loop_rate`: the 5th percentile is
    the judged rate); alpha over that rate; the verdict.

    :param rows: the runs.
    :return: the table, one line per run after the header.
    """
    header = ''.join(f'{name:>{width}}' for name, width in TABLE_COLUMNS) + '  verdict'
    lines = [header]
    for row in sorted(rows, key=lambda r: r.alpha):
        widths = [width for _, width in TABLE_COLUMNS]
        if row.error is not None:
            cells = [f'{row.alpha:g}'] + ['-'] * (len(widths) - 1)
        else:
            lam = (f'{_number(row.lambda_low, 1.0, 0)}/{_number(row.lambda_median, 1.0, 0)}'
                   if row.lambda_low is not None else 'n/a')
            ratio = (f'{row.alpha / row.lambda_low:.3g}'
                     if row.lambda_low else 'n/a')
            cells = [
                f'{row.alpha:g}',
                _number(row.min_h, UM_PER_M, 3),
                ' '.join(f'{d:.1f}' for d in row.swept_degrees) or '-',
                ' '.join(_number(c, MM_PER_M, 3) for c in row.median_clearance) or '-',
                _number(row.tracking_rms, MM_PER_M, 3),
                lam,
                ratio,
            ]
        lines.append(''.join(f'{cell:>{width}}' for cell, width in zip(cells, widths,
                                                                         strict=True))
                     + f'  {row.verdict}')
    return '\n'.join(lines)


def child_domain_id(parent: int, index: int) -> int:
    """
    Choose the DDS domain id of run ``index``: distinct from the parent's and each other's.

    :param parent: the parent's ROS_DOMAIN_ID.
    :param index: the run's index (0-based), below DOMAIN_ID_COUNT - 1.
    :return: a domain id in 0..101.
    """
    return (parent + 1 + index) % DOMAIN_ID_COUNT


def parent_domain_id() -> int:
    """:return: this process's ROS_DOMAIN_ID (0 when unset or not a number)."""
    try:
        return int(os.environ.get(DOMAIN_ID_ENV, '0')) % DOMAIN_ID_COUNT
    except ValueError:
        return 0


@dataclass(frozen=True)
class SweepJob:
    """One run of a sweep, as sent to a child process (picklable)."""

    index: int
    scenario: str          # resolved scenario file
    alpha: float
    bag: str
    duration: float | None
    rate_hz: float
    domain_id: int
    node_parameters: dict[str, dict[str, Any]] = field(default_factory=dict)


# The progress queue of a child process, set by the pool initializer.
_progress_queue: Any = None


def _init_child(progress: Any) -> None:
    global _progress_queue
    _progress_queue = progress


def run_job(job: SweepJob) -> SweepRow:
    """
    Run one lockstep graph in this (fresh) process and summarise its bag.

    :param job: what to run.
    :return: the row; a failed run gives a row with ``error`` set, never an exception.
    """
    # Before rclpy is imported (by the graph): an isolated DDS participant of our own.
    os.environ[DOMAIN_ID_ENV] = str(job.domain_id)
    os.environ[DISCOVERY_RANGE_ENV] = 'OFF'
    from esd_ros.analysis.plots import read_series
    from esd_ros.bags.reader import BagReadError
    from esd_ros.ros.graph import GraphError, GraphOptions, InProcessGraph

    options = GraphOptions(scenario=job.scenario, bag=Path(job.bag), duration=job.duration,
                           alpha=job.alpha, rate_hz=job.rate_hz,
                           node_parameters=job.node_parameters)
    started = time.monotonic()
    try:
        with InProcessGraph(options) as graph:
            reporter = _TickReporter(job.index, graph, _progress_queue)
            reporter.start()
            try:
                result = graph.run()
            finally:
                reporter.stop()
    except (GraphError, ValueError, OSError) as err:
        return SweepRow(alpha=job.alpha, bag=job.bag, error=f'the graph failed: {err}')
    if result.interrupted:
        return SweepRow(alpha=job.alpha, bag=job.bag, error='interrupted',
                        ticks=result.ticks)
    try:
        series = read_series(job.bag)
    except BagReadError as err:
        return SweepRow(alpha=job.alpha, bag=job.bag, error=str(err), ticks=result.ticks)
    return row_from_series(job.alpha, series, ticks=result.ticks,
                           wall_seconds=time.monotonic() - started)


class _TickReporter:
    """A thread that sends the plant's tick to the parent while the graph runs."""

    def __init__(self, index: int, graph: Any, progress: Any) -> None:
        self._index = index
        self._graph = graph
        self._progress = progress
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def start(self) -> None:
        if self._progress is not None:
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        self._send()

    def _send(self) -> None:
        if self._progress is not None:
            self._progress.put((self._index, int(self._graph.plant.tick)))

    def _loop(self) -> None:
        while not self._stop.wait(PROGRESS_PERIOD_S):
            self._send()


class ProgressLine:
    """A one-line progress bar on stderr: sim ticks done over all runs, runs done, ETA."""

    def __init__(self, label: str, totals: Sequence[int], stream: TextIO | None = None) -> None:
        """
        Start the bar.

        :param label: what runs (the scenario).
        :param totals: expected plant ticks per run.
        :param stream: where to write (default stderr).
        """
        self._label = label
        self._totals = list(totals)
        self._done_ticks = [0] * len(totals)
        self._finished = 0
        self._stream = stream or sys.stderr
        self._tty = bool(getattr(self._stream, 'isatty', lambda: False)())
        self._start = time.monotonic()
        self._last_plain = -math.inf

    def update(self, index: int, tick: int) -> None:
        """Record run ``index`` at plant tick ``tick``."""
        self._done_ticks[index] = min(max(self._done_ticks[index], tick), self._totals[index])

    def finish_run(self, index: int) -> None:
        """Mark run ``index`` finished (whatever its outcome)."""
        self._done_ticks[index] = self._totals[index]
        self._finished += 1

    def text(self) -> str:
        """:return: the current progress line."""
        total = max(sum(self._totals), 1)
        fraction = sum(self._done_ticks) / total
        filled = round(fraction * PROGRESS_BAR_WIDTH)
        elapsed = time.monotonic() - self._start
        eta = elapsed * (1.0 - fraction) / fraction if fraction > 0 else math.nan
        eta_text = f'{eta:.0f} s' if math.isfinite(eta) else '?'
        return (f'{self._label} [{"#" * filled}{"." * (PROGRESS_BAR_WIDTH - filled)}] '
                f'{fraction * 100:3.0f}%  {self._finished}/{len(self._totals)} runs  '
                f'{elapsed:.0f} s elapsed, eta {eta_text}')

    def show(self, *, force: bool = False) -> None:
        """Redraw (a terminal) or print a line every few seconds (a log)."""
        if self._tty:
            self._stream.write('\r' + self.text())
            self._stream.flush()
        elif force or time.monotonic() - self._last_plain >= PLAIN_PROGRESS_PERIOD_S:
            self._last_plain = time.monotonic()
            self._stream.write(self.text() + '\n')
            self._stream.flush()

    def close(self) -> None:
        """End the line."""
        self.show(force=True)
        if self._tty:
            self._stream.write('\n')
            self._stream.flush()


def run_sweep(jobs: Sequence[SweepJob], *, processes: int, progress: ProgressLine | None = None,
              on_row: Callable[[SweepRow], None] | None = None) -> list[SweepRow]:
    """
    Run the jobs in parallel fresh processes and collect their rows.

    :param jobs: the runs (``index`` 0..n-1).
    :param processes: how many at once.
    :param progress: progress line to update, or None.
    :param on_row: called with each row as its run finishes.
    :return: one row per job, in job order.
    """
    context = multiprocessing.get_context('spawn')
    ticks: Any = context.Queue()
    rows: list[SweepRow | None] = [None] * len(jobs)
    with ProcessPoolExecutor(max_workers=processes, mp_context=context,
                             initializer=_init_child, initargs=(ticks,),
                             max_tasks_per_child=1) as pool:
        futures: dict[Future, SweepJob] = {pool.submit(run_job, job): job for job in jobs}
        pending = set(futures)
        while pending:
            _drain_ticks(ticks, progress)
            for future in [f for f in pending if f.done()]:
                pending.discard(future)
                job = futures[future]
                try:
                    row = future.result()
                except Exception as err:  # noqa: BLE001 - a dead child is a failed run
                    row = SweepRow(alpha=job.alpha, bag=job.bag,
                                   error=f'the run process failed: {err!r}')
                rows[job.index] = row
                if progress is not None:
                    progress.finish_run(job.index)
                if on_row is not None:
                    on_row(row)
            if progress is not None:
                progress.show()
            time.sleep(PROGRESS_PERIOD_S)
    _drain_ticks(ticks, None)
    return [row for row in rows if row is not None]


def _drain_ticks(ticks: Any, progress: ProgressLine | None) -> None:
    while True:
        try:
            index, tick = ticks.get_nowait()
        except queue.Empty:
            return
        if progress is not None:
            progress.update(index, tick)


def first_crossing(rows: Sequence[SweepRow], threshold: float) -> tuple[float, float] | None:
    """
    Find where min h first drops below a threshold as alpha grows.

    :param rows: completed runs.
    :param threshold: h level (m), e.g. 0 or -tolerance.
    :return: (the largest alpha still at or above it, the next alpha, below it), or None when
        no run is below it or the smallest alpha already is.
    """
    done = sorted(((r.alpha, r.min_h) for r in rows if r.error is None and r.min_h is not None),
                  key=lambda pair: pair[0])
    for (previous_alpha, previous_h), (alpha, min_h) in zip(done, done[1:], strict=False):
        if previous_h >= threshold > min_h:
            return previous_alpha, alpha
    return None


def write_json(rows: Sequence[SweepRow], path: Path, *, scenario: str) -> Path:
    """
    Write the rows as JSON.

    :param rows: the runs.
    :param path: the file.
    :param scenario: the swept scenario's name.
    :return: the path.
    """
    data = {'scenario': scenario, 'runs': [row.to_dict() for row in sorted(
        rows, key=lambda r: r.alpha)]}
    path.write_text(json.dumps(data, indent=2) + '\n', encoding='utf-8')
    return path


def read_json(path: Path) -> tuple[str, list[SweepRow]]:
    """
    Read rows written by :func:`write_json` (to redraw the figures of a finished sweep).

    :param path: the sweep.json file.
    :return: (scenario name, rows).
    :raises ValueError: naming the file when it is not a sweep's JSON.
    """
    try:
        data = json.loads(path.read_text(encoding='utf-8'))
        rows = []
        for run in data['runs']:
            fields = {key: value for key, value in run.items() if key != 'verdict'}
            if LEGACY_LAMBDA_KEY in fields:   # a sweep.json written before lambda_low
                fields['lambda_low'] = fields.pop(LEGACY_LAMBDA_KEY)
            for key in ('swept_degrees', 'median_clearance'):
                fields[key] = tuple(fields[key])
            rows.append(SweepRow(**fields))
        return str(data['scenario']), rows
    except (OSError, KeyError, TypeError, json.JSONDecodeError) as err:
        raise ValueError(f'{path}: not a sweep table: {err}') from err


def build_alpha_figure(rows: Sequence[SweepRow], scenario: str) -> Any:
    """
    Draw min h and conservatism against alpha, with the measured lambda: where safety breaks.

    :param rows: the runs (failed ones are left out).
    :param scenario: the scenario's name, for the title.
    :return: a :class:`matplotlib.figure.Figure`.
    """
    from matplotlib.figure import Figure

    done = sorted((r for r in rows if r.error is None and r.min_h is not None),
                  key=lambda r: r.alpha)
    alphas = np.array([r.alpha for r in done])
    min_h_um = np.array([r.min_h for r in done], dtype=float) * UM_PER_M
    figure = Figure(figsize=(13.0, 5.0), dpi=100, layout='constrained')
    conservatism, safety = figure.subplots(1, 2)
    clearance = np.array([r.median_clearance[0] * MM_PER_M if r.median_clearance else np.nan
                          for r in done])
    conservatism.semilogx(alphas, min_h_um / MM_PER_M, 'o-', label='min h')
    conservatism.semilogx(alphas, clearance, 's--', label='median clearance during the cut')
    conservatism.set_xlabel('alpha (1/s)')
    conservatism.set_ylabel('mm')
    conservatism.set_title('conservatism: distance kept from the margin')
    conservatism.grid(True, which='both', alpha=0.3)
    conservatism.legend()

    colors = ['tab:green' if r.safe else 'tab:red' for r in done]
    safety.plot(alphas, min_h_um, color='tab:gray', linewidth=1.0)
    safety.scatter(alphas, min_h_um, c=colors, zorder=3, label='min h (green safe, red unsafe)')
    safety.set_xscale('log')
    safety.set_yscale('symlog', linthresh=SYMLOG_LINEAR_UM)
    ticks = [t for t in SYMLOG_TICKS_UM if min_h_um.min() * 1.5 <= t <= min_h_um.max() * 1.5]
    safety.set_yticks(ticks, [f'{t:g}' for t in ticks])
    tolerance_um = done[0].tolerance * UM_PER_M if done else 1.0
    safety.axhline(0.0, color='black', linewidth=0.8)
    safety.axhline(-tolerance_um, color='tab:red', linestyle='--', linewidth=1.0,
                   label=f'verifier tolerance -{tolerance_um:g} um')
    lambdas = [r.lambda_low for r in done if r.lambda_low is not None]
    medians = [r.lambda_median for r in done if r.lambda_median is not None]
    if lambdas:
        high = max(medians or lambdas)
        safety.axvspan(min(lambdas), high, color='tab:orange', alpha=0.2,
                       label=f'measured lambda {min(lambdas):.0f}-{high:.0f} 1/s '
                       '(p5-median)')
    for threshold, text in ((0.0, 'h < 0'), (-tolerance_um, 'unsafe')):
        bracket = first_crossing(done, threshold / UM_PER_M)
        if bracket is not None:
            safety.axvline(bracket[1], color='tab:purple', linestyle=':', linewidth=1.0)
            safety.annotate(f'{text} from alpha = {bracket[1]:g}\n(not at {bracket[0]:g})',
                            (bracket[1], threshold), textcoords='offset points',
                            xytext=(6, 18 if threshold == 0.0 else -30), fontsize=8,
                            color='tab:purple')
    safety.set_xlabel('alpha (1/s)')
    safety.set_ylabel('min h (um, symlog)')
    safety.set_title('safety: min h against alpha')
    safety.grid(True, which='both', alpha=0.3)
    safety.legend(fontsize=8)
    figure.suptitle(f'{scenario}: alpha sweep ({len(done)} runs)')
    return figure


__all__ = [
    'ProgressLine',
    'SweepJob',
    'SweepRow',
    'build_alpha_figure',
    'build_table',
    'child_domain_id',
    'first_crossing',
    'parent_domain_id',
    'read_json',
    'row_from_series',
    'run_job',
    'run_sweep',
    'tracking_rms',
    'write_json',
]

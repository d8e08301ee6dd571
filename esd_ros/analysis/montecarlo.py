"""
Monte Carlo safety runs on the pure-numpy loop, in parallel processes.

Two studies (``esd robustness``):

- one scenario under a seeded disturbance, per seed, with and without the robust (ISSf) term;
- random scenarios (``SCENARIO = random``), one per seed, summarised by what was drawn.

Every run is judged by the same offline verification as a bag (:func:`verify_trajectory`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
import math
import multiprocessing
import sys
from typing import Any

import numpy as np

from esd_ros.analysis.verify import verify_trajectory
from esd_ros.contract.modes import ReferenceMode
from esd_ros.contract.units import MM_PER_M
from esd_ros.core.disturbance import DisturbanceSpec, disturbance_bound
from esd_ros.core.scenario import Scenario
from esd_ros.core.scenario_gen import random_scenario
from esd_ros.core.sim import SimConfig, simulate

RANDOM_SCENARIOS = 'random'
PROGRESS_WIDTH = 30


@dataclass(frozen=True)
class RunOutcome:
    seed: int
    variant: str            # 'nominal filter' / 'robust (ISSf)' / 'random'
    min_h: float            # m, over every enforced constraint
    violations: int         # samples below -tolerance
    swept_degrees: float    # around the (first) removed tumor
    torque_bound: float     # ||d||_inf of the run (0 for none)
    facts: dict[str, Any]   # what was drawn (random scenarios)
    task_problems: tuple[str, ...] = ()   # verify's: why the task was not done (if not)


def _judge(scenario: Scenario, config: SimConfig, seed: int, variant: str,
           facts: dict[str, Any]) -> RunOutcome:
    trajectory = simulate(scenario, config)
    report = verify_trajectory(scenario, trajectory.time_ns, trajectory.tip_positions)
    values = [c.min_value for c in report.constraints if c.min_value is not None]
    return RunOutcome(
        seed=seed,
        variant=variant,
        min_h=min(values) if values else math.inf,
        violations=sum(c.violations for c in report.constraints),
        swept_degrees=report.cuts[0].swept_degrees if report.cuts else 0.0,
        torque_bound=disturbance_bound(config.disturbance) if config.disturbance else 0.0,
        facts=facts,
        task_problems=tuple(report.task.problems) if report.task is not None else (),
    )


def disturbed_run(scenario: Scenario, config: SimConfig, seed: int, variant: str) -> RunOutcome:
    """
    Run one seed of a disturbance study (a process-pool task).

    :param scenario: the scenario.
    :param config: the sim configuration; its disturbance's seed is replaced by ``seed``.
    :param seed: the run's seed.
    :param variant: label of the filter variant.
    :return: the outcome.
    """
    disturbance = config.disturbance or DisturbanceSpec()
    seeded = replace(config, disturbance=replace(disturbance, seed=seed))
    return _judge(scenario, seeded, seed, variant, {})


def random_run(seed: int, config: SimConfig,
               reference: ReferenceMode | None = None) -> RunOutcome:
    """
    Run one random scenario (a process-pool task).

    :param seed: the scenario's seed.
    :param config: the sim configuration (its alpha is overridden by the scenario's).
    :param reference: how the reference moves (None: the generated scenario's, time).
    :return: the outcome, with what was drawn in ``facts``.
    """
    generated = random_scenario(seed)
    scenario = (generated.scenario if reference is None
                else generated.scenario.with_overrides(reference=reference))
    facts = {
        'tumors': len(scenario.tumors),
        'unsafe_points': generated.unsafe_points,
        'alpha': scenario.alpha,
        'min_gap_mm': _min_gap_mm(scenario),
    }
    return _judge(scenario, replace(config, alpha=None), seed, RANDOM_SCENARIOS, facts)


def _min_gap_mm(scenario: Scenario) -> float | None:
    gaps = [
        math.dist(a.center, b.center) - a.margin - b.margin
        for i, a in enumerate(scenario.tumors) for b in scenario.tumors[i + 1:]
    ]
    return min(gaps) * MM_PER_M if gaps else None


def run_parallel(
    tasks: Sequence[tuple[Callable[..., RunOutcome], tuple]],
    *,
    jobs: int,
    progress: bool = True,
) -> list[RunOutcome]:
    """
    Run tasks in worker processes with a progress bar on stderr.

    :param tasks: (function, arguments) pairs; functions must be module-level (picklable).
    :param jobs: worker processes (1 runs in this process).
    :param progress: draw the progress bar.
    :return: the outcomes, in task order.
    """
    outcomes: list[RunOutcome | None] = [None] * len(tasks)
    if jobs <= 1:
        for index, (function, arguments) in enumerate(tasks):
            outcomes[index] = function(*arguments)
            _progress(index + 1, len(tasks), progress)
    else:
        # spawn: workers must not inherit a parent's DDS participants or threads.
        context = multiprocessing.get_context('spawn')
        with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
            futures = {pool.submit(function, *arguments): index
                       for index, (function, arguments) in enumerate(tasks)}
            for done, future in enumerate(as_completed(futures), start=1):
                outcomes[futures[future]] = future.result()
                _progress(done, len(tasks), progress)
    if progress:
        print(file=sys.stderr)
    return [outcome for outcome in outcomes if outcome is not None]


def _progress(done: int, total: int, enabled: bool) -> None:
    if not enabled:
        return
    filled = round(PROGRESS_WIDTH * done / total)
    bar = '#' * filled + '-' * (PROGRESS_WIDTH - filled)
    print(f'\r[{bar}] {done}/{total} runs', end='', file=sys.stderr, flush=True)


def summarize_variants(outcomes: Iterable[RunOutcome]) -> list[dict[str, Any]]:
    """
    Summarise a disturbance study per filter variant.

    :param outcomes: the runs.
    :return: one row per variant: runs, unsafe runs, worst and median min h (m).
    """
    rows = []
    by_variant: dict[str, list[RunOutcome]] = {}
    for outcome in outcomes:
        by_variant.setdefault(outcome.variant, []).append(outcome)
    for variant, runs in by_variant.items():
        minima = np.array([run.min_h for run in runs])
        rows.append({
            'variant': variant,
            'runs': len(runs),
            'unsafe_runs': sum(run.violations > 0 for run in runs),
            'worst_min_h_m': float(minima.min()),
            'median_min_h_m': float(np.median(minima)),
            'torque_bound': runs[0].torque_bound,
        })
    return rows


def summarize_random(outcomes: Sequence[RunOutcome]) -> list[dict[str, Any]]:
    """
    Summarise random-scenario runs by tumor count and number of unsafe marking points.

    :param outcomes: the runs.
    :return: rows per (tumors, unsafe points) group plus a final 'all' row.
    """
    groups: dict[tuple, list[RunOutcome]] = {}
    for outcome in outcomes:
        key = (outcome.facts['tumors'], outcome.facts['unsafe_points'])
        groups.setdefault(key, []).append(outcome)
    rows = []
    for (tumors, unsafe), runs in sorted(groups.items()):
        rows.append(_random_row(f'{tumors} tumors, {unsafe} unsafe points', runs))
    rows.append(_random_row('all', list(outcomes)))
    return rows


def _random_row(label: str, runs: Sequence[RunOutcome]) -> dict[str, Any]:
    minima = np.array([run.min_h for run in runs])
    alphas = [run.facts['alpha'] for run in runs]
    return {
        'group': label,
        'runs': len(runs),
        'unsafe_runs': sum(run.violations > 0 for run in runs),
        'worst_min_h_m': float(minima.min()),
        'median_swept_deg': float(np.median([run.swept_degrees for run in runs])),
        'tasks_not_done': sum(bool(run.task_problems) for run in runs),
        'alpha_range': (float(min(alphas)), float(max(alphas))),
    }

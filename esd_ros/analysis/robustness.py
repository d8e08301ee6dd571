"""
The stated robustness bound under a bounded joint torque, and the disturbance study built on it.

Under a torque bounded by ``D_i`` per joint the model-free loop ``u = -kd J^+ e`` tracks with a
joint-velocity error ``<= D_i / kd_i`` (steady state), i.e. a tip-velocity error
``e_max = max_x sum_i ||J_i(q)|| D_i / kd_i`` over the reference path, so the CBF condition
degrades to ``h' >= -alpha h - e_max`` and ``h >= -gamma(||d||) = -e_max / alpha``. The robust
variant adds that margin to every constraint (``disturbance_margin = e_max``), which restores
``h >= 0`` in the same argument. ``esd robustness`` parses, calls :func:`disturbance_study` or
:func:`random_study` and prints.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from esd_ros.analysis.montecarlo import (
    disturbed_run,
    random_run,
    run_parallel,
    summarize_random,
    summarize_variants,
)
from esd_ros.contract.modes import ReferenceMode
from esd_ros.core.disturbance import DisturbanceSpec
from esd_ros.core.planner import reference_waypoints
from esd_ros.core.robot import EndoscopeRobot
from esd_ros.core.scenario import Scenario
from esd_ros.core.sim import SimConfig, effective_alpha

NOMINAL = 'nominal filter'
ROBUST = 'robust (ISSf margin)'


def tip_velocity_error_bound(scenario: Scenario, spec: DisturbanceSpec, kd: np.ndarray) -> float:
    """
    Bound the tip-velocity tracking error a bounded joint torque causes (the stated gamma).

    :param scenario: the scenario (its reference path spans the workspace used).
    :param spec: the disturbance.
    :param kd: the controller's per-joint gains.
    :return: e_max (m/s) = max over the path's waypoints of sum_i ||J e_i|| D_i / kd_i.
    """
    robot = EndoscopeRobot()
    joint_error = np.asarray(spec.torque_bound) / kd  # per-joint velocity error bound
    return max(
        float(np.linalg.norm(robot.jacobian(robot.inverse_kinematics(point)), axis=0)
              @ joint_error)
        for point in reference_waypoints(scenario)
    )


@dataclass(frozen=True)
class StatedBound:
    """What the argument above promises for one scenario and disturbance."""

    tip_velocity_error: float   # e_max (m/s)
    alpha: float                # the scenario's effective CBF gain (1/s)

    @property
    def gamma(self) -> float:
        """:return: e_max / alpha (m): the bound is h >= -gamma for this gamma of ||d||."""
        return self.tip_velocity_error / self.alpha


def stated_bound(scenario: Scenario, spec: DisturbanceSpec, kd: np.ndarray) -> StatedBound:
    """
    State the bound for a scenario under a disturbance.

    :param scenario: the scenario.
    :param spec: the disturbance.
    :param kd: the controller's per-joint gains.
    :return: e_max and alpha (gamma = e_max / alpha).
    """
    return StatedBound(tip_velocity_error_bound(scenario, spec, kd),
                       effective_alpha(scenario, None))


def disturbance_study(
    scenario: Scenario, spec: DisturbanceSpec, seeds: Sequence[int], kd: np.ndarray, *,
    duration: float | None = None, margin: float | None = None,
    issf_epsilon: float | None = None, jobs: int = 1, progress: bool = False,
) -> dict[str, Any]:
    """
    Run each seed with the nominal filter and with the robust margin, against the stated bound.

    :param scenario: the scenario.
    :param spec: the plant's disturbance.
    :param seeds: the seeds.
    :param kd: the controller's per-joint gains (for the stated bound).
    :param duration: run length (s); None: the scenario's.
    :param margin: the robust variant's disturbance margin (m/s); None: the stated e_max.
    :param issf_epsilon: also the ISSf term ``||grad h||^2 / epsilon`` (None: not).
    :param jobs: worker processes.
    :param progress: print progress on stderr.
    :return: the study's result (JSON-able): rows per variant and the stated bound.
    """
    config = SimConfig(duration=duration, disturbance=spec)
    bound = stated_bound(scenario, spec, kd)
    robust = replace(config, disturbance_margin=margin if margin is not None
                     else bound.tip_velocity_error, issf_epsilon=issf_epsilon)
    tasks = [(disturbed_run, (scenario, config, seed, NOMINAL)) for seed in seeds]
    tasks += [(disturbed_run, (scenario, robust, seed, ROBUST)) for seed in seeds]
    rows = summarize_variants(run_parallel(tasks, jobs=jobs, progress=progress))
    return {
        'study': 'disturbance', 'scenario': scenario.name, 'disturbance': spec.to_spec(),
        'torque_bound_inf': max(spec.torque_bound), 'alpha': bound.alpha,
        'tip_velocity_error_bound_m_s': bound.tip_velocity_error, 'gamma_m': bound.gamma,
        'robust_margin_m_s': robust.disturbance_margin, 'rows': rows,
    }


def random_study(spec: DisturbanceSpec, seeds: Sequence[int], *, duration: float | None = None,
                 jobs: int = 1, progress: bool = False,
                 reference: ReferenceMode | None = None) -> dict[str, Any]:
    """
    Run one random scenario per seed.

    :param spec: the plant's disturbance.
    :param seeds: the seeds.
    :param duration: run length (s); None: each scenario's.
    :param jobs: worker processes.
    :param progress: print progress on stderr.
    :param reference: how the reference moves (None: the generated scenarios', time).
    :return: the study's result (JSON-able): rows per group of scenarios, and every run whose
        task was not done with verify's reasons.
    """
    config = SimConfig(duration=duration, disturbance=spec)
    outcomes = run_parallel([(random_run, (seed, config, reference)) for seed in seeds],
                            jobs=jobs, progress=progress)
    not_done = [{'seed': run.seed, 'swept_deg': run.swept_degrees,
                 'reasons': list(run.task_problems)}
                for run in sorted(outcomes, key=lambda run: run.seed) if run.task_problems]
    return {'study': 'random scenarios', 'disturbance': spec.to_spec(),
            'reference': (reference or ReferenceMode.TIME).value,
            'rows': summarize_random(outcomes), 'tasks_not_done': not_done}


def study_unsafe(result: dict[str, Any]) -> bool:
    """
    Tell whether a study failed: a robust run (or any random scenario) was unsafe.

    :param result: from :func:`disturbance_study` or :func:`random_study`.
    :return: True when the exit status is UNSAFE.
    """
    random = result['study'] != 'disturbance'
    return any(row['unsafe_runs'] for row in result['rows']
               if random or row.get('variant', ROBUST) == ROBUST)


__all__ = [
    'NOMINAL',
    'ROBUST',
    'StatedBound',
    'disturbance_study',
    'random_study',
    'stated_bound',
    'study_unsafe',
    'tip_velocity_error_bound',
]

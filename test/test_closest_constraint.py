"""
The paper's "closest barrier only" rule as a filter option (``constraints: closest``).

With ``all`` (the default) every enforced barrier is a row of the QP; with ``closest`` only the
enforced barrier of smallest h is, so the command promises nothing about the others. Measured
on the four bundled scenarios (docs/fidelity.md): SAFE either way, and the closest rule keeps
the tip nearer to the preserved tumor (less conservative).
"""

from __future__ import annotations

import numpy as np
import pytest

from esd_ros.analysis.verify import verify_trajectory
from esd_ros.contract.modes import ConstraintRule
from esd_ros.core.scenario import load_scenario
from esd_ros.core.sim import SimConfig, simulate
from esd_ros.core.stages import SafetyStage

ALPHA = 0.4   # 1/s


def test_only_the_enforced_barrier_of_smallest_h_is_a_row() -> None:
    scenario = load_scenario('scenario2')
    target, preserved = scenario.tumors[0], scenario.tumors[1]
    # Between the two margins, nearer the preserved tumor's: both enforced, moving at both.
    between = (np.array(target.center) + np.array(preserved.center)) / 2.0
    toward_both = np.array([0.0, 0.0, -2e-3])
    for rule, finite_rows in ((ConstraintRule.ALL, 2), (ConstraintRule.CLOSEST, 1)):
        stage = SafetyStage.from_scenario(scenario, alpha=ALPHA, constraints=rule)
        result, values = stage(between, toward_both)
        finite = np.isfinite(result.constraint_slack)
        assert finite.sum() == finite_rows, (rule, result.constraint_slack)
        if rule is ConstraintRule.CLOSEST:
            assert finite[int(np.argmin(values))]


def test_the_closest_rule_is_less_conservative_and_still_safe_in_scenario2() -> None:
    scenario = load_scenario('scenario2')
    minima = {}
    for rule in ConstraintRule:
        trajectory = simulate(scenario, SimConfig(constraints=rule))
        report = verify_trajectory(scenario, trajectory.time_ns, trajectory.tip_positions)
        assert report.verdict.value == 'SAFE', (rule, report.reasons)
        minima[rule] = {c.label: c.min_value for c in report.constraints}
    # measured: the preserved tumor 1.123 mm (all) against 0.792 mm (closest)
    assert (minima[ConstraintRule.CLOSEST]['tumor/preserved']
            < minima[ConstraintRule.ALL]['tumor/preserved'] - 0.2e-3)


def test_the_safety_filter_node_takes_the_rule_and_refuses_another(context: object) -> None:
    from rclpy.parameter import Parameter

    from esd_ros.ros.nodes.safety_filter import SafetyFilterNode

    base = [Parameter('scenario', value='scenario2'), Parameter('mode', value='lockstep'),
            Parameter('use_sim_time', value=True)]
    node = SafetyFilterNode(context=context,
                            parameter_overrides=[*base, Parameter('constraints', value='closest')])
    try:
        assert node.stage.constraints is ConstraintRule.CLOSEST
    finally:
        node.destroy_node()
    with pytest.raises(ValueError, match="constraints must be one of all, closest, got 'near'"):
        SafetyFilterNode(context=context,
                         parameter_overrides=[*base, Parameter('constraints', value='near')])

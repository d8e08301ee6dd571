"""
The progress reference: it waits for a tip the filter slows, so the cut is made at low alpha.

With the paper's time reference, alpha = 0.1 leaves scenarios 2-4 cut only 94-107 deg (the
reference runs ahead and kp pulls the tip the short way back); with ``reference: progress`` the
cut completes from alpha 0.05 to 10, safe. The pure loop runs at the lowest rate the CBF bound
allows for each alpha (esd_ros.core.bounds.alpha_limit), to keep the test short.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from esd_ros.analysis.verify import verify_trajectory
from esd_ros.contract.modes import ReferenceMode
from esd_ros.core.bounds import check_alpha
from esd_ros.core.brake import stable_gains
from esd_ros.core.controller import DEFAULT_KD
from esd_ros.core.planner import (
    DEFAULT_PROGRESS_LEAD_M,
    CutPlanner,
    ProgressReference,
    ReferencePath,
    approach_time,
    tip_progress,
)
from esd_ros.core.scenario import ScenarioError, load_scenario, scenario_from_dict
from esd_ros.core.sim import SimConfig, simulate

MIN_SWEPT_DEG = 340.0   # the bar (verify's TASK_NOT_DONE bar is 330 deg)
# Hz: the lowest rate whose loop bound admits each alpha (alpha_limit: 3.5 1/s at 100 Hz)
RATE_FOR_ALPHA = {0.05: 100.0, 0.1: 100.0, 10.0: 300.0}
SPEED = 2e-3            # m/s


def _config(alpha: float) -> SimConfig:
    rate = RATE_FOR_ALPHA[alpha]
    assert check_alpha(alpha, rate) is None
    return SimConfig(rate_hz=rate, kd=stable_gains(DEFAULT_KD, rate))


def test_path_arc_length_points_and_projection() -> None:
    path = ReferencePath(np.array([[0.0, 0.0, 0.0], [3e-3, 0.0, 0.0], [3e-3, 4e-3, 0.0]]), SPEED)
    assert path.length == pytest.approx(7e-3, abs=1e-15)
    point, tangent = path.point_at(5e-3)
    np.testing.assert_allclose(point, [3e-3, 2e-3, 0.0], atol=1e-15)
    np.testing.assert_allclose(tangent, [0.0, 1.0, 0.0])
    end, still = path.point_at(1.0)
    np.testing.assert_allclose(end, [3e-3, 4e-3, 0.0])
    assert not still.any()
    # Nearest point, within the window only: the corner point, or the window's end.
    assert path.project(np.array([4e-3, -1e-3, 0.0]), 0.0, 7e-3) == pytest.approx(3e-3)
    assert path.project(np.array([3e-3, 3e-3, 0.0]), 0.0, 4e-3) == pytest.approx(4e-3)
    assert path.project(np.array([0.0, 0.0, 0.0]), 2e-3, 7e-3) == pytest.approx(2e-3)


def test_the_reference_runs_at_the_path_speed_and_waits_for_a_held_tip() -> None:
    path = ReferencePath(np.array([[0.0, 0.0, 0.0], [20e-3, 0.0, 0.0]]), SPEED)
    follower = ProgressReference(path)
    tip = np.zeros(3)
    follower.sample(0.0, tip)
    point, velocity = follower.sample(0.5, tip)
    # Free to move: half a second at the path speed.
    assert point == pytest.approx((1e-3, 0.0, 0.0))
    assert velocity == pytest.approx((SPEED, 0.0, 0.0))
    for step in range(2, 40):      # the tip stays where it is for 19 s
        point, velocity = follower.sample(step * 0.5, tip)
    assert point[0] == pytest.approx(DEFAULT_PROGRESS_LEAD_M)
    assert velocity == (0.0, 0.0, 0.0)
    # The tip moves on: the reference runs at the path speed again, up to the lead.
    moved = np.array([2.5e-3, 0.3e-3, 0.0])
    arcs = [follower.sample(time, moved)[0][0] for time in (20.0, 20.5, 21.0)]
    assert follower.tip_arc == pytest.approx(2.5e-3)
    np.testing.assert_allclose(arcs, [3e-3, 4e-3, 2.5e-3 + DEFAULT_PROGRESS_LEAD_M],
                               rtol=0.0, atol=1e-15)


def test_tip_progress_never_jumps_to_a_part_of_the_path_that_passes_near() -> None:
    # A loop that comes back near its start: the tip at the start is not at the loop's end.
    loop = np.array([[0.0, 0.0, 0.0], [4e-3, 0.0, 0.0], [4e-3, 4e-3, 0.0], [0.0, 4e-3, 0.0],
                     [0.0, 0.2e-3, 0.0]])
    path = ReferencePath(loop, SPEED)
    positions = np.array([[0.0, 0.1e-3, 0.0], [1e-3, 0.0, 0.0], [2e-3, 0.0, 0.0]])
    np.testing.assert_allclose(tip_progress(path, positions), [0.0, 1e-3, 2e-3], atol=1e-15)


def test_the_scenario_key_the_default_and_its_refusal() -> None:
    scenario = load_scenario('scenario3')
    assert scenario.reference is ReferenceMode.TIME
    assert 'reference' not in scenario.to_dict()   # the paper's /scenario text is unchanged
    progress = scenario.with_overrides(reference=ReferenceMode.PROGRESS)
    assert progress.to_dict()['reference'] == 'progress'
    assert scenario_from_dict(progress.to_dict()).reference is ReferenceMode.PROGRESS
    bad = dict(scenario.to_dict(), reference='ahead')
    with pytest.raises(ScenarioError, match="reference: Input should be 'time' or 'progress'"):
        scenario_from_dict(bad)
    # A progress run is longer by default: the CBF's approach at alpha takes its time.
    waited = approach_time(progress)
    assert waited == pytest.approx(math.log(4.5 / 0.5) / 0.4)   # 4.5 mm to the first point
    assert CutPlanner(progress).duration > CutPlanner(scenario).duration + waited
    slower = progress.with_overrides(alpha=0.05)
    assert CutPlanner(slower).duration > CutPlanner(progress).duration


@pytest.mark.parametrize('alpha', sorted(RATE_FOR_ALPHA))
@pytest.mark.parametrize('name', ['scenario2', 'scenario3', 'scenario4'])
def test_a_progress_reference_completes_the_cut_safely(name: str, alpha: float) -> None:
    scenario = load_scenario(name).with_overrides(alpha=alpha,
                                                  reference=ReferenceMode.PROGRESS)
    trajectory = simulate(scenario, _config(alpha))
    report = verify_trajectory(scenario, trajectory.time_ns, trajectory.tip_positions)
    assert report.verdict.value == 'SAFE', report.reasons
    for cut in report.cuts:
        assert cut.swept_degrees >= MIN_SWEPT_DEG, (cut.tumor, cut.swept_degrees)


def test_the_time_reference_at_low_alpha_still_fails_the_cut() -> None:
    """The failure the progress reference fixes (and the default keeps)."""
    scenario = load_scenario('scenario3').with_overrides(alpha=0.1)
    trajectory = simulate(scenario, dataclasses.replace(_config(0.1)))
    report = verify_trajectory(scenario, trajectory.time_ns, trajectory.tip_positions)
    assert report.verdict.value == 'TASK_NOT_DONE'
    assert report.cuts[0].swept_degrees < 200.0


def test_the_command_line_gives_every_node_the_reference_and_one_run_length(
        tmp_path: Path) -> None:
    from esd_ros.commands.common import check_run_input
    from esd_ros.contract.registry import node_spec
    from esd_ros.ros.graph import GraphOptions, run_parameters

    args = argparse.Namespace(scenario='scenario3', rate=1000.0, duration=None, alpha=0.1,
                              bag=str(tmp_path / 'bag'), reference='progress')
    checked = check_run_input(args)
    assert checked.scenario.reference is ReferenceMode.PROGRESS
    assert checked.reference is ReferenceMode.PROGRESS
    # Computed once with the alpha override: the plant and /scenario get the same length.
    assert checked.duration == CutPlanner(checked.scenario).duration
    options = GraphOptions(scenario='scenario3', bag=tmp_path / 'bag', alpha=0.1,
                           duration=checked.duration, reference=checked.reference)
    for name in ('planner', 'endoscope_plant'):
        parameters = run_parameters(node_spec(name), options, checked.duration)
        assert parameters['reference'] == 'progress'
        assert parameters['duration'] == checked.duration
    assert 'reference' not in run_parameters(node_spec('safety_filter'), options, None)
    # esd launch: the same parameters on each node's command line.
    from esd_ros.launch.launcher import LaunchOptions, node_parameters

    launch = LaunchOptions(scenario='scenario3', bag=tmp_path / 'bag', duration=checked.duration,
                           alpha=0.1, reference=checked.reference)
    assert node_parameters('planner', launch)['reference'] == 'progress'
    assert node_parameters('endoscope_plant', launch)['reference'] == 'progress'
    assert 'reference' not in node_parameters('velocity_controller', launch)


def test_the_nodes_take_the_reference_parameter(context: object) -> None:
    from rclpy.parameter import Parameter

    from esd_ros.ros.nodes.endoscope_plant import EndoscopePlantNode
    from esd_ros.ros.nodes.planner import PlannerNode

    overrides = [Parameter('scenario', value='scenario3'), Parameter('mode', value='lockstep'),
                 Parameter('use_sim_time', value=True), Parameter('reference', value='progress')]
    planner = PlannerNode(context=context, parameter_overrides=overrides)
    plant = EndoscopePlantNode(context=context, parameter_overrides=overrides[:3] + [
        Parameter('reference', value='progress'), Parameter('autostart', value=False)])
    try:
        assert planner.scenario.reference is ReferenceMode.PROGRESS
        assert planner.stage.progress is not None
        expected = CutPlanner(planner.scenario).duration
        assert plant.final_tick == round(expected * 1000.0)
    finally:
        planner.destroy_node()
        plant.destroy_node()


def test_a_progress_run_that_does_not_cut_says_where_and_why_its_tip_stopped() -> None:
    scenario = load_scenario('scenario3').with_overrides(
        alpha=0.1, reference=ReferenceMode.PROGRESS, duration=10.0)
    # Too short: the tip was still on its way.
    short = simulate(scenario, _config(0.1))
    report = verify_trajectory(scenario, short.time_ns, short.tip_positions)
    assert report.verdict.value == 'TASK_NOT_DONE'
    assert any('still advancing when the run ended: the run was too short' in reason
               for reason in report.reasons), report.reasons
    # Held: a tip that stays put from 3 s on is not 'slow'.
    held = short.tip_positions.copy()
    held[short.times >= 3.0] = held[np.searchsorted(short.times, 3.0)]
    report = verify_trajectory(scenario, short.time_ns, held)
    stalled = [reason for reason in report.reasons if 'came no further from t = ' in reason]
    assert stalled and 'held against a margin' in stalled[0], report.reasons


def test_the_node_graph_runs_the_progress_reference_as_the_pure_loop(esd_graph) -> None:
    """3 s of scenario 3 at alpha 0.1 (the reference waits from about 1 s on): the same tip."""
    from esd_ros.bags.reader import BagReader, Keep, stamped_vectors
    from esd_ros.contract.topics import EE_POSE

    run_s, alpha = 3.0, 0.1
    progress = {'reference': 'progress'}
    result = esd_graph('scenario3', duration=run_s, alpha=alpha,
                       parameters={'planner': progress, 'endoscope_plant': progress})
    contents = BagReader(result.bag).read(
        lambda info: Keep.DATA if info.name == EE_POSE else Keep.NOTHING)
    _, poses = stamped_vectors(contents.topics[EE_POSE].data, 'geometry_msgs/msg/PoseStamped',
                               topic=EE_POSE)
    scenario = load_scenario('scenario3').with_overrides(
        alpha=alpha, duration=run_s, reference=ReferenceMode.PROGRESS)
    trajectory = simulate(scenario, SimConfig())
    assert poses.shape[0] == trajectory.tip_positions.shape[0]
    assert np.abs(poses[:, :3] - trajectory.tip_positions).max() <= 1e-9
    # It did wait: the time reference would be 6 mm along the path, the tip is not.
    planner = CutPlanner(scenario)
    assert tip_progress(planner.path, poses[-1:, :3])[0] < run_s * SPEED - 1e-3

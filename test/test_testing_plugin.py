"""
The testing API users get (esd_ros.testing): the pytest plugin, domain leases, graph runs, faults.

examples/user_tests is a user's project run in this session (pytest.ini); here: what the plugin
promises beyond it: registered by the entry point, a fresh domain per test, everything shut down
after a failing test, runs that refuse what they cannot do, and faults that act as said.
"""

from __future__ import annotations

from importlib.metadata import entry_points
import math
from pathlib import Path
import subprocess
import sys
import textwrap
from typing import Any

import pytest

from esd_ros.ros.graph import GraphError
from esd_ros.testing import (
    DomainLeaseError,
    FaultError,
    GraphRunError,
    corrupt_field,
    drop_output,
    lease_domain,
    stall_node,
)

FAULT_SCENARIO = 'scenario4'
FAULT_RUN_S = 1.2          # s of plant time: the tip is moving at the fault
FAULT_AT_S = 0.5
REALTIME_RATE_HZ = 250.0   # what this 2-core machine's in-process realtime graph holds
USER_PROJECT_DEADLINE_S = 120.0


def test_the_plugin_is_registered_and_loaded(pytestconfig: pytest.Config) -> None:
    plugins = {ep.name: ep.value for ep in entry_points(group='pytest11')}
    assert plugins.get('esd_ros') == 'esd_ros.testing.plugin'
    assert pytestconfig.pluginmanager.has_plugin('esd_ros')


def test_a_leased_domain_is_held_until_released() -> None:
    first = lease_domain()
    try:
        second = lease_domain()
        try:
            assert second.domain_id != first.domain_id
            with pytest.raises(DomainLeaseError, match=f'ROS_DOMAIN_ID {first.domain_id} is '):
                lease_domain(domain_id=first.domain_id)
        finally:
            second.release()
        first.release()
        again = lease_domain(domain_id=first.domain_id)
        assert again.held
        again.release()
        assert not again.held
    finally:
        first.release()


# A user's project: no conftest, only the installed plugin. The first test fails with a node
# still alive; the second, in the next domain, has another process look at the first's domain.
# Participants of one process in two contexts do not discover each other: the looker must be
# another process, and it sees the witness this test puts there before it lists the nodes.
USER_PROJECT = '''
import os
from pathlib import Path
import subprocess
import sys

from rclpy.node import Node

from esd_ros.testing import ros_domain_session

RECORD = Path(__file__).with_name('first_domain.txt')
KEPT = []   # the nodes stay referenced: only the fixture's teardown may destroy them
LOOKER = (
    'import sys, time, rclpy\\n'
    'rclpy.init()\\n'
    'node = rclpy.create_node("looker")\\n'
    'deadline = time.monotonic() + 30.0\\n'
    'while "present" not in node.get_node_names():\\n'
    '    if time.monotonic() > deadline:\\n'
    '        sys.exit("the witness never showed")\\n'
    '    time.sleep(0.05)\\n'
    'print(" ".join(sorted(node.get_node_names())))\\n'
)


def test_a_failing_test_with_a_node_left(ros_domain):
    assert os.environ['ROS_DOMAIN_ID'] == str(ros_domain.domain_id)
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    KEPT.append(Node('left_behind', context=ros_domain.context))
    RECORD.write_text(str(ros_domain.domain_id))
    raise AssertionError('this test fails on purpose')


def test_the_next_test_gets_a_fresh_domain_and_nothing_is_left(ros_domain):
    first = int(RECORD.read_text())
    assert ros_domain.domain_id != first
    with ros_domain_session(domain_id=first) as there:
        KEPT.append(Node('present', context=there.context))
        looked = subprocess.run([sys.executable, '-c', LOOKER], capture_output=True,
                                text=True, timeout=60, check=False)
    assert looked.returncode == 0, looked.stderr
    names = looked.stdout.split()
    assert 'present' in names and 'left_behind' not in names, names
'''


def test_a_user_project_gets_fresh_domains_and_a_clean_teardown(tmp_path: Path) -> None:
    (tmp_path / 'test_user_project.py').write_text(textwrap.dedent(USER_PROJECT))
    done = subprocess.run(
        [sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider', '--rootdir',
         str(tmp_path), str(tmp_path)],
        cwd=tmp_path, capture_output=True, text=True, timeout=USER_PROJECT_DEADLINE_S,
        check=False)
    output = done.stdout + done.stderr
    assert done.returncode == 1, output
    assert '1 failed, 1 passed' in output, output
    assert 'this test fails on purpose' in output, output


class _WronglyNamed:
    """A factory whose node takes a name the graph does not know."""

    def __call__(self, **kwargs: Any) -> Any:
        from rclpy.node import Node

        return Node('my_filter', **kwargs)


def test_a_run_refuses_what_it_cannot_do(esd_graph: Any, tmp_path: Path) -> None:
    with pytest.raises(GraphError, match='endoscope_plant cannot be replaced'):
        esd_graph('scenario1', replace={'endoscope_plant': _WronglyNamed()})
    with pytest.raises(GraphError, match="named 'my_filter'"):
        esd_graph('scenario1', replace={'safety_filter': _WronglyNamed()})
    with pytest.raises(GraphRunError, match="parameters: 'filter' is not a node"):
        esd_graph('scenario1', parameters={'filter': {'alpha': 1.0}})
    with pytest.raises(GraphRunError, match='mode:'):
        esd_graph('scenario1', mode='fast')
    (tmp_path / 'taken').mkdir()
    with pytest.raises(GraphRunError, match='exists'):
        esd_graph('scenario1', bag=tmp_path / 'taken')
    # Faults that cannot act are refused before the plant starts.
    with pytest.raises(FaultError, match='in lockstep each tick waits'):
        esd_graph(FAULT_SCENARIO, faults=[drop_output('safety_filter', '/safe_twist',
                                                      at_s=FAULT_AT_S)])
    with pytest.raises(FaultError, match="has no 'twist.angle'"):
        esd_graph(FAULT_SCENARIO, faults=[corrupt_field('safety_filter', '/safe_twist',
                                                        'twist.angle', 0.0, at_s=FAULT_AT_S)])
    with pytest.raises(FaultError, match='at_s must be'):
        stall_node('planner', at_s=-1.0)


def _node_faults(result: Any, node: str) -> dict[str, float]:
    """:return: the largest fault counters the node reported in /diagnostics (verify's)."""
    return result.report['faults'][f'esd_ros/{node}']


def _assert_never_inside(result: Any) -> None:
    assert result.verdict in ('SAFE', 'TASK_NOT_DONE'), result
    assert min(result.min_h.values()) >= 0.0, result


def test_a_corrupted_safe_twist_is_rejected_and_the_controller_brakes(esd_graph: Any) -> None:
    """NaN in /safe_twist for 0.1 s of a lockstep run: every one refused, the tip held out."""
    nan_speed = corrupt_field('safety_filter', '/safe_twist', 'twist.linear.x', math.nan,
                              at_s=FAULT_AT_S, for_s=0.1)
    result = esd_graph(FAULT_SCENARIO, duration=FAULT_RUN_S, faults=[nan_speed])
    # One safe twist per 1 kHz tick in the window (the window's ends fall between ticks).
    assert abs(nan_speed.corrupted - 100) <= 1, nan_speed.corrupted
    controller = _node_faults(result, 'velocity_controller')
    assert controller['rejected_inputs'] == nan_speed.corrupted, controller
    assert controller['brake_ticks'] >= nan_speed.corrupted, controller
    _assert_never_inside(result)


def test_a_dropped_safe_twist_and_a_stalled_planner_end_in_braking(esd_graph: Any) -> None:
    """Realtime: /safe_twist lost for 0.2 s, then the planner stalled 0.4 s: braked, h >= 0."""
    lost = drop_output('safety_filter', '/safe_twist', at_s=FAULT_AT_S, for_s=0.2)
    stalled = stall_node('planner', at_s=FAULT_AT_S + 0.3, for_s=0.4)
    result = esd_graph(FAULT_SCENARIO, mode='realtime', rate_hz=REALTIME_RATE_HZ,
                       duration=FAULT_RUN_S + 0.3, faults=[lost, stalled])
    # The filter's ticks in the window: 50 on its grid, fewer when this machine was late.
    assert 0 < lost.dropped <= 0.2 * REALTIME_RATE_HZ + 1, lost.dropped
    assert stalled.stalled_s == pytest.approx(0.4, abs=0.05)
    assert _node_faults(result, 'velocity_controller')['brake_ticks'] > 0
    assert _node_faults(result, 'safety_filter')['brake_ticks'] > 0
    assert result.run.message_counts['/safe_twist'] > 0
    _assert_never_inside(result)

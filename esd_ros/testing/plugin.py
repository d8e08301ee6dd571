"""
The esd_ros pytest plugin: ``ros_domain`` and ``esd_graph`` fixtures for any project's tests.

Registered through the ``pytest11`` entry point: installed with esd_ros, loaded by pytest (turn
it off with ``-p no:esd_ros``). Importing it imports neither rclpy nor the graph; the fixtures
do, when a test asks for them.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
import itertools
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from rclpy.context import Context

    from esd_ros.contract.modes import RunMode
    from esd_ros.ros.graph import NodeFactory
    from esd_ros.testing.domains import RosDomain
    from esd_ros.testing.faults import GraphFault
    from esd_ros.testing.runs import GraphResult


class EsdGraph:
    """The ``esd_graph`` fixture: call it to run the graph in the test's domain."""

    def __init__(self, context: Context, directory: Path) -> None:
        """
        Bind runs to a context and a directory for their bags.

        :param context: the test's context (``ros_domain``).
        :param directory: where bags go (the test's tmp_path).
        """
        self._context = context
        self._directory = directory
        self._numbers = itertools.count(1)
        self.results: list[GraphResult] = []

    def __call__(
        self,
        scenario: str | Path,
        *,
        duration: float | None = None,
        mode: str | RunMode = 'lockstep',
        alpha: float | None = None,
        parameters: Mapping[str, Mapping[str, Any]] | None = None,
        replace: Mapping[str, NodeFactory] | None = None,
        bag: Path | None = None,
        faults: Sequence[GraphFault] = (),
        rate_hz: float | None = None,
    ) -> GraphResult:
        """
        Build the whole graph in-process, run it to the end, verify the bag.

        :param scenario: a bundled scenario name or a scenario file.
        :param duration: s of plant time (None: the scenario's whole cut).
        :param mode: 'lockstep' or 'realtime'.
        :param alpha: the CBF rate (1/s; None: the scenario's).
        :param parameters: node name -> parameter overrides.
        :param replace: stage name -> a callable building the node to run instead (called with
            ``context`` and ``parameter_overrides``).
        :param bag: the bag directory (None: a new one in the test's tmp_path).
        :param faults: faults to inject (esd_ros.testing: drop_output, stall_node, ...).
        :param rate_hz: the plant rate (None: 1 kHz).
        :return: the result: ``.verdict``, ``.exit_code``, ``.bag``, ``.report``, ``.min_h``.
        """
        from esd_ros.testing.runs import run_graph

        if bag is None:
            bag = self._directory / f'esd_graph-{next(self._numbers)}'
        result = run_graph(scenario, context=self._context, bag=bag, duration=duration,
                           mode=mode, alpha=alpha, parameters=parameters, replace=replace,
                           faults=faults, rate_hz=rate_hz)
        self.results.append(result)
        return result


@pytest.fixture
def ros_domain() -> Iterator[RosDomain]:
    """
    Give the test a DDS domain of its own and an initialised rclpy context in it.

    ROS_DOMAIN_ID (a leased id no other test on the machine holds) and loopback-only discovery
    are set for the test, for processes it starts too; afterwards, also when it failed, the
    context is shut down (destroying every node left in it) and the environment restored.
    """
    from esd_ros.testing.domains import ros_domain_session

    with ros_domain_session() as domain:
        yield domain


@pytest.fixture
def esd_graph(ros_domain: RosDomain, tmp_path: Path) -> EsdGraph:
    """
    Run the whole graph in-process: ``esd_graph('scenario1', replace={...}).verdict``.

    Each call builds every node in the test's context (``ros_domain``), runs to the end,
    verifies the bag and destroys the nodes again.
    """
    return EsdGraph(ros_domain.context, tmp_path)

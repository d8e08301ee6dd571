"""Test session setup: an isolated DDS domain, and cached in-process graph runs."""

from __future__ import annotations

import os
from pathlib import Path

from esd_ros.testing.domains import (  # imports no rclpy
    DISCOVERY_RANGE_ENV,
    DOMAIN_ID_ENV,
    LOCALHOST_ONLY,
    lease_domain,
)

# Every test session gets its own DDS domain on loopback only, so concurrent runs on the same
# machine (other sessions, CI, the plugin's per-test domains) never hear each other: a leased
# id (ESD_TEST_DOMAIN_ID: that one), held until the session ends. Set before rclpy is imported.
_requested = os.environ.get('ESD_TEST_DOMAIN_ID')
SESSION_DOMAIN = lease_domain(domain_id=None if _requested is None else int(_requested))
os.environ[DOMAIN_ID_ENV] = str(SESSION_DOMAIN.domain_id)
os.environ[DISCOVERY_RANGE_ENV] = LOCALHOST_ONLY

from hypothesis import settings  # noqa: E402
import pytest  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent

# The property tests draw the same examples on every run (seeded from each test), so the gate
# never fails on an input no earlier run tried. Run HYPOTHESIS_PROFILE=explore to search new
# inputs; what it finds belongs in an @example (see test_cbf_filter.py, test_qp_exact.py).
settings.register_profile('gate', derandomize=True, database=None)
settings.register_profile('explore', derandomize=False)
settings.load_profile(os.environ.get('HYPOTHESIS_PROFILE', 'gate'))


class GraphRuns:
    """Run each (scenario, alpha, duration) through the in-process graph once per session."""

    def __init__(self, root: Path) -> None:
        self._root = root
        self._runs: dict[tuple, tuple] = {}

    def get(self, scenario: str, *, alpha: float | None = None, duration: float | None = None,
            tag: str = '', record_at_publishers: bool = True) -> tuple:
        """Return (bag path, GraphRunResult) of a lockstep run, running it the first time."""
        key = (scenario, alpha, duration, tag, record_at_publishers)
        if key not in self._runs:
            from esd_ros.core.scenario import resolve_scenario_path
            from esd_ros.ros.executors import ExecutorKind
            from esd_ros.ros.graph import GraphOptions, InProcessGraph

            bag = self._root / f'{scenario}-a{alpha}-d{duration}{tag}'
            options = GraphOptions(
                scenario=str(resolve_scenario_path(scenario)),
                bag=bag,
                executor=ExecutorKind.EVENTS,
                alpha=alpha,
                duration=duration,
                record_at_publishers=record_at_publishers,
            )
            with InProcessGraph(options) as graph:
                result = graph.run()
            self._runs[key] = (bag, result)
        return self._runs[key]


@pytest.fixture
def context():
    """Give each test its own rclpy context, shut down afterwards."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.shutdown(context=ctx)


@pytest.fixture(scope='session')
def graph_runs(tmp_path_factory: pytest.TempPathFactory) -> GraphRuns:
    """Session cache of lockstep graph runs (each takes seconds; several tests read each)."""
    return GraphRuns(tmp_path_factory.mktemp('graph_runs'))

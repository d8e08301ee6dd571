"""
One in-process graph run for a test: build it in the test's context, run it, verify the bag.

:func:`run_graph` is what the ``esd_graph`` fixture calls; it is usable without pytest too
(any initialised rclpy context).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import dataclasses
from dataclasses import dataclass
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from esd_ros.contract.errors import EsdError
from esd_ros.contract.modes import RunMode
from esd_ros.contract.registry import NODE_NAMES

if TYPE_CHECKING:
    from rclpy.context import Context

    from esd_ros.analysis.verify import VerificationReport
    from esd_ros.ros.graph import GraphRunResult, NodeFactory
    from esd_ros.testing.faults import GraphFault


class GraphRunError(EsdError, ValueError):
    """A run asked for with arguments it cannot take (the message names the argument)."""


@dataclass(frozen=True)
class GraphResult:
    """What a test run did and what its bag certifies (as `esd verify` reads it)."""

    verdict: str                       # 'SAFE', 'UNSAFE', 'TASK_NOT_DONE', 'INCOMPLETE', ...
    exit_code: int                     # `esd verify`'s exit status for the bag
    bag: Path
    report: dict[str, Any]             # the `esd verify --json` object
    min_h: dict[str, float]            # constraint label -> min h over its enforced samples (m)
    run: GraphRunResult                # ticks, wall time, message counts
    # Replaced stage -> the contract endpoints it lacks (e.g. 'no publisher of /barrier')
    replacement_gaps: dict[str, list[str]]
    faults: tuple[GraphFault, ...]
    text: str                          # `esd verify`'s report, for assertion messages

    @property
    def safe(self) -> bool:
        """:return: whether the verdict is SAFE."""
        return self.verdict == 'SAFE'

    def __str__(self) -> str:
        return self.text


def _mode(mode: str | RunMode) -> RunMode:
    try:
        return mode if isinstance(mode, RunMode) else RunMode(mode)
    except ValueError as err:
        raise GraphRunError(f'mode: {mode!r} is not one of '
                            f'{", ".join(m.value for m in RunMode)}') from err


def _check_names(argument: str, names: Sequence[str]) -> None:
    unknown = [name for name in names if name not in NODE_NAMES]
    if unknown:
        raise GraphRunError(f'{argument}: {", ".join(map(repr, unknown))} is not a node of the '
                            f'graph (one of {", ".join(NODE_NAMES)})')


def run_graph(
    scenario: str | Path,
    *,
    context: Context,
    bag: Path,
    duration: float | None = None,
    mode: str | RunMode = RunMode.LOCKSTEP,
    alpha: float | None = None,
    parameters: Mapping[str, Mapping[str, Any]] | None = None,
    replace: Mapping[str, NodeFactory] | None = None,
    faults: Sequence[GraphFault] = (),
    rate_hz: float | None = None,
) -> GraphResult:
    """
    Run the whole graph in-process in a context, to the end, and verify its bag.

    :param scenario: a bundled scenario name ('scenario1') or a scenario file.
    :param context: an initialised rclpy context (the nodes are built in it; the caller shuts
        it down).
    :param bag: the bag directory to record (must not exist).
    :param duration: s of plant time (None: the scenario's whole cut).
    :param mode: 'lockstep' (the plant steps on each command: deterministic) or 'realtime'.
    :param alpha: the CBF rate (1/s; None: the scenario's).
    :param parameters: node name -> parameter overrides (applied after the run's own).
    :param replace: planner/safety_filter/velocity_controller -> a callable that builds the
        node to run instead, called with ``context`` and ``parameter_overrides`` as our node
        class is; the node must take the same name and the contract's topics and QoS.
    :param faults: faults to inject (esd_ros.testing.faults).
    :param rate_hz: the plant rate (None: the default, 1 kHz).
    :return: the run and its verification.
    :raises GraphRunError: for an argument the run cannot take.
    :raises esd_ros.ros.graph.GraphError: when the graph does not connect or stalls.
    """
    from esd_ros.analysis.verify import format_report, verify_bag
    from esd_ros.core.scenario import resolve_scenario_path
    from esd_ros.ros.graph import GraphOptions, InProcessGraph

    run_mode = _mode(mode)
    node_parameters = {name: dict(values) for name, values in (parameters or {}).items()}
    _check_names('parameters', list(node_parameters))
    replacements = dict(replace or {})
    _check_names('replace', list(replacements))
    bag = Path(bag)
    if bag.exists():
        raise GraphRunError(f'bag: {bag} exists (a run records a new bag)')
    scenario_path = resolve_scenario_path(scenario)
    if not scenario_path.is_file():
        raise GraphRunError(f'scenario: {scenario_path} is not a file')
    options = GraphOptions(
        scenario=str(scenario_path), bag=bag, mode=run_mode, duration=duration, alpha=alpha,
        node_parameters=node_parameters, replace=replacements,
    )
    if rate_hz is not None:
        options = dataclasses.replace(options, rate_hz=rate_hz)
    attached: list[GraphFault] = []
    with InProcessGraph(options, context=context) as graph:
        gaps = graph.replacement_gaps()
        try:
            for fault in faults:
                fault.attach(graph)
                attached.append(fault)

            def on_spin() -> None:
                for fault in attached:
                    fault.on_spin(graph)

            run = graph.run(on_spin=on_spin if attached else None)
        finally:
            for fault in reversed(attached):
                fault.detach(graph)
    report: VerificationReport = verify_bag(bag)
    return GraphResult(
        verdict=report.verdict.value,
        exit_code=report.exit_code,
        bag=bag,
        # Through JSON, so it is exactly what `esd verify --json` prints (lists, no tuples).
        report=json.loads(json.dumps(report.to_dict())),
        min_h={constraint.label: constraint.min_value for constraint in report.constraints
               if constraint.min_value is not None},
        run=run,
        replacement_gaps=gaps,
        faults=tuple(faults),
        text=format_report(report),
    )

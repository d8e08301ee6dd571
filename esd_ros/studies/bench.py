"""
Performance figures of esd_ros, as `esd bench` prints them (docs/performance.md has the table).

Every figure is a median over repeated runs after a warm-up that is not counted:

- the safety filter per call from Python, exact solver against OSQP on the same inputs, for 1, 2,
  4 and 8 constraints (random tips among tumor margins whose desired velocity is unsafe, so the
  solver always runs), with the largest deviation between the two solvers' answers;
- one control tick of the pure-numpy model (planner, safe set, filter, controller with its
  limiter, plant step with FK and J), and the speed of the whole pure-numpy sim;
- the full node graph in one process in lockstep (sim seconds per wall second) per executor;
- realtime at 1 kHz in one process (share of plant ticks within half a period of their slot) and
  the latency from a plant state's stamp to the command computed from it arriving at the plant,
  in one process and across processes (the node executables, as `esd launch` starts them),
  from the controller's and the plant's command traces (their ``latency_trace`` parameter),
  beside a bare Python 1 kHz loop's punctuality on the same machine (the ceiling of any node);
- `esd verify` throughput on a 30 s lockstep bag.

A section that cannot run (a missing feature, an error) reports its figures as ``None`` and says
why in ``<section>_error``; the others still run. Nothing here is part of the test gate: only a
``--quick`` smoke run checks the keys and types.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
import gc
import io
import math
import os
from pathlib import Path
import platform
import statistics
import time
from typing import Any

import numpy as np

from esd_ros.contract.units import NS_PER_MS, NS_PER_S, NS_PER_US

# The keys docs/performance.md and issue 6 name; every one is in the output (None if unmeasured).
FILTER_CONSTRAINT_COUNTS = (1, 2, 4, 8)
HEADLINE_CONSTRAINTS = 4
REQUIRED_KEYS = (
    'filter_exact_us_median',
    'filter_osqp_us_median',
    'filter_speedup_vs_osqp',
    *(f'filter_{name}_m{count}' for count in FILTER_CONSTRAINT_COUNTS
      for name in ('exact_us_median', 'osqp_us_median', 'speedup_vs_osqp')),
    'model_tick_us_median',
    'lockstep_speed_factor',
    'pure_sim_speed_factor',
    'realtime_1khz_on_time_fraction',
    'latency_p99_ms_inprocess',
    'latency_p99_ms_crossprocess',
    'verify_msgs_per_s',
)
BENCH_SCENARIO = 'scenario3'
BENCH_RATE_HZ = 1000.0
SCALING_RATES_HZ = (500.0, 2000.0)  # plant rates of the extra lockstep runs (cost per tick)
FILTER_ALPHA = 0.4  # 1/s, scenario 3's
FILTER_SEED = 20260512
# Problem geometry: the tip 0..10 mm outside each margin, desired speed 1..10 mm/s; the
# "cluttered" variant has every margin within 2 mm (more rows active at the optimum).
FILTER_MAX_CLEARANCE_M = 1e-2
FILTER_CLUTTERED_CLEARANCE_M = 2e-3
FILTER_SPEED_RANGE = (1e-3, 1e-2)


@dataclass(frozen=True)
class BenchSettings:
    """How long and how often each figure is measured."""

    filter_problems: int          # distinct inputs per constraint count
    filter_repeats: int           # timed passes over them (one more is the warm-up)
    model_runs: int               # timed pure-sim runs for the tick median (one more: warm-up)
    model_run_s: float            # simulated s of each
    pure_sim_s: float | None      # simulated s of the speed-factor run; None: the scenario's
    lockstep_s: dict[str, float]  # simulated s of the lockstep run, per executor value
    rate_scaling_s: float         # simulated s of the lockstep runs at the other plant rates
    realtime_s: float             # wall s of the in-process realtime run
    crossprocess_s: float         # wall s of the cross-process realtime run
    verify_bag_s: float           # simulated s of the bag `esd verify` reads (from lockstep)
    verify_repeats: int           # timed verifications (one more: warm-up)
    scheduling_s: float           # wall s of the bare 1 kHz loop (the machine's own punctuality)


FULL = BenchSettings(
    filter_problems=200, filter_repeats=40, model_runs=5, model_run_s=2.0, pure_sim_s=None,
    lockstep_s={'events': 30.0, 'single': 5.0}, rate_scaling_s=2.0, realtime_s=10.0,
    crossprocess_s=10.0,
    verify_bag_s=30.0, verify_repeats=3, scheduling_s=5.0,
)
QUICK = BenchSettings(
    filter_problems=40, filter_repeats=5, model_runs=2, model_run_s=0.5, pure_sim_s=1.0,
    lockstep_s={'events': 1.0, 'single': 0.5}, rate_scaling_s=0.2, realtime_s=1.0,
    crossprocess_s=1.0,
    verify_bag_s=1.0, verify_repeats=1, scheduling_s=0.5,
)


def run_bench(
    *,
    quick: bool,
    work_dir: Path,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """
    Measure every figure.

    :param quick: short runs (a smoke test of the command, not figures to quote).
    :param work_dir: an empty directory for the bags and node logs of the runs.
    :param progress: called with a line per section (e.g. printing to stderr).
    :return: one flat JSON-serialisable dict with every key of :data:`REQUIRED_KEYS`.
    """
    settings = QUICK if quick else FULL
    say = progress if progress is not None else (lambda text: None)
    started = time.monotonic()
    result: dict[str, Any] = {key: None for key in REQUIRED_KEYS}
    result.update(machine_info())
    result['quick'] = quick
    result['scenario'] = BENCH_SCENARIO
    sections: Sequence[tuple[str, Callable[[], dict[str, Any]]]] = (
        ('filter', lambda: bench_filter(settings)),
        ('model', lambda: bench_model(settings)),
        ('lockstep', lambda: bench_lockstep(settings, work_dir)),
        ('verify', lambda: bench_verify(settings, result.get('_verify_bag'))),
        ('realtime', lambda: bench_realtime(settings, work_dir)),
        ('crossprocess', lambda: bench_crossprocess(settings, work_dir)),
    )
    for name, section in sections:
        say(f'bench: {name} ...')
        section_start = time.monotonic()
        try:
            result.update(section())
        except Exception as err:  # noqa: BLE001 - one failed section must not lose the others
            result[f'{name}_error'] = f'{type(err).__name__}: {err}'
        say(f'bench: {name} done in {time.monotonic() - section_start:.1f} s')
    result.pop('_verify_bag', None)
    result['bench_wall_s'] = round(time.monotonic() - started, 1)
    return result


def machine_info() -> dict[str, Any]:
    """:return: what the figures were measured on."""
    import osqp

    cpu = platform.processor() or platform.machine()
    try:
        with open('/proc/cpuinfo', encoding='utf-8') as info:
            for line in info:
                if line.startswith('model name'):
                    cpu = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    load = os.getloadavg()[0] if hasattr(os, 'getloadavg') else None
    return {
        'machine_cpu': cpu,
        'machine_cores': os.cpu_count(),
        'machine_load_1min': None if load is None else round(load, 2),
        'python': platform.python_version(),
        'numpy': np.__version__,
        'osqp': getattr(osqp, '__version__', None),
    }


# --- the safety filter -------------------------------------------------------------------------


# One safety-filter input: (desired velocity, barrier values, gradients, active rows).
FilterProblem = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def filter_problems(
    count: int, size: int, seed: int, clearance: float = FILTER_MAX_CLEARANCE_M
) -> list[FilterProblem]:
    """
    Draw filter inputs whose desired velocity is unsafe (the solver runs on every one).

    The tip is 0..``clearance`` outside ``size`` tumor margins in random directions; the desired
    velocity has a random direction and 1..10 mm/s. Every problem is feasible (zero velocity is
    safe).

    :param count: problems to draw.
    :param size: constraints per problem.
    :param seed: random seed.
    :param clearance: largest h, m.
    :return: ``(desired, values, gradients, active)`` tuples.
    """
    rng = np.random.default_rng(seed + size)
    problems: list[FilterProblem] = []
    active = np.ones(size, dtype=bool)
    while len(problems) < count:
        gradients = rng.normal(size=(size, 3))
        gradients /= np.linalg.norm(gradients, axis=1, keepdims=True)
        values = rng.uniform(0.0, clearance, size)
        desired = rng.normal(size=3)
        desired *= rng.uniform(*FILTER_SPEED_RANGE) / np.linalg.norm(desired)
        if (gradients @ desired + FILTER_ALPHA * values).min() >= 0.0:
            continue  # nominal: no QP to solve
        problems.append((desired, values, gradients, active.copy()))
    return problems


def time_calls(
    functions: Sequence[Callable[..., Any]], calls: Sequence[tuple[Any, ...]], repeats: int
) -> np.ndarray:
    """
    Time each call of each function on each input, after one untimed warm-up pass.

    The functions take turns pass by pass, so a change of machine load weighs on all of them
    alike (the figures compare them "in the same run"), while each pass calls one function
    back to back, as a control loop does (alternating call by call would charge one
    function's cache misses to the other).

    :param functions: what to call, each with the same arguments.
    :param calls: argument tuples.
    :param repeats: timed passes.
    :return: per-call times, ns, shape (functions, repeats * calls).
    """
    for args in calls:
        for function in functions:
            function(*args)
    clock = time.perf_counter_ns
    count = len(calls)
    times = np.empty((len(functions), repeats * count), dtype=np.int64)
    enabled = gc.isenabled()
    gc.disable()  # a collection inside one call would be charged to it
    try:
        for repeat in range(repeats):
            for row, function in enumerate(functions):
                index = repeat * count
                for args in calls:
                    start = clock()
                    function(*args)
                    times[row, index] = clock() - start
                    index += 1
    finally:
        if enabled:
            gc.enable()
    return times


def bench_filter(settings: BenchSettings) -> dict[str, Any]:
    """
    Time :meth:`CbfSafetyFilter.filter` with each solver on the same inputs.

    :param settings: sizes.
    :return: per-call medians (us), speedups, and the solvers' largest disagreement.
    """
    out: dict[str, Any] = {}
    totals = {'deviation': 0.0, 'disagreements': 0, 'fallbacks': 0}
    active_sets: dict[str, dict[str, int]] = {}
    p99: dict[str, dict[str, float]] = {}
    cases = [(f'm{size}', size, FILTER_MAX_CLEARANCE_M) for size in FILTER_CONSTRAINT_COUNTS]
    cases.append((f'm{HEADLINE_CONSTRAINTS}_cluttered', HEADLINE_CONSTRAINTS,
                  FILTER_CLUTTERED_CLEARANCE_M))
    # A process-wide warm-up (first calls into numpy, OSQP and the interpreter's caches ran
    # measurably slower than later ones, beyond one pass over a case's inputs).
    warm_up = filter_problems(settings.filter_problems, HEADLINE_CONSTRAINTS, FILTER_SEED - 1)
    _filter_case(warm_up, HEADLINE_CONSTRAINTS, max(1, settings.filter_repeats // 5))
    for name, size, clearance in cases:
        problems = filter_problems(settings.filter_problems, size, FILTER_SEED, clearance)
        case = _filter_case(problems, size, settings.filter_repeats)
        exact_us, osqp_us = case['exact_us'], case['osqp_us']
        out[f'filter_exact_us_median_{name}'] = round(exact_us, 2)
        out[f'filter_osqp_us_median_{name}'] = round(osqp_us, 2)
        out[f'filter_speedup_vs_osqp_{name}'] = round(osqp_us / exact_us, 2)
        p99[name] = case['p99']
        active_sets[name] = case['active_sets']
        totals['deviation'] = max(totals['deviation'], case['deviation'])
        totals['disagreements'] += case['disagreements']
        totals['fallbacks'] += case['fallbacks']
    for name in ('exact_us_median', 'osqp_us_median', 'speedup_vs_osqp'):
        out[f'filter_{name}'] = out[f'filter_{name}_m{HEADLINE_CONSTRAINTS}']
    out['filter_us_p99'] = p99
    out['filter_problems_per_size'] = settings.filter_problems
    out['filter_active_set_sizes'] = active_sets  # rows tight at the optimum -> problems
    out['filter_max_deviation_exact_vs_osqp'] = totals['deviation']  # m/s, every problem
    out['filter_status_disagreements'] = totals['disagreements']
    out['filter_exact_fallbacks_to_osqp'] = totals['fallbacks']
    return out


def _filter_case(problems: Sequence[tuple[np.ndarray, ...]], size: int,
                 repeats: int) -> dict[str, Any]:
    """
    Time both solvers on one problem set and compare their answers.

    :param problems: filter inputs.
    :param size: constraints per problem.
    :param repeats: timed passes.
    :return: medians and p99 (us), active-set sizes, deviation, disagreements, fallbacks.
    """
    from esd_ros.core.cbf_filter import CbfSafetyFilter, FilterStatus, SolverKind
    from esd_ros.core.qp_backends import BACKENDS
    from esd_ros.core.qp_exact import min_deviation_velocity

    # Every built-in backend whose package is installed (quadprog is an optional extra).
    filters = {kind: CbfSafetyFilter(size, alpha=FILTER_ALPHA, solver=kind)
               for kind in SolverKind if BACKENDS[kind.value]().available}
    kinds = list(filters)
    times = time_calls([filters[kind].filter for kind in kinds], problems, repeats)
    medians, p99 = {}, {}
    for kind, row in zip(kinds, times, strict=True):
        medians[kind] = float(np.median(row)) / NS_PER_US
        p99[kind.value] = round(float(np.percentile(row, 99)) / NS_PER_US, 2)
    deviation, disagreements, fallbacks = 0.0, 0, 0
    sizes: dict[str, int] = {}
    for problem in problems:
        exact = filters[SolverKind.EXACT].filter(*problem)
        general = filters[SolverKind.OSQP].filter(*problem)
        fallbacks += exact.solver is not SolverKind.EXACT
        if exact.status is general.status is FilterStatus.ACTIVE:
            deviation = max(deviation, float(np.abs(
                exact.safe_velocity - general.safe_velocity).max()))
        else:
            disagreements += 1
        desired, values, gradients, _ = problem
        tight = len(min_deviation_velocity(desired, -FILTER_ALPHA * values,
                                           gradients).active_rows)
        sizes[str(tight)] = sizes.get(str(tight), 0) + 1
    return {
        'exact_us': medians[SolverKind.EXACT], 'osqp_us': medians[SolverKind.OSQP], 'p99': p99,
        'active_sets': dict(sorted(sizes.items())), 'deviation': deviation,
        'disagreements': disagreements, 'fallbacks': fallbacks,
    }


# --- the pure-numpy model ------------------------------------------------------------------


def bench_model(settings: BenchSettings) -> dict[str, Any]:
    """
    Time the pure-numpy closed loop: per tick, per stage, and the whole sim.

    :param settings: durations.
    :return: model_tick_us_median (median over ticks, warm-up excluded), a per-stage breakdown,
        the mean tick of :func:`esd_ros.core.sim.simulate` itself, pure_sim_speed_factor.
    """
    from esd_ros.core.scenario import load_scenario
    from esd_ros.core.sim import SimConfig, simulate

    scenario = load_scenario(BENCH_SCENARIO)
    ticks = round(settings.model_runs * settings.model_run_s * BENCH_RATE_HZ)
    out: dict[str, Any] = {}
    whole = model_ticks(scenario, ticks, staged=False)
    out['model_tick_us_median'] = round(float(np.median(whole)), 2)
    out['model_tick_us_p99'] = round(float(np.percentile(whole, 99)), 2)
    staged = model_ticks(scenario, ticks, staged=True)
    out['model_tick_breakdown_us'] = {
        stage: round(float(value), 2)
        for stage, value in zip(MODEL_STAGES, np.median(staged, axis=0), strict=True)
    }
    # simulate() itself (also recording its arrays): mean per tick, median over the runs.
    config = SimConfig(rate_hz=BENCH_RATE_HZ, duration=settings.model_run_s)
    per_tick = []
    for run in range(settings.model_runs + 1):
        start = time.perf_counter()
        trajectory = simulate(scenario, config)
        wall = time.perf_counter() - start
        if run > 0:  # run 0 warms up (imports, caches)
            per_tick.append(wall / trajectory.time_ns.size * 1e6)
    out['model_simulate_tick_us_mean'] = round(statistics.median(per_tick), 2)
    start = time.perf_counter()
    trajectory = simulate(scenario, SimConfig(rate_hz=BENCH_RATE_HZ, duration=settings.pure_sim_s))
    wall = time.perf_counter() - start
    simulated = (trajectory.time_ns[-1] - trajectory.time_ns[0]) / NS_PER_S
    out['pure_sim_speed_factor'] = round(simulated / wall, 2)
    out['pure_sim_seconds'] = round(float(simulated), 3)
    return out


MODEL_STAGES = ('plant_state', 'planner', 'safety', 'controller', 'plant_step')


def model_ticks(scenario: Any, ticks: int, *, staged: bool) -> np.ndarray:
    """
    Time the model's ticks, each as :func:`esd_ros.core.sim.simulate` runs it.

    The stage objects of simulate()'s loop (esd_ros/core/stages.py), called one by one without
    recording: plant state (FK, J), planner, safety (safe set, activation, QP), controller with
    its joint limiter, plant step. The first tenth is a warm-up.

    :param scenario: the scenario.
    :param ticks: ticks to run (the plant steps once per tick).
    :param staged: time each stage (one row per tick, one column per :data:`MODEL_STAGES`)
        instead of the whole tick.
    :return: us, (ticks - warm-up,) or (ticks - warm-up, stages).
    """
    from esd_ros.core.sim import SimConfig, closed_loop
    from esd_ros.core.timebase import seconds

    loop = closed_loop(scenario, SimConfig(rate_hz=BENCH_RATE_HZ))
    # Each stage's call, bound once (as ControlTick calls them).
    planner, safety = loop.control.planner.__call__, loop.control.safety.__call__
    controller, plant = loop.control.controller.__call__, loop.plant
    step = plant.__call__
    times = np.zeros((ticks, len(MODEL_STAGES)) if staged else ticks, dtype=np.int64)
    clock = time.perf_counter_ns
    start_ns = loop.control.start_ns
    enabled = gc.isenabled()
    gc.disable()
    try:
        for tick in range(ticks):
            t0 = clock()
            state = plant.state
            position = state.tip_position
            t1 = clock()
            _, desired = planner(seconds(state.time_ns - start_ns), position)
            t2 = clock()
            result, _ = safety(position, desired)
            t3 = clock()
            effort, _ = controller(state.joint_positions, state.joint_velocities,
                                   result.safe_velocity)
            t4 = clock()
            step(effort)
            t5 = clock()
            if staged:
                times[tick] = (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)
            else:
                times[tick] = t5 - t0
    finally:
        if enabled:
            gc.enable()
    return times[ticks // 10:] / NS_PER_US


# --- the node graph ----------------------------------------------------------------------------


def _graph_run(options: Any) -> Any:
    from esd_ros.ros.graph import InProcessGraph

    with InProcessGraph(options) as graph:
        return graph.run()


def bench_lockstep(settings: BenchSettings, work_dir: Path) -> dict[str, Any]:
    """
    Run the in-process graph in lockstep on scenario 3 with each executor.

    :param settings: durations per executor.
    :param work_dir: where the bags go.
    :return: lockstep_speed_factor (the default executor's) and the figure per executor; the
        events run's bag (``_verify_bag``) for the verify section.
    """
    from esd_ros.core.scenario import resolve_scenario_path
    from esd_ros.ros.executors import ExecutorKind
    from esd_ros.ros.graph import GraphOptions

    scenario = str(resolve_scenario_path(BENCH_SCENARIO))
    by_executor: dict[str, float] = {}
    durations: dict[str, float] = {}
    out: dict[str, Any] = {}
    for kind in ExecutorKind:
        duration = settings.lockstep_s.get(kind.value)
        if duration is None:
            continue
        if kind is ExecutorKind.EVENTS:
            duration = max(duration, settings.verify_bag_s)  # its bag is the verify bag
        durations[kind.value] = duration
        bag = work_dir / f'lockstep-{kind.value}'
        result = _graph_run(GraphOptions(
            scenario=scenario, bag=bag, executor=kind, rate_hz=BENCH_RATE_HZ,
            duration=duration,
        ))
        by_executor[kind.value] = round(result.speed_factor, 3)
        if kind is ExecutorKind.EVENTS:
            out['_verify_bag'] = (bag, sum(result.message_counts.values()),
                                  result.sim_seconds)
    default = GraphOptions(scenario=scenario, bag=work_dir).executor
    out['lockstep_speed_factor'] = by_executor.get(default.value)
    out['lockstep_speed_factor_by_executor'] = by_executor
    out['lockstep_sim_seconds_by_executor'] = durations
    # The recorder on DDS subscriptions (and every node on its own /clock subscription), as
    # the graph ran before it recorded at the publishers: what that saves.
    result = _graph_run(GraphOptions(
        scenario=scenario, bag=work_dir / 'lockstep-subscribed', executor=default,
        rate_hz=BENCH_RATE_HZ, duration=settings.rate_scaling_s, record_at_publishers=False,
    ))
    out['lockstep_speed_factor_recorder_subscribed'] = round(result.speed_factor, 3)
    # The same graph at other plant rates: the cost per tick hardly depends on the rate, so the
    # speed factor scales as 1 / rate (and the CPU a realtime run needs, as the rate).
    by_rate = {}
    if out['lockstep_speed_factor'] is not None:
        by_rate[str(int(BENCH_RATE_HZ))] = out['lockstep_speed_factor']
    for rate in SCALING_RATES_HZ:
        result = _graph_run(GraphOptions(
            scenario=scenario, bag=work_dir / f'lockstep-{int(rate)}hz', executor=default,
            rate_hz=rate, duration=settings.rate_scaling_s,
        ))
        by_rate[str(int(rate))] = round(result.speed_factor, 3)
    out['lockstep_speed_factor_by_rate_hz'] = dict(sorted(by_rate.items(), key=lambda item:
                                                          float(item[0])))
    out['lockstep_tick_us_by_rate_hz'] = {
        rate: round(1e6 / (float(rate) * factor), 1) for rate, factor in
        out['lockstep_speed_factor_by_rate_hz'].items() if factor
    }
    return out


def bench_verify(settings: BenchSettings, verify_bag: Any) -> dict[str, Any]:
    """
    Time offline verification (what `esd verify` runs) of the lockstep bag.

    :param settings: repeats.
    :param verify_bag: ``(bag, message count, simulated s)`` from the lockstep section.
    :return: verify_msgs_per_s (median over the timed runs), and signals_msgs_per_s: the
        bag -> signals loader alone (what `esd plot` and `esd sweep` read a bag with).
    :raises RuntimeError: if the lockstep section made no bag.
    """
    from esd_ros.analysis.verify import verify_bag as verify
    from esd_ros.bags.signals import load_signals

    if verify_bag is None:
        raise RuntimeError('no lockstep bag to verify (see lockstep_error)')
    bag, messages, simulated = verify_bag
    walls: list[float] = []
    loads: list[float] = []
    for run in range(settings.verify_repeats + 1):
        start = time.perf_counter()
        report = verify(bag)
        wall = time.perf_counter() - start
        start = time.perf_counter()
        signals = load_signals(bag)
        load = time.perf_counter() - start
        if run > 0:
            walls.append(wall)
            loads.append(load)
    return {
        'verify_msgs_per_s': round(messages / statistics.median(walls)),
        'signals_msgs_per_s': round(messages / statistics.median(loads)),
        'signals_tip_samples': len(signals.pose_stamps_ns),
        'verify_bag_messages': messages,
        'verify_bag_sim_seconds': round(simulated, 3),
        'verify_bag_safe': bool(report.safe),
    }


TRACE_SENT = 'sent'
TRACE_RECEIVED = 'received'


@dataclass(frozen=True)
class CommandLatencies:
    """The loop latency of each effort command matched between the two traces (ms)."""

    total_ms: np.ndarray       # state stamp -> command received at the plant
    compute_ms: np.ndarray     # state stamp -> command sent by the controller
    transport_ms: np.ndarray   # sent -> received
    sent: int                  # commands from a joint state the controller sent
    unmatched: int             # of those, never received (or not uniquely matched)


def command_latencies(controller_trace: Path, plant_trace: Path) -> CommandLatencies:
    """
    Match the commands the controller sent with those the plant received, by their floats.

    The two traces are the nodes' ``latency_trace`` files (esd_ros.ros.tracing.CommandTrace):
    the controller's line gives the stamp of the joint state each command was computed from,
    the plant's the time it arrived. /joint_command has no header, so a command is identified
    by its three efforts (exact ``repr`` floats); the same efforts sent more than once (a robot
    at rest, saturated efforts, zero-effort holds) are matched in order, as the one reliable
    writer delivers them.

    :param controller_trace: the velocity_controller's trace.
    :param plant_trace: the endoscope_plant's trace.
    :return: per matched command, in ms.
    :raises ValueError: naming the file and line of a malformed trace line.
    """
    sent: dict[tuple[str, str, str], deque[tuple[int, int]]] = {}
    for key, (stamp_ns, sent_ns) in _trace_lines(controller_trace, TRACE_SENT, 3):
        sent.setdefault(key, deque()).append((stamp_ns, sent_ns))
    totals, computes, transports = [], [], []
    for key, (received_ns,) in _trace_lines(plant_trace, TRACE_RECEIVED, 2):
        pending = sent.get(key)
        if not pending:
            continue  # sent before the trace began, or not by this controller
        stamp_ns, sent_ns = pending.popleft()
        if stamp_ns < 0:
            continue  # a zero-effort hold answers no state
        totals.append(received_ns - stamp_ns)
        computes.append(sent_ns - stamp_ns)
        transports.append(received_ns - sent_ns)
    unmatched = sum(1 for pending in sent.values() for stamp_ns, _ in pending if stamp_ns >= 0)
    return CommandLatencies(
        total_ms=np.asarray(totals, dtype=float) / NS_PER_MS,
        compute_ms=np.asarray(computes, dtype=float) / NS_PER_MS,
        transport_ms=np.asarray(transports, dtype=float) / NS_PER_MS,
        sent=len(totals) + unmatched,
        unmatched=unmatched,
    )


def _trace_lines(path: Path, kind: str, numbers: int):  # noqa: ANN202 (a generator)
    with path.open(encoding='ascii') as lines:
        for number, line in enumerate(lines, start=1):
            fields = line.rstrip('\n').split(',')
            if len(fields) != 4 + numbers - 1 or fields[0] != kind:
                raise ValueError(f'{path}:{number}: not a {kind!r} trace line: {line!r}')
            try:
                yield tuple(fields[1:4]), tuple(int(field) for field in fields[4:])
            except ValueError as err:
                raise ValueError(f'{path}:{number}: bad time in {line!r}') from err


def trace_parameters(trace_dir: Path) -> dict[str, dict[str, Any]]:
    """:return: the node parameters that make the controller and the plant trace commands."""
    return {
        'velocity_controller': {'latency_trace': str(trace_dir / 'velocity_controller.csv')},
        'endoscope_plant': {'latency_trace': str(trace_dir / 'endoscope_plant.csv')},
    }


# A command can go unmatched: superseded in the plant's keep-last queue (depth 10) while its
# process was starved (the plant only ever applies the latest), or in flight when the run
# ended. Beyond this share the traces do not describe the run (a node that died, a lossy
# link): no latency is reported then.
MAX_UNMATCHED_SHARE = 0.2


def _latency_figures(trace_dir: Path, suffix: str) -> dict[str, Any]:
    parameters = trace_parameters(trace_dir)
    latencies = command_latencies(
        Path(parameters['velocity_controller']['latency_trace']),
        Path(parameters['endoscope_plant']['latency_trace']),
    )
    out: dict[str, Any] = {
        f'latency_samples_{suffix}': int(latencies.total_ms.size),
        f'latency_unmatched_{suffix}': latencies.unmatched,
    }
    if latencies.total_ms.size == 0 or latencies.unmatched > MAX_UNMATCHED_SHARE * latencies.sent:
        out[f'latency_p99_ms_{suffix}'] = None
        out[f'latency_{suffix}_error'] = (
            f'{latencies.total_ms.size} commands matched, {latencies.unmatched} of '
            f'{latencies.sent} sent never matched at the plant')
        return out
    for name, values in (('', latencies.total_ms), ('compute_', latencies.compute_ms),
                         ('transport_', latencies.transport_ms)):
        p50, p99, top = np.percentile(values, [50, 99, 100])
        out[f'latency_{name}p99_ms_{suffix}'] = round(float(p99), 3)
        out[f'latency_{name}p50_ms_{suffix}'] = round(float(p50), 3)
        out[f'latency_{name}max_ms_{suffix}'] = round(float(top), 3)
    return out


def bench_realtime(settings: BenchSettings, work_dir: Path) -> dict[str, Any]:
    """
    Run the in-process graph in realtime at 1 kHz: plant punctuality and command latency.

    :param settings: duration.
    :param work_dir: where the bag goes.
    :return: realtime_1khz_on_time_fraction, latency_p99_ms_inprocess and per-node late shares.
    :raises RuntimeError: if this build has no realtime mode.
    """
    from esd_ros.contract.modes import RunMode
    from esd_ros.core.scenario import resolve_scenario_path
    from esd_ros.ros.graph import GraphOptions

    realtime = getattr(RunMode, 'REALTIME', None)
    if realtime is None:
        raise RuntimeError('this build has no realtime mode (RunMode.REALTIME)')
    bag = work_dir / 'realtime-inprocess'
    traces = work_dir / 'realtime-inprocess-traces'
    traces.mkdir()
    result = _graph_run(GraphOptions(
        scenario=str(resolve_scenario_path(BENCH_SCENARIO)), bag=bag, mode=realtime,
        rate_hz=BENCH_RATE_HZ, duration=settings.realtime_s,
        node_parameters=trace_parameters(traces),
    ))
    loops = {loop.node: loop for loop in result.loops}
    plant = loops.get('endoscope_plant')
    if plant is None or plant.ticks == 0:
        raise RuntimeError(f'the realtime run reported no plant loop: {sorted(loops)}')
    out: dict[str, Any] = {
        'realtime_1khz_on_time_fraction': round(1.0 - plant.late_share, 5),
        'realtime_plant_ticks': plant.ticks,
        'realtime_missed_periods': plant.missed_periods,
        'realtime_late_share_by_node': {name: round(loop.late_share, 5)
                                        for name, loop in loops.items()},
    }
    out.update(_latency_figures(traces, 'inprocess'))
    out.update(scheduling_floor(settings.scheduling_s))
    return out


# The bare loop's sleep ends this long before its slot; it spins the rest (sleep overshoots).
SCHEDULING_SPIN_NS = 150_000
SCHEDULING_LATE_NS = 500_000  # late, as for the plant's ticks: half a 1 kHz period


def scheduling_floor(duration_s: float) -> dict[str, Any]:
    """
    Measure what this machine gives any 1 kHz loop: a bare Python loop, no ROS, no work.

    It sleeps to ``SCHEDULING_SPIN_NS`` before each slot of an absolute 1 ms grid and spins the
    rest, so its lateness is the operating system's (and a virtual machine's) scheduling alone:
    no node can be more punctual than this on the same machine at the same time.

    :param duration_s: how long to run (wall s).
    :return: the share of slots reached within half a period, and the lateness p99 and max.
    """
    clock = time.monotonic_ns
    period = round(NS_PER_S / BENCH_RATE_HZ)
    slots = max(1, round(duration_s * BENCH_RATE_HZ))
    late = np.zeros(slots, dtype=np.int64)
    start = clock()
    for slot in range(slots):
        target = start + (slot + 1) * period
        while True:
            remaining = target - clock()
            if remaining <= 0:
                break
            if remaining > SCHEDULING_SPIN_NS:
                time.sleep((remaining - SCHEDULING_SPIN_NS) / NS_PER_S)
        late[slot] = clock() - target
    p99, top = np.percentile(late, [99, 100]) / NS_PER_MS
    return {
        'machine_1khz_loop_on_time_fraction': round(float(np.mean(late <= SCHEDULING_LATE_NS)),
                                                    5),
        'machine_1khz_loop_late_p99_ms': round(float(p99), 3),
        'machine_1khz_loop_late_max_ms': round(float(top), 3),
    }


def bench_crossprocess(settings: BenchSettings, work_dir: Path) -> dict[str, Any]:
    """
    Run the node executables (one process each, as `esd launch`) in realtime: command latency.

    :param settings: duration.
    :param work_dir: where the bag and the node logs go.
    :return: latency_p99_ms_crossprocess.
    """
    from esd_ros.contract.modes import RunMode
    from esd_ros.core.scenario import resolve_scenario_path
    from esd_ros.launch.launcher import Launcher, LaunchOptions

    bag = work_dir / 'realtime-crossprocess'
    traces = work_dir / 'realtime-crossprocess-traces'
    traces.mkdir()
    launched = Launcher(
        LaunchOptions(scenario=str(resolve_scenario_path(BENCH_SCENARIO)), bag=bag,
                      mode=RunMode.REALTIME, rate_hz=BENCH_RATE_HZ,
                      duration=settings.crossprocess_s,
                      node_parameters=trace_parameters(traces)),
        output=io.StringIO(),  # stdout carries only the JSON line
    ).run()
    if launched.interrupted:
        raise RuntimeError('the cross-process run was interrupted')
    out = _latency_figures(traces, 'crossprocess')
    out['crossprocess_connect_s'] = round(launched.connect_seconds, 2)
    return out


def format_table(result: dict[str, Any]) -> str:
    """
    Render the figures for people, against the goals of issue 6.

    :param result: what :func:`run_bench` returned.
    :return: the table.
    """
    goals = (
        ('filter_exact_us_median', 'us', '<= 15'),
        ('filter_osqp_us_median', 'us', ''),
        ('filter_speedup_vs_osqp', 'x', '>= 5'),
        *((f'filter_{name}_m{count}', unit, '')
          for count in FILTER_CONSTRAINT_COUNTS if count != HEADLINE_CONSTRAINTS
          for name, unit in (('exact_us_median', 'us'), ('osqp_us_median', 'us'),
                             ('speedup_vs_osqp', 'x'))),
        ('model_tick_us_median', 'us', '<= 40'),
        ('lockstep_speed_factor', 'sim-s/s', '>= 5'),
        ('pure_sim_speed_factor', 'sim-s/s', '>= 50'),
        ('realtime_1khz_on_time_fraction', '', '>= 0.995'),
        ('machine_1khz_loop_on_time_fraction', '', '(a bare loop: the ceiling)'),
        ('latency_p99_ms_inprocess', 'ms', '<= 1'),
        ('latency_p99_ms_crossprocess', 'ms', '<= 2'),
        ('verify_msgs_per_s', 'msg/s', '>= 200000'),
    )
    lines = [f'{"figure":36}{"value":>14}  {"unit":8}goal']
    for key, unit, goal in goals:
        value = result.get(key)
        text = 'n/a' if value is None else (f'{value:.4g}' if isinstance(value, float)
                                            else str(value))
        lines.append(f'{key:36}{text:>14}  {unit:8}{goal}')
    for key, value in sorted(result.items()):
        if key.endswith('_error'):
            lines.append(f'{key}: {value}')
    lines.append(
        f'{result.get("machine_cpu")} x{result.get("machine_cores")}, load '
        f'{result.get("machine_load_1min")}; {"quick run" if result.get("quick") else "full run"}'
        f' in {result.get("bench_wall_s")} s'
    )
    return '\n'.join(lines)


def is_number(value: Any) -> bool:
    """
    Tell whether a figure is a real number (bools excluded) or ``None``.

    :param value: a figure.
    :return: True for None, int or float (finite or not) other than bool.
    """
    return value is None or (isinstance(value, int | float) and not isinstance(value, bool)
                             and not (isinstance(value, float) and math.isnan(value)))

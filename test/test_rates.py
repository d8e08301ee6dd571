"""The one velocity-loop rate estimator: known loops, decimated twists, verify and sweep agree."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from esd_ros.analysis.plots import read_series
from esd_ros.analysis.rates import velocity_loop_rate
from esd_ros.bags.signals import TimeSeries, load_signals
from esd_ros.cli import main as esd_main
from esd_ros.contract.exit_codes import EXIT_TASK_NOT_DONE
from esd_ros.studies.sweep import row_from_series

PERIOD_NS = 1_000_000
PERIOD_S = 1e-3
RATES = (150.0, 220.0, 300.0)          # 1/s, a diagonal loop's modes
# Like the Jacobian and Coriolis terms: a drift the error dynamics do not explain (m/s per tick).
FORCING = np.array([1e-5, -2e-5, 5e-6])


def _loop(rates: tuple[float, ...], forcing: np.ndarray, ticks: int = 600
          ) -> tuple[TimeSeries, TimeSeries]:
    """Simulate the twists of a loop e' = -diag(rates) e tracking a stepping target."""
    contraction = np.exp(-np.asarray(rates) * PERIOD_S)
    rng = np.random.default_rng(7)
    safe = np.zeros((ticks, 3))
    current = np.zeros((ticks, 3))
    target = np.zeros(3)
    for tick in range(ticks):
        if tick % 100 == 0:
            target = rng.uniform(-2e-3, 2e-3, size=3)   # m/s, a corner of the path
        safe[tick] = target
        if tick + 1 < ticks:
            current[tick + 1] = target + contraction * (current[tick] - target) + forcing
    stamps = np.arange(ticks, dtype=np.int64) * PERIOD_NS
    return TimeSeries(stamps, current), TimeSeries(stamps, safe)


def test_a_known_loop_gives_its_rates_whatever_the_forcing() -> None:
    """The slowest mode is the judged rate; a constant forcing changes nothing (differenced)."""
    free = velocity_loop_rate(*_loop(RATES, np.zeros(3)), 0.4, PERIOD_NS)
    forced = velocity_loop_rate(*_loop(RATES, FORCING), 0.4, PERIOD_NS)
    for report in (free, forced):
        assert report.lambda_low == pytest.approx(RATES[0], rel=0.02)
        assert RATES[0] * 0.98 <= report.lambda_median <= RATES[-1]
        assert report.informative_pairs > 10
        assert report.precondition_met
    # The same rates to 0.1 %: the forcing's rounding moves a few ticks across the noise floor.
    assert forced.lambda_low == pytest.approx(free.lambda_low, rel=1e-3)
    assert forced.lambda_median == pytest.approx(free.lambda_median, rel=1e-3)


def test_a_slow_loop_fails_the_precondition() -> None:
    """A loop slower than alpha is reported as such."""
    report = velocity_loop_rate(*_loop((0.2, 0.3, 0.25), np.zeros(3), ticks=3000), 0.4,
                                PERIOD_NS)
    assert report.judged is not None and report.judged < 0.4
    assert report.precondition_met is False


def test_decimated_twists_give_no_rate() -> None:
    """Every 10th tick: no three consecutive plant ticks, so no rate rather than a wrong one."""
    measured, safe = _loop(RATES, FORCING)
    every = slice(None, None, 10)
    report = velocity_loop_rate(TimeSeries(measured.stamps_ns[every], measured.values[every]),
                                TimeSeries(safe.stamps_ns[every], safe.values[every]), 0.4,
                                PERIOD_NS)
    assert report.pairs == 0 and report.judged is None and report.precondition_met is None


def test_a_non_finite_twist_is_left_out_not_fatal() -> None:
    """A NaN sample drops the tick triples that touch it; the rate comes from the rest."""
    measured, safe = _loop(RATES, FORCING)
    clean = velocity_loop_rate(measured, safe, 0.4, PERIOD_NS)
    values = measured.values.copy()
    values[250] = np.nan
    safe_values = safe.values.copy()
    safe_values[420, 1] = np.inf
    report = velocity_loop_rate(TimeSeries(measured.stamps_ns, values),
                                TimeSeries(safe.stamps_ns, safe_values), 0.4, PERIOD_NS)
    assert report.pairs == clean.pairs - 6
    assert report.lambda_low == pytest.approx(RATES[0], rel=0.02)
    assert all(math.isfinite(value) for value in (report.lambda_fit, report.noise_floor))


def test_timeseries_unique_and_lookup() -> None:
    """Sort by stamp, keep the first of a repeated stamp, look up only exact stamps."""
    series = TimeSeries.of([3, 1, 3, 2], np.arange(4.0), width=1).unique()
    assert series.stamps_ns.tolist() == [1, 2, 3]
    assert series.values[:, 0].tolist() == [1.0, 3.0, 0.0]
    mask, values = series.at(np.array([0, 2, 3, 4]))
    assert mask.tolist() == [False, True, True, False]
    assert values[:, 0].tolist() == [3.0, 0.0]
    assert series.seconds(1).tolist() == [0.0, 1e-9, 2e-9]


def test_esd_verify_and_the_sweep_row_report_the_same_lambda(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """One full-rate bag of `esd sim`: the lambda `esd verify` prints is the sweep row's."""
    bag = tmp_path / 'run'
    assert esd_main(['sim', 'scenario1', '--duration', '1.0', '--bag', str(bag)]) == \
        EXIT_TASK_NOT_DONE
    capsys.readouterr()
    assert esd_main(['verify', str(bag), '--json']) == EXIT_TASK_NOT_DONE
    tracking = json.loads(capsys.readouterr().out)['tracking']
    series = read_series(bag)
    row = row_from_series(series.alpha, series)
    assert tracking['lambda_low'] is not None and math.isfinite(tracking['lambda_low'])
    assert tracking['lambda_low'] == row.lambda_low
    assert tracking['lambda_median'] == row.lambda_median
    # The loop's modes for the default gains are 127-455 1/s (docs/design.md).
    assert 100.0 < row.lambda_low < 500.0
    signals = load_signals(bag)
    assert signals.tip is not None and len(signals.tip) == 1001
    assert signals.scenario_text is not None and signals.notes == ()

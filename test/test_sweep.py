"""`esd sweep`: the table builder, the measured loop rate, a short parallel sweep end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from esd_ros.analysis.plots import read_series
from esd_ros.analysis.verify import verify_bag
from esd_ros.bags.signals import TimeSeries
from esd_ros.cli import main as esd_main
from esd_ros.studies.sweep import (
    DOMAIN_ID_COUNT,
    SweepRow,
    build_table,
    child_domain_id,
    first_crossing,
    read_json,
    row_from_series,
    tracking_rms,
    write_json,
)

PERIOD_S = 1e-3
TOLERANCE_M = 1e-6


def _row(alpha: float, **fields: object) -> SweepRow:
    defaults = dict(bag=f'bags/alpha-{alpha:g}', safe=True, min_h=3e-4, min_h_label='tumor/t',
                    tolerance=TOLERANCE_M, swept_degrees=(359.3,), median_clearance=(5.6e-4,),
                    tracking_rms=7.2e-4, lambda_low=205.0, lambda_median=222.0)
    defaults.update(fields)
    return SweepRow(alpha=alpha, **defaults)


def test_table_lists_runs_in_alpha_order_with_units_and_verdicts() -> None:
    """Sort by alpha, show um/deg/mm/1/s values, and say SAFE, UNSAFE (count) or FAILED."""
    rows = [
        _row(12.0, safe=False, min_h=-2.2e-6, violations=22, lambda_low=None,
             lambda_median=None),
        _row(0.4),
        SweepRow(alpha=1.5, bag='bags/alpha-1.5', error='the graph failed: stalled'),
    ]
    lines = build_table(rows).splitlines()
    assert len(lines) == 4
    header = lines[0]
    for column in ('alpha (1/s)', 'min h (um)', 'swept (deg)', 'clearance (mm)',
                   'tracking (mm)', 'lambda p5/med (1/s)', 'alpha/lambda', 'verdict'):
        assert column in header
    assert [line.split()[0] for line in lines[1:]] == ['0.4', '1.5', '12']
    safe = lines[1].split()
    assert safe[1:8] == ['300.000', '359.3', '0.560', '0.720', '205/222', '0.00195', 'SAFE']
    assert lines[2].endswith('FAILED: the graph failed: stalled')
    unsafe = lines[3]
    assert '-2.200' in unsafe and 'n/a' in unsafe
    assert unsafe.endswith('UNSAFE (22 samples h < -1 um)')


def test_row_json_carries_the_verdict() -> None:
    """to_dict() is JSON-able and says the verdict in words."""
    data = json.loads(json.dumps(_row(0.4).to_dict()))
    assert data['verdict'] == 'SAFE'
    assert data['alpha'] == 0.4


def test_first_crossing_brackets_where_h_goes_below_a_level() -> None:
    """The last alpha at or above the level and the next one below it."""
    # min h falls as alpha grows (alphas within bounds.alpha_limit, 15.9 1/s at 1000 Hz)
    rows = [_row(1.5, min_h=4e-7), _row(3.0, min_h=3e-8), _row(6.0, min_h=-7.7e-7),
            _row(12.0, min_h=-2.2e-6), _row(0.4, min_h=2e-4),
            SweepRow(alpha=9.0, bag='x', error='failed')]
    assert first_crossing(rows, 0.0) == (3.0, 6.0)
    assert first_crossing(rows, -TOLERANCE_M) == (6.0, 12.0)
    assert first_crossing(rows, -1e-3) is None


def test_json_round_trip(tmp_path: Path) -> None:
    """read_json gives back the rows write_json wrote (sorted by alpha)."""
    rows = [_row(1.5, swept_degrees=(359.0, 120.0), median_clearance=(3e-4, 5e-4)), _row(0.4)]
    path = write_json(rows, tmp_path / 'sweep.json', scenario='scenario1')
    assert read_json(path) == ('scenario1', sorted(rows, key=lambda r: r.alpha))


def test_tracking_rms_matches_stamps() -> None:
    """RMS of the tip-reference distance over the common stamps only."""
    times = np.arange(5) * PERIOD_S
    tip = np.zeros((5, 3))
    reference = np.zeros((5, 3))
    reference[:, 0] = [0.0, 3e-3, 0.0, 4e-3, 0.0]
    stamps = np.round(times * 1e9).astype(np.int64)
    assert tracking_rms(TimeSeries(stamps, tip), TimeSeries(stamps, reference)) == pytest.approx(
        math.sqrt((9e-6 + 16e-6) / 5))
    assert tracking_rms(TimeSeries(stamps, tip), TimeSeries(stamps[1::2], reference[1::2])
                        ) == pytest.approx(math.sqrt((9e-6 + 16e-6) / 2))
    assert tracking_rms(TimeSeries(stamps[:1], tip[:1]),
                        TimeSeries(stamps[1:2], reference[1:2])) is None


def test_child_domain_ids_are_distinct_and_not_the_parents() -> None:
    """Every run of a sweep gets its own valid DDS domain id."""
    for parent in (0, 72, DOMAIN_ID_COUNT - 1):
        ids = [child_domain_id(parent, index) for index in range(8)]
        assert len(set(ids)) == len(ids)
        assert parent not in ids
        assert all(0 <= value < DOMAIN_ID_COUNT for value in ids)


def test_sweep_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Two alphas in two processes: bags that verify, the table, JSON and the figures."""
    out = tmp_path / 'sweep'
    status = esd_main(['sweep', 'scenario1', '--alpha', '0.4', '1.5', '--duration', '1.5',
                       '--jobs', '2', '--out', str(out)])
    captured = capsys.readouterr()
    assert status == 0, captured.out + captured.err
    assert 'alpha (1/s)' in captured.out
    data = json.loads((out / 'sweep.json').read_text(encoding='utf-8'))
    assert [run['alpha'] for run in data['runs']] == [0.4, 1.5]
    for run in data['runs']:
        assert run['error'] is None and run['verdict'] == 'SAFE'
        assert run['ticks'] == 1500
        # the start transient of a full-rate bag measures the loop rate
        assert run['lambda_low'] is not None and run['lambda_low'] > 1.5
        report = verify_bag(run['bag'])
        assert report.safe and report.samples == 1501
        # One estimator: `esd verify` judges the very lambda the sweep tabulates.
        assert report.tracking is not None
        assert report.tracking.lambda_low == run['lambda_low']
        assert report.tracking.lambda_median == run['lambda_median']
    for figure in ('sweep.png', 'sweep-alpha.png', 'sweep-dip.png'):
        assert (out / figure).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert 'sweep scenario1' in captured.err and '2/2 runs' in captured.err


def test_sweep_rejects_a_bad_scenario_before_running(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Exit 2 naming the file; no sweep directory is made."""
    bad = tmp_path / 'bad.yaml'
    bad.write_text('name: x\nspeed: 0.002\n', encoding='utf-8')
    out = tmp_path / 'sweep'
    assert esd_main(['sweep', str(bad), '--alpha', '0.4', '--out', str(out)]) == 2
    assert str(bad) in capsys.readouterr().err
    assert not out.exists()


def test_sweep_refuses_alphas_beyond_the_bound_before_running(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Exit 2 with the reason (safety breaks at large alpha), one line; no sweep directory."""
    out = tmp_path / 'sweep'
    for alphas, names in ((['0.4', '100'], '--alpha: must be <= 15.9 1/s at 1000 Hz, got 100'),
                          (['10', '200'], '--alpha: must be <= 15.9 1/s at 1000 Hz, got 200'),
                          (['0.4', '10'], '--alpha: must be <= 3.5 1/s at 100 Hz, got 10'),
                          (['0.123456', '0.1234561'], 'would share the bag alpha-0.123456')):
        rate = ['--rate', '100'] if '3.5 1/s' in names else []
        assert esd_main(['sweep', 'scenario1', '--alpha', *alphas, '--out', str(out),
                         *rate]) == 2
        error = capsys.readouterr().err
        assert names in error and len(error.splitlines()) == 1, error
    for extra, names in ((['--rate', '1e9'], '--rate: '),
                         (['--duration', '1e300'], '--duration: '),
                         (['--jobs', '1000'], '--jobs: ')):
        assert esd_main(['sweep', 'scenario1', '--alpha', '0.4', '--out', str(out), *extra]) == 2
        assert names in capsys.readouterr().err
    assert not out.exists()


def test_a_decimated_bag_has_no_lambda_in_the_row_nor_in_verify() -> None:
    """The reference bags keep every 10th twist: neither tool makes up a rate over 10 ticks."""
    bag = Path(__file__).resolve().parents[1] / 'bags' / 'reference' / 'scenario1'
    row = row_from_series(0.4, read_series(bag))
    report = verify_bag(bag)
    assert row.lambda_low is None and row.lambda_median is None
    assert report.tracking is not None and report.tracking.pairs == 0
    assert report.tracking.lambda_low is None and report.tracking.precondition_met is None
    assert any('lambda not estimated' in warning for warning in report.warnings)
    assert row.min_h == min(c.min_value for c in report.constraints)


def test_sweep_json_of_the_former_lambda_key_is_read(tmp_path: Path) -> None:
    """A sweep.json written with 'lambda_min' still redraws (the value becomes lambda_low)."""
    path = write_json([_row(0.4)], tmp_path / 'sweep.json', scenario='scenario1')
    data = json.loads(path.read_text(encoding='utf-8'))
    data['runs'][0]['lambda_min'] = data['runs'][0].pop('lambda_low')
    path.write_text(json.dumps(data), encoding='utf-8')
    assert read_json(path)[1][0].lambda_low == 205.0

"""Smoke test of `esd bench --quick --json`: the keys and their types, not the speed goals."""

from __future__ import annotations

import json
import subprocess
import sys

from esd_ros.bench import REQUIRED_KEYS, is_number

BENCH_TIMEOUT_S = 240  # a quick run takes ~25 s here; generous for a loaded CI machine
REASONS = {  # the keys that may explain a missing figure
    'model_tick_us_median': ('model_error',),
    'pure_sim_speed_factor': ('model_error',),
    'lockstep_speed_factor': ('lockstep_error',),
    'verify_msgs_per_s': ('verify_error',),
    'realtime_1khz_on_time_fraction': ('realtime_error',),
    'latency_p99_ms_inprocess': ('realtime_error', 'latency_inprocess_error'),
    'latency_p99_ms_crossprocess': ('crossprocess_error', 'latency_crossprocess_error'),
}


def test_quick_bench_prints_every_figure_as_one_json_line(tmp_path) -> None:
    """Print one JSON object last, with every figure a number (or None with the reason)."""
    completed = subprocess.run(
        [sys.executable, '-m', 'esd_ros.cli', 'bench', '--quick', '--json',
         '--work-dir', str(tmp_path / 'work')],
        capture_output=True, text=True, timeout=BENCH_TIMEOUT_S, check=False,
    )
    assert completed.returncode == 0, completed.stderr[-3000:]
    lines = completed.stdout.strip().splitlines()
    result = json.loads(lines[-1])
    assert isinstance(result, dict)
    assert result['quick'] is True
    for key in REQUIRED_KEYS:
        assert key in result, key
        assert is_number(result[key]), (key, result[key])
    # The filter and the pure model never depend on ROS: they are always measured.
    for key in REQUIRED_KEYS:
        if key.startswith('filter_') or key in ('model_tick_us_median', 'pure_sim_speed_factor'):
            assert result[key] is not None and result[key] > 0, (key, result)
    for key, reasons in REASONS.items():
        if result[key] is None:
            assert any(isinstance(result.get(reason), str) for reason in reasons), (key, result)
    # Correctness figures that come with the timing: the solvers agree on every input.
    assert result['filter_max_deviation_exact_vs_osqp'] <= 1e-9
    assert result['filter_status_disagreements'] == 0
    assert result['filter_exact_fallbacks_to_osqp'] == 0
    assert sum(result['filter_active_set_sizes']['m8'].values()) == result[
        'filter_problems_per_size']
    # Nothing else on stdout but the JSON line (progress goes to stderr).
    assert lines[:-1] == []
    # The work directory holds what ran (bags of the graph runs).
    assert (tmp_path / 'work' / 'lockstep-events').is_dir()

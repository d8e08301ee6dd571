"""Smoke test of `esd bench --quick --json`: the keys and their types, not the speed goals."""

from __future__ import annotations

import json
import subprocess
import sys

from esd_ros.studies.bench import REQUIRED_KEYS, is_number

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
    # The in-process latency comes from the nodes' command traces, matched command by command.
    assert result['latency_p99_ms_inprocess'] is not None, result
    assert result['latency_samples_inprocess'] > 0
    assert result['latency_p50_ms_inprocess'] <= result['latency_p99_ms_inprocess']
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


def _write_traces(tmp_path, sent_lines: list[str], received_lines: list[str]) -> tuple:
    controller, plant = tmp_path / 'controller.csv', tmp_path / 'plant.csv'
    controller.write_text(''.join(f'{line}\n' for line in sent_lines))
    plant.write_text(''.join(f'{line}\n' for line in received_lines))
    return controller, plant


def test_command_latencies_match_commands_by_their_floats(tmp_path) -> None:
    """Pair each received command with the state it answers, whatever was lost or reordered."""
    from esd_ros.studies.bench import command_latencies

    controller, plant = _write_traces(tmp_path, [
        'sent,0.1,0.2,0.3,1000000,1750000',     # state at 1 ms, sent at 1.75 ms
        'sent,0.0,0.0,0.0,-1,2750000',          # a hold answers no state
        'sent,0.4,0.5,0.6,2000000,3750000',     # never arrives
        'sent,0.7,0.8,0.9,3000000,4750000',
        'sent,0.0,0.0,0.0,4000000,5750000',     # a computed zero, same floats as the hold
        'sent,0.7,0.8,0.9,5000000,6750000',     # the same efforts again (a robot at rest)
    ], [
        'received,0.7,0.8,0.9,4800000',          # arrives before an earlier command
        'received,0.0,0.0,0.0,2800000',          # the hold
        'received,0.1,0.2,0.3,1900000',
        'received,0.0,0.0,0.0,5900000',          # the computed zero
        'received,0.7,0.8,0.9,6900000',          # the second of the same efforts
        'received,0.9,0.9,0.9,7000000',          # not this controller's
    ])
    latencies = command_latencies(controller, plant)
    assert latencies.sent == 5
    assert latencies.unmatched == 1
    assert sorted(latencies.total_ms.tolist()) == [0.9, 1.8, 1.9, 1.9]
    assert sorted(latencies.compute_ms.tolist()) == [0.75, 1.75, 1.75, 1.75]
    assert sorted(latencies.transport_ms.tolist()) == [0.05, 0.15, 0.15, 0.15]


def test_command_latencies_name_the_bad_line(tmp_path) -> None:
    """Reject a malformed trace line with its file and line number."""
    import pytest

    from esd_ros.studies.bench import command_latencies

    controller, plant = _write_traces(
        tmp_path, ['sent,0.1,0.2,0.3,1000000,1750000'], ['received,0.1,0.2,0.3,soon'])
    with pytest.raises(ValueError, match=r'plant\.csv:1: bad time'):
        command_latencies(controller, plant)

"""The `esd` command line: exit statuses, bad input before anything moves, Ctrl-C."""

from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

import pytest

from esd_ros.analysis.verify import verify_bag
from esd_ros.cli import main as esd_main

FIRST_CHUNK_BYTES = 1 << 20  # the MCAP writer flushes its first chunk at ~1 MiB
DEADLINE_S = 60.0


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding='utf-8')
    return path


@pytest.mark.parametrize(
    ('content', 'field'),
    [
        ('name: x\nstart: [0.0075, 0, 0.032]\nspeed: 0.002\n', 'tumors'),
        ('name: x\nstart: [0, 0, 0.032]\nspeed: 0.002\ntumors:\n'
         '  - {name: t, center: [0, 0, 0.032], margin: 0.003}\n', 'start'),
        ('name: [unclosed\n', '<yaml>'),
    ],
)
def test_sim_rejects_a_bad_scenario_before_anything_moves(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], content: str, field: str
) -> None:
    """Exit 2 naming the file and the field, and write no bag."""
    scenario = _write(tmp_path / 'bad.yaml', content)
    bag = tmp_path / 'bag'
    assert esd_main(['sim', str(scenario), '--bag', str(bag)]) == 2
    error = capsys.readouterr().err
    assert str(scenario) in error
    assert f': {field}' in error
    assert not bag.exists()


def test_sim_rejects_an_unreachable_start(tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 2 when the start is outside the endoscope's workspace."""
    scenario = _write(tmp_path / 'far.yaml', (
        'name: far\nstart: [0.5, 0, 0.032]\nspeed: 0.002\ntumors:\n'
        '  - {name: t, center: [0, 0, 0.032], margin: 0.003}\n'
    ))
    assert esd_main(['sim', str(scenario), '--bag', str(tmp_path / 'bag')]) == 2
    assert 'start' in capsys.readouterr().err
    assert not (tmp_path / 'bag').exists()


def test_sim_rejects_an_existing_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 2 when the bag directory exists already, leaving it untouched."""
    bag = tmp_path / 'exists'
    bag.mkdir()
    assert esd_main(['sim', 'scenario1', '--bag', str(bag)]) == 2
    assert 'exists already' in capsys.readouterr().err
    assert list(bag.iterdir()) == []


def test_sim_rejects_a_missing_scenario(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 2 naming the bundled scenarios when the name is unknown."""
    assert esd_main(['sim', 'scenario9', '--bag', str(tmp_path / 'bag')]) == 2
    assert 'scenario1' in capsys.readouterr().err


def test_sim_with_overrides_records_the_effective_scenario(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Run a short sim, print the verdict, and record --alpha/--duration in /scenario."""
    bag = tmp_path / 'short'
    status = esd_main(['sim', 'scenario2', '--duration', '0.5', '--alpha', '0.7',
                       '--bag', str(bag)])
    out = capsys.readouterr().out
    assert status == 6
    assert 'verdict: TASK_NOT_DONE' in out
    assert str(bag) in out
    report = verify_bag(bag)
    assert report.samples == 501
    from esd_ros.bags.signals import load_signals
    from esd_ros.core.scenario import parse_scenario

    recorded = parse_scenario(load_signals(bag).scenario_text)
    assert recorded.alpha == 0.7
    assert recorded.duration == 0.5


def test_sigint_to_esd_sim_leaves_a_whole_bag(tmp_path: Path) -> None:
    """Close the bag (metadata + MCAP summary) when `esd sim` gets SIGINT mid-run."""
    bag = tmp_path / 'interrupted'
    process = subprocess.Popen(
        [sys.executable, '-m', 'esd_ros.cli', 'sim', 'scenario3', '--bag', str(bag)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=dict(os.environ),
    )
    try:
        deadline = time.monotonic() + DEADLINE_S
        mcap = bag / 'interrupted.mcap'
        while not (mcap.exists() and mcap.stat().st_size > FIRST_CHUNK_BYTES):
            assert process.poll() is None, process.communicate()
            assert time.monotonic() < deadline, 'the run did not start writing'
            time.sleep(0.05)
        process.send_signal(signal.SIGINT)
        out, err = process.communicate(timeout=DEADLINE_S)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 130, err
    assert 'interrupted' in out
    assert (bag / 'metadata.yaml').is_file()
    report = verify_bag(bag)
    assert report.safe
    assert report.samples > 100


def test_sim_records_the_disturbance_and_matches_the_pure_sim(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Record --disturbance in the bag (verify reports it) and disturb as the pure sim does."""
    import numpy as np

    from esd_ros.bags.reader import iter_messages
    from esd_ros.core.disturbance import parse_disturbance
    from esd_ros.core.scenario import load_scenario
    from esd_ros.core.sim import SimConfig, simulate

    spec = 'torque=random:2e-5,2e-8,5e-9@5;noise=1e-7,1e-6;seed=3'
    bag = tmp_path / 'disturbed'
    assert esd_main(['sim', 'scenario1', '--duration', '0.5', '--disturbance', spec,
                     '--bag', str(bag)]) == 6
    assert 'disturbance (recorded by the plant): torque=random' in capsys.readouterr().out
    report = verify_bag(bag)
    assert report.disturbance == parse_disturbance(spec).to_spec()
    assert report.disturbance_torque_bound == 2e-5
    recorded = sorted(
        ((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec),
         (m.pose.position.x, m.pose.position.y, m.pose.position.z))
        for _, _, m in iter_messages(bag, {'/ee_pose'})
    )
    expected = simulate(load_scenario('scenario1'),
                        SimConfig(duration=0.5, disturbance=parse_disturbance(spec)))
    np.testing.assert_array_equal(np.array([p for _, p in recorded]), expected.tip_positions)


def test_sim_rejects_a_bad_disturbance(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 2 naming the bad part of --disturbance, before anything runs."""
    assert esd_main(['sim', 'scenario1', '--disturbance', 'torque=wobble:1,2,3@1',
                     '--bag', str(tmp_path / 'bag')]) == 2
    assert 'wobble' in capsys.readouterr().err
    assert not (tmp_path / 'bag').exists()


def test_sigkill_leaves_a_bag_that_verifies_as_truncated(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Judge a bag whose writer was killed with SIGKILL: readable to the cut, said truncated."""
    bag = tmp_path / 'killed'
    process = subprocess.Popen(
        [sys.executable, '-m', 'esd_ros.cli', 'sim', 'scenario3', '--bag', str(bag)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=dict(os.environ),
    )
    try:
        deadline = time.monotonic() + DEADLINE_S
        mcap = bag / 'killed.mcap'
        while not (mcap.exists() and mcap.stat().st_size > FIRST_CHUNK_BYTES):
            assert process.poll() is None, 'the run ended before it could be killed'
            assert time.monotonic() < deadline, 'the run did not start writing'
            time.sleep(0.05)
        process.kill()
        process.wait(timeout=DEADLINE_S)
    finally:
        if process.poll() is None:
            process.kill()
    assert not (bag / 'metadata.yaml').exists()
    report = verify_bag(bag)
    assert report.truncated
    assert report.samples > 500
    assert report.safe
    capsys.readouterr()
    assert esd_main(['verify', str(bag)]) == 4
    assert 'TRUNCATED' in capsys.readouterr().out


def test_schema_prints_the_scenario_json_schema(capsys: pytest.CaptureFixture[str]) -> None:
    """Exit 0 with the JSON Schema of a scenario file (and nothing else) on stdout."""
    import json

    capsys.readouterr()
    assert esd_main(['schema']) == 0
    captured = capsys.readouterr()
    schema = json.loads(captured.out)
    assert schema['title'] == 'esd_ros scenario'
    assert set(schema['required']) == {'name', 'start', 'speed', 'tumors'}
    assert captured.err == ''


@pytest.mark.parametrize('where', ['missing-directory', 'a-directory'])
def test_schema_refuses_an_unwritable_output(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], where: str
) -> None:
    """Exit 2 with one line naming the path when -o cannot be written."""
    output = tmp_path / 'nowhere' / 'schema.json' if where == 'missing-directory' else tmp_path
    capsys.readouterr()
    assert esd_main(['schema', '-o', str(output)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ''
    assert len(captured.err.splitlines()) == 1
    assert captured.err.startswith(f"esd: error: '{output}': cannot write the schema: ")


def test_an_install_without_its_data_files_is_one_error_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path,
) -> None:
    """No config/ anywhere: exit 2 with where it looked, not a FileNotFoundError traceback."""
    import esd_ros.core.resources as resources

    monkeypatch.setattr(resources, '_candidates', lambda: [tmp_path / 'nowhere'])
    assert esd_main(['sim', 'scenario1', '--duration', '0.1', '--bag', str(tmp_path / 'bag')]) == 2
    err = capsys.readouterr().err
    assert 'share directory not found' in err and str(tmp_path / 'nowhere') in err
    assert 'Traceback' not in err and not (tmp_path / 'bag').exists()

"""
`esd launch`: one OS process per node, connected before the plant runs, stopped in order.

The integration tests start the real node executables (in the test session's DDS domain, see
conftest.py), so each takes a few seconds of process start-up; they never wait with a fixed
sleep: every wait polls a condition (graph connected, process exited) with a deadline.
"""

from __future__ import annotations

import importlib.util
import io
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time
import types

from conftest import REPO_ROOT
import pytest
import yaml

from esd_ros.analysis.verify import verify_bag
from esd_ros.bags.reader import BagReader, Keep
from esd_ros.contract.exit_codes import EXIT_INTERRUPTED, EXIT_RUN_FAILED, EXIT_SAFE
from esd_ros.contract.modes import RunMode
from esd_ros.contract.topics import (
    CLOCK,
    CONTRACT_NODES,
    EE_POSE,
    ENDOSCOPE_PLANT,
    JOINT_COMMAND,
    JOINT_STATES,
    PER_TICK_TOPICS,
    RECORDER,
    SAFETY_FILTER,
    SCENARIO,
    VELOCITY_CONTROLLER,
)
from esd_ros.core.resources import parameter_blocks
from esd_ros.core.scenario import resolve_scenario_path
from esd_ros.launch.launcher import (
    START_ORDER,
    Launcher,
    LaunchOptions,
    NodeDiedError,
    NodeProcess,
    OutputWatch,
    expected_endpoints,
    find_executable,
    first_state_stamp_ns,
    measure_timing,
    node_command,
    node_parameters,
    process_exists,
    process_state,
    recorded_state_stamps,
)

SCENARIO_FILE = str(resolve_scenario_path('scenario1'))
# What this 2-core machine sustains with five node processes: at 1 kHz their timers fall behind
# and the liveness watch stops a starved plant (docs/safety.md, section 5).
REALTIME_RATE_HZ = 250.0
REALTIME_DURATION_S = 3.0
LOCKSTEP_DURATION_S = 0.5
MIN_RECORDED_SHARE = 0.95      # the bar: >= 95 % of the plant's ticks in the bag
EXIT_DEADLINE_S = 60.0
IN_PROCESS_DURATION_S = 1.0
# Back-pressure: a lockstep run at 1 kHz whose recorder keeps 20 messages per topic.
HOG_DURATION_S = 1.0
HOG_RATE_HZ = 1000.0
HOG_RECORDER_QUEUE = 20


def _options(tmp_path: Path, mode: RunMode, duration: float, **kwargs: object) -> LaunchOptions:
    return LaunchOptions(scenario=SCENARIO_FILE, bag=tmp_path / 'bag', mode=mode,
                         duration=duration, rate_hz=REALTIME_RATE_HZ, **kwargs)


def _assert_all_gone(pids: dict[str, int | None]) -> None:
    alive = {name: pid for name, pid in pids.items() if pid is not None and process_exists(pid)}
    assert not alive, f'node processes left behind: {alive}'


# --- The graph and the command lines, without starting anything -------------------------------


def test_expected_endpoints_follow_the_contract() -> None:
    """Expect each started node's endpoints only; lockstep adds every sim-time /clock reader."""
    before_plant = expected_endpoints(START_ORDER[:-1], RunMode.REALTIME)
    assert before_plant[EE_POSE].publishers == ()     # the plant is not running yet
    # A realtime recorder subscribes to measured state once the plant publishes it.
    assert set(before_plant[EE_POSE].subscribers) == {'planner', 'safety_filter'}
    assert RECORDER in expected_endpoints(START_ORDER, RunMode.REALTIME)[EE_POSE].subscribers
    assert before_plant[JOINT_COMMAND].publishers == (VELOCITY_CONTROLLER,)
    assert before_plant[JOINT_COMMAND].subscribers == (RECORDER,)
    everything = expected_endpoints(START_ORDER, RunMode.LOCKSTEP)
    assert everything[CLOCK].publishers == (ENDOSCOPE_PLANT,)
    # The recorder twice: it records /clock, and its own clock reads it.
    assert sorted(everything[CLOCK].subscribers) == sorted(
        [*(set(CONTRACT_NODES) - {ENDOSCOPE_PLANT}), RECORDER])
    assert set(everything[JOINT_COMMAND].subscribers) == {ENDOSCOPE_PLANT, RECORDER}
    # Realtime runs on wall time: the plant advertises no /clock, and nobody waits for one.
    assert CLOCK not in expected_endpoints(START_ORDER, RunMode.REALTIME)


def test_a_late_watch_dates_the_plant_s_first_state_from_a_later_one(context: object) -> None:
    """
    The probe may match the plant's writer seconds after it began: from the sequence number.

    A publisher sends states on a grid with no reader; a liveness watch joins and takes a
    later one. The first state's stamp follows from it, as the launcher dates a realtime run.
    """
    from geometry_msgs.msg import TwistStamped
    from rclpy.node import Node

    from esd_ros.contract.topics import EE_TWIST, node_topic
    from esd_ros.ros.messages import set_stamp
    from esd_ros.ros.qos import publisher_qos

    period_ns, first_ns, unheard = 4_000_000, 1_797_000_000_000_000_000, 7
    node = Node('late_watch_plant', context=context)
    watcher = Node('late_watch_probe', context=context)
    try:
        publisher = node.create_publisher(TwistStamped, node_topic(EE_TWIST),
                                          publisher_qos(EE_TWIST))
        message = TwistStamped()
        for tick in range(unheard):
            set_stamp(message.header.stamp, first_ns + tick * period_ns)
            publisher.publish(message)
        watch = OutputWatch(watcher, ENDOSCOPE_PLANT, EE_TWIST, reliable=True)
        deadline = time.monotonic() + EXIT_DEADLINE_S
        while publisher.get_subscription_count() == 0:
            assert time.monotonic() < deadline, 'the watch never matched the publisher'
            time.sleep(0.01)
        tick = unheard
        while not watch.poll():
            assert time.monotonic() < deadline, 'the watch took no state'
            set_stamp(message.header.stamp, first_ns + tick * period_ns)
            publisher.publish(message)
            tick += 1
            time.sleep(0.01)
        assert watch.sequence is not None and watch.sequence > unheard
        assert watch.stamp_ns == first_ns + (watch.sequence - 1) * period_ns
        assert first_state_stamp_ns(watch.stamp_ns, watch.sequence,
                                    period_ns=period_ns) == first_ns
        assert first_state_stamp_ns(None, watch.sequence, period_ns=period_ns) is None
    finally:
        watcher.destroy_node()
        node.destroy_node()


def test_commands_run_the_node_executables_with_the_params_file(tmp_path: Path) -> None:
    """Start each node as `ros2 run` would: its executable, --params-file, -p overrides."""
    options = _options(tmp_path, RunMode.LOCKSTEP, 2.0, alpha=0.5)
    for name in START_ORDER:
        command = node_command(name, options)
        assert Path(command[0]) == find_executable(name)
        assert Path(command[0]).name == name
        params_file = Path(command[command.index('--params-file') + 1])
        assert name in parameter_blocks(yaml.safe_load(params_file.read_text()))
        overrides = {command[i + 1].split(':=')[0] for i, arg in enumerate(command) if arg == '-p'}
        assert overrides == set(node_parameters(name, options))
    assert node_parameters(SAFETY_FILTER, options) == {
        'use_sim_time': True, 'scenario': SCENARIO_FILE, 'alpha': 0.5, 'mode': 'lockstep',
        'rate_hz': REALTIME_RATE_HZ,
    }
    command = node_command(ENDOSCOPE_PLANT, options)
    assert 'duration:=2.0' in command and 'wait_for_recorder:=true' in command
    assert 'use_sim_time:=true' not in command          # the plant publishes /clock
    realtime = node_parameters(ENDOSCOPE_PLANT, _options(tmp_path, RunMode.REALTIME, 2.0))
    assert 'duration' not in realtime                   # the launcher's clock ends realtime
    assert node_parameters(RECORDER, options) == {'use_sim_time': True,
                                                  'bag': str(tmp_path / 'bag')}


# --- Running it --------------------------------------------------------------------------------


def test_lockstep_run_records_every_tick_and_leaves_no_process(tmp_path: Path) -> None:
    """Run lockstep to the plant's last tick; the bag holds every tick and verifies safe."""
    output = io.StringIO()
    launcher = Launcher(_options(tmp_path, RunMode.LOCKSTEP, LOCKSTEP_DURATION_S), output=output)
    result = launcher.run()
    _assert_all_gone(result.pids)
    assert not result.interrupted
    assert result.returncodes == {name: 0 for name in START_ORDER}, output.getvalue()
    assert result.escalations == {}
    report = verify_bag(result.bag)
    assert report.safe
    states = round(LOCKSTEP_DURATION_S * REALTIME_RATE_HZ) + 1     # tick 0 .. the final tick
    for topic in (JOINT_STATES, EE_POSE, JOINT_COMMAND):
        assert report.message_counts[topic] == states, (topic, report.message_counts[topic])
    assert set(path.name for path in result.log_dir.iterdir()) == {
        f'{name}.log' for name in START_ORDER
    }


def test_lockstep_beside_a_cpu_hog_loses_no_message(tmp_path: Path) -> None:
    """
    A slow recorder holds a lockstep loop back instead of losing messages (back-pressure).

    The recorder's queues are cut to 20 messages and a CPU hog competes with it: without the
    recorder's grants the loop runs hundreds of ticks ahead of it and its keep-last queues drop
    the oldest. With them every message of every tick is in the bag, and every node's final
    report says the bag lacks nothing it sent.
    """
    hog = subprocess.Popen([sys.executable, '-c', 'while True: pass'])
    try:
        options = LaunchOptions(
            scenario=SCENARIO_FILE, bag=tmp_path / 'bag', mode=RunMode.LOCKSTEP,
            duration=HOG_DURATION_S, rate_hz=HOG_RATE_HZ,
            node_parameters={RECORDER: {'queue_depth': HOG_RECORDER_QUEUE}})
        output = io.StringIO()
        result = Launcher(options, output=output).run()
    finally:
        hog.kill()
        hog.communicate()
    assert result.returncodes == {name: 0 for name in START_ORDER}, output.getvalue()
    report = verify_bag(result.bag)
    ticks = round(HOG_DURATION_S * HOG_RATE_HZ) + 1
    for topic in PER_TICK_TOPICS:
        assert report.message_counts[topic] == ticks, (topic, report.message_counts[topic])
    completeness = report.completeness
    assert completeness is not None and not completeness.losses, completeness.losses
    assert set(PER_TICK_TOPICS) <= set(completeness.accounted_topics)
    assert not completeness.unaccounted_nodes


def test_realtime_run_records_the_plant_ticks_and_verifies_safe(tmp_path: Path) -> None:
    """Run realtime for a few seconds: >= 95 % of plant ticks recorded, safe."""
    output = io.StringIO()
    launcher = Launcher(_options(tmp_path, RunMode.REALTIME, REALTIME_DURATION_S), output=output)
    result = launcher.run()
    _assert_all_gone(result.pids)
    assert result.returncodes == {name: 0 for name in START_ORDER}, output.getvalue()
    assert result.wall_seconds >= REALTIME_DURATION_S
    timing = measure_timing(result.bag, rate_hz=REALTIME_RATE_HZ, mode=RunMode.REALTIME)
    share = timing.recorded_share
    assert share is not None, 'the plant published fewer than two /diagnostics reports'
    assert share >= MIN_RECORDED_SHARE, (
        f'{timing.recorded_ticks} of {timing.plant_ticks} plant ticks recorded'
    )
    report = verify_bag(result.bag)
    assert report.safe, report.constraints
    # The plant was stopped first and the recorder drained: the bag ends with the plant's last
    # state, as the launcher's probe received it once the plant had exited (within a period).
    _assert_bag_ends_with_the_last_state(result.bag, result.plant_last_stamp_ns)
    assert result.bag_ends_with_last_state, output.getvalue()
    assert MIN_RECORDED_SHARE * result.plant_states_published <= result.bag_states


def _assert_bag_ends_with_the_last_state(bag: Path, last_state_ns: int | None) -> None:
    assert last_state_ns is not None, "the plant's last state is unknown"
    stamps = recorded_state_stamps(bag)
    period_ns = round(1e9 / REALTIME_RATE_HZ)
    assert last_state_ns - period_ns <= int(stamps.max()) <= last_state_ns, (
        f'the bag ends {(last_state_ns - int(stamps.max())) / 1e6:.1f} ms before the '
        "plant's last state"
    )


@pytest.mark.parametrize('record_at_publishers', [True, False])
def test_in_process_realtime_bag_ends_with_the_plant_s_last_tick(
    tmp_path: Path, record_at_publishers: bool,
) -> None:
    """The in-process realtime graph (esd sim): the bag holds every state, the plant's last too."""
    from esd_ros.ros.graph import GraphOptions, InProcessGraph

    options = GraphOptions(scenario=SCENARIO_FILE, bag=tmp_path / 'bag', mode=RunMode.REALTIME,
                           duration=IN_PROCESS_DURATION_S, rate_hz=REALTIME_RATE_HZ,
                           record_at_publishers=record_at_publishers)
    with InProcessGraph(options) as graph:
        result = graph.run()
    stamps = recorded_state_stamps(result.bag)
    assert stamps.size == result.states_published == result.ticks + 1
    assert int(stamps.max()) == result.last_state_stamp_ns
    # The last state is the plant's final tick: its stamps run on the period grid from its
    # first state, over every period integrated or dropped.
    period_ns = round(1e9 / REALTIME_RATE_HZ)
    assert result.last_state_stamp_ns == (
        int(stamps[0]) + (result.ticks + result.dropped_periods) * period_ns)


def test_a_stopped_node_is_continued_to_stop_it(tmp_path: Path) -> None:
    """A node stopped by SIGSTOP (state T) still stops on SIGINT, without SIGTERM or SIGKILL."""
    process = NodeProcess('sleeper', [sys.executable, '-c', 'import time; time.sleep(60)'],
                          tmp_path / 'sleeper.log')
    process.start()
    try:
        process.send(signal.SIGSTOP)
        deadline = time.monotonic() + EXIT_DEADLINE_S
        while not process.stopped and time.monotonic() < deadline:
            process.wait(0.01)
        assert process_state(process.pid) == 'T'
        started = time.monotonic()
        process.stop(interrupt_timeout_s=EXIT_DEADLINE_S, terminate_timeout_s=EXIT_DEADLINE_S)
        assert time.monotonic() - started < EXIT_DEADLINE_S / 2
        assert process.escalation is None
        assert process.poll() is not None and not process_exists(process.pid)
    finally:
        process.send(signal.SIGKILL)
        process.wait(EXIT_DEADLINE_S)


def test_a_node_that_dies_stops_the_launch_naming_it(tmp_path: Path) -> None:
    """Stop everything when a node dies mid-run; name it; the bag is still closed."""
    launcher = Launcher(_options(tmp_path, RunMode.REALTIME, 120.0), output=io.StringIO())

    def kill_controller() -> None:
        if launcher.connected.wait(EXIT_DEADLINE_S):
            launcher.processes[VELOCITY_CONTROLLER].send(signal.SIGKILL)

    killer = threading.Thread(target=kill_controller, daemon=True)
    killer.start()
    started = time.monotonic()
    with pytest.raises(NodeDiedError) as caught:
        launcher.run()
    killer.join(EXIT_DEADLINE_S)
    assert time.monotonic() - started < EXIT_DEADLINE_S
    assert caught.value.node == VELOCITY_CONTROLLER
    assert caught.value.returncode == -signal.SIGKILL
    assert 'velocity_controller' in str(caught.value) and 'SIGKILL' in str(caught.value)
    _assert_all_gone({name: process.pid for name, process in launcher.processes.items()})
    # The recorder was stopped in order: the bag is closed (summary and metadata written).
    assert launcher.processes[RECORDER].poll() == 0
    assert (tmp_path / 'bag' / 'metadata.yaml').is_file()
    contents = BagReader(tmp_path / 'bag').read(lambda info: Keep.NOTHING)
    assert not contents.truncated, contents.truncation
    assert contents.message_counts[SCENARIO] == 1


def test_a_node_that_fails_at_start_shows_its_last_log_lines(tmp_path: Path) -> None:
    """Fail fast, with the dead node's output, when a node exits before the graph connects."""
    failing = [sys.executable, '-c',
               'import sys; print("safety_filter: cannot load the safe set"); sys.exit(7)']
    launcher = Launcher(
        _options(tmp_path, RunMode.REALTIME, 5.0, executables={SAFETY_FILTER: failing}),
        output=io.StringIO(),
    )
    with pytest.raises(NodeDiedError) as caught:
        launcher.run()
    assert caught.value.node == SAFETY_FILTER
    assert caught.value.returncode == 7
    assert 'safety_filter: cannot load the safe set' in caught.value.last_lines
    _assert_all_gone({name: process.pid for name, process in launcher.processes.items()})


def test_ctrl_c_of_esd_launch_stops_every_node_and_closes_the_bag(tmp_path: Path) -> None:
    """Ctrl-C (SIGINT) of `esd launch`: every node stops, the bag is verified, exit 130."""
    bag = tmp_path / 'bag'
    process = subprocess.Popen(
        [sys.executable, '-m', 'esd_ros.cli', 'launch', 'scenario1', '--mode', 'lockstep',
         '--duration', '1000', '--bag', str(bag)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )
    lines: list[str] = []
    pids: dict[str, int] = {}
    try:
        for line in process.stdout:
            lines.append(line)
            if line.startswith('started '):
                name, pid = line.split()[1], line.split('pid ')[1].rstrip(')\n')
                pids[name] = int(pid)
            if line.startswith('graph connected'):
                process.send_signal(signal.SIGINT)
                break
        rest, _ = process.communicate(timeout=EXIT_DEADLINE_S)
        lines.append(rest)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    output = ''.join(lines)
    assert process.returncode == EXIT_INTERRUPTED, output
    assert set(pids) == set(START_ORDER), output
    _assert_all_gone(pids)
    assert 'verdict: INCOMPLETE' in output
    assert (bag / 'metadata.yaml').is_file()
    # A clean stop, in the launcher and in every node's log: no traceback, no FATAL line.
    logs = ''.join(path.read_text() for path in (tmp_path / 'bag-logs').glob('*.log'))
    for text in (output, logs):
        assert not any(word in text for word in ('Traceback', 'FATAL', 'Exception in')), text


def test_bad_input_is_rejected_before_any_process_starts(tmp_path: Path) -> None:
    """Exit 2 for a missing scenario or an existing bag, starting nothing."""
    from esd_ros.cli import main

    assert main(['launch', str(tmp_path / 'missing.yaml'), '--bag', str(tmp_path / 'a')]) == 2
    (tmp_path / 'exists').mkdir()
    assert main(['launch', 'scenario1', '--bag', str(tmp_path / 'exists')]) == 2
    assert not (tmp_path / 'a').exists()
    assert EXIT_SAFE == 0 and EXIT_RUN_FAILED == 3


# --- launch/esd.launch.py (the `launch` package is not installable here: stubs record it) ---


class _Recorded:
    """Stand-in for a launch action or substitution: remembers how it was built."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        self.args = args
        self.kwargs = kwargs


def _stub_modules(share: Path) -> dict[str, types.ModuleType]:
    modules = {}
    for name, members in {
        'launch': ['LaunchDescription'],
        'launch.actions': ['DeclareLaunchArgument', 'EmitEvent', 'RegisterEventHandler'],
        'launch.event_handlers': ['OnProcessExit'],
        'launch.events': ['Shutdown'],
        'launch.events.process': ['ProcessExited'],
        'launch.launch_context': ['LaunchContext'],
        'launch.substitutions': ['LaunchConfiguration', 'PythonExpression'],
        'launch_ros': [],
        'launch_ros.actions': ['Node'],
        'launch_ros.parameter_descriptions': ['ParameterValue'],
        'ament_index_python': [],
    }.items():
        module = types.ModuleType(name)
        for member in members:
            setattr(module, member, type(member, (_Recorded,), {}))
        modules[name] = module
    packages = types.ModuleType('ament_index_python.packages')
    packages.get_package_share_directory = lambda package: str(share)
    modules['ament_index_python.packages'] = packages
    return modules


def test_launch_file_names_existing_executables_and_parameter_files(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Describe the same five nodes as `esd launch`, from files and executables that exist."""
    for name, module in _stub_modules(REPO_ROOT).items():
        monkeypatch.setitem(sys.modules, name, module)
    path = REPO_ROOT / 'launch' / 'esd.launch.py'
    spec = importlib.util.spec_from_file_location('esd_launch_file', path)
    launch_file = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launch_file)
    description = launch_file.generate_launch_description()
    actions = description.args[0]
    nodes = [action for action in actions if type(action).__name__ == 'Node']
    assert [node.kwargs['executable'] for node in nodes] == list(START_ORDER)
    arguments = {action.args[0] for action in actions
                 if type(action).__name__ == 'DeclareLaunchArgument'}
    assert arguments == {'scenario', 'mode', 'rate_hz', 'namespace', 'bag'}
    lockstep = _options(Path('bag'), RunMode.LOCKSTEP, 1.0)
    for node in nodes:
        name = node.kwargs['executable']
        assert node.kwargs['package'] == 'esd_ros' and node.kwargs['name'] == name
        assert find_executable(name).is_file()
        params_file, overrides = node.kwargs['parameters']
        params = parameter_blocks(yaml.safe_load(Path(params_file).read_text()))
        assert name in params, f'{params_file} has no block for {name}'
        # The same parameters as esd launch gives the node (lockstep, no duration override).
        assert set(overrides) == set(node_parameters(name, lockstep)) - {'duration'}
        # Typed: `rate_hz:=250` reaches the node as a double.
        rate = overrides.get('rate_hz')
        assert rate is None or rate.kwargs['value_type'] is float
        assert node.kwargs['remappings'] == [('/clock', 'clock')]
    handlers = [action for action in actions if type(action).__name__ == 'RegisterEventHandler']
    assert len(handlers) == 1 + len(nodes)   # the plant ends the launch; any failure fails it
    # A node that exits non-zero makes the launch raise (ros2 launch then exits 1, not 0).
    failed = types.SimpleNamespace(returncode=2, action=types.SimpleNamespace(name='planner'))
    with pytest.raises(launch_file.NodeFailedError, match='planner exited with status 2'):
        launch_file._fail_on_error(failed, None)
    assert launch_file._fail_on_error(types.SimpleNamespace(returncode=0), None) == []

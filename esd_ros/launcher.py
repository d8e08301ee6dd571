"""
The node graph as one OS process per node (what `esd launch` runs).

Each node executable (``planner``, ``safety_filter``, ...) is started the way ``ros2 run`` would
start it: ``<exe> --ros-args --params-file config/params.yaml -p scenario:=...``. The order is
recorder, planner, safety_filter, velocity_controller, then endoscope_plant last, once a probe
node in this process has seen every publisher and subscription of the others (no sleep: the
probe polls the ROS graph with a deadline); the run starts with the plant's first state. The run
ends when the duration has passed
(realtime), when the plant has run its last tick and exited (lockstep), on Ctrl-C / SIGTERM, or
when a node dies. Then the nodes are stopped in reverse order with SIGINT, SIGTERM and SIGKILL
after timeouts; the recorder last, after every other node has exited and the bag stopped growing,
so nothing it received is lost.

No child outlives the launcher: each runs in its own session (a terminal's Ctrl-C reaches only
the launcher, which stops the children in order), gets SIGTERM from the kernel if the launcher
dies (``PR_SET_PDEATHSIG`` on Linux), and whatever is still alive when :meth:`Launcher.run`
leaves, by any path, is killed and reaped.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
import contextlib
import ctypes
import ctypes.util
from dataclasses import dataclass, field
import math
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import Any, TextIO

import numpy as np

from esd_ros.nodes.common import RunMode
from esd_ros.topics import (
    CLOCK,
    DESIRED_TWIST,
    DIAGNOSTICS,
    EE_TWIST,
    ENDOSCOPE_PLANT,
    JOINT_COMMAND,
    JOINT_STATES,
    PLANNER,
    RECORDED_TOPICS,
    RECORDER,
    SAFE_TWIST,
    SAFETY_FILTER,
    TOPICS,
    VELOCITY_CONTROLLER,
)

# Start order: the recorder first so it hears everything, the plant last because it drives the
# loop (its autostart then waits for its own view of the connected graph).
START_ORDER = (RECORDER, PLANNER, SAFETY_FILTER, VELOCITY_CONTROLLER, ENDOSCOPE_PLANT)
SCENARIO_NODES = (PLANNER, SAFETY_FILTER, ENDOSCOPE_PLANT)   # nodes that load the scenario
ALPHA_NODES = (PLANNER, SAFETY_FILTER)
PROBE_NODE_NAME = 'esd_launch_probe'

POLL_S = 0.05                    # s, how often the launcher looks at the graph and the children
DEFAULT_CONNECT_TIMEOUT_S = 30.0  # s, per phase: five Python processes start slowly when loaded
DEFAULT_STALL_TIMEOUT_S = 15.0   # s of wall time without lockstep progress
DEFAULT_INTERRUPT_TIMEOUT_S = 5.0  # s between SIGINT and SIGTERM
DEFAULT_TERMINATE_TIMEOUT_S = 3.0  # s between SIGTERM and SIGKILL
RECORDER_STOP_TIMEOUT_S = 15.0   # s after SIGINT: the recorder writes the MCAP summary on close
DRAIN_TIMEOUT_S = 10.0           # s, longest wait for the recorder to write its backlog
DRAIN_QUIET_FLUSH_PERIODS = 3    # the bag is drained when it has not grown for this many flushes
DEFAULT_FLUSH_PERIOD_S = 0.25    # s, the recorder's default `flush_period` (config/params.yaml)
# Lockstep starts when the plant has discovered every reader; a reader whose own participant
# matches the plant's writer a moment later still misses tick 0 and the loop waits forever. The
# probe then sends one zero-effort command for tick 0 (what the realtime plant applies before
# its first command). A fallback: it was needed once in the first trials, before the plant's
# autostart counted every subscription.
LOCKSTEP_KICK_AFTER_S = 2.0      # s of wall time at tick 0 before the probe kicks the loop
LOCKSTEP_MAX_KICKS = 3
LOG_TAIL_LINES = 20
NS_PER_S = 1_000_000_000
PR_SET_PDEATHSIG = 1             # linux/prctl.h


class LaunchError(RuntimeError):
    """The multi-process graph could not start, connect or run; the message says which node."""


class NodeDiedError(LaunchError):
    """A node process exited while the graph was running."""

    def __init__(self, node: str, returncode: int, log_path: Path, last_lines: Sequence[str]):
        self.node = node
        self.returncode = returncode
        self.log_path = log_path
        self.last_lines = tuple(last_lines)
        super().__init__(f'node {node} exited with {describe_returncode(returncode)}')


def describe_returncode(returncode: int) -> str:
    """
    Describe a process exit status for people.

    :param returncode: as subprocess reports it (negative: killed by that signal).
    :return: e.g. 'status 2' or 'signal SIGKILL'.
    """
    if returncode < 0:
        try:
            return f'signal {signal.Signals(-returncode).name}'
        except ValueError:
            return f'signal {-returncode}'
    return f'status {returncode}'


@dataclass(frozen=True)
class LaunchOptions:
    scenario: str                      # scenario file path (or bundled name), for every node
    bag: Path                          # output bag directory (must not exist)
    mode: RunMode = RunMode.REALTIME
    duration: float | None = None      # s; None: the scenario's run duration
    alpha: float | None = None         # 1/s; None: the scenario's
    rate_hz: float = 1000.0            # plant rate
    params_file: Path | None = None    # default: the bundled config/params.yaml
    log_dir: Path | None = None        # default: <bag>-logs beside the bag
    log_level: str = 'info'            # rcutils severity of the nodes' logs (to their log files)
    # Extra ``-p name:=value`` per node; and executables replacing the found ones (tests).
    node_parameters: dict[str, dict[str, Any]] = field(default_factory=dict)
    executables: dict[str, Sequence[str]] = field(default_factory=dict)
    connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S
    stall_timeout_s: float = DEFAULT_STALL_TIMEOUT_S
    interrupt_timeout_s: float = DEFAULT_INTERRUPT_TIMEOUT_S
    terminate_timeout_s: float = DEFAULT_TERMINATE_TIMEOUT_S

    @property
    def logs(self) -> Path:
        """:return: the directory of the per-node log files."""
        return self.log_dir if self.log_dir is not None else self.bag.with_name(
            f'{self.bag.name}-logs'
        )


@dataclass(frozen=True)
class LaunchResult:
    bag: Path
    mode: RunMode
    connect_seconds: float             # wall time from the first start to a connected graph
    wall_seconds: float                # wall time from a connected graph to the end of the run
    sim_seconds: float | None          # lockstep: last /clock time seen by the probe
    interrupted: bool                  # Ctrl-C / SIGTERM ended the run
    returncodes: dict[str, int]        # every node's exit status after the stop
    escalations: dict[str, str]        # nodes that needed SIGTERM or SIGKILL to stop
    log_dir: Path
    kicks: int                         # lockstep: zero-effort commands the probe sent at tick 0
    pids: dict[str, int]               # the node processes (all reaped when run() returns)


# --- Finding and running the node executables --------------------------------------------------


def executable_directories() -> list[Path]:
    """
    List where node executables may be, most specific first.

    :return: beside the running interpreter (a venv's bin/), beside the running `esd` script,
        ``<prefix>/lib/esd_ros`` for each AMENT_PREFIX_PATH prefix (colcon), then PATH.
    """
    directories = [Path(sys.executable).parent]
    if sys.argv and sys.argv[0]:
        directories.append(Path(sys.argv[0]).resolve().parent)
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            directories.append(Path(prefix) / 'lib' / 'esd_ros')
    directories.extend(Path(entry) for entry in os.environ.get('PATH', '').split(os.pathsep)
                       if entry)
    unique: list[Path] = []
    for directory in directories:
        if directory not in unique:
            unique.append(directory)
    return unique


def find_executable(name: str) -> Path:
    """
    Find a node executable the way `ros2 run esd_ros <name>` would run it.

    :param name: e.g. 'planner'.
    :return: its path.
    :raises LaunchError: naming the places searched.
    """
    directories = executable_directories()
    for directory in directories:
        found = shutil.which(name, path=str(directory))
        if found:
            return Path(found)
    raise LaunchError(
        f'node executable {name!r} not found; looked in: '
        f'{", ".join(str(d) for d in directories)} (is esd_ros installed in this environment?)'
    )


def _parameter_text(value: Any) -> str:
    """Format a value for ``-p name:=value`` (YAML: floats keep a dot, bools are lowercase)."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_parameter_text(item) for item in value) + ']'
    return str(value)


def node_parameters(name: str, options: LaunchOptions) -> dict[str, Any]:
    """
    Choose the command-line parameters of one node (on top of the parameter file).

    :param name: a contract node.
    :param options: the launch.
    :return: parameter name -> value.
    """
    lockstep = options.mode is RunMode.LOCKSTEP
    parameters: dict[str, Any] = {}
    if name != ENDOSCOPE_PLANT:
        # Lockstep: the plant publishes /clock and everyone else lives on it.
        parameters['use_sim_time'] = lockstep
    if name in SCENARIO_NODES:
        parameters['scenario'] = options.scenario
    if name in ALPHA_NODES and options.alpha is not None:
        parameters['alpha'] = float(options.alpha)
    if name == PLANNER and options.duration is not None:
        parameters['duration'] = float(options.duration)
    if name != RECORDER:
        # Every node loops in the launch's mode at its rate (realtime: phased timers).
        parameters['mode'] = options.mode.value
        parameters['rate_hz'] = float(options.rate_hz)
    if name == ENDOSCOPE_PLANT:
        # The first tick waits until the recorder listens too: the bag holds the whole run.
        parameters['wait_for_recorder'] = True
        # Lockstep: the plant stops itself after the run; realtime: the launcher's clock does.
        if lockstep and options.duration is not None:
            parameters['duration'] = float(options.duration)
    if name == RECORDER:
        parameters['bag'] = str(options.bag)
    parameters.update(options.node_parameters.get(name, {}))
    return parameters


def node_command(name: str, options: LaunchOptions) -> list[str]:
    """
    Build the command line of one node process.

    :param name: a contract node.
    :param options: the launch.
    :return: argv: executable, ``--ros-args``, the parameter file and ``-p`` overrides.
    :raises LaunchError: when the executable is not found.
    """
    from esd_ros.resources import parameters_file

    if name in options.executables:
        program = [str(part) for part in options.executables[name]]
    else:
        program = [str(find_executable(name))]
    params_file = options.params_file if options.params_file is not None else parameters_file()
    command = [*program, '--ros-args', '--params-file', str(params_file),
               '--log-level', options.log_level]
    for key, value in node_parameters(name, options).items():
        command += ['-p', f'{key}:={_parameter_text(value)}']
    return command


def _child_setup() -> None:  # pragma: no cover - runs in the child between fork and exec
    # Default dispositions: a shell's background job inherits SIGINT ignored, and the orderly
    # stop sends SIGINT first.
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if _LIBC is not None:
        # If the launcher dies without stopping us (SIGKILL), the kernel sends SIGTERM: rclpy
        # shuts the node down and the recorder still closes its bag.
        _LIBC.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)


def _load_libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith('linux'):
        return None
    name = ctypes.util.find_library('c')
    try:
        return ctypes.CDLL(name or 'libc.so.6', use_errno=True)
    except OSError:
        return None


# Loaded before any fork: the child must not load libraries between fork and exec.
_LIBC = _load_libc()


class NodeProcess:
    """One node executable running in its own session, its output in a log file."""

    def __init__(self, name: str, command: Sequence[str], log_path: Path) -> None:
        """
        Describe a node process (nothing runs until :meth:`start`).

        :param name: the node.
        :param command: its argv.
        :param log_path: file receiving its stdout and stderr.
        """
        self.name = name
        self.command = list(command)
        self.log_path = log_path
        self.popen: subprocess.Popen | None = None
        self.escalation: str | None = None   # 'SIGTERM' or 'SIGKILL' when SIGINT was not enough

    def start(self) -> None:
        """
        Start the process.

        :raises LaunchError: when it cannot be executed.
        """
        environment = dict(os.environ)
        # Log lines must reach the file at once: they are what is shown when the node dies.
        environment['PYTHONUNBUFFERED'] = '1'
        environment.setdefault('RCUTILS_COLORIZED_OUTPUT', '0')
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with self.log_path.open('wb') as log:
            try:
                self.popen = subprocess.Popen(
                    self.command,
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    env=environment,
                    start_new_session=True,
                    preexec_fn=_child_setup,
                )
            except OSError as err:
                raise LaunchError(
                    f'node {self.name}: cannot run {self.command[0]}: {err}'
                ) from err

    @property
    def pid(self) -> int | None:
        """:return: the process id, once started."""
        return None if self.popen is None else self.popen.pid

    def poll(self) -> int | None:
        """:return: the exit status if it has exited (reaping it), else None."""
        return None if self.popen is None else self.popen.poll()

    @property
    def running(self) -> bool:
        """:return: whether it was started and has not exited."""
        return self.popen is not None and self.popen.poll() is None

    def wait(self, timeout: float) -> int | None:
        """
        Wait for the process to exit.

        :param timeout: at most this long (s).
        :return: its exit status, or None if it is still running.
        """
        if self.popen is None:
            return None
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def send(self, signum: int) -> None:
        """
        Send a signal to the node's process group (the node and anything it started).

        :param signum: the signal.
        """
        if self.popen is None or self.popen.returncode is not None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.popen.pid, signum)

    def stop(self, interrupt_timeout_s: float, terminate_timeout_s: float) -> int | None:
        """
        Stop the process: SIGINT, then SIGTERM, then SIGKILL, each after a timeout.

        :param interrupt_timeout_s: wait after SIGINT (s).
        :param terminate_timeout_s: wait after SIGTERM (s).
        :return: its exit status (None if it was never started).
        """
        if self.popen is None:
            return None
        steps = (
            (signal.SIGINT, interrupt_timeout_s),
            (signal.SIGTERM, terminate_timeout_s),
            (signal.SIGKILL, None),
        )
        for signum, timeout in steps:
            if self.popen.poll() is not None:
                break
            if signum is not signal.SIGINT:
                self.escalation = signum.name
            self.send(signum)
            if timeout is None:
                self.popen.wait()
            else:
                self.wait(timeout)
        # Anything the node started in its group goes with it.
        self.send(signal.SIGKILL)
        return self.popen.returncode

    def tail(self, lines: int = LOG_TAIL_LINES) -> list[str]:
        """
        Read the last lines of the node's log.

        :param lines: how many.
        :return: the lines, without line ends.
        """
        try:
            text = self.log_path.read_bytes().decode('utf-8', errors='replace')
        except OSError:
            return []
        return text.splitlines()[-lines:]


def process_exists(pid: int) -> bool:
    """
    Tell whether a process id is in use by a live (not zombie) process.

    :param pid: the process id.
    :return: False when no such process exists or it has exited (a zombie).
    """
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return True
    # Field 3, after the parenthesised command name (which may contain spaces).
    return stat.rsplit(')', 1)[-1].split()[0] != 'Z'


# --- What a connected graph looks like ---------------------------------------------------------


def expected_endpoints(
    started: Collection[str], mode: RunMode
) -> dict[str, tuple[frozenset[str], frozenset[str]]]:
    """
    List the publishers and subscriptions the started nodes create, per topic.

    :param started: the contract nodes running.
    :param mode: lockstep adds every sim-time node's /clock subscription.
    :return: topic -> (publishing nodes, subscribing nodes), only topics with any of them.
    """
    started = set(started)
    recorded = {spec.name for spec in RECORDED_TOPICS} if RECORDER in started else set()
    expected: dict[str, tuple[frozenset[str], frozenset[str]]] = {}
    for name, spec in TOPICS.items():
        publishers = {spec.publisher} & started
        subscribers = set(spec.subscribers) & started
        if name in recorded:
            subscribers.add(RECORDER)
        if name == CLOCK and mode is RunMode.LOCKSTEP:
            subscribers |= started - {ENDOSCOPE_PLANT}
        if publishers or subscribers:
            expected[name] = (frozenset(publishers), frozenset(subscribers))
    diagnostics_publishers = started - {RECORDER}
    diagnostics_subscribers = {RECORDER} if DIAGNOSTICS in recorded else set()
    if diagnostics_publishers or diagnostics_subscribers:
        expected[DIAGNOSTICS] = (frozenset(diagnostics_publishers),
                                 frozenset(diagnostics_subscribers))
    return expected


class GraphProbe:
    """A node of the launcher (own rclpy context) that watches the graph of the node processes."""

    def __init__(self, mode: RunMode) -> None:
        """
        Create the probe's context and node.

        :param mode: lockstep also follows /clock, to see progress and kick a stuck tick 0.
        """
        from geometry_msgs.msg import TwistStamped
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from rosgraph_msgs.msg import Clock

        self.context = Context()
        # The launcher handles SIGINT/SIGTERM itself, to stop the children in order.
        rclpy.init(args=['--ros-args', '--log-level', 'warn'], context=self.context,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(PROBE_NODE_NAME, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.clock_ns: int | None = None   # last /clock time received (lockstep)
        self.clock_messages = 0
        self.plant_started = False          # a plant state has arrived: the plant is ticking
        self._kick_publisher = None
        # Best effort depth 1, like rclpy's own TimeSource: the probe only needs the latest, and
        # never slows a reliable writer down.
        latest = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                            reliability=ReliabilityPolicy.BEST_EFFORT)
        # /ee_twist: a per-tick plant output with no contract subscriber, so this reader never
        # counts towards what the plant's autostart waits for. Dropped after the first state.
        self._state_subscription = self.node.create_subscription(
            TwistStamped, EE_TWIST, self._on_state, latest
        )
        if mode is RunMode.LOCKSTEP:
            self.node.create_subscription(Clock, CLOCK, self._on_clock, latest)

    def _on_state(self, msg: Any) -> None:
        self.plant_started = True

    def _on_clock(self, msg: Any) -> None:
        self.clock_ns = msg.clock.sec * NS_PER_S + msg.clock.nanosec
        self.clock_messages += 1

    def spin(self, timeout_s: float = POLL_S) -> None:
        """
        Process the probe's callbacks for up to ``timeout_s`` (the launcher's wait primitive).

        :param timeout_s: at most this long (s).
        """
        self.executor.spin_once(timeout_sec=timeout_s)
        if self.plant_started and self._state_subscription is not None:
            # Not inside its own callback: destroyed between spins.
            self.node.destroy_subscription(self._state_subscription)
            self._state_subscription = None

    def missing(
        self, expected: dict[str, tuple[frozenset[str], frozenset[str]]]
    ) -> list[str]:
        """
        Compare the graph with what is expected.

        :param expected: from :func:`expected_endpoints`.
        :return: one line per missing endpoint, e.g. '/ee_pose: no subscription of planner'.
        """
        missing = []
        for topic, (publishers, subscribers) in expected.items():
            seen_publishers = {
                info.node_name for info in self.node.get_publishers_info_by_topic(topic)
            }
            seen_subscribers = {
                info.node_name for info in self.node.get_subscriptions_info_by_topic(topic)
            }
            missing += [f'{topic}: no publisher of {node}'
                        for node in sorted(publishers - seen_publishers)]
            missing += [f'{topic}: no subscription of {node}'
                        for node in sorted(subscribers - seen_subscribers)]
        return missing

    def kick(self) -> bool:
        """
        Send one zero-effort /joint_command (lockstep: restarts a loop stuck at tick 0).

        :return: whether it was sent (False while the plant has not matched the publisher yet).
        """
        from std_msgs.msg import Float64MultiArray

        from esd_ros.messages import labelled_array
        from esd_ros.model.robot import JOINT_NAMES
        from esd_ros.topics import topic_qos

        if self._kick_publisher is None:
            # Created only when needed: its mere existence counts as a /joint_command publisher.
            self._kick_publisher = self.node.create_publisher(
                Float64MultiArray, JOINT_COMMAND, topic_qos(JOINT_COMMAND)
            )
        if self._kick_publisher.get_subscription_count() == 0:
            return False
        self._kick_publisher.publish(labelled_array(JOINT_NAMES))
        return True

    def close(self) -> None:
        """Destroy the node and shut the probe's context down; idempotent."""
        import rclpy

        if self.executor is not None:
            self.executor.remove_node(self.node)
            self.executor.shutdown()
            self.node.destroy_node()
            self.executor = None
        if self.context.ok():
            rclpy.shutdown(context=self.context)


# --- The launcher ------------------------------------------------------------------------------


class Launcher:
    """Start the five node processes, run the graph, stop it in order, leave nothing behind."""

    def __init__(self, options: LaunchOptions, *, output: TextIO | None = None) -> None:
        """
        Prepare a launch (nothing starts until :meth:`run`).

        :param options: what to run.
        :param output: where progress lines go (default: stdout); None-like streams allowed.
        """
        self.options = options
        self.output = output if output is not None else sys.stdout
        self.processes: dict[str, NodeProcess] = {}
        self.probe: GraphProbe | None = None
        self.stop_signal: str | None = None
        self.connected = threading.Event()   # set once the whole graph is connected
        self._stop_requested = False
        self._kicks = 0

    def request_stop(self) -> None:
        """Stop the run at the next poll, in order (what Ctrl-C and SIGTERM do)."""
        self._stop_requested = True

    def _on_signal(self, signum: int, frame: object) -> None:
        # Only a flag: the main loop polls it between short waits.
        self.stop_signal = signal.Signals(signum).name
        self.request_stop()

    def _say(self, text: str) -> None:
        print(text, file=self.output, flush=True)

    def run(self) -> LaunchResult:
        """
        Launch, run and stop the graph.

        :return: what ran; on Ctrl-C/SIGTERM ``interrupted`` is set and the bag is still closed.
        :raises NodeDiedError: when a node exits during the run (the others are stopped first).
        :raises LaunchError: when the graph does not connect or lockstep stalls.
        """
        options = self.options
        previous: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                previous[signum] = signal.signal(signum, self._on_signal)
        interrupted = False
        connect_seconds = wall_seconds = 0.0
        run_start: float | None = None
        try:
            try:
                commands = {name: node_command(name, options) for name in START_ORDER}
                self.probe = GraphProbe(options.mode)
                launch_start = time.monotonic()
                for name in START_ORDER[:-1]:
                    self._start(name, commands[name])
                self._wait_connected(START_ORDER[:-1])
                self._start(ENDOSCOPE_PLANT, commands[ENDOSCOPE_PLANT])
                # A short lockstep run can end before the probe has even seen the plant.
                finished = self._wait_connected(START_ORDER, plant_may_finish=True)
                # The plant's autostart waits for its own view of the graph, which can lag the
                # probe's by seconds: the run starts with its first state.
                finished = finished or self._wait_plant_started()
                run_start = time.monotonic()
                connect_seconds = run_start - launch_start
                self.connected.set()
                self._say(f'graph connected in {connect_seconds:.2f} s: {options.mode.value} '
                          f'at {options.rate_hz:g} Hz' + (' (the plant already finished)'
                                                          if finished else ''))
                if not finished and options.mode is RunMode.LOCKSTEP:
                    self._run_lockstep()
                elif not finished:
                    self._run_realtime(run_start)
            except KeyboardInterrupt:
                interrupted = True
                self._say(f'{self.stop_signal or "interrupt"}: stopping the graph')
            finally:
                if run_start is not None:
                    wall_seconds = time.monotonic() - run_start
                # Every way out (end, Ctrl-C, a dead node, an error) stops the rest in order.
                self._stop_all()
        finally:
            self._kill_all()
            if self.probe is not None:
                self.probe.close()
            for signum, handler in previous.items():
                signal.signal(signum, handler)
        return LaunchResult(
            bag=options.bag,
            mode=options.mode,
            connect_seconds=connect_seconds,
            wall_seconds=wall_seconds,
            sim_seconds=(None if self.probe is None or self.probe.clock_ns is None
                         else self.probe.clock_ns / NS_PER_S),
            interrupted=interrupted,
            returncodes={name: process.poll() for name, process in self.processes.items()},
            escalations={name: process.escalation for name, process in self.processes.items()
                         if process.escalation},
            log_dir=options.logs,
            kicks=self._kicks,
            pids={name: process.pid for name, process in self.processes.items()},
        )

    def _start(self, name: str, command: list[str]) -> None:
        process = NodeProcess(name, command, self.options.logs / f'{name}.log')
        self.processes[name] = process
        process.start()
        self._say(f'started {name} (pid {process.pid})')

    def _check(self, *, plant_may_finish: bool = False) -> bool:
        """
        Raise when a stop was requested or a node died.

        :param plant_may_finish: whether the plant exiting with status 0 ends the run.
        :return: True when the plant has finished (exited 0) and that is allowed.
        """
        if self._stop_requested:
            raise KeyboardInterrupt
        finished = False
        for name, process in self.processes.items():
            returncode = process.poll()
            if returncode is None:
                continue
            if name == ENDOSCOPE_PLANT and returncode == 0 and plant_may_finish:
                finished = True
                continue
            raise NodeDiedError(name, returncode, process.log_path, process.tail())
        return finished

    def _wait_connected(self, started: Sequence[str], *, plant_may_finish: bool = False) -> bool:
        """
        Poll the graph until every endpoint of the started nodes is there.

        :param started: the nodes running.
        :param plant_may_finish: whether the plant exiting with status 0 ends the wait.
        :return: True when the plant finished meanwhile.
        :raises LaunchError: after the connect timeout, naming what is missing.
        """
        expected = expected_endpoints(started, self.options.mode)
        deadline = time.monotonic() + self.options.connect_timeout_s
        while True:
            if self._check(plant_may_finish=plant_may_finish):
                return True
            missing = self.probe.missing(expected)
            if not missing:
                return False
            if time.monotonic() > deadline:
                raise LaunchError(
                    f'graph not connected after {self.options.connect_timeout_s:g} s '
                    f'(started: {", ".join(started)}); missing: {"; ".join(missing)}'
                )
            self.probe.spin()

    def _wait_plant_started(self) -> bool:
        """
        Poll until the probe has received a plant state.

        :return: True when the plant finished meanwhile (a short lockstep run).
        :raises LaunchError: after the connect timeout, with the plant's last log lines.
        """
        deadline = time.monotonic() + self.options.connect_timeout_s
        while not self.probe.plant_started:
            if self._check(plant_may_finish=True):
                return True
            if time.monotonic() > deadline:
                tail = ' | '.join(self.processes[ENDOSCOPE_PLANT].tail(3))
                raise LaunchError(
                    f'endoscope_plant published no state within {self.options.connect_timeout_s:g}'
                    f' s of a connected graph; its last log lines: {tail}'
                )
            self.probe.spin()
        return False

    def _run_realtime(self, run_start: float) -> None:
        from esd_ros.model.planner import CutPlanner
        from esd_ros.model.scenario import load_scenario

        duration = self.options.duration
        if duration is None:
            duration = CutPlanner(load_scenario(self.options.scenario)).duration
        end = run_start + duration
        while time.monotonic() < end:
            if self._check(plant_may_finish=True):
                return
            self.probe.spin(min(POLL_S, max(0.0, end - time.monotonic())))

    def _run_lockstep(self) -> None:
        probe = self.probe
        last_clock, last_progress = probe.clock_ns, time.monotonic()
        while not self._check(plant_may_finish=True):
            probe.spin()
            now = time.monotonic()
            if probe.clock_ns != last_clock:
                last_clock, last_progress = probe.clock_ns, now
                continue
            started = probe.clock_ns is not None and probe.clock_ns > 0
            stuck = now - last_progress
            if (not started and self._kicks < LOCKSTEP_MAX_KICKS
                    and stuck > LOCKSTEP_KICK_AFTER_S * (self._kicks + 1)):
                if probe.kick():
                    self._kicks += 1
                    self._say('lockstep: no progress at tick 0; sent a zero-effort '
                              '/joint_command to start the loop')
            if stuck > self.options.stall_timeout_s:
                at = 'tick 0' if last_clock is None else f't = {last_clock / NS_PER_S:.3f} s'
                raise LaunchError(f'lockstep stalled at {at}: no /clock progress for '
                                  f'{self.options.stall_timeout_s:g} s')

    def _stop_all(self) -> None:
        """Stop every node in reverse start order; the recorder last, once its bag is drained."""
        options = self.options
        for name in reversed(START_ORDER):
            process = self.processes.get(name)
            if process is None or name == RECORDER:
                continue
            process.stop(options.interrupt_timeout_s, options.terminate_timeout_s)
        recorder = self.processes.get(RECORDER)
        if recorder is not None and recorder.running:
            self._drain(recorder)
            recorder.stop(RECORDER_STOP_TIMEOUT_S, options.terminate_timeout_s)

    def _bag_bytes(self) -> int:
        try:
            return sum(path.stat().st_size for path in self.options.bag.glob('*.mcap'))
        except OSError:
            return -1

    def _drain(self, recorder: NodeProcess) -> None:
        """Wait until the bag stops growing: the recorder has written what it received."""
        flush_period = node_parameters(RECORDER, self.options).get('flush_period')
        if flush_period is None:
            flush_period = _recorder_flush_period(self.options)
        quiet = DRAIN_QUIET_FLUSH_PERIODS * float(flush_period)
        start = time.monotonic()
        size, since = self._bag_bytes(), start
        while recorder.running and time.monotonic() - start < DRAIN_TIMEOUT_S:
            if recorder.wait(POLL_S) is not None:
                return
            now = time.monotonic()
            current = self._bag_bytes()
            if current != size:
                size, since = current, now
            elif now - since >= quiet:
                return
        if recorder.running:
            self._say(f'warning: the bag was still growing after {DRAIN_TIMEOUT_S:g} s; '
                      'stopping the recorder anyway')

    def _kill_all(self) -> None:
        """Leave nothing behind: SIGKILL and reap whatever is still running."""
        for process in self.processes.values():
            if process.running:
                process.escalation = 'SIGKILL'
                process.send(signal.SIGKILL)
                process.wait(self.options.terminate_timeout_s)
            process.send(signal.SIGKILL)   # the node's group, should it have started anything


def _recorder_flush_period(options: LaunchOptions) -> float:
    """Read the recorder's flush_period from the parameter file (its default if absent)."""
    import yaml

    from esd_ros.resources import parameters_file

    path = options.params_file if options.params_file is not None else parameters_file()
    try:
        parameters = yaml.safe_load(Path(path).read_text(encoding='utf-8')) or {}
        value = parameters[RECORDER]['ros__parameters']['flush_period']
        return float(value)
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
        return DEFAULT_FLUSH_PERIOD_S


# --- Timing measured from the bag --------------------------------------------------------------

# Per node: the per-tick topic that shows it ran (the controller's command carries no stamp).
NODE_OUTPUT_TOPICS = {
    ENDOSCOPE_PLANT: JOINT_STATES,
    PLANNER: DESIRED_TWIST,
    SAFETY_FILTER: SAFE_TWIST,
    VELOCITY_CONTROLLER: JOINT_COMMAND,
}
STAMPED_OUTPUTS = (JOINT_STATES, DESIRED_TWIST, SAFE_TWIST)
# /diagnostics keys that describe a node's loop timing, shown as the node reported them.
DIAGNOSTIC_TIMING_KEYS = (
    'achieved_rate_hz', 'ticks', 'late_ticks', 'late_share', 'missed_periods',
    'max_lateness_us', 'dropped_periods',
)


@dataclass(frozen=True)
class NodeTiming:
    node: str
    topic: str                       # the per-tick output counted in the bag
    messages: int                    # recorded
    bag_rate_hz: float | None        # messages per second of the plant's recorded span
    per_tick: float | None           # messages per recorded plant state
    achieved_rate_hz: float | None   # loop ticks per second between its first and last report
    late_share: float | None         # the node's own measure (/diagnostics, whole run)
    latency_p50_ms: float | None     # header stamp -> recorder receipt (realtime, stamped)
    latency_p99_ms: float | None
    diagnostics: dict[str, str]      # timing keys of the node's last /diagnostics report


@dataclass(frozen=True)
class TimingReport:
    mode: RunMode
    rate_hz: float                   # nominal rate
    span_s: float                    # first to last recorded plant stamp
    plant_ticks: int | None          # ticks the plant made between its first and last report
    recorded_ticks: int | None       # /joint_states recorded in the same window
    nodes: tuple[NodeTiming, ...]

    @property
    def recorded_share(self) -> float | None:
        """:return: share of the plant's ticks (per its diagnostics) found in the bag."""
        if not self.plant_ticks or self.recorded_ticks is None:
            return None
        return self.recorded_ticks / self.plant_ticks

    def node(self, name: str) -> NodeTiming:
        """
        Return one node's row.

        :param name: the node.
        :return: its timing.
        """
        return next(row for row in self.nodes if row.node == name)


def _diagnostics_by_node(contents: Any) -> dict[str, list[tuple[int, dict[str, str]]]]:
    """Return (stamp ns, key/values) of every /diagnostics status, per node name."""
    records = contents.topics.get(DIAGNOSTICS)
    reports: dict[str, list[tuple[int, dict[str, str]]]] = {}
    if records is None:
        return reports
    for data in records.data:
        message = contents.deserialize(DIAGNOSTICS, data)
        stamp = int(message.header.stamp.sec) * NS_PER_S + int(message.header.stamp.nanosec)
        for status in message.status:
            node = str(status.name).rsplit('/', 1)[-1]
            values = {str(pair.key): str(pair.value) for pair in status.values}
            reports.setdefault(node, []).append((stamp, values))
    return reports


def _number(values: dict[str, str], key: str) -> float | None:
    try:
        value = float(values[key])
    except (KeyError, ValueError):
        return None
    return value if math.isfinite(value) else None


def measure_timing(bag: Path | str, *, rate_hz: float, mode: RunMode) -> TimingReport:
    """
    Measure rates, late ticks, recorded share and latencies of a run from its bag.

    Achieved rate and late share are what each node reported on /diagnostics (its own clock);
    counts, the recorded share of plant ticks and latencies are computed from the bag.

    :param bag: the bag directory.
    :param rate_hz: the nominal rate.
    :param mode: how it ran (lockstep stamps are simulated time: no latency is computed).
    :return: the report.
    :raises BagReadError: when the bag cannot be read.
    """
    from esd_ros.bag_reader import BagReader, Keep, leading_stamps_ns

    contents = BagReader(bag).read(
        lambda info: Keep.DATA if info.name == DIAGNOSTICS
        else Keep.HEAD if info.name in STAMPED_OUTPUTS else Keep.NOTHING
    )
    diagnostics = _diagnostics_by_node(contents)
    stamps: dict[str, np.ndarray] = {}
    for topic in STAMPED_OUTPUTS:
        records = contents.topics.get(topic)
        stamps[topic] = (leading_stamps_ns(records.data, topic=topic) if records is not None
                         else np.zeros(0, dtype=np.int64))
    plant_stamps = stamps[JOINT_STATES]
    plant_count = int(plant_stamps.size)
    span_s = (float(plant_stamps.max() - plant_stamps.min()) / NS_PER_S if plant_count > 1
              else 0.0)

    # The plant's reports carry its tick counter and the stamp of a tick: the states it made
    # between two reports are exactly the difference, whatever was lost before or after.
    plant_ticks = recorded_ticks = None
    reports = [(stamp, _number(values, 'tick'))
               for stamp, values in diagnostics.get(ENDOSCOPE_PLANT, [])]
    reports = [(stamp, int(tick)) for stamp, tick in reports if tick is not None]
    if len(reports) >= 2:
        (first_stamp, first_tick), (last_stamp, last_tick) = reports[0], reports[-1]
        plant_ticks = last_tick - first_tick
        window = (plant_stamps > first_stamp) & (plant_stamps <= last_stamp)
        recorded_ticks = int(np.unique(plant_stamps[window]).size)

    rows = []
    for node, topic in NODE_OUTPUT_TOPICS.items():
        records = contents.topics.get(topic)
        # Realtime nodes tick from their own start: count what falls in the plant's span (by
        # header stamp, or record time for the unstamped command).
        times = stamps.get(topic, records.log_times_ns if records is not None else None)
        in_span = np.zeros(0, dtype=bool)
        if times is not None and plant_count:
            in_span = (times >= plant_stamps.min()) & (times <= plant_stamps.max())
        count = int(in_span.sum())
        p50 = p99 = None
        if topic in stamps and count and mode is RunMode.REALTIME:
            # Realtime stamps and record times are both this machine's system clock.
            latency = (records.log_times_ns[in_span] - stamps[topic][in_span]) / 1e6
            p50, p99 = (float(value) for value in np.percentile(latency, [50, 99]))
        node_reports = diagnostics.get(node, [])
        last = node_reports[-1][1] if node_reports else {}
        achieved = _number(last, 'achieved_rate_hz')
        counted = [(stamp, _number(values, 'ticks')) for stamp, values in node_reports]
        counted = [(stamp, ticks) for stamp, ticks in counted if ticks is not None]
        if len(counted) >= 2 and counted[-1][0] > counted[0][0]:
            # Over the whole run rather than the last report's window.
            (first_stamp, first_ticks), (last_stamp, last_ticks) = counted[0], counted[-1]
            achieved = (last_ticks - first_ticks) / ((last_stamp - first_stamp) / NS_PER_S)
        rows.append(NodeTiming(
            node=node,
            topic=topic,
            messages=count,
            bag_rate_hz=count / span_s if span_s > 0 else None,
            per_tick=count / plant_count if plant_count else None,
            achieved_rate_hz=achieved,
            late_share=_number(last, 'late_share'),
            latency_p50_ms=p50,
            latency_p99_ms=p99,
            diagnostics={key: last[key] for key in DIAGNOSTIC_TIMING_KEYS if key in last},
        ))
    return TimingReport(
        mode=mode,
        rate_hz=rate_hz,
        span_s=span_s,
        plant_ticks=plant_ticks,
        recorded_ticks=recorded_ticks,
        nodes=tuple(rows),
    )


def _fmt(value: float | None, spec: str, scale: float = 1.0) -> str:
    return '-' if value is None or not math.isfinite(value) else format(value * scale, spec)


def format_timing(report: TimingReport) -> str:
    """
    Format a timing report as a table, saying where each number comes from.

    :param report: from :func:`measure_timing`.
    :return: the table.
    """
    clock = 'sim time' if report.mode is RunMode.LOCKSTEP else 'wall clock'
    lines = [
        f'timing ({report.mode.value}, nominal {report.rate_hz:g} Hz, plant states span '
        f'{report.span_s:.3f} s of {clock}):',
        f'{"node":<21}{"output":<16}{"msgs":>7}{"per tick":>9}{"bag Hz":>9}'
        f'{"rate Hz":>9}{"late %":>8}{"lat p50":>9}{"p99 ms":>8}',
    ]
    for row in report.nodes:
        lines.append(
            f'{row.node:<21}{row.topic:<16}{row.messages:>7}{_fmt(row.per_tick, ".3f"):>9}'
            f'{_fmt(row.bag_rate_hz, ".1f"):>9}{_fmt(row.achieved_rate_hz, ".1f"):>9}'
            f'{_fmt(row.late_share, ".2f", 100.0):>8}{_fmt(row.latency_p50_ms, ".2f"):>9}'
            f'{_fmt(row.latency_p99_ms, ".2f"):>8}'
        )
    lines.append('msgs, per tick (per recorded plant state), bag Hz and latency (header stamp to '
                 'recorder receipt) from the bag; rate Hz (loop ticks between its first and last '
                 "report) and late % from each node's /diagnostics")
    share = report.recorded_share
    if share is not None:
        lines.append(f'plant ticks recorded: {report.recorded_ticks}/{report.plant_ticks} '
                     f'({share * 100:.2f} %) between its first and last /diagnostics report')
    return '\n'.join(lines)


__all__ = [
    'START_ORDER',
    'GraphProbe',
    'LaunchError',
    'LaunchOptions',
    'LaunchResult',
    'Launcher',
    'NodeDiedError',
    'NodeProcess',
    'NodeTiming',
    'TimingReport',
    'expected_endpoints',
    'find_executable',
    'format_timing',
    'measure_timing',
    'node_command',
    'node_parameters',
    'process_exists',
]

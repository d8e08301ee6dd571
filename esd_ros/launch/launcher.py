"""
The node graph as one OS process per node (what `esd launch` runs).

Each node executable (``planner``, ``safety_filter``, ...) is started the way ``ros2 run`` would
start it: ``<exe> --ros-args --params-file config/params.yaml -p scenario:=...``, with
``-r __ns:=NS`` for ``--namespace``. The order is recorder, planner, safety_filter,
velocity_controller, then endoscope_plant last, once a probe node in this process has seen every
publisher and subscription of the others (no sleep: the probe polls the ROS graph with a
deadline); the run starts with the plant's first state. The run ends when the duration has
passed (realtime), when the plant has run its last tick and exited (lockstep), on Ctrl-C /
SIGTERM, or when a node dies or goes quiet. Then the plant is stopped first and the other
control nodes together, with SIGINT, SIGTERM and SIGKILL after timeouts; the recorder last,
after the drain below, so nothing it received is lost.

While the graph runs, every node's liveness is watched, not only its process: the per-tick output
of each control node (its source timestamp, as the probe takes the newest sample), the growth of
the recorder's bag, and each process's state in /proc (``T``: stopped). A node quiet for longer
than the liveness timeout stops the graph like a dead one (:class:`NodeQuietError`). Faults can be
injected on purpose (``--fault NODE:stop@T+D``, ``NODE:kill@T``), for safety reviews.

At the stop the plant goes first; the probe then holds the plant's last state (its stamp, and
its writer's sequence number, which counts every state published) and the recorder is drained
until its bag holds that state, with a deadline, before it is stopped.

No child outlives the launcher: each runs in its own session (a terminal's Ctrl-C reaches only
the launcher, which stops the children in order), gets SIGTERM from the kernel if the launcher
dies (``PR_SET_PDEATHSIG`` on Linux), and whatever is still alive when :meth:`Launcher.run`
leaves, by any path, is killed and reaped.
"""

from __future__ import annotations

import collections
from collections.abc import Collection, Mapping, Sequence
import contextlib
import ctypes
import ctypes.util
from dataclasses import dataclass, field
import enum
import math
import os
from pathlib import Path
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np

from esd_ros.contract.errors import EsdError
from esd_ros.contract.modes import ReferenceMode, RunMode
from esd_ros.contract.registry import (
    LOOP_CHAIN,
    NODE_NAMES,
    NODES,
    TICK_OUTPUTS,
    Endpoints,
    RunParameter,
    missing_links,
    node_spec,
)
from esd_ros.contract.registry import expected_endpoints as registry_endpoints
from esd_ros.contract.topics import (
    CLOCK,
    CONTRACT_NODES,
    DESIRED_TWIST,
    DIAGNOSTICS,
    EE_POSE,
    EE_TWIST,
    ENDOSCOPE_PLANT,
    JOINT_COMMAND,
    JOINT_STATES,
    PLANNER,
    RECORDER,
    ROOT_NAMESPACE,
    SAFE_TWIST,
    TOPICS,
    VELOCITY_CONTROLLER,
    QosClass,
    node_topic,
    topic_spec,
)
from esd_ros.contract.units import NS_PER_S
from esd_ros.core.defaults import DEFAULT_INPUT_TIMEOUT_S, DEFAULT_LIVENESS_TIMEOUT_S
from esd_ros.ros.discovery import graph_endpoints
from esd_ros.ros.qos import message_class

if TYPE_CHECKING:  # rclpy is imported where a probe is made, not with this module
    from rclpy.publisher import Publisher

# Start order: the recorder first so it hears everything, the plant last because it drives the
# loop (its autostart then waits for its own view of the connected graph).
START_ORDER = NODE_NAMES   # the node registry's order
SCENARIO_NODES = tuple(spec.name for spec in NODES if spec.takes(RunParameter.SCENARIO))
ALPHA_NODES = tuple(spec.name for spec in NODES if spec.takes(RunParameter.ALPHA))
REFERENCE_NODES = tuple(spec.name for spec in NODES if spec.takes(RunParameter.REFERENCE))
PROBE_NODE_NAME = 'esd_launch_probe'

POLL_S = 0.05                    # s, how often the launcher looks at the graph and the children
# A start-up (first process start to the plant's first state) longer than this is broken down.
SLOW_STARTUP_S = 3.0
# s: a first plant state the probe saw this much later is said (the run is dated from it anyway)
LATE_FIRST_STATE_S = 0.1
RUN_POLL_S = 0.025               # s, how often it looks at the running graph (liveness, faults)
# The node processes in /proc (state, scheduler times) and the bag's size: every this many polls.
PROCESS_CHECK_POLLS = 2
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
PR_SET_PDEATHSIG = 1             # linux/prctl.h

# Liveness. A node whose output is older than the input timeout (0.05 s, core/defaults.py)
# already puts the nodes downstream on their fail-safe output (the brake), so short stalls are
# absorbed there; the launcher steps in when a node is plainly not running any more. 0.25 s is 250
# periods of the 1 kHz plant and 5 input timeouts: twice the longest gap of a healthy run on an
# otherwise idle 2-core machine (~0.12 s, a stalled plant catching up), and short enough that the
# plant is stopped within ~0.3 s of a node hanging (at 2 mm/s, 0.6 mm of travel if nothing
# braked). On a loaded machine a node's main thread can wait 0.3-0.6 s for a CPU: that time is
# not held against it (MAX_STARVED_S below).
LIVENESS_MIN_PERIODS = 5         # the timeout is at least this many periods of the loop rate
# The recorder publishes nothing: it is alive while its bag grows (a flush at least every
# flush_period while messages arrive) and its process is not stopped.
RECORDER_QUIET_FLUSH_PERIODS = 4
# A watched output is judged from its first sample; before that (the probe's reader matching the
# node's writer, ~10-100 ms here) for at most this long.
WATCH_ARM_TIMEOUT_S = 2.0
# The probe's own poll came this much later than asked (the launcher was starved): the outputs'
# newest samples may not have reached its readers yet, so this poll judges nothing.
PROBE_LAG_FRACTION = 0.5         # of the liveness timeout
# After the plant exited: its last state has reached the probe when no new one came for this long.
WITNESS_SETTLE_S = 0.1
STATE_STOPPED = 'T'              # /proc/PID/stat state of a process stopped by a signal
# Per node: the per-tick output the liveness watch follows (the recorder: its bag). The plant's
# /ee_twist is published in the same call as /joint_states and /ee_pose, with the same stamp,
# and no contract node subscribes to it: the probe reads it from the start without counting
# towards any contract subscription, and it is also the witness of the plant's last state.
LIVENESS_TOPICS = {**TICK_OUTPUTS, ENDOSCOPE_PLANT: EE_TWIST}
# Upstream first: the controller sends no command without a fresh plant state, so a quiet plant
# silences it too, and is named before it.
LIVENESS_ORDER = (*LOOP_CHAIN, *(name for name in NODE_NAMES if name not in LOOP_CHAIN))
# Quiet is held against a node only for the time its main thread was not runnable (neither on a
# CPU nor waiting for one, from /proc/PID/schedstat): stopped, blocked, hung. A node that was
# busy or starved by an overloaded machine is not stopped or hung (its downstream watchdogs
# brake meanwhile), up to MAX_STARVED_S of quiet; beyond, it stops the graph anyway. A message
# calls it overloaded when it waited for a CPU for more than STARVED_SHARE of the time.
STARVED_SHARE = 0.5
MAX_STARVED_S = 2.0
# Lockstep: the order in which one tick's outputs appear; the loop waits on the first node whose
# output is older than the one before it.
LOCKSTEP_CHAIN = LOOP_CHAIN


class LaunchError(EsdError, RuntimeError):
    """The multi-process graph could not start, connect or run; the message says which node."""

    result: LaunchResult | None = None   # what ran, when it failed during the run (stopped)
    node: str | None = None   # the node it concerns, when it concerns one


class NodeDiedError(LaunchError):
    """A node process exited while the graph was running."""

    def __init__(self, node: str, returncode: int, log_path: Path, last_lines: Sequence[str]):
        self.node = node
        self.returncode = returncode
        self.log_path = log_path
        self.last_lines = tuple(last_lines)
        super().__init__(f'node {node} exited with {describe_returncode(returncode)}')


class NodeQuietError(LaunchError):
    """A node stopped producing its output (stopped, hung, deadlocked) while the graph ran."""

    def __init__(self, node: str, what: str, quiet_s: float, log_path: Path,
                 last_lines: Sequence[str], *, stopped: bool = False, detail: str = '') -> None:
        """
        Describe a quiet node.

        :param node: the node.
        :param what: what was missing, e.g. 'no /safe_twist' or 'process stopped (state T)'.
        :param quiet_s: for how long (s).
        :param log_path: its log file.
        :param last_lines: the last lines of its log.
        :param stopped: whether its process was stopped (state T) when it was found quiet.
        :param detail: what its process did meanwhile, e.g. 'waited 0.38 s for a CPU'.
        """
        self.node = node
        self.what = what
        self.quiet_s = quiet_s
        self.log_path = log_path
        self.last_lines = tuple(last_lines)
        self.stopped = stopped
        if stopped and 'stopped' not in what:
            detail = 'its process is stopped'
        super().__init__(f'{node} went quiet: {what} for {quiet_s:.2f} s'
                         + (f' ({detail})' if detail else ''))


class FaultAction(enum.Enum):
    STOP = 'stop'    # SIGSTOP at T, SIGCONT after D (or at the stop of the graph)
    KILL = 'kill'    # SIGKILL at T


@dataclass(frozen=True)
class FaultSpec:
    """A fault to inject: ``NODE:stop@T[+D]`` or ``NODE:kill@T``, T s after the plant started."""

    node: str
    action: FaultAction
    at_s: float
    duration_s: float | None = None    # stop only: SIGCONT after this long (None: never)

    def __str__(self) -> str:
        """:return: the spec as written on the command line."""
        text = f'{self.node}:{self.action.value}@{self.at_s:g}'
        return text if self.duration_s is None else f'{text}+{self.duration_s:g}'


def parse_fault(text: str) -> FaultSpec:
    """
    Parse a fault spec.

    :param text: ``NODE:stop@T``, ``NODE:stop@T+D`` or ``NODE:kill@T``, T and D in s.
    :return: the spec.
    :raises ValueError: naming the spec and what is wrong with it.
    """
    form = 'expected NODE:stop@T[+D] or NODE:kill@T'
    node, colon, rest = text.partition(':')
    action_text, at, when = rest.partition('@')
    if not colon or not at:
        raise ValueError(f'fault {text!r}: {form}')
    if node not in CONTRACT_NODES:
        raise ValueError(f'fault {text!r}: unknown node {node!r} '
                         f'(nodes: {", ".join(CONTRACT_NODES)})')
    try:
        action = FaultAction(action_text)
    except ValueError:
        raise ValueError(f'fault {text!r}: unknown action {action_text!r} (stop, kill); '
                         f'{form}') from None
    at_text, plus, duration_text = when.partition('+')
    if plus and action is not FaultAction.STOP:
        raise ValueError(f'fault {text!r}: only a stop has a length (+D)')

    def seconds(value: str, name: str, *, allow_zero: bool) -> float:
        try:
            number = float(value)
        except ValueError:
            raise ValueError(f'fault {text!r}: {name} {value!r} is not a number of seconds') \
                from None
        if not math.isfinite(number) or number < 0.0 or (number == 0.0 and not allow_zero):
            bound = '>= 0' if allow_zero else '> 0'
            raise ValueError(f'fault {text!r}: {name} must be a finite number {bound} s, '
                             f'got {value!r}')
        return number

    return FaultSpec(
        node=node,
        action=action,
        at_s=seconds(at_text, 'T', allow_zero=True),
        duration_s=seconds(duration_text, 'D', allow_zero=False) if plus else None,
    )


@dataclass(frozen=True)
class InjectedFault:
    """A fault as it happened."""

    spec: FaultSpec
    at_s: float                        # s after the run started, when the signal was sent
    resumed_at_s: float | None = None  # stop: when SIGCONT was sent (None: not during the run)
    detected_after_s: float | None = None  # s from the fault to the launcher stopping the graph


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
    reference: ReferenceMode | None = None  # None: the scenario's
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
    # A node quiet for longer than this stops the graph (exit 3); at least LIVENESS_MIN_PERIODS
    # periods of the rate.
    liveness_timeout_s: float = DEFAULT_LIVENESS_TIMEOUT_S
    faults: tuple[FaultSpec, ...] = ()  # injected during the run (safety reviews, tests)
    # The ROS namespace of every node (and so of their topics): two graphs side by side.
    namespace: str = ROOT_NAMESPACE

    @property
    def liveness_timeout(self) -> float:
        """:return: the liveness timeout in effect (s): the option, at least a few periods."""
        return max(self.liveness_timeout_s, LIVENESS_MIN_PERIODS / self.rate_hz)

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
    returncodes: dict[str, int | None]  # every node's exit status after the stop (None: none)
    escalations: dict[str, str]        # nodes that needed SIGTERM or SIGKILL to stop
    log_dir: Path
    kicks: int                         # lockstep: zero-effort commands the probe sent at tick 0
    pids: dict[str, int | None]        # the node processes (all reaped when run() returns)
    faults: tuple[InjectedFault, ...] = ()
    # The longest each node was quiet while the run went on (s, sampled at every poll), and the
    # longest quiet beyond the timeout that was forgiven because the node was starved of CPU.
    longest_quiet_s: dict[str, float] = field(default_factory=dict)
    starved_s: dict[str, float] = field(default_factory=dict)
    # The plant's last state as the probe received it after the plant stopped: its header stamp
    # and its writer's sequence number (every state it published, counted by DDS).
    plant_last_stamp_ns: int | None = None
    plant_states_published: int | None = None
    # What the drain found in the bag before the recorder was stopped.
    bag_last_stamp_ns: int | None = None
    bag_states: int | None = None
    period_ns: int | None = None       # the plant's period: how close the bag's end must be

    @property
    def bag_ends_with_last_state(self) -> bool | None:
        """
        Tell whether the bag ends with the plant's last state, within one period.

        :return: None when either end is unknown.
        """
        if self.plant_last_stamp_ns is None or self.bag_last_stamp_ns is None:
            return None
        return self.bag_last_stamp_ns >= self.plant_last_stamp_ns - (self.period_ns or 0)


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
    if name in REFERENCE_NODES and options.reference is not None:
        parameters['reference'] = options.reference.value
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


def namespace_arguments(namespace: str, mode: RunMode) -> list[str]:
    """
    Give the ``--ros-args`` that put a node, and its topics, in a namespace.

    The topics are relative (esd_ros.contract.topics.node_topic), so ``__ns`` moves them all
    except /clock, which rclpy's time source reads absolute: a namespaced lockstep graph remaps
    it into the namespace, or two lockstep graphs on one domain would share one sim clock.

    :param namespace: an absolute ROS namespace; ``/`` adds nothing.
    :param mode: the run mode (lockstep remaps /clock).
    :return: the arguments, to follow ``--ros-args``.
    """
    if namespace == ROOT_NAMESPACE:
        return []
    arguments = ['-r', f'__ns:={namespace}']
    if mode is RunMode.LOCKSTEP:
        # A relative replacement resolves in the node's namespace: /arm1/clock.
        arguments += ['-r', f'{CLOCK}:={CLOCK.lstrip("/")}']
    return arguments


def node_command(name: str, options: LaunchOptions) -> list[str]:
    """
    Build the command line of one node process.

    :param name: a contract node.
    :param options: the launch.
    :return: argv: executable, ``--ros-args``, the parameter file and ``-p`` overrides.
    :raises LaunchError: when the executable is not found.
    """
    from esd_ros.core.resources import parameters_file

    if name in options.executables:
        program = [str(part) for part in options.executables[name]]
    else:
        program = [str(find_executable(name))]
    params_file = options.params_file if options.params_file is not None else parameters_file()
    command = [*program, '--ros-args', *namespace_arguments(options.namespace, options.mode),
               '--params-file', str(params_file), '--log-level', options.log_level]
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

    @property
    def stopped(self) -> bool:
        """:return: whether it is running but stopped by a signal (SIGSTOP, state T)."""
        return (self.popen is not None and self.popen.returncode is None
                and process_state(self.popen.pid) == STATE_STOPPED)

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
            # A stopped node (SIGSTOP: an injected fault, a debugger) handles the signal only
            # once it continues; to a running one SIGCONT does nothing.
            self.send(signal.SIGCONT)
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


def process_state(pid: int) -> str | None:
    """
    Read a process's state letter from /proc (R running, S sleeping, T stopped, Z zombie, ...).

    :param pid: the process id.
    :return: the letter, or None where /proc has no such process (or no /proc at all).
    """
    try:
        stat = Path(f'/proc/{pid}/stat').read_text()
    except OSError:
        return None
    # Field 3, after the parenthesised command name (which may contain spaces).
    fields = stat.rsplit(')', 1)[-1].split()
    return fields[0] if fields else None


def scheduler_times(pid: int) -> tuple[int, int] | None:
    """
    Read how long a process's main thread has run and waited for a CPU (/proc/PID/schedstat).

    :param pid: the process id.
    :return: (ns on a CPU, ns runnable but waiting on a run queue), or None where unavailable.
    """
    try:
        fields = Path(f'/proc/{pid}/schedstat').read_text().split()
        return int(fields[0]), int(fields[1])
    except (OSError, IndexError, ValueError):
        return None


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
    return process_state(pid) != 'Z'


# --- What a connected graph looks like ---------------------------------------------------------


def expected_endpoints(started: Collection[str], mode: RunMode) -> dict[str, Endpoints]:
    """
    List the publishers and subscriptions the started nodes create, per topic (the registry's).

    :param started: the registry nodes running.
    :param mode: lockstep adds the plant's /clock and every sim-time node's subscription.
    :return: topic -> its expected endpoints, only topics with any of them.
    """
    lockstep = mode is RunMode.LOCKSTEP
    clock_readers = ([name for name in started if node_spec(name).takes(RunParameter.SIM_TIME)]
                     if lockstep else [])
    recorded = None
    if RECORDER in started and not lockstep:
        # A realtime recorder subscribes to measured state once its publisher is there (with
        # the reliability it offers): not before the plant has started.
        recorded = [topic for topic in node_spec(RECORDER).inputs
                    if topic_spec(topic).qos_class is not QosClass.STATE
                    or topic_spec(topic).publisher in started]
    return registry_endpoints(started, recorded=recorded, clock_readers=clock_readers,
                              sim_clock=lockstep)


class OutputWatch:
    """
    The newest sample of one node's per-tick output, taken when the probe polls (no callback).

    The reader is keep-last depth 1 on a node no executor spins: DDS keeps the newest sample and
    the launcher takes it at its own pace, so a 1 kHz output costs the launcher one take per
    poll. The sample's source timestamp says when the node published it, however late the take.
    """

    def __init__(self, node: Any, owner: str, topic: str, *, reliable: bool,
                 stale_after_s: float | None = None) -> None:
        """
        Subscribe.

        :param node: the probe's unspun node.
        :param owner: the node publishing the output.
        :param topic: the output.
        :param reliable: reliable (the plant's last state must arrive) or best effort.
        :param stale_after_s: a stamped output: note samples that arrive older than this
            (receive time - header stamp), as a subscriber's watchdog would judge them.
        """
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

        self.owner = owner
        self.topic = topic
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=1,
            reliability=ReliabilityPolicy.RELIABLE if reliable
            else ReliabilityPolicy.BEST_EFFORT,
        )
        self.subscription = node.create_subscription(
            message_class(TOPICS[topic].type_name), node_topic(topic), lambda msg: None, qos,
            raw=True,
        )
        self.judged_from_ns = time.time_ns()  # quiet time counts from here at the earliest
        self.source_ns: int | None = None     # system time the newest sample was published
        self.sequence: int | None = None      # its writer's sequence number (1 = the first)
        self.data: bytes | None = None        # its serialized bytes
        self.samples = 0                      # samples taken
        self._stale_after_ns = (None if stale_after_s is None
                                else round(stale_after_s * NS_PER_S))
        self.stale_arrival_ns: int | None = None  # system time the newest stale one arrived

    def poll(self) -> bool:
        """
        Take whatever arrived.

        :return: whether a new sample was taken.
        """
        handle = self.subscription.handle
        taken = False
        while True:
            with handle:
                message = handle.take_message(self.subscription.msg_type, True)
            if message is None:
                return taken
            data, info = message
            taken = True
            self.samples += 1
            self.data = data
            source = int(info.get('source_timestamp') or 0)
            # An rmw without source timestamps: the time it was taken (late by at most a poll).
            self.source_ns = source if source > 0 else time.time_ns()
            sequence = info.get('publication_sequence_number')
            self.sequence = int(sequence) if sequence is not None else None
            received = int(info.get('received_timestamp') or 0) or time.time_ns()
            stamp_ns = self.stamp_ns
            if (self._stale_after_ns is not None and stamp_ns is not None
                    and received - stamp_ns > self._stale_after_ns):
                self.stale_arrival_ns = received

    def judge_from(self, start_ns: int) -> None:
        """
        Count quiet time from a moment on (the run's start: the plant's first state is older).

        :param start_ns: system time (ns).
        """
        self.judged_from_ns = max(self.judged_from_ns, start_ns)

    def age_s(self, now_ns: int) -> float:
        """
        Say how long the output has been quiet.

        :param now_ns: now (system time, ns).
        :return: s since the newest sample was published, or since judging began if later.
        """
        since = max(self.source_ns or 0, self.judged_from_ns)
        return max(0.0, (now_ns - since) / NS_PER_S)

    @property
    def stamp_ns(self) -> int | None:
        """:return: the header stamp of the newest sample (a stamped output), if any."""
        return None if self.data is None else cdr_stamp_ns(self.data)


_CDR_STAMPS = {True: struct.Struct('<iI'), False: struct.Struct('>iI')}
CDR_ENCAPSULATION_BYTES = 4


def first_state_stamp_ns(stamp_ns: int | None, sequence: int | None, *,
                         period_ns: int) -> int | None:
    """
    Date a realtime plant's first state from a later one.

    :param stamp_ns: the later state's header stamp (the plant's grid: first + tick periods).
    :param sequence: its writer's sequence number (the first state is 1).
    :param period_ns: the plant's period.
    :return: the first state's stamp (ns), or None when the later state does not say. After
        periods the plant dropped (stalls) this is later than the true first stamp.
    """
    if stamp_ns is None or sequence is None or sequence < 1:
        return None
    return stamp_ns - (sequence - 1) * period_ns


def cdr_stamp_ns(data: bytes) -> int:
    """
    Read the header stamp of a serialized stamped message (its first field).

    :param data: the CDR bytes (encapsulation header first: its bit 0 of byte 1 is little endian).
    :return: the stamp (ns).
    :raises struct.error: when the message is too short.
    """
    sec, nanosec = _CDR_STAMPS[bool(data[1] & 1)].unpack_from(data, CDR_ENCAPSULATION_BYTES)
    return sec * NS_PER_S + nanosec


class GraphProbe:
    """A node of the launcher (own rclpy context) that watches the graph of the node processes."""

    def __init__(self, mode: RunMode, *,
                 input_timeout_s: float = DEFAULT_INPUT_TIMEOUT_S,
                 namespace: str = ROOT_NAMESPACE) -> None:
        """
        Create the probe's context and nodes.

        :param mode: lockstep also follows /clock, to see progress and kick a stuck tick 0.
        :param namespace: the graph's namespace (the probe's nodes join it).
        :param input_timeout_s: velocity_controller's input timeout (s): a plant state older
            than this on arrival gets no command.
        """
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from rosgraph_msgs.msg import Clock

        self.context = Context()
        # The launcher handles SIGINT/SIGTERM itself, to stop the children in order.
        rclpy.init(args=['--ros-args', *namespace_arguments(namespace, mode),
                         '--log-level', 'warn'], context=self.context,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = Node(PROBE_NODE_NAME, context=self.context)
        self.executor: SingleThreadedExecutor | None = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        # The watches' readers live on a node no executor spins: the probe takes their newest
        # samples when it polls, instead of waking for each of thousands per second.
        self.watch_node = Node(f'{PROBE_NODE_NAME}_watch', context=self.context)
        self.clock_ns: int | None = None   # last /clock time received (lockstep)
        self.clock_messages = 0
        self._kick_publisher: Publisher | None = None
        # Best effort depth 1, like rclpy's own TimeSource: the probe only needs the latest, and
        # never slows a reliable writer down.
        latest = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                            reliability=ReliabilityPolicy.BEST_EFFORT)
        # /ee_twist: a per-tick plant output with no contract subscriber. Reliable: after the
        # plant has stopped, this reader holds its very last state. States that arrive older
        # than the input timeout are noted: velocity_controller sends nothing on such a state.
        self.plant_output = OutputWatch(self.watch_node, ENDOSCOPE_PLANT,
                                        LIVENESS_TOPICS[ENDOSCOPE_PLANT], reliable=True,
                                        stale_after_s=input_timeout_s)
        self.outputs: dict[str, OutputWatch] = {ENDOSCOPE_PLANT: self.plant_output}
        if mode is RunMode.LOCKSTEP:
            self.node.create_subscription(Clock, CLOCK, self._on_clock, latest)

    @property
    def plant_started(self) -> bool:
        """:return: whether a plant state has arrived: the plant is ticking."""
        return self.plant_output.samples > 0

    def watch_outputs(self) -> None:
        """
        Follow the control nodes' per-tick outputs too (once the plant runs).

        Created only now: a reader of these topics before the plant's autostart would count
        as one of the subscriptions the plant waits for.
        """
        for owner, topic in LIVENESS_TOPICS.items():
            if owner not in self.outputs:
                self.outputs[owner] = OutputWatch(self.watch_node, owner, topic, reliable=False)
        now_ns = time.time_ns()
        for watch in self.outputs.values():
            watch.judge_from(now_ns)

    def _on_clock(self, msg: Any) -> None:
        self.clock_ns = msg.clock.sec * NS_PER_S + msg.clock.nanosec
        self.clock_messages += 1

    def spin(self, timeout_s: float = POLL_S) -> None:
        """
        Process the probe's callbacks for up to ``timeout_s``, then take the watched outputs.

        :param timeout_s: at most this long (s); the launcher's wait primitive.
        """
        if self.executor is not None:   # None once closed
            self.executor.spin_once(timeout_sec=timeout_s)
        self.poll_outputs()

    def poll_outputs(self) -> None:
        """Take the newest sample of every watched output."""
        for watch in self.outputs.values():
            watch.poll()

    def missing(self, expected: Mapping[str, Endpoints]) -> list[str]:
        """
        Compare the graph with what is expected.

        :param expected: from :func:`expected_endpoints`.
        :return: one line per missing endpoint, e.g. '/ee_pose: no subscription of planner'.
        """
        seen = graph_endpoints(self.node, expected)
        return [str(link) for link in missing_links(expected, seen)]

    def kick(self) -> bool:
        """
        Send one zero-effort /joint_command (lockstep: restarts a loop stuck at tick 0).

        :return: whether it was sent (False while the plant has not matched the publisher yet).
        """
        from std_msgs.msg import Float64MultiArray

        from esd_ros.core.robot import JOINT_NAMES
        from esd_ros.ros.messages import labelled_array
        from esd_ros.ros.qos import topic_qos

        if self._kick_publisher is None:
            # Created only when needed: its mere existence counts as a /joint_command publisher.
            self._kick_publisher = self.node.create_publisher(
                Float64MultiArray, node_topic(JOINT_COMMAND), topic_qos(JOINT_COMMAND)
            )
        if self._kick_publisher.get_subscription_count() == 0:
            return False
        self._kick_publisher.publish(labelled_array(JOINT_NAMES))
        return True

    def drop_kick_publisher(self) -> None:
        """Destroy the kick's publisher: while it exists the plant has two command publishers."""
        if self._kick_publisher is not None:
            self.node.destroy_publisher(self._kick_publisher)
            self._kick_publisher = None

    def close(self) -> None:
        """Destroy the nodes and shut the probe's context down; idempotent."""
        import rclpy

        if self.executor is not None:
            self.executor.remove_node(self.node)
            self.executor.shutdown()
            self.node.destroy_node()
            self.watch_node.destroy_node()
            self.executor = None
        if self.context.ok():
            rclpy.shutdown(context=self.context)


# --- The launcher ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _FaultEvent:
    at_s: float                        # s after the run started
    index: int                         # of the fault in LaunchOptions.faults
    signum: signal.Signals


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
        # When each start-up step came (monotonic s): the report of a slow start-up.
        self.startup: dict[str, float] = {}
        self._seen_nodes: set[str] = set()
        self._stop_requested = False
        self._kicks = 0
        self._run_start: float | None = None          # monotonic s: the plant's first state
        self._schedule: list[_FaultEvent] = []
        self._injected: dict[int, InjectedFault] = {}
        self._stopped_since: dict[str, float] = {}    # node -> monotonic s it was first seen T
        # node -> (monotonic s, ns on a CPU, ns waiting for one) at each recent poll
        self._cpu: dict[str, collections.deque[tuple[float, int, int]]] = {}
        self._longest_quiet: dict[str, float] = {}
        self._starved: dict[str, float] = {}          # node -> longest quiet forgiven as starved
        self._last_poll: float | None = None
        self._polls = 0
        self._bag_size = -1
        self._bag_grew_at = 0.0
        self._plant_last: tuple[int | None, int | None] = (None, None)  # stamp ns, sequence
        self._bag_tail: tuple[int | None, int | None] = (None, None)    # stamp ns, count
        self._period_ns = round(NS_PER_S / options.rate_hz)
        self._flush_period: float | None = None   # s, read once from the parameters


    @property
    def _live_probe(self) -> GraphProbe:
        """:return: the graph probe of the running launch (set by run() before any watch)."""
        if self.probe is None:
            raise LaunchError('the graph probe is not running: the launch has not started')
        return self.probe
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
        :raises NodeDiedError: when a node exits during the run (the others are stopped first);
            its ``result`` says what ran.
        :raises NodeQuietError: when a node goes quiet during the run (stopped the same way).
        :raises LaunchError: when the graph does not connect or lockstep stalls.
        """
        options = self.options
        previous: dict[signal.Signals, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                previous[signum] = signal.signal(signum, self._on_signal)
        interrupted = False
        connect_seconds = wall_seconds = 0.0
        run_start: float | None = None
        failure: LaunchError | None = None
        try:
            try:
                commands = {name: node_command(name, options) for name in START_ORDER}
                controller = node_parameters(VELOCITY_CONTROLLER, options)
                self.probe = GraphProbe(options.mode, input_timeout_s=float(
                    controller.get('input_timeout', DEFAULT_INPUT_TIMEOUT_S)),
                    namespace=options.namespace)
                launch_start = time.monotonic()
                for name in START_ORDER[:-1]:
                    self._start(name, commands[name])
                # The plant last, once the others' endpoints are there: its autostart checks
                # only its own publishers' matches, and started with the others (measured) it
                # began while another node's writers had not yet matched their readers under
                # load (a run whose bag lacked every /reference the planner sent).
                self._wait_connected(START_ORDER[:-1])
                self._start(ENDOSCOPE_PLANT, commands[ENDOSCOPE_PLANT])
                # A short lockstep run can end before the probe has even seen the plant.
                finished = self._wait_connected(START_ORDER, plant_may_finish=True)
                # The plant's autostart waits for its own view of the graph, which can lag the
                # probe's by seconds: the run starts with its first state.
                finished = finished or self._wait_plant_started()
                run_start = time.monotonic()
                if not finished and options.mode is RunMode.REALTIME:
                    run_start = self._realtime_plant_start(run_start)
                connect_seconds = run_start - launch_start
                self.connected.set()
                self._say(f'graph connected in {connect_seconds:.2f} s: {options.mode.value} '
                          f'at {options.rate_hz:g} Hz' + (' (the plant already finished)'
                                                          if finished else ''))
                if connect_seconds > SLOW_STARTUP_S:
                    self._say(self.startup_report(connect_seconds))
                if not finished:
                    self._begin_run(run_start)
                if not finished and options.mode is RunMode.LOCKSTEP:
                    self._run_lockstep()
                elif not finished:
                    self._run_realtime(run_start)
            except KeyboardInterrupt:
                interrupted = True
                self._say(f'{self.stop_signal or "interrupt"}: stopping the graph')
            except LaunchError as err:
                failure = err
                if run_start is not None:
                    self._say(f'{err}: stopping the graph{self._detection(err)}')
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
        plant_stamp, plant_states = self._plant_last
        bag_stamp, bag_states = self._bag_tail
        result = LaunchResult(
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
            faults=tuple(self._injected[index] for index in sorted(self._injected)),
            longest_quiet_s=dict(self._longest_quiet),
            starved_s=dict(self._starved),
            plant_last_stamp_ns=plant_stamp,
            plant_states_published=plant_states,
            bag_last_stamp_ns=bag_stamp,
            bag_states=bag_states,
            period_ns=self._period_ns,
        )
        if failure is not None:
            if run_start is not None:
                failure.result = result   # it failed while running: the bag holds that run
            raise failure
        return result

    def _start(self, name: str, command: list[str]) -> None:
        process = NodeProcess(name, command, self.options.logs / f'{name}.log')
        self.processes[name] = process
        process.start()
        self.startup.setdefault('processes started', time.monotonic())
        self._say(f'started {name} (pid {process.pid})')

    def _note_nodes_seen(self) -> None:
        """Note when each node first shows in the ROS graph (for the start-up report)."""
        if len(self._seen_nodes) == len(self.processes):
            return
        namespace = self.options.namespace
        now = time.monotonic()
        for node_name, node_namespace in self._live_probe.node.get_node_names_and_namespaces():
            if (node_name in self.processes and node_namespace == namespace
                    and node_name not in self._seen_nodes):
                self._seen_nodes.add(node_name)
                self.startup[f'{node_name} in the graph'] = now

    def startup_report(self, connect_seconds: float) -> str:
        """
        Say where the start-up time went: from the first process start, when each step came.

        :param connect_seconds: process start to the plant's first state (s).
        :return: one line.
        """
        began = self.startup.get('processes started')
        if began is None:
            return 'start-up: no process started'
        steps = sorted((when - began, what) for what, when in self.startup.items()
                       if what != 'processes started')
        listed = ', '.join(f'{what} {seconds:.2f} s' for seconds, what in steps)
        return (f'start-up {connect_seconds:.2f} s (from the first process start): {listed}, '
                f"plant's first state {connect_seconds:.2f} s; a node shows in the graph once "
                'its process has imported and built it, then discovery matches the endpoints '
                "and the plant's autostart settles")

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
            self._note_nodes_seen()
            missing = self._live_probe.missing(expected)
            if not missing:
                self.startup.setdefault('graph connected', time.monotonic())
                return False
            if time.monotonic() > deadline:
                raise LaunchError(
                    f'graph not connected after {self.options.connect_timeout_s:g} s '
                    f'(started: {", ".join(started)}); missing: {"; ".join(missing)}'
                )
            self._live_probe.spin()

    def _wait_plant_started(self) -> bool:
        """
        Poll until the probe has received a plant state.

        :return: True when the plant finished meanwhile (a short lockstep run).
        :raises LaunchError: after the connect timeout, with the plant's last log lines.
        """
        deadline = time.monotonic() + self.options.connect_timeout_s
        while not self._live_probe.plant_started:
            if self._check(plant_may_finish=True):
                return True
            self._note_nodes_seen()
            if time.monotonic() > deadline:
                tail = ' | '.join(self.processes[ENDOSCOPE_PLANT].tail(3))
                raise LaunchError(
                    f'endoscope_plant published no state within {self.options.connect_timeout_s:g}'
                    f' s of a connected graph; its last log lines: {tail}'
                )
            self._live_probe.spin()
        return False

    def _realtime_plant_start(self, seen_at: float) -> float:
        """
        Date the realtime plant's first state, which the probe may have seen long after it.

        The probe's reader matches the plant only once its participant discovers the plant's,
        which under load came 1.17 s after the plant began (seen in CI): faults and the run's
        end count from the first state, as the bag and the planner do. A realtime state is
        stamped on the plant's grid (first stamp + tick periods) and its writer's sequence
        number counts from 1, so the first state's stamp follows from any one of them.

        :param seen_at: monotonic time the probe took its first plant state.
        :return: monotonic time of the plant's first state (``seen_at`` if not known).
        """
        watch = self._live_probe.plant_output
        first_stamp_ns = first_state_stamp_ns(watch.stamp_ns, watch.sequence,
                                              period_ns=self._period_ns)
        if first_stamp_ns is None:
            return seen_at
        sequence = watch.sequence
        now = time.monotonic()
        running_s = max(0.0, (time.time_ns() - first_stamp_ns) / NS_PER_S)
        if running_s > LATE_FIRST_STATE_S:
            self._say(f'the launcher first saw the plant at its state {sequence}, '
                      f'{running_s:.3f} s after its first: faults and the end count from the '
                      'first state')
        return min(seen_at, now - running_s)

    # --- The running graph: faults and liveness ------------------------------------------------

    def _begin_run(self, run_start: float) -> None:
        """Start watching the control nodes' outputs and the bag; schedule the faults."""
        self._run_start = run_start
        self._live_probe.watch_outputs()
        # Now, not the run's start: a realtime plant's first state may be older (its dating).
        now = time.monotonic()
        self._bag_size, self._bag_grew_at = self._bag_bytes(), now
        self._last_poll = None
        self._sample_cpu(now)   # what each node did is known from the start
        events = []
        for index, spec in enumerate(self.options.faults):
            if spec.action is FaultAction.KILL:
                events.append(_FaultEvent(spec.at_s, index, signal.SIGKILL))
                continue
            events.append(_FaultEvent(spec.at_s, index, signal.SIGSTOP))
            if spec.duration_s is not None:
                events.append(_FaultEvent(spec.at_s + spec.duration_s, index, signal.SIGCONT))
        self._schedule = sorted(events, key=lambda event: (event.at_s, event.index))

    def _until_next_fault(self, now: float) -> float:
        """:return: s until the next scheduled signal (inf when none is left)."""
        if not self._schedule or self._run_start is None:
            return math.inf
        return max(0.0, self._run_start + self._schedule[0].at_s - now)

    def _inject_due(self, now: float) -> None:
        """Send every scheduled fault signal that is due, saying what was done and when."""
        run_start = self._run_start
        if run_start is None:
            return
        while self._schedule and run_start + self._schedule[0].at_s <= now:
            event = self._schedule.pop(0)
            spec = self.options.faults[event.index]
            process = self.processes[spec.node]
            at_s = time.monotonic() - run_start
            if not process.running:
                self._say(f'fault {spec}: {spec.node} is not running at t = {at_s:.3f} s; '
                          f'{event.signum.name} not sent')
                continue
            process.send(event.signum)
            if event.signum is signal.SIGCONT:
                injected = self._injected[event.index]
                self._injected[event.index] = InjectedFault(
                    spec, injected.at_s, resumed_at_s=at_s)
                self._say(f'fault {spec}: SIGCONT {spec.node} at t = {at_s:.3f} s '
                          f'(stopped {at_s - injected.at_s:.3f} s)')
                continue
            self._injected[event.index] = InjectedFault(spec, at_s)
            length = ('' if spec.action is FaultAction.KILL
                      else ' until the graph stops' if spec.duration_s is None
                      else f' for {spec.duration_s:g} s')
            self._say(f'fault {spec}: {event.signum.name} {spec.node} (pid {process.pid}) at '
                      f't = {at_s:.3f} s after the plant started{length}')

    def _detection(self, err: LaunchError) -> str:
        """
        Note how long after an injected fault of the node it was found (for the output).

        :param err: the failure that stops the graph.
        :return: '' or e.g. ' (0.262 s after the injected SIGSTOP at t = 1.800 s)'.
        """
        node = getattr(err, 'node', None)
        if self._run_start is None or node is None:
            return ''
        matching = [index for index, injected in self._injected.items()
                    if injected.spec.node == node]
        if not matching:
            return ''
        index = max(matching, key=lambda i: self._injected[i].at_s)
        injected = self._injected[index]
        after = time.monotonic() - self._run_start - injected.at_s
        self._injected[index] = InjectedFault(
            injected.spec, injected.at_s, injected.resumed_at_s, detected_after_s=after)
        signum = 'SIGKILL' if injected.spec.action is FaultAction.KILL else 'SIGSTOP'
        return f' ({after:.3f} s after the injected {signum} at t = {injected.at_s:.3f} s)'

    def _flush_period_s(self) -> float:
        """:return: the recorder's flush period (s): its -p override or the parameter file's."""
        if self._flush_period is None:
            flush_period = node_parameters(RECORDER, self.options).get('flush_period')
            if flush_period is None:
                flush_period = _recorder_flush_period(self.options)
            self._flush_period = float(flush_period)
        return self._flush_period

    def _sample_cpu(self, now: float) -> None:
        """Keep the recent scheduler times of every running node (what a quiet one did)."""
        keep = math.ceil((self.options.liveness_timeout + MAX_STARVED_S)
                         / (PROCESS_CHECK_POLLS * RUN_POLL_S))
        for name, process in self.processes.items():
            pid = process.pid
            times = scheduler_times(pid) if process.running and pid is not None else None
            if times is not None:
                history = self._cpu.setdefault(name, collections.deque(maxlen=keep))
                history.append((now, *times))

    def _cpu_window(self, name: str, window_s: float) -> tuple[float, float, float] | None:
        """
        Measure what a node's main thread did over about the last ``window_s``.

        :param name: the node.
        :param window_s: how far back (s).
        :return: (span s actually covered, s on a CPU, s runnable waiting for one), or None.
        """
        history = self._cpu.get(name)
        if not history or len(history) < 2:
            return None
        now, cpu_now, wait_now = history[-1]
        # The last sample at or before the window's start (else the oldest kept).
        then = history[0]
        for sample in history:
            if sample[0] > now - window_s:
                break
            then = sample
        span = now - then[0]
        if span <= 0.0:
            return None
        return span, (cpu_now - then[1]) / NS_PER_S, (wait_now - then[2]) / NS_PER_S

    def _cpu_detail(self, name: str, quiet_s: float) -> str:
        """
        Say what a quiet node's main thread did while it was quiet.

        :param name: the node.
        :param quiet_s: how long it has been quiet (s).
        :return: e.g. 'its main thread ran 0.002 s on a CPU in the last 0.30 s', or ''.
        """
        window = self._cpu_window(name, quiet_s)
        if window is None:
            return ''
        span, ran, waited = window
        if waited > STARVED_SHARE * span:
            return (f'its main thread waited {waited:.2f} s for a CPU and ran {ran:.2f} s in the '
                    f'last {span:.2f} s: the machine is overloaded')
        return f'its main thread ran {ran:.3f} s on a CPU in the last {span:.2f} s'

    def _runnable_s(self, name: str, quiet_s: float) -> float:
        """:return: how long of its quiet time the node's main thread ran or waited for a CPU."""
        window = self._cpu_window(name, quiet_s)
        return 0.0 if window is None else max(0.0, min(window[1] + window[2], quiet_s))

    def _quiet_error(self, name: str, what: str, quiet_s: float, *,
                     stopped: bool) -> NodeQuietError:
        process = self.processes[name]
        return NodeQuietError(name, what, quiet_s, process.log_path, process.tail(),
                              stopped=stopped,
                              detail='' if stopped else self._cpu_detail(name, quiet_s))

    def _watch_liveness(self) -> None:
        """
        Raise for a node that has been quiet for longer than the liveness timeout.

        Realtime: a control node's per-tick output older than the timeout, the recorder's bag
        not grown for RECORDER_QUIET_FLUSH_PERIODS flush periods; both modes: a process stopped
        (state T) for longer than the timeout. A poll that came late (the launcher itself was
        starved) only takes the samples; the next one judges.

        :raises NodeQuietError: naming the node, what it did not produce and for how long.
        """
        options = self.options
        timeout = options.liveness_timeout
        now, now_ns = time.monotonic(), time.time_ns()
        lagging = (self._last_poll is not None
                   and now - self._last_poll > RUN_POLL_S + PROBE_LAG_FRACTION * timeout)
        self._last_poll = now
        realtime = options.mode is RunMode.REALTIME
        self._polls += 1
        if self._polls % PROCESS_CHECK_POLLS == 0 or lagging:
            for name, process in self.processes.items():
                if process.stopped:
                    self._stopped_since.setdefault(name, now)
                else:
                    self._stopped_since.pop(name, None)
            self._sample_cpu(now)
            if realtime:
                size = self._bag_bytes()
                if size != self._bag_size:
                    self._bag_size, self._bag_grew_at = size, now
        if lagging:
            return
        for name in LIVENESS_ORDER:
            if name not in self.processes:
                continue
            stopped_s = now - self._stopped_since[name] if name in self._stopped_since else None
            watch = self._live_probe.outputs.get(name)
            quiet_s = limit = None
            what = ''
            if realtime and watch is not None:
                quiet_s = watch.age_s(now_ns)
                limit = timeout if watch.samples else max(timeout, WATCH_ARM_TIMEOUT_S)
                what = f'no {watch.topic}'
                stale = self._live_probe.plant_output.stale_arrival_ns
                if name == VELOCITY_CONTROLLER and stale is not None:
                    # It sends nothing on a stale plant state (the plant brakes then): quiet
                    # only for as long as the plant's states have been arriving fresh.
                    quiet_s = min(quiet_s, max(0.0, (now_ns - stale) / NS_PER_S))
                    what = f'no {watch.topic} on fresh plant states'
            elif realtime and name == RECORDER:
                quiet_s = now - self._bag_grew_at
                limit = max(timeout, RECORDER_QUIET_FLUSH_PERIODS * self._flush_period_s())
                what = 'its bag has not grown'
            longest = max(quiet_s or 0.0, stopped_s or 0.0)
            if longest > self._longest_quiet.get(name, 0.0):
                self._longest_quiet[name] = longest
            if quiet_s is None or limit is None or quiet_s <= limit:
                pass
            elif (stopped_s is None and quiet_s <= MAX_STARVED_S
                  and quiet_s - self._runnable_s(name, quiet_s) <= limit):
                # Busy or waiting for a CPU (the machine is overloaded), not stopped or hung.
                # Its downstream watchdogs brake meanwhile; MAX_STARVED_S bounds it.
                self._starved[name] = max(self._starved.get(name, 0.0), quiet_s)
            else:
                raise self._quiet_error(name, what, quiet_s, stopped=stopped_s is not None)
            if stopped_s is not None and stopped_s > timeout:
                raise self._quiet_error(name, 'process stopped (state T)', stopped_s,
                                        stopped=True)

    def _lockstep_stall(self, last_clock: int | None, stuck_s: float) -> NodeQuietError:
        """
        Name the node a stalled lockstep loop waits on.

        One tick's outputs appear in the order of LOCKSTEP_CHAIN: the loop waits on the first
        node whose newest output is older than its predecessor's (or that published none).

        :param last_clock: the last /clock time (ns), None before tick 0.
        :param stuck_s: wall time without /clock progress (s).
        :return: the error to raise.
        """
        outputs = self._live_probe.outputs
        waiting = ENDOSCOPE_PLANT
        for previous, node in zip(LOCKSTEP_CHAIN, LOCKSTEP_CHAIN[1:], strict=False):
            before, after = outputs.get(previous), outputs.get(node)
            if after is None or before is None or before.source_ns is None:
                break
            if after.source_ns is None or after.source_ns < before.source_ns:
                waiting = node
                break
        at = 'tick 0' if last_clock is None else f't = {last_clock / NS_PER_S:.3f} s'
        topic = LIVENESS_TOPICS[waiting]
        return self._quiet_error(
            waiting, f'lockstep stalled at {at} waiting for its {topic}, no /clock progress',
            stuck_s, stopped=waiting in self._stopped_since)

    def _run_realtime(self, run_start: float) -> None:
        from esd_ros.core.planner import CutPlanner
        from esd_ros.core.scenario import load_scenario

        duration = self.options.duration
        if duration is None:
            duration = CutPlanner(load_scenario(self.options.scenario).with_overrides(
                alpha=self.options.alpha, reference=self.options.reference)).duration
        end = run_start + duration
        while (now := time.monotonic()) < end:
            self._inject_due(now)
            if self._check(plant_may_finish=True):
                return
            self._watch_liveness()
            self._live_probe.spin(min(RUN_POLL_S, max(0.0, end - now),
                                      self._until_next_fault(now)))

    def _run_lockstep(self) -> None:
        probe = self._live_probe
        last_clock, last_progress = probe.clock_ns, time.monotonic()
        while not self._check(plant_may_finish=True):
            self._inject_due(time.monotonic())
            self._watch_liveness()
            probe.spin(min(POLL_S, self._until_next_fault(time.monotonic())))
            now = time.monotonic()
            if probe.clock_ns != last_clock:
                last_clock, last_progress = probe.clock_ns, now
                probe.drop_kick_publisher()   # the loop runs: the plant's only publisher again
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
                raise self._lockstep_stall(last_clock, stuck)

    # --- Stopping ----------------------------------------------------------------------------

    def _stop_all(self) -> None:
        """
        Stop the plant first, then the other control nodes together, the recorder last.

        Once the plant has exited, the probe holds its last state; the recorder is drained until
        its bag holds that state too (or stops growing), then stopped: it closes the bag.
        """
        options = self.options
        # No fault signal from here on (stop() continues a stopped node).
        self._schedule.clear()
        recorder = self.processes.get(RECORDER)
        if recorder is not None and recorder.stopped:
            # Stopped by a fault: it must receive what the others still send while they stop.
            recorder.send(signal.SIGCONT)
        plant = self.processes.get(ENDOSCOPE_PLANT)
        if plant is not None:
            plant.stop(options.interrupt_timeout_s, options.terminate_timeout_s)
            self._settle_plant_witness()
        # The plant stopped, nothing moves: the control nodes stop together. Each waits for its
        # readers to acknowledge its last messages, which can take a middleware heartbeat
        # period (~3 s): one after the other, those waits added up to ~8 s per launch.
        stoppers = [
            threading.Thread(target=process.stop, daemon=True,
                             args=(options.interrupt_timeout_s, options.terminate_timeout_s))
            for name, process in self.processes.items()
            if name not in (RECORDER, ENDOSCOPE_PLANT)
        ]
        for stopper in stoppers:
            stopper.start()
        for stopper in stoppers:
            stopper.join()
        if recorder is not None and recorder.running:
            self._drain(recorder)
            recorder.stop(RECORDER_STOP_TIMEOUT_S, options.terminate_timeout_s)

    def _settle_plant_witness(self) -> None:
        """After the plant exited: take its last state from the probe's reader."""
        probe = self.probe
        if probe is None:
            return
        watch = probe.plant_output
        deadline = time.monotonic() + DRAIN_TIMEOUT_S
        quiet_since = time.monotonic()
        while time.monotonic() < deadline:
            if watch.poll():
                quiet_since = time.monotonic()
            elif time.monotonic() - quiet_since >= WITNESS_SETTLE_S:
                break
            time.sleep(RUN_POLL_S)  # nothing to spin: the reader fills on DDS's own threads
        if watch.samples:
            self._plant_last = (watch.stamp_ns, watch.sequence)

    def _bag_bytes(self) -> int:
        try:
            return sum(path.stat().st_size for path in self.options.bag.glob('*.mcap'))
        except OSError:
            return -1

    def _read_bag_tail(self) -> tuple[int | None, int | None]:
        """:return: (last /ee_pose stamp ns, /ee_pose count) of what the bag holds on disk."""
        from esd_ros.bags.reader import BagReadError

        try:
            stamps = recorded_state_stamps(self.options.bag)
        except (BagReadError, OSError):
            return None, None
        return (int(stamps.max()) if stamps.size else None), int(stamps.size)

    def _drain(self, recorder: NodeProcess) -> None:
        """
        Wait until the recorder has written what it received, then return (it is stopped next).

        With the plant's last state known: until the bag holds it (within one period), read
        every flush period (less often for a large bag); given up, with a warning, once the bag
        has stopped growing without it. States the recorder had not received when the plant's
        process exited are gone with the plant's writer (the nodes do not wait for their readers'
        acknowledgements before they exit): no drain brings them back, the warning says how many.
        Without a plant state: until the bag has not grown for DRAIN_QUIET_FLUSH_PERIODS flush
        periods.
        """
        flush_period = self._flush_period_s()
        quiet = DRAIN_QUIET_FLUSH_PERIODS * flush_period
        last_state, published = self._plant_last
        target = None if last_state is None else last_state - self._period_ns
        start = time.monotonic()
        size, since = self._bag_bytes(), start
        next_read, read_size = start + flush_period, None
        while recorder.running and time.monotonic() - start < DRAIN_TIMEOUT_S:
            if recorder.wait(POLL_S) is not None:
                return
            now = time.monotonic()
            current = self._bag_bytes()
            if current != size:
                size, since = current, now
            if target is None:
                if now - since >= quiet:
                    return
            elif now >= next_read and size != read_size:
                began = time.monotonic()
                self._bag_tail = self._read_bag_tail()
                read_size = size
                last = self._bag_tail[0]
                if last is not None and last >= target:
                    return
                next_read = now + max(flush_period, 2.0 * (time.monotonic() - began))
            elif size == read_size and now - since >= quiet:
                recorded = self._bag_tail[1]
                missing = ('' if published is None or recorded is None
                           else f' (it holds {recorded} of the {published} published)')
                self._say("warning: the bag stopped growing without the plant's last state"
                          f'{missing}')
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


def recorded_state_stamps(bag: Path | str) -> np.ndarray:
    """
    Read the header stamps of the plant states (/ee_pose) a bag holds, also while it is written.

    :param bag: the bag directory (or .mcap).
    :return: (N,) stamps in ns, in record order.
    :raises BagReadError: when the bag cannot be read.
    """
    from esd_ros.bags.reader import BagReader, Keep, leading_stamps_ns

    contents = BagReader(bag).read(
        lambda info: Keep.HEAD if info.name == EE_POSE else Keep.NOTHING)
    records = contents.topics.get(EE_POSE)
    if records is None:
        return np.zeros(0, dtype=np.int64)
    return leading_stamps_ns(records.data, topic=EE_POSE)


def _recorder_flush_period(options: LaunchOptions) -> float:
    """Read the recorder's flush_period from the parameter file (its default if absent)."""
    import yaml

    from esd_ros.core.resources import parameter_blocks, parameters_file

    path = options.params_file if options.params_file is not None else parameters_file()
    try:
        parameters = parameter_blocks(yaml.safe_load(Path(path).read_text(encoding='utf-8')) or {})
        value = parameters[RECORDER]['flush_period']
        return float(value)
    except (OSError, KeyError, TypeError, ValueError, yaml.YAMLError):
        return DEFAULT_FLUSH_PERIOD_S


# --- Timing measured from the bag --------------------------------------------------------------

# Per node: the per-tick topic that shows it ran (the controller's command carries no stamp).
NODE_OUTPUT_TOPICS = TICK_OUTPUTS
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
    from esd_ros.bags.reader import BagReader, Keep, leading_stamps_ns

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
    reported = [(stamp, _number(values, 'tick'))
                for stamp, values in diagnostics.get(ENDOSCOPE_PLANT, [])]
    reports = [(stamp, int(tick)) for stamp, tick in reported if tick is not None]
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
        if topic in stamps and records is not None and count and mode is RunMode.REALTIME:
            # Realtime stamps and record times are both this machine's system clock.
            latency = (records.log_times_ns[in_span] - stamps[topic][in_span]) / 1e6
            p50, p99 = (float(value) for value in np.percentile(latency, [50, 99]))
        node_reports = diagnostics.get(node, [])
        last = node_reports[-1][1] if node_reports else {}
        achieved = _number(last, 'achieved_rate_hz')
        reported_ticks = [(stamp, _number(values, 'ticks')) for stamp, values in node_reports]
        counted = [(stamp, ticks) for stamp, ticks in reported_ticks if ticks is not None]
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
    'DEFAULT_LIVENESS_TIMEOUT_S',
    'LIVENESS_TOPICS',
    'START_ORDER',
    'FaultAction',
    'FaultSpec',
    'GraphProbe',
    'InjectedFault',
    'LaunchError',
    'LaunchOptions',
    'LaunchResult',
    'Launcher',
    'NodeDiedError',
    'NodeProcess',
    'NodeQuietError',
    'NodeTiming',
    'OutputWatch',
    'TimingReport',
    'cdr_stamp_ns',
    'expected_endpoints',
    'find_executable',
    'format_timing',
    'measure_timing',
    'node_command',
    'node_parameters',
    'parse_fault',
    'process_exists',
    'process_state',
    'recorded_state_stamps',
    'scheduler_times',
]

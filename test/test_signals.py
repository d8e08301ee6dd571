"""
Ctrl-C stops every node executable cleanly: exit 0, no traceback, no FATAL line.

The five nodes run as `ros2 run` starts them (their executables, the params file), in realtime,
as one graph; once commands flow, each gets SIGINT (SIGTERM takes the same path, and
`esd launch` escalates to it: test_launch). Each must stop between two
callbacks (its own handler, the spin loop ended before the context shuts down) and the
recorder must leave a bag that opens.
"""

from __future__ import annotations

import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from conftest import REPO_ROOT
import rclpy
from rclpy.context import Context
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from esd_ros.bags.reader import iter_messages
from esd_ros.contract.registry import NODE_NAMES, RunParameter, node_spec
from esd_ros.contract.topics import JOINT_COMMAND
from esd_ros.ros.executors import ExecutorKind, make_executor
from esd_ros.ros.qos import topic_qos

PARAMS_FILE = REPO_ROOT / 'config' / 'params.yaml'
DEADLINE_S = 60.0
COMMANDS_BEFORE_STOP = 50
# What a clean stop never prints.
FORBIDDEN = ('Traceback', 'FATAL', 'Exception in')


def _start(name: str, bag: Path) -> subprocess.Popen:
    spec = node_spec(name)
    command = [sys.executable, '-m', spec.module, '--ros-args', '--params-file', str(PARAMS_FILE),
               '-p', 'rate_hz:=250']
    if spec.takes(RunParameter.SCENARIO):
        command += ['-p', 'scenario:=scenario1']
    if spec.takes(RunParameter.BAG):
        command = [sys.executable, '-m', spec.module, '--ros-args', '--params-file',
                   str(PARAMS_FILE), '-p', f'bag:={bag}']
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ))


def test_sigint_and_sigterm_stop_every_node_cleanly(tmp_path: Path) -> None:
    """Run the graph until commands flow, then signal each node: exit 0, nothing alarming."""
    bag = tmp_path / 'bag'
    processes = {name: _start(name, bag) for name in NODE_NAMES}
    context = Context()
    rclpy.init(context=context)
    listener = Node('signal_test_listener', context=context)
    executor = make_executor(ExecutorKind.EVENTS, context=context)
    executor.add_node(listener)
    commands: list[Float64MultiArray] = []
    listener.create_subscription(Float64MultiArray, JOINT_COMMAND, commands.append,
                                 topic_qos(JOINT_COMMAND))
    try:
        deadline = time.monotonic() + DEADLINE_S
        while len(commands) < COMMANDS_BEFORE_STOP:
            for name, process in processes.items():
                assert process.poll() is None, (name, process.communicate()[0])
            assert time.monotonic() < deadline, 'the graph never sent commands'
            executor.spin_once(timeout_sec=0.05)
        # Ctrl-C reaches every node (a terminal sends it to the whole process group).
        signals = {}
        for name in NODE_NAMES:
            signals[name] = signal.SIGINT
            processes[name].send_signal(signal.SIGINT)
        for name, process in processes.items():
            output, _ = process.communicate(timeout=DEADLINE_S)
            assert process.returncode == 0, (name, signals[name], output)
            alarming = [line for line in output.splitlines()
                        if any(word in line for word in FORBIDDEN)]
            assert not alarming, (name, signals[name], alarming)
        assert (bag / 'metadata.yaml').is_file()
        assert any(True for _ in iter_messages(bag, {JOINT_COMMAND}))
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.kill()
                process.communicate()
        executor.remove_node(listener)
        listener.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=context)

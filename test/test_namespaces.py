"""
Two complete graphs side by side on one ROS domain, in /arm1 and /arm2: safe, nothing crossing.

`esd launch --namespace` starts every node with ``-r __ns:=NS`` (and, in lockstep, its /clock
remapped into the namespace); the topics are relative, so each graph's planner, filter,
controller, plant and recorder see only their own. Each bag holds only its namespace's topics
(and the global /parameter_events, of its own nodes only), `esd verify` reads it as it reads a
root-namespace bag, and no node refused a foreign message.
"""

from __future__ import annotations

import os
from pathlib import Path
import subprocess
import sys

from rosbags.highlevel import AnyReader
import yaml

from esd_ros.analysis.verify import verify_bag
from esd_ros.contract.topics import EE_POSE, JOINT_COMMAND, PARAMETER_EVENTS, RECORDED_TOPICS

NAMESPACES = ('/arm1', '/arm2')
RATE_HZ = 250.0
DURATION_S = 0.5
DEADLINE_S = 240.0


def _recorded_counts(bag: Path) -> dict[str, int]:
    """:return: topic -> messages, as the bag's metadata.yaml (rosbag2's) lists them."""
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    return {entry['topic_metadata']['name']: entry['message_count']
            for entry in info['topics_with_message_count']}


def test_two_namespaced_lockstep_graphs_run_side_by_side(tmp_path: Path) -> None:
    """Launch /arm1 and /arm2 at once: both bags complete and safe, each only its own topics."""
    bags = {namespace: tmp_path / namespace.strip('/') for namespace in NAMESPACES}
    launches = {
        namespace: subprocess.Popen(
            [sys.executable, '-m', 'esd_ros.cli', 'launch', 'scenario1', '--mode', 'lockstep',
             '--rate', str(RATE_HZ), '--duration', str(DURATION_S), '--namespace', namespace,
             '--bag', str(bag)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=dict(os.environ))
        for namespace, bag in bags.items()
    }
    outputs = {}
    try:
        for namespace, launch in launches.items():
            outputs[namespace], _ = launch.communicate(timeout=DEADLINE_S)
    finally:
        for launch in launches.values():
            if launch.poll() is None:
                launch.kill()
                launch.communicate()
    ticks = round(DURATION_S * RATE_HZ) + 1
    for namespace, bag in bags.items():
        output = outputs[namespace]
        # 6: safe, the short run does not finish the cut (TASK_NOT_DONE).
        assert launches[namespace].returncode in (0, 6), output
        counts = _recorded_counts(bag)
        names = set(counts)
        others = {name for name in names
                  if not name.startswith(f'{namespace}/') and name != PARAMETER_EVENTS}
        assert not others, f'{namespace} recorded topics of another graph: {sorted(others)}'
        assert f'{namespace}{EE_POSE}' in names and f'{namespace}/clock' in names
        # Every tick of its own plant and controller, none of the other graph's.
        assert counts[f'{namespace}{EE_POSE}'] == ticks
        assert counts[f'{namespace}{JOINT_COMMAND}'] == ticks
        with AnyReader([bag]) as reader:
            connections = [c for c in reader.connections if c.topic == PARAMETER_EVENTS]
            senders = {reader.deserialize(raw, connection.msgtype).node
                       for connection, _, raw in reader.messages(connections=connections)}
        # (The run changes no parameter, so there may be none: none of another graph, then.)
        assert all(node.startswith(f'{namespace}/') for node in senders), senders
        report = verify_bag(bag)
        assert report.safe, (namespace, report.constraints)
        assert report.message_counts[EE_POSE] == ticks
        assert all(values.get('foreign_messages', 0) == 0 for values in report.faults.values()), (
            namespace, report.faults)
        # The bag names the same topics as a root-namespace bag, under its namespace.
        assert {spec.name for spec in RECORDED_TOPICS} >= {
            name.removeprefix(namespace) for name in names if name != PARAMETER_EVENTS}

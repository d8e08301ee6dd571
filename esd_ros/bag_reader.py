"""
Reading recorded runs back: a rosbag2 MCAP directory (or anything rosbags' AnyReader opens).

Only the bag is trusted: the scenario comes from /scenario, the tip from /ee_pose header stamps
(not record times), so a bag recorded by anyone with the same topics can be judged.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError

from esd_ros.topics import EE_POSE, SCENARIO


class BagReadError(RuntimeError):
    """The bag cannot be read or lacks what is needed; the message says what and where."""


@dataclass
class RecordedRun:
    """What verification needs from a bag."""

    path: Path
    scenario_text: str | None
    pose_stamps_ns: np.ndarray            # (N,) header stamps of /ee_pose
    tip_positions: np.ndarray             # (N, 3)
    message_counts: dict[str, int] = field(default_factory=dict)


def iter_messages(path: Path, topics: set[str] | None = None) -> Iterator[tuple[str, int, Any]]:
    """
    Iterate over the decoded messages of a bag in log-time order.

    :param path: bag directory.
    :param topics: only these topics (None: all).
    :return: an iterator of (topic, record time ns, message).
    :raises BagReadError: when the bag cannot be opened.
    """
    try:
        with AnyReader([path]) as reader:
            connections = [
                conn for conn in reader.connections if topics is None or conn.topic in topics
            ]
            for connection, timestamp, raw in reader.messages(connections=connections):
                yield connection.topic, timestamp, reader.deserialize(raw, connection.msgtype)
    except (AnyReaderError, OSError, ValueError) as err:
        raise BagReadError(f'{path}: cannot read the bag: {err}') from err


def read_run(path: Path | str) -> RecordedRun:
    """
    Read the scenario and the tip trajectory of a recorded run.

    :param path: bag directory.
    :return: the run.
    :raises BagReadError: when the bag cannot be read.
    """
    bag = Path(path)
    if not bag.exists():
        raise BagReadError(f'{bag}: no such bag')
    scenario_text: str | None = None
    stamps: list[int] = []
    positions: list[tuple[float, float, float]] = []
    counts: dict[str, int] = {}
    try:
        with AnyReader([bag]) as reader:
            for connection in reader.connections:
                counts[connection.topic] = counts.get(connection.topic, 0) + connection.msgcount
            wanted = [c for c in reader.connections if c.topic in (SCENARIO, EE_POSE)]
            for connection, _, raw in reader.messages(connections=wanted):
                message = reader.deserialize(raw, connection.msgtype)
                if connection.topic == SCENARIO:
                    if scenario_text is None:
                        scenario_text = message.data
                    continue
                stamp = message.header.stamp
                stamps.append(stamp.sec * 1_000_000_000 + stamp.nanosec)
                point = message.pose.position
                positions.append((point.x, point.y, point.z))
    except (AnyReaderError, OSError, ValueError, KeyError) as err:
        raise BagReadError(f'{bag}: cannot read the bag: {err}') from err
    return RecordedRun(
        path=bag,
        scenario_text=scenario_text,
        pose_stamps_ns=np.asarray(stamps, dtype=np.int64),
        tip_positions=np.asarray(positions, dtype=float).reshape(-1, 3),
        message_counts=counts,
    )

"""
A recorded run's signals, read once from its bag: the one loader for verify, plots and the studies.

:func:`load_signals` turns a bag (a path, or a :class:`~esd_ros.bags.reader.BagContents` already
read) into a :class:`RunSignals`: the recorded /scenario texts, the tip (/ee_pose), the
velocities (/ee_twist, /safe_twist, /desired_twist), the reference point (/reference) and path
(/reference_path), and what the bag holds (message counts, truncation). Every series is a
:class:`TimeSeries`: int64 header stamps and float64 values, decoded with the vectorised
:func:`~esd_ros.bags.reader.stamped_vectors`, never message by message.

Only /ee_pose and /scenario are needed by everyone, and only their type is checked hard: the
tip of a bag whose /ee_pose is not a PoseStamped cannot be read at all. Any other topic that is
absent or of another type is None, with a note that says why (the callers report the notes).

Physics uses header stamps, never record times.

Pairing two series. In lockstep every node stamps its output with the tick it computed it for,
so the samples of one tick share a stamp and :meth:`TimeSeries.at` pairs them exactly. In
realtime each node stamps with its own clock when its timer fires, so no two topics share a
stamp; :func:`latest_at_or_before` (and :meth:`TimeSeries.latest`) pairs each sample with the
latest sample of another topic at or before it, the one a subscriber had received by then,
within a bound (an input older than its node's input timeout is not used by that node).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from esd_ros.bags.reader import (
    STRING_TYPE,
    BagContents,
    BagReader,
    BagReadError,
    Keep,
    TopicInfo,
    TopicRecords,
    stamped_vectors,
)
from esd_ros.contract.topics import (
    DESIRED_TWIST,
    EE_POSE,
    EE_TWIST,
    REFERENCE,
    REFERENCE_PATH,
    SAFE_TWIST,
    SCENARIO,
)
from esd_ros.contract.units import NS_PER_S

POSE_TYPE = 'geometry_msgs/msg/PoseStamped'
TWIST_TYPE = 'geometry_msgs/msg/TwistStamped'
POINT_TYPE = 'geometry_msgs/msg/PointStamped'
PATH_TYPE = 'nav_msgs/msg/Path'
# Of each stamped message, the first three doubles: a position, a linear velocity or a point.
VECTOR_WIDTH = 3
# The topics load_signals decodes (their messages must be kept whole, Keep.DATA).
SIGNAL_TOPICS = (SCENARIO, EE_POSE, EE_TWIST, SAFE_TWIST, DESIRED_TWIST, REFERENCE,
                 REFERENCE_PATH)


def latest_at_or_before(
    query_ns: np.ndarray, stamps_ns: np.ndarray, max_age_ns: int
) -> np.ndarray:
    """
    Pair each query stamp with the latest stamp at or before it, no older than a bound.

    :param query_ns: (M,) stamps to pair (ns), any order.
    :param stamps_ns: (N,) stamps to pair them with (ns), increasing (ties: the last is taken).
    :param max_age_ns: the largest ``query - stamp`` accepted (ns), >= 0.
    :return: (M,) int64 index into ``stamps_ns`` per query stamp, -1 where none qualifies.
    :raises ValueError: for a negative bound.
    """
    if max_age_ns < 0:
        raise ValueError(f'latest_at_or_before: max_age_ns must be >= 0, got {max_age_ns}')
    query = np.asarray(query_ns, dtype=np.int64).reshape(-1)
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    if stamps.size == 0:
        return np.full(query.size, -1, dtype=np.int64)
    index = np.searchsorted(stamps, query, side='right').astype(np.int64) - 1
    found = index >= 0
    found &= query - stamps[np.maximum(index, 0)] <= max_age_ns
    return np.where(found, index, -1)


@dataclass(frozen=True)
class TimeSeries:
    """Samples of a vector signal: header stamps (ns) and values, one row per sample (SI)."""

    stamps_ns: np.ndarray          # (N,) int64
    values: np.ndarray             # (N, k) float64

    @classmethod
    def of(cls, stamps_ns: Iterable[int] | np.ndarray, values: np.ndarray,
           width: int | None = None) -> TimeSeries:
        """
        Build a series in the order given.

        :param stamps_ns: (N,) stamps (ns).
        :param values: N values (reshaped to (N, k)).
        :param width: k, when N may be 0 (default: inferred).
        :return: the series.
        """
        stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
        array = np.asarray(values, dtype=np.float64)
        if width is not None:
            array = array.reshape(len(stamps), width)
        else:
            array = array.reshape(len(stamps), -1)
        return cls(stamps, array)

    @classmethod
    def empty(cls, width: int = VECTOR_WIDTH) -> TimeSeries:
        """
        Build a series without samples.

        :param width: k.
        :return: the series.
        """
        return cls(np.zeros(0, dtype=np.int64), np.zeros((0, width)))

    def __len__(self) -> int:
        """:return: the number of samples."""
        return int(self.stamps_ns.size)

    @property
    def width(self) -> int:
        """:return: k, the values per sample."""
        return int(self.values.shape[1])

    def unique(self) -> TimeSeries:
        """:return: the series sorted by stamp, the first sample of each repeated stamp kept."""
        unique, first = np.unique(self.stamps_ns, return_index=True)
        return TimeSeries(unique, self.values[first])

    def sorted(self) -> TimeSeries:
        """:return: the series sorted by stamp (stable: repeated stamps keep their order)."""
        order = np.argsort(self.stamps_ns, kind='stable')
        return TimeSeries(self.stamps_ns[order], self.values[order])

    def seconds(self, t0_ns: int) -> np.ndarray:
        """
        Express the stamps as seconds since a time zero.

        :param t0_ns: time zero (ns).
        :return: (N,) seconds.
        """
        return (self.stamps_ns - t0_ns) / NS_PER_S

    def at(self, stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Look a series of unique, increasing stamps (see :meth:`unique`) up at given stamps.

        :param stamps_ns: (M,) stamps.
        :return: a mask (M,) of the stamps the series has, and the values (mask.sum(), k).
        """
        stamps = np.asarray(stamps_ns, dtype=np.int64)
        if len(self.stamps_ns) == 0:
            return np.zeros(len(stamps), dtype=bool), np.zeros((0, self.width))
        index = np.minimum(np.searchsorted(self.stamps_ns, stamps), len(self.stamps_ns) - 1)
        mask = self.stamps_ns[index] == stamps
        return mask, self.values[index[mask]]

    def latest(self, stamps_ns: np.ndarray, max_age_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """
        Look a series of increasing stamps up at given stamps: the latest sample at or before.

        :param stamps_ns: (M,) stamps.
        :param max_age_ns: how much older than the stamp looked up a sample may be (ns).
        :return: a mask (M,) of the stamps paired, and the values (mask.sum(), k).
        """
        index = latest_at_or_before(stamps_ns, self.stamps_ns, max_age_ns)
        mask = index >= 0
        return mask, self.values[index[mask]]


@dataclass(frozen=True)
class RunSignals:
    """What one bag recorded of a run, as series (None: the topic is absent or unusable)."""

    path: Path = Path()
    scenario_texts: tuple[str, ...] = ()             # every decodable /scenario, in order
    tip: TimeSeries | None = None                    # /ee_pose positions (m), recording order
    measured_velocity: TimeSeries | None = None      # /ee_twist linear (m/s), unique stamps
    safe_velocity: TimeSeries | None = None          # /safe_twist linear (m/s), unique stamps
    desired_velocity: TimeSeries | None = None       # /desired_twist linear (m/s), unique
    reference: TimeSeries | None = None              # /reference point (m), unique stamps
    reference_path: np.ndarray | None = None         # (M, 3) last /reference_path waypoints (m)
    message_counts: dict[str, int] | None = None     # messages read per topic
    truncated: bool = False
    truncation: str | None = None                    # what is missing, when truncated
    notes: tuple[str, ...] = ()                      # why an optional topic is not used

    @property
    def scenario_text(self) -> str | None:
        """:return: the first recorded /scenario, or None when there is none."""
        return self.scenario_texts[0] if self.scenario_texts else None

    @property
    def pose_stamps_ns(self) -> np.ndarray:
        """:return: (N,) the /ee_pose header stamps, in recording order (empty without tip)."""
        return self.tip.stamps_ns if self.tip is not None else np.zeros(0, dtype=np.int64)

    @property
    def tip_positions(self) -> np.ndarray:
        """:return: (N, 3) the /ee_pose positions (m), in recording order."""
        return self.tip.values if self.tip is not None else np.zeros((0, VECTOR_WIDTH))


def keep_signals(info: TopicInfo) -> Keep:
    """
    Keep the signal topics whole and count the others (the read policy of load_signals).

    :param info: a recorded topic.
    :return: what to keep of its messages.
    """
    return Keep.DATA if info.name in SIGNAL_TOPICS else Keep.NOTHING


def load_signals(source: Path | str | BagContents) -> RunSignals:
    """
    Read a run's signals from its bag.

    :param source: a bag directory or .mcap file, or a bag already read (its signal topics kept
        whole: see :data:`SIGNAL_TOPICS`).
    :return: the signals.
    :raises BagReadError: when the bag cannot be read, or /ee_pose or /scenario is of another
        type than the contract's.
    """
    contents = (source if isinstance(source, BagContents)
                else BagReader(source).read(keep_signals))
    notes: list[str] = []
    poses = contents.topics.get(EE_POSE)
    tip = None
    if poses is not None and poses.data:
        if poses.info.type_name != POSE_TYPE:
            raise BagReadError(f'{contents.path}: {EE_POSE}: expected {POSE_TYPE}, the bag has '
                               f'{poses.info.type_name or "an untyped channel"}')
        stamps, values = stamped_vectors(poses.data, POSE_TYPE,
                                         topic=f'{contents.path}: {EE_POSE}')
        tip = TimeSeries(stamps, values[:, :VECTOR_WIDTH])
    return RunSignals(
        path=Path(contents.path),
        scenario_texts=_scenario_texts(contents),
        tip=tip,
        measured_velocity=_vector_series(contents, EE_TWIST, TWIST_TYPE, notes),
        safe_velocity=_vector_series(contents, SAFE_TWIST, TWIST_TYPE, notes),
        desired_velocity=_vector_series(contents, DESIRED_TWIST, TWIST_TYPE, notes),
        reference=_vector_series(contents, REFERENCE, POINT_TYPE, notes),
        reference_path=_reference_path(contents, notes),
        message_counts=contents.message_counts,
        truncated=contents.truncated,
        truncation=contents.truncation,
        notes=tuple(notes),
    )


def typed_records(
    contents: BagContents, topic: str, type_name: str, notes: list[str]
) -> TopicRecords | None:
    """
    Return an optional topic's records; None (and a note) when absent or of another type.

    :param contents: the bag as read.
    :param topic: the topic.
    :param type_name: the type the contract gives it.
    :param notes: where a type mismatch is noted.
    :return: its records, or None.
    """
    records = contents.topics.get(topic)
    if records is None or not records.data:
        return None
    if records.info.type_name != type_name:
        notes.append(f'{topic}: expected {type_name}, the bag has '
                     f'{records.info.type_name or "an untyped channel"}: not used')
        return None
    return records


def _scenario_texts(contents: BagContents) -> tuple[str, ...]:
    records = contents.topics.get(SCENARIO)
    if records is None or not records.data:
        return ()
    if records.info.type_name != STRING_TYPE:
        raise BagReadError(f'{contents.path}: {SCENARIO}: expected {STRING_TYPE}, the bag has '
                           f'{records.info.type_name or "an untyped channel"}')
    texts = []
    for data in records.data:
        try:
            texts.append(str(contents.deserialize(SCENARIO, data).data))
        except BagReadError:
            # Left out, not noted: verification judges each /scenario message itself and
            # reports an undecodable one as a finding of its own.
            continue
    return tuple(texts)


def _vector_series(
    contents: BagContents, topic: str, type_name: str, notes: list[str]
) -> TimeSeries | None:
    """Decode an optional stamped vector topic; None (and a note) when absent or unusable."""
    records = typed_records(contents, topic, type_name, notes)
    if records is None:
        return None
    try:
        stamps, values = stamped_vectors(records.data, type_name, topic=topic)
    except BagReadError as err:
        notes.append(f'{err}: {topic} not used')
        return None
    return TimeSeries(stamps, values[:, :VECTOR_WIDTH]).unique()


def _reference_path(contents: BagContents, notes: list[str]) -> np.ndarray | None:
    """Decode the last /reference_path; None (and a note) when absent or unusable."""
    records = typed_records(contents, REFERENCE_PATH, PATH_TYPE, notes)
    if records is None:
        return None
    try:
        message = contents.deserialize(REFERENCE_PATH, records.data[-1])
    except BagReadError as err:
        notes.append(f'{err}: {REFERENCE_PATH} not used')
        return None
    points = [(p.pose.position.x, p.pose.position.y, p.pose.position.z) for p in message.poses]
    return np.asarray(points, dtype=float).reshape(-1, 3) if points else None


__all__ = [
    'SIGNAL_TOPICS',
    'RunSignals',
    'TimeSeries',
    'keep_signals',
    'latest_at_or_before',
    'load_signals',
    'typed_records',
]

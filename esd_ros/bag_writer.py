"""
Writing rosbag2 MCAP directories (metadata.yaml + .mcap) with rosbags.

Both rosbags and the `mcap` library read what this writes. The path is checked before the first
message so an unusable path is a clear error before anything moves.

Durability: rosbags keeps a chunk in memory until it reaches 1 MiB and writes the MCAP summary
and metadata.yaml only at close. Here the pending chunk is also closed and flushed to the OS
every ``flush_period_s`` (default 0.25 s of wall time) or at ``max_chunk_bytes``, whichever
comes first, so a writer killed with SIGKILL loses at most that much: the MCAP is readable up to
the last flushed chunk (see :mod:`esd_ros.bag_reader` for reading such a truncated bag).
"""

from __future__ import annotations

import enum
import os
from pathlib import Path
import struct
import threading
import time

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

BAG_FORMAT_VERSION = 9
TYPESTORE = Stores.ROS2_KILTED
DEFAULT_FLUSH_PERIOD_S = 0.25        # s of wall time: the bound on what a SIGKILL loses
DEFAULT_MAX_CHUNK_BYTES = 256 * 1024  # uncompressed chunk size that forces a flush
# rosbag2 writes an unset QoS duration as the largest representable time.
_INFINITE_DURATION = QosTime(sec=9223372036, nsec=854775807)
# One MCAP Message record ahead of its data: opcode 0x05, record length, channel id, sequence
# (0, as rosbags writes it), log time, publish time.
_MESSAGE_RECORD = struct.Struct('<BQHIQQ')
_MESSAGE_OPCODE = 0x05
_MESSAGE_FIELDS_BYTES = _MESSAGE_RECORD.size - 9  # what the record length counts before data
# rosbags closes a chunk beyond this many uncompressed bytes (its McapWriter.write).
_ROSBAGS_CHUNK_LIMIT = 2**20


class Compression(enum.Enum):
    NONE = 'none'
    ZSTD = 'zstd'  # per MCAP chunk

    @classmethod
    def parse(cls, text: str) -> Compression:
        """
        Parse a compression name.

        :param text: 'none' or 'zstd'.
        :return: the compression.
        :raises ValueError: naming the accepted values.
        """
        try:
            return cls(text)
        except ValueError as err:
            accepted = ', '.join(item.value for item in cls)
            raise ValueError(f'compression must be one of {accepted}, got {text!r}') from err


class BagPathError(ValueError):
    """The bag directory cannot be written."""


def check_bag_path(path: Path) -> None:
    """
    Fail early when a bag cannot be written to ``path``.

    :param path: the bag directory to create.
    :raises BagPathError: when it exists already or its parent is not a writable directory.
    """
    if path.exists():
        raise BagPathError(f'bag path {path} exists already: choose a new directory')
    parent = path.parent if str(path.parent) else Path('.')
    nearest = parent
    while not nearest.exists():
        nearest = nearest.parent
    if not nearest.is_dir() or not os.access(nearest, os.W_OK | os.X_OK):
        raise BagPathError(f'bag path {path}: {nearest} is not a writable directory')


def _rosbag_qos(profile: QoSProfile) -> Qos:
    history = {
        HistoryPolicy.KEEP_LAST: QosHistory.KEEP_LAST,
        HistoryPolicy.KEEP_ALL: QosHistory.KEEP_ALL,
    }.get(profile.history, QosHistory.SYSTEM_DEFAULT)
    reliability = {
        ReliabilityPolicy.RELIABLE: QosReliability.RELIABLE,
        ReliabilityPolicy.BEST_EFFORT: QosReliability.BEST_EFFORT,
    }.get(profile.reliability, QosReliability.SYSTEM_DEFAULT)
    durability = {
        DurabilityPolicy.TRANSIENT_LOCAL: QosDurability.TRANSIENT_LOCAL,
        DurabilityPolicy.VOLATILE: QosDurability.VOLATILE,
    }.get(profile.durability, QosDurability.SYSTEM_DEFAULT)
    return Qos(
        history=history,
        depth=profile.depth,
        reliability=reliability,
        durability=durability,
        deadline=_INFINITE_DURATION,
        lifespan=_INFINITE_DURATION,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=_INFINITE_DURATION,
        avoid_ros_namespace_conventions=False,
    )


class BagWriter:
    """A rosbag2 MCAP bag being written; thread-safe, closed exactly once."""

    def __init__(
        self,
        path: Path,
        *,
        compression: Compression = Compression.NONE,
        flush_period_s: float = DEFAULT_FLUSH_PERIOD_S,
        max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES,
    ) -> None:
        """
        Create the bag directory and open the writer.

        :param path: bag directory to create (must not exist).
        :param compression: MCAP chunk compression.
        :param flush_period_s: close and flush the pending chunk at least this often (s, wall).
        :param max_chunk_bytes: close and flush the pending chunk at this size (bytes).
        :raises BagPathError: when the path cannot be used.
        """
        if not flush_period_s > 0.0 or max_chunk_bytes <= 0:
            raise ValueError(
                f'flush_period_s and max_chunk_bytes must be > 0, got {flush_period_s!r}, '
                f'{max_chunk_bytes!r}'
            )
        check_bag_path(path)
        self._path = path
        self._typestore = get_typestore(TYPESTORE)
        self._writer = Writer(path, version=BAG_FORMAT_VERSION, storage_plugin=StoragePlugin.MCAP)
        if compression is Compression.ZSTD:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._lock = threading.Lock()
        self._writer.open()
        self._closed = False
        self._flush_period_s = flush_period_s
        self._max_chunk_bytes = max_chunk_bytes
        self._last_flush = time.monotonic()
        self.flushes = 0

    @property
    def path(self) -> Path:
        """:return: the bag directory."""
        return self._path

    def add_topic(self, topic: str, type_name: str, qos: QoSProfile) -> Connection:
        """
        Add a topic to the bag.

        :param topic: topic name.
        :param type_name: ROS 2 type name.
        :param qos: the QoS it is recorded with (stored as the offered profile).
        :return: the connection to write its messages to.
        """
        with self._lock:
            return self._writer.add_connection(
                topic, type_name, typestore=self._typestore,
                offered_qos_profiles=[_rosbag_qos(qos)],
            )

    def write(self, connection: Connection, time_ns: int, serialized: bytes) -> None:
        """
        Write one serialized message.

        :param connection: from :meth:`add_topic`.
        :param time_ns: record time (ns).
        :param serialized: the CDR bytes as received.
        """
        with self._lock:
            if self._closed:
                return
            storage = self._writer.storage
            self._write_record(storage, connection.id, time_ns, serialized)
            now = time.monotonic()
            if (
                now - self._last_flush >= self._flush_period_s
                or storage.chunk.bio.tell() >= self._max_chunk_bytes
            ):
                self._flush(storage, now)

    def _write_record(self, storage: object, channel: int, time_ns: int, data: bytes) -> None:
        # What rosbags' Writer.write and McapWriter.write do for one message, the same bytes
        # and bookkeeping (test_bag_writer compares the files), in one struct.pack instead of
        # six small BytesIO writes: ~5 us -> ~1.5 us per message, on every recorded message.
        # rosbags is pinned to 0.11.x in setup.py for this; its MESSAGE compression mode (which
        # would compress here) is never used.
        writer = self._writer
        chunk = storage.chunk
        bio = chunk.bio
        if time_ns < storage.message_start_time:
            storage.message_start_time = time_ns
        if time_ns > storage.message_end_time:
            storage.message_end_time = time_ns
        storage.channel_stats[channel] += 1
        if time_ns < chunk.message_start_time:
            chunk.message_start_time = time_ns
        if time_ns > chunk.message_end_time:
            chunk.message_end_time = time_ns
        chunk.msgs[channel].append((time_ns, bio.tell()))
        bio.write(_MESSAGE_RECORD.pack(_MESSAGE_OPCODE, _MESSAGE_FIELDS_BYTES + len(data),
                                       channel, 0, time_ns, time_ns))
        bio.write(data)
        if bio.tell() > _ROSBAGS_CHUNK_LIMIT:
            storage.close_chunk()
        writer.counts[channel] += 1
        if time_ns < writer.min_timestamp:
            writer.min_timestamp = time_ns
        if time_ns > writer.max_timestamp:
            writer.max_timestamp = time_ns

    def flush_if_due(self) -> None:
        """Flush the pending chunk if the flush period has passed (call from a timer)."""
        with self._lock:
            now = time.monotonic()
            if not self._closed and now - self._last_flush >= self._flush_period_s:
                self._flush(self._writer.storage, now)

    @property
    def flush_period_s(self) -> float:
        """:return: the longest time a written message stays unflushed (s, wall)."""
        return self._flush_period_s

    def _flush(self, storage: object, now: float) -> None:
        # rosbags' MCAP storage exposes no flush; closing its pending chunk early is what its own
        # 1 MiB rule does (rosbags is pinned to 0.11.x in setup.py for this).
        if storage.chunk.bio.tell():
            storage.close_chunk()
            storage.bio.flush()
            self.flushes += 1
        self._last_flush = now

    def close(self) -> None:
        """Write the MCAP summary and metadata.yaml; later writes are ignored."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._writer.close()

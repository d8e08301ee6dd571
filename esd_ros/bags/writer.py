"""
Writing rosbag2 MCAP directories (metadata.yaml + .mcap) with rosbags.

Both rosbags and the `mcap` library read what this writes. The path is checked before the first
message so an unusable path is a clear error before anything moves.

Integrity: the file is rosbags' byte for byte except for the CRCs, which rosbags leaves at 0
("not computed"). Each chunk carries the CRC-32 of its uncompressed records and the DataEnd
record the CRC-32 of the whole data section (magic to DataEnd), as the MCAP specification
defines them, so a bag altered after it was written is detected (``mcap``'s readers with
``validate_crcs=True`` check both, :mod:`esd_ros.bags.reader` too). rosbags still lays the chunks
and their indexes out: it writes each closed chunk into a staging buffer at the file offsets it
would have had, the chunk CRC is set there, and the buffer goes to the file.

QoS: each topic records the profiles its publishers offer (:meth:`BagWriter.add_topic`, one per
publisher, every policy), in the MCAP channel and in metadata.yaml, as rosbag2 does.

Durability: rosbags keeps a chunk in memory until it reaches 1 MiB and writes the MCAP summary
and metadata.yaml only at close. Here the pending chunk is also closed and flushed to the OS
every ``flush_period_s`` (default 0.25 s of wall time) or at ``max_chunk_bytes``, whichever
comes first, so a writer killed with SIGKILL loses at most that much: the MCAP is readable up to
the last flushed chunk (see :mod:`esd_ros.bags.reader` for reading such a truncated bag).
:meth:`BagWriter.flush` hands everything written so far to the OS at once.
"""

from __future__ import annotations

from collections.abc import Sequence
import enum
from io import BytesIO
import os
from pathlib import Path
import struct
import threading
import time
from typing import Final, Literal, Protocol, TypeVar, cast
import zlib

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
from rosbags.rosbag2.storage_mcap import McapWriter
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from esd_ros.contract.choices import parse_choice
from esd_ros.contract.errors import EsdError
from esd_ros.contract.units import NS_PER_S

BAG_FORMAT_VERSION: Final[Literal[9]] = 9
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
# MCAP framing (https://mcap.dev/spec): opcode u8 + record length u64 before every record. A
# Chunk body starts with message start time, end time and uncompressed size (u64 each), then
# the u32 CRC of the uncompressed records; a DataEnd body is the u32 CRC of the data section.
_RECORD_PREFIX = struct.Struct('<BQ')
_CRC = struct.Struct('<I')
_CHUNK_CRC_OFFSET = _RECORD_PREFIX.size + 3 * 8
_DATA_END_OPCODE = 0x0F
# rosbags' QoS enums and rclpy's have the same member names (SYSTEM_DEFAULT, KEEP_LAST,
# UNKNOWN, ...): a policy is carried over by name, and one rosbags does not know is written as
# UNKNOWN. An offered profile from the ROS graph has history UNKNOWN and depth 0 (DDS does not
# announce them), and rosbag2 writes it so.
_INFINITE_NS = _INFINITE_DURATION.sec * NS_PER_S + _INFINITE_DURATION.nsec
PolicyT = TypeVar('PolicyT', QosHistory, QosReliability, QosDurability, QosLiveliness)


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
        return parse_choice(cls, text, 'compression')


def load_typestore() -> Typestore:
    """
    Give the typestore bags are written with (rosbags builds it once per process, ~0.1 s).

    :return: rosbags' ROS 2 typestore.
    """
    return get_typestore(TYPESTORE)


class BagPathError(EsdError, ValueError):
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


class DurationLike(Protocol):
    """A duration as rclpy's Duration has it."""

    @property
    def nanoseconds(self) -> int: ...


class QosLike(Protocol):
    """What the writer reads of a QoS profile (an rclpy QoSProfile; rclpy is not imported)."""

    # Read-only: rclpy's QoSProfile exposes these as properties.
    @property
    def history(self) -> enum.Enum: ...

    @property
    def depth(self) -> int: ...

    @property
    def reliability(self) -> enum.Enum: ...

    @property
    def durability(self) -> enum.Enum: ...

    @property
    def deadline(self) -> DurationLike: ...

    @property
    def lifespan(self) -> DurationLike: ...

    @property
    def liveliness(self) -> enum.Enum: ...

    @property
    def liveliness_lease_duration(self) -> DurationLike: ...

    @property
    def avoid_ros_namespace_conventions(self) -> bool: ...


def _policy(kind: type[PolicyT], value: enum.Enum) -> PolicyT:
    """:return: the rosbags policy of the same name, UNKNOWN when rosbags has none."""
    return kind.__members__.get(value.name, kind.__members__['UNKNOWN'])


def _rosbag_time(duration: DurationLike) -> QosTime:
    """
    Convert a QoS duration to rosbag2's.

    :param duration: a deadline, lifespan or lease; 0 is rmw's "unspecified", which means the
        default, infinite (a profile from the ROS graph says infinite).
    :return: the duration; infinite as rosbag2 writes it (the largest representable time).
    """
    nanoseconds = duration.nanoseconds
    if nanoseconds >= _INFINITE_NS or nanoseconds == 0:
        return _INFINITE_DURATION
    seconds, rest = divmod(nanoseconds, NS_PER_S)
    return QosTime(sec=seconds, nsec=rest)


def _rosbag_qos(profile: QosLike) -> Qos:
    """:return: every policy of a profile, as rosbags (and rosbag2's metadata) write them."""
    return Qos(
        history=_policy(QosHistory, profile.history),
        depth=profile.depth,
        reliability=_policy(QosReliability, profile.reliability),
        durability=_policy(QosDurability, profile.durability),
        deadline=_rosbag_time(profile.deadline),
        lifespan=_rosbag_time(profile.lifespan),
        liveliness=_policy(QosLiveliness, profile.liveliness),
        liveliness_lease_duration=_rosbag_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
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
        self._typestore = load_typestore()
        self._writer = Writer(path, version=BAG_FORMAT_VERSION, storage_plugin=StoragePlugin.MCAP)
        if compression is Compression.ZSTD:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._lock = threading.Lock()
        self._writer.open()
        storage = self._storage()
        # The data section's CRC runs over every byte before DataEnd: the magic and the header
        # rosbags has just written, then each chunk as it is written (see _close_chunk).
        storage.bio.flush()
        with open(storage.path, 'rb') as stream:
            self._data_crc = zlib.crc32(stream.read(storage.bio.tell()))
        self._closed = False
        self._flush_period_s = flush_period_s
        self._max_chunk_bytes = max_chunk_bytes
        self._last_flush = time.monotonic()
        self.flushes = 0

    @property
    def path(self) -> Path:
        """:return: the bag directory."""
        return self._path

    def _storage(self) -> McapWriter:
        # Writer.storage is typed as the plugin protocol; with StoragePlugin.MCAP it is always
        # rosbags' McapWriter, whose chunk and file this writer drives directly.
        return cast(McapWriter, self._writer.storage)

    def add_topic(
        self, topic: str, type_name: str, offered_qos: QosLike | Sequence[QosLike]
    ) -> Connection:
        """
        Add a topic to the bag.

        :param topic: topic name.
        :param type_name: ROS 2 type name.
        :param offered_qos: the QoS its publishers offer, one profile per publisher (what
            rosbag2 records as ``offered_qos_profiles``, and ``ros2 bag play`` republishes with).
        :return: the connection to write its messages to.
        """
        profiles = offered_qos if isinstance(offered_qos, Sequence) else [offered_qos]
        with self._lock:
            return self._writer.add_connection(
                topic, type_name, typestore=self._typestore,
                offered_qos_profiles=[_rosbag_qos(profile) for profile in profiles],
            )

    def set_custom_data(self, key: str, value: str) -> None:
        """
        Record a key/value pair in metadata.yaml (``custom_data``, written at the close).

        :param key: the key, e.g. ``esd_ros.decimated_topics``.
        :param value: its value.
        """
        with self._lock:
            self._writer.set_custom_data(key, value)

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
            storage = self._storage()
            self._write_record(storage, connection.id, time_ns, serialized)
            now = time.monotonic()
            if (
                now - self._last_flush >= self._flush_period_s
                or storage.chunk.bio.tell() >= self._max_chunk_bytes
            ):
                self._flush(storage, now)

    def _write_record(self, storage: McapWriter, channel: int, time_ns: int, data: bytes) -> None:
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
            self._close_chunk(storage)
        writer.counts[channel] += 1
        if time_ns < writer.min_timestamp:
            writer.min_timestamp = time_ns
        if time_ns > writer.max_timestamp:
            writer.max_timestamp = time_ns

    def flush(self) -> None:
        """Close the pending chunk and hand the file to the OS now (a SIGKILL then loses none)."""
        with self._lock:
            if not self._closed:
                self._flush(self._storage(), time.monotonic())

    def flush_if_due(self) -> None:
        """Flush the pending chunk if the flush period has passed (call from a timer)."""
        with self._lock:
            now = time.monotonic()
            if not self._closed and now - self._last_flush >= self._flush_period_s:
                self._flush(self._storage(), now)

    @property
    def flush_period_s(self) -> float:
        """:return: the longest time a written message stays unflushed (s, wall)."""
        return self._flush_period_s

    def _flush(self, storage: McapWriter, now: float) -> None:
        # rosbags' MCAP storage exposes no flush; closing its pending chunk early is what its own
        # 1 MiB rule does (rosbags is pinned to 0.11.x in setup.py for this).
        if storage.chunk.bio.tell():
            self._close_chunk(storage)
            storage.bio.flush()
            self.flushes += 1
        self._last_flush = now

    def _close_chunk(self, storage: McapWriter) -> None:
        """Close the pending chunk as rosbags does, with its CRC, and extend the data CRC."""
        crc = zlib.crc32(storage.chunk.bio.getbuffer())
        file = storage.bio
        staging = _StagedFile(file.tell())
        # close_chunk only calls write() and tell() on its file, which _StagedFile provides.
        storage.bio = staging  # type: ignore[assignment]
        try:
            storage.close_chunk()
        finally:
            storage.bio = file
        # rosbags writes the Chunk record first, then its MessageIndex records.
        with staging.buffer.getbuffer() as data:
            _CRC.pack_into(data, _CHUNK_CRC_OFFSET, crc)
            self._data_crc = zlib.crc32(data, self._data_crc)
            file.write(data)

    def close(self) -> None:
        """Write the MCAP summary (with the data section CRC) and metadata.yaml; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            storage = self._storage()
            if storage.chunk.bio.tell():
                self._close_chunk(storage)
            chunks_end = storage.bio.tell()
            mcap_path = storage.path
            self._writer.close()
            _write_data_section_crc(mcap_path, chunks_end, self._data_crc)


class _StagedFile:
    """Takes what rosbags writes for one chunk in memory, at the offsets the file would have."""

    def __init__(self, offset: int) -> None:
        self._offset = offset
        self.buffer = BytesIO()

    def tell(self) -> int:
        """:return: the file offset the next byte would have."""
        return self._offset + self.buffer.tell()

    def write(self, data: bytes | memoryview) -> int:
        """
        Take bytes.

        :param data: what rosbags writes.
        :return: how many bytes were taken.
        """
        return self.buffer.write(data)


def _write_data_section_crc(path: Path, offset: int, crc: int) -> None:
    """
    Set the CRC of the DataEnd record rosbags wrote (as 0) after the last chunk.

    :param path: the closed .mcap file.
    :param offset: where the last chunk's records end; ``crc`` covers every byte before it.
    :param crc: CRC-32 of the file up to ``offset``.
    :raises ValueError: when no DataEnd record follows (not a file rosbags wrote).
    """
    with open(path, 'r+b') as stream:
        stream.seek(offset)
        while True:
            prefix = stream.read(_RECORD_PREFIX.size)
            if len(prefix) < _RECORD_PREFIX.size:
                raise ValueError(f'{path}: no MCAP DataEnd record after byte {offset}')
            opcode, length = _RECORD_PREFIX.unpack(prefix)
            if opcode == _DATA_END_OPCODE:
                stream.write(_CRC.pack(crc))
                return
            # rosbags' metadata record lies between the chunks and DataEnd.
            crc = zlib.crc32(prefix + stream.read(length), crc)

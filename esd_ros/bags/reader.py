"""
Reading recorded runs back, from the bag alone: rosbag2 directories and bare ``.mcap`` files.

One reader for these layouts and storages:

* a rosbag2 directory with ``metadata.yaml`` (what ``esd sim``, ``ros2 bag record`` or rosbags
  write when the bag is closed), with MCAP or sqlite3 storage (the Humble/Iron default), and
  rosbag2's zstd compression of whole files (``compression_mode: FILE``, ``.mcap.zstd`` files)
  or of each message (``compression_mode: MESSAGE``);
* a directory without ``metadata.yaml``: the writer was killed before it closed the bag;
* a bare ``.mcap`` file.

Two readers do the reading, chosen by the storage:

* **MCAP** (every compression mode): the project's own record walker. It walks the MCAP records
  itself (top-level records, then the records inside each chunk) instead of going through an
  index: a bag whose writer died has no footer, no summary and no index, and still holds every
  message of its complete chunks, and, when the cut falls inside a chunk, the complete messages
  before the cut. Whatever is missing at the end is reported as ``truncated``, never raised. The
  walk is also the fast path: a message it is not asked to keep costs one ``struct.unpack_from``
  (~1 us) and is never decoded. A zstd-compressed file is decompressed as a stream while it is
  walked (nothing is written to disk); a zstd-compressed message is decompressed after it is
  walked.
* **sqlite3**: rosbags' ``AnyReader`` (which reads every rosbag2 storage), in record-time
  order. sqlite3 is transactional: a killed writer leaves a consistent database, which is read
  without ``metadata.yaml`` too.

Decoding is the caller's choice: :meth:`BagContents.deserialize` (rosbags' typestore, with the
bag's own message definitions for types it does not know), or the vectorised
:func:`stamped_vectors` / :func:`leading_stamps_ns` for the fixed-layout stamped messages the
verification reads by the ten thousand. A run's signals as time series (what verify, plots and
the studies read) come from :func:`esd_ros.bags.signals.load_signals`, built on these.

Only the bag is trusted: the scenario comes from /scenario, the tip from /ee_pose header stamps
(not record times), so a bag recorded by anyone with the same topics can be judged.

The bag's own checksums are checked on the way (:class:`Integrity`). In MCAP: each chunk's
CRC-32 of its uncompressed records, and each file's data-section CRC-32 (every byte from the
magic to the DataEnd record; of a compressed file, the bytes after decompression). A CRC of 0
means "not computed" in MCAP (rosbags writes 0): it is counted as not recorded, never as a
mismatch. A mismatch, or a complete chunk (or a compressed file or message) that does not
decompress, is an integrity problem, reported with the file and byte offset; the chunk's
messages are still read when it decompresses (the caller decides what a problem means). The
summary section, which the walk does not use, is not checked. sqlite3 has no checksums at all:
what can be checked is the database's structure (SQLite's ``PRAGMA quick_check``) and the message
count ``metadata.yaml`` lists, and :meth:`Integrity.describe` says so.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Generator, Iterator, Sequence
import contextlib
from dataclasses import dataclass, field, replace
import enum
import functools
from io import BytesIO
import os
from pathlib import Path
import struct
from typing import Any, BinaryIO, NamedTuple
import zlib

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Schema
import numpy as np
from rosbags.interfaces import Connection, MessageDefinitionFormat
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
import yaml

from esd_ros.contract.errors import EsdError
from esd_ros.contract.topics import DECIMATED_TOPICS_KEY, split_namespace
from esd_ros.contract.units import NS_PER_S

MCAP_MAGIC = b'\x89MCAP0\r\n'
METADATA_FILE = 'metadata.yaml'
MCAP_SUFFIX = '.mcap'
SQLITE3_SUFFIX = '.db3'
# metadata.yaml storage_identifier values this reader reads (rosbag2's plugin names).
MCAP_STORAGE = 'mcap'
SQLITE3_STORAGE = 'sqlite3'
STORAGE_SUFFIXES = {MCAP_STORAGE: MCAP_SUFFIX, SQLITE3_STORAGE: SQLITE3_SUFFIX}
# metadata.yaml compression_mode (rosbag2 writes upper case, rosbags lower case; '' or NONE:
# none, and MCAP chunk compression is not listed there at all) and the one format rosbag2 and
# rosbags both write.
FILE_COMPRESSION = 'file'
MESSAGE_COMPRESSION = 'message'
NO_COMPRESSION = ('', 'none')
ZSTD_FORMAT = 'zstd'
# SQLite's answer to PRAGMA quick_check when the database's structure is sound.
SQLITE_CHECK_OK = 'ok'
# Read a decompressing stream in pieces of at most this many bytes: a record length damaged to
# a huge number then costs what the file really holds, not an allocation of that length.
_STREAM_READ_BYTES = 1 << 24
# The longest zstd frame header (magic, descriptor, window, dictionary id, content size).
_ZSTD_FRAME_HEADER_MAX_BYTES = 18
# rosbag2 concatenates the IDL definitions of a type and its dependencies behind this line.
_IDL_SEPARATOR = '=' * 80 + '\n'
_IDL_PREFIX = 'IDL: '
CDR_ENCODING = 'cdr'
STRING_TYPE = 'std_msgs/msg/String'
TYPESTORE = Stores.ROS2_KILTED
# CDR: a 4-byte encapsulation header (byte 1 odd = little endian), then the message; a leading
# builtin_interfaces/Time (alone or as the stamp of a std_msgs/Header) is int32 sec, uint32 nsec.
CDR_HEADER_BYTES = 4
STAMP_BYTES = 8
HEAD_BYTES = CDR_HEADER_BYTES + STAMP_BYTES
LEADING_STAMP_TYPES = ('std_msgs/msg/Header', 'builtin_interfaces/msg/Time')
# Header + float64 fields: how many doubles follow the std_msgs/Header of each fixed-layout type.
STAMPED_VECTOR_LENGTHS = {
    'geometry_msgs/msg/PoseStamped': 7,      # position xyz, orientation xyzw
    'geometry_msgs/msg/TwistStamped': 6,     # linear xyz, angular xyz
    'geometry_msgs/msg/PointStamped': 3,     # point xyz
    'geometry_msgs/msg/Vector3Stamped': 3,   # vector xyz
}
_DOUBLE_ALIGNMENT = 8
# MCAP framing (https://mcap.dev/spec): opcode u8 + length u64 before every record; a Message
# body starts with channel id u16, sequence u32, log time u64, publish time u64.
_RECORD_PREFIX = struct.Struct('<BQ')
_MESSAGE_PREFIX = struct.Struct('<HIQQ')
_CHUNK_PREFIX = struct.Struct('<QQQI')   # start time, end time, uncompressed size, crc
_CHUNK_SIZE_OFFSET = 16                   # of the uncompressed size in a Chunk body
_U32 = struct.Struct('<I')
_MAX_TIME_NS = np.iinfo(np.int64).max   # MCAP times are u64; rosbag2's fit an int64
_U64 = struct.Struct('<Q')
_OP_MESSAGE = int(Opcode.MESSAGE)
_OP_CHUNK = int(Opcode.CHUNK)
_OP_SCHEMA = int(Opcode.SCHEMA)
_OP_CHANNEL = int(Opcode.CHANNEL)
_OP_FOOTER = int(Opcode.FOOTER)
_OP_DATA_END = int(Opcode.DATA_END)


class BagReadError(EsdError, RuntimeError):
    """The bag cannot be read or lacks what is needed; the message says what and where."""


class BagLayout(enum.Enum):
    DIRECTORY = 'rosbag2 directory'
    DIRECTORY_WITHOUT_METADATA = 'rosbag2 directory without metadata.yaml'
    MCAP_FILE = 'bare .mcap file'


class Keep(enum.Enum):
    """What :meth:`BagReader.read` keeps of each message of a topic."""

    NOTHING = 'nothing'   # count and record time only
    HEAD = 'head'         # the first HEAD_BYTES: enough for a leading stamp
    DATA = 'data'         # the whole serialized message


@dataclass(frozen=True)
class TopicInfo:
    """A recorded topic: name, type and how it was offered."""

    name: str
    type_name: str                         # ROS 2 type name, e.g. 'geometry_msgs/msg/PoseStamped'
    encoding: str                          # message encoding, 'cdr' for ROS 2
    offered_qos: tuple[dict[str, Any], ...] = ()   # rosbag2 offered_qos_profiles, parsed


class RawMessage(NamedTuple):
    topic: str
    log_time_ns: int     # record time
    data: bytes          # serialized (CDR for ROS 2)


@dataclass
class TopicRecords:
    """Everything read of one topic, in file order."""

    info: TopicInfo
    log_times_ns: np.ndarray                 # (N,) int64 record times
    data: list[bytes] = field(default_factory=list)   # per Keep: empty, heads or whole messages

    @property
    def count(self) -> int:
        """:return: the number of messages read."""
        return int(self.log_times_ns.size)


@dataclass
class Integrity:
    """What the bag's own checks say (CRCs in MCAP), over one pass (every file of the bag)."""

    chunks: int = 0                  # complete chunks read
    chunks_with_crc: int = 0         # of them, with a CRC recorded (and so checked)
    data_sections: int = 0           # files whose DataEnd record was read
    data_sections_with_crc: int = 0  # of them, with a data-section CRC recorded (checked)
    problems: list[str] = field(default_factory=list)  # mismatches, chunks not decompressing
    storage: str = MCAP_STORAGE      # metadata.yaml storage_identifier
    structure_checks: int = 0        # sqlite3 files whose structure SQLite checked
    unchecked_files: int = 0         # sqlite3 files not checked (compressed: rosbags opens them)
    decompressed_files: int = 0      # files stored zstd-compressed (compression_mode FILE)
    file_checksums: int = 0          # of them, with a zstd content checksum (checked on the way)
    message_compression: str = ''    # the format of each message's compression (MESSAGE)
    count_checked: bool = False      # the message count was compared with metadata.yaml's

    @property
    def intact(self) -> bool:
        """:return: True when no recorded CRC disagrees and every chunk decompressed."""
        return not self.problems

    def describe(self) -> str:
        """:return: one line: what was checked and what was not recorded, or cannot be."""
        parts = (self._mcap_parts() if self.storage == MCAP_STORAGE
                 else self._database_parts())
        if self.decompressed_files:
            checksums = ('its zstd checksum checked' if self.file_checksums
                         == self.decompressed_files == 1 else 'zstd checksums checked'
                         if self.file_checksums == self.decompressed_files
                         else 'without a zstd checksum' if not self.file_checksums
                         else f'{self.file_checksums} with a zstd checksum, checked')
            parts.append(f'{_count(self.decompressed_files, "zstd-compressed file")} '
                         f'decompressed first ({checksums}; byte offsets are in the '
                         'decompressed file)')
        if self.message_compression:
            parts.append(f'each message {self.message_compression}-compressed (decompressed '
                         'one by one)')
        if self.problems:
            parts.append(f'{len(self.problems)} problems')
        return ', '.join(parts)

    def _database_parts(self) -> list[str]:
        """:return: what a storage without checksums (sqlite3) allowed to check."""
        parts = [f'{self.storage} storage has no CRCs (none checked)']
        if self.structure_checks:
            parts.append(f'database structure checked by SQLite (PRAGMA quick_check) in '
                         f'{_count(self.structure_checks, "file")}')
        if self.unchecked_files:
            parts.append(f'structure of {_count(self.unchecked_files, "compressed file")} not '
                         'checked')
        if self.count_checked:
            parts.append(f'message count checked against {METADATA_FILE}')
        return parts

    def _mcap_parts(self) -> list[str]:
        """:return: what the MCAP CRCs allowed to check (the line of an uncompressed bag)."""
        parts = []
        if self.chunks:
            if self.chunks_with_crc == self.chunks:
                parts.append(f'{self.chunks} chunk CRCs checked')
            elif self.chunks_with_crc == 0:
                parts.append(f'chunk CRCs not recorded ({self.chunks} chunks)')
            else:
                parts.append(f'{self.chunks_with_crc} of {self.chunks} chunk CRCs checked, '
                             'the others not recorded')
        if self.data_sections == 0:
            parts.append('no data-section CRC (no DataEnd record)')
        elif self.data_sections_with_crc == self.data_sections:
            parts.append('data-section CRC checked')
        else:
            parts.append('data-section CRC not recorded')
        return parts


def _count(number: int, noun: str) -> str:
    """:return: e.g. '1 file', '2 files'."""
    return f'{number} {noun}{"" if number == 1 else "s"}'


@dataclass
class BagContents:
    """What one pass over a bag read."""

    path: Path
    layout: BagLayout
    topics: dict[str, TopicRecords]
    truncated: bool
    truncation: str | None                   # what is missing, when truncated
    reader: BagReader
    integrity: Integrity = field(default_factory=Integrity)
    # Topics the recorder wrote only every N-th message of (metadata.yaml custom_data): fewer
    # messages there than were sent is by design, not a loss.
    decimated_topics: frozenset[str] = frozenset()

    @property
    def message_counts(self) -> dict[str, int]:
        """:return: messages read per topic."""
        return {name: records.count for name, records in self.topics.items()}

    @property
    def message_count(self) -> int:
        """:return: messages read in total."""
        return sum(records.count for records in self.topics.values())

    def deserialize(self, topic: str, data: bytes) -> Any:
        """
        Decode one message of a topic.

        :param topic: the topic it was recorded on.
        :param data: its serialized bytes.
        :return: the decoded message (rosbags dataclass).
        :raises BagReadError: naming the topic when it cannot be decoded.
        """
        return self.reader.deserialize(data, self.topics[topic].info.type_name, topic=topic)


@dataclass
class _FileState:
    """Schemas and channels of one MCAP file (ids are per file)."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    topic_of: dict[int, str] = field(default_factory=dict)
    messages: int = 0     # messages walked (on a known channel)


class BagReader:
    """Read rosbag2 directories (MCAP or sqlite3, closed or not) and bare .mcap files."""

    def __init__(self, path: Path | str, *, namespace: str | None = None) -> None:
        """
        Find the bag's files and metadata (nothing is read yet).

        Topics are named as in the topic table: a graph run in a namespace records
        ``/arm1/ee_pose``, which this reader names ``/ee_pose`` (:attr:`namespace` says which
        graph; :attr:`namespaces` lists every graph whose topics the bag holds).

        :param path: a bag directory or a .mcap file.
        :param namespace: the graph to read (``/arm1``); None: the first one whose topics
            appear (a bag holds one graph, normally).
        :raises BagReadError: when there is no bag at ``path``, or its storage or compression
            is one this reader does not read.
        """
        self.path = Path(path)
        self.namespace: str | None = namespace
        self.namespaces: set[str] = set()
        self._table_names: dict[str, str] = {}   # recorded name -> the table's name
        self.metadata: dict[str, Any] | None = None
        self.storage = MCAP_STORAGE
        self.file_compression = ''      # 'zstd': every file is compressed (compression FILE)
        self.message_compression = ''   # 'zstd': every message is compressed (MESSAGE)
        if not self.path.exists():
            raise BagReadError(f'{self.path}: no such bag')
        if self.path.is_file():
            if self.path.suffix != MCAP_SUFFIX:
                raise BagReadError(f'{self.path}: not a .mcap file or a rosbag2 directory')
            self.layout = BagLayout.MCAP_FILE
            self.files = [self.path]
        elif (self.path / METADATA_FILE).is_file():
            self.layout = BagLayout.DIRECTORY
            self.metadata = _load_metadata(self.path / METADATA_FILE)
            self.storage = str(self.metadata.get('storage_identifier', MCAP_STORAGE))
            compression = _compression(self.path / METADATA_FILE, self.metadata)
            if compression == FILE_COMPRESSION:
                self.file_compression = ZSTD_FORMAT
            elif compression == MESSAGE_COMPRESSION:
                self.message_compression = ZSTD_FORMAT
            self.files = _files_from_metadata(self.path, self.metadata, self.storage)
        else:
            self.layout = BagLayout.DIRECTORY_WITHOUT_METADATA
            self.files = sorted(self.path.glob(f'*{MCAP_SUFFIX}'))
            if not self.files:
                # A killed sqlite3 writer leaves its databases (committed transactions only).
                self.files = sorted(self.path.glob(f'*{SQLITE3_SUFFIX}'))
                self.storage = SQLITE3_STORAGE
            if not self.files:
                raise BagReadError(
                    f'{self.path}: no {METADATA_FILE} and no {MCAP_SUFFIX} or {SQLITE3_SUFFIX} '
                    'file: not a bag'
                )
        self._metadata_topics = _topics_from_metadata(self.metadata)
        self._topics: dict[str, TopicInfo] = {}
        self._schema_text: dict[str, tuple[str, str]] = {}   # type -> (encoding, definition)
        # The shared store until the bag brings a type it does not know (building one costs
        # ~60 ms); then a private copy with the bag's definitions added.
        self._typestore = _shared_typestore()
        self._private_typestore = False
        self.truncation: str | None = None
        self.integrity = Integrity(storage=self.storage)

    def _table_name(self, recorded: str) -> str:
        """
        Name a recorded topic as the topic table does, for the graph being read.

        :param recorded: the topic's name in the bag.
        :return: the table's name for the chosen graph's topics, else the recorded name.
        """
        name = self._table_names.get(recorded)
        if name is not None:
            return name
        name = recorded
        split = split_namespace(recorded)
        if split is not None:
            namespace, table_name = split
            self.namespaces.add(namespace)
            if self.namespace is None:
                self.namespace = namespace
            taken = table_name in self._table_names.values()
            if namespace == self.namespace and not taken:
                name = table_name
        self._table_names[recorded] = name
        return name

    @property
    def topics(self) -> dict[str, TopicInfo]:
        """:return: the topics seen so far (all of them after a complete pass)."""
        return dict(self._topics)

    @property
    def truncated(self) -> bool:
        """:return: whether the last pass found the bag incomplete (cut, or never closed)."""
        return self.truncation is not None

    def messages(self, topics: Collection[str] | None = None) -> Iterator[RawMessage]:
        """
        Iterate over the messages of the bag in file order (for a recorder, arrival order).

        When the iteration ends, :attr:`truncation` says what was missing, if anything.

        :param topics: only these topics (None: all).
        :return: an iterator of raw messages.
        :raises BagReadError: when a file is not MCAP or cannot be read.
        """
        wanted = None if topics is None else set(topics)
        for topic, log_time, buffer, start, end in self._walk():
            if wanted is None or topic in wanted:
                yield RawMessage(topic, log_time, buffer[start:end])

    def read(
        self,
        keep: Callable[[TopicInfo], Keep] | None = None,
    ) -> BagContents:
        """
        Read the whole bag once, keeping per topic what ``keep`` asks for.

        :param keep: what to keep of each topic's messages (default: everything).
        :return: record times and kept bytes per topic, and whether the bag is truncated.
        :raises BagReadError: when a file is not MCAP or cannot be read.
        """
        policy = keep if keep is not None else (lambda info: Keep.DATA)
        times: dict[str, list[int]] = {}
        kept: dict[str, list[bytes]] = {}
        # Per topic: (mode, times.append, kept.append), looked up once per message.
        sinks: dict[str, tuple[Keep, Callable, Callable]] = {}
        data_mode, head_mode = Keep.DATA, Keep.HEAD
        for topic, log_time, buffer, start, end in self._walk():
            sink = sinks.get(topic)
            if sink is None:
                times[topic], kept[topic] = [], []
                sink = sinks[topic] = (
                    policy(self._topics[topic]), times[topic].append, kept[topic].append
                )
            mode, add_time, add_data = sink
            add_time(log_time)
            if mode is data_mode:
                add_data(buffer[start:end])
            elif mode is head_mode:
                add_data(buffer[start:min(end, start + HEAD_BYTES)])
        records = {}
        for name, info in self._topics.items():
            log_times = np.asarray(times.get(name, ()), dtype=np.uint64)
            if log_times.size and int(log_times.max()) > _MAX_TIME_NS:
                raise BagReadError(f'{self.path}: {name}: a record time of '
                                   f'{int(log_times.max())} ns is out of range: the file is '
                                   'damaged')
            records[name] = TopicRecords(
                info=info,
                log_times_ns=log_times.astype(np.int64),
                data=kept.get(name, []),
            )
        custom = (self.metadata or {}).get('custom_data') or {}
        decimated = str(custom.get(DECIMATED_TOPICS_KEY, ''))
        return BagContents(
            path=self.path,
            layout=self.layout,
            topics=records,
            truncated=self.truncated,
            truncation=self.truncation,
            reader=self,
            integrity=self.integrity,
            decimated_topics=frozenset(topic for topic in decimated.split(',') if topic),
        )

    def has_leading_stamp(self, type_name: str) -> bool:
        """
        Tell whether a type starts with a stamp (a std_msgs/Header or a builtin_interfaces/Time).

        :param type_name: ROS 2 type name.
        :return: True when its first field is a Header or a Time.
        """
        if type_name in LEADING_STAMP_TYPES:
            return True
        try:
            self._ensure_type(type_name)
        except BagReadError:
            return False
        fields = self._typestore.fielddefs[type_name][1]
        if not fields:
            return False
        _, (_, field_type) = fields[0]
        return field_type in LEADING_STAMP_TYPES

    def deserialize(self, data: bytes, type_name: str, *, topic: str = '') -> Any:
        """
        Decode one CDR message with rosbags' typestore (the bag's definitions for new types).

        :param data: serialized bytes.
        :param type_name: ROS 2 type name.
        :param topic: for the error message.
        :return: the decoded message.
        :raises BagReadError: naming the topic and type when it cannot be decoded.
        """
        self._ensure_type(type_name)
        try:
            return self._typestore.deserialize_cdr(data, type_name)
        except Exception as err:  # rosbags raises several kinds on malformed bytes
            raise BagReadError(
                f'{self.path}: {topic or type_name}: cannot decode a {type_name} message: {err}'
            ) from err

    def _ensure_type(self, type_name: str) -> None:
        if type_name in self._typestore.fielddefs:
            return
        definition = self._schema_text.get(type_name)
        if definition is None:
            raise BagReadError(
                f'{self.path}: {type_name}: unknown message type and no definition in the bag'
            )
        encoding, text = definition
        try:
            if encoding == 'ros2idl':
                types = {}
                for idl in _idl_parts(text):
                    types.update(get_types_from_idl(idl))
            else:
                types = get_types_from_msg(text, type_name)
            if not self._private_typestore:
                self._typestore = get_typestore(TYPESTORE)
                self._private_typestore = True
            known = self._typestore.fielddefs
            self._typestore.register(
                {name: fields for name, fields in types.items() if name not in known}
            )
        except Exception as err:  # rosbags' parsers raise their own error kinds
            raise BagReadError(
                f'{self.path}: {type_name}: cannot parse the definition in the bag: {err}'
            ) from err

    def _walk(self) -> Iterator[tuple[str, int, bytes, int, int]]:
        """
        Walk every file; yield (topic, log time, buffer, start, end) per message.

        The message bytes are ``buffer[start:end]``: slicing is left to the caller, so messages
        nobody keeps are never copied.
        """
        self.truncation = None
        self.integrity = Integrity(
            storage=self.storage, message_compression=self.message_compression
        )
        problems: list[str] = []
        if self.layout is BagLayout.DIRECTORY_WITHOUT_METADATA:
            problems.append(f'no {METADATA_FILE} (the writer did not close the bag)')
        if self.storage != MCAP_STORAGE:
            walked = yield from self._walk_rosbags()
        else:
            # Inline (not a helper generator): every message passes through each level.
            walked = 0
            for file in self.files:
                state = _FileState()
                try:
                    with open(file, 'rb') as stream:
                        if self.file_compression:
                            cut = yield from self._walk_compressed_file(file, stream, state)
                        else:
                            size = os.fstat(stream.fileno()).st_size
                            walk = self._walk_file(file, stream, state, size)
                            if self.message_compression:
                                walk = self._decompressed_messages(file, walk)
                            cut = yield from walk
                except OSError as err:
                    raise BagReadError(f'{file}: cannot read: {err}') from err
                walked += state.messages
                if cut:
                    problems.append(cut)
        listed = (self.metadata or {}).get('message_count')
        self.integrity.count_checked = isinstance(listed, int)
        if isinstance(listed, int) and walked < listed:
            problems.append(f'{METADATA_FILE} lists {listed} messages, the files hold {walked}')
        self.truncation = '; '.join(problems) if problems else None

    def _walk_compressed_file(
        self, file: Path, stream: BinaryIO, state: _FileState
    ) -> Generator[tuple[str, int, bytes, int, int], None, str | None]:
        """Walk a zstd-compressed MCAP file as it decompresses; return what is missing."""
        import zstandard

        if os.fstat(stream.fileno()).st_size == 0:
            raise BagReadError(f'{file}: empty file (0 bytes): not a zstd-compressed MCAP file')
        self.integrity.decompressed_files += 1
        try:
            # A frame may carry a checksum of its content (zstd checks it as it decompresses);
            # rosbag2's and rosbags' compressors write none.
            header = stream.read(_ZSTD_FRAME_HEADER_MAX_BYTES)
            stream.seek(0)
            if zstandard.get_frame_parameters(header).has_checksum:
                self.integrity.file_checksums += 1
        except zstandard.ZstdError as err:
            raise BagReadError(f'{file}: not a zstd-compressed file: {err}') from err
        reader = _FullReader(
            zstandard.ZstdDecompressor().stream_reader(stream, read_across_frames=True)
        )
        name = file.name.removesuffix(f'.{self.file_compression}')
        walk = self._walk_file(file.with_name(name), reader, state, None)
        if self.message_compression:
            walk = self._decompressed_messages(file, walk)
        try:
            cut = yield from walk
            if cut is None:
                reader.read(1)   # past the footer, to the frame's end: where zstd checks it
            return cut
        except zstandard.ZstdError as err:
            self.integrity.problems.append(
                f'{file.name}: does not decompress after {reader.position} bytes: {err}')
            return f'{file.name}: unreadable after {reader.position} decompressed bytes'

    def _decompressed_messages(
        self, file: Path, walk: Generator[tuple[str, int, bytes, int, int], None, str | None]
    ) -> Generator[tuple[str, int, bytes, int, int], None, str | None]:
        """Decompress each message a walk yields; count those that do not decompress."""
        import zstandard

        decompressor = zstandard.ZstdDecompressor()
        failed = 0
        first_failure = ''
        while True:
            try:
                topic, log_time, buffer, start, end = next(walk)
            except StopIteration as stop:
                cut: str | None = stop.value
                break
            try:
                # A frame without its content size (streamed) decompresses through an object.
                data = decompressor.decompressobj().decompress(buffer[start:end])
            except zstandard.ZstdError as err:
                failed += 1
                first_failure = first_failure or f'{topic} at record time {log_time} ns: {err}'
                continue
            yield topic, log_time, data, 0, len(data)
        if failed:
            self.integrity.problems.append(
                f'{file.name}: {_count(failed, "message")} not decompressing (first: '
                f'{first_failure}): not read')
        return cut

    def _walk_rosbags(self) -> Generator[tuple[str, int, bytes, int, int], None, int]:
        """Read a storage without a record walker (sqlite3) with rosbags; return the count."""
        from rosbags.highlevel import AnyReader, AnyReaderError

        if self.file_compression:
            self.integrity.unchecked_files += len(self.files)
        else:
            for file in self.files:
                self._check_database(file)
        # A closed bag is read through its metadata.yaml (which says what is compressed); the
        # databases a killed writer left, file by file.
        sources = [self.path] if self.metadata is not None else list(self.files)
        walked = 0
        try:
            with AnyReader(sources, default_typestore=_shared_typestore()) as reader:
                for connection in reader.connections:
                    self._take_connection(connection)
                for connection, log_time, data in reader.messages():
                    walked += 1
                    raw = data if type(data) is bytes else bytes(data)
                    yield self._table_name(connection.topic), log_time, raw, 0, len(raw)
        except AnyReaderError as err:
            damage = ''.join(f' ({problem})' for problem in self.integrity.problems[:1])
            raise BagReadError(
                f'{self.path}: cannot open the {self.storage} bag: {err}{damage}') from err
        except Exception as err:  # rosbags, its SQLite driver and zstd raise their own kinds
            damage = ''.join(f' ({problem})' for problem in self.integrity.problems[:1])
            raise BagReadError(
                f'{self.path}: cannot read the {self.storage} bag: {err}{damage}') from err
        return walked

    def _check_database(self, file: Path) -> None:
        """Run SQLite's structure check on one database file; a failure is a problem."""
        import sqlite3

        try:
            # immutable: read as it is, with no lock and no journal recovery (a read-only look).
            with contextlib.closing(
                sqlite3.connect(f'file:{file}?immutable=1', uri=True)
            ) as database:
                answers = [row[0] for row in database.execute('PRAGMA quick_check')]
        except sqlite3.DatabaseError as err:
            self.integrity.problems.append(f'{file.name}: not a readable SQLite database: {err}')
            return
        self.integrity.structure_checks += 1
        if answers != [SQLITE_CHECK_OK]:
            self.integrity.problems.append(
                f'{file.name}: SQLite structure check failed: {"; ".join(map(str, answers))}')

    def _take_connection(self, connection: Connection) -> None:
        """Register a topic (and its message definition) from a rosbags connection."""
        from rosbags.rosbag2.metadata import dump_qos_v9

        definition = connection.msgdef
        if (definition.format is not MessageDefinitionFormat.NONE
                and connection.msgtype not in self._schema_text):
            encoding = ('ros2idl' if definition.format is MessageDefinitionFormat.IDL
                        else 'ros2msg')
            self._schema_text[connection.msgtype] = (encoding, definition.data)
        name = self._table_name(connection.topic)
        if name in self._topics:
            return
        info = self._metadata_topics.get(connection.topic)
        if info is None:
            extension = connection.ext
            info = TopicInfo(
                name=connection.topic,
                type_name=connection.msgtype,
                encoding=str(getattr(extension, 'serialization_format', CDR_ENCODING)),
                offered_qos=_parse_qos_profiles(
                    dump_qos_v9(list(getattr(extension, 'offered_qos_profiles', [])))),
            )
        self._topics[name] = replace(info, name=name)

    def _walk_file(
        self, file: Path, stream: BinaryIO | _FullReader, state: _FileState, size: int | None
    ) -> Generator[tuple[str, int, bytes, int, int], None, str | None]:
        """
        Walk one MCAP file; return None when it is complete, else what is missing.

        ``size`` is the file's size, None when it is unknown (a decompressing stream): then a
        record is read as far as the stream goes.
        """
        if size == 0:
            raise BagReadError(f'{file}: empty file (0 bytes): not an MCAP file')
        magic = stream.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC[:len(magic)]:
            raise BagReadError(f'{file}: not an MCAP file (bad magic {magic[:8]!r})')
        if len(magic) < len(MCAP_MAGIC):
            return f'{file.name}: cut at byte {len(magic)}, inside the MCAP magic'
        offset = len(MCAP_MAGIC)
        data_crc = zlib.crc32(magic)
        while True:
            prefix = stream.read(_RECORD_PREFIX.size)
            if not prefix:
                return f'{file.name}: ends at byte {offset} without an MCAP footer'
            if len(prefix) < _RECORD_PREFIX.size:
                return f'{file.name}: cut at byte {offset}, inside a record header'
            opcode, length = _RECORD_PREFIX.unpack(prefix)
            if size is None:
                body = stream.read(length)
            else:
                available = size - offset - _RECORD_PREFIX.size
                body = stream.read(min(length, max(available, 0)))
            if opcode == _OP_DATA_END and len(body) == length:
                self._check_data_section(file, offset, body, data_crc)
            else:
                data_crc = zlib.crc32(body, zlib.crc32(prefix, data_crc))
            if len(body) < length:
                recovered = 0
                if opcode == _OP_CHUNK:
                    for item in self._walk_records(file, _partial_chunk_records(body), state):
                        recovered += 1
                        yield item
                what = f'a {_opcode_name(opcode)} record'
                if opcode == _OP_CHUNK:
                    what += f' ({recovered} complete messages recovered from it)'
                return (
                    f'{file.name}: cut at byte {offset + _RECORD_PREFIX.size + len(body)}, '
                    f'inside {what} of {length} bytes'
                )
            record_offset = offset
            offset += _RECORD_PREFIX.size + length
            if opcode == _OP_CHUNK:
                yield from self._walk_records(
                    file, self._checked_chunk(file, record_offset, body), state
                )
            elif opcode == _OP_MESSAGE:
                yield from self._walk_records(
                    file, prefix + body, state
                )
            elif opcode in (_OP_SCHEMA, _OP_CHANNEL):
                self._take_definition(file, opcode, body, state)
            elif opcode == _OP_FOOTER:
                tail = stream.read(len(MCAP_MAGIC))
                if tail != MCAP_MAGIC:
                    return f'{file.name}: cut in the closing MCAP magic'
                return None
            # DataEnd, indexes, statistics, attachments, metadata: nothing to read from them

    def _checked_chunk(self, file: Path, offset: int, body: bytes) -> bytes:
        """Decompress a complete chunk and check its CRC; b'' when it does not decompress."""
        integrity = self.integrity
        integrity.chunks += 1
        where = f'{file.name}: chunk at byte {offset}'
        try:
            records = _chunk_records(file, body)
        except _CorruptChunkError as err:
            integrity.problems.append(f'{where}: {err}: its messages are not read')
            return b''
        (declared_size,) = _U64.unpack_from(body, _CHUNK_SIZE_OFFSET)
        if len(records) != declared_size:
            integrity.problems.append(
                f'{where}: holds {len(records)} bytes of records, its header says '
                f'{declared_size}')
        (recorded,) = _U32.unpack_from(body, _CHUNK_PREFIX.size - _U32.size)
        if recorded:
            integrity.chunks_with_crc += 1
            computed = zlib.crc32(records)
            if computed != recorded:
                integrity.problems.append(
                    f'{where}: CRC mismatch (recorded 0x{recorded:08x}, computed '
                    f'0x{computed:08x}): its records were altered after writing')
        return records

    def _check_data_section(self, file: Path, offset: int, body: bytes, computed: int) -> None:
        """Compare a DataEnd record's CRC with the CRC of every byte before it."""
        integrity = self.integrity
        integrity.data_sections += 1
        if len(body) < _U32.size:
            integrity.problems.append(f'{file.name}: DataEnd at byte {offset} is malformed')
            return
        (recorded,) = _U32.unpack_from(body, 0)
        if not recorded:
            return
        integrity.data_sections_with_crc += 1
        if recorded != computed:
            integrity.problems.append(
                f'{file.name}: data-section CRC mismatch over bytes 0-{offset} (recorded '
                f'0x{recorded:08x}, computed 0x{computed:08x}): the file was altered after '
                'writing')

    def _walk_records(
        self, file: Path, records: bytes, state: _FileState
    ) -> Iterator[tuple[str, int, bytes, int, int]]:
        """Walk the records of a chunk (or one top-level message); stop at an incomplete one."""
        unpack_record = _RECORD_PREFIX.unpack_from
        unpack_message = _MESSAGE_PREFIX.unpack_from
        topic_of = state.topic_of
        end = len(records)
        position = 0
        prefix_size = _RECORD_PREFIX.size
        message_prefix = _MESSAGE_PREFIX.size
        walked = 0
        try:
            while position + prefix_size <= end:
                opcode, length = unpack_record(records, position)
                body = position + prefix_size
                following = body + length
                if following > end:
                    return  # the partial record of a cut chunk
                if opcode == _OP_MESSAGE and length >= message_prefix:
                    channel_id, _, log_time, _ = unpack_message(records, body)
                    topic = topic_of.get(channel_id)
                    if topic is not None:
                        walked += 1
                        yield topic, log_time, records, body + message_prefix, following
                elif opcode in (_OP_SCHEMA, _OP_CHANNEL):
                    self._take_definition(file, opcode, records[body:following], state)
                position = following
        finally:
            state.messages += walked

    def _take_definition(self, file: Path, opcode: int, body: bytes, state: _FileState) -> None:
        try:
            stream = ReadDataStream(BytesIO(body))
            if opcode == _OP_SCHEMA:
                schema = Schema.read(stream)
                state.schemas[schema.id] = schema
                if schema.name not in self._schema_text:
                    self._schema_text[schema.name] = (
                        schema.encoding, schema.data.decode('utf-8', errors='replace')
                    )
                return
            channel = Channel.read(stream)
        except (McapError, struct.error, UnicodeDecodeError) as err:
            raise BagReadError(f'{file}: malformed MCAP {_opcode_name(opcode)} record') from err
        state.channels[channel.id] = channel
        name = self._table_name(channel.topic)
        state.topic_of[channel.id] = name
        if name not in self._topics:
            schema = state.schemas.get(channel.schema_id)
            self._topics[name] = replace(self._topic_info(channel, schema), name=name)

    def _topic_info(self, channel: Channel, schema: Schema | None) -> TopicInfo:
        from_metadata = self._metadata_topics.get(channel.topic)
        if from_metadata is not None:
            return from_metadata
        qos_text = channel.metadata.get('offered_qos_profiles', '')
        return TopicInfo(
            name=channel.topic,
            type_name=schema.name if schema is not None else '',
            encoding=channel.message_encoding,
            offered_qos=_parse_qos_profiles(qos_text),
        )


@functools.cache
def _shared_typestore() -> Any:
    """:return: the ROS 2 typestore, built once per process and never modified."""
    return get_typestore(TYPESTORE)


def _opcode_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f'opcode 0x{opcode:02x}'


def _split_chunk(body: bytes) -> tuple[str, int, int] | None:
    """Return (compression, records start, declared records length), None if too short."""
    header = _CHUNK_PREFIX.size
    if len(body) < header + _U32.size:
        return None
    (name_length,) = _U32.unpack_from(body, header)
    start = header + _U32.size + name_length
    if len(body) < start + _U64.size:
        return None
    compression = body[header + _U32.size:start].decode('ascii', errors='replace')
    (records_length,) = _U64.unpack_from(body, start)
    return compression, start + _U64.size, records_length


class _CorruptChunkError(EsdError, ValueError):
    """A complete chunk whose records cannot be recovered (its bytes were damaged)."""


def _chunk_records(file: Path, body: bytes) -> bytes:
    """
    Return the decompressed records of a complete chunk.

    :raises _CorruptChunkError: when the chunk is malformed or does not decompress.
    :raises BagReadError: for a compression this reader cannot decompress at all.
    """
    parts = _split_chunk(body)
    if parts is None:
        raise _CorruptChunkError('malformed MCAP chunk record')
    compression, start, length = parts
    data = body[start:start + length]
    if not compression:
        return data
    (uncompressed_size,) = _U64.unpack_from(body, _CHUNK_SIZE_OFFSET)
    try:
        if compression == 'zstd':
            import zstandard

            return zstandard.ZstdDecompressor().decompress(data, max_output_size=uncompressed_size)
        if compression == 'lz4':
            import lz4.frame

            return lz4.frame.decompress(data)
    except ImportError as err:
        raise BagReadError(f'{file}: {compression} chunks need the {err.name} module') from err
    except Exception as err:  # the decompressors raise their own error kinds
        raise _CorruptChunkError(f'the {compression} chunk does not decompress: {err}') from err
    raise BagReadError(f'{file}: unsupported MCAP chunk compression {compression!r}')


def _partial_chunk_records(body: bytes) -> bytes:
    """Return what can be decompressed of a chunk cut short (b'' when nothing can)."""
    parts = _split_chunk(body)
    if parts is None:
        return b''
    compression, start, _ = parts
    data = body[start:]
    try:
        if not compression:
            return data
        if compression == 'zstd':
            import zstandard

            # Streaming decompression gives everything up to the cut.
            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        if compression == 'lz4':
            import lz4.frame

            return lz4.frame.LZ4FrameDecompressor().decompress(data)
    except Exception:  # noqa: BLE001 - a cut stream may fail anywhere: recover nothing from it
        return b''
    return b''


def _load_metadata(path: Path) -> dict[str, Any]:
    try:
        # The C loader when libyaml is there: metadata.yaml grows with every topic.
        loader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
        data = yaml.load(path.read_text(encoding='utf-8'), Loader=loader)  # noqa: S506
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as err:
        raise BagReadError(f'{path}: cannot read the bag metadata: {err}') from err
    info = data.get('rosbag2_bagfile_information') if isinstance(data, dict) else None
    if not isinstance(info, dict):
        raise BagReadError(f'{path}: rosbag2_bagfile_information: missing')
    storage = info.get('storage_identifier', MCAP_STORAGE)
    if storage not in STORAGE_SUFFIXES:
        raise BagReadError(
            f'{path}: storage_identifier: {storage!r}: only {" and ".join(STORAGE_SUFFIXES)} '
            'bags can be read'
        )
    return info


def _compression(path: Path, metadata: dict[str, Any]) -> str:
    """
    Return how a closed bag is compressed, from its metadata.

    :param path: the metadata file (for the message).
    :param metadata: its rosbag2_bagfile_information.
    :return: '' (none, or MCAP chunks), FILE_COMPRESSION or MESSAGE_COMPRESSION.
    :raises BagReadError: for a mode or format this reader cannot decompress.
    """
    mode = str(metadata.get('compression_mode') or '').lower()
    if mode in NO_COMPRESSION:
        return ''
    if mode not in (FILE_COMPRESSION, MESSAGE_COMPRESSION):
        raise BagReadError(f'{path}: compression_mode: {mode!r}: unknown (FILE, MESSAGE or '
                           'none)')
    compression_format = str(metadata.get('compression_format') or '').lower()
    if compression_format != ZSTD_FORMAT:
        raise BagReadError(f'{path}: compression_format: {compression_format!r}: only '
                           f'{ZSTD_FORMAT} can be decompressed')
    return mode


def _files_from_metadata(directory: Path, metadata: dict[str, Any], storage: str) -> list[Path]:
    names = metadata.get('relative_file_paths') or []
    files = [directory / str(name) for name in names]
    missing = [str(file) for file in files if not file.is_file()]
    if missing:
        raise BagReadError(f'{directory}: relative_file_paths: missing {", ".join(missing)}')
    suffix = STORAGE_SUFFIXES[storage]
    if not files:
        files = sorted(directory.glob(f'*{suffix}'))
    if not files:
        raise BagReadError(f'{directory}: no {suffix} file in the bag')
    return files


def _idl_parts(text: str) -> list[str]:
    """
    Split a ros2idl schema into its IDL documents.

    :param text: one IDL, or rosbag2's concatenation (a separator line and ``IDL: <type>``
        before each type's IDL).
    :return: the IDL documents.
    """
    if not text.startswith(_IDL_SEPARATOR + _IDL_PREFIX):
        return [text]
    return [part.split('\n', 1)[1] if '\n' in part else ''
            for part in text.split(_IDL_SEPARATOR)[1:]]


class _FullReader:
    """A stream whose ``read(n)`` gives n bytes unless it ends, read in bounded pieces."""

    def __init__(self, stream: Any) -> None:
        self._stream = stream
        self.position = 0

    def read(self, size: int) -> bytes:
        """
        Read up to ``size`` bytes: fewer only at the end of the stream.

        :param size: how many bytes.
        :return: the bytes.
        """
        pieces = []
        remaining = size
        while remaining > 0:
            piece = self._stream.read(min(remaining, _STREAM_READ_BYTES))
            if not piece:
                break
            pieces.append(piece)
            remaining -= len(piece)
        data = b''.join(pieces)
        self.position += len(data)
        return data


def _parse_qos_profiles(value: Any) -> tuple[dict[str, Any], ...]:
    """Parse rosbag2 offered_qos_profiles: a list (metadata v9+) or a YAML string."""
    if isinstance(value, str):
        if not value.strip():
            return ()
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError:
            return ()
    if not isinstance(value, list):
        return ()
    return tuple(profile for profile in value if isinstance(profile, dict))


def _topics_from_metadata(metadata: dict[str, Any] | None) -> dict[str, TopicInfo]:
    topics: dict[str, TopicInfo] = {}
    for entry in (metadata or {}).get('topics_with_message_count') or []:
        meta = entry.get('topic_metadata', {}) if isinstance(entry, dict) else {}
        name = meta.get('name')
        if not name:
            continue
        topics[name] = TopicInfo(
            name=name,
            type_name=str(meta.get('type', '')),
            encoding=str(meta.get('serialization_format', CDR_ENCODING)),
            offered_qos=_parse_qos_profiles(meta.get('offered_qos_profiles')),
        )
    return topics


def _byte_order(data: bytes) -> str:
    """Return the struct byte order of a CDR message from its encapsulation header."""
    return '<' if len(data) > 1 and data[1] & 1 else '>'


def leading_stamps_ns(data: Sequence[bytes], *, topic: str = '') -> np.ndarray:
    """
    Read the leading stamp (header stamp, or a Time as first field) of CDR messages.

    :param data: serialized messages or their first HEAD_BYTES.
    :param topic: for the error message.
    :return: (N,) stamps in ns.
    :raises BagReadError: naming the topic when a message is too short.
    """
    if any(len(message) < HEAD_BYTES for message in data):
        index = next(i for i, message in enumerate(data) if len(message) < HEAD_BYTES)
        raise BagReadError(f'{topic}: message {index} is too short for a stamp')
    if not data:
        return np.zeros(0, dtype=np.int64)
    heads = np.frombuffer(
        b''.join([message[:HEAD_BYTES] for message in data]), dtype=np.uint8
    ).reshape(len(data), HEAD_BYTES)
    stamps = np.empty(len(data), dtype=np.int64)
    little = (heads[:, 1] & 1).astype(bool)
    for order, rows in (('<', little), ('>', ~little)):
        if np.any(rows):
            sec = heads[rows, 4:8].copy().view(f'{order}i4')[:, 0].astype(np.int64)
            nanosec = heads[rows, 8:12].copy().view(f'{order}u4')[:, 0].astype(np.int64)
            stamps[rows] = sec * NS_PER_S + nanosec
    return stamps


def stamped_vectors(
    data: Sequence[bytes], type_name: str, *, topic: str = ''
) -> tuple[np.ndarray, np.ndarray]:
    """
    Decode header-stamped messages of fixed numeric layout (PoseStamped, TwistStamped, ...).

    When every message has the same length and byte order (one frame_id, the usual case) the
    whole topic is decoded at once with numpy; otherwise message by message with struct.

    :param data: whole serialized messages of one topic.
    :param type_name: their type, a key of STAMPED_VECTOR_LENGTHS.
    :param topic: for the error message.
    :return: stamps (N,) in ns and values (N, k) (k doubles after the header).
    :raises BagReadError: naming the topic for an unsupported type or a malformed message.
    """
    width = STAMPED_VECTOR_LENGTHS.get(type_name)
    if width is None:
        raise BagReadError(f'{topic}: expected one of {", ".join(STAMPED_VECTOR_LENGTHS)}, '
                           f'the bag has {type_name or "an untyped channel"}')
    count = len(data)
    if count == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, width))
    length = len(data[0])
    if all(len(message) == length for message in data) and length >= HEAD_BYTES + 4:
        rows = np.frombuffer(b''.join(data), dtype=np.uint8).reshape(count, length)
        if np.all(rows[:, 1] == rows[0, 1]) and np.all(rows[:, 12:16] == rows[0, 12:16]):
            order = _byte_order(data[0])
            offset = _values_offset(data[0], order)
            if offset + 8 * width <= length:
                sec = rows[:, 4:8].copy().view(f'{order}i4')[:, 0].astype(np.int64)
                nanosec = rows[:, 8:12].copy().view(f'{order}u4')[:, 0].astype(np.int64)
                values = rows[:, offset:offset + 8 * width].copy().view(f'{order}f8')
                return sec * NS_PER_S + nanosec, values.astype(float)
    stamps = np.empty(count, dtype=np.int64)
    values = np.empty((count, width))
    for index, message in enumerate(data):
        order = _byte_order(message)
        try:
            sec, nanosec = struct.unpack_from(order + 'iI', message, CDR_HEADER_BYTES)
            offset = _values_offset(message, order)
            values[index] = struct.unpack_from(f'{order}{width}d', message, offset)
        except struct.error as err:
            raise BagReadError(f'{topic}: message {index} is malformed: {err}') from err
        stamps[index] = sec * NS_PER_S + nanosec
    return stamps, values


def _values_offset(message: bytes, order: str) -> int:
    """Return the byte offset of the first double after a std_msgs/Header (CDR alignment)."""
    (frame_length,) = struct.unpack_from(order + 'I', message, HEAD_BYTES)
    end = HEAD_BYTES + 4 + frame_length
    # CDR aligns relative to the end of the encapsulation header.
    relative = end - CDR_HEADER_BYTES
    return CDR_HEADER_BYTES + -(-relative // _DOUBLE_ALIGNMENT) * _DOUBLE_ALIGNMENT


# --- Decoded messages, one by one (the run-level signals are in esd_ros.bags.signals) -------


def iter_messages(path: Path, topics: set[str] | None = None) -> Iterator[tuple[str, int, Any]]:
    """
    Iterate over the decoded messages of a bag in file order (a recorder's arrival order).

    :param path: bag directory or .mcap file.
    :param topics: only these topics (None: all).
    :return: an iterator of (topic, record time ns, message).
    :raises BagReadError: when the bag cannot be opened or a message not decoded.
    """
    reader = BagReader(path)
    for message in reader.messages(topics):
        info = reader.topics[message.topic]
        yield (
            message.topic,
            message.log_time_ns,
            reader.deserialize(message.data, info.type_name, topic=message.topic),
        )

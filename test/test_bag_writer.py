"""The bag writer against rosbags' writer, byte for byte except the CRCs it adds."""

from __future__ import annotations

from pathlib import Path
import random
import struct
import zlib

from mcap.reader import make_reader
from mcap.stream_reader import CRCValidationError, StreamReader
import pytest
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
import yaml
import zstandard

from esd_ros.bags.writer import BAG_FORMAT_VERSION, BagWriter, Compression, _rosbag_qos
from esd_ros.contract.topics import RECORDED_TOPICS
from esd_ros.ros.qos import topic_qos

LONG_PERIOD_S = 3600.0  # no flush by wall time during the test
# MCAP framing: opcode u8 + length u64; a Chunk body opens with start, end, uncompressed size
# (u64 each) and the records' CRC (u32), then the compression name and the records' length.
RECORD_PREFIX = struct.Struct('<BQ')
CHUNK_OPCODE, DATA_END_OPCODE, FOOTER_OPCODE = 0x06, 0x0F, 0x02
CHUNK_HEADER = struct.Struct('<QQQI')
MAGIC_BYTES = 8


def _crc_fields(data: bytes) -> list[tuple[int, int, bytes]]:
    """
    List the CRC fields of an MCAP file (top-level records).

    :param data: the whole file.
    :return: (offset of the u32 CRC, opcode, the CRC'd bytes) per Chunk and DataEnd record:
        a chunk's uncompressed records, the data section before DataEnd.
    """
    fields = []
    offset = MAGIC_BYTES
    while offset < len(data) - MAGIC_BYTES:
        opcode, length = RECORD_PREFIX.unpack_from(data, offset)
        body = offset + RECORD_PREFIX.size
        if opcode == CHUNK_OPCODE:
            _, _, size, _ = CHUNK_HEADER.unpack_from(data, body)
            (name_length,) = struct.unpack_from('<I', data, body + CHUNK_HEADER.size)
            name_end = body + CHUNK_HEADER.size + 4 + name_length
            compression = data[body + CHUNK_HEADER.size + 4:name_end].decode()
            (records_length,) = struct.unpack_from('<Q', data, name_end)
            records = data[name_end + 8:name_end + 8 + records_length]
            if compression == 'zstd':
                records = zstandard.ZstdDecompressor().decompress(records, max_output_size=size)
            fields.append((body + CHUNK_HEADER.size - 4, opcode, records))
        elif opcode == DATA_END_OPCODE:
            fields.append((body, opcode, data[:offset]))
        if opcode == FOOTER_OPCODE:
            break
        offset = body + length
    return fields


def _without_crcs(data: bytes) -> bytes:
    """:return: the file with every chunk and data-section CRC set to 0 (as rosbags writes)."""
    cleared = bytearray(data)
    for offset, _, _ in _crc_fields(data):
        cleared[offset:offset + 4] = bytes(4)
    return bytes(cleared)


def _messages(count: int, topics: int) -> list[tuple[int, int, bytes]]:
    """Make (topic index, record time, payload), times not sorted, sizes 1 B..20 kB."""
    rng = random.Random(20261212)
    return [(rng.randrange(topics), rng.randrange(10**12),
             rng.randbytes(rng.choice((1, 17, 100, 4000, 20000)))) for _ in range(count)]


def _write_both(tmp_path: Path, compression: Compression, count: int) -> tuple[Path, Path]:
    specs = RECORDED_TOPICS[:5]
    messages = _messages(count, len(specs))
    ours = BagWriter(tmp_path / 'ours' / 'bag', compression=compression,
                     flush_period_s=LONG_PERIOD_S, max_chunk_bytes=1 << 40)
    connections = [ours.add_topic(spec.name, spec.type_name, topic_qos(spec.name))
                   for spec in specs]
    for index, time_ns, payload in messages:
        ours.write(connections[index], time_ns, payload)
    ours.close()

    reference = Writer(tmp_path / 'rosbags' / 'bag', version=BAG_FORMAT_VERSION,
                       storage_plugin=StoragePlugin.MCAP)
    if compression is Compression.ZSTD:
        reference.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    reference.open()
    typestore = get_typestore(Stores.ROS2_KILTED)
    reference_connections = [
        reference.add_connection(spec.name, spec.type_name, typestore=typestore,
                                 offered_qos_profiles=[_rosbag_qos(topic_qos(spec.name))])
        for spec in specs
    ]
    for index, time_ns, payload in messages:
        reference.write(reference_connections[index], time_ns, payload)
    reference.close()
    return tmp_path / 'ours' / 'bag', tmp_path / 'rosbags' / 'bag'


@pytest.mark.parametrize(('compression', 'count'), [(Compression.NONE, 600),
                                                    (Compression.ZSTD, 200)])
def test_records_are_the_bytes_rosbags_writes(tmp_path: Path, compression: Compression,
                                              count: int) -> None:
    """Write rosbags' MCAP file and metadata, across several chunks, except for the CRCs."""
    ours, reference = _write_both(tmp_path, compression, count=count)
    if compression is Compression.NONE:
        with (ours / 'bag.mcap').open('rb') as stream:
            assert len(make_reader(stream).get_summary().chunk_indexes) >= 2  # 1 MiB chunks
    data = (ours / 'bag.mcap').read_bytes()
    expected = (reference / 'bag.mcap').read_bytes()
    assert data != expected   # the CRCs differ: rosbags writes 0
    assert _without_crcs(data) == expected
    assert (ours / 'metadata.yaml').read_text() == (reference / 'metadata.yaml').read_text()


@pytest.mark.parametrize('compression', [Compression.NONE, Compression.ZSTD])
def test_chunk_and_data_section_crcs_are_written(tmp_path: Path,
                                                 compression: Compression) -> None:
    """Set each CRC to zlib.crc32 of what it covers; mcap's readers validate them."""
    ours, _ = _write_both(tmp_path, compression, count=300)
    path = ours / 'bag.mcap'
    data = path.read_bytes()
    fields = _crc_fields(data)
    assert [opcode for _, opcode, _ in fields].count(CHUNK_OPCODE) >= 2
    assert fields[-1][1] == DATA_END_OPCODE
    for offset, _, covered in fields:
        (crc,) = struct.unpack_from('<I', data, offset)
        assert crc == zlib.crc32(covered) != 0
    with path.open('rb') as stream:
        assert len(list(StreamReader(stream, validate_crcs=True).records)) > 300
    with path.open('rb') as stream:
        assert sum(1 for _ in make_reader(stream, validate_crcs=True).iter_messages()) == 300
    if compression is Compression.NONE:
        # One flipped byte in the last message of the first chunk: mcap's reader refuses it.
        offset, _, records = fields[0]
        damaged = bytearray(data)
        damaged[data.index(records, offset) + len(records) - 1] ^= 0xFF
        path.write_bytes(bytes(damaged))
        with path.open('rb') as stream, pytest.raises(CRCValidationError):
            list(StreamReader(stream, validate_crcs=True).records)


def test_every_offered_profile_is_written_with_every_policy(tmp_path: Path) -> None:
    """Write one profile per publisher, each policy as rosbag2 writes it, channel = metadata."""
    from rclpy.duration import Duration
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        LivelinessPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    # As the ROS graph reports a publisher (history UNKNOWN, depth 0), and as a node builds one
    # (durations 0: unspecified, i.e. infinite).
    announced = QoSProfile(history=HistoryPolicy.UNKNOWN, depth=0,
                           reliability=ReliabilityPolicy.BEST_EFFORT,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL,
                           deadline=Duration(seconds=0.25), lifespan=Duration(seconds=3),
                           liveliness=LivelinessPolicy.MANUAL_BY_TOPIC,
                           liveliness_lease_duration=Duration(nanoseconds=1500))
    built = topic_qos(RECORDED_TOPICS[0].name)
    writer = BagWriter(tmp_path / 'bag', flush_period_s=LONG_PERIOD_S)
    writer.add_topic('/x', 'std_msgs/msg/String', [announced, built])
    writer.close()
    info = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    profiles = info['rosbag2_bagfile_information']['topics_with_message_count'][0][
        'topic_metadata']['offered_qos_profiles']
    infinite = {'sec': 9223372036, 'nsec': 854775807}
    assert profiles == [
        {'history': 'unknown', 'depth': 0, 'reliability': 'best_effort',
         'durability': 'transient_local', 'deadline': {'sec': 0, 'nsec': 250_000_000},
         'lifespan': {'sec': 3, 'nsec': 0}, 'liveliness': 'manual_by_topic',
         'liveliness_lease_duration': {'sec': 0, 'nsec': 1500},
         'avoid_ros_namespace_conventions': False},
        {'history': 'keep_last', 'depth': built.depth, 'reliability': 'reliable',
         'durability': built.durability.name.lower(), 'deadline': infinite,
         'lifespan': infinite, 'liveliness': 'system_default',
         'liveliness_lease_duration': infinite, 'avoid_ros_namespace_conventions': False},
    ]
    with (tmp_path / 'bag' / 'bag.mcap').open('rb') as stream:
        (channel,) = make_reader(stream).get_summary().channels.values()
    assert yaml.safe_load(channel.metadata['offered_qos_profiles']) == profiles


def test_flush_hands_everything_to_the_os(tmp_path: Path) -> None:
    """Make every message written so far readable from the file before any close."""
    from mcap.exceptions import McapError
    from mcap.records import Message

    writer = BagWriter(tmp_path / 'bag', flush_period_s=LONG_PERIOD_S, max_chunk_bytes=1 << 40)
    connection = writer.add_topic('/x', 'std_msgs/msg/String', topic_qos(RECORDED_TOPICS[0].name))
    for index in range(10):
        writer.write(connection, index, b'\x00\x01\x00\x00\x02\x00\x00\x00a\x00')
    mcap = tmp_path / 'bag' / 'bag.mcap'

    def on_disk() -> int:
        count = 0
        with mcap.open('rb') as stream:
            try:
                for record in StreamReader(stream, emit_chunks=False).records:
                    count += isinstance(record, Message)
            except (McapError, EOFError):
                pass   # no footer yet: everything before the end has been counted
        return count

    assert on_disk() == 0
    writer.flush()
    assert on_disk() == 10 and writer.flushes == 1
    writer.close()
    writer.flush()   # after the close: nothing to do

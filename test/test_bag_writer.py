"""The bag writer's own message records against rosbags' writer, byte for byte."""

from __future__ import annotations

from pathlib import Path
import random

from mcap.reader import make_reader
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from esd_ros.bag_writer import BAG_FORMAT_VERSION, BagWriter, Compression, _rosbag_qos
from esd_ros.topics import RECORDED_TOPICS, topic_qos

LONG_PERIOD_S = 3600.0  # no flush by wall time during the test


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


def test_records_are_the_bytes_rosbags_writes(tmp_path: Path) -> None:
    """Write the same MCAP file and metadata as rosbags, across several 1 MiB chunks."""
    ours, reference = _write_both(tmp_path, Compression.NONE, count=600)
    with (ours / 'bag.mcap').open('rb') as stream:
        assert len(make_reader(stream).get_summary().chunk_indexes) >= 2  # 1 MiB chunks closed
    assert (ours / 'bag.mcap').read_bytes() == (reference / 'bag.mcap').read_bytes()
    assert (ours / 'metadata.yaml').read_text() == (reference / 'metadata.yaml').read_text()


def test_compressed_records_are_the_bytes_rosbags_writes(tmp_path: Path) -> None:
    """Write the same zstd-compressed MCAP file and metadata as rosbags."""
    ours, reference = _write_both(tmp_path, Compression.ZSTD, count=200)
    assert (ours / 'bag.mcap').read_bytes() == (reference / 'bag.mcap').read_bytes()
    assert (ours / 'metadata.yaml').read_text() == (reference / 'metadata.yaml').read_text()

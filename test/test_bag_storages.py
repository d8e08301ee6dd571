"""Bags of other storages and compressions: sqlite3, zstd files, zstd messages (rosbag2's)."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path
import re
import shutil
from typing import Any

import pytest
from rosbags.convert.converter import convert
import yaml
import zstandard

from esd_ros.bags.reader import BagLayout, BagReader, BagReadError
from esd_ros.cli import main as esd_main

SIM_SECONDS = '1'
BAG_VERSION = 9
# (storage, compression, mode) as rosbags-convert takes them (--dst-storage, --compress,
# --compress-mode): what `ros2 bag record` writes on Humble/Iron (sqlite3), and rosbag2's file
# and message compression.
CONVERSIONS = {
    'sqlite3': ('sqlite3', None, 'file'),
    'mcap-file-zstd': ('mcap', 'zstd', 'file'),
    'mcap-message-zstd': ('mcap', 'zstd', 'message'),
    'sqlite3-message-zstd': ('sqlite3', 'zstd', 'message'),
}
# What each conversion's integrity line must say (the checks made, and those that cannot be).
INTEGRITY_WORDS = {
    'sqlite3': ('sqlite3 storage has no CRCs (none checked)', 'PRAGMA quick_check) in 1 file',
                'message count checked against metadata.yaml'),
    'mcap-file-zstd': ('chunk CRCs not recorded', '1 zstd-compressed file decompressed first'),
    'mcap-message-zstd': ('chunk CRCs not recorded', 'each message zstd-compressed'),
    'sqlite3-message-zstd': ('sqlite3 storage has no CRCs', 'PRAGMA quick_check',
                             'each message zstd-compressed'),
}


def _verify_json(bag: Path) -> tuple[int, dict[str, Any]]:
    """Run `esd verify --json` in this process; return its status and report."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        status = esd_main(['verify', str(bag), '--json'])
    return status, json.loads(out.getvalue())


@pytest.fixture(scope='module')
def sim_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Record a bag with `esd sim scenario1 --duration 1` (our writer: CRCs on)."""
    bag = tmp_path_factory.mktemp('storages') / 'sim'
    with contextlib.redirect_stdout(io.StringIO()):
        esd_main(['sim', 'scenario1', '--duration', SIM_SECONDS, '--bag', str(bag)])
    assert (bag / 'metadata.yaml').is_file()
    return bag


@pytest.fixture(scope='module')
def sim_report(sim_bag: Path) -> tuple[int, dict[str, Any]]:
    """`esd verify --json` of the recorded bag."""
    return _verify_json(sim_bag)


def _convert(source: Path, destination: Path, name: str) -> Path:
    storage, compression, mode = CONVERSIONS[name]
    convert([source], destination, storage, BAG_VERSION, compression, mode, None, None,
            [], [], [], [])
    return destination


def _min_h(report: dict[str, Any]) -> dict[str, float]:
    return {item['label']: item['min_value'] for item in report['constraints']}


@pytest.mark.parametrize('name', list(CONVERSIONS))
def test_converted_bag_gets_the_same_verdict(sim_bag: Path, sim_report, tmp_path: Path,
                                             name: str) -> None:
    """Judge a bag rewritten in another storage/compression as the original, numbers and all."""
    status, original = sim_report
    bag = _convert(sim_bag, tmp_path / name, name)
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    storage, compression, mode = CONVERSIONS[name]
    assert info['storage_identifier'] == storage
    if compression:
        assert info['compression_mode'].lower() == mode
    if mode == 'file' and compression:
        assert all(path.endswith('.mcap.zstd') for path in info['relative_file_paths'])
    converted_status, converted = _verify_json(bag)
    assert converted_status == status
    assert converted['verdict'] == original['verdict']
    assert _min_h(converted) == _min_h(original)   # the same samples: the same floats
    assert converted['samples'] == original['samples']
    assert converted['message_counts'] == original['message_counts']
    assert converted['completeness']['complete'] == original['completeness']['complete']
    assert not converted['truncated']
    description = converted['integrity']['description']
    for words in INTEGRITY_WORDS[name]:
        assert words in description, description
    assert converted['integrity']['problems'] == []
    # Our own bag's line is unchanged: CRCs counted and checked.
    assert original['integrity']['description'] == (
        f"{original['integrity']['chunks']} chunk CRCs checked, data-section CRC checked")


def test_killed_sqlite3_writer_is_read_without_metadata(sim_bag: Path, tmp_path: Path) -> None:
    """Read a sqlite3 bag that lost its metadata.yaml (writer killed) and call it truncated."""
    bag = _convert(sim_bag, tmp_path / 'sqlite3', 'sqlite3')
    (bag / 'metadata.yaml').unlink()
    reader = BagReader(bag)
    assert reader.layout is BagLayout.DIRECTORY_WITHOUT_METADATA
    contents = reader.read()
    assert contents.truncated and 'metadata.yaml' in contents.truncation
    assert contents.message_counts == {
        topic: count for topic, count in BagReader(sim_bag).read().message_counts.items()
    }
    status, report = _verify_json(bag)
    assert report['verdict'] == 'INCOMPLETE' and status == 4


def test_damaged_sqlite3_database_is_named(sim_bag: Path, tmp_path: Path) -> None:
    """Refuse a sqlite3 bag whose database is damaged, naming the bag and what SQLite says."""
    bag = _convert(sim_bag, tmp_path / 'sqlite3', 'sqlite3')
    database = next(bag.glob('*.db3'))
    data = bytearray(database.read_bytes())
    page = 4096
    for offset in range(2 * page, len(data), 7 * page):   # zero the start of every 7th page
        data[offset:offset + 64] = bytes(64)
    database.write_bytes(bytes(data))
    with pytest.raises(BagReadError, match=f'{re.escape(str(bag))}.*sqlite3.*malformed'):
        BagReader(bag).read()


def test_damaged_compressed_message_is_a_problem(sim_bag: Path, tmp_path: Path) -> None:
    """Skip a zstd message that no longer decompresses, name it as a problem, read the others."""
    bag = _convert(sim_bag, tmp_path / 'message', 'mcap-message-zstd')
    mcap = next(bag.glob('*.mcap'))
    data = bytearray(mcap.read_bytes())
    frame_magic = b'\x28\xb5\x2f\xfd'
    frame = data.index(frame_magic, len(data) // 2)   # some message's zstd frame
    data[frame:frame + len(frame_magic)] = bytes(len(frame_magic))
    mcap.write_bytes(bytes(data))
    contents = BagReader(bag).read()
    problems = contents.integrity.problems
    assert len(problems) == 1 and '1 message not decompressing' in problems[0], problems
    assert contents.message_count == BagReader(sim_bag).read().message_count - 1


def test_cut_compressed_file_is_truncated(sim_bag: Path, tmp_path: Path) -> None:
    """Read a .mcap.zstd cut short up to the cut, and say it is truncated."""
    bag = _convert(sim_bag, tmp_path / 'file', 'mcap-file-zstd')
    compressed = next(bag.glob('*.mcap.zstd'))
    data = compressed.read_bytes()
    compressed.write_bytes(data[:len(data) // 2])
    contents = BagReader(bag).read()
    assert contents.truncated
    assert 0 < contents.message_count < BagReader(sim_bag).read().message_count


def test_zstd_checksum_of_a_compressed_file_is_checked(sim_bag: Path, tmp_path: Path) -> None:
    """Check a compressed file's zstd checksum when it has one; a damaged file is a problem."""
    bag = _convert(sim_bag, tmp_path / 'file', 'mcap-file-zstd')
    assert 'without a zstd checksum' in BagReader(bag).read().integrity.describe()
    compressed = next(bag.glob('*.mcap.zstd'))
    with compressed.open('rb') as stream:
        mcap = zstandard.ZstdDecompressor().stream_reader(stream).read()
    data = bytearray(zstandard.ZstdCompressor(write_checksum=True).compress(mcap))
    compressed.write_bytes(bytes(data))
    intact = BagReader(bag).read()
    assert 'its zstd checksum checked' in intact.integrity.describe()
    assert intact.integrity.intact and not intact.truncated
    data[len(data) // 2] ^= 0x40
    compressed.write_bytes(bytes(data))
    damaged = BagReader(bag).read()
    assert damaged.integrity.problems
    assert damaged.integrity.problems[0].startswith(f'{compressed.name}: does not decompress')


def test_unknown_storage_and_compression_are_named(sim_bag: Path, tmp_path: Path) -> None:
    """Refuse a storage or a compression format this reader cannot read, naming it."""
    bag = tmp_path / 'bag'
    shutil.copytree(sim_bag, bag)
    metadata = bag / 'metadata.yaml'
    text = metadata.read_text()
    metadata.write_text(text.replace('storage_identifier: mcap', 'storage_identifier: rosbag1'))
    with pytest.raises(BagReadError, match="storage_identifier: 'rosbag1'.*mcap and sqlite3"):
        BagReader(bag)
    info = yaml.safe_load(text)
    info['rosbag2_bagfile_information'].update(compression_mode='FILE', compression_format='lz4')
    metadata.write_text(yaml.safe_dump(info))
    with pytest.raises(BagReadError, match="compression_format: 'lz4': only zstd"):
        BagReader(bag)

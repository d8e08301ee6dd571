"""The bag reader: closed bags, bags cut short by a crash, bare .mcap files by other writers."""

from __future__ import annotations

from collections.abc import Sequence
import os
from pathlib import Path
import signal
import subprocess
import sys

from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
import numpy as np
import pytest
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from esd_ros.bags.reader import (
    BagLayout,
    BagReader,
    BagReadError,
    Keep,
    leading_stamps_ns,
    stamped_vectors,
)
from esd_ros.bags.signals import load_signals

TYPESTORE = get_typestore(Stores.ROS2_KILTED)
POSE_TYPE = 'geometry_msgs/msg/PoseStamped'
TWIST_TYPE = 'geometry_msgs/msg/TwistStamped'
POINT_TYPE = 'geometry_msgs/msg/PointStamped'
STRING_TYPE = 'std_msgs/msg/String'
ARRAY_TYPE = 'std_msgs/msg/Float64MultiArray'
CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
PERIOD_NS = 1_000_000
NS_PER_S = 1_000_000_000
# Enough /ee_pose messages for several 1 MiB MCAP chunks (~130 bytes each on disk).
MULTI_CHUNK_MESSAGES = 30_000


def _time(stamp_ns: int):
    sec, nanosec = divmod(stamp_ns, NS_PER_S)
    return TYPESTORE.types['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec)


def _header(stamp_ns: int, frame_id: str = 'base_link'):
    return TYPESTORE.types['std_msgs/msg/Header'](stamp=_time(stamp_ns), frame_id=frame_id)


def _vector(cls: str, values: Sequence[float]):
    return TYPESTORE.types[cls](x=float(values[0]), y=float(values[1]), z=float(values[2]))


def pose_message(stamp_ns: int, position: Sequence[float], frame_id: str = 'base_link'):
    """Build a geometry_msgs/PoseStamped (rosbags type)."""
    types = TYPESTORE.types
    pose = types['geometry_msgs/msg/Pose'](
        position=_vector('geometry_msgs/msg/Point', position),
        orientation=types['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0),
    )
    return types[POSE_TYPE](header=_header(stamp_ns, frame_id), pose=pose)


def twist_message(stamp_ns: int, linear: Sequence[float]):
    """Build a geometry_msgs/TwistStamped (rosbags type)."""
    twist = TYPESTORE.types['geometry_msgs/msg/Twist'](
        linear=_vector('geometry_msgs/msg/Vector3', linear),
        angular=_vector('geometry_msgs/msg/Vector3', (0.0, 0.0, 0.0)),
    )
    return TYPESTORE.types[TWIST_TYPE](header=_header(stamp_ns), twist=twist)


def point_message(stamp_ns: int, point: Sequence[float]):
    """Build a geometry_msgs/PointStamped (rosbags type)."""
    return TYPESTORE.types[POINT_TYPE](
        header=_header(stamp_ns), point=_vector('geometry_msgs/msg/Point', point)
    )


def string_message(text: str):
    """Build a std_msgs/String (rosbags type)."""
    return TYPESTORE.types[STRING_TYPE](data=text)


def clock_message(stamp_ns: int):
    """Build a rosgraph_msgs/Clock (rosbags type)."""
    return TYPESTORE.types[CLOCK_TYPE](clock=_time(stamp_ns))


def array_message(values: Sequence[float]):
    """Build a std_msgs/Float64MultiArray (rosbags type)."""
    types = TYPESTORE.types
    layout = types['std_msgs/msg/MultiArrayLayout'](dim=[], data_offset=0)
    return types[ARRAY_TYPE](layout=layout, data=np.asarray(values, dtype=np.float64))


def write_topics(
    path: Path,
    topics: dict[str, tuple[str, list[tuple[int, object]]]],
    *,
    zstd: bool = False,
    interleave: bool = True,
) -> Path:
    """
    Write a rosbag2 MCAP bag with rosbags: {topic: (type, [(record time ns, message), ...])}.

    :param path: bag directory to create.
    :param topics: the messages per topic.
    :param zstd: compress the chunks.
    :param interleave: write in record-time order across topics (as a recorder does).
    :return: the bag path.
    """
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    if zstd:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        entries = []
        for order, (topic, (type_name, messages)) in enumerate(topics.items()):
            connection = writer.add_connection(topic, type_name, typestore=TYPESTORE)
            for index, (time_ns, message) in enumerate(messages):
                entries.append((time_ns if interleave else 0, order, index, connection,
                                time_ns, TYPESTORE.serialize_cdr(message, type_name)))
        for *_, connection, time_ns, data in sorted(entries, key=lambda e: e[:3]):
            writer.write(connection, time_ns, data)
    return path


def pose_topic(count: int, start: Sequence[float] = (0.01, 0.0, 0.03)) -> tuple[str, list]:
    """Return count /ee_pose messages at 1 kHz along x."""
    messages = []
    for index in range(count):
        position = (start[0] + 1e-7 * index, start[1], start[2])
        messages.append((index * PERIOD_NS, pose_message(index * PERIOD_NS, position)))
    return POSE_TYPE, messages


def cut_bag(bag: Path, keep_fraction: float) -> Path:
    """Simulate a killed writer: keep the first part of the .mcap, delete metadata.yaml."""
    (bag / 'metadata.yaml').unlink()
    mcap = next(bag.glob('*.mcap'))
    data = mcap.read_bytes()
    mcap.write_bytes(data[:int(len(data) * keep_fraction)])
    return bag


def test_closed_bag_reads_every_message(tmp_path: Path) -> None:
    """Read a closed bag completely, with topic types and offered QoS from metadata.yaml."""
    bag = write_topics(tmp_path / 'bag', {
        '/ee_pose': pose_topic(500),
        '/scenario': (STRING_TYPE, [(0, string_message('name: x'))]),
    })
    reader = BagReader(bag)
    assert reader.layout is BagLayout.DIRECTORY
    contents = reader.read()
    assert not contents.truncated and contents.truncation is None
    assert contents.message_counts == {'/ee_pose': 500, '/scenario': 1}
    assert contents.topics['/ee_pose'].info.type_name == POSE_TYPE
    stamps, values = stamped_vectors(contents.topics['/ee_pose'].data, POSE_TYPE)
    np.testing.assert_array_equal(stamps, np.arange(500) * PERIOD_NS)
    np.testing.assert_allclose(values[:, 0], 0.01 + 1e-7 * np.arange(500), rtol=0, atol=0)
    scenario = contents.deserialize('/scenario', contents.topics['/scenario'].data[0])
    assert scenario.data == 'name: x'


def test_keep_policy_keeps_only_what_is_asked(tmp_path: Path) -> None:
    """Keep nothing, the stamp head, or whole messages per topic, counting all of them."""
    bag = write_topics(tmp_path / 'bag', {
        '/ee_pose': pose_topic(50),
        '/clock': (CLOCK_TYPE, [(i * PERIOD_NS, clock_message(i * PERIOD_NS))
                                for i in range(50)]),
        '/joint_command': (ARRAY_TYPE, [(i * PERIOD_NS, array_message([i, 0, 0]))
                                        for i in range(50)]),
    })
    reader = BagReader(bag)
    policy = {'/ee_pose': Keep.DATA, '/clock': Keep.HEAD, '/joint_command': Keep.NOTHING}
    contents = reader.read(lambda info: policy[info.name])
    assert contents.message_counts == {'/ee_pose': 50, '/clock': 50, '/joint_command': 50}
    assert contents.topics['/joint_command'].data == []
    assert all(len(head) == 12 for head in contents.topics['/clock'].data)
    np.testing.assert_array_equal(
        leading_stamps_ns(contents.topics['/clock'].data), np.arange(50) * PERIOD_NS
    )
    assert reader.has_leading_stamp(CLOCK_TYPE) and reader.has_leading_stamp(POSE_TYPE)
    assert not reader.has_leading_stamp(ARRAY_TYPE)


def test_frame_ids_of_different_lengths_decode_alike() -> None:
    """Decode a topic whose frame_id varies (per-message path) like a uniform one (numpy)."""
    uniform = [TYPESTORE.serialize_cdr(pose_message(i, (i, 2.0 * i, 3.0)), POSE_TYPE)
               for i in range(20)]
    mixed = [TYPESTORE.serialize_cdr(pose_message(i, (i, 2.0 * i, 3.0), 'f' * (i % 5)),
                                     POSE_TYPE) for i in range(20)]
    stamps_u, values_u = stamped_vectors(uniform, POSE_TYPE)
    stamps_m, values_m = stamped_vectors(mixed, POSE_TYPE)
    np.testing.assert_array_equal(stamps_u, stamps_m)
    np.testing.assert_array_equal(values_u, values_m)
    np.testing.assert_array_equal(values_u[:, 1], 2.0 * np.arange(20))


def test_wrong_type_for_a_vector_topic_is_named() -> None:
    """Refuse to read a String as a pose, naming the topic and the type found."""
    with pytest.raises(BagReadError, match='/ee_pose.*std_msgs/msg/String'):
        stamped_vectors([b'\x00\x01\x00\x00'], STRING_TYPE, topic='/ee_pose')


@pytest.mark.parametrize('zstd', [False, True])
def test_truncated_bag_is_read_up_to_the_cut(tmp_path: Path, zstd: bool) -> None:
    """Read every complete message of a bag cut mid-file without metadata, and say so."""
    bag = write_topics(tmp_path / 'bag', {'/ee_pose': pose_topic(MULTI_CHUNK_MESSAGES)},
                       zstd=zstd)
    cut_bag(bag, 0.6)
    reader = BagReader(bag)
    assert reader.layout is BagLayout.DIRECTORY_WITHOUT_METADATA
    contents = reader.read()
    assert contents.truncated
    assert 'metadata.yaml' in contents.truncation and 'cut at byte' in contents.truncation
    count = contents.message_counts['/ee_pose']
    assert 0 < count < MULTI_CHUNK_MESSAGES
    stamps, _ = stamped_vectors(contents.topics['/ee_pose'].data, POSE_TYPE)
    # Every message read is whole and the first `count` of the recording, in order.
    np.testing.assert_array_equal(stamps, np.arange(count) * PERIOD_NS)


def test_cut_inside_an_uncompressed_chunk_recovers_its_complete_messages(
        tmp_path: Path) -> None:
    """Recover every message before the cut from a partial, uncompressed last chunk."""
    topic = pose_topic(MULTI_CHUNK_MESSAGES)
    bag = write_topics(tmp_path / 'bag', {'/ee_pose': topic})
    mcap = next(bag.glob('*.mcap'))
    data = mcap.read_bytes()
    last_whole = 20_000  # in the middle of a chunk, not the first one
    payload = TYPESTORE.serialize_cdr(topic[1][last_whole][1], POSE_TYPE)
    end = data.find(payload) + len(payload)
    assert end > len(payload)
    (bag / 'metadata.yaml').unlink()
    mcap.write_bytes(data[:end + 5])   # into the record header of the next message
    contents = BagReader(bag).read()
    assert contents.message_counts['/ee_pose'] == last_whole + 1
    assert 'complete messages recovered' in contents.truncation


def test_killed_writer_leaves_a_readable_prefix(tmp_path: Path) -> None:
    """Read a bag whose writer process was SIGKILLed mid-recording (no footer, no metadata)."""
    bag = tmp_path / 'killed'
    script = f'''
import sys, time
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
sys.path.insert(0, {str(Path(__file__).parent)!r})
from test_bag_reader import POSE_TYPE, TYPESTORE, pose_topic
writer = Writer({str(bag)!r}, version=9, storage_plugin=StoragePlugin.MCAP)
writer.open()
connection = writer.add_connection('/ee_pose', POSE_TYPE, typestore=TYPESTORE)
for time_ns, message in pose_topic({MULTI_CHUNK_MESSAGES})[1]:
    writer.write(connection, time_ns, TYPESTORE.serialize_cdr(message, POSE_TYPE))
print('written', flush=True)
time.sleep(60)
'''
    process = subprocess.Popen([sys.executable, '-c', script], stdout=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline().strip() == 'written'
    finally:
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
    assert not (bag / 'metadata.yaml').exists()
    run = load_signals(bag)
    assert run.truncated
    count = len(run.pose_stamps_ns)
    # Whole chunks reached the disk, the last one (still in the writer's memory) did not.
    assert 0 < count < MULTI_CHUNK_MESSAGES
    np.testing.assert_array_equal(run.pose_stamps_ns, np.arange(count) * PERIOD_NS)


def test_bare_mcap_with_ros2msg_schemas(tmp_path: Path) -> None:
    """Read a bare .mcap written by another writer (mcap library, zstd, ros2msg schemas)."""
    path = tmp_path / 'foreign.mcap'
    with open(path, 'wb') as stream:
        writer = McapWriter(stream, compression=CompressionType.ZSTD)
        writer.start(profile='ros2', library='test')
        channels = {}
        for topic, type_name in (('/ee_pose', POSE_TYPE), ('/scenario', STRING_TYPE)):
            text, _ = TYPESTORE.generate_msgdef(type_name, ros_version=2)
            schema = writer.register_schema(type_name, 'ros2msg', text.encode())
            channels[topic] = writer.register_channel(
                topic, 'cdr', schema,
                metadata={'offered_qos_profiles': '- durability: transient_local\n'
                          '  reliability: reliable\n  depth: 1\n'} if topic == '/scenario'
                else {},
            )
        writer.add_message(channels['/scenario'], 0, TYPESTORE.serialize_cdr(
            string_message('hello'), STRING_TYPE), 0)
        for time_ns, message in pose_topic(100)[1]:
            writer.add_message(channels['/ee_pose'], time_ns,
                               TYPESTORE.serialize_cdr(message, POSE_TYPE), time_ns)
        writer.finish()
    reader = BagReader(path)
    assert reader.layout is BagLayout.MCAP_FILE
    run = load_signals(path)
    assert not run.truncated
    assert run.scenario_text == 'hello'
    assert run.message_counts == {'/ee_pose': 100, '/scenario': 1}
    reader.read()
    assert reader.topics['/scenario'].offered_qos[0]['durability'] == 'transient_local'


def test_not_a_bag_is_named(tmp_path: Path) -> None:
    """Name the path of something that is not a bag."""
    (tmp_path / 'notes.txt').write_text('hello')
    with pytest.raises(BagReadError, match='notes.txt'):
        BagReader(tmp_path / 'notes.txt')
    (tmp_path / 'fake.mcap').write_bytes(b'not an mcap file at all')
    with pytest.raises(BagReadError, match='not an MCAP file'):
        BagReader(tmp_path / 'fake.mcap').read()
    with pytest.raises(BagReadError, match='no such bag'):
        BagReader(tmp_path / 'missing')


def _our_bag(path: Path, *, zstd: bool = False, count: int = 3000) -> Path:
    """Write /ee_pose with the project's BagWriter (CRCs computed), small chunks."""
    from esd_ros.bags.writer import BagWriter, Compression
    from esd_ros.contract.topics import EE_POSE
    from esd_ros.ros.qos import topic_qos

    writer = BagWriter(path, compression=Compression.ZSTD if zstd else Compression.NONE,
                       max_chunk_bytes=64 * 1024)
    connection = writer.add_topic(EE_POSE, POSE_TYPE, topic_qos(EE_POSE))
    for time_ns, message in pose_topic(count)[1]:
        writer.write(connection, time_ns, TYPESTORE.serialize_cdr(message, POSE_TYPE))
    writer.close()
    return path


def test_crcs_are_checked_and_zero_crcs_reported_as_not_recorded(tmp_path: Path) -> None:
    """Check every chunk and the data section of our bags; count rosbags' CRC 0 as absent."""
    ours = BagReader(_our_bag(tmp_path / 'ours')).read()
    integrity = ours.integrity
    assert integrity.chunks >= 2 and integrity.chunks_with_crc == integrity.chunks
    assert integrity.data_sections == integrity.data_sections_with_crc == 1
    assert integrity.intact
    assert integrity.describe() == f'{integrity.chunks} chunk CRCs checked, data-section CRC ' \
        'checked'
    theirs = BagReader(write_topics(tmp_path / 'rosbags', {'/ee_pose': pose_topic(3000)})).read()
    assert theirs.integrity.intact and theirs.integrity.chunks_with_crc == 0
    assert theirs.integrity.describe().startswith('chunk CRCs not recorded')
    assert 'data-section CRC not recorded' in theirs.integrity.describe()


def test_a_byte_changed_after_writing_is_named(tmp_path: Path) -> None:
    """Name the chunk (file and offset) whose CRC disagrees, and the data section; read on."""
    bag = _our_bag(tmp_path / 'bag')
    mcap = next(bag.glob('*.mcap'))
    data = bytearray(mcap.read_bytes())
    payload = TYPESTORE.serialize_cdr(pose_topic(3000)[1][1500][1], POSE_TYPE)
    position = bytes(data).index(payload) + len(payload) - 1   # the last byte of a position
    data[position] ^= 0x01
    mcap.write_bytes(bytes(data))
    contents = BagReader(bag).read()
    problems = contents.integrity.problems
    assert len(problems) == 2, problems
    chunk_start = bytes(data).rfind(b'\x06', 0, position)
    assert problems[0].startswith('bag.mcap: chunk at byte ')
    assert int(problems[0].split('chunk at byte ')[1].split(':')[0]) <= chunk_start
    assert 'CRC mismatch' in problems[0] and 'altered after writing' in problems[0]
    assert problems[1].startswith('bag.mcap: data-section CRC mismatch')
    assert contents.message_counts == {'/ee_pose': 3000}   # still read: the caller decides


def test_a_damaged_compressed_chunk_is_a_problem_not_a_crash(tmp_path: Path) -> None:
    """Skip a complete zstd chunk that no longer decompresses, say which, read the others."""
    count = 20_000
    bag = _our_bag(tmp_path / 'bag', zstd=True, count=count)
    mcap = next(bag.glob('*.mcap'))
    data = bytearray(mcap.read_bytes())
    # The second chunk (the first holds the channel definitions): the magic of its zstd frame,
    # after the compression name and the u64 records length.
    second = bytes(data).index(b'zstd', bytes(data).index(b'zstd') + 1)
    frame = second + len(b'zstd') + 8
    assert data[frame:frame + 4] == b'\x28\xb5\x2f\xfd'
    data[frame:frame + 4] = bytes(4)
    mcap.write_bytes(bytes(data))
    contents = BagReader(bag).read()
    problems = contents.integrity.problems
    assert 'does not decompress' in problems[0] and 'its messages are not read' in problems[0]
    assert problems[1].startswith('bag.mcap: data-section CRC mismatch')
    assert 0 < contents.message_counts['/ee_pose'] < count


def test_an_empty_file_is_named(tmp_path: Path) -> None:
    """Refuse a 0-byte .mcap with a message that says it is empty."""
    (tmp_path / 'empty.mcap').write_bytes(b'')
    with pytest.raises(BagReadError, match='empty.mcap: empty file'):
        BagReader(tmp_path / 'empty.mcap').read()


def test_ros2idl_schema_in_rosbag2s_concatenated_form(tmp_path: Path) -> None:
    """Decode a type the typestore lacks from an IDL schema as rosbag2 writes it (concatenated)."""
    separator = '=' * 80 + '\n'
    idl = (f'{separator}IDL: test_msgs/msg/Sample\n'
           'module test_msgs { module msg { struct Sample { double value; }; }; };\n'
           f'{separator}IDL: test_msgs/msg/Other\n'
           'module test_msgs { module msg { struct Other { int32 count; }; }; };\n')
    path = tmp_path / 'idl.mcap'
    with open(path, 'wb') as stream:
        writer = McapWriter(stream)
        writer.start(profile='ros2', library='test')
        schema = writer.register_schema('test_msgs/msg/Sample', 'ros2idl', idl.encode())
        channel = writer.register_channel('/sample', 'cdr', schema)
        # CDR little endian: the header, then the double at offset 0 of the body.
        writer.add_message(channel, 0, b'\x00\x01\x00\x00' + np.float64(2.5).tobytes(), 0)
        writer.finish()
    contents = BagReader(path).read()
    message = contents.deserialize('/sample', contents.topics['/sample'].data[0])
    assert message.value == 2.5

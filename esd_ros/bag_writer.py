"""
Writing rosbag2 MCAP directories (metadata.yaml + .mcap) with rosbags.

Both rosbags and the `mcap` library read what this writes. The path is checked before the first
message so an unusable path is a clear error before anything moves.
"""

from __future__ import annotations

import enum
import os
from pathlib import Path
import threading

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
# rosbag2 writes an unset QoS duration as the largest representable time.
_INFINITE_DURATION = QosTime(sec=9223372036, nsec=854775807)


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

    def __init__(self, path: Path, *, compression: Compression = Compression.NONE) -> None:
        """
        Create the bag directory and open the writer.

        :param path: bag directory to create (must not exist).
        :param compression: MCAP chunk compression.
        :raises BagPathError: when the path cannot be used.
        """
        check_bag_path(path)
        self._path = path
        self._typestore = get_typestore(TYPESTORE)
        self._writer = Writer(path, version=BAG_FORMAT_VERSION, storage_plugin=StoragePlugin.MCAP)
        if compression is Compression.ZSTD:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._lock = threading.Lock()
        self._writer.open()
        self._closed = False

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
            if not self._closed:
                self._writer.write(connection, time_ns, serialized)

    def close(self) -> None:
        """Write the MCAP summary and metadata.yaml; later writes are ignored."""
        with self._lock:
            if not self._closed:
                self._closed = True
                self._writer.close()

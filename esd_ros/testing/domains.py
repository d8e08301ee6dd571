"""
DDS domains for tests: a domain id no other test on the machine holds, and a context in it.

Two test runs on one machine that share a ROS_DOMAIN_ID hear each other's nodes: a second
/clock, a foreign /safe_twist, graph checks that never settle. A :class:`DomainLease` holds an
advisory lock file per domain id in the temporary directory, so every process that leases
through it (this plugin's ``ros_domain``, esd_ros's own test session) gets an id nobody else
holds; ids are taken round-robin, so consecutive tests of one process never share one. A
process that sets ROS_DOMAIN_ID without leasing is not seen: give such runs ids outside
:data:`LEASED_DOMAIN_IDS` or the loopback-only discovery this module also sets.
"""

from __future__ import annotations

from collections.abc import Iterator
import contextlib
from dataclasses import dataclass
import fcntl
import itertools
import os
from pathlib import Path
import tempfile
from typing import IO, TYPE_CHECKING

from esd_ros.contract.errors import EsdError

if TYPE_CHECKING:
    from rclpy.context import Context

# Linux gives DDS ports of domains 0..101 outside its ephemeral port range (32768..60999);
# 0 is every unconfigured ROS process's domain, so it is never leased.
LEASED_DOMAIN_IDS = range(1, 102)
DOMAIN_ID_ENV = 'ROS_DOMAIN_ID'
DISCOVERY_RANGE_ENV = 'ROS_AUTOMATIC_DISCOVERY_RANGE'
LOCALHOST_ONLY = 'LOCALHOST'
LOCK_DIRECTORY = Path(tempfile.gettempdir()) / 'esd_ros-domain-leases'

# Where this process's next search starts: consecutive leases take different ids.
_next_start = itertools.count(os.getpid())


class DomainLeaseError(EsdError, RuntimeError):
    """No domain id of the range is free on this machine."""


@dataclass
class DomainLease:
    """A domain id held (advisory file lock) until :meth:`release`."""

    domain_id: int
    _lock_file: IO[bytes] | None

    @property
    def held(self) -> bool:
        """:return: whether the lease still holds its lock."""
        return self._lock_file is not None

    def release(self) -> None:
        """Give the id back (idempotent)."""
        if self._lock_file is not None:
            self._lock_file.close()   # closing drops the flock
            self._lock_file = None


def _try_lock(domain_id: int) -> IO[bytes] | None:
    LOCK_DIRECTORY.mkdir(parents=True, exist_ok=True)
    lock_file = open(LOCK_DIRECTORY / f'{domain_id}.lock', 'wb')  # noqa: SIM115 (held open)
    try:
        fcntl.flock(lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock_file.close()
        return None
    return lock_file


def lease_domain(*, domain_id: int | None = None) -> DomainLease:
    """
    Lease a domain id no other leasing process on this machine holds.

    :param domain_id: this id, if it is free (None: the next free one of the range).
    :return: the lease; release it when done.
    :raises DomainLeaseError: when the id, or every id of the range, is held.
    """
    if domain_id is not None:
        lock_file = _try_lock(domain_id)
        if lock_file is None:
            raise DomainLeaseError(f'{DOMAIN_ID_ENV} {domain_id} is leased by another process '
                                   f'(lock {LOCK_DIRECTORY / f"{domain_id}.lock"})')
        return DomainLease(domain_id, lock_file)
    ids = list(LEASED_DOMAIN_IDS)
    start = next(_next_start) % len(ids)
    for candidate in ids[start:] + ids[:start]:
        lock_file = _try_lock(candidate)
        if lock_file is not None:
            return DomainLease(candidate, lock_file)
    raise DomainLeaseError(f'every {DOMAIN_ID_ENV} of {ids[0]}..{ids[-1]} is leased by '
                           f'another process (locks in {LOCK_DIRECTORY})')


@dataclass(frozen=True)
class RosDomain:
    """A test's DDS domain: its id and an initialised rclpy context in it."""

    domain_id: int
    context: Context


@contextlib.contextmanager
def ros_domain_session(*, domain_id: int | None = None) -> Iterator[RosDomain]:
    """
    Lease a domain, point the environment at it (loopback discovery) and open a context.

    On exit, also after an exception: the context is shut down (which destroys every node
    still in it), the environment is put back and the lease released.

    :param domain_id: lease this id (None: the next free one).
    :return: the domain (a context manager yielding it).
    :raises DomainLeaseError: when no id is free.
    """
    import rclpy
    from rclpy.context import Context

    lease = lease_domain(domain_id=domain_id)
    saved = {name: os.environ.get(name) for name in (DOMAIN_ID_ENV, DISCOVERY_RANGE_ENV)}
    context = Context()
    try:
        # Set for processes the test starts; rcl reads the discovery range at init.
        os.environ[DOMAIN_ID_ENV] = str(lease.domain_id)
        os.environ[DISCOVERY_RANGE_ENV] = LOCALHOST_ONLY
        rclpy.init(context=context, domain_id=lease.domain_id)
        yield RosDomain(lease.domain_id, context)
    finally:
        try:
            context.try_shutdown()
        finally:
            for name, value in saved.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value
            lease.release()

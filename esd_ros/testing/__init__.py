"""
Integration testing against the whole graph: isolated DDS domains, in-process runs, faults.

Installing esd_ros registers :mod:`esd_ros.testing.plugin` with pytest (entry point
``pytest11``), so any project's tests get the ``ros_domain`` and ``esd_graph`` fixtures with no
import. The same pieces work without pytest: :func:`ros_domain_session`, :func:`run_graph` and
the fault helpers. docs/testing.md has a worked example; this API is stable within a major
version.
"""

from esd_ros.testing.domains import (
    DomainLease,
    DomainLeaseError,
    RosDomain,
    lease_domain,
    ros_domain_session,
)
from esd_ros.testing.faults import (
    CorruptField,
    DropOutput,
    FaultError,
    ForeignPublisher,
    GraphFault,
    StallNode,
    corrupt_field,
    drop_output,
    foreign_publisher,
    graph_time_s,
    stall_node,
)
from esd_ros.testing.runs import GraphResult, GraphRunError, run_graph

__all__ = [
    'CorruptField',
    'DomainLease',
    'DomainLeaseError',
    'DropOutput',
    'FaultError',
    'ForeignPublisher',
    'GraphFault',
    'GraphResult',
    'GraphRunError',
    'RosDomain',
    'StallNode',
    'corrupt_field',
    'drop_output',
    'foreign_publisher',
    'graph_time_s',
    'lease_domain',
    'ros_domain_session',
    'run_graph',
    'stall_node',
]

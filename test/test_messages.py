"""The labelled-array layout of /barrier and /joint_command: one dimension per entry's name."""

from __future__ import annotations

from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from esd_ros.ros.messages import (
    DIMENSION_LABEL,
    LABEL_SEPARATOR,
    array_labels,
    labelled_array,
    layout_labels,
)

LABELS = ('tumor/target', 'tumor/preserved', 'depth/target')


def _old_layout(labels: tuple[str, ...]) -> Float64MultiArray:
    """Build an array as labelled_array did before: one dimension, its label the names."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=LABEL_SEPARATOR.join(labels), size=len(labels),
                                          stride=len(labels))]
    msg.data = [0.0] * len(labels)
    return msg


def test_each_entry_is_named_by_a_dimension_of_its_own() -> None:
    """dim[0] holds the n values; dim[1 + i], of size 1, names data[i]."""
    msg = labelled_array(LABELS)
    dims = msg.layout.dim
    assert [(dim.label, dim.size, dim.stride) for dim in dims] == [
        (DIMENSION_LABEL, 3, 3), ('tumor/target', 1, 1), ('tumor/preserved', 1, 1),
        ('depth/target', 1, 1)]
    assert msg.layout.data_offset == 0
    assert list(msg.data) == [0.0, 0.0, 0.0]
    # A valid layout: dim[0].stride is the number of values, the sizes multiply to it.
    total = 1
    for dim in dims:
        total *= dim.size
    assert total == dims[0].stride == len(msg.data)
    assert array_labels(msg) == list(LABELS)


def test_the_values_are_serialized_as_before() -> None:
    """Only the layout changed: the serialized data (the message's last 8 n bytes) are equal."""
    values = [0.25, -1e-3, float('nan')]
    new, old = labelled_array(LABELS), _old_layout(LABELS)
    new.data, old.data = values, values
    new_bytes, old_bytes = serialize_message(new), serialize_message(old)
    assert new_bytes != old_bytes
    assert new_bytes[-8 * len(values):] == old_bytes[-8 * len(values):]
    decoded = deserialize_message(new_bytes, Float64MultiArray)
    assert array_labels(decoded) == list(LABELS)
    assert decoded.data[:2].tolist() == values[:2]


def test_the_previous_comma_joined_layout_is_still_read() -> None:
    """Old bags: one dimension whose label joins the names."""
    assert array_labels(_old_layout(LABELS)) == list(LABELS)
    assert array_labels(_old_layout(('d1',))) == ['d1']
    assert array_labels(_old_layout(())) == []


def test_a_name_may_now_hold_the_separator() -> None:
    """Each name is its own string: a comma in it no longer splits it."""
    assert array_labels(labelled_array(('a,b', 'c'))) == ['a,b', 'c']


def test_empty_and_unlabelled_arrays() -> None:
    """No entries, no layout, or a layout of another shape: no labels."""
    empty = labelled_array(())
    assert [(d.label, d.size) for d in empty.layout.dim] == [(DIMENSION_LABEL, 0)]
    assert array_labels(empty) == [] and list(empty.data) == []
    assert array_labels(Float64MultiArray(data=[1.0, 2.0])) == []
    matrix = Float64MultiArray()
    matrix.layout.dim = [MultiArrayDimension(label='rows', size=2, stride=6),
                         MultiArrayDimension(label='cols', size=3, stride=3)]
    assert array_labels(matrix) == []


def test_layout_labels_reads_a_decoded_bag_message() -> None:
    """The same reading of a message decoded offline (rosbags types, no rclpy)."""
    types = get_typestore(Stores.ROS2_KILTED).types
    dimension = types['std_msgs/msg/MultiArrayDimension']
    dims = [dimension(label=DIMENSION_LABEL, size=2, stride=2),
            dimension(label='tumor/target', size=1, stride=1),
            dimension(label='tumor/preserved', size=1, stride=1)]
    assert layout_labels(dims) == ['tumor/target', 'tumor/preserved']
    assert layout_labels([dimension(label='d1,theta2,theta3', size=3, stride=3)]) == \
        ['d1', 'theta2', 'theta3']

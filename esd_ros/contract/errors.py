"""
The root of every error esd_ros raises on purpose.

Each package error derives from :class:`EsdError` and from the builtin it always was
(``ValueError`` for bad input, ``RuntimeError`` for a run that failed), so ``except EsdError``
catches everything the package reports while older ``except ValueError`` code keeps working.
Messages name what is wrong and where (a file, a field, a topic, a node).
"""

from __future__ import annotations


class EsdError(Exception):
    """An error esd_ros reports: the message says what is wrong and where."""

"""Parsing a name into one of an enum's values, with the one error message the package uses."""

from __future__ import annotations

import enum
from typing import TypeVar

ChoiceT = TypeVar('ChoiceT', bound=enum.Enum)


def parse_choice(choices: type[ChoiceT], value: object, what: str) -> ChoiceT:
    """
    Return the member of an enum a value names.

    :param choices: the enum (its values are the accepted names).
    :param value: a member already, or its value.
    :param what: what is being chosen, for the message (e.g. 'mode').
    :return: the member.
    :raises ValueError: naming the accepted values, e.g.
        ``mode must be one of lockstep, realtime, got 'fast'``.
    """
    if isinstance(value, choices):
        return value
    try:
        return choices(value)
    except ValueError as err:
        accepted = ', '.join(str(member.value) for member in choices)
        raise ValueError(f'{what} must be one of {accepted}, got {value!r}') from err

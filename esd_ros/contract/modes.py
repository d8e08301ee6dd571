"""How a graph runs (lockstep or realtime), and the run's named choices: filter rows, reference."""

from __future__ import annotations

import enum
from typing import Any, ClassVar, TypeVar

from esd_ros.contract.choices import parse_choice

ChoiceT = TypeVar('ChoiceT', bound='NamedChoice')


class NamedChoice(enum.Enum):
    """An enum chosen by its value's name: ``class Foo(NamedChoice, what='foo')``."""

    _what: ClassVar[str]   # what is chosen, for the error message (an annotation: no member)

    def __init_subclass__(cls, *, what: str = '', **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls._what = what   # not a member: set after the class body

    @classmethod
    def parse(cls: type[ChoiceT], text: str) -> ChoiceT:
        """
        Parse a choice's name.

        :param text: one of the enum's values.
        :return: the member.
        :raises ValueError: naming the accepted values, e.g.
            ``mode must be one of lockstep, realtime, got 'fast'``.
        """
        return parse_choice(cls, text, cls._what)


class RunMode(NamedChoice, what='mode'):
    LOCKSTEP = 'lockstep'  # simulated time: the plant steps when this tick's command arrived
    REALTIME = 'realtime'  # fixed-rate timers on the node clock


class ConstraintRule(NamedChoice, what='constraints'):
    """Which enforced barriers the safety filter's QP keeps each tick."""

    ALL = 'all'          # every enforced barrier is a row (the default)
    CLOSEST = 'closest'  # only the enforced barrier of smallest h (the paper's scenario 4 text)


class ReferenceMode(NamedChoice, what='reference'):
    """How the planner's reference point moves along the path."""

    TIME = 'time'          # p_ref(t): at the path speed, whatever the tip does (the default)
    PROGRESS = 'progress'  # at the path speed, never more than a bounded lead ahead of the tip

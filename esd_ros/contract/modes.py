"""How a graph runs: lockstep (simulated time) or realtime (fixed-rate timers)."""

from __future__ import annotations

import enum

from esd_ros.contract.choices import parse_choice


class RunMode(enum.Enum):
    LOCKSTEP = 'lockstep'  # simulated time: the plant steps when this tick's command arrived
    REALTIME = 'realtime'  # fixed-rate timers on the node clock

    @classmethod
    def parse(cls, text: str) -> RunMode:
        """
        Parse a run mode name.

        :param text: 'lockstep' or 'realtime'.
        :return: the mode.
        :raises ValueError: naming the accepted values.
        """
        return parse_choice(cls, text, 'mode')


class ConstraintRule(enum.Enum):
    """Which enforced barriers the safety filter's QP keeps each tick."""

    ALL = 'all'          # every enforced barrier is a row (the default)
    CLOSEST = 'closest'  # only the enforced barrier of smallest h (the paper's scenario 4 text)

    @classmethod
    def parse(cls, text: str) -> ConstraintRule:
        """
        Parse a constraint rule name.

        :param text: 'all' or 'closest'.
        :return: the rule.
        :raises ValueError: naming the accepted values.
        """
        return parse_choice(cls, text, 'constraints')


class ReferenceMode(enum.Enum):
    """How the planner's reference point moves along the path."""

    TIME = 'time'          # p_ref(t): at the path speed, whatever the tip does (the default)
    PROGRESS = 'progress'  # at the path speed, never more than a bounded lead ahead of the tip

    @classmethod
    def parse(cls, text: str) -> ReferenceMode:
        """
        Parse a reference mode name.

        :param text: 'time' or 'progress'.
        :return: the mode.
        :raises ValueError: naming the accepted values.
        """
        return parse_choice(cls, text, 'reference')

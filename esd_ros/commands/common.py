"""Exit statuses and argument types shared by the `esd` subcommands."""

from __future__ import annotations

import argparse
import math
import sys

from esd_ros.exit_codes import (  # noqa: F401 - re-exported for the subcommands
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    EXIT_RUN_FAILED,
    EXIT_SAFE,
    EXIT_UNSAFE,
)

DEFAULT_SCENARIO = 'scenario3'


def error(message: str) -> None:
    """
    Print an error for the user on stderr.

    :param message: what is wrong, naming the file/field/path.
    """
    print(f'esd: error: {message}', file=sys.stderr)


def positive_float(text: str) -> float:
    """
    Parse a finite number > 0 (argparse type).

    :param text: the argument.
    :return: the number.
    :raises argparse.ArgumentTypeError: naming the argument.
    """
    try:
        value = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from err
    if not (value > 0.0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f'must be a finite number > 0, got {text!r}')
    return value

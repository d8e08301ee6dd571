"""
Subcommands of `esd`, one module each.

Every module provides ``register(commands) -> None``, adding its subparser to the
``argparse`` sub-parsers object and setting ``handler=`` to a function of the parsed
arguments that returns the exit status. Heavy imports (rclpy, matplotlib) happen inside the
handlers so that `esd --help` stays fast.
"""

from __future__ import annotations

from importlib import import_module

# Order = order in `esd --help`.
COMMAND_MODULES = (
    'sim',
    'launch',
    'verify',
    'replay',
    'plot',
    'sweep',
    'robustness',
    'bench',
    'schema',
)


def register_all(commands: object) -> None:
    """
    Register every subcommand.

    :param commands: the object returned by ``ArgumentParser.add_subparsers``.
    """
    for name in COMMAND_MODULES:
        import_module(f'{__name__}.{name}').register(commands)

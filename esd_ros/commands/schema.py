"""`esd schema`: the JSON Schema of a scenario file, for editors and other tools."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from esd_ros.commands.common import EXIT_BAD_INPUT, EXIT_SAFE, error

JSON_INDENT = 2  # as config/scenario.schema.json is shipped


def schema_text() -> str:
    """
    Format the scenario file's JSON Schema as `esd schema` prints it.

    :return: the schema as indented JSON, keys in the schema's own order, one final newline.
    """
    from esd_ros.core.scenario import scenario_json_schema

    return json.dumps(scenario_json_schema(), indent=JSON_INDENT) + '\n'


def command_schema(args: argparse.Namespace) -> int:
    """Print the schema, or write it to ``--output``."""
    text = schema_text()
    if args.output is None:
        print(text, end='')
        return EXIT_SAFE
    output = Path(args.output)
    try:
        output.write_text(text, encoding='utf-8')
    except (OSError, ValueError) as err:  # ValueError: a NUL byte in the path
        error(f'{args.output!r:.200}: cannot write the schema: {err}')
        return EXIT_BAD_INPUT
    print(f'schema: {output}')
    return EXIT_SAFE


def register(commands: argparse._SubParsersAction) -> None:
    """
    Add `esd schema`.

    :param commands: the `esd` sub-parsers.
    """
    schema = commands.add_parser(
        'schema', help="the scenario file's JSON Schema",
        description='Print the JSON Schema (draft 2020-12) of a scenario file: the fields, '
        'their types, units and ranges, as esd_ros validates them (the package ships it as '
        'config/scenario.schema.json). An editor validates and completes scenario files with '
        'it, e.g. a first line `# yaml-language-server: $schema=<path to the schema>`. The '
        'rules between tumors and what the robot can reach are checked when a scenario is '
        'loaded. Exit 0; 2 (one line on stderr) when --output cannot be written.',
    )
    schema.add_argument('-o', '--output', metavar='PATH', default=None,
                        help='write the schema to this file instead of stdout')
    schema.set_defaults(handler=command_schema)

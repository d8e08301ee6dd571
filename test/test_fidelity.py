"""docs/fidelity.md has a row for every scenario key and robot parameter, each labelled."""

from __future__ import annotations

import dataclasses
import re
from typing import Any

from conftest import REPO_ROOT
import yaml

from esd_ros.core.robot import RobotParameters

FIDELITY = REPO_ROOT / 'docs' / 'fidelity.md'
SCENARIOS = REPO_ROOT / 'config' / 'scenarios'
TABLE_HEADING = '## 1. '  # the parameter table's section
# A row says where its value comes from: the paper, or us (or both, "paper (...); ours (...)").
PROVENANCE = re.compile(r'^(paper|ours)\b')
PROVENANCE_COLUMN = 2
CODE = re.compile(r'`([^`]+)`')


def _keys(data: Any) -> set[str]:
    """
    Collect every mapping key of a YAML document, at any depth.

    :param data: the loaded document.
    :return: the keys.
    """
    if isinstance(data, dict):
        return set(data) | {key for value in data.values() for key in _keys(value)}
    if isinstance(data, list):
        return {key for value in data for key in _keys(value)}
    return set()


def _table_rows() -> list[list[str]]:
    """
    Read the rows of the parameter table (section 1), header and rule excluded.

    :return: the cells of each row.
    """
    text = FIDELITY.read_text(encoding='utf-8')
    section = text.split(TABLE_HEADING, 1)[1].split('\n## ', 1)[0]
    rows = [[cell.strip() for cell in line.strip().strip('|').split('|')]
            for line in section.splitlines() if line.startswith('|')]
    return rows[2:]


def test_every_scenario_key_and_robot_parameter_has_a_labelled_row() -> None:
    """A key missing from the table, or a row that says neither paper nor ours, fails."""
    rows = _table_rows()
    assert rows
    for row in rows:
        assert PROVENANCE.match(row[PROVENANCE_COLUMN]), row
    named = {name for row in rows for name in CODE.findall(row[0])}
    expected = set().union(*(_keys(yaml.safe_load(path.read_text(encoding='utf-8')))
                             for path in sorted(SCENARIOS.glob('*.yaml'))))
    expected |= {field.name for field in dataclasses.fields(RobotParameters)}
    assert {'alpha', 'margin', 'radius', 'l1', 'gravity'} <= expected
    assert not expected - named, f'docs/fidelity.md lacks rows for {sorted(expected - named)}'

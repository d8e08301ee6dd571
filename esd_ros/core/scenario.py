"""
Scenario files (config/scenarios/*.yaml): loading, validation and the effective scenario.

A scenario names the tumors, which of them to cut around, their marking points, the start of the
tip, the reference speed and the optional depth shell (docs/design.md section 5). Everything is
validated before anything moves; a malformed file raises :class:`ScenarioError` naming the file,
the field and the problem, on one line.

Two layers of checks:

- :func:`scenario_from_dict`, the schema: types, required fields, names, and every number within
  the bounds of :mod:`esd_ros.core.bounds` (speed, duration, alpha, counts, coordinates);
- :func:`check_feasible`, what the robot can do: tumors apart, every marking point and the start
  inside the robot's operating box, no marking point at a tumor centre, loops that enclose an
  area, marking points inside the depth shell, and a path that ends within MAX_DURATION_S.

:func:`load_scenario` and :func:`parse_scenario` (files and /scenario text) apply both, on a YAML
document bounded in size, nesting and alias expansion.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
import math
from pathlib import Path
import re
import reprlib
from typing import Any, NoReturn
import unicodedata

import numpy as np
import yaml

from esd_ros.core.bounds import (
    CENTRE_EXCLUSION_FRACTION,
    MAX_DESCRIPTION_LENGTH,
    MAX_DURATION_S,
    MAX_MARKING_POINTS,
    MAX_NAME_LENGTH,
    MAX_SCENARIO_FILE_BYTES,
    MAX_SPEED_M_S,
    MAX_TUMORS,
    MAX_YAML_DEPTH,
    MAX_YAML_NODES,
    MIN_LOOP_SPREAD_M,
    MIN_MARGIN_M,
    MIN_SPEED_M_S,
    OPERATING_BENDING_LIMIT,
    WORKSPACE_HALF_WIDTH_M,
    check_alpha,
)
from esd_ros.core.robot import JOINT_NAMES, EndoscopeRobot, UnreachableError

Vector3 = tuple[float, float, float]

DEFAULT_CLEARANCE = 0.0005  # m, between the margin sphere and the auto marking circle
DEFAULT_NORMAL: Vector3 = (0.0, 0.0, 1.0)
MIN_MARKING_POINTS = 3  # fewer points cannot enclose a tumor
SCENARIO_SUFFIXES = ('.yaml', '.yml')
# A normal is a direction: any length within these (shorter is the zero vector).
MIN_NORMAL_LENGTH = 1e-12
MAX_NORMAL_COMPONENT = 1e6
# Error messages: a value is quoted as a repr cut to this many characters, a whole problem text
# (which may quote a YAML error) to this many; nothing huge is ever formatted.
MAX_REPR_CHARS = 80
MAX_PROBLEM_CHARS = 400
MM_PER_M = 1e3
# `name` becomes part of the bag directory name (bags/<name>-<UTC stamp>): a file-name-safe
# word that is no path, no option and no hidden file.
NAME_PATTERN = re.compile(r'[A-Za-z0-9_][A-Za-z0-9_.-]*')
NAME_RULE = "letters, digits, '_', '.' and '-', not starting with '.' or '-'"
# Unicode categories refused in every string (control, format, surrogate, private, unassigned).
_REFUSED_CATEGORY_PREFIX = 'C'
_DESCRIPTION_CONTROLS = frozenset('\n\t')  # a block-scalar description keeps its lines

_TOP_LEVEL_FIELDS = {
    'name', 'description', 'start', 'speed', 'duration', 'alpha', 'tumors', 'depth',
}
_TUMOR_FIELDS = {'name', 'center', 'margin', 'remove', 'marking'}
_MARKING_FIELDS = {'points', 'count', 'clearance', 'normal', 'unsafe'}
_UNSAFE_FIELDS = {'after', 'point'}
_DEPTH_FIELDS = {'tumor', 'radius'}

_REPR = reprlib.Repr()
_REPR.maxlevel = 2
_REPR.maxtuple = _REPR.maxlist = _REPR.maxset = _REPR.maxfrozenset = _REPR.maxdeque = 4
_REPR.maxdict = 3
_REPR.maxstring = _REPR.maxother = MAX_REPR_CHARS
_REPR.maxlong = 40


def _short(value: Any) -> str:
    """
    Quote a value for an error message without formatting all of a huge one.

    :param value: anything read from YAML.
    :return: its repr, nested containers and long strings elided, at most MAX_REPR_CHARS long.
    """
    try:
        text = _REPR.repr(value)
    except (ValueError, TypeError, RecursionError):  # e.g. an int too long for str()
        text = f'<{type(value).__name__}>'
    if len(text) > MAX_REPR_CHARS:
        text = text[:MAX_REPR_CHARS - 3] + '...'
    return text


def _printable(text: str) -> str:
    """
    Escape the control characters of a text (a path given by the user) for a message.

    :param text: the text.
    :return: it unchanged when printable, else with backslash escapes.
    """
    if any(unicodedata.category(char).startswith(_REFUSED_CATEGORY_PREFIX) for char in text):
        return text.encode('unicode_escape').decode('ascii')
    return text


def _one_line(text: str, limit: int) -> str:
    """
    Make a message one printable line of bounded length.

    :param text: the message.
    :param limit: the most characters kept.
    :return: whitespace runs (newlines too) as one space, other control characters escaped.
    """
    line = _printable(' '.join(text[:4 * limit].split()))
    return line if len(line) <= limit else line[:limit - 3] + '...'


class ScenarioError(ValueError):
    """A scenario that cannot be used: names the file, the field and what is wrong (one line)."""

    def __init__(self, source: str, field: str, problem: str) -> None:
        self.source = _printable(source)
        self.field = _one_line(field, MAX_PROBLEM_CHARS)
        self.problem = _one_line(problem, MAX_PROBLEM_CHARS)
        super().__init__(f'{self.source}: {self.field}: {self.problem}')


@dataclass(frozen=True)
class UnsafeInsertion:
    """A point inserted into the auto marking sequence right after auto point ``after``."""

    after: int
    point: Vector3


@dataclass(frozen=True)
class MarkingSpec:
    """How the marking points of one removed tumor are defined: explicit ``points`` or a circle."""

    points: tuple[Vector3, ...] | None = None
    count: int | None = None
    clearance: float = DEFAULT_CLEARANCE
    normal: Vector3 = DEFAULT_NORMAL
    unsafe: tuple[UnsafeInsertion, ...] = ()


@dataclass(frozen=True)
class Tumor:
    name: str
    center: Vector3
    margin: float
    remove: bool = False
    marking: MarkingSpec | None = None


@dataclass(frozen=True)
class DepthShell:
    """Outer sphere of radius ``radius`` around the removed tumor ``tumor`` (max cutting depth)."""

    tumor: str
    radius: float


@dataclass(frozen=True)
class Scenario:
    name: str
    start: Vector3
    speed: float
    tumors: tuple[Tumor, ...]
    description: str = ''
    duration: float | None = None
    alpha: float | None = None
    depth: DepthShell | None = None
    source: str = '<memory>'

    @property
    def removed_tumors(self) -> tuple[Tumor, ...]:
        """:return: the tumors to cut around, in file order."""
        return tuple(tumor for tumor in self.tumors if tumor.remove)

    def tumor(self, name: str) -> Tumor:
        """
        Look a tumor up by name.

        :param name: the tumor's name.
        :return: the tumor.
        :raises KeyError: when there is no such tumor.
        """
        for tumor in self.tumors:
            if tumor.name == name:
                return tumor
        raise KeyError(f'scenario {self.name!r} has no tumor named {name!r}')

    def with_overrides(
        self, *, alpha: float | None = None, duration: float | None = None
    ) -> Scenario:
        """
        Apply command-line overrides, validated like the file's own fields.

        :param alpha: CBF gain (1/s) replacing the file's, or None to keep it.
        :param duration: run length (s) replacing the file's, or None to keep it.
        :return: the effective scenario.
        """
        data = self.to_dict()
        if alpha is not None:
            data['alpha'] = alpha
        if duration is not None:
            data['duration'] = duration
        return scenario_from_dict(data, source=f'{self.source} (with command-line overrides)')

    def to_dict(self) -> dict[str, Any]:
        """:return: the scenario as plain YAML-able data, in the file schema's field order."""
        data: dict[str, Any] = {'name': self.name}
        if self.description:
            data['description'] = self.description
        data['start'] = list(self.start)
        data['speed'] = self.speed
        if self.duration is not None:
            data['duration'] = self.duration
        if self.alpha is not None:
            data['alpha'] = self.alpha
        data['tumors'] = [_tumor_to_dict(tumor) for tumor in self.tumors]
        if self.depth is not None:
            data['depth'] = {'tumor': self.depth.tumor, 'radius': self.depth.radius}
        return data

    def to_yaml(self) -> str:
        """:return: the effective scenario as YAML text (what /scenario carries)."""
        return yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)


def _tumor_to_dict(tumor: Tumor) -> dict[str, Any]:
    data: dict[str, Any] = {
        'name': tumor.name,
        'center': list(tumor.center),
        'margin': tumor.margin,
        'remove': tumor.remove,
    }
    if tumor.marking is not None:
        marking = tumor.marking
        spec: dict[str, Any] = {}
        if marking.points is not None:
            spec['points'] = [list(point) for point in marking.points]
        else:
            spec['count'] = marking.count
            spec['clearance'] = marking.clearance
            spec['normal'] = list(marking.normal)
            if marking.unsafe:
                spec['unsafe'] = [
                    {'after': item.after, 'point': list(item.point)} for item in marking.unsafe
                ]
        data['marking'] = spec
    return data


class _ScenarioLoader(yaml.SafeLoader):
    """
    SafeLoader bounded for untrusted text; duplicate keys are errors, not silently the last.

    While composing it counts the nodes with every alias expanded (a billion-laughs document is
    refused after MAX_YAML_NODES, long before it is expanded anywhere), bounds the nesting, aliases
    included, to MAX_YAML_DEPTH (the composer and constructor recurse per level) and refuses an
    alias to a node that contains it.
    """

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0
        self._expanded_nodes = 0
        self._open_anchors: set[str] = set()
        self._extent: dict[int, tuple[int, int]] = {}  # id(node) -> (expanded nodes, depth)

    def _refuse(self, problem: str, mark: Any) -> NoReturn:
        raise yaml.composer.ComposerError(None, None, problem, mark)

    def _count(self, nodes: int, depth: int, mark: Any) -> None:
        self._expanded_nodes += nodes
        if self._expanded_nodes > MAX_YAML_NODES:
            self._refuse(f'more than {MAX_YAML_NODES} nodes, aliases expanded (an alias bomb?)',
                         mark)
        if self._depth + depth > MAX_YAML_DEPTH:
            self._refuse(f'nested deeper than {MAX_YAML_DEPTH} levels', mark)

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        if isinstance(event, yaml.AliasEvent):
            if event.anchor in self._open_anchors:
                self._refuse(f'alias *{_short(event.anchor)} refers to a node that contains it '
                             '(a recursive alias)', event.start_mark)
            node = super().compose_node(parent, index)
            self._count(*_node_extent(node, self._extent), event.start_mark)
            return node
        self._count(1, 1, event.start_mark)
        anchor = getattr(event, 'anchor', None)
        if anchor is not None:
            self._open_anchors.add(anchor)
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1
            self._open_anchors.discard(anchor)


def _node_children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.MappingNode):
        return [child for pair in node.value for child in pair]
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    return []


def _node_extent(node: yaml.Node, memo: dict[int, tuple[int, int]]) -> tuple[int, int]:
    """
    Measure a composed (complete, acyclic) node with its aliases expanded, without recursion.

    :param node: the node an alias refers to.
    :param memo: extents already measured, by node id (shared nodes are measured once).
    :return: (nodes, nesting depth) of the expanded node.
    """
    stack = [(node, False)]
    while stack:
        current, children_done = stack.pop()
        if id(current) in memo:
            continue
        children = _node_children(current)
        if children_done:
            extents = [memo[id(child)] for child in children]
            memo[id(current)] = (1 + sum(nodes for nodes, _ in extents),
                                 1 + max((depth for _, depth in extents), default=0))
        else:
            stack.append((current, True))
            stack.extend((child, False) for child in children if id(child) not in memo)
    return memo[id(node)]


def _construct_unique_mapping(loader: _ScenarioLoader, node: yaml.MappingNode) -> dict:
    mapping: dict = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            duplicate = key in mapping
        except TypeError as err:  # a list or mapping as a key
            raise yaml.constructor.ConstructorError(
                None, None, f'unhashable key {_short(key)}', key_node.start_mark
            ) from err
        if duplicate:
            raise yaml.constructor.ConstructorError(
                None, None, f'duplicate key {_short(key)}', key_node.start_mark
            )
        mapping[key] = loader.construct_object(value_node, deep=True)
    return mapping


_ScenarioLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_unique_mapping
)


def _yaml_problem(err: yaml.YAMLError) -> str:
    """
    Say what a YAML error is on one line, without the source snippet PyYAML prints.

    :param err: the error.
    :return: its context and problem, with line and column.
    """
    if isinstance(err, yaml.MarkedYAMLError):
        text = ', '.join(part for part in (err.context, err.problem) if part) or 'syntax error'
        mark = err.problem_mark or err.context_mark
        if mark is not None:
            text += f' at line {mark.line + 1}, column {mark.column + 1}'
        return text
    return str(err)


def _load_yaml(text: str, source: str) -> Any:
    """
    Parse one YAML document with the bounded loader.

    :param text: the document.
    :param source: where it came from, for error messages.
    :return: the plain data.
    :raises ScenarioError: for a syntax error or a document beyond the bounds.
    """
    if len(text) > MAX_SCENARIO_FILE_BYTES:
        raise ScenarioError(source, '<yaml>', f'{len(text)} characters, more than the '
                            f'{MAX_SCENARIO_FILE_BYTES} a scenario may have')
    loader = None
    try:
        loader = _ScenarioLoader(text)  # the reader refuses unprintable characters at once
        return loader.get_single_data()
    except yaml.YAMLError as err:
        raise ScenarioError(source, '<yaml>', f'not valid YAML: {_yaml_problem(err)}') from err
    except ValueError as err:  # a constructor's own check, e.g. an int of > 4300 digits
        raise ScenarioError(source, '<yaml>', f'not a usable YAML value: {err}') from err
    except RecursionError as err:  # the depth bound keeps the composer below the limit
        raise ScenarioError(source, '<yaml>', 'nested too deeply') from err
    finally:
        if loader is not None:
            loader.dispose()


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """
    Turn a bundled scenario name (``scenario3``) or a file path into a path.

    :param name_or_path: a path to a YAML file, or the stem of a bundled scenario.
    :return: the path (not checked for existence when it was given as a path).
    """
    candidate = Path(name_or_path)
    if candidate.suffix in SCENARIO_SUFFIXES or candidate.parent != Path('.'):
        return candidate
    from esd_ros.core.resources import scenario_directory

    bundled = scenario_directory() / f'{name_or_path}.yaml'
    if bundled.is_file() or not candidate.exists():
        return bundled
    return candidate


def load_scenario(name_or_path: str | Path) -> Scenario:
    """
    Load and validate a scenario file (the schema and :func:`check_feasible`).

    :param name_or_path: a path, or the name of a bundled scenario (``scenario1``..``scenario4``).
    :return: the validated scenario.
    :raises ScenarioError: when the file is missing, too large, not YAML, breaks the schema or
        asks what the robot cannot do.
    """
    path = resolve_scenario_path(name_or_path)
    source = str(path)
    try:
        with path.open('rb') as stream:
            content = stream.read(MAX_SCENARIO_FILE_BYTES + 1)
    except FileNotFoundError as err:
        from esd_ros.core.resources import bundled_scenario_names

        raise ScenarioError(
            source,
            '<file>',
            f'no such file (bundled scenarios: {", ".join(bundled_scenario_names())})',
        ) from err
    except (OSError, ValueError) as err:  # ValueError: a NUL byte in the path
        raise ScenarioError(source, '<file>', f'cannot read: {err}') from err
    if len(content) > MAX_SCENARIO_FILE_BYTES:
        raise ScenarioError(source, '<file>', f'larger than {MAX_SCENARIO_FILE_BYTES} bytes '
                            '(1 MiB): not a scenario file')
    try:
        text = content.decode('utf-8')
    except UnicodeDecodeError as err:
        raise ScenarioError(source, '<file>', f'cannot read: not UTF-8 text: {err}') from err
    return parse_scenario(text, source=source)


def parse_scenario(text: str, *, source: str = '<memory>') -> Scenario:
    """
    Parse and validate scenario YAML text (the schema and :func:`check_feasible`).

    :param text: the YAML document (at most MAX_SCENARIO_FILE_BYTES characters).
    :param source: where it came from, for error messages (a path, or a topic name).
    :return: the validated scenario.
    :raises ScenarioError: on a YAML syntax error, a document beyond the bounds (size, nesting,
        alias expansion), a schema violation or a scenario the robot cannot do.
    """
    return check_feasible(scenario_from_dict(_load_yaml(text, source), source=source))


def parse_recorded_scenario(text: str, *, source: str = '<memory>') -> Scenario:
    """
    Parse a scenario recorded in a bag (``/scenario``): the schema, not the run bounds.

    A bag is evidence of what ran, whoever recorded it and whatever bounds were in force then:
    verification judges it against its own scenario. The YAML and schema checks still apply;
    the gain bound on ``alpha`` and :func:`check_feasible` (what a new run may ask) do not.

    :param text: the recorded YAML document.
    :param source: where it came from (bag and topic), for error messages.
    :return: the scenario.
    :raises ScenarioError: on a YAML or schema error.
    """
    return scenario_from_dict(_load_yaml(text, source), source=source, run_bounds=False)


def scenario_from_dict(data: Any, *, source: str = '<memory>',
                       run_bounds: bool = True) -> Scenario:
    """
    Validate already-parsed scenario data against the schema and the bounds.

    This is the schema layer: types, names, and every number within esd_ros.core.bounds. What
    the robot can do (reach, tumors apart, loops) is :func:`check_feasible`.

    :param data: the mapping read from YAML.
    :param source: where it came from, for error messages.
    :param run_bounds: also check what a new run may ask (alpha within the velocity loop's
        bound); False for a scenario recorded in a bag.
    :return: the validated scenario.
    :raises ScenarioError: on a schema violation.
    """
    check = _Checker(source)
    top = check.mapping(data, '<document>', _TOP_LEVEL_FIELDS)
    name = check.scenario_name(check.required(top, 'name', '<document>'))
    description = ''
    if 'description' in top and top['description'] is not None:
        description = check.text(top['description'], 'description',
                                 max_length=MAX_DESCRIPTION_LENGTH, allow_empty=True,
                                 allowed_controls=_DESCRIPTION_CONTROLS)
    start = check.point(check.required(top, 'start', '<document>'), 'start')
    speed = check.in_range(check.required(top, 'speed', '<document>'), 'speed',
                           MIN_SPEED_M_S, MAX_SPEED_M_S, 'm/s')
    duration = None
    if top.get('duration') is not None:
        duration = check.in_range(top['duration'], 'duration', 0.0, MAX_DURATION_S, 's',
                                  low_inclusive=False)
    alpha = None
    if top.get('alpha') is not None:
        alpha = check.positive(top['alpha'], 'alpha')
        # At the default rate; `esd sim --rate` checks its own.
        reason = check_alpha(alpha) if run_bounds else None
        if reason is not None:
            check.fail('alpha', reason)

    raw_tumors = check.required(top, 'tumors', '<document>')
    if not isinstance(raw_tumors, list) or not raw_tumors:
        check.fail('tumors', f'must be a non-empty list of tumors, got {_describe(raw_tumors)}')
    if len(raw_tumors) > MAX_TUMORS:
        check.fail('tumors', f'at most {MAX_TUMORS} tumors (each is a row of the filter QP), '
                   f'got {len(raw_tumors)}')
    tumors = tuple(check.tumor(raw, f'tumors[{index}]') for index, raw in enumerate(raw_tumors))
    seen: set[str] = set()
    for index, tumor in enumerate(tumors):
        if tumor.name in seen:
            check.fail(f'tumors[{index}].name', f'duplicate tumor name {_short(tumor.name)}')
        seen.add(tumor.name)

    for index, tumor in enumerate(tumors):
        distance = math.dist(start, tumor.center)
        if distance < tumor.margin:
            check.fail(
                'start',
                f'{_format_point(start)} is inside the margin of tumor {_short(tumor.name)} '
                f'(tumors[{index}]): distance {distance:.6g} m < margin {tumor.margin:.6g} m; '
                'the start must be safe',
            )

    depth = None
    if top.get('depth') is not None:
        depth = check.depth(top['depth'], tumors)

    return Scenario(
        name=name,
        description=description,
        start=start,
        speed=speed,
        duration=duration,
        alpha=alpha,
        tumors=tumors,
        depth=depth,
        source=source,
    )


def check_feasible(scenario: Scenario) -> Scenario:
    """
    Refuse a scenario the robot cannot do, whatever its schema says.

    - the margin spheres of any two tumors are apart (the planner cuts around a removed tumor
      and the filter keeps the tip out of every margin: overlapping ones leave no way around);
    - the start and every marking point (explicit, auto and `unsafe` insertions) are reachable
      with every joint within its limits and ``|theta2|, |theta3| <= OPERATING_BENDING_LIMIT``,
      the box where the velocity-loop rates behind the alpha bound hold;
    - no marking point is at a tumor centre (within CENTRE_EXCLUSION_FRACTION of its margin), and
      each loop of marking points encloses an area (not all at one place or on one line);
      `unsafe` points inside a margin are expected input (the filter keeps the tip out);
    - the marking points of the tumor with the depth shell (auto and explicit) lie inside it;
    - the reference path takes at most MAX_DURATION_S, its 2 s tail included.

    :param scenario: a scenario that passed :func:`scenario_from_dict`.
    :return: the same scenario.
    :raises ScenarioError: naming the field and why the robot cannot do it.
    """
    from esd_ros.core.planner import PATH_TAIL_S, reference_waypoints, tumor_marking_positions

    check = _Checker(scenario.source)
    robot = EndoscopeRobot()
    check.reachable(robot, scenario.start, 'start', 'the start')
    tumors = scenario.tumors
    for later in range(len(tumors)):
        for earlier in range(later):
            first, second = tumors[earlier], tumors[later]
            distance = math.dist(first.center, second.center)
            if distance <= first.margin + second.margin:
                check.fail(
                    f'tumors[{later}].center',
                    f'the margin sphere of tumor {_short(second.name)} overlaps that of tumor '
                    f'{_short(first.name)} (tumors[{earlier}]): centres {distance * MM_PER_M:.4g}'
                    f' mm apart, margins {(first.margin + second.margin) * MM_PER_M:.4g} mm in '
                    'sum; tumors must be apart (the tip must fit around every margin)',
                )
    for index, tumor in enumerate(tumors):
        if tumor.marking is None:
            continue
        positions, _ = tumor_marking_positions(tumor)
        labels = _marking_labels(tumor, f'tumors[{index}]')
        for position, (field, label) in zip(positions, labels, strict=True):
            check.away_from_centres(position, field, label, tumors)
            check.reachable(robot, position, field, label)
        check.loop_spread(positions, f'tumors[{index}].marking', tumor.name)
        if scenario.depth is not None and scenario.depth.tumor == tumor.name:
            check.inside_shell(positions, labels, tumor, scenario.depth.radius)
    waypoints = reference_waypoints(scenario)
    length = float(np.sum(np.linalg.norm(np.diff(waypoints, axis=0), axis=1)))
    path_time = length / scenario.speed
    if path_time + PATH_TAIL_S > MAX_DURATION_S:
        check.fail('speed', f'{scenario.speed:g} m/s takes {path_time:.0f} s along the '
                   f'{length * MM_PER_M:.1f} mm reference path (+ {PATH_TAIL_S:g} s), more than '
                   f'MAX_DURATION_S = {MAX_DURATION_S:g} s, the longest run: the cut would never '
                   'be done')
    return scenario


def _marking_labels(tumor: Tumor, field: str) -> list[tuple[str, str]]:
    """
    Name each marking point of a removed tumor, in the order the path visits them.

    :param tumor: a tumor with a marking spec.
    :param field: the tumor's field (``tumors[i]``).
    :return: (field, description) per point, as :func:`planner.tumor_marking_positions` orders
        them (auto point i, then the insertions after it in file order).
    """
    marking = tumor.marking
    assert marking is not None
    if marking.points is not None:
        return [(f'{field}.marking.points[{index}]', 'the marking point')
                for index in range(len(marking.points))]
    labels: list[tuple[str, str]] = []
    for auto in range(marking.count or 0):
        labels.append((f'{field}.marking', f'auto marking point {auto}'))
        labels.extend((f'{field}.marking.unsafe[{number}].point', 'the unsafe point')
                      for number, insertion in enumerate(marking.unsafe)
                      if insertion.after == auto)
    return labels


def _format_point(point: Sequence[float]) -> str:
    return '[' + ', '.join(f'{value:.6g}' for value in point) + ']'


def _describe(value: Any) -> str:
    return f'{type(value).__name__} {_short(value)}' if value is not None else 'nothing'


class _Checker:
    """Field validators that raise ScenarioError with the file and the field path."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, field: str, problem: str) -> NoReturn:
        raise ScenarioError(self.source, field, problem)

    def mapping(self, value: Any, field: str, allowed: set[str]) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            self.fail(field, f'must be a mapping, got {_describe(value)}')
        unknown = sorted(_key_name(key) for key in value if key not in allowed)
        if unknown:
            self.fail(
                f'{field}.{unknown[0]}' if field != '<document>' else unknown[0],
                f'unknown field (allowed: {", ".join(sorted(allowed))})',
            )
        return value

    def required(self, mapping: Mapping[str, Any], key: str, parent: str) -> Any:
        field = key if parent == '<document>' else f'{parent}.{key}'
        if key not in mapping or mapping[key] is None:
            self.fail(field, 'required field is missing')
        return mapping[key]

    def text(self, value: Any, field: str, *, max_length: int, allow_empty: bool = False,
             allowed_controls: frozenset[str] = frozenset()) -> str:
        if not isinstance(value, str):
            self.fail(field, f'must be a string, got {_describe(value)}')
        if not allow_empty and not value.strip():
            self.fail(field, 'must not be empty')
        if len(value) > max_length:
            self.fail(field, f'at most {max_length} characters, got {len(value)}')
        for char in value:
            if (unicodedata.category(char).startswith(_REFUSED_CATEGORY_PREFIX)
                    and char not in allowed_controls):
                self.fail(field, f'must not contain control characters, got {char!r} in '
                          f'{_short(value)}')
        return value

    def scenario_name(self, value: Any) -> str:
        name = self.text(value, 'name', max_length=MAX_NAME_LENGTH)
        if not NAME_PATTERN.fullmatch(name):
            self.fail('name', f'must be {NAME_RULE} (it names the bag directory), got '
                      f'{_short(name)}')
        return name

    def number(self, value: Any, field: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(field, f'must be a number, got {_describe(value)}')
        try:
            finite = math.isfinite(value)
        except OverflowError:  # an integer too large for a float
            finite = False
        if not finite:
            self.fail(field, f'must be finite, got {_short(value)}')
        return float(value)

    def positive(self, value: Any, field: str) -> float:
        number = self.number(value, field)
        if number <= 0.0:
            self.fail(field, f'must be > 0, got {number!r}')
        return number

    def in_range(self, value: Any, field: str, low: float, high: float, unit: str, *,
                 low_inclusive: bool = True) -> float:
        number = self.positive(value, field) if low >= 0.0 else self.number(value, field)
        if number < low or (number == low and not low_inclusive):
            self.fail(field, f'must be {">=" if low_inclusive else ">"} {low:g} {unit}, got '
                      f'{number!r}')
        if number > high:
            self.fail(field, f'must be <= {high:g} {unit}, got {number!r}')
        return number

    def integer(self, value: Any, field: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(field, f'must be an integer, got {_describe(value)}')
        return value

    def vector3(self, value: Any, field: str) -> Vector3:
        if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 3:
            self.fail(field, f'must be a list of 3 numbers [x, y, z] (m), got {_describe(value)}')
        x, y, z = (self.number(item, f'{field}[{axis}]') for axis, item in enumerate(value))
        return (x, y, z)

    def point(self, value: Any, field: str) -> Vector3:
        point = self.vector3(value, field)
        for axis, coordinate in enumerate(point):
            if abs(coordinate) > WORKSPACE_HALF_WIDTH_M:
                self.fail(f'{field}[{axis}]', f'must be within +-{WORKSPACE_HALF_WIDTH_M:g} m '
                          f'(the workspace), got {coordinate!r}')
        return point

    def tumor(self, value: Any, field: str) -> Tumor:
        raw = self.mapping(value, field, _TUMOR_FIELDS)
        name = self.text(self.required(raw, 'name', field), f'{field}.name',
                         max_length=MAX_NAME_LENGTH)
        center = self.point(self.required(raw, 'center', field), f'{field}.center')
        margin = self.in_range(self.required(raw, 'margin', field), f'{field}.margin',
                               MIN_MARGIN_M, WORKSPACE_HALF_WIDTH_M, 'm')
        remove = raw.get('remove', False)
        if not isinstance(remove, bool):
            self.fail(f'{field}.remove', f'must be true or false, got {_describe(remove)}')
        marking = None
        if raw.get('marking') is not None:
            marking = self.marking(raw['marking'], f'{field}.marking')
        if remove and marking is None:
            self.fail(f'{field}.marking', 'required when remove is true (points or count)')
        if not remove and marking is not None:
            self.fail(f'{field}.marking', 'only a tumor with remove: true is cut around')
        return Tumor(name=name, center=center, margin=margin, remove=remove, marking=marking)

    def point_list(self, value: Any, field: str, minimum: int) -> list[Any]:
        if not isinstance(value, list) or len(value) < minimum:
            self.fail(field, f'must be a list of at least {minimum} points, got '
                      f'{_describe(value)}')
        if len(value) > MAX_MARKING_POINTS:
            self.fail(field, f'at most {MAX_MARKING_POINTS} points, got {len(value)}')
        return value

    def marking(self, value: Any, field: str) -> MarkingSpec:
        raw = self.mapping(value, field, _MARKING_FIELDS)
        has_points = raw.get('points') is not None
        has_count = raw.get('count') is not None
        if has_points == has_count:
            self.fail(field, 'give exactly one of `points` (explicit list) or `count` (circle)')
        if has_points:
            extra = sorted(key for key in ('clearance', 'normal', 'unsafe') if key in raw)
            if extra:
                self.fail(f'{field}.{extra[0]}', 'only applies to an auto circle (`count`)')
            points_raw = self.point_list(raw['points'], f'{field}.points', MIN_MARKING_POINTS)
            points = tuple(
                self.point(point, f'{field}.points[{index}]')
                for index, point in enumerate(points_raw)
            )
            return MarkingSpec(points=points)
        count = self.integer(raw['count'], f'{field}.count')
        if not MIN_MARKING_POINTS <= count <= MAX_MARKING_POINTS:
            self.fail(f'{field}.count', f'must be in {MIN_MARKING_POINTS}..{MAX_MARKING_POINTS}, '
                      f'got {_short(count)}')
        clearance = DEFAULT_CLEARANCE
        if raw.get('clearance') is not None:
            clearance = self.number(raw['clearance'], f'{field}.clearance')
            if clearance < 0.0:
                self.fail(f'{field}.clearance', f'must be >= 0, got {clearance!r}')
            if clearance > WORKSPACE_HALF_WIDTH_M:
                self.fail(f'{field}.clearance',
                          f'must be <= {WORKSPACE_HALF_WIDTH_M:g} m, got {clearance!r}')
        normal = DEFAULT_NORMAL
        if raw.get('normal') is not None:
            normal = self.vector3(raw['normal'], f'{field}.normal')
            if max(abs(component) for component in normal) > MAX_NORMAL_COMPONENT:
                self.fail(f'{field}.normal', f'components must be within '
                          f'+-{MAX_NORMAL_COMPONENT:g} (a direction), got {_short(list(normal))}')
            if math.hypot(*normal) < MIN_NORMAL_LENGTH:
                self.fail(f'{field}.normal', 'must not be the zero vector')
        unsafe: list[UnsafeInsertion] = []
        unsafe_raw = raw.get('unsafe')
        if unsafe_raw is not None:
            if not isinstance(unsafe_raw, list):
                self.fail(f'{field}.unsafe', f'must be a list, got {_describe(unsafe_raw)}')
            self.point_list(unsafe_raw, f'{field}.unsafe', 0)
            for index, item in enumerate(unsafe_raw):
                item_field = f'{field}.unsafe[{index}]'
                entry = self.mapping(item, item_field, _UNSAFE_FIELDS)
                after = self.integer(
                    self.required(entry, 'after', item_field), f'{item_field}.after'
                )
                if not 0 <= after < count:
                    self.fail(f'{item_field}.after',
                              f'must be in 0..{count - 1}, got {_short(after)}')
                point = self.point(
                    self.required(entry, 'point', item_field), f'{item_field}.point'
                )
                unsafe.append(UnsafeInsertion(after=after, point=point))
        return MarkingSpec(count=count, clearance=clearance, normal=normal, unsafe=tuple(unsafe))

    def depth(self, value: Any, tumors: tuple[Tumor, ...]) -> DepthShell:
        raw = self.mapping(value, 'depth', _DEPTH_FIELDS)
        tumor_name = self.text(self.required(raw, 'tumor', 'depth'), 'depth.tumor',
                               max_length=MAX_NAME_LENGTH)
        radius = self.in_range(self.required(raw, 'radius', 'depth'), 'depth.radius',
                               0.0, WORKSPACE_HALF_WIDTH_M, 'm', low_inclusive=False)
        by_name = {tumor.name: tumor for tumor in tumors}
        if tumor_name not in by_name:
            self.fail('depth.tumor', f'unknown tumor {_short(tumor_name)} (tumors: '
                      f'{_one_line(", ".join(by_name), MAX_REPR_CHARS)})')
        tumor = by_name[tumor_name]
        if not tumor.remove:
            self.fail('depth.tumor', f'tumor {_short(tumor_name)} is not removed (remove: false)')
        if radius <= tumor.margin:
            self.fail(
                'depth.radius',
                f'must be > the margin of tumor {_short(tumor_name)} ({tumor.margin!r}), got '
                f'{radius!r}',
            )
        return DepthShell(tumor=tumor_name, radius=radius)

    # ------------------------------------------------------------ what the robot can do

    def reachable(self, robot: EndoscopeRobot, point: Vector3, field: str, label: str) -> None:
        try:
            joints = robot.inverse_kinematics(point)
        except UnreachableError as err:
            self.fail(field, f'{label} {_format_point(point)}: {err}')
        for joint in (1, 2):
            if abs(joints[joint]) > OPERATING_BENDING_LIMIT:
                self.fail(field, f'{label} {_format_point(point)} needs {JOINT_NAMES[joint]} = '
                          f'{joints[joint]:.3f} rad, outside the operating box |theta2|, '
                          f'|theta3| <= {OPERATING_BENDING_LIMIT:g} rad (where the velocity '
                          'loop rates behind the alpha bound hold)')

    def away_from_centres(self, point: Vector3, field: str, label: str,
                          tumors: tuple[Tumor, ...]) -> None:
        for index, tumor in enumerate(tumors):
            distance = math.dist(point, tumor.center)
            if distance < CENTRE_EXCLUSION_FRACTION * tumor.margin:
                self.fail(field, f'{label} {_format_point(point)} is at the centre of tumor '
                          f'{_short(tumor.name)} (tumors[{index}]): {distance * MM_PER_M:.3g} '
                          f'mm from it, within {CENTRE_EXCLUSION_FRACTION:g} of its margin')

    def loop_spread(self, positions: Sequence[Vector3], field: str, name: str) -> None:
        points = np.asarray(positions, dtype=float)
        spread = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
        off_line = math.sqrt(float(np.sum(spread[1:] ** 2)) / len(points))
        if off_line < MIN_LOOP_SPREAD_M:
            self.fail(field, f'the {len(points)} marking points of tumor {_short(name)} lie at '
                      f'one place or on one line (RMS {off_line * MM_PER_M:.3g} mm off their '
                      'best-fit line): the loop around the tumor encloses nothing')

    def inside_shell(self, positions: Sequence[Vector3], labels: Sequence[tuple[str, str]],
                     tumor: Tumor, radius: float) -> None:
        for position, (field, label) in zip(positions, labels, strict=True):
            if '.unsafe[' in field:
                continue  # deliberately unsafe, as inside a margin: the filter keeps the tip in
            distance = math.dist(position, tumor.center)
            if distance > radius:
                self.fail('depth.radius', f'{radius!r} m leaves {label} {_format_point(position)}'
                          f' of tumor {_short(tumor.name)} outside the shell '
                          f'({distance * MM_PER_M:.4g} mm from the centre): the marking points '
                          'must lie inside the depth shell')


def _key_name(key: Any) -> str:
    """
    Name a mapping key in a field path.

    :param key: a key read from YAML.
    :return: the key when it is a short printable word, else its cut repr.
    """
    if isinstance(key, str) and len(key) <= MAX_NAME_LENGTH and key.isprintable():
        return key
    return _short(key)

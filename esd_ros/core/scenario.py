"""
Scenario files (config/scenarios/*.yaml): loading, validation and the effective scenario.

A scenario names the tumors, which of them to cut around, their marking points, the start of the
tip, the reference speed and the optional depth shell (docs/design.md section 5). Everything is
validated before anything moves; a malformed file raises :class:`ScenarioError` naming the file,
the field and the problem, on one line.

Three layers of checks:

- the bounded YAML loader: one document, bounded in size, nesting and alias expansion, no
  duplicate keys;
- the schema, :class:`ScenarioFile` and the pydantic models below it: types, required and
  unknown fields, names, every number within the bounds of :mod:`esd_ros.core.bounds` (speed,
  duration, alpha, counts, coordinates) and the rules between fields of the file (`points` or
  `count`, tumors named once, the start outside every margin, the depth shell around a removed
  tumor). :func:`scenario_from_dict` applies it and turns pydantic's errors into the one-line
  :class:`ScenarioError`; :func:`scenario_json_schema` is the same schema as JSON Schema
  (`esd schema`, shipped as config/scenario.schema.json for editors);
- :func:`check_feasible`, what the robot can do: tumors apart, every marking point and the start
  inside the robot's operating box, no marking point at a tumor centre, loops that enclose an
  area, marking points inside the depth shell, and a path that ends within MAX_DURATION_S.

:func:`load_scenario` and :func:`parse_scenario` (files and /scenario text) apply all three.
"""

from __future__ import annotations

from collections.abc import Sequence
import copy
from dataclasses import dataclass
import functools
import math
from pathlib import Path
import re
import reprlib
from typing import Annotated, Any, NoReturn
import unicodedata

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import ErrorDetails, PydanticCustomError
import yaml

from esd_ros.contract.errors import EsdError
from esd_ros.contract.modes import ReferenceMode
from esd_ros.contract.units import MM_PER_M
from esd_ros.core.bounds import (
    ALPHA_LOOP_FRACTION,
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
VECTOR_LENGTH = 3  # x, y, z
SCENARIO_SUFFIXES = ('.yaml', '.yml')
# A normal is a direction: any length within these (shorter is the zero vector).
MIN_NORMAL_LENGTH = 1e-12
MAX_NORMAL_COMPONENT = 1e6
# Error messages: a value is quoted as a repr cut to this many characters, a whole problem text
# (which may quote a YAML error) to this many; nothing huge is ever formatted.
MAX_REPR_CHARS = 80
MAX_PROBLEM_CHARS = 400
# `name` becomes part of the bag directory name (bags/<name>-<UTC stamp>): a file-name-safe
# word that is no path, no option and no hidden file. NAME_REGEX is the same rule anchored for
# pydantic and JSON Schema, which search rather than match.
NAME_PATTERN = re.compile(r'[A-Za-z0-9_][A-Za-z0-9_.-]*')
NAME_REGEX = f'^{NAME_PATTERN.pattern}$'
NAME_RULE = "letters, digits, '_', '.' and '-', not starting with '.' or '-'"
# Unicode categories refused in every string (control, format, surrogate, private, unassigned).
_REFUSED_CATEGORY_PREFIX = 'C'
_DESCRIPTION_CONTROLS = frozenset('\n\t')  # a block-scalar description keeps its lines
# The dialect pydantic's JSON Schema follows, named in the schema for editors.
JSON_SCHEMA_DIALECT = 'https://json-schema.org/draft/2020-12/schema'
# A JSON Schema keyword of this schema's own (validators and editors ignore unknown keywords):
# the SI unit of a number, which the error messages quote.
UNIT_KEYWORD = 'unit'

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


class ScenarioError(EsdError, ValueError):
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
    reference: ReferenceMode = ReferenceMode.TIME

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
        self, *, alpha: float | None = None, duration: float | None = None,
        reference: ReferenceMode | None = None,
    ) -> Scenario:
        """
        Apply command-line overrides, validated like the file's own fields.

        :param alpha: CBF gain (1/s) replacing the file's, or None to keep it.
        :param duration: run length (s) replacing the file's, or None to keep it.
        :param reference: how the reference moves, replacing the file's, or None to keep it.
        :return: the effective scenario.
        """
        data = self.to_dict()
        if alpha is not None:
            data['alpha'] = alpha
        if duration is not None:
            data['duration'] = duration
        if reference is not None:
            data['reference'] = reference.value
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
        # Only when not the default: the paper's scenarios record the same /scenario as before.
        if self.reference is not ReferenceMode.TIME:
            data['reference'] = self.reference.value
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


# ---------------------------------------------------------------- the schema (pydantic models)
#
# The models check one file's fields; their JSON Schema (scenario_json_schema) is what editors
# see. A custom error (_refusal) carries its problem in our words and, when it is about a field
# below the model that raised it, that field's path: pydantic gives a model validator no way to
# name a sub-field itself.

_REFUSAL = 'scenario_refusal'
_RUN_BOUNDS = 'run_bounds'  # validation context key: also check what a new run may ask
_UNKNOWN_FIELD_ERRORS = frozenset({'extra_forbidden', 'invalid_key'})
_MAPPING_ERRORS = frozenset({'model_type', 'model_attributes_type', 'dict_type'})
_COMPARISONS = {'greater_than': ('>', 'gt'), 'greater_than_equal': ('>=', 'ge'),
                'less_than': ('<', 'lt'), 'less_than_equal': ('<=', 'le')}
_LIST_ERRORS = frozenset({'list_type', 'too_short', 'too_long'})
_ITEM_NOUNS = {'tumors': 'tumors', 'points': 'points', 'unsafe': 'unsafe points'}
_PATTERN_RULES = {NAME_REGEX: f'{NAME_RULE} (it names the bag directory)'}


def _refusal(problem: str, *field: str | int) -> PydanticCustomError:
    """
    Make the error a validator raises for a rule of the file.

    :param problem: what is wrong, in the words of the one-line message.
    :param field: the path of the field it is about, below the validated value (none: itself).
    :return: the error, for ``raise``.
    """
    return PydanticCustomError(_REFUSAL, '{problem}', {'problem': problem, 'field': field})


def _unit(unit: str) -> dict[str, Any]:
    return {UNIT_KEYWORD: unit}


def _refuse_controls(value: object, allowed: frozenset[str] = frozenset()) -> object:
    """
    Refuse control, format and unassigned characters in a string (before its other checks).

    :param value: the raw value; not a string is left to the type check.
    :param allowed: characters allowed all the same (a description keeps its lines).
    :return: the value.
    :raises PydanticCustomError: naming the first refused character.
    """
    if isinstance(value, str):
        for char in value:
            if (unicodedata.category(char).startswith(_REFUSED_CATEGORY_PREFIX)
                    and char not in allowed):
                raise _refusal(f'must not contain control characters, got {char!r} in '
                               f'{_short(value)}')
    return value


def _refuse_description_controls(value: object) -> object:
    return _refuse_controls(value, _DESCRIPTION_CONTROLS)


def _not_blank(value: str) -> str:
    if not value.strip():
        raise _refusal('must not be empty')
    return value


def _direction(value: list[float]) -> list[float]:
    """
    Check a plane normal: a direction of any length, not the zero vector.

    :param value: the three finite components.
    :return: the value.
    :raises PydanticCustomError: for a huge component or the zero vector.
    """
    if max(abs(component) for component in value) > MAX_NORMAL_COMPONENT:
        raise _refusal(f'components must be within +-{MAX_NORMAL_COMPONENT:g} (a direction), '
                       f'got {_short(value)}')
    if math.hypot(*value) < MIN_NORMAL_LENGTH:
        raise _refusal('must not be the zero vector')
    return value


def _three(what: str) -> BeforeValidator:
    """
    Check a vector's length before its components, as its whole value is wrong then.

    :param what: the vector as the message names it.
    :return: the validator.
    """
    def check(value: object) -> object:
        if isinstance(value, list | tuple) and len(value) != VECTOR_LENGTH:
            raise _refusal(f'must be {what}, got {_describe(value)}')
        return value

    return BeforeValidator(check)


Coordinate = Annotated[StrictFloat, Field(
    ge=-WORKSPACE_HALF_WIDTH_M, le=WORKSPACE_HALF_WIDTH_M, allow_inf_nan=False,
    description='a coordinate in base_link (m), within the workspace',
    json_schema_extra=_unit('m'),
)]
Point = Annotated[list[Coordinate], Field(
    min_length=VECTOR_LENGTH, max_length=VECTOR_LENGTH,
    description='a position [x, y, z] in base_link (m)',
), _three('a list of 3 numbers [x, y, z] (m)')]
Direction = Annotated[list[Annotated[StrictFloat, Field(allow_inf_nan=False)]], Field(
    min_length=VECTOR_LENGTH, max_length=VECTOR_LENGTH,
    description=f'a direction [x, y, z], any length, components within '
    f'+-{MAX_NORMAL_COMPONENT:g}, not the zero vector',
    json_schema_extra={
        'items': {'type': 'number', 'minimum': -MAX_NORMAL_COMPONENT,
                  'maximum': MAX_NORMAL_COMPONENT},
        'not': {'const': [0, 0, 0]},
    },
), _three('a list of 3 numbers [x, y, z]'), AfterValidator(_direction)]
ScenarioName = Annotated[StrictStr, BeforeValidator(_refuse_controls), Field(
    max_length=MAX_NAME_LENGTH, pattern=NAME_REGEX,
    description=f'{NAME_RULE}; names the bag directory (bags/<name>-<UTC stamp>)',
    # The before-validator hides the pattern from pydantic's JSON Schema; state it again.
    json_schema_extra={'pattern': NAME_REGEX},
)]
TumorName = Annotated[StrictStr, BeforeValidator(_refuse_controls), Field(
    min_length=1, max_length=MAX_NAME_LENGTH,
    description='unique among the tumors; no control characters',
), AfterValidator(_not_blank)]
Description = Annotated[StrictStr, BeforeValidator(_refuse_description_controls), Field(
    max_length=MAX_DESCRIPTION_LENGTH,
    description='free text; no control characters but newlines and tabs',
)]


class _FileModel(BaseModel):
    """What every mapping of the file shares: no unknown fields, `key:` (null) means absent."""

    model_config = ConfigDict(extra='forbid', frozen=True)

    @model_validator(mode='before')
    @classmethod
    def _null_is_absent(cls, data: Any) -> Any:
        # YAML `speed:` with no value is null: read as a missing field (refused when required,
        # the default otherwise), as the hand-written checks always did.
        if isinstance(data, dict):
            return {key: value for key, value in data.items() if value is not None}
        return data


class UnsafeInsertionFile(_FileModel):
    """A deliberately unsafe point inserted into the auto marking sequence."""

    after: StrictInt = Field(
        ge=0, le=MAX_MARKING_POINTS - 1,
        description='inserted right after auto point `after` (0-based among the `count` auto '
        'points, before any insertion, < count); several after one index keep file order',
    )
    point: Point


class MarkingFile(_FileModel):
    """The marking points of a removed tumor: explicit `points`, or `count` on a circle."""

    model_config = ConfigDict(json_schema_extra={'oneOf': [
        {'required': ['points'], 'properties': {'count': {'type': 'null'}},
         'not': {'anyOf': [{'required': [key]} for key in ('clearance', 'normal', 'unsafe')]}},
        {'required': ['count'], 'properties': {'points': {'type': 'null'}}},
    ]})

    points: list[Point] | None = Field(
        default=None, min_length=MIN_MARKING_POINTS, max_length=MAX_MARKING_POINTS,
        description='explicit marking points, in the order the path visits them',
    )
    count: StrictInt | None = Field(
        default=None, ge=MIN_MARKING_POINTS, le=MAX_MARKING_POINTS,
        description='this many points evenly on a circle of radius margin + clearance',
    )
    clearance: StrictFloat = Field(
        default=DEFAULT_CLEARANCE, ge=0.0, le=WORKSPACE_HALF_WIDTH_M, allow_inf_nan=False,
        description='between the margin sphere and the auto circle (m)',
        json_schema_extra=_unit('m'),
    )
    normal: Direction = Field(
        default=list(DEFAULT_NORMAL),
        description='normal of the circle plane; auto point i at angle 2 pi i / count from +x '
        'projected on the plane (+y when the normal is along x)',
    )
    unsafe: list[UnsafeInsertionFile] = Field(
        default=[], max_length=MAX_MARKING_POINTS,
        description='points inserted into the auto sequence (may lie inside a margin)',
    )

    @model_validator(mode='after')
    def _one_kind(self) -> MarkingFile:
        if (self.points is None) == (self.count is None):
            raise _refusal('give exactly one of `points` (explicit list) or `count` (circle)')
        if self.count is None:
            extra = sorted({'clearance', 'normal', 'unsafe'} & self.model_fields_set)
            if extra:
                raise _refusal('only applies to an auto circle (`count`)', extra[0])
            return self
        for index, insertion in enumerate(self.unsafe):
            if insertion.after >= self.count:
                raise _refusal(f'must be in 0..{self.count - 1}, got {insertion.after}',
                               'unsafe', index, 'after')
        return self


class TumorFile(_FileModel):
    """A tumor: the tip keeps out of the sphere of radius `margin` around `center`."""

    model_config = ConfigDict(json_schema_extra={
        'if': {'required': ['remove'], 'properties': {'remove': {'const': True}}},
        'then': {'required': ['marking'], 'properties': {'marking': {'type': 'object'}}},
        'else': {'properties': {'marking': {'type': 'null'}}},
    })

    name: TumorName
    center: Point = Field(description='the centre P_n in base_link (m)')
    margin: StrictFloat = Field(
        ge=MIN_MARGIN_M, le=WORKSPACE_HALF_WIDTH_M, allow_inf_nan=False,
        description='r_n, the radius the tip keeps out of (m)', json_schema_extra=_unit('m'),
    )
    remove: StrictBool = Field(default=False, description='the planner cuts around it')
    marking: MarkingFile | None = Field(
        default=None, description='required when remove is true, only then',
    )

    @model_validator(mode='after')
    def _marked_when_removed(self) -> TumorFile:
        if self.remove and self.marking is None:
            raise _refusal('required when remove is true (points or count)', 'marking')
        if not self.remove and self.marking is not None:
            raise _refusal('only a tumor with remove: true is cut around', 'marking')
        return self


class DepthFile(_FileModel):
    """The depth shell: the tip keeps inside a sphere around a removed tumor."""

    tumor: TumorName = Field(description='a tumor with remove: true')
    radius: StrictFloat = Field(
        gt=0.0, le=WORKSPACE_HALF_WIDTH_M, allow_inf_nan=False,
        description="the outer radius R (m), > that tumor's margin", json_schema_extra=_unit('m'),
    )


class ScenarioFile(_FileModel):
    """
    An esd_ros scenario file (config/scenarios/*.yaml): tumors, marking points, start, speed.

    Lengths in metres, times in seconds, in base_link. esd_ros also refuses, when it loads the
    file, what the robot cannot do (tumors overlapping, points outside the operating box, loops
    that enclose nothing, a path longer than an hour).
    """

    model_config = ConfigDict(title='esd_ros scenario')

    name: ScenarioName
    description: Description = ''
    start: Point = Field(description='the initial tip position (m), outside every margin')
    speed: StrictFloat = Field(
        ge=MIN_SPEED_M_S, le=MAX_SPEED_M_S, allow_inf_nan=False,
        description='the reference speed along the path (m/s)', json_schema_extra=_unit('m/s'),
    )
    duration: StrictFloat | None = Field(
        default=None, gt=0.0, le=MAX_DURATION_S, allow_inf_nan=False,
        description='the run length (s); default: the path time + 2 s',
        json_schema_extra=_unit('s'),
    )
    alpha: StrictFloat | None = Field(
        default=None, gt=0.0, allow_inf_nan=False,
        description=f'the CBF gain (1/s); at most {ALPHA_LOOP_FRACTION:g} of the slowest '
        'velocity-loop rate at the control rate (esd_ros.core.bounds.alpha_limit)',
        json_schema_extra=_unit('1/s'),
    )
    reference: ReferenceMode = Field(
        default=ReferenceMode.TIME,
        description="how the reference point moves: 'time', at the path speed whatever the tip "
        "does (the default); 'progress', at the path speed but never more than a bounded lead "
        'ahead of the tip along the path (a slowed tip is waited for)',
    )
    tumors: list[TumorFile] = Field(
        min_length=1, max_length=MAX_TUMORS,
        description='one or more, margins apart (each is a row of the filter QP)',
    )
    depth: DepthFile | None = Field(default=None, description='an optional depth shell')

    @field_validator('alpha')
    @classmethod
    def _within_the_loop_bound(cls, alpha: float | None, info: ValidationInfo) -> float | None:
        run_bounds = info.context.get(_RUN_BOUNDS, True) if info.context else True
        if alpha is not None and run_bounds:
            # At the default rate; `esd sim --rate` checks its own.
            reason = check_alpha(alpha)
            if reason is not None:
                raise _refusal(reason)
        return alpha

    @model_validator(mode='after')
    def _consistent(self) -> ScenarioFile:
        seen: set[str] = set()
        for index, tumor in enumerate(self.tumors):
            if tumor.name in seen:
                raise _refusal(f'duplicate tumor name {_short(tumor.name)}',
                               'tumors', index, 'name')
            seen.add(tumor.name)
        for index, tumor in enumerate(self.tumors):
            distance = math.dist(self.start, tumor.center)
            if distance < tumor.margin:
                raise _refusal(
                    f'{_format_point(self.start)} is inside the margin of tumor '
                    f'{_short(tumor.name)} (tumors[{index}]): distance {distance:.6g} m < margin '
                    f'{tumor.margin:.6g} m; the start must be safe', 'start')
        if self.depth is not None:
            by_name = {tumor.name: tumor for tumor in self.tumors}
            name = self.depth.tumor
            if name not in by_name:
                raise _refusal(f'unknown tumor {_short(name)} (tumors: '
                               f'{_one_line(", ".join(by_name), MAX_REPR_CHARS)})',
                               'depth', 'tumor')
            shelled = by_name[name]
            if not shelled.remove:
                raise _refusal(f'tumor {_short(name)} is not removed (remove: false)',
                               'depth', 'tumor')
            if self.depth.radius <= shelled.margin:
                raise _refusal(f'must be > the margin of tumor {_short(name)} '
                               f'({shelled.margin!r}), got {self.depth.radius!r}',
                               'depth', 'radius')
        return self


@functools.cache
def _json_schema() -> dict[str, Any]:
    schema: dict[str, Any] = {'$schema': JSON_SCHEMA_DIALECT}
    schema.update(ScenarioFile.model_json_schema())
    return schema


def scenario_json_schema() -> dict[str, Any]:
    """
    Give the JSON Schema of a scenario file (what `esd schema` prints).

    It checks what one file can say on its own (types, required and unknown fields, ranges,
    `points` or `count`); the rules between tumors and what the robot can reach need the loader.

    :return: a fresh copy of the JSON Schema (draft 2020-12), as plain JSON data.
    """
    return copy.deepcopy(_json_schema())


def _resolve(node: dict[str, Any], root: dict[str, Any]) -> dict[str, Any]:
    """
    Follow a ``$ref`` and see through an optional field's ``anyOf [X, null]``.

    :param node: a JSON Schema node.
    :param root: the whole schema (``$defs``).
    :return: the node that says what the value must be, the outer keys (unit) kept.
    """
    while True:
        if '$ref' in node:
            name = node['$ref'].rsplit('/', 1)[-1]
            node = {**root['$defs'][name], **{k: v for k, v in node.items() if k != '$ref'}}
        elif 'anyOf' in node:
            branches = [branch for branch in node['anyOf'] if branch.get('type') != 'null']
            if len(branches) != 1:
                return node
            node = {**branches[0], **{k: v for k, v in node.items() if k != 'anyOf'}}
        else:
            return node


def _schema_at(loc: Sequence[str | int]) -> dict[str, Any]:
    """
    Find the JSON Schema of the field at a pydantic error location.

    :param loc: the location (field names and list indices).
    :return: the field's schema, resolved; empty when the path leaves the schema.
    """
    root = _json_schema()
    node = _resolve(root, root)
    for part in loc:
        child = (node.get('properties', {}).get(part) if isinstance(part, str)
                 else node.get('items'))
        if not isinstance(child, dict):
            return {}
        node = _resolve(child, root)
    return node


def _field_path(loc: Sequence[str | int], *, key: bool = False) -> str:
    """
    Name a field the way the messages do: ``tumors[1].margin``.

    :param loc: the location (field names and list indices).
    :param key: the last element is a mapping key (an unknown field), whatever its type.
    :return: the path; ``<document>`` for the whole file.
    """
    path = ''
    for number, part in enumerate(loc):
        if isinstance(part, int) and not (key and number == len(loc) - 1):
            path += f'[{part}]'
        else:
            name = _key_name(part)
            path += f'.{name}' if path else name
    return path or '<document>'


def _range_problem(error: ErrorDetails, node: dict[str, Any]) -> str:
    value = error['input']
    unit = f' {node[UNIT_KEYWORD]}' if UNIT_KEYWORD in node else ''
    low, high = node.get('minimum'), node.get('maximum')
    if node.get('type') == 'integer' and low is not None and high is not None:
        return f'must be in {low}..{high}, got {_short(value)}'
    if low is not None and high is not None and low == -high:
        return f'must be within +-{high:g}{unit}, got {_short(value)}'
    operator, key = _COMPARISONS[error['type']]
    bound = (error.get('ctx') or {})[key]
    return f'must be {operator} {bound:g}{unit}, got {_short(value)}'


def _list_problem(error: ErrorDetails, node: dict[str, Any]) -> str:
    value, kind = error['input'], error['type']
    items = node.get('items', {})
    if node.get('minItems') == node.get('maxItems') == VECTOR_LENGTH:
        unit = f' ({items[UNIT_KEYWORD]})' if UNIT_KEYWORD in items else ''
        return f'must be a list of 3 numbers [x, y, z]{unit}, got {_describe(value)}'
    names = [part for part in error['loc'] if isinstance(part, str)]
    noun = _ITEM_NOUNS.get(names[-1] if names else '', 'items')
    if kind == 'too_short':
        minimum = (error.get('ctx') or {}).get('min_length', 1)
        wanted = f'a non-empty list of {noun}' if minimum == 1 else (
            f'a list of at least {minimum} {noun}')
        return f'must be {wanted}, got {_describe(value)}'
    if kind == 'too_long':
        length = len(value) if isinstance(value, Sequence) else '?'
        return f'at most {(error.get("ctx") or {}).get("max_length")} {noun}, got {length}'
    return f'must be a list of {noun}, got {_describe(value)}'


def _problem(error: ErrorDetails) -> str:
    """
    Say what one pydantic error means, in the words of the one-line messages.

    :param error: the error (type, location, input, context).
    :return: the problem; quoted values are cut to MAX_REPR_CHARS.
    """
    kind, value = error['type'], error['input']
    loc = tuple(error['loc'])
    if kind == 'missing':
        return 'required field is missing'
    if kind in _UNKNOWN_FIELD_ERRORS:
        allowed = ', '.join(sorted(_schema_at(loc[:-1]).get('properties', {})))
        return f'unknown field (allowed: {allowed})'
    if kind in _MAPPING_ERRORS:
        return f'must be a mapping, got {_describe(value)}'
    if kind == 'float_type':
        if isinstance(value, int) and not isinstance(value, bool):  # beyond the float range
            return f'must be finite, got {_describe(value)}'
        return f'must be a number, got {_describe(value)}'
    if kind == 'finite_number':
        return f'must be finite, got {_short(value)}'
    if kind == 'int_type':
        return f'must be an integer, got {_describe(value)}'
    if kind == 'bool_type':
        return f'must be true or false, got {_describe(value)}'
    if kind == 'string_type':
        return f'must be a string, got {_describe(value)}'
    # A string's length bound reads as a list's (too_short, too_long) once a before-validator
    # wraps the string schema.
    if kind == 'string_too_short' or (kind == 'too_short' and isinstance(value, str)):
        return 'must not be empty'
    if kind == 'string_too_long' or (kind == 'too_long' and isinstance(value, str)):
        maximum = (error.get('ctx') or {}).get('max_length')
        return f'at most {maximum} characters, got {len(value)}'
    if kind == 'string_pattern_mismatch':
        pattern = (error.get('ctx') or {}).get('pattern', '')
        return f'must be {_PATTERN_RULES.get(pattern, f"like {pattern}")}, got {_short(value)}'
    if kind in _COMPARISONS:
        return _range_problem(error, _schema_at(loc))
    if kind in _LIST_ERRORS:
        return _list_problem(error, _schema_at(loc))
    return error['msg']


def _scenario_error(err: ValidationError, source: str) -> ScenarioError:
    """
    Turn pydantic's errors into the one-line ScenarioError: the first, and how many more.

    An unknown field comes first: a misspelt key is also why its field reads as missing.

    :param err: the validation error.
    :param source: where the data came from.
    :return: the ScenarioError naming the source, the field and the problem.
    """
    errors = sorted(err.errors(include_url=False),
                    key=lambda error: error['type'] not in _UNKNOWN_FIELD_ERRORS)
    first = errors[0]
    loc: tuple[str | int, ...] = tuple(first['loc'])
    if first['type'] == _REFUSAL:
        context = first.get('ctx') or {}
        loc += tuple(context.get('field', ()))
        problem = str(context.get('problem', first['msg']))
    else:
        problem = _problem(first)
    suffix = f' (+{len(errors) - 1} more)' if len(errors) > 1 else ''
    return ScenarioError(
        source,
        _field_path(loc, key=first['type'] in _UNKNOWN_FIELD_ERRORS),
        _one_line(problem, MAX_PROBLEM_CHARS - len(suffix)) + suffix,
    )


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

    This is the schema layer (:class:`ScenarioFile`): types, names, every number within
    esd_ros.core.bounds and the rules between the file's fields. What the robot can do (reach,
    tumors apart, loops) is :func:`check_feasible`.

    :param data: the mapping read from YAML.
    :param source: where it came from, for error messages.
    :param run_bounds: also check what a new run may ask (alpha within the velocity loop's
        bound); False for a scenario recorded in a bag.
    :return: the validated scenario.
    :raises ScenarioError: on a schema violation: the first one, with how many more.
    """
    try:
        model = ScenarioFile.model_validate(data, context={_RUN_BOUNDS: run_bounds})
    except ValidationError as err:
        raise _scenario_error(err, source) from err
    return Scenario(
        name=model.name,
        description=model.description,
        start=_vector(model.start),
        speed=float(model.speed),
        duration=None if model.duration is None else float(model.duration),
        alpha=None if model.alpha is None else float(model.alpha),
        reference=model.reference,
        tumors=tuple(_tumor(tumor) for tumor in model.tumors),
        depth=None if model.depth is None else DepthShell(tumor=model.depth.tumor,
                                                          radius=float(model.depth.radius)),
        source=source,
    )


def _vector(values: Sequence[float]) -> Vector3:
    x, y, z = (float(value) for value in values)
    return (x, y, z)


def _tumor(tumor: TumorFile) -> Tumor:
    marking = None
    spec = tumor.marking
    if spec is not None and spec.points is not None:
        marking = MarkingSpec(points=tuple(_vector(point) for point in spec.points))
    elif spec is not None:
        marking = MarkingSpec(
            count=spec.count,
            clearance=float(spec.clearance),
            normal=_vector(spec.normal),
            unsafe=tuple(UnsafeInsertion(after=item.after, point=_vector(item.point))
                         for item in spec.unsafe),
        )
    return Tumor(name=tumor.name, center=_vector(tumor.center), margin=float(tumor.margin),
                 remove=tumor.remove, marking=marking)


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
    """What the robot can do, checked on a valid scenario; refusals name the field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, field: str, problem: str) -> NoReturn:
        raise ScenarioError(self.source, field, problem)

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

"""
Scenario files (config/scenarios/*.yaml): loading, validation and the effective scenario.

A scenario names the tumors, which of them to cut around, their marking points, the start of the
tip, the reference speed and the optional depth shell (design.md section 4). Everything is
validated before anything moves; a malformed file raises :class:`ScenarioError` naming the file,
the field and the problem.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
import math
from pathlib import Path
from typing import Any

import yaml

Vector3 = tuple[float, float, float]

DEFAULT_CLEARANCE = 0.0005  # m, between the margin sphere and the auto marking circle
DEFAULT_NORMAL: Vector3 = (0.0, 0.0, 1.0)
MIN_MARKING_POINTS = 3  # fewer points cannot enclose a tumor
SCENARIO_SUFFIXES = ('.yaml', '.yml')

_TOP_LEVEL_FIELDS = {
    'name', 'description', 'start', 'speed', 'duration', 'alpha', 'tumors', 'depth',
}
_TUMOR_FIELDS = {'name', 'center', 'margin', 'remove', 'marking'}
_MARKING_FIELDS = {'points', 'count', 'clearance', 'normal', 'unsafe'}
_UNSAFE_FIELDS = {'after', 'point'}
_DEPTH_FIELDS = {'tumor', 'radius'}


class ScenarioError(ValueError):
    """A scenario that cannot be used: names the file, the field and what is wrong."""

    def __init__(self, source: str, field: str, problem: str) -> None:
        self.source = source
        self.field = field
        self.problem = problem
        super().__init__(f'{source}: {field}: {problem}')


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


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate keys instead of silently keeping the last one."""


def _construct_unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode) -> dict:
    mapping: dict = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        if key in mapping:
            raise yaml.constructor.ConstructorError(
                None, None, f'duplicate key {key!r}', key_node.start_mark
            )
        mapping[key] = loader.construct_object(value_node, deep=True)
    return mapping


_UniqueKeyLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_unique_mapping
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
    from esd_ros.resources import scenario_directory

    bundled = scenario_directory() / f'{name_or_path}.yaml'
    if bundled.is_file() or not candidate.exists():
        return bundled
    return candidate


def load_scenario(name_or_path: str | Path) -> Scenario:
    """
    Load and validate a scenario file.

    :param name_or_path: a path, or the name of a bundled scenario (``scenario1``..``scenario4``).
    :return: the validated scenario.
    :raises ScenarioError: when the file is missing, is not YAML or breaks the schema.
    """
    path = resolve_scenario_path(name_or_path)
    source = str(path)
    try:
        text = path.read_text(encoding='utf-8')
    except FileNotFoundError as err:
        from esd_ros.resources import bundled_scenario_names

        raise ScenarioError(
            source,
            '<file>',
            f'no such file (bundled scenarios: {", ".join(bundled_scenario_names())})',
        ) from err
    except (OSError, UnicodeDecodeError) as err:
        raise ScenarioError(source, '<file>', f'cannot read: {err}') from err
    return parse_scenario(text, source=source)


def parse_scenario(text: str, *, source: str = '<memory>') -> Scenario:
    """
    Parse and validate scenario YAML text.

    :param text: the YAML document.
    :param source: where it came from, for error messages (a path, or a topic name).
    :return: the validated scenario.
    :raises ScenarioError: on a YAML syntax error or a schema violation.
    """
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as err:
        raise ScenarioError(source, '<yaml>', f'not valid YAML: {err}') from err
    return scenario_from_dict(data, source=source)


def scenario_from_dict(data: Any, *, source: str = '<memory>') -> Scenario:
    """
    Validate already-parsed scenario data.

    :param data: the mapping read from YAML.
    :param source: where it came from, for error messages.
    :return: the validated scenario.
    :raises ScenarioError: on a schema violation.
    """
    check = _Checker(source)
    top = check.mapping(data, '<document>', _TOP_LEVEL_FIELDS)
    name = check.string(check.required(top, 'name', '<document>'), 'name')
    description = ''
    if 'description' in top and top['description'] is not None:
        description = check.string(top['description'], 'description', allow_empty=True)
    start = check.vector3(check.required(top, 'start', '<document>'), 'start')
    speed = check.positive(check.required(top, 'speed', '<document>'), 'speed')
    duration = check.optional_positive(top.get('duration'), 'duration')
    alpha = check.optional_positive(top.get('alpha'), 'alpha')

    raw_tumors = check.required(top, 'tumors', '<document>')
    if not isinstance(raw_tumors, list) or not raw_tumors:
        check.fail('tumors', f'must be a non-empty list of tumors, got {_describe(raw_tumors)}')
    tumors = tuple(check.tumor(raw, f'tumors[{index}]') for index, raw in enumerate(raw_tumors))
    seen: set[str] = set()
    for index, tumor in enumerate(tumors):
        if tumor.name in seen:
            check.fail(f'tumors[{index}].name', f'duplicate tumor name {tumor.name!r}')
        seen.add(tumor.name)

    for index, tumor in enumerate(tumors):
        distance = math.dist(start, tumor.center)
        if distance < tumor.margin:
            check.fail(
                'start',
                f'{list(start)} is inside the margin of tumor {tumor.name!r} (tumors[{index}]): '
                f'distance {distance:.6g} m < margin {tumor.margin:.6g} m; '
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


def _describe(value: Any) -> str:
    return f'{type(value).__name__} {value!r}' if value is not None else 'nothing'


class _Checker:
    """Field validators that raise ScenarioError with the file and the field path."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, field: str, problem: str) -> None:
        raise ScenarioError(self.source, field, problem)

    def mapping(self, value: Any, field: str, allowed: set[str]) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            self.fail(field, f'must be a mapping, got {_describe(value)}')
        unknown = sorted(str(key) for key in value if key not in allowed)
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

    def string(self, value: Any, field: str, *, allow_empty: bool = False) -> str:
        if not isinstance(value, str):
            self.fail(field, f'must be a string, got {_describe(value)}')
        if not allow_empty and not value.strip():
            self.fail(field, 'must not be empty')
        return value

    def number(self, value: Any, field: str) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(field, f'must be a number, got {_describe(value)}')
        try:
            finite = math.isfinite(value)
        except OverflowError:  # an integer too large for a float
            finite = False
        if not finite:
            self.fail(field, f'must be finite, got {value!r}')
        return float(value)

    def positive(self, value: Any, field: str) -> float:
        number = self.number(value, field)
        if number <= 0.0:
            self.fail(field, f'must be > 0, got {number!r}')
        return number

    def optional_positive(self, value: Any, field: str) -> float | None:
        return None if value is None else self.positive(value, field)

    def integer(self, value: Any, field: str) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(field, f'must be an integer, got {_describe(value)}')
        return value

    def vector3(self, value: Any, field: str) -> Vector3:
        if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 3:
            self.fail(field, f'must be a list of 3 numbers [x, y, z] (m), got {_describe(value)}')
        x, y, z = (self.number(item, f'{field}[{axis}]') for axis, item in enumerate(value))
        return (x, y, z)

    def tumor(self, value: Any, field: str) -> Tumor:
        raw = self.mapping(value, field, _TUMOR_FIELDS)
        name = self.string(self.required(raw, 'name', field), f'{field}.name')
        center = self.vector3(self.required(raw, 'center', field), f'{field}.center')
        margin = self.positive(self.required(raw, 'margin', field), f'{field}.margin')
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
            points_raw = raw['points']
            if not isinstance(points_raw, list) or len(points_raw) < MIN_MARKING_POINTS:
                self.fail(
                    f'{field}.points',
                    f'must be a list of at least {MIN_MARKING_POINTS} points, '
                    f'got {_describe(points_raw)}',
                )
            points = tuple(
                self.vector3(point, f'{field}.points[{index}]')
                for index, point in enumerate(points_raw)
            )
            return MarkingSpec(points=points)
        count = self.integer(raw['count'], f'{field}.count')
        if count < MIN_MARKING_POINTS:
            self.fail(f'{field}.count', f'must be >= {MIN_MARKING_POINTS}, got {count}')
        clearance = DEFAULT_CLEARANCE
        if raw.get('clearance') is not None:
            clearance = self.number(raw['clearance'], f'{field}.clearance')
            if clearance < 0.0:
                self.fail(f'{field}.clearance', f'must be >= 0, got {clearance!r}')
        normal = DEFAULT_NORMAL
        if raw.get('normal') is not None:
            normal = self.vector3(raw['normal'], f'{field}.normal')
            if math.hypot(*normal) < 1e-12:
                self.fail(f'{field}.normal', 'must not be the zero vector')
        unsafe: list[UnsafeInsertion] = []
        unsafe_raw = raw.get('unsafe')
        if unsafe_raw is not None:
            if not isinstance(unsafe_raw, list):
                self.fail(f'{field}.unsafe', f'must be a list, got {_describe(unsafe_raw)}')
            for index, item in enumerate(unsafe_raw):
                item_field = f'{field}.unsafe[{index}]'
                entry = self.mapping(item, item_field, _UNSAFE_FIELDS)
                after = self.integer(
                    self.required(entry, 'after', item_field), f'{item_field}.after'
                )
                if not 0 <= after < count:
                    self.fail(f'{item_field}.after', f'must be in 0..{count - 1}, got {after}')
                point = self.vector3(
                    self.required(entry, 'point', item_field), f'{item_field}.point'
                )
                unsafe.append(UnsafeInsertion(after=after, point=point))
        return MarkingSpec(count=count, clearance=clearance, normal=normal, unsafe=tuple(unsafe))

    def depth(self, value: Any, tumors: tuple[Tumor, ...]) -> DepthShell:
        raw = self.mapping(value, 'depth', _DEPTH_FIELDS)
        tumor_name = self.string(self.required(raw, 'tumor', 'depth'), 'depth.tumor')
        radius = self.positive(self.required(raw, 'radius', 'depth'), 'depth.radius')
        by_name = {tumor.name: tumor for tumor in tumors}
        if tumor_name not in by_name:
            self.fail(
                'depth.tumor', f'unknown tumor {tumor_name!r} (tumors: {", ".join(by_name)})'
            )
        tumor = by_name[tumor_name]
        if not tumor.remove:
            self.fail('depth.tumor', f'tumor {tumor_name!r} is not removed (remove: false)')
        if radius <= tumor.margin:
            self.fail(
                'depth.radius',
                f'must be > the margin of tumor {tumor_name!r} ({tumor.margin!r}), got {radius!r}',
            )
        return DepthShell(tumor=tumor_name, radius=radius)


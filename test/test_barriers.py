"""Tests of esd_ros.core.barriers: the barrier protocol, the sphere barriers and their batches."""

from __future__ import annotations

from dataclasses import dataclass
import math
from types import SimpleNamespace

import numpy as np
import pytest

from esd_ros.contract.errors import EsdError
from esd_ros.core import barriers as barriers_module
from esd_ros.core.barriers import (
    Barrier,
    BarrierKind,
    BarrierTypeError,
    DepthShellBarrier,
    InvalidBarrierError,
    LatchRule,
    SingleBatch,
    Sphere,
    SphereBarrier,
    SphereBatch,
    TumorMarginBarrier,
    barriers_from_scenario,
    batch_factory,
    register_batch,
)
from esd_ros.core.safe_set import ConstraintActivation, SafeSet, activation_mask_over_time
from esd_ros.core.scenario import load_scenario

SCENARIOS = ('scenario1', 'scenario2', 'scenario3', 'scenario4')
RANDOM_POINTS = 500


def random_points(seed: int, count: int = RANDOM_POINTS) -> np.ndarray:
    """Points around the origin, plus a centre hit exactly and a NaN."""
    points = np.random.default_rng(seed).uniform(-0.03, 0.03, (count, 3))
    points[0] = (0.001, -0.002, 0.003)  # the centre of the spheres below
    points[1] = (math.nan, 0.0, 0.0)
    return points


def spheres() -> list[SphereBarrier]:
    center = (0.001, -0.002, 0.003)
    return [
        TumorMarginBarrier('tumor/a', center, 0.004),
        DepthShellBarrier('depth/a', center, 0.007),
        SphereBarrier('keep-in/always', (0.01, 0.0, -0.01), 0.02, BarrierKind.KEEP_IN,
                      LatchRule.ALWAYS),
    ]


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    """Bitwise equality (NaN equal to NaN, -0.0 different from 0.0)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return a.shape == b.shape and a.tobytes() == b.tobytes()


# --- a barrier defined outside the module, as a plane barrier would be added ----------------


@dataclass(frozen=True)
class Plane:
    """Drawing description of a plane: a point on it and its unit normal."""

    point: tuple[float, float, float]
    normal: tuple[float, float, float]


@dataclass(frozen=True)
class PlaneBarrier:
    """Keep on the side the normal points to: ``h = n . (x - p)``."""

    label: str
    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    kind: BarrierKind = BarrierKind.KEEP_OUT
    latch: LatchRule = LatchRule.ALWAYS

    @property
    def shape(self) -> Plane:
        return Plane(self.point, self.normal)

    def value(self, point):
        return float(sum(n * (x - p) for n, x, p in zip(self.normal, point, self.point,
                                                         strict=True)))

    def gradient(self, point):
        return np.array(self.normal, dtype=np.float64)

    def values(self, points):
        points = np.asarray(points, dtype=np.float64)
        return np.array([self.value(row) for row in points.tolist()])

    def gradients(self, points):
        return np.tile(np.array(self.normal), (len(points), 1))


class PlaneBatch:
    """A batch of planes, counting its calls so the test sees it was used."""

    calls = 0

    def __init__(self, barriers):
        self._planes = tuple(barriers)

    def point(self, x, y, z):
        PlaneBatch.calls += 1
        values = [plane.value((x, y, z)) for plane in self._planes]
        components = [c for plane in self._planes for c in plane.normal]
        return values, components

    def values(self, points):
        return np.stack([plane.values(points) for plane in self._planes], axis=1)


FLOOR = PlaneBarrier('floor', (0.0, 0.0, -0.01), (0.0, 0.0, 1.0))
# Latched keep-in plane: enforced once the tip has been below z = 0.02.
CEILING = PlaneBarrier('ceiling', (0.0, 0.0, 0.02), (0.0, 0.0, -1.0), BarrierKind.KEEP_IN,
                       LatchRule.FROM_FIRST_INSIDE)


# --- the sphere barriers --------------------------------------------------------------------


def test_sphere_barriers_follow_the_protocol():
    margin, shell, other = spheres()
    for barrier in (margin, shell, other, FLOOR):
        assert isinstance(barrier, Barrier)
    assert (margin.kind, margin.latch) == (BarrierKind.KEEP_OUT, LatchRule.ALWAYS)
    assert (shell.kind, shell.latch) == (BarrierKind.KEEP_IN, LatchRule.FROM_FIRST_INSIDE)
    assert margin.shape == Sphere((0.001, -0.002, 0.003), 0.004)
    assert isinstance(shell.shape, Sphere) and shell.shape.radius == 0.007
    with pytest.raises(TypeError):
        TumorMarginBarrier('t', (0.0, 0.0, 0.0), 0.01, BarrierKind.KEEP_IN)  # kind is fixed


def test_sphere_values_and_gradients_by_hand():
    margin = TumorMarginBarrier('tumor/a', (0.0, 0.0, 0.0), 0.01)
    shell = DepthShellBarrier('depth/a', (0.0, 0.0, 0.0), 0.06)
    position = (0.03, 0.04, 0.0)  # 0.05 m from the centre
    assert margin.value(position) == pytest.approx(0.04)
    assert shell.value(position) == pytest.approx(0.01)
    np.testing.assert_allclose(margin.gradient(position), [0.6, 0.8, 0.0])
    np.testing.assert_allclose(shell.gradient(position), [-0.6, -0.8, 0.0])
    assert margin.gradient((0.0, 0.0, 0.0)).tolist() == [0.0, 0.0, 0.0]  # at the centre
    assert math.isnan(margin.value((math.nan, 0.0, 0.0)))
    assert np.isnan(shell.gradient((0.0, math.nan, 0.0))).all()


@pytest.mark.parametrize('index', range(3))
def test_sphere_single_point_and_vectorised_agree_bitwise(index):
    barrier = spheres()[index]
    points = random_points(index)
    values = barrier.values(points)
    gradients = barrier.gradients(points)
    assert values.shape == (len(points),) and gradients.shape == (len(points), 3)
    for row, point in enumerate(points):
        assert same_bits(values[row], barrier.value(point))
        assert same_bits(gradients[row], barrier.gradient(point))
    if barrier.center == tuple(points[0]):
        assert gradients[0].tolist() == [0.0, 0.0, 0.0]


def test_sphere_values_are_the_signed_distance_formula_bitwise():
    """H = sign (||x - P|| - r), grad = (x - P) / ||x - P|| * sign, in this order of operations."""
    for barrier in spheres():
        sign = 1.0 if barrier.kind is BarrierKind.KEEP_OUT else -1.0
        cx, cy, cz = barrier.center
        for x, y, z in random_points(7, 50)[2:].tolist():
            dx, dy, dz = x - cx, y - cy, z - cz
            distance = math.sqrt(dx * dx + dy * dy + dz * dz)
            assert same_bits(barrier.value((x, y, z)), sign * (distance - barrier.radius))
            assert same_bits(barrier.gradient((x, y, z)),
                             [dx / distance * sign, dy / distance * sign, dz / distance * sign])


def test_sphere_batch_matches_each_barrier_bitwise():
    barriers = spheres()
    batch = SphereBatch(barriers)
    points = random_points(3)
    table = batch.values(points)
    for column, barrier in enumerate(barriers):
        assert same_bits(table[:, column], barrier.values(points))
    for point in points[:50].tolist():
        values, components = batch.point(*point)
        assert same_bits(values, [b.value(point) for b in barriers])
        assert same_bits(components, np.concatenate([b.gradient(point) for b in barriers]))


@pytest.mark.parametrize(
    'arguments, error',
    [
        (('t', (0.0, 0.0, 0.0), 0.0), InvalidBarrierError),
        (('t', (0.0, 0.0, 0.0), -1e-3), InvalidBarrierError),
        (('t', (0.0, 0.0, 0.0), math.inf), InvalidBarrierError),
        (('t', (0.0, 0.0, 0.0), math.nan), InvalidBarrierError),
        (('t', (0.0, 0.0, 0.0), '0.01'), BarrierTypeError),
        (('t', (0.0, 0.0, 0.0), True), BarrierTypeError),
        (('t', (0.0, math.nan, 0.0), 0.01), InvalidBarrierError),
        (('t', (0.0, 0.0), 0.01), InvalidBarrierError),
        (('t', 'abc', 0.01), InvalidBarrierError),
        (('t', None, 0.01), InvalidBarrierError),
        (('', (0.0, 0.0, 0.0), 0.01), InvalidBarrierError),
        ((None, (0.0, 0.0, 0.0), 0.01), InvalidBarrierError),
    ],
)
def test_invalid_sphere_barriers_are_rejected(arguments, error):
    with pytest.raises(error) as raised:
        TumorMarginBarrier(*arguments)
    assert isinstance(raised.value, EsdError)
    assert isinstance(raised.value, ValueError if error is InvalidBarrierError else TypeError)


def test_sphere_barrier_kind_and_latch_are_checked():
    with pytest.raises(BarrierTypeError, match='kind'):
        SphereBarrier('t', (0.0, 0.0, 0.0), 0.01, 'keep_out', LatchRule.ALWAYS)
    with pytest.raises(BarrierTypeError, match='latch'):
        SphereBarrier('t', (0.0, 0.0, 0.0), 0.01, BarrierKind.KEEP_OUT, 'always')


def test_sphere_barrier_stores_floats():
    barrier = TumorMarginBarrier('t', np.array([1, 2, 3]), 1)
    assert barrier.center == (1.0, 2.0, 3.0) and type(barrier.center[0]) is float
    assert type(barrier.radius) is float
    assert barrier == TumorMarginBarrier('t', (1.0, 2.0, 3.0), 1.0)
    assert barrier != SphereBarrier('t', (1.0, 2.0, 3.0), 1.0, BarrierKind.KEEP_OUT,
                                    LatchRule.ALWAYS)  # another class


# --- from a scenario ------------------------------------------------------------------------


@pytest.mark.parametrize('name', SCENARIOS)
def test_barriers_from_scenario_files(name):
    scenario = load_scenario(name)
    barriers = barriers_from_scenario(scenario)
    margins = [b for b in barriers if isinstance(b, TumorMarginBarrier)]
    assert [b.label for b in margins] == [f'tumor/{t.name}' for t in scenario.tumors]
    for barrier, tumor in zip(margins, scenario.tumors, strict=True):
        assert barrier.shape == Sphere(tuple(tumor.center), tumor.margin)
    shells = barriers[len(margins):]
    if scenario.depth is None:
        assert shells == ()
    else:
        (shell,) = shells
        assert isinstance(shell, DepthShellBarrier)
        assert shell.label == f'depth/{scenario.depth.tumor}'
        assert shell.shape == Sphere(tuple(scenario.tumor(scenario.depth.tumor).center),
                                     scenario.depth.radius)
    assert SafeSet.from_scenario(scenario).barriers == barriers


def test_barriers_from_scenario_refuses_an_unknown_shell_tumor():
    scenario = SimpleNamespace(
        tumors=(SimpleNamespace(name='a', center=(0.0, 0.0, 0.0), margin=0.01),),
        depth=SimpleNamespace(tumor='zz', radius=0.02),
    )
    with pytest.raises(InvalidBarrierError, match="unknown tumor 'zz'.*known: a"):
        barriers_from_scenario(scenario)
    assert barriers_from_scenario(SimpleNamespace(tumors=())) == ()  # no depth attribute at all


# --- batches and a barrier kind added from outside -------------------------------------------


def test_batch_lookup_follows_the_class_hierarchy():
    margin, shell, other = spheres()
    assert batch_factory(margin) is batch_factory(shell) is batch_factory(other) is SphereBatch
    assert batch_factory(FLOOR) is SingleBatch
    with pytest.raises(BarrierTypeError):
        register_batch('PlaneBarrier', PlaneBatch)
    with pytest.raises(BarrierTypeError, match='not a SphereBarrier'):
        SphereBatch([FLOOR])


def mixed_barriers():
    """Spheres and planes interleaved, so that the rows of two batches alternate."""
    margin, shell, other = spheres()
    return [margin, FLOOR, shell, CEILING, other]


def check_mixed(safe_set, barriers):
    """Check that the safe set's rows are each barrier's own numbers, in row order, bitwise."""
    points = random_points(11, 100)
    table = safe_set.values(points)
    for row, barrier in enumerate(barriers):
        assert same_bits(table[:, row], barrier.values(points))
    for point in points:
        values, gradients = safe_set.evaluate(point)
        assert same_bits(values, [b.value(point) for b in barriers])
        assert same_bits(gradients, np.stack([b.gradient(point) for b in barriers]))
        assert same_bits(safe_set.values(point), values)


def test_a_new_barrier_kind_works_without_a_batch():
    barriers = mixed_barriers()
    safe_set = SafeSet(barriers)
    assert safe_set.labels == ('tumor/a', 'floor', 'depth/a', 'ceiling', 'keep-in/always')
    assert safe_set.latched.tolist() == [False, False, True, True, False]
    check_mixed(safe_set, barriers)


def test_a_safe_set_checks_every_barrier_it_is_given():
    with pytest.raises(InvalidBarrierError, match='barrier 1: barrier label'):
        SafeSet([FLOOR, PlaneBarrier('', (0.0, 0.0, 0.0), (1.0, 0.0, 0.0))])
    with pytest.raises(BarrierTypeError, match='barrier 0: kind and latch'):
        SafeSet([PlaneBarrier('p', (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 'keep_out')])
    with pytest.raises(BarrierTypeError, match='barrier 0: expected a Barrier, got Plane'):
        SafeSet([Plane((0.0, 0.0, 0.0), (1.0, 0.0, 0.0))])


def test_a_registered_batch_evaluates_its_barriers(monkeypatch):
    monkeypatch.setitem(barriers_module._BATCHES, PlaneBarrier, PlaneBatch)
    before = PlaneBatch.calls
    barriers = mixed_barriers()
    safe_set = SafeSet(barriers)
    check_mixed(safe_set, barriers)
    assert PlaneBatch.calls > before


def test_the_latch_rule_decides_activation_whatever_the_shape():
    safe_set = SafeSet([FLOOR, CEILING])
    activation = ConstraintActivation(safe_set)
    above = safe_set.values([0.0, 0.0, 0.03])  # above the ceiling: not inside yet
    assert activation.update(above).tolist() == [True, False]
    inside = safe_set.values([0.0, 0.0, 0.01])
    assert activation.update(inside).tolist() == [True, True]
    assert activation.update(above).tolist() == [True, True]  # latched
    trajectory = safe_set.values(np.array([[0.0, 0.0, 0.03], [0.0, 0.0, 0.01],
                                           [0.0, 0.0, 0.03]]))
    assert activation_mask_over_time(safe_set, trajectory).tolist() == [
        [True, False], [True, True], [True, True]]


# --- drawing: the markers switch on the shape ------------------------------------------------


def marker_modules():
    visualization = pytest.importorskip('esd_ros.ros.visualization')
    from builtin_interfaces.msg import Time

    from esd_ros.core.planner import CutPlanner
    return visualization, Time(sec=1, nanosec=2), CutPlanner


@pytest.mark.parametrize('name', SCENARIOS)
def test_scenario_markers_draw_every_barrier_from_its_shape(name):
    visualization, stamp, planner_class = marker_modules()
    scenario = load_scenario(name)
    markers = visualization.scenario_markers(scenario, planner_class(scenario), stamp).markers
    expected = [(t.center, 2.0 * t.margin,
                 visualization.TARGET_COLOR if t.remove else visualization.PRESERVED_COLOR)
                for t in scenario.tumors]
    if scenario.depth is not None:
        expected.append((scenario.tumor(scenario.depth.tumor).center,
                         2.0 * scenario.depth.radius, visualization.DEPTH_COLOR))
    for index, (center, diameter, color) in enumerate(expected):
        marker = markers[index]
        assert marker.id == index and marker.type == marker.SPHERE
        position = marker.pose.position
        assert (position.x, position.y, position.z) == tuple(center)
        assert marker.scale.x == marker.scale.y == marker.scale.z == diameter
        assert marker.color == color
    # Then the marking points and the path line.
    assert len(markers) == len(expected) + len(planner_class(scenario).marking_points) + 1


def test_a_shape_without_a_drawing_is_refused_and_a_registered_one_is_used(monkeypatch):
    visualization, stamp, _ = marker_modules()
    with pytest.raises(BarrierTypeError, match="'floor'.*no marker for shape Plane"):
        visualization.barrier_marker(0, FLOOR, visualization.DEPTH_COLOR, stamp)

    def plane_marker(marker_id, shape, color, marker_stamp):
        marker = visualization.barrier_marker(
            marker_id, TumorMarginBarrier('stand-in', shape.point, 1.0), color, marker_stamp)
        marker.type = marker.CUBE
        return marker

    monkeypatch.setitem(visualization.SHAPE_MARKERS, Plane, plane_marker)
    marker = visualization.barrier_marker(4, FLOOR, visualization.DEPTH_COLOR, stamp)
    assert marker.id == 4 and marker.type == marker.CUBE and marker.pose.position.z == -0.01

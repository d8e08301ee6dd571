"""Tests of esd_ros.core.planner: marking circle, classification, reference path, velocity."""

import math

import numpy as np
import pytest

from esd_ros.core.planner import (
    PATH_TAIL_S,
    CutPlanner,
    ReferencePath,
    circle_basis,
    loop_windows,
    marking_plane_normal,
    marking_points,
    reference_waypoints,
    run_duration,
    tumor_marking_positions,
)
from esd_ros.core.scenario import load_scenario, scenario_from_dict

GEOMETRY_TOL = 1e-12  # m, on sub-centimetre coordinates built from a few float operations
FD_STEP = 1e-4  # s, central differences of p_ref (speed ~2 mm/s: ~2e-7 m per step)
FD_TOL = 1e-9  # m/s


def make_scenario(tumors, *, start=(0.02, 0.0, 0.03), speed=0.002, duration=None):
    data = {'name': 'test', 'start': list(start), 'speed': speed, 'tumors': tumors}
    if duration is not None:
        data['duration'] = duration
    return scenario_from_dict(data)


def circle_tumor(count, *, center=(0.0, 0.0, 0.03), margin=0.003, clearance=0.0005,
                 normal=(0.0, 0.0, 1.0), unsafe=(), name='target'):
    marking = {'count': count, 'clearance': clearance, 'normal': list(normal)}
    if unsafe:
        marking['unsafe'] = [{'after': after, 'point': list(point)} for after, point in unsafe]
    return {'name': name, 'center': list(center), 'margin': margin, 'remove': True,
            'marking': marking}


def expected_e1(normal):
    """+x projected on the plane, or +y when the normal is along x (computed independently)."""
    n = np.asarray(normal, dtype=float) / np.linalg.norm(normal)
    for axis in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        projected = axis - (axis @ n) * n
        if np.linalg.norm(projected) > 1e-6:
            return projected / np.linalg.norm(projected)
    raise AssertionError('unreachable')


# ---------------------------------------------------------------- the auto circle

NORMALS = [
    (0.0, 0.0, 1.0),
    (0.0, 0.0, -1.0),
    (0.0, 0.0, 7.0),
    (1.0, 0.0, 0.0),
    (-2.0, 0.0, 0.0),
    (0.0, 1.0, 0.0),
    (1.0, 1.0, 1.0),
    (0.3, -0.2, 0.9),
    (-0.5, 0.8, -0.1),
]


@pytest.mark.parametrize('normal', NORMALS)
def test_circle_basis_is_right_handed_and_starts_at_projected_x(normal):
    """Return e1 = projected +x (or +y), e2 = n x e1, n the unit normal."""
    e1, e2, n = circle_basis(normal)
    unit = np.asarray(normal) / np.linalg.norm(normal)
    # Unit vectors normalised with np.linalg.norm (BLAS nrm2, CPU-specific kernels): each entry
    # rounds by a few ulps of 1 per evaluation, a product of two by twice that; 16 ulps.
    np.testing.assert_allclose(n, unit, atol=16 * np.finfo(float).eps)
    np.testing.assert_allclose(e1, expected_e1(normal), atol=16 * np.finfo(float).eps)
    np.testing.assert_allclose(e2, np.cross(unit, e1), atol=16 * np.finfo(float).eps)
    basis = np.stack([e1, e2, n])
    np.testing.assert_allclose(basis @ basis.T, np.eye(3), atol=16 * np.finfo(float).eps)
    assert np.linalg.det(basis) == pytest.approx(1.0)


@pytest.mark.parametrize('normal', NORMALS)
@pytest.mark.parametrize('count', [3, 4, 7, 8, 12])
def test_auto_circle_points(normal, count):
    """Place point i at margin+clearance, in the plane, at angle 2 pi i / count about n."""
    center = np.array([0.001, -0.002, 0.031])
    margin, clearance = 0.0025, 0.0007
    tumor = make_scenario([circle_tumor(count, center=center, margin=margin,
                                        clearance=clearance, normal=normal)]).tumors[0]
    positions, inserted = tumor_marking_positions(tumor)
    assert len(positions) == count
    assert inserted == [False] * count
    n = np.asarray(normal) / np.linalg.norm(normal)
    e1 = expected_e1(normal)
    e2 = np.cross(n, e1)
    radius = margin + clearance
    for index, position in enumerate(positions):
        offset = np.asarray(position) - center
        assert np.linalg.norm(offset) == pytest.approx(radius, abs=GEOMETRY_TOL)
        assert offset @ n == pytest.approx(0.0, abs=GEOMETRY_TOL)
        angle = math.atan2(offset @ e2, offset @ e1) % (2 * math.pi)
        expected = 2 * math.pi * index / count
        assert math.remainder(angle - expected, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(positions[0], center + radius * e1, atol=GEOMETRY_TOL)
    # counter-clockwise about the normal: consecutive offsets turn positively about n
    for first, second in zip(positions, positions[1:] + positions[:1], strict=True):
        turn = np.cross(np.asarray(first) - center, np.asarray(second) - center)
        assert turn @ n > 0


def test_auto_circle_concrete_points_for_z_and_x_normals():
    """Put point 0 at +x for normal +z, at +y for normal +x, and go counter-clockwise."""
    radius = 0.0035
    z_tumor = make_scenario([circle_tumor(4, center=(0.0, 0.0, 0.03))]).tumors[0]
    z_points, _ = tumor_marking_positions(z_tumor)
    np.testing.assert_allclose(
        z_points,
        [[radius, 0.0, 0.03], [0.0, radius, 0.03], [-radius, 0.0, 0.03], [0.0, -radius, 0.03]],
        atol=GEOMETRY_TOL,
    )
    x_tumor = make_scenario([circle_tumor(4, center=(0.0, 0.0, 0.03),
                                          normal=(1.0, 0.0, 0.0))]).tumors[0]
    x_points, _ = tumor_marking_positions(x_tumor)
    # e1 = +y, e2 = x cross y = +z
    np.testing.assert_allclose(
        x_points,
        [[0.0, radius, 0.03], [0.0, 0.0, 0.03 + radius], [0.0, -radius, 0.03],
         [0.0, 0.0, 0.03 - radius]],
        atol=GEOMETRY_TOL,
    )
    down_tumor = make_scenario([circle_tumor(4, center=(0.0, 0.0, 0.03),
                                             normal=(0.0, 0.0, -1.0))]).tumors[0]
    down_points, _ = tumor_marking_positions(down_tumor)
    # about -z counter-clockwise is clockwise seen from +z: e2 = -z cross x = -y
    np.testing.assert_allclose(down_points[1], [0.0, -radius, 0.03], atol=GEOMETRY_TOL)


def test_zero_clearance_puts_points_on_the_margin():
    """Put the circle on the margin sphere when the clearance is zero."""
    tumor = make_scenario([circle_tumor(5, clearance=0.0)]).tumors[0]
    positions, _ = tumor_marking_positions(tumor)
    for position in positions:
        assert math.dist(position, tumor.center) == pytest.approx(tumor.margin, abs=1e-15)


def test_unsafe_insertions_follow_their_auto_index_in_file_order():
    """Insert unsafe points right after auto index `after`, keeping file order."""
    u1 = (0.0001, 0.0, 0.03)
    u2 = (0.0002, 0.0, 0.03)
    u3 = (0.0003, 0.0, 0.03)
    u4 = (0.0004, 0.0, 0.03)
    tumor = make_scenario([
        circle_tumor(6, unsafe=[(3, u1), (0, u2), (3, u3), (5, u4)]),
    ]).tumors[0]
    auto = make_scenario([circle_tumor(6)]).tumors[0]
    auto_points, _ = tumor_marking_positions(auto)
    positions, inserted = tumor_marking_positions(tumor)
    expected = [auto_points[0], u2, auto_points[1], auto_points[2], auto_points[3], u1, u3,
                auto_points[4], auto_points[5], u4]
    assert positions == expected
    assert inserted == [False, True, False, False, False, True, True, False, False, True]


def test_explicit_points_are_used_in_order():
    """Use explicit marking points as given, none of them inserted."""
    points = [[0.004, 0.0, 0.03], [0.0, 0.005, 0.03], [-0.004, 0.0, 0.031], [0.0, -0.004, 0.03]]
    tumor = make_scenario([{'name': 't', 'center': [0.0, 0.0, 0.03], 'margin': 0.003,
                            'remove': True, 'marking': {'points': points}}]).tumors[0]
    positions, inserted = tumor_marking_positions(tumor)
    assert [list(p) for p in positions] == points
    assert inserted == [False] * 4


def test_marking_positions_reject_preserved_tumor():
    """Raise ValueError for a tumor without a marking spec."""
    scenario = load_scenario('scenario3')
    with pytest.raises(ValueError):
        tumor_marking_positions(scenario.tumor('preserved'))
    with pytest.raises(ValueError):
        marking_plane_normal(scenario.tumor('preserved'))


def test_marking_plane_normal():
    """Return the unit circle normal, or the best-fit normal of explicit points towards +z."""
    tilted = make_scenario([circle_tumor(5, normal=(0.0, 3.0, 4.0))]).tumors[0]
    # a unit vector through np.linalg.norm: 16 ulps of 1 (as in the circle basis test)
    np.testing.assert_allclose(marking_plane_normal(tilted), [0.0, 0.6, 0.8],
                               atol=16 * np.finfo(float).eps)
    # explicit points in the plane z = 0.03 + 0.5 x, listed clockwise seen from +z
    points = [[x, y, 0.03 + 0.5 * x] for x, y in
              [(0.004, 0.0), (0.0, -0.004), (-0.004, 0.0), (0.0, 0.004)]]
    explicit = make_scenario([{'name': 't', 'center': [0.0, 0.0, 0.03], 'margin': 0.003,
                               'remove': True, 'marking': {'points': points}}]).tumors[0]
    expected = np.array([-0.5, 0.0, 1.0]) / math.hypot(0.5, 1.0)
    np.testing.assert_allclose(marking_plane_normal(explicit), expected, atol=1e-12)


# ---------------------------------------------------------------- classification


def test_scenario3_has_three_unsafe_marking_points():
    """Classify scenario3: one point inside 'preserved', two inside 'target'."""
    points = marking_points(load_scenario('scenario3'))
    assert len(points) == 8 + 3
    unsafe = [point for point in points if point.unsafe]
    assert len(unsafe) == 3
    assert [point.inside_tumors for point in unsafe] == [('preserved',), ('target',),
                                                         ('target',)]
    assert all(point.inserted for point in unsafe)
    assert all(point.tumor == 'target' for point in points)
    safe = [point for point in points if not point.unsafe]
    assert all(point.inside_tumors == () and not point.inserted for point in safe)
    planner = CutPlanner(load_scenario('scenario3'))
    assert planner.unsafe_marking_points == tuple(unsafe)


@pytest.mark.parametrize(('name', 'expected'), [
    ('scenario1', [('target',), ('target',)]),
    ('scenario2', [('preserved',)]),
    ('scenario4', [('preserved',), ('target',), ('target',)]),
])
def test_bundled_unsafe_marking_points(name, expected):
    """Classify the unsafe points of the other bundled scenarios."""
    points = marking_points(load_scenario(name))
    assert [point.inside_tumors for point in points if point.unsafe] == expected


def test_classification_checks_every_tumor_and_is_strict():
    """Name every tumor a point is inside; a point exactly on a margin is safe."""
    # two overlapping margins, both tumors removed; the first tumor's point 0 is on its margin
    # (clearance 0) and one inserted point lies inside both margins.
    scenario = make_scenario([
        circle_tumor(4, center=(0.0, 0.0, 0.03), margin=0.003, clearance=0.0, name='a',
                     unsafe=[(0, (0.002, 0.0, 0.03))]),
        circle_tumor(4, center=(0.004, 0.0, 0.03), margin=0.003, name='b'),
    ], start=(0.0, 0.0, 0.04))
    points = marking_points(scenario)
    assert [point.tumor for point in points] == ['a'] * 5 + ['b'] * 4
    by_position = {point.position: point for point in points}
    inside_both = by_position[(0.002, 0.0, 0.03)]
    assert inside_both.unsafe
    assert inside_both.inside_tumors == ('a', 'b')
    assert inside_both.inserted
    for point in points:
        expected = tuple(
            tumor.name for tumor in scenario.tumors
            if math.dist(point.position, tumor.center) < tumor.margin
        )
        assert point.inside_tumors == expected
        assert point.unsafe == bool(expected)


# ---------------------------------------------------------------- reference path


def two_removed_tumors():
    return make_scenario([
        circle_tumor(5, center=(0.0, 0.0, 0.03), name='first'),
        {'name': 'kept', 'center': [0.0, 0.01, 0.03], 'margin': 0.002},
        circle_tumor(3, center=(0.0, -0.012, 0.03), normal=(1.0, 0.0, 0.0), name='second',
                     unsafe=[(2, (0.0, -0.012, 0.0315))]),
    ], start=(0.01, 0.0, 0.03))


def test_reference_waypoints_visit_removed_tumors_in_order():
    """Build start, each removed tumor's points and back to its first, in file order."""
    scenario = two_removed_tumors()
    first, _ = tumor_marking_positions(scenario.tumor('first'))
    second, _ = tumor_marking_positions(scenario.tumor('second'))
    expected = [scenario.start, *first, first[0], *second, second[0]]
    np.testing.assert_array_equal(reference_waypoints(scenario), np.asarray(expected))
    assert len(expected) == 1 + 6 + 5


def path_checks(path, waypoints, speed):
    lengths = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    total_time = float(np.sum(lengths)) / speed
    assert path.total_time == pytest.approx(total_time, rel=1e-12)
    position, _ = path.sample(0.0)
    np.testing.assert_array_equal(position, waypoints[0])
    joints = np.concatenate([[0.0], np.cumsum(lengths) / speed])
    # each waypoint is reached at its arrival time, and the path is continuous there
    for index, joint_time in enumerate(joints):
        assert path.time_at_waypoint(index) == pytest.approx(joint_time, rel=1e-12, abs=1e-15)
        for time in (joint_time - 1e-9, joint_time, joint_time + 1e-9):
            if 0.0 <= time:
                position, _ = path.sample(time)
                np.testing.assert_allclose(position, waypoints[index], atol=speed * 2e-9)
    # speed along the path is `speed`, and the returned velocity is the derivative
    rng = np.random.default_rng(3)
    for time in rng.uniform(0.0, total_time, 200):
        if np.min(np.abs(joints - time)) < 2 * FD_STEP:
            continue
        before, _ = path.sample(time - FD_STEP)
        after, _ = path.sample(time + FD_STEP)
        derivative = (after - before) / (2 * FD_STEP)
        _, velocity = path.sample(time)
        assert np.linalg.norm(derivative) == pytest.approx(speed, rel=1e-6)
        np.testing.assert_allclose(velocity, derivative, atol=FD_TOL)
        assert np.linalg.norm(velocity) == pytest.approx(speed, rel=1e-12)
    # past the end: the last point, at rest
    for time in (path.total_time, path.total_time + 1e-6, path.total_time + 100.0):
        position, velocity = path.sample(time)
        np.testing.assert_array_equal(position, waypoints[-1])
        np.testing.assert_array_equal(velocity, np.zeros(3))


@pytest.mark.parametrize('name', ['scenario1', 'scenario3', 'two_removed'])
def test_reference_path_sampling(name):
    """Start at `start`, move at `speed`, stay continuous, and hold the end at rest."""
    scenario = two_removed_tumors() if name == 'two_removed' else load_scenario(name)
    planner = CutPlanner(scenario)
    waypoints = reference_waypoints(scenario)
    np.testing.assert_array_equal(planner.path.waypoints, waypoints)
    assert planner.path.speed == scenario.speed
    np.testing.assert_array_equal(planner.path.sample(0.0)[0], np.asarray(scenario.start))
    path_checks(planner.path, waypoints, scenario.speed)


def test_reference_path_merges_repeated_points():
    """Merge repeated consecutive points without changing the timing."""
    waypoints = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.003, 0.0, 0.0],
                          [0.003, 0.0, 0.0], [0.003, 0.004, 0.0]])
    path = ReferencePath(waypoints, 0.001)
    assert path.total_time == pytest.approx(7.0)
    path_checks(path, waypoints, 0.001)
    position, velocity = path.sample(4.0)
    np.testing.assert_allclose(position, [0.003, 0.001, 0.0], atol=1e-15)
    np.testing.assert_allclose(velocity, [0.0, 0.001, 0.0], atol=1e-18)


def test_reference_path_of_one_point_holds_it():
    """Hold a single-point path at rest."""
    path = ReferencePath(np.array([[0.001, 0.002, 0.003]]), 0.002)
    assert path.total_time == 0.0
    for time in (0.0, 1.0):
        position, velocity = path.sample(time)
        np.testing.assert_array_equal(position, [0.001, 0.002, 0.003])
        np.testing.assert_array_equal(velocity, np.zeros(3))


@pytest.mark.parametrize('speed', [0.0, -0.001, math.nan, math.inf])
def test_reference_path_rejects_bad_speed(speed):
    """Reject a speed that is not finite and positive."""
    with pytest.raises(ValueError):
        ReferencePath(np.zeros((2, 3)), speed)


@pytest.mark.parametrize('waypoints', [np.zeros((0, 3)), np.zeros((3, 2)), np.zeros(3)])
def test_reference_path_rejects_bad_waypoints(waypoints):
    """Reject waypoints that are not an (N >= 1, 3) array."""
    with pytest.raises(ValueError):
        ReferencePath(waypoints, 0.002)


def test_waypoint_arrays_are_read_only():
    """Expose the waypoints read-only."""
    path = CutPlanner(load_scenario('scenario1')).path
    with pytest.raises(ValueError):
        path.waypoints[0, 0] = 1.0


# ---------------------------------------------------------------- loop windows and duration


def test_loop_windows_span_each_loop():
    """Open each window on arrival at the first marking point and close it on return."""
    scenario = two_removed_tumors()
    path = ReferencePath(reference_waypoints(scenario), scenario.speed)
    windows = loop_windows(scenario, path)
    assert [window.tumor for window in windows] == ['first', 'second']
    speed = scenario.speed
    first, _ = tumor_marking_positions(scenario.tumor('first'))
    second, _ = tumor_marking_positions(scenario.tumor('second'))

    def loop_time(points):
        closed = [*points, points[0]]
        return sum(math.dist(a, b) for a, b in zip(closed, closed[1:], strict=False)) / speed

    start_first = math.dist(scenario.start, first[0]) / speed
    assert windows[0].start_time == pytest.approx(start_first, rel=1e-12)
    assert windows[0].end_time == pytest.approx(start_first + loop_time(first), rel=1e-12)
    start_second = windows[0].end_time + math.dist(first[0], second[0]) / speed
    assert windows[1].start_time == pytest.approx(start_second, rel=1e-12)
    assert windows[1].end_time == pytest.approx(start_second + loop_time(second), rel=1e-12)
    assert windows[1].end_time == pytest.approx(path.total_time, rel=1e-12)
    for window, points in zip(windows, (first, second), strict=True):
        for time in (window.start_time, window.end_time):
            np.testing.assert_allclose(path.sample(time)[0], points[0], atol=1e-12)


def test_loop_window_of_scenario3():
    """Open scenario3's window when the reference reaches marking point 0."""
    scenario = load_scenario('scenario3')
    planner = CutPlanner(scenario)
    (window,) = planner.loop_windows
    first = planner.marking_points[0].position
    assert window.tumor == 'target'
    assert window.start_time == pytest.approx(math.dist(scenario.start, first) / 0.002)
    assert window.end_time == pytest.approx(planner.path.total_time)


def test_run_duration_defaults_to_path_time_plus_tail():
    """Use the scenario's duration, or the path time plus 2 s."""
    scenario = load_scenario('scenario3')
    planner = CutPlanner(scenario)
    assert PATH_TAIL_S == 2.0
    assert run_duration(scenario, planner.path) == pytest.approx(planner.path.total_time + 2.0)
    assert planner.duration == pytest.approx(planner.path.total_time + 2.0)
    fixed = scenario.with_overrides(duration=5.5)
    assert run_duration(fixed, planner.path) == 5.5
    assert CutPlanner(fixed).duration == 5.5


# ---------------------------------------------------------------- desired velocity


@pytest.mark.parametrize('kp', [0.0, 2.0, 7.5])
def test_desired_velocity_is_feedforward_plus_feedback(kp):
    """Return xd = p_ref' + kp (p_ref - x) exactly."""
    scenario = load_scenario('scenario3')
    planner = CutPlanner(scenario, kp=kp)
    assert planner.kp == kp
    assert planner.scenario is scenario
    rng = np.random.default_rng(11)
    times = [0.0, *rng.uniform(0.0, planner.path.total_time, 20), planner.path.total_time + 1.0]
    for time in times:
        position = np.asarray(scenario.start) + rng.uniform(-0.002, 0.002, 3)
        reference, reference_velocity, desired = planner.desired_velocity(time, position)
        expected_reference, expected_velocity = planner.path.sample(time)
        np.testing.assert_array_equal(reference, expected_reference)
        np.testing.assert_array_equal(reference_velocity, expected_velocity)
        np.testing.assert_array_equal(
            desired, expected_velocity + kp * (expected_reference - position)
        )


def test_desired_velocity_on_the_reference_is_the_feedforward():
    """Return xd = p_ref' when the tip is on the reference."""
    planner = CutPlanner(load_scenario('scenario1'), kp=3.0)
    reference, reference_velocity = planner.path.sample(4.2)
    _, _, desired = planner.desired_velocity(4.2, reference.copy())
    np.testing.assert_array_equal(desired, reference_velocity)


@pytest.mark.parametrize('kp', [-1.0, math.nan, math.inf])
def test_planner_rejects_bad_kp(kp):
    """Reject a kp that is not finite and >= 0."""
    with pytest.raises(ValueError):
        CutPlanner(load_scenario('scenario1'), kp=kp)

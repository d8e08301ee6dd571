"""Tests of esd_ros.core.safe_set: barrier values, gradients and the depth latch."""

import math
from types import SimpleNamespace

from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
import pytest

from esd_ros.contract.errors import EsdError
from esd_ros.core.barriers import (
    BarrierKind,
    DepthShellBarrier,
    InvalidBarrierError,
    LatchRule,
    Sphere,
    SphereBarrier,
    TumorMarginBarrier,
)
from esd_ros.core.safe_set import ConstraintActivation, SafeSet, activation_mask_over_time

FD_STEP = 1e-7  # m, central-difference step (rounding error ~1e-16 / 1e-7 ~ 1e-9)
FD_TOLERANCE = 1e-6  # agreement of finite-difference and analytic gradients
EXAMPLES = 200

coordinate = st.floats(-0.05, 0.05, allow_nan=False, allow_infinity=False)
point = st.tuples(coordinate, coordinate, coordinate)
radius = st.floats(1e-4, 0.03, allow_nan=False, allow_infinity=False)
ORIGIN = (0.0, 0.0, 0.0)


def tumor(name, center, margin):
    return SimpleNamespace(name=name, center=center, margin=margin)


def two_tumor_scenario(depth=None):
    return SimpleNamespace(
        tumors=(tumor('a', (0.0, 0.0, 0.0), 0.01), tumor('b', (0.05, 0.0, 0.0), 0.005)),
        depth=depth,
    )


def random_safe_set(rng, count):
    barriers = []
    for index in range(count):
        # The draws in this order (kind, centre, radius): the examples stay the same.
        margin = rng.random() < 0.6
        barrier_class = TumorMarginBarrier if margin else DepthShellBarrier
        barriers.append(
            barrier_class(
                label=f'{"tumor" if margin else "depth"}/t{index}',
                center=tuple(rng.uniform(-0.03, 0.03, 3)),
                radius=float(rng.uniform(0.002, 0.03)),
            )
        )
    return SafeSet(barriers)


# --- values and gradients ------------------------------------------------------------------


def test_values_and_gradients_by_hand():
    safe_set = SafeSet(
        [
            TumorMarginBarrier('tumor/a', (0.0, 0.0, 0.0), 0.01),
            DepthShellBarrier('depth/a', (0.0, 0.0, 0.0), 0.06),
            TumorMarginBarrier('tumor/b', (0.03, 0.04, 0.01), 0.002),
        ]
    )
    values, gradients = safe_set.evaluate([0.03, 0.04, 0.0])  # 0.05 m from a, 0.01 m from b
    np.testing.assert_allclose(values, [0.04, 0.01, 0.008], rtol=0, atol=1e-15)
    # unit gradients (x - P) / |x - P| through np.linalg.norm (BLAS): 16 ulps of 1
    np.testing.assert_allclose(
        gradients, [[0.6, 0.8, 0.0], [-0.6, -0.8, 0.0], [0.0, 0.0, -1.0]], rtol=0,
        atol=16 * np.finfo(float).eps,
    )
    assert values.shape == (3,) and gradients.shape == (3, 3)
    assert values.dtype == np.float64 and gradients.dtype == np.float64


def test_inside_and_outside_signs():
    safe_set = SafeSet(
        [
            TumorMarginBarrier('tumor/a', (0.0, 0.0, 0.0), 0.01),
            DepthShellBarrier('depth/a', (0.0, 0.0, 0.0), 0.02),
        ]
    )
    inside_margin = safe_set.values([0.005, 0.0, 0.0])
    between = safe_set.values([0.015, 0.0, 0.0])
    outside_shell = safe_set.values([0.0, 0.0, -0.03])
    assert inside_margin[0] < 0 < inside_margin[1]
    assert between[0] > 0 and between[1] > 0
    assert outside_shell[0] > 0 > outside_shell[1]


def test_gradient_is_zero_at_the_centre():
    safe_set = SafeSet(
        [
            TumorMarginBarrier('tumor/a', (0.01, 0.02, 0.03), 0.01),
            DepthShellBarrier('depth/a', (0.01, 0.02, 0.03), 0.02),
            TumorMarginBarrier('tumor/b', (0.0, 0.0, 0.0), 0.001),
        ]
    )
    values, gradients = safe_set.evaluate((0.01, 0.02, 0.03))
    assert values[0] == -0.01 and values[1] == 0.02
    assert np.array_equal(gradients[0], np.zeros(3))
    assert np.array_equal(gradients[1], np.zeros(3))
    assert np.all(np.isfinite(gradients))
    # the norm of a normalised vector, both through BLAS nrm2: 16 ulps of 1
    np.testing.assert_allclose(np.linalg.norm(gradients[2]), 1.0, rtol=16 * np.finfo(float).eps)


@settings(max_examples=EXAMPLES, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(1, 6))
def test_gradients_match_finite_differences(seed, count):
    rng = np.random.default_rng(seed)
    safe_set = random_safe_set(rng, count)
    position = rng.uniform(-0.05, 0.05, 3)
    centers = np.array([barrier.shape.center for barrier in safe_set.barriers])
    # Keep well away from the centres, where the gradient is not differentiable.
    if np.min(np.linalg.norm(position - centers, axis=1)) < 1e-3:
        return
    _, gradients = safe_set.evaluate(position)
    numeric = np.empty_like(gradients)
    for axis in range(3):
        step = np.zeros(3)
        step[axis] = FD_STEP
        numeric[:, axis] = (
            safe_set.values(position + step) - safe_set.values(position - step)
        ) / (2 * FD_STEP)
    np.testing.assert_allclose(gradients, numeric, rtol=0, atol=FD_TOLERANCE)
    np.testing.assert_allclose(np.linalg.norm(gradients, axis=1), 1.0, rtol=1e-14)


@settings(max_examples=EXAMPLES, deadline=None)
@given(center=point, margin=radius, position=point)
def test_value_is_signed_distance_to_the_sphere(center, margin, position):
    safe_set = SafeSet(
        [
            TumorMarginBarrier('tumor/a', center, margin),
            DepthShellBarrier('depth/a', center, margin),
        ]
    )
    distance = math.dist(position, center)
    values = safe_set.values(position)
    assert values[0] == pytest.approx(distance - margin, abs=1e-15)
    assert values[1] == pytest.approx(margin - distance, abs=1e-15)


@settings(max_examples=EXAMPLES, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(0, 6), samples=st.integers(0, 40))
def test_vectorised_values_equal_per_sample_values(seed, count, samples):
    rng = np.random.default_rng(seed)
    safe_set = random_safe_set(rng, count)
    positions = rng.uniform(-0.05, 0.05, (samples, 3))
    batch = safe_set.values(positions)
    assert batch.shape == (samples, count)
    for index in range(samples):
        values, _ = safe_set.evaluate(positions[index])
        assert np.array_equal(batch[index], values)  # bitwise: the same arithmetic
        assert np.array_equal(safe_set.values(positions[index]), values)


def old_evaluate(barriers, position):
    """Evaluate with the sphere arithmetic SafeSet had before the barrier protocol."""
    x, y, z = (float(c) for c in position)
    values, components = [], []
    for barrier in barriers:
        (cx, cy, cz), radius = barrier.shape.center, barrier.shape.radius
        sign = 1.0 if barrier.kind is BarrierKind.KEEP_OUT else -1.0
        dx, dy, dz = x - cx, y - cy, z - cz
        distance = math.sqrt(dx * dx + dy * dy + dz * dz)
        values.append(sign * (distance - radius))
        if distance != 0.0:
            components += (dx / distance * sign, dy / distance * sign, dz / distance * sign)
        else:
            components += (0.0, 0.0, 0.0)
    return np.array(values), np.array(components).reshape(len(values), 3)


@settings(max_examples=EXAMPLES, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(0, 6))
def test_evaluate_is_the_old_arithmetic_bitwise(seed, count):
    rng = np.random.default_rng(seed)
    safe_set = random_safe_set(rng, count)
    positions = rng.uniform(-0.05, 0.05, (20, 3))
    if count:
        positions[0] = safe_set.barriers[0].shape.center  # exactly at a centre: zero rows, +0.0
    for position in positions:
        for given_as in (position, position.tolist(), tuple(position.astype(np.float32))):
            expected = old_evaluate(safe_set.barriers, np.asarray(given_as, dtype=np.float64))
            values, gradients = safe_set.evaluate(given_as)
            assert values.tobytes() == expected[0].tobytes()
            assert gradients.tobytes() == expected[1].tobytes()
            assert gradients.shape == (count, 3) and gradients.flags.c_contiguous


def test_a_keep_in_sphere_always_enforced_is_not_latched():
    """The latch comes from the barrier's rule, not from keep in / keep out."""
    workspace = SphereBarrier('workspace', (0.0, 0.0, 0.0), 0.05, BarrierKind.KEEP_IN,
                              LatchRule.ALWAYS)
    safe_set = SafeSet([workspace])
    outside = safe_set.values([0.1, 0.0, 0.0])
    assert outside[0] < 0
    assert ConstraintActivation(safe_set).update(outside).tolist() == [True]
    assert activation_mask_over_time(safe_set, outside[np.newaxis]).tolist() == [[True]]


def test_non_finite_position_propagates_instead_of_raising():
    safe_set = SafeSet.from_scenario(two_tumor_scenario())
    values, gradients = safe_set.evaluate([math.nan, 0.0, 0.0])
    assert np.all(np.isnan(values)) and np.all(np.isnan(gradients))


# --- construction ---------------------------------------------------------------------------


def test_from_scenario_order_and_labels():
    depth = SimpleNamespace(tumor='b', radius=0.02)
    safe_set = SafeSet.from_scenario(two_tumor_scenario(depth))
    assert safe_set.labels == ('tumor/a', 'tumor/b', 'depth/b')
    assert safe_set.size == 3
    kinds = [(barrier.kind, barrier.latch) for barrier in safe_set.barriers]
    assert kinds == [(BarrierKind.KEEP_OUT, LatchRule.ALWAYS)] * 2 + [
        (BarrierKind.KEEP_IN, LatchRule.FROM_FIRST_INSIDE)]
    assert safe_set.barriers[2].shape == Sphere((0.05, 0.0, 0.0), 0.02)
    assert safe_set.barriers[1].shape.radius == 0.005
    assert list(safe_set.latched) == [False, False, True]


def test_from_scenario_without_depth():
    safe_set = SafeSet.from_scenario(two_tumor_scenario())
    assert safe_set.labels == ('tumor/a', 'tumor/b')
    assert isinstance(safe_set.barriers, tuple)


def test_from_scenario_rejects_unknown_depth_tumor():
    with pytest.raises(ValueError, match='unknown tumor'):
        SafeSet.from_scenario(two_tumor_scenario(SimpleNamespace(tumor='zz', radius=0.02)))


def test_from_scenario_rejects_duplicate_tumor_names():
    scenario = SimpleNamespace(
        tumors=(tumor('a', (0.0, 0.0, 0.0), 0.01), tumor('a', (0.1, 0.0, 0.0), 0.01)),
        depth=None,
    )
    with pytest.raises(ValueError, match='duplicate'):
        SafeSet.from_scenario(scenario)


def test_empty_safe_set():
    safe_set = SafeSet([])
    values, gradients = safe_set.evaluate([0.0, 0.0, 0.0])
    assert values.shape == (0,) and gradients.shape == (0, 3)
    assert safe_set.values(np.zeros((5, 3))).shape == (5, 0)
    assert ConstraintActivation(safe_set).update(values).shape == (0,)


def margin_safe_set(*arguments):
    """:return: A function building a safe set of one tumor margin from these arguments."""
    return lambda: SafeSet([TumorMarginBarrier(*arguments)])


@pytest.mark.parametrize(
    'build, error, match',
    [
        (margin_safe_set('t', ORIGIN, 0.0), ValueError, "barrier 't': radius"),
        (margin_safe_set('t', ORIGIN, -0.01), ValueError, "barrier 't': radius"),
        (margin_safe_set('t', ORIGIN, math.nan), ValueError, "barrier 't': radius"),
        (margin_safe_set('t', ORIGIN, math.inf), ValueError, "barrier 't': radius"),
        (margin_safe_set('t', ORIGIN, '0.01'), TypeError, "barrier 't': radius"),
        (margin_safe_set('t', ORIGIN, True), TypeError, "barrier 't': radius"),
        (margin_safe_set('t', (0.0, math.nan, 0.0), 0.01), ValueError, "barrier 't': centre"),
        (margin_safe_set('t', (0.0, math.inf, 0.0), 0.01), ValueError, "barrier 't': centre"),
        (margin_safe_set('t', (0.0, 0.0), 0.01), ValueError, "barrier 't': centre"),
        (margin_safe_set('t', (0.0, 0.0, 0.0, 0.0), 0.01), ValueError, "barrier 't': centre"),
        (margin_safe_set('t', None, 0.01), ValueError, "barrier 't': centre"),
        (margin_safe_set('', ORIGIN, 0.01), ValueError, 'barrier label'),
        (lambda: SafeSet([SphereBarrier('t', ORIGIN, 0.01, 'tumor', LatchRule.ALWAYS)]),
         TypeError, "barrier 't': kind"),
        (lambda: SafeSet(['tumor/a']), TypeError, 'barrier 0: expected a Barrier'),
    ],
)
def test_invalid_barriers_are_rejected(build, error, match):
    with pytest.raises(error, match=match) as raised:
        build()
    assert isinstance(raised.value, EsdError)


def test_duplicate_labels_are_rejected():
    margin = TumorMarginBarrier('tumor/a', ORIGIN, 0.01)
    with pytest.raises(InvalidBarrierError, match="barrier 1: duplicate label 'tumor/a'"):
        SafeSet([margin, margin])
    with pytest.raises(InvalidBarrierError, match='duplicate'):
        SafeSet([margin, DepthShellBarrier('tumor/a', ORIGIN, 0.02)])


def test_wrong_position_shapes_are_rejected():
    safe_set = SafeSet.from_scenario(two_tumor_scenario())
    with pytest.raises(ValueError):
        safe_set.evaluate([0.0, 0.0])
    with pytest.raises(ValueError):
        safe_set.evaluate(np.zeros((2, 3)))
    with pytest.raises(ValueError):
        safe_set.values(np.zeros((4, 2)))
    with pytest.raises(ValueError):
        safe_set.values(np.zeros((2, 3, 1)))


# --- activation -----------------------------------------------------------------------------


def depth_scenario():
    # Tumor 'a' at the origin (margin 1 cm) with a 3 cm depth shell; tumor 'b' further away.
    return SafeSet.from_scenario(
        two_tumor_scenario(SimpleNamespace(tumor='a', radius=0.03))
    )


def test_depth_latch():
    safe_set = depth_scenario()
    activation = ConstraintActivation(safe_set)
    assert list(activation.active) == [True, True, False]
    trajectory = [0.06, 0.04, 0.031, 0.03, 0.02, 0.035, 0.08]  # x coordinate of the tip, m
    expected_depth = [False, False, False, True, True, True, True]
    for x, expected in zip(trajectory, expected_depth, strict=True):
        mask = activation.update(safe_set.values([x, 0.0, 0.0]))
        assert list(mask) == [True, True, expected], x
        assert np.array_equal(mask, activation.active)
    activation.reset()
    assert list(activation.active) == [True, True, False]
    assert list(activation.update(safe_set.values([0.05, 0.0, 0.0]))) == [True, True, False]


def test_depth_latch_from_the_first_sample_inside():
    safe_set = depth_scenario()
    activation = ConstraintActivation(safe_set)
    assert list(activation.update(safe_set.values([0.02, 0.0, 0.0]))) == [True, True, True]


def test_nan_never_latches_and_active_is_a_copy():
    safe_set = depth_scenario()
    activation = ConstraintActivation(safe_set)
    assert not activation.update(np.full(3, math.nan))[2]
    mask = activation.active
    mask[:] = True
    assert not activation.active[2]


def test_update_rejects_wrong_shape():
    activation = ConstraintActivation(depth_scenario())
    with pytest.raises(ValueError):
        activation.update(np.zeros(2))
    with pytest.raises(ValueError):
        activation_mask_over_time(depth_scenario(), np.zeros((5, 2)))
    with pytest.raises(ValueError):
        activation_mask_over_time(depth_scenario(), np.zeros(3))


@settings(max_examples=EXAMPLES, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(0, 5), samples=st.integers(0, 60))
def test_activation_over_time_equals_sequential_updates(seed, count, samples):
    rng = np.random.default_rng(seed)
    safe_set = random_safe_set(rng, count)
    # A random walk, so that depth shells are entered and left at random times.
    positions = np.cumsum(rng.normal(scale=0.01, size=(samples, 3)), axis=0)
    values = safe_set.values(positions)
    activation = ConstraintActivation(safe_set)
    sequential = np.array(
        [activation.update(row) for row in values], dtype=bool
    ).reshape(samples, count)
    batch = activation_mask_over_time(safe_set, values)
    assert batch.dtype == np.bool_ and batch.shape == (samples, count)
    assert np.array_equal(batch, sequential)

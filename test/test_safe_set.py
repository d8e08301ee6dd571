"""Tests of esd_ros.core.safe_set: barrier values, gradients and the depth latch."""

import math
from types import SimpleNamespace

from hypothesis import given, settings
from hypothesis import strategies as st
import numpy as np
import pytest

from esd_ros.core.safe_set import (
    BarrierSpec,
    ConstraintActivation,
    ConstraintKind,
    SafeSet,
    activation_mask_over_time,
)

FD_STEP = 1e-7  # m, central-difference step (rounding error ~1e-16 / 1e-7 ~ 1e-9)
FD_TOLERANCE = 1e-6  # agreement of finite-difference and analytic gradients
EXAMPLES = 200

coordinate = st.floats(-0.05, 0.05, allow_nan=False, allow_infinity=False)
point = st.tuples(coordinate, coordinate, coordinate)
radius = st.floats(1e-4, 0.03, allow_nan=False, allow_infinity=False)


def tumor(name, center, margin):
    return SimpleNamespace(name=name, center=center, margin=margin)


def two_tumor_scenario(depth=None):
    return SimpleNamespace(
        tumors=(tumor('a', (0.0, 0.0, 0.0), 0.01), tumor('b', (0.05, 0.0, 0.0), 0.005)),
        depth=depth,
    )


def random_safe_set(rng, count):
    specs = []
    for index in range(count):
        kind = ConstraintKind.TUMOR if rng.random() < 0.6 else ConstraintKind.DEPTH
        specs.append(
            BarrierSpec(
                label=f'{kind.value}/t{index}',
                kind=kind,
                center=tuple(rng.uniform(-0.03, 0.03, 3)),
                radius=float(rng.uniform(0.002, 0.03)),
            )
        )
    return SafeSet(specs)


# --- values and gradients ------------------------------------------------------------------


def test_values_and_gradients_by_hand():
    safe_set = SafeSet(
        [
            BarrierSpec('tumor/a', ConstraintKind.TUMOR, (0.0, 0.0, 0.0), 0.01),
            BarrierSpec('depth/a', ConstraintKind.DEPTH, (0.0, 0.0, 0.0), 0.06),
            BarrierSpec('tumor/b', ConstraintKind.TUMOR, (0.03, 0.04, 0.01), 0.002),
        ]
    )
    values, gradients = safe_set.evaluate([0.03, 0.04, 0.0])  # 0.05 m from a, 0.01 m from b
    np.testing.assert_allclose(values, [0.04, 0.01, 0.008], rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        gradients, [[0.6, 0.8, 0.0], [-0.6, -0.8, 0.0], [0.0, 0.0, -1.0]], rtol=0, atol=1e-15
    )
    assert values.shape == (3,) and gradients.shape == (3, 3)
    assert values.dtype == np.float64 and gradients.dtype == np.float64


def test_inside_and_outside_signs():
    safe_set = SafeSet(
        [
            BarrierSpec('tumor/a', ConstraintKind.TUMOR, (0.0, 0.0, 0.0), 0.01),
            BarrierSpec('depth/a', ConstraintKind.DEPTH, (0.0, 0.0, 0.0), 0.02),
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
            BarrierSpec('tumor/a', ConstraintKind.TUMOR, (0.01, 0.02, 0.03), 0.01),
            BarrierSpec('depth/a', ConstraintKind.DEPTH, (0.01, 0.02, 0.03), 0.02),
            BarrierSpec('tumor/b', ConstraintKind.TUMOR, (0.0, 0.0, 0.0), 0.001),
        ]
    )
    values, gradients = safe_set.evaluate((0.01, 0.02, 0.03))
    assert values[0] == -0.01 and values[1] == 0.02
    assert np.array_equal(gradients[0], np.zeros(3))
    assert np.array_equal(gradients[1], np.zeros(3))
    assert np.all(np.isfinite(gradients))
    np.testing.assert_allclose(np.linalg.norm(gradients[2]), 1.0, rtol=1e-15)


@settings(max_examples=EXAMPLES, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), count=st.integers(1, 6))
def test_gradients_match_finite_differences(seed, count):
    rng = np.random.default_rng(seed)
    safe_set = random_safe_set(rng, count)
    position = rng.uniform(-0.05, 0.05, 3)
    centers = np.array([spec.center for spec in safe_set.specs])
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
            BarrierSpec('tumor/a', ConstraintKind.TUMOR, center, margin),
            BarrierSpec('depth/a', ConstraintKind.DEPTH, center, margin),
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
    kinds = [spec.kind for spec in safe_set.specs]
    assert kinds == [ConstraintKind.TUMOR, ConstraintKind.TUMOR, ConstraintKind.DEPTH]
    assert safe_set.specs[2].center == (0.05, 0.0, 0.0)
    assert safe_set.specs[2].radius == 0.02
    assert safe_set.specs[1].radius == 0.005
    assert list(safe_set.is_depth) == [False, False, True]


def test_from_scenario_without_depth():
    safe_set = SafeSet.from_scenario(two_tumor_scenario())
    assert safe_set.labels == ('tumor/a', 'tumor/b')
    assert isinstance(safe_set.specs, tuple)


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


@pytest.mark.parametrize(
    'spec, error',
    [
        (BarrierSpec('t', ConstraintKind.TUMOR, (0.0, 0.0, 0.0), 0.0), ValueError),
        (BarrierSpec('t', ConstraintKind.TUMOR, (0.0, 0.0, 0.0), -0.01), ValueError),
        (BarrierSpec('t', ConstraintKind.TUMOR, (0.0, 0.0, 0.0), math.nan), ValueError),
        (BarrierSpec('t', ConstraintKind.TUMOR, (0.0, 0.0, 0.0), math.inf), ValueError),
        (BarrierSpec('t', ConstraintKind.TUMOR, (0.0, 0.0, 0.0), '0.01'), TypeError),
        (BarrierSpec('t', ConstraintKind.TUMOR, (0.0, 0.0, 0.0), True), TypeError),
        (BarrierSpec('t', ConstraintKind.TUMOR, (0.0, math.nan, 0.0), 0.01), ValueError),
        (BarrierSpec('t', ConstraintKind.TUMOR, (0.0, math.inf, 0.0), 0.01), ValueError),
        (BarrierSpec('t', ConstraintKind.TUMOR, (0.0, 0.0), 0.01), ValueError),
        (BarrierSpec('t', ConstraintKind.TUMOR, (0.0, 0.0, 0.0, 0.0), 0.01), ValueError),
        (BarrierSpec('t', ConstraintKind.TUMOR, None, 0.01), ValueError),
        (BarrierSpec('', ConstraintKind.TUMOR, (0.0, 0.0, 0.0), 0.01), ValueError),
        (BarrierSpec('t', 'tumor', (0.0, 0.0, 0.0), 0.01), TypeError),
        ('tumor/a', TypeError),
    ],
)
def test_invalid_specs_are_rejected(spec, error):
    with pytest.raises(error):
        SafeSet([spec])


def test_duplicate_labels_are_rejected():
    spec = BarrierSpec('tumor/a', ConstraintKind.TUMOR, (0.0, 0.0, 0.0), 0.01)
    with pytest.raises(ValueError, match='duplicate'):
        SafeSet([spec, spec])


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

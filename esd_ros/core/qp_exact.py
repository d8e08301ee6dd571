"""
Exact solver of the safety filter's small QP: the velocity closest to a desired one.

Solves, in R^3::

    v* = argmin 1/2 ||v - v_d||^2   s.t.   g_i . v >= b_i   for the given rows i

with the dual active-set method of Goldfarb and Idnani (Math. Programming 27, 1983; the method
quadprog implements), written out in closed form for the identity Hessian and three variables:
projections onto at most two normals use cross products, three independent normals determine
the point. It starts at the unconstrained optimum ``v_d``, adds the most violated row, drops rows
whose multiplier would turn negative, and stops when no row is violated. A single violated row
costs one closed-form projection ``v = v_d + (b - g . v_d) / |g|^2 g`` plus one feasibility pass.

Everything runs on Python floats: for 3 variables and a handful of rows, numpy's per-call overhead
(~1 us per operation) would dominate, and nothing is allocated beyond a few small lists.

Every answer carries a certificate, recomputed from the data, not from the iterates: ``SOLVED``
means the returned point is the exact minimiser of the final active set (a closed-form KKT
solution), its multipliers are >= 0 and every row holds, each to a relative tolerance; for this
strictly convex problem that makes it the unique optimum. ``INFEASIBLE`` comes with a Farkas
combination of the rows (nonnegative weights whose normals cancel while their bounds sum to a
positive number). Anything else (nearly dependent rows, the iteration limit) is ``FAILED``, and
the caller should use a general solver (as the safety filter's ``exact`` backend in
:mod:`esd_ros.core.qp_backends` does, through its fallback chain). NaN never yields ``SOLVED``:
every certificate comparison fails on it.

Inputs must be finite: :func:`min_deviation_velocity` checks them; :func:`solve_validated` is the
hot path for callers that already did (the safety filter).

Nothing here depends on ROS.
"""

from __future__ import annotations

from collections.abc import Sequence
import enum
import math
from typing import Any, NamedTuple

import numpy as np

SPACE_DIM = 3
# A row counts as violated when g . v - b < -FEASIBILITY_TOLERANCE * max(floor, max|b| +
# max|g|_1 |v|_inf): well above the rounding of the dot product, far below any tolerance the
# filter cares about. It keeps the method from re-adding a row that is tight up to rounding (a
# duplicate of an active row, say); the floor (a typical speed) matters for tiny velocities.
FEASIBILITY_TOLERANCE = 1e-13
# A row whose normal makes an angle below ~1e-10 rad with the span of the active normals
# (sin^2 below this) counts as dependent on them: rounding of the projections is ~1e-16.
DEPENDENCE_TOLERANCE = 1e-20
# Acceptance of the final certificate, relative to the largest of the magnitude floor, the bounds
# and |g|_1 times the velocities involved (the same relative tolerance as the OSQP refinement).
CERTIFICATE_TOLERANCE = 1e-10
# Iteration limit: each iteration adds or drops one row; in exact arithmetic the method needs at
# most a few per row for 3 variables, so this only stops rounding-induced cycling.
BASE_ITERATIONS = 10
ITERATIONS_PER_ROW = 4

_INF = math.inf


class QpStatus(enum.IntEnum):
    """Outcome of the exact solver."""

    SOLVED = 0  # certified optimum
    INFEASIBLE = 1  # certified (Farkas) infeasibility
    FAILED = 2  # no certificate (numerically degenerate or iteration limit): use another solver


class ExactSolution(NamedTuple):
    """
    Result of :func:`solve_validated` / :func:`min_deviation_velocity`.

    :param status: What was certified.
    :param velocity: The optimum ``(vx, vy, vz)`` when ``SOLVED``, else ``None``.
    :param active_rows: ``SOLVED``: the rows (indices into the full row list) held with equality
        at the optimum, at most 3, linearly independent. ``INFEASIBLE``: the rows of the Farkas
        combination. ``FAILED``: empty.
    :param multipliers: One per ``active_rows``: the KKT multipliers (``SOLVED``, >= 0 up to the
        tolerance) or the Farkas weights (``INFEASIBLE``, >= 0).
    :param iterations: Add/drop steps taken.
    """

    status: QpStatus
    velocity: tuple[float, float, float] | None
    active_rows: tuple[int, ...]
    multipliers: tuple[float, ...]
    iterations: int


def min_deviation_velocity(
    desired: Any,
    bounds: Any,
    gradients: Any,
    rows: Sequence[int] | None = None,
    *,
    magnitude_floor: float = 0.0,
) -> ExactSolution:
    """
    Validate the inputs and solve ``min |v - v_d|^2  s.t.  g_i . v >= b_i``.

    :param desired: ``v_d`` (3,).
    :param bounds: ``b`` (m,).
    :param gradients: Row normals ``g`` (m, 3).
    :param rows: Indices of the rows to enforce (default: all), each in ``0..m-1``.
    :param magnitude_floor: Smallest magnitude the relative tolerances refer to (a typical speed;
        the filter passes its ``velocity_scale``), >= 0.
    :return: The certified solution, infeasibility, or failure.
    :raises ValueError: If a shape is wrong, a value is not finite, or a row index is out of range.
    """
    try:
        v_d = np.asarray(desired, dtype=np.float64)
        b = np.asarray(bounds, dtype=np.float64)
        g = np.asarray(gradients, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f'inputs must be arrays of numbers: {err}') from err
    m = b.shape[0] if b.ndim == 1 else -1
    if v_d.shape != (SPACE_DIM,) or b.ndim != 1 or g.shape != (m, SPACE_DIM):
        raise ValueError(
            f'expected desired (3,), bounds (m,), gradients (m, 3); got {v_d.shape}, '
            f'{b.shape}, {g.shape}'
        )
    for name, array in (('desired', v_d), ('bounds', b), ('gradients', g)):
        if not np.all(np.isfinite(array)):
            raise ValueError(f'{name} must be finite, got {array.tolist()!r}')
    if not (math.isfinite(magnitude_floor) and magnitude_floor >= 0.0):
        raise ValueError(f'magnitude_floor must be finite and >= 0, got {magnitude_floor!r}')
    row_list = None
    if rows is not None:
        row_list = [int(row) for row in rows]
        if any(not 0 <= row < m for row in row_list) or len(set(row_list)) != len(row_list):
            raise ValueError(f'rows must be distinct indices in 0..{m - 1}, got {row_list!r}')
    return solve_validated(
        v_d.tolist(), b.tolist(), g.tolist(), row_list, float(magnitude_floor)
    )


def solve_validated(
    desired: Sequence[float],
    bounds: Sequence[float],
    gradients: Sequence[Sequence[float]],
    rows: Sequence[int] | None,
    magnitude_floor: float,
    normal_size: float | None = None,
) -> ExactSolution:
    """
    Solve ``min |v - v_d|^2  s.t.  g_i . v >= b_i`` for inputs already known to be finite.

    :param desired: ``v_d`` as 3 Python floats.
    :param bounds: ``b`` as m Python floats.
    :param gradients: m rows of 3 Python floats (``ndarray.tolist()`` gives all of these).
    :param rows: Indices of the rows to enforce, or ``None`` for all.
    :param magnitude_floor: Smallest magnitude the relative tolerances refer to, >= 0.
    :param normal_size: An upper bound of ``max |g_ij|`` over the enforced rows, if the caller
        has one at hand (the filter's input check computes it); ``None``: computed here.
    :return: The certified solution, infeasibility, or failure.
    """
    if rows is None:
        rows = range(len(bounds))
        normals = gradients
        levels = bounds
    else:
        normals = [gradients[row] for row in rows]
        levels = [bounds[row] for row in rows]
    try:
        if normal_size is None:
            normal_size = max(max(map(max, normals), default=0.0),
                              -min(map(min, normals), default=0.0))
        return _solve(desired, normals, levels, rows, magnitude_floor, normal_size)
    except ZeroDivisionError:
        # Only reachable through rows the dependence test let in at the edge of its tolerance.
        return ExactSolution(QpStatus.FAILED, None, (), (), 0)


def _solve(
    desired: Sequence[float],
    normals: Sequence[Sequence[float]],
    levels: Sequence[float],
    rows: Sequence[int],
    floor: float,
    largest_component: float,
) -> ExactSolution:
    """
    Take the first step in closed form; run the general iterations only if another row is hit.

    :param desired: ``v_d`` (3 floats).
    :param normals: The enforced rows' normals (n rows of 3 floats).
    :param levels: The enforced rows' bounds (n floats).
    :param rows: The enforced rows' indices in the caller's numbering (n).
    :param floor: Magnitude floor of the tolerances.
    :param largest_component: Upper bound of ``max |g_ij|``.
    :return: The solution.
    """
    d0, d1, d2 = desired
    # The most violated row at v_d. Any violation counts: v_d itself is only returned if it
    # satisfies every row exactly.
    worst = 0.0
    first = -1
    k = 0
    for a0, a1, a2 in normals:
        residual = a0 * d0 + a1 * d1 + a2 * d2 - levels[k]
        if not residual >= worst:  # a NaN residual counts as violated
            worst = residual
            first = k
        k += 1
    if first < 0:
        return ExactSolution(QpStatus.SOLVED, (d0, d1, d2), (), (), 0)
    # Scales of the relative tolerances (|g|_1 <= 3 |g|_inf).
    level_size = max(map(abs, levels))
    normal_size = 3.0 * largest_component
    g0, g1, g2 = normals[first]
    along = g0 * g0 + g1 * g1 + g2 * g2
    if not along > 0.0:
        # A zero normal with a positive bound: no velocity satisfies it.
        return _infeasible(rows, [], (), levels, first, levels[first], 1, floor, level_size)
    # The projection onto that row's half-space, v_d + (b - g . v_d) / |g|^2 g: the optimum
    # whenever it satisfies every other row (at most one row active, the common case).
    step = -worst / along
    x0 = d0 + step * g0
    x1 = d1 + step * g1
    x2 = d2 + step * g2
    speed = max(abs(x0), abs(x1), abs(x2))
    worst = -FEASIBILITY_TOLERANCE * max(floor, level_size + normal_size * speed)
    following = -1
    k = 0
    for a0, a1, a2 in normals:
        residual = a0 * x0 + a1 * x1 + a2 * x2 - levels[k]
        if not residual >= worst and k != first:
            worst = residual
            following = k
        k += 1
    if following >= 0:
        return _active_set(d0, d1, d2, normals, levels, rows, floor, level_size, normal_size,
                           x0, x1, x2, first, step, following)
    if not (abs(x0) < _INF and abs(x1) < _INF and abs(x2) < _INF):  # NaN fails too
        return ExactSolution(QpStatus.FAILED, None, (), (), 1)
    # Certified: x is the closed-form optimum of the one row (the same operations as
    # _closed_form's), its multiplier is > 0, and the pass found every row satisfied.
    return ExactSolution(QpStatus.SOLVED, (x0, x1, x2), (rows[first],), (step,), 1)


def _active_set(
    d0: float,
    d1: float,
    d2: float,
    normals: Sequence[Sequence[float]],
    levels: Sequence[float],
    rows: Sequence[int],
    floor: float,
    level_size: float,
    normal_size: float,
    x0: float,
    x1: float,
    x2: float,
    first: int,
    first_dual: float,
    added: int,
) -> ExactSolution:
    """
    Run the dual active-set iterations from one active row and a violated one, then certify.

    :param d0: ``v_d`` x.
    :param d1: ``v_d`` y.
    :param d2: ``v_d`` z.
    :param normals: Enforced normals.
    :param levels: Enforced bounds.
    :param rows: Caller's indices of the enforced rows.
    :param floor: Magnitude floor.
    :param level_size: Largest ``|b|``.
    :param normal_size: Upper bound of ``|g|_1``.
    :param x0: Current point x (the projection onto row ``first``).
    :param x1: Current point y.
    :param x2: Current point z.
    :param first: The active row.
    :param first_dual: Its multiplier.
    :param added: The most violated row at the current point.
    :return: The solution.
    """
    active = [first]  # positions in `normals` held with equality, at most 3
    basis = [normals[first]]  # their normals
    duals = [first_dual]  # their multipliers
    iterations = 1
    limit = BASE_ITERATIONS + ITERATIONS_PER_ROW * len(levels)
    while True:
        g0, g1, g2 = normals[added]
        level = levels[added]
        dual = 0.0  # multiplier of the row being added
        # Step 2: move until the added row holds, dropping rows whose multiplier reaches zero.
        while True:
            iterations += 1
            if iterations > limit:
                return ExactSolution(QpStatus.FAILED, None, (), (), iterations)
            z0, z1, z2, coefficients = _split(basis, g0, g1, g2)
            # Dual (partial) step: the largest step keeping every active multiplier >= 0.
            partial = _INF
            dropped = -1
            j = 0
            for coefficient in coefficients:
                if coefficient > 0.0:
                    ratio = duals[j] / coefficient
                    if ratio < partial:
                        partial = ratio
                        dropped = j
                j += 1
            # Primal (full) step: the step making the added row hold with equality.
            full = _INF
            along = z0 * g0 + z1 * g1 + z2 * g2  # = |z|^2 in exact arithmetic
            if along > 0.0 and (
                z0 * z0 + z1 * z1 + z2 * z2 > DEPENDENCE_TOLERANCE * (g0 * g0 + g1 * g1 + g2 * g2)
            ):
                full = -(g0 * x0 + g1 * x1 + g2 * x2 - level) / along
                if full != full:  # NaN, only from non-finite inputs
                    return ExactSolution(QpStatus.FAILED, None, (), (), iterations)
            if full == _INF and dropped < 0:
                return _infeasible(rows, active, coefficients, levels, added, level, iterations,
                                   floor, level_size)
            step = partial if partial < full else full
            if full < _INF:
                x0 += step * z0
                x1 += step * z1
                x2 += step * z2
            j = 0
            for coefficient in coefficients:
                duals[j] -= step * coefficient
                j += 1
            dual += step
            if full <= partial:
                active.append(added)
                basis.append(normals[added])
                duals.append(dual)
                break
            del active[dropped], basis[dropped], duals[dropped]
        # The point and multipliers of the new active set, recomputed in closed form from the
        # data: the accumulated steps only carry rounding, and this is what gets certified.
        x0, x1, x2, duals = _closed_form(d0, d1, d2, basis, [levels[k] for k in active])
        # Step 1: the most violated row not yet active (none: optimal).
        speed = max(abs(x0), abs(x1), abs(x2))
        worst = -FEASIBILITY_TOLERANCE * max(floor, level_size + normal_size * speed)
        added = -1
        k = 0
        for a0, a1, a2 in normals:
            residual = a0 * x0 + a1 * x1 + a2 * x2 - levels[k]
            if not residual >= worst and k not in active:  # a NaN residual counts as violated
                worst = residual
                added = k
            k += 1
        if added < 0:
            break
    if not (abs(x0) < _INF and abs(x1) < _INF and abs(x2) < _INF):  # NaN fails too
        return ExactSolution(QpStatus.FAILED, None, (), (), iterations)
    # Certificate (the pass above found every other row satisfied, to a tolerance tighter than
    # this one): multipliers >= 0 and the active rows tight, from the closed form.
    tolerance = CERTIFICATE_TOLERANCE * max(floor, level_size, normal_size * speed)
    for k, lam in zip(active, duals, strict=True):
        a0, a1, a2 = normals[k]
        residual = a0 * x0 + a1 * x1 + a2 * x2 - levels[k]
        # lam |g|_1 is a velocity: compare it with the velocity tolerance.
        if not (lam * normal_size >= -tolerance and abs(residual) <= tolerance):
            return ExactSolution(QpStatus.FAILED, None, (), (), iterations)
    return ExactSolution(
        QpStatus.SOLVED, (x0, x1, x2), tuple([rows[k] for k in active]), tuple(duals), iterations
    )


def _split(
    basis: Sequence[Sequence[float]], g0: float, g1: float, g2: float
) -> tuple[float, float, float, tuple[float, ...]]:
    """
    Split ``g`` into ``z + sum_j r_j a_j``, ``z`` orthogonal to the (independent) normals ``a_j``.

    :param basis: The active normals, 0 to 3 of them, linearly independent.
    :param g0: ``g`` x component.
    :param g1: ``g`` y component.
    :param g2: ``g`` z component.
    :return: ``(z0, z1, z2, r)``.
    """
    size = len(basis)
    if size == 0:
        return g0, g1, g2, ()
    if size == 1:
        a0, a1, a2 = basis[0]
        r = (a0 * g0 + a1 * g1 + a2 * g2) / (a0 * a0 + a1 * a1 + a2 * a2)
        return g0 - r * a0, g1 - r * a1, g2 - r * a2, (r,)
    if size == 2:
        (a0, a1, a2), (b0, b1, b2) = basis
        c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0  # c = a x b
        cc = c0 * c0 + c1 * c1 + c2 * c2
        f = (c0 * g0 + c1 * g1 + c2 * g2) / cc
        # (g x b) . c = r_a |c|^2 and (a x g) . c = r_b |c|^2, since z is parallel to c.
        r_a = ((g1 * b2 - g2 * b1) * c0 + (g2 * b0 - g0 * b2) * c1 + (g0 * b1 - g1 * b0) * c2) / cc
        r_b = ((a1 * g2 - a2 * g1) * c0 + (a2 * g0 - a0 * g2) * c1 + (a0 * g1 - a1 * g0) * c2) / cc
        return f * c0, f * c1, f * c2, (r_a, r_b)
    # Three independent normals span R^3: z = 0 and g = sum r_j a_j (Cramer's rule).
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = basis
    bc0, bc1, bc2 = b1 * c2 - b2 * c1, b2 * c0 - b0 * c2, b0 * c1 - b1 * c0
    ca0, ca1, ca2 = c1 * a2 - c2 * a1, c2 * a0 - c0 * a2, c0 * a1 - c1 * a0
    ab0, ab1, ab2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    det = a0 * bc0 + a1 * bc1 + a2 * bc2
    return 0.0, 0.0, 0.0, (
        (g0 * bc0 + g1 * bc1 + g2 * bc2) / det,
        (g0 * ca0 + g1 * ca1 + g2 * ca2) / det,
        (g0 * ab0 + g1 * ab1 + g2 * ab2) / det,
    )


def _closed_form(
    d0: float,
    d1: float,
    d2: float,
    basis: Sequence[Sequence[float]],
    levels: Sequence[float],
) -> tuple[float, float, float, list[float]]:
    """
    Minimise ``|v - v_d|^2`` subject to ``a_j . v = b_j`` for 1 to 3 independent normals.

    :param d0: ``v_d`` x.
    :param d1: ``v_d`` y.
    :param d2: ``v_d`` z.
    :param basis: The normals ``a_j``.
    :param levels: Their bounds ``b_j``.
    :return: ``(v0, v1, v2, lam)`` with ``v = v_d + sum lam_j a_j``.
    :raises ZeroDivisionError: If the normals are (numerically exactly) dependent.
    """
    size = len(basis)
    if size == 1:
        a0, a1, a2 = basis[0]
        lam = (levels[0] - (a0 * d0 + a1 * d1 + a2 * d2)) / (a0 * a0 + a1 * a1 + a2 * a2)
        return d0 + lam * a0, d1 + lam * a1, d2 + lam * a2, [lam]
    if size == 2:
        (a0, a1, a2), (b0, b1, b2) = basis
        r_a = levels[0] - (a0 * d0 + a1 * d1 + a2 * d2)
        r_b = levels[1] - (b0 * d0 + b1 * d1 + b2 * d2)
        aa = a0 * a0 + a1 * a1 + a2 * a2
        bb = b0 * b0 + b1 * b1 + b2 * b2
        ab = a0 * b0 + a1 * b1 + a2 * b2
        c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
        cc = c0 * c0 + c1 * c1 + c2 * c2  # = aa bb - ab^2 (Lagrange), without the cancellation
        lam_a = (bb * r_a - ab * r_b) / cc
        lam_b = (aa * r_b - ab * r_a) / cc
        return (
            d0 + lam_a * a0 + lam_b * b0,
            d1 + lam_a * a1 + lam_b * b1,
            d2 + lam_a * a2 + lam_b * b2,
            [lam_a, lam_b],
        )
    # Three independent planes meet in one point (Cramer's rule with cross products).
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = basis
    bc0, bc1, bc2 = b1 * c2 - b2 * c1, b2 * c0 - b0 * c2, b0 * c1 - b1 * c0
    ca0, ca1, ca2 = c1 * a2 - c2 * a1, c2 * a0 - c0 * a2, c0 * a1 - c1 * a0
    ab0, ab1, ab2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    det = a0 * bc0 + a1 * bc1 + a2 * bc2
    la, lb, lc = levels
    x0 = (la * bc0 + lb * ca0 + lc * ab0) / det
    x1 = (la * bc1 + lb * ca1 + lc * ab1) / det
    x2 = (la * bc2 + lb * ca2 + lc * ab2) / det
    e0, e1, e2 = x0 - d0, x1 - d1, x2 - d2  # = sum lam_j a_j
    return x0, x1, x2, [
        (e0 * bc0 + e1 * bc1 + e2 * bc2) / det,
        (e0 * ca0 + e1 * ca1 + e2 * ca2) / det,
        (e0 * ab0 + e1 * ab1 + e2 * ab2) / det,
    ]


def _infeasible(
    rows: Sequence[int],
    active: list[int],
    coefficients: tuple[float, ...],
    levels: Sequence[float],
    added: int,
    level: float,
    iterations: int,
    floor: float,
    level_size: float,
) -> ExactSolution:
    """
    Certify infeasibility: ``g_p = sum r_j a_j`` with every ``r_j <= 0``.

    Then the weights ``y_p = 1``, ``y_j = -r_j`` are >= 0, ``sum y_i g_i = 0`` (to the dependence
    tolerance) and ``sum y_i b_i = b_p - sum r_j b_j``, which is > 0 because the current point
    holds every active row and violates row p. No velocity satisfies all of them (Farkas).

    :param rows: Caller's indices of the enforced rows.
    :param active: Positions of the active rows.
    :param coefficients: ``r_j``, one per active row, all <= 0.
    :param levels: Enforced bounds.
    :param added: Position of the violated row p.
    :param level: ``b_p``.
    :param iterations: Steps taken.
    :param floor: Magnitude floor.
    :param level_size: Largest ``|b|``.
    :return: ``INFEASIBLE`` with the Farkas rows and weights, or ``FAILED``.
    """
    gap = level
    for k, coefficient in zip(active, coefficients, strict=True):
        gap -= coefficient * levels[k]
    if not gap > CERTIFICATE_TOLERANCE * max(floor, level_size):
        return ExactSolution(QpStatus.FAILED, None, (), (), iterations)
    return ExactSolution(
        QpStatus.INFEASIBLE,
        None,
        (rows[added], *(rows[k] for k in active)),
        # An r_j > 0 arrives here only when its dual step overflowed (a subnormal r_j, ~1e-311
        # with a hypothesis-made subnormal normal): it is zero to every tolerance, weight 0.
        (1.0, *(max(0.0, -coefficient) for coefficient in coefficients)),
        iterations,
    )

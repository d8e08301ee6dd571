"""
CBF safety filter (paper eq. 23): the velocity closest to the desired one that keeps h >= 0.

Every control tick solves::

    v* = argmin ||v - v_d||^2   s.t.   grad h_i(x) . v >= b_i   for every active i
    b_i = -alpha h_i(x)  [ + ||grad h_i||^2 / epsilon ]  [ + ||grad h_i|| delta ]

The bracketed terms are off by default. ``issf_epsilon`` (epsilon, s/m) adds the input-to-state
safety term of Kolathaya & Ames (IEEE L-CSS 2019): with a velocity disturbance d the closed loop
keeps h >= -epsilon ||d||_inf^2 / (4 alpha); with ||grad h|| = 1 (every sphere barrier) the term is
a constant 1/epsilon m/s of extra clearance rate. ``disturbance_margin`` (delta, m/s) makes the
constraint robust to any velocity disturbance ||d|| <= delta: grad h . (v + d) >= -alpha h still.

The QP is solved by a chain of backends (:mod:`esd_ros.core.qp_backends`): the one named by
``solver`` (:class:`SolverKind`, or a plug-in's name), then its fallbacks
(:data:`~esd_ros.core.qp_backends.FALLBACKS`). Every answer goes through the same independent
constraint check; a backend with no answer, or whose answer fails the check, passes the problem
to the next one. By default:

- ``EXACT`` (default): :mod:`esd_ros.core.qp_exact`, a closed-form dual active-set method on
  Python floats, whose every answer carries a KKT certificate; when it has none (infeasible or
  numerically degenerate problems) or its answer fails the check, OSQP answers instead.
- ``OSQP``: OSQP, then the answer is refined to the exact solution of the active set OSQP found
  (a KKT point, hence the unique optimum). No fallback.
- ``QUADPROG``: the quadprog package (optional), its answer certified. No fallback.

Whatever goes wrong, the output is a finite velocity: either one that satisfies every active
constraint or zero (hold).

Nothing here depends on ROS.
"""

from __future__ import annotations

from dataclasses import dataclass
import enum
import math
import numbers
import time
from typing import Any

import numpy as np

from esd_ros.core.qp_backends import NoAnswer, SolverId, SolverKind, build_chain

SPACE_DIM = 3  # the velocity is a 3-D Cartesian vector
DEFAULT_VELOCITY_SCALE = 1e-3  # m/s: the controller works at mm/s
DEFAULT_CHECK_TOLERANCE = 1e-9  # m/s: slack allowed by the independent constraint check

# Inputs beyond this magnitude (SI units) are rejected like NaN: no real tip position, speed or
# gradient comes near it, and the bound keeps every product below float overflow.
MAX_INPUT_MAGNITUDE = 1e12

# The default of the filter, the safety_filter node and the pure-numpy sim (one place).
DEFAULT_SOLVER = SolverKind.EXACT


class FilterStatus(enum.IntEnum):
    """What the filter did with the desired velocity."""

    NOMINAL = 0  # desired velocity already satisfies every active constraint: returned unchanged
    ACTIVE = 1  # the QP modified it; solution checked
    HOLD_INFEASIBLE = 2  # QP infeasible (or solver failed): zero velocity
    HOLD_CHECK_FAILED = 3  # solver answer failed the independent constraint check: zero velocity
    INVALID_INPUT = 4  # NaN/inf or wrong shapes in the inputs: zero velocity


@dataclass(frozen=True)
class FilterResult:
    """
    Output of one :meth:`CbfSafetyFilter.filter` call.

    :param safe_velocity: The velocity to command (3,), m/s, always finite.
    :param status: What the filter did.
    :param constraint_slack: ``grad_i . v - b_i`` (m,), m/s (``grad_i . v + alpha h_i`` when
        the robust terms are off), for active rows (>= 0 up to the check tolerance when the
        status is ``NOMINAL`` or ``ACTIVE``), ``+inf`` for inactive rows, all NaN when the status
        is ``INVALID_INPUT``.
    :param solve_time_s: Wall time spent solving (and refining or cross-checking) the QP this
        call, s; 0.0 when the solver was not called.
    :param solver: The solver whose answer was returned (for a hold: the last one asked): its
        :class:`SolverKind`, or the name of a backend that is not built in; ``None`` when no
        solver was called (``NOMINAL``, ``INVALID_INPUT``).
    """

    safe_velocity: np.ndarray
    status: FilterStatus
    constraint_slack: np.ndarray
    solve_time_s: float
    solver: SolverId | None = None


_new_object = object.__new__


def _make_result(
    safe_velocity: np.ndarray,
    status: FilterStatus,
    constraint_slack: np.ndarray,
    solve_time_s: float,
    solver: SolverId | None,
) -> FilterResult:
    """
    Build a :class:`FilterResult` without the frozen dataclass ``__init__``.

    That ``__init__`` sets every field through ``object.__setattr__`` (~0.4 us, at 1 kHz);
    filling the instance dict directly gives the same object (FilterResult has no
    ``__post_init__``; a test checks the result equals the constructor's).

    :param safe_velocity: see :class:`FilterResult`, field by field.
    :param status: what the filter did.
    :param constraint_slack: the slacks.
    :param solve_time_s: solver wall time (s).
    :param solver: the answering solver, or ``None``.
    :return: the result.
    """
    result = _new_object(FilterResult)
    result.__dict__.update(
        safe_velocity=safe_velocity, status=status, constraint_slack=constraint_slack,
        solve_time_s=solve_time_s, solver=solver,
    )
    return result


class CbfSafetyFilter:
    """
    Minimum-deviation velocity filter for a fixed number of barrier constraints.

    The backends of the chain (the solver and its fallbacks) are created and set up once, here;
    OSQP's problem (also for the exact solver, whose fallback it is) is set up with the dense
    m x 3 pattern of the constraint matrix and only updated each call. The filter only talks to
    them through :class:`esd_ros.core.qp_backends.QpBackend`.
    """

    def __init__(
        self,
        num_constraints: int,
        *,
        alpha: float,
        velocity_scale: float = DEFAULT_VELOCITY_SCALE,
        check_tolerance: float = DEFAULT_CHECK_TOLERANCE,
        solver: SolverKind | str = DEFAULT_SOLVER,
        issf_epsilon: float | None = None,
        disturbance_margin: float = 0.0,
    ) -> None:
        """
        Set up the solver.

        :param num_constraints: Number of barrier rows ``m`` (>= 0), fixed for this filter.
        :param alpha: Class-K gain of ``-alpha h``, 1/s, finite and > 0.
        :param velocity_scale: Typical speed, m/s; the QP is solved in ``v / velocity_scale`` so
            that OSQP's and quadprog's tolerances are relative to it (and it floors the exact
            solver's).
        :param check_tolerance: Violation allowed by the final constraint check, m/s, >= 0.
        :param solver: The backend asked first: ``SolverKind.EXACT`` (default; OSQP when it has
            no certified answer), ``SolverKind.OSQP`` or ``SolverKind.QUADPROG``, their names, or
            the name of a backend registered in ``qp_backends.BACKENDS`` or as a plug-in. Its
            fallbacks are ``qp_backends.FALLBACKS[name]`` as it stands now.
        :param issf_epsilon: ISSf gain epsilon, s/m (= (m/s)^-1), > 0: adds
            ``||grad h||^2 / epsilon`` (m/s) to every bound. ``None`` or ``inf``: off.
        :param disturbance_margin: Bound delta of a velocity disturbance, m/s, finite and >= 0:
            adds ``||grad h|| delta`` to every bound. 0: off.
        :raises TypeError: If ``num_constraints`` is not an integer.
        :raises ValueError: If a parameter is out of range, or the solver (or a fallback) is
            unknown or the solver is not available here (e.g. quadprog not installed).
        """
        if not _is_integer(num_constraints):
            raise TypeError(f'num_constraints must be an integer, got {num_constraints!r}')
        if num_constraints < 0:
            raise ValueError(f'num_constraints must be >= 0, got {num_constraints!r}')
        if not _is_real(velocity_scale) or not math.isfinite(velocity_scale) or (
            velocity_scale <= 0
        ):
            raise ValueError(f'velocity_scale must be finite and > 0, got {velocity_scale!r}')
        if not _is_real(check_tolerance) or not math.isfinite(check_tolerance) or (
            check_tolerance < 0
        ):
            raise ValueError(f'check_tolerance must be finite and >= 0, got {check_tolerance!r}')
        if issf_epsilon is not None and (
            not _is_real(issf_epsilon) or not issf_epsilon > 0  # NaN fails too
        ):
            raise ValueError(f'issf_epsilon must be None or a number > 0, got {issf_epsilon!r}')
        if not _is_real(disturbance_margin) or not math.isfinite(disturbance_margin) or (
            disturbance_margin < 0
        ):
            raise ValueError(
                f'disturbance_margin must be finite and >= 0, got {disturbance_margin!r}'
            )
        self._m = int(num_constraints)
        self._alpha = 0.0
        self.alpha = alpha
        # Every backend of the chain, set up for m rows: (the id results carry, backend).
        self._chain = build_chain(solver, self._m, float(velocity_scale))
        self._solver_kind = self._chain[0][0]
        self._check_tolerance = float(check_tolerance)
        self._issf_epsilon = None if issf_epsilon is None else float(issf_epsilon)
        # 1/epsilon, m/s per unit ||grad h||^2; 0.0 (off) for None and inf.
        self._issf_gain = 0.0 if self._issf_epsilon is None else 1.0 / self._issf_epsilon
        self._disturbance_margin = float(disturbance_margin)
        self._robust = self._issf_gain > 0.0 or self._disturbance_margin > 0.0
        self._zero_velocity = np.zeros(SPACE_DIM)
        self._nan_slack = np.full(self._m, np.nan)

    @property
    def num_constraints(self) -> int:
        """:return: The number of constraint rows ``m``."""
        return self._m

    @property
    def solver(self) -> SolverId:
        """:return: The solver asked first (a :class:`SolverKind` for the built-in ones)."""
        return self._solver_kind

    @property
    def solver_chain(self) -> tuple[SolverId, ...]:
        """:return: Every solver in the order asked: the first, then its available fallbacks."""
        return tuple(solver for solver, _ in self._chain)

    @property
    def issf_epsilon(self) -> float | None:
        """:return: ISSf gain epsilon, s/m, or ``None`` (off)."""
        return self._issf_epsilon

    @property
    def disturbance_margin(self) -> float:
        """:return: Velocity-disturbance bound delta, m/s (0: off)."""
        return self._disturbance_margin

    @property
    def alpha(self) -> float:
        """:return: Class-K gain, 1/s."""
        return self._alpha

    @alpha.setter
    def alpha(self, value: float) -> None:
        """
        Set the class-K gain.

        :param value: New gain, 1/s, finite and > 0.
        :raises ValueError: If it is not a finite number > 0.
        """
        if not _is_real(value) or not math.isfinite(value) or value <= 0:
            raise ValueError(f'alpha must be a finite number > 0, got {value!r}')
        self._alpha = float(value)

    def filter(
        self,
        desired_velocity: Any,
        barrier_values: Any,
        barrier_gradients: Any,
        active: Any,
    ) -> FilterResult:
        """
        Return the safe velocity closest to the desired one.

        Bad inputs never raise: they give a zero velocity with status ``INVALID_INPUT``.

        :param desired_velocity: Nominal velocity (3,), m/s.
        :param barrier_values: ``h_i(x)`` (m,), m.
        :param barrier_gradients: ``grad h_i(x)`` (m, 3).
        :param active: Boolean mask (m,) of the constraints to enforce.
        :return: The filtered velocity, status, slacks and solver time.
        """
        inputs = self._validated(desired_velocity, barrier_values, barrier_gradients, active)
        if inputs is None:
            return FilterResult(
                safe_velocity=self._zero_velocity.copy(),
                status=FilterStatus.INVALID_INPUT,
                constraint_slack=self._nan_slack.copy(),
                solve_time_s=0.0,
            )
        desired, values, gradients, mask, rows, largest_gradient, arrays = inputs
        desired_array, value_array, gradient_array, mask_array = arrays
        # Row i requires grad_i . v >= bound_i.
        bound_array = (self._bounds(value_array, gradient_array) if self._robust
                       else -self._alpha * value_array)
        # The slacks (and the NOMINAL decision) in numpy, as the check below and every test
        # compute them: numpy's matmul rounds differently from a Python sum (fused multiply-
        # adds), so this keeps one definition of a slack bit for bit. Inactive rows get +inf
        # slack.
        slack = gradient_array @ desired_array
        slack -= bound_array
        if rows is not None:
            slack[~mask_array] = np.inf
        if all(value >= 0.0 for value in slack.tolist()):  # NaN fails: solved (then held)
            return _make_result(desired_array.copy(), FilterStatus.NOMINAL, slack, 0.0, None)
        bound = bound_array.tolist()

        # The chain: the first answer that passes the independent check is returned; no answer
        # or a failed check (e.g. a certified exact answer, not seen in testing) passes the
        # problem on. The hold's status says what the last backend asked did.
        start = time.perf_counter()
        answered_by = None
        status = FilterStatus.HOLD_INFEASIBLE
        for answered_by, backend in self._chain:
            velocity = backend.solve(desired, bound, gradients, mask, rows, largest_gradient)
            if isinstance(velocity, NoAnswer):
                status = FilterStatus.HOLD_INFEASIBLE
                continue
            checked = self._checked_slack(velocity, gradient_array, bound_array, mask_array, rows)
            if checked is not None:
                solve_time = time.perf_counter() - start
                return _make_result(velocity, FilterStatus.ACTIVE, checked, solve_time,
                                    answered_by)
            status = FilterStatus.HOLD_CHECK_FAILED
        solve_time = time.perf_counter() - start
        return self._hold(status, bound, mask, solve_time, answered_by)

    def _bounds(self, values: np.ndarray, gradients: np.ndarray) -> np.ndarray:
        """
        Compute the lower bound of ``grad_i . v`` for every row.

        :param values: ``h_i`` (m,), m.
        :param gradients: ``grad h_i`` (m, 3).
        :return: ``-alpha h_i [+ ||grad h_i||^2 / epsilon] [+ ||grad h_i|| delta]`` (m,), m/s;
            exactly ``-alpha h`` when both robust terms are off.
        """
        bound = -self._alpha * values
        if self._robust:
            norm_squared = np.einsum('ij,ij->i', gradients, gradients)
            if self._issf_gain > 0.0:
                bound += self._issf_gain * norm_squared
            if self._disturbance_margin > 0.0:
                bound += self._disturbance_margin * np.sqrt(norm_squared)
        return bound

    def _checked_slack(
        self,
        velocity: np.ndarray,
        gradients: np.ndarray,
        bound: np.ndarray,
        mask: np.ndarray,
        rows: list[int] | None,
    ) -> np.ndarray | None:
        """
        Check a solver's answer independently of the solver.

        :param velocity: The answer (3,), m/s.
        :param gradients: Constraint gradients (m, 3).
        :param bound: Lower bounds (m,), m/s.
        :param mask: Active rows (m,) of dtype bool.
        :param rows: None if every row is active (no masking needed).
        :return: The slack ``grad_i . v - bound_i`` (``+inf`` for inactive rows) if the velocity
            is finite and satisfies every active row to the check tolerance, else ``None``.
        """
        v0, v1, v2 = velocity.tolist()
        if not (math.isfinite(v0) and math.isfinite(v1) and math.isfinite(v2)):
            return None
        slack = gradients @ velocity
        slack -= bound
        if rows is not None:
            slack[~mask] = np.inf
        # Every element compared: min() of a list may skip a NaN, which fails >= here.
        floor = -self._check_tolerance
        if not all(value >= floor for value in slack.tolist()):
            return None
        return slack

    def _hold(
        self, status: FilterStatus, bound: list[float], mask: list[bool], solve_time: float,
        solver: SolverId | None,
    ) -> FilterResult:
        """
        Zero-velocity result.

        :param status: Why the filter holds.
        :param bound: Lower bounds (m floats), m/s; the slack of zero velocity is ``-bound``.
        :param mask: Active rows (m flags).
        :param solve_time: Time spent in the solver, s.
        :param solver: The last solver asked.
        :return: The hold result.
        """
        return FilterResult(
            safe_velocity=self._zero_velocity.copy(),
            status=status,
            constraint_slack=np.array(
                [-level if flag else math.inf for level, flag in zip(bound, mask, strict=True)],
                dtype=np.float64,
            ),
            solve_time_s=solve_time,
            solver=solver,
        )

    def _validated(
        self, desired_velocity: Any, barrier_values: Any, barrier_gradients: Any, active: Any
    ) -> tuple[list[float], list[float], list[list[float]], list[bool], list[int] | None, float,
               tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None:
        """
        Convert and check the inputs of :meth:`filter`.

        :param desired_velocity: Nominal velocity, expected (3,) finite.
        :param barrier_values: Barrier values, expected (m,) finite.
        :param barrier_gradients: Barrier gradients, expected (m, 3) finite.
        :param active: Active mask, expected (m,) of dtype bool.
        :return: If everything is valid (finite and at most :data:`MAX_INPUT_MAGNITUDE` in
            magnitude): the desired velocity, values, gradient rows and mask as Python floats
            and bools (the filter computes on those), ``None`` if every row is active or else the
            list of active rows, an upper bound of every ``|gradient component|``, and the
            (desired, values, gradients, mask) arrays (float64, mask as given); else ``None``.
        """
        m = self._m
        try:
            # Only read: every result array is computed anew.
            desired = np.asarray(desired_velocity, dtype=np.float64)
            values = np.asarray(barrier_values, dtype=np.float64)
            gradients = np.asarray(barrier_gradients, dtype=np.float64)
            mask = np.asarray(active)
        except (TypeError, ValueError, OverflowError):
            return None
        if (
            desired.shape != (SPACE_DIM,)
            or values.shape != (m,)
            or gradients.shape != (m, SPACE_DIM)
            or mask.shape != (m,)
            or (mask.dtype != np.bool_ and m > 0)  # [] is float64, and fine when m == 0
        ):
            return None
        # Checked on Python lists with C-level functions (every numpy reduction costs ~1 us).
        # The Euclidean norm of a list bounds each |element|, and is NaN or inf when one is not
        # finite (math.hypot neither overflows nor underflows): a norm within half the limit
        # accepts at once; otherwise the per-element test decides (only absurd or non-finite
        # inputs get there). There max/min may skip a NaN, depending on its position, but the
        # sum of numbers within the limit is NaN exactly when one of them is.
        components = gradients.ravel().tolist()
        desired_floats = desired.tolist()
        value_floats = values.tolist()
        head = desired_floats + value_floats
        largest_gradient = math.hypot(*components)  # >= every |gradient component|
        limit = MAX_INPUT_MAGNITUDE
        if not (largest_gradient <= 0.5 * limit and math.hypot(*head) <= 0.5 * limit):
            numbers = head + components
            if not (max(numbers) <= limit and min(numbers) >= -limit
                    and not math.isnan(sum(numbers))):
                return None
            largest_gradient = max(map(abs, components), default=0.0)
        rows = None
        flags = mask.tolist() if m > 0 else []  # [] is float64
        if not all(flags):
            rows = [index for index, flag in enumerate(flags) if flag]
        return (desired_floats, value_floats, gradients.tolist(), flags, rows, largest_gradient,
                (desired, values, gradients, mask))


def _is_integer(value: object) -> bool:
    """
    Tell whether a value is an integer (bools excluded).

    A function rather than an inline ``isinstance``: narrowing an ``int`` parameter with
    ``numbers.Integral`` makes mypy give up on every attribute ``__init__`` sets.

    :param value: Anything.
    :return: True for int-like values (``int``, numpy integers) other than bool.
    """
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value: Any) -> bool:
    """
    Tell whether a value is a real number (bools excluded).

    :param value: Anything.
    :return: True for int/float-like values other than bool.
    """
    return isinstance(value, numbers.Real) and not isinstance(value, bool)

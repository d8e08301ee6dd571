"""
CBF safety filter (paper eq. 23): the velocity closest to the desired one that keeps h >= 0.

Every control tick solves::

    v* = argmin ||v - v_d||^2   s.t.   grad h_i(x) . v >= b_i   for every active i
    b_i = -alpha h_i(x)  [ + ||grad h_i||^2 / epsilon ]  [ + ||grad h_i|| delta ]

The bracketed terms are off by default. ``issf_epsilon`` (epsilon, s/m) adds the input-to-state
safety term of Kolathaya & Ames (IEEE L-CSS 2019): with a velocity disturbance d the closed loop
keeps h >= -epsilon ||d||_inf^2 / (4 alpha); with ||grad h|| = 1 (every barrier here) the term is
a constant 1/epsilon m/s of extra clearance rate. ``disturbance_margin`` (delta, m/s) makes the
constraint robust to any velocity disturbance ||d|| <= delta: grad h . (v + d) >= -alpha h still.

Two solvers (:class:`SolverKind`), both followed by the same independent constraint check:

- ``EXACT`` (default): :mod:`esd_ros.model.qp_exact`, a closed-form dual active-set method on
  Python floats, whose every answer carries a KKT certificate; when it has none (infeasible or
  numerically degenerate problems) or its answer fails the check, OSQP answers instead.
- ``OSQP``: OSQP, then the answer is refined to the exact solution of the active set OSQP found
  (a KKT point, hence the unique optimum).

Whatever goes wrong, the output is a finite velocity: either one that satisfies every active
constraint or zero (hold).

OSQP runs in the scaled variable ``z = v / velocity_scale``, cold-started from the same rho every
tick (so the output depends on the current inputs only), without polishing. When
it stops unconverged (iteration limit, typical of degenerate corners where several h ~ 0), its
iterate is still used to guess the active set, but only a certified refinement is returned.

Nothing here depends on ROS.
"""

from __future__ import annotations

from dataclasses import dataclass
import enum
import itertools
import math
import numbers
import time
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sparse

from esd_ros.model.qp_exact import QpStatus, solve_validated

SPACE_DIM = 3  # the velocity is a 3-D Cartesian vector
DEFAULT_VELOCITY_SCALE = 1e-3  # m/s: the controller works at mm/s
DEFAULT_CHECK_TOLERANCE = 1e-9  # m/s: slack allowed by the independent constraint check

# OSQP settings, in the scaled variable z = v / velocity_scale where |z| ~ 1.
OSQP_EPS_ABS = 1e-8
OSQP_EPS_REL = 1e-8
# One ADMM iteration of this 3-variable problem costs ~0.14 us: 1000 iterations bound the solve
# at ~150 us, well inside a 1 ms tick. Well-posed problems converge in ~50; the rest are
# degenerate corners (several h ~ 0) that the exact refinement below finishes anyway.
OSQP_MAX_ITER = 1000
# Cold start every tick: after a constraint switch or an infeasible tick the previous iterate is
# a poor (or divergent) start; measured, cold starts need no more iterations than warm ones.
OSQP_WARM_STARTING = False
# Rho adaptation every fixed number of iterations (OSQP_ADAPTIVE_RHO_UPDATE_ITERATIONS = 1, not
# exported by the Python bindings). It is the 1.1.3 default, but OSQP also offers a time-based
# mode (0.6 used it by default), which would make the output depend on CPU load.
OSQP_ADAPTIVE_RHO_ITERATIONS = 1
OSQP_ADAPTIVE_RHO_INTERVAL = 25
# Initial ADMM step (the OSQP default), restored before every solve: the adapted rho persists
# between solves, which made ~1 in 1500 near-infeasible outcomes depend on the filter's history.
# Restoring it (~3 us) makes the output a function of the current inputs and alpha only, so a
# logged tick replays offline exactly.
OSQP_RHO = 0.1
# Polishing off: in OSQP 1.1.3 it prints 'Polishing not needed' to stdout even with
# verbose=False, and the exact refinement below does its job better anyway.
OSQP_POLISHING = False

# Active-set identification from the OSQP answer (scaled units, |z| ~ 1). OSQP's dual of a row
# whose lower bound is active is <= 0; a row is also taken as active when its residual is tiny.
DUAL_ACTIVE_THRESHOLD = 1e-6
RESIDUAL_ACTIVE_THRESHOLD = 1e-6
# Second try when OSQP stopped unconverged and nothing above certified: its iterate can still be
# ~1e-5 off in degenerate corners (three rows tight at once, one of them duplicated), so rows
# within this residual are tried as well. Only reached where the filter used to hold.
UNCONVERGED_RESIDUAL_ACTIVE_THRESHOLD = 1e-3
# Acceptance of the refined (exact) solution, relative to the largest of velocity_scale and the
# velocities involved: multipliers and constraint residuals may be this negative from rounding
# alone (near-degenerate states can have answers 1e4 times the desired speed).
REFINE_TOLERANCE = 1e-10
# Largest set of seemingly tight rows whose subsets (of up to 3 rows) are tried one by one when
# the direct refinement fails: 6 rows give at most 41 small solves, ~0.2 ms.
MAX_ENUMERATED_ROWS = 6
# Inputs beyond this magnitude (SI units) are rejected like NaN: no real tip position, speed or
# gradient comes near it, and the bound keeps every product below float overflow.
MAX_INPUT_MAGNITUDE = 1e12

# OSQP stopped before meeting its tolerances, without detecting infeasibility. Its iterate still
# names the active set in the degenerate corners where ADMM converges slowly.
_UNCONVERGED_STATUSES = frozenset(
    (
        osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
        osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
        osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED,
    )
)


class SolverKind(enum.Enum):
    """Which QP solver answers the filter's problem."""

    EXACT = 'exact'  # closed-form dual active set (qp_exact); OSQP when it has no certificate
    OSQP = 'osqp'  # OSQP plus exact refinement of its active set (the general path)

    @classmethod
    def parse(cls, value: SolverKind | str) -> SolverKind:
        """
        Return the solver kind named by a value.

        :param value: A :class:`SolverKind` or its name ('exact', 'osqp').
        :return: The kind.
        :raises ValueError: Naming the accepted values.
        """
        if isinstance(value, cls):
            return value
        try:
            return cls(value)
        except ValueError as err:
            accepted = ', '.join(kind.value for kind in cls)
            raise ValueError(f'solver must be one of {accepted}, got {value!r}') from err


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
    :param solver: The solver whose answer was returned (for a hold: the last one asked);
        ``None`` when no solver was called (``NOMINAL``, ``INVALID_INPUT``).
    """

    safe_velocity: np.ndarray
    status: FilterStatus
    constraint_slack: np.ndarray
    solve_time_s: float
    solver: SolverKind | None = None


_new_object = object.__new__


def _make_result(
    safe_velocity: np.ndarray,
    status: FilterStatus,
    constraint_slack: np.ndarray,
    solve_time_s: float,
    solver: SolverKind | None,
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

    The OSQP problem is set up once (also for the exact solver, whose fallback it is) with the
    dense m x 3 pattern of the constraint matrix; each call only updates the cost vector, the
    lower bounds and the matrix values. Rows that are not active get infinite bounds and zero
    coefficients. The exact solver allocates nothing beyond a few small Python lists.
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
            that OSQP's tolerances are relative to it (and it floors the exact solver's).
        :param check_tolerance: Violation allowed by the final constraint check, m/s, >= 0.
        :param solver: ``SolverKind.EXACT`` (default; OSQP when it has no certified answer) or
            ``SolverKind.OSQP``, or their names.
        :param issf_epsilon: ISSf gain epsilon, s/m (= (m/s)^-1), > 0: adds
            ``||grad h||^2 / epsilon`` (m/s) to every bound. ``None`` or ``inf``: off.
        :param disturbance_margin: Bound delta of a velocity disturbance, m/s, finite and >= 0:
            adds ``||grad h|| delta`` to every bound. 0: off.
        :raises TypeError: If ``num_constraints`` is not an integer.
        :raises ValueError: If a parameter is out of range.
        """
        if isinstance(num_constraints, bool) or not isinstance(num_constraints, numbers.Integral):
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
        self._solver_kind = SolverKind.parse(solver)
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
        self._scale = float(velocity_scale)
        self._check_tolerance = float(check_tolerance)
        self._issf_epsilon = None if issf_epsilon is None else float(issf_epsilon)
        # 1/epsilon, m/s per unit ||grad h||^2; 0.0 (off) for None and inf.
        self._issf_gain = 0.0 if self._issf_epsilon is None else 1.0 / self._issf_epsilon
        self._disturbance_margin = float(disturbance_margin)
        self._robust = self._issf_gain > 0.0 or self._disturbance_margin > 0.0
        self._answered_by: SolverKind | None = None

        m = self._m
        self._zero_velocity = np.zeros(SPACE_DIM)
        self._nan_slack = np.full(m, np.nan)
        # Work buffers, reused every call.
        self._q = np.zeros(SPACE_DIM)
        self._lower = np.empty(m)
        self._ax = np.zeros(SPACE_DIM * m)
        # Column-major (CSC) view of the data: _ax_by_column[j, i] is A[i, j].
        self._ax_by_column = self._ax.reshape(SPACE_DIM, m)
        self._solver: osqp.OSQP | None = None
        self._infinity = math.inf
        if m > 0:
            self._solver = self._setup_solver(m)

    @property
    def num_constraints(self) -> int:
        """:return: The number of constraint rows ``m``."""
        return self._m

    @property
    def solver(self) -> SolverKind:
        """:return: The solver asked first."""
        return self._solver_kind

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

        start = time.perf_counter()
        self._answered_by = None
        velocity = self._solve(desired, bound, gradients, mask, rows, largest_gradient)
        checked = None if velocity is None else self._checked_slack(
            velocity, gradient_array, bound_array, mask_array, rows)
        if checked is None and self._answered_by is SolverKind.EXACT:
            # A certified exact answer failed the independent check (not seen in testing): the
            # general path gets the problem.
            self._answered_by = SolverKind.OSQP
            velocity = self._solve_osqp(desired, bound, gradients, mask)
            checked = None if velocity is None else self._checked_slack(
                velocity, gradient_array, bound_array, mask_array, rows)
        solve_time = time.perf_counter() - start
        if velocity is None:
            return self._hold(FilterStatus.HOLD_INFEASIBLE, bound, mask, solve_time)
        if checked is None:
            return self._hold(FilterStatus.HOLD_CHECK_FAILED, bound, mask, solve_time)
        return _make_result(velocity, FilterStatus.ACTIVE, checked, solve_time, self._answered_by)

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

    def _setup_solver(self, m: int) -> osqp.OSQP:
        """
        Create the OSQP problem ``min 1/2 |z|^2 - z_d . z  s.t.  l <= A z <= inf``.

        :param m: Number of constraint rows, > 0.
        :return: The solver, with every row unbounded until the first update.
        """
        cost = sparse.identity(SPACE_DIM, format='csc', dtype=np.float64)
        # Built from (data, indices, indptr) with nonzero placeholders: converting a dense array
        # would drop zero entries, and later Ax updates must find all m * 3 entries stored.
        row_indices = np.tile(np.arange(m, dtype=np.int64), SPACE_DIM)
        column_starts = np.arange(0, SPACE_DIM * m + 1, m, dtype=np.int64)
        matrix = sparse.csc_matrix(
            (np.ones(SPACE_DIM * m), row_indices, column_starts), shape=(m, SPACE_DIM)
        )
        solver = osqp.OSQP()
        infinity = solver.constant('OSQP_INFTY')  # bounds at or beyond it mean "no bound"
        self._infinity = infinity
        solver.setup(
            cost,
            np.zeros(SPACE_DIM),
            matrix,
            np.full(m, -infinity),
            np.full(m, infinity),
            verbose=False,
            eps_abs=OSQP_EPS_ABS,
            eps_rel=OSQP_EPS_REL,
            max_iter=OSQP_MAX_ITER,
            rho=OSQP_RHO,
            warm_starting=OSQP_WARM_STARTING,
            polishing=OSQP_POLISHING,
            adaptive_rho=OSQP_ADAPTIVE_RHO_ITERATIONS,
            adaptive_rho_interval=OSQP_ADAPTIVE_RHO_INTERVAL,
        )
        return solver

    def _solve(
        self,
        desired: list[float],
        bound: list[float],
        gradients: list[list[float]],
        mask: list[bool],
        rows: list[int] | None,
        largest_gradient: float,
    ) -> np.ndarray | None:
        """
        Solve the QP with the configured solver (exact first, then OSQP if it has no answer).

        Sets :attr:`_answered_by` to the solver whose answer is returned.

        :param desired: Desired velocity (3 floats), m/s.
        :param bound: Lower bound of ``grad_i . v`` (m floats), m/s.
        :param gradients: Constraint gradients, m rows of 3 floats.
        :param mask: Active rows (m flags).
        :param rows: ``None`` when every row is active, else the indices of the active rows.
        :param largest_gradient: An upper bound of ``max |grad_ij|`` over all rows.
        :return: The velocity (3,), m/s, not yet checked, or ``None`` (infeasible or failed).
        """
        if self._solver_kind is SolverKind.EXACT:
            solution = solve_validated(
                desired, bound, gradients, rows, self._scale, largest_gradient
            )
            if solution.status is QpStatus.SOLVED:
                self._answered_by = SolverKind.EXACT
                return np.array(solution.velocity)
        self._answered_by = SolverKind.OSQP
        return self._solve_osqp(desired, bound, gradients, mask)

    def _solve_osqp(
        self,
        desired_floats: list[float],
        bound_floats: list[float],
        gradient_rows: list[list[float]],
        flags: list[bool],
    ) -> np.ndarray | None:
        """
        Solve the QP with OSQP and refine the answer.

        :param desired_floats: Desired velocity (3 floats), m/s.
        :param bound_floats: Lower bound of ``grad_i . v`` (m floats), m/s.
        :param gradient_rows: Constraint gradients, m rows of 3 floats.
        :param flags: Active rows (m flags).
        :return: The velocity (3,), m/s, not yet checked: the refined solution if it is a KKT
            point, else OSQP's answer if OSQP converged; ``None`` if the QP is infeasible or
            neither is available.
        """
        solver = self._solver
        assert solver is not None  # there is at least one active row when this is called
        # The general path works on arrays (its cost is the ADMM solve, not these conversions).
        desired = np.array(desired_floats, dtype=np.float64)
        bound = np.array(bound_floats, dtype=np.float64)
        gradients = np.array(gradient_rows, dtype=np.float64).reshape(self._m, SPACE_DIM)
        mask = np.array(flags, dtype=np.bool_)
        scale = self._scale
        np.divide(desired, -scale, out=self._q)
        np.divide(bound, scale, out=self._lower)
        self._lower[~mask] = -self._infinity
        np.copyto(self._ax_by_column, gradients.T)
        self._ax_by_column[:, ~mask] = 0.0
        # OSQP 1.1.3 answers an out-of-range update (a bound beyond its infinity, e.g. from an
        # absurd alpha / velocity_scale) by printing an error and silently keeping the previous
        # data: the solve would then answer the previous tick's problem. Never hand it such data.
        infinity = self._infinity
        if not (np.abs(self._q).max() < infinity and np.abs(self._lower[mask]).max() < infinity):
            return None
        try:
            solver.update_settings(rho=OSQP_RHO)
            solver.update(q=self._q, l=self._lower, Ax=self._ax)
            result = solver.solve(raise_error=False)
        except (ValueError, RuntimeError):
            return None  # OSQP rejected the data (e.g. overflowed bounds): hold, never raise
        status = result.info.status_val
        solved = status == osqp.SolverStatus.OSQP_SOLVED
        if not (solved or status in _UNCONVERGED_STATUSES):
            return None  # infeasible, or a solver error
        z = result.x
        dual = result.y
        if not (np.abs(z).max() < np.inf and np.abs(dual).max() < np.inf):
            return None
        # An unconverged iterate is only used through the refinement, whose answer carries its
        # own optimality certificate; the iterate itself is never returned.
        by_dual = mask & (dual < -DUAL_ACTIVE_THRESHOLD)
        refined = self._refine(desired, bound, gradients, mask, np.flatnonzero(by_dual))
        if refined is not None:
            return refined
        refined = self._refine_subsets(desired, bound, gradients, mask, z, by_dual,
                                       RESIDUAL_ACTIVE_THRESHOLD)
        if refined is not None:
            return refined
        if not solved:
            refined = self._refine_subsets(desired, bound, gradients, mask, z, by_dual,
                                           UNCONVERGED_RESIDUAL_ACTIVE_THRESHOLD)
            if refined is not None:
                return refined
        return z * scale if solved else None

    def _refine_subsets(
        self,
        desired: np.ndarray,
        bound: np.ndarray,
        gradients: np.ndarray,
        mask: np.ndarray,
        z: np.ndarray,
        by_dual: np.ndarray,
        residual_threshold: float,
    ) -> np.ndarray | None:
        """
        Refine from every small subset of the rows that look tight.

        Needed in degenerate states (several h ~ 0): OSQP's dual then spreads over dependent rows
        (more than 3, or a tumor row and its opposite depth row), whose system is singular. In
        3-D some set of at most 3 independent tight rows always certifies the optimum
        (Caratheodory), so trying those subsets recovers the exact answer.

        :param desired: Desired velocity (3,), m/s.
        :param bound: Lower bounds (m,), m/s.
        :param gradients: Constraint gradients (m, 3).
        :param mask: Active rows (m,).
        :param z: OSQP's (scaled) answer (3,).
        :param by_dual: Rows OSQP's dual marks as tight (m,).
        :param residual_threshold: Rows whose scaled residual is at most this are tried too.
        :return: The first certified refinement, or ``None``.
        """
        # Dual-based identification can also miss a tight row OSQP has not fully resolved yet.
        by_residual = gradients @ z - self._lower <= residual_threshold
        candidates = np.flatnonzero(mask & (by_dual | by_residual))
        if candidates.size > MAX_ENUMERATED_ROWS:
            return None  # too many subsets for one tick: OSQP's own answer has to do
        for size in range(1, min(SPACE_DIM, candidates.size) + 1):
            for rows in itertools.combinations(candidates, size):
                refined = self._refine(desired, bound, gradients, mask, np.array(rows))
                if refined is not None:
                    return refined
        return None

    def _refine(
        self,
        desired: np.ndarray,
        bound: np.ndarray,
        gradients: np.ndarray,
        mask: np.ndarray,
        rows: np.ndarray,
    ) -> np.ndarray | None:
        """
        Exact minimiser when exactly the given rows hold with equality.

        Solves ``v = v_d + G^T lam``, ``G v = b`` for the tight rows. The result is kept only if
        it is a KKT point of the whole QP (``lam >= 0``, every active row satisfied), which for
        this strictly convex problem makes it the unique optimum.

        :param desired: Desired velocity (3,), m/s.
        :param bound: Lower bounds (m,), m/s.
        :param gradients: Constraint gradients (m, 3).
        :param mask: Active rows (m,).
        :param rows: Indices of the rows assumed to hold with equality (active rows).
        :return: The refined velocity (3,), m/s, or ``None`` if it is not a KKT point.
        """
        if rows.size == 0:
            return None  # would be the desired velocity, which is known to be unsafe
        g = gradients[rows]
        rhs = bound[rows] - g @ desired
        if rows.size == 1:
            # The common case, in closed form (np.linalg.solve costs ~5 us of overhead).
            norm_squared = g[0] @ g[0]
            if not norm_squared > 0.0:
                return None
            multipliers = rhs / norm_squared
        else:
            try:
                multipliers = np.linalg.solve(g @ g.T, rhs)
            except np.linalg.LinAlgError:
                return None  # dependent rows: keep OSQP's answer
        velocity = desired + g.T @ multipliers
        magnitude = max(self._scale, np.abs(velocity).max(), np.abs(rhs).max())
        tolerance = REFINE_TOLERANCE * magnitude
        slack = np.where(mask, gradients @ velocity - bound, np.inf)
        # NaN (from a nearly singular system) fails every comparison and is rejected.
        if not (
            multipliers.min() >= -tolerance
            and slack.min() >= -tolerance
            and np.abs(slack[rows]).max() <= tolerance
        ):
            return None
        return velocity

    def _hold(
        self, status: FilterStatus, bound: list[float], mask: list[bool], solve_time: float
    ) -> FilterResult:
        """
        Zero-velocity result.

        :param status: Why the filter holds.
        :param bound: Lower bounds (m floats), m/s; the slack of zero velocity is ``-bound``.
        :param mask: Active rows (m flags).
        :param solve_time: Time spent in the solver, s.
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
            solver=self._answered_by,
        )

    def _validated(
        self, desired_velocity: Any, barrier_values: Any, barrier_gradients: Any, active: Any
    ) -> tuple[list[float], list[float], list[list[float]], list[bool], list[int] | None, float,
               tuple[np.ndarray, np.ndarray]] | None:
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
            (values, gradients) float64 arrays; else ``None``.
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

def _is_real(value: Any) -> bool:
    """
    Tell whether a value is a real number (bools excluded).

    :param value: Anything.
    :return: True for int/float-like values other than bool.
    """
    return isinstance(value, numbers.Real) and not isinstance(value, bool)

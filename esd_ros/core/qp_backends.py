"""
QP backends of the safety filter: one protocol, three solvers, and the fallback chain as data.

Every backend answers the filter's problem (paper eq. 23)::

    v* = argmin ||v - v_d||^2   s.t.   g_i . v >= b_i   for every active row i

A backend (:class:`QpBackend`) is set up once per filter with the number of rows and the
filter's velocity scale (the typical speed ``s``, m/s), then gets the problem every call as the
filter holds it: ``v_d``, the bounds ``b`` (m/s) and gradients ``g``, the active-row mask and
list, and a bound of ``max |g_ij|``. Each backend solves in the units that suit it: OSQP and
quadprog in the scaled variable ``z = v / s`` (``|z| ~ 1``), the exact solver in m/s with ``s``
as the floor of its relative tolerances (scaling its inputs would change its rounding). It
returns the velocity (3,), m/s, which the filter then checks against the constraints on its
own, or a :class:`NoAnswer` saying why there is none (``INFEASIBLE``, ``FAILED``); never a
non-finite velocity.

Built-in backends (:class:`SolverKind`):

- ``exact``: :mod:`esd_ros.core.qp_exact`, a closed-form dual active-set method on Python
  floats; only certified answers (a KKT certificate recomputed from the data).
- ``osqp``: OSQP, set up once with the full m x 3 sparsity pattern; every call updates the cost
  vector, bounds and matrix values, restores rho and solves (cold start, no polishing), checks
  the status, and refines the answer to the exact solution of the active set OSQP found (a KKT
  point, hence the unique optimum).
- ``quadprog``: the Goldfarb-Idnani dense solver of the ``quadprog`` package (optional:
  ``pip install quadprog`` or ``pip install esd_ros[quadprog]``); its answer is kept only with a
  KKT certificate checked here. It raises ``ValueError`` on an infeasible problem: ``INFEASIBLE``.

The fallback chain is data: :data:`FALLBACKS` maps a backend's name to the backends asked, in
order, when it gives no answer or its answer fails the filter's check (the whole rest of the
chain; it is not followed transitively). The default is the filter's historical behaviour:
``exact`` falls back to ``osqp``, ``osqp`` and ``quadprog`` to nothing. A backend that is not
available (its package failed to import) is skipped in a chain, and refused with a
``ValueError`` naming it and how to install it when asked for directly.

Plug-ins: a distribution can add a backend through the ``importlib.metadata`` entry-point group
``esd_ros.qp_backends`` (:data:`ENTRY_POINT_GROUP`), one entry point per backend, its name the
backend's name and its value a zero-argument factory returning an object that satisfies
:class:`QpBackend` (a class is such a factory)::

    # the plug-in's setup.py
    entry_points={'esd_ros.qp_backends': ['mysolver = my_package.qp:MySolverBackend']}

Then ``CbfSafetyFilter(m, alpha=..., solver='mysolver')`` uses it (add ``FALLBACKS['mysolver']``
for a chain). Names are looked up in :data:`BACKENDS` first (the built-ins, plus whatever a
program registers there), so an entry point reusing one of those names is never consulted.

Nothing here depends on ROS.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
import enum
import importlib.metadata
import itertools
import math
import numbers
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from esd_ros.contract.choices import parse_choice
from esd_ros.core.qp_exact import QpStatus, solve_validated

try:
    import quadprog as _quadprog
except ImportError as _error:  # an optional dependency (the 'quadprog' extra)
    _quadprog = None
    _QUADPROG_IMPORT_ERROR = f'{type(_error).__name__}: {_error}'
else:
    _QUADPROG_IMPORT_ERROR = ''

SPACE_DIM = 3  # the velocity is a 3-D Cartesian vector
ENTRY_POINT_GROUP = 'esd_ros.qp_backends'
QUADPROG_INSTALL_HINT = 'pip install quadprog (or pip install esd_ros[quadprog])'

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

# Acceptance of quadprog's answer (scaled units): stationarity, feasibility, multiplier signs and
# complementary slackness, each to this relative tolerance (the same as the OSQP refinement's).
QUADPROG_CERTIFICATE_TOLERANCE = 1e-10
# What quadprog's ValueError says when the constraints admit no point (its ierr == 1).
QUADPROG_INFEASIBLE_MESSAGE = 'constraints are inconsistent'

if TYPE_CHECKING:
    import osqp

# OSQP (and scipy.sparse, for its matrices) are imported when an OSQP backend is created, not
# with this module: the plant, controller and planner processes import the stages but never
# solve a QP, and the import costs ~0.18 s of each one's start-up. The safety filter creates its
# backends when it is built, so the import never falls into a control tick.


def _osqp_statuses() -> tuple[frozenset, frozenset]:
    """
    Give OSQP's statuses that leave an iterate worth refining, and the infeasible ones.

    Unconverged: OSQP stopped before meeting its tolerances, without detecting infeasibility;
    its iterate still names the active set in the degenerate corners where ADMM converges
    slowly.

    :return: (unconverged, infeasible).
    """
    import osqp

    status = osqp.SolverStatus
    return (
        frozenset((status.OSQP_SOLVED_INACCURATE, status.OSQP_MAX_ITER_REACHED,
                   status.OSQP_TIME_LIMIT_REACHED)),
        frozenset((status.OSQP_PRIMAL_INFEASIBLE, status.OSQP_PRIMAL_INFEASIBLE_INACCURATE)),
    )


class SolverKind(enum.Enum):
    """The built-in QP backends, by name."""

    EXACT = 'exact'  # closed-form dual active set (qp_exact); OSQP when it has no certificate
    OSQP = 'osqp'  # OSQP plus exact refinement of its active set (the general path)
    QUADPROG = 'quadprog'  # Goldfarb-Idnani (the quadprog package, optional) plus a certificate

    @classmethod
    def parse(cls, value: SolverKind | str) -> SolverKind:
        """
        Return the solver kind named by a value.

        :param value: A :class:`SolverKind` or its name ('exact', 'osqp', 'quadprog').
        :return: The kind.
        :raises ValueError: Naming the accepted values.
        """
        return parse_choice(cls, value, 'solver')


# A backend as the filter reports it: the kind of a built-in, the name of any other backend.
SolverId = SolverKind | str


class NoAnswerStatus(enum.Enum):
    """Why a backend returned no velocity."""

    INFEASIBLE = 'infeasible'  # the backend found (or certified) that no velocity satisfies all
    FAILED = 'failed'  # solver error, rejected data, iteration limit or no certificate


@dataclass(frozen=True)
class NoAnswer:
    """
    A backend's typed "no answer" (instead of a velocity).

    :param status: Why there is no answer.
    :param detail: What happened, for a human (e.g. the solver's own status).
    """

    status: NoAnswerStatus
    detail: str


@runtime_checkable
class QpBackend(Protocol):
    """
    What the safety filter needs of a QP solver.

    A backend instance serves one filter: :meth:`setup` is called once, before any
    :meth:`solve`. Once set up, ``solve`` must not raise (a solver error is a ``FAILED``
    :class:`NoAnswer`) nor keep state that changes a later answer (a logged tick replays offline
    exactly).
    The three properties may as well be plain attributes.
    """

    @property
    def name(self) -> str:
        """:return: The backend's name (its key in :data:`BACKENDS` or its entry point's)."""

    @property
    def available(self) -> bool:
        """:return: False when it cannot run here (its package failed to import)."""

    @property
    def unavailable_reason(self) -> str:
        """:return: When not available, why and how to install what is missing; else ``''``."""

    def setup(self, num_constraints: int, velocity_scale: float) -> None:
        """
        Prepare for problems of a fixed number of rows.

        :param num_constraints: Number of rows ``m`` of every problem, >= 0.
        :param velocity_scale: The filter's typical speed, m/s, finite and > 0.
        """

    def solve(
        self,
        desired: Sequence[float],
        bounds: Sequence[float],
        gradients: Sequence[Sequence[float]],
        active: Sequence[bool],
        rows: Sequence[int] | None,
        largest_gradient: float,
    ) -> np.ndarray | NoAnswer:
        """
        Solve ``min ||v - v_d||^2  s.t.  g_i . v >= b_i`` for the active rows ``i``.

        The inputs are finite Python floats (the filter validated them); the desired velocity
        violates at least one active row.

        :param desired: ``v_d``, 3 floats, m/s.
        :param bounds: ``b``, m floats, m/s.
        :param gradients: ``g``, m rows of 3 floats.
        :param active: Active-row mask, m bools.
        :param rows: ``None`` when every row is active, else the active rows' indices.
        :param largest_gradient: An upper bound of ``max |g_ij|`` over all rows.
        :return: The velocity (3,), m/s, float64, finite (the filter checks it against the
            constraints), or a :class:`NoAnswer`.
        """


BackendFactory = Callable[[], QpBackend]


def _check_setup(name: str, num_constraints: int, velocity_scale: float) -> tuple[int, float]:
    """
    Validate the arguments of a backend's ``setup``.

    :param name: The backend's name, for the error message.
    :param num_constraints: Number of rows, an integer >= 0.
    :param velocity_scale: Typical speed, m/s, finite and > 0.
    :return: ``(num_constraints, velocity_scale)`` as int and float.
    :raises ValueError: If either is out of range or of the wrong type.
    """
    if (isinstance(num_constraints, bool) or not isinstance(num_constraints, numbers.Integral)
            or num_constraints < 0):
        raise ValueError(
            f'QP backend {name!r}: num_constraints must be an integer >= 0, '
            f'got {num_constraints!r}'
        )
    if (isinstance(velocity_scale, bool) or not isinstance(velocity_scale, numbers.Real)
            or not math.isfinite(velocity_scale) or velocity_scale <= 0):
        raise ValueError(
            f'QP backend {name!r}: velocity_scale must be finite and > 0, got {velocity_scale!r}'
        )
    return int(num_constraints), float(velocity_scale)


def _not_set_up(name: str) -> RuntimeError:
    """
    Build the error of a ``solve`` before ``setup``.

    :param name: The backend's name.
    :return: The error, to raise.
    """
    return RuntimeError(f'QP backend {name!r}: solve() called before setup()')


# --- exact -------------------------------------------------------------------------------------

_EXACT_INFEASIBLE = NoAnswer(NoAnswerStatus.INFEASIBLE, 'exact: Farkas certificate')
_EXACT_FAILED = NoAnswer(NoAnswerStatus.FAILED, 'exact: no certificate (degenerate or limit)')


class ExactBackend:
    """The closed-form dual active-set solver of :mod:`esd_ros.core.qp_exact`."""

    name = SolverKind.EXACT.value
    available = True
    unavailable_reason = ''

    def __init__(self) -> None:
        """Create the backend; :meth:`setup` gives it the velocity scale."""
        self._scale: float | None = None

    def setup(self, num_constraints: int, velocity_scale: float) -> None:
        """
        Keep the velocity scale (the floor of the solver's relative tolerances).

        :param num_constraints: Number of rows, >= 0 (the solver needs no buffers).
        :param velocity_scale: Typical speed, m/s, finite and > 0.
        :raises ValueError: If an argument is out of range.
        """
        _, self._scale = _check_setup(self.name, num_constraints, velocity_scale)

    def solve(
        self,
        desired: Sequence[float],
        bounds: Sequence[float],
        gradients: Sequence[Sequence[float]],
        active: Sequence[bool],
        rows: Sequence[int] | None,
        largest_gradient: float,
    ) -> np.ndarray | NoAnswer:
        """
        Solve with :func:`esd_ros.core.qp_exact.solve_validated`.

        :param desired: ``v_d``, 3 floats, m/s.
        :param bounds: ``b``, m floats, m/s.
        :param gradients: ``g``, m rows of 3 floats.
        :param active: Active-row mask (``rows`` says the same, which the solver uses).
        :param rows: ``None`` when every row is active, else the active rows' indices.
        :param largest_gradient: An upper bound of ``max |g_ij|``.
        :return: The certified optimum (3,), m/s, or ``INFEASIBLE`` (Farkas certificate) or
            ``FAILED`` (no certificate).
        :raises RuntimeError: If called before :meth:`setup`.
        """
        scale = self._scale
        if scale is None:
            raise _not_set_up(self.name)
        solution = solve_validated(desired, bounds, gradients, rows, scale, largest_gradient)
        if solution.status is QpStatus.SOLVED:
            return np.array(solution.velocity)
        if solution.status is QpStatus.INFEASIBLE:
            return _EXACT_INFEASIBLE
        return _EXACT_FAILED


# --- OSQP --------------------------------------------------------------------------------------

_OSQP_NOT_SET_UP = NoAnswer(NoAnswerStatus.FAILED, 'osqp: no rows were set up')
_OSQP_OUT_OF_RANGE = NoAnswer(NoAnswerStatus.FAILED, "osqp: scaled data beyond OSQP's infinity")
_OSQP_NON_FINITE = NoAnswer(NoAnswerStatus.FAILED, 'osqp: non-finite iterate')
_OSQP_UNCERTIFIED = NoAnswer(NoAnswerStatus.FAILED,
                             'osqp: unconverged, and no certified refinement')


class OsqpBackend:
    """
    OSQP, set up once, its answer refined to the exact solution of the active set it found.

    The problem ``min 1/2 |z|^2 - z_d . z  s.t.  l <= A z <= inf`` in ``z = v / velocity_scale``
    is set up once with the dense m x 3 pattern of ``A``; each call only updates the cost
    vector, the lower bounds and the matrix values. Rows that are not active get infinite
    bounds and zero coefficients. When OSQP stops unconverged (iteration limit, typical of
    degenerate corners where several h ~ 0), its iterate is still used to guess the active set,
    but only a certified refinement is returned.
    """

    name = SolverKind.OSQP.value
    available = True
    unavailable_reason = ''

    def __init__(self) -> None:
        """Create the backend; :meth:`setup` creates the OSQP problem."""
        import osqp

        self._solved_status = osqp.SolverStatus.OSQP_SOLVED
        self._unconverged_statuses, self._infeasible_statuses = _osqp_statuses()
        self._m = 0
        self._scale: float | None = None
        self._solver: osqp.OSQP | None = None
        self._infinity = math.inf
        self._q = np.zeros(SPACE_DIM)
        self._lower = np.empty(0)
        self._ax = np.zeros(0)
        self._ax_by_column = self._ax.reshape(SPACE_DIM, 0)

    def setup(self, num_constraints: int, velocity_scale: float) -> None:
        """
        Create the OSQP problem with every row unbounded until the first update.

        :param num_constraints: Number of rows ``m``, >= 0 (0: no problem to set up).
        :param velocity_scale: Typical speed, m/s, finite and > 0: OSQP solves in
            ``v / velocity_scale``, so its tolerances are relative to it.
        :raises ValueError: If an argument is out of range.
        """
        m, self._scale = _check_setup(self.name, num_constraints, velocity_scale)
        self._m = m
        # Work buffers, reused every call.
        self._lower = np.empty(m)
        self._ax = np.zeros(SPACE_DIM * m)
        # Column-major (CSC) view of the data: _ax_by_column[j, i] is A[i, j].
        self._ax_by_column = self._ax.reshape(SPACE_DIM, m)
        self._solver = self._setup_solver(m) if m > 0 else None

    def _setup_solver(self, m: int) -> osqp.OSQP:
        """
        Create the OSQP problem ``min 1/2 |z|^2 - z_d . z  s.t.  l <= A z <= inf``.

        :param m: Number of constraint rows, > 0.
        :return: The solver, with every row unbounded until the first update.
        """
        import osqp
        import scipy.sparse as sparse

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

    def solve(
        self,
        desired: Sequence[float],
        bounds: Sequence[float],
        gradients: Sequence[Sequence[float]],
        active: Sequence[bool],
        rows: Sequence[int] | None,
        largest_gradient: float,
    ) -> np.ndarray | NoAnswer:
        """
        Solve the QP with OSQP and refine the answer.

        :param desired: ``v_d``, 3 floats, m/s.
        :param bounds: ``b``, m floats, m/s.
        :param gradients: ``g``, m rows of 3 floats.
        :param active: Active-row mask, m bools.
        :param rows: Unused (``active`` says the same).
        :param largest_gradient: Unused.
        :return: The refined solution if it is a KKT point, else OSQP's answer if OSQP
            converged; ``INFEASIBLE`` if OSQP detected primal infeasibility; ``FAILED`` if it
            rejected the data, stopped with another status, or stopped unconverged without a
            certified refinement.
        :raises RuntimeError: If called before :meth:`setup`.
        """
        scale = self._scale
        if scale is None:
            raise _not_set_up(self.name)
        solver = self._solver
        if solver is None:
            return _OSQP_NOT_SET_UP  # m == 0: the filter never asks (no row can be violated)
        # The general path works on arrays (its cost is the ADMM solve, not these conversions).
        desired_array = np.array(desired, dtype=np.float64)
        bound = np.array(bounds, dtype=np.float64)
        gradient_array = np.array(gradients, dtype=np.float64).reshape(self._m, SPACE_DIM)
        mask = np.array(active, dtype=np.bool_)
        np.divide(desired_array, -scale, out=self._q)
        np.divide(bound, scale, out=self._lower)
        self._lower[~mask] = -self._infinity
        np.copyto(self._ax_by_column, gradient_array.T)
        self._ax_by_column[:, ~mask] = 0.0
        # OSQP 1.1.3 answers an out-of-range update (a bound beyond its infinity, e.g. from an
        # absurd alpha / velocity_scale) by printing an error and silently keeping the previous
        # data: the solve would then answer the previous tick's problem. Never hand it such data.
        infinity = self._infinity
        if not (np.abs(self._q).max() < infinity and np.abs(self._lower[mask]).max() < infinity):
            return _OSQP_OUT_OF_RANGE
        try:
            solver.update_settings(rho=OSQP_RHO)
            solver.update(q=self._q, l=self._lower, Ax=self._ax)
            result = solver.solve(raise_error=False)
        except (ValueError, RuntimeError) as err:
            # OSQP rejected the data (e.g. overflowed bounds): no answer, never raise.
            return NoAnswer(NoAnswerStatus.FAILED, f'osqp: rejected the data: {err}')
        status = result.info.status_val
        solved = status == self._solved_status
        if not (solved or status in self._unconverged_statuses):
            reason = (NoAnswerStatus.INFEASIBLE if status in self._infeasible_statuses
                      else NoAnswerStatus.FAILED)
            return NoAnswer(reason, f'osqp: status {result.info.status!r}')
        z = result.x
        dual = result.y
        if not (np.abs(z).max() < np.inf and np.abs(dual).max() < np.inf):
            return _OSQP_NON_FINITE
        # An unconverged iterate is only used through the refinement, whose answer carries its
        # own optimality certificate; the iterate itself is never returned.
        by_dual = mask & (dual < -DUAL_ACTIVE_THRESHOLD)
        refined = self._refine(desired_array, bound, gradient_array, mask,
                               np.flatnonzero(by_dual))
        if refined is not None:
            return refined
        refined = self._refine_subsets(desired_array, bound, gradient_array, mask, z, by_dual,
                                       RESIDUAL_ACTIVE_THRESHOLD)
        if refined is not None:
            return refined
        if not solved:
            refined = self._refine_subsets(desired_array, bound, gradient_array, mask, z,
                                           by_dual, UNCONVERGED_RESIDUAL_ACTIVE_THRESHOLD)
            if refined is not None:
                return refined
        return z * scale if solved else _OSQP_UNCERTIFIED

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
        assert self._scale is not None  # set up before any solve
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


# --- quadprog ----------------------------------------------------------------------------------

_QUADPROG_NON_FINITE = NoAnswer(NoAnswerStatus.FAILED, 'quadprog: scaled data not finite')
_QUADPROG_UNCERTIFIED = NoAnswer(NoAnswerStatus.FAILED,
                                 'quadprog: answer failed its KKT certificate')


class QuadprogBackend:
    """
    ``quadprog.solve_qp`` (Goldfarb-Idnani, dense), in ``z = v / velocity_scale``.

    Minimises ``1/2 z^T I z - z_d . z`` subject to ``C^T z >= b / velocity_scale`` with the
    active rows as the columns of ``C``. The answer is kept only if it is a KKT point to
    :data:`QUADPROG_CERTIFICATE_TOLERANCE` (``z = z_d + C lam``, ``lam >= 0``, every row
    satisfied, rows with ``lam > 0`` tight), i.e. the unique optimum.
    """

    name = SolverKind.QUADPROG.value

    def __init__(self) -> None:
        """Create the backend; :meth:`setup` gives it the velocity scale."""
        self._scale: float | None = None
        self._hessian = np.eye(SPACE_DIM)

    @property
    def available(self) -> bool:
        """:return: Whether the quadprog package imported."""
        return _quadprog is not None

    @property
    def unavailable_reason(self) -> str:
        """:return: Why quadprog cannot run and how to install it; ``''`` if it can."""
        if _quadprog is not None:
            return ''
        return (f'the quadprog package failed to import ({_QUADPROG_IMPORT_ERROR}); '
                f'{QUADPROG_INSTALL_HINT}')

    def setup(self, num_constraints: int, velocity_scale: float) -> None:
        """
        Keep the velocity scale.

        :param num_constraints: Number of rows, >= 0 (quadprog builds its arrays per call).
        :param velocity_scale: Typical speed, m/s, finite and > 0.
        :raises ValueError: If an argument is out of range.
        """
        _, self._scale = _check_setup(self.name, num_constraints, velocity_scale)

    def solve(
        self,
        desired: Sequence[float],
        bounds: Sequence[float],
        gradients: Sequence[Sequence[float]],
        active: Sequence[bool],
        rows: Sequence[int] | None,
        largest_gradient: float,
    ) -> np.ndarray | NoAnswer:
        """
        Solve with ``quadprog.solve_qp`` and certify its answer.

        :param desired: ``v_d``, 3 floats, m/s.
        :param bounds: ``b``, m floats, m/s.
        :param gradients: ``g``, m rows of 3 floats.
        :param active: Active-row mask (``rows`` says the same, which this uses).
        :param rows: ``None`` when every row is active, else the active rows' indices.
        :param largest_gradient: Unused.
        :return: The certified optimum (3,), m/s; ``INFEASIBLE`` when quadprog finds the
            constraints inconsistent; ``FAILED`` when it is not installed, its data overflowed
            in scaled units, it raised otherwise, or its answer has no certificate.
        :raises RuntimeError: If called before :meth:`setup`.
        """
        scale = self._scale
        if scale is None:
            raise _not_set_up(self.name)
        if _quadprog is None:
            return NoAnswer(NoAnswerStatus.FAILED, f'quadprog: {self.unavailable_reason}')
        if rows is None:
            normals, levels = gradients, bounds
        else:
            normals = [gradients[row] for row in rows]
            levels = [bounds[row] for row in rows]
        if not levels:
            return np.array(desired, dtype=np.float64)  # nothing to enforce
        # Scaled on Python floats (an overflow gives inf, caught below, without a warning).
        target = [value / scale for value in desired]
        level = [value / scale for value in levels]
        if not all(map(math.isfinite, target)) or not all(map(math.isfinite, level)):
            return _QUADPROG_NON_FINITE
        try:
            z, _, _, _, multipliers, _ = _quadprog.solve_qp(
                self._hessian, np.array(target), np.array(normals, dtype=np.float64).T,
                np.array(level), 0,
            )
        except ValueError as err:
            if QUADPROG_INFEASIBLE_MESSAGE in str(err):
                return NoAnswer(NoAnswerStatus.INFEASIBLE, f'quadprog: {err}')
            return NoAnswer(NoAnswerStatus.FAILED, f'quadprog: {err}')
        except (ArithmeticError, IndexError, TypeError) as err:
            return NoAnswer(NoAnswerStatus.FAILED, f'quadprog raised {type(err).__name__}: {err}')
        if not _kkt_certified(z.tolist(), multipliers.tolist(), target, normals, level):
            return _QUADPROG_UNCERTIFIED
        return z * scale


def _kkt_certified(
    z: Sequence[float],
    multipliers: Sequence[float],
    target: Sequence[float],
    normals: Sequence[Sequence[float]],
    levels: Sequence[float],
) -> bool:
    """
    Tell whether ``z`` is the optimum of ``min 1/2 |z - target|^2  s.t.  g_i . z >= level_i``.

    On Python floats (a handful of rows: numpy's per-call overhead would dominate).

    :param z: The candidate, 3 floats.
    :param multipliers: One per row (k floats).
    :param target: The unconstrained optimum, 3 floats.
    :param normals: The rows' normals ``g_i`` (k rows of 3 floats).
    :param levels: The bounds (k floats).
    :return: True if stationarity (``z = target + sum lam_i g_i``), feasibility, multiplier signs
        and complementary slackness hold to :data:`QUADPROG_CERTIFICATE_TOLERANCE` relative to
        the magnitudes involved; False on any NaN or infinity.
    """
    if len(z) != SPACE_DIM or len(multipliers) != len(levels):
        return False
    z0, z1, z2 = z
    normal_size = max(abs(a0) + abs(a1) + abs(a2) for a0, a1, a2 in normals)  # largest |g|_1
    magnitude = max(1.0, max(map(abs, levels)), max(map(abs, target)),
                    normal_size * max(abs(z0), abs(z1), abs(z2)))
    tolerance = QUADPROG_CERTIFICATE_TOLERANCE * magnitude
    if not tolerance < math.inf:  # NaN fails too
        return False
    r0, r1, r2 = z0 - target[0], z1 - target[1], z2 - target[2]
    for (a0, a1, a2), lam, level in zip(normals, multipliers, levels, strict=True):
        weight = lam * normal_size  # a velocity, like the tolerance
        slack = a0 * z0 + a1 * z1 + a2 * z2 - level
        if not (weight >= -tolerance and slack >= -tolerance):
            return False
        if weight > tolerance and not abs(slack) <= tolerance:
            return False
        r0 -= lam * a0
        r1 -= lam * a1
        r2 -= lam * a2
    return abs(r0) <= tolerance and abs(r1) <= tolerance and abs(r2) <= tolerance


# --- registry and chain ------------------------------------------------------------------------

# Backends by name: the built-ins; a program may register more (a plug-in needs no entry here).
BACKENDS: dict[str, BackendFactory] = {
    SolverKind.EXACT.value: ExactBackend,
    SolverKind.OSQP.value: OsqpBackend,
    SolverKind.QUADPROG.value: QuadprogBackend,
}

# Backend name -> the backends asked, in order, after it (not followed transitively).
FALLBACKS: dict[str, tuple[str, ...]] = {
    SolverKind.EXACT.value: (SolverKind.OSQP.value,),
    SolverKind.OSQP.value: (),
    SolverKind.QUADPROG.value: (),
}


def _plugin_entry_points(name: str | None = None) -> list[importlib.metadata.EntryPoint]:
    """
    List the entry points of :data:`ENTRY_POINT_GROUP`.

    :param name: Only those with this name; ``None``: all.
    :return: The entry points (looked up anew every call).
    """
    found = importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)
    return [point for point in found if name is None or point.name == name]


def backend_names() -> tuple[str, ...]:
    """
    Name every backend that can be asked for.

    :return: The names in :data:`BACKENDS` (built-ins first), then the plug-ins' (sorted).
    """
    plugins = sorted({point.name for point in _plugin_entry_points()} - set(BACKENDS))
    return (*BACKENDS, *plugins)


def parse_solver(value: SolverKind | str) -> SolverId:
    """
    Return the backend a value names.

    :param value: A :class:`SolverKind`, a built-in's name, or the name of a backend in
        :data:`BACKENDS` or of a plug-in.
    :return: The :class:`SolverKind` of a built-in, else the name.
    :raises ValueError: If it names no backend (listing the known names).
    """
    if isinstance(value, SolverKind):
        return value
    if isinstance(value, str):
        try:
            return SolverKind(value)
        except ValueError:
            pass
        if value in BACKENDS or _plugin_entry_points(value):
            return value
    raise ValueError(
        f'solver must be one of {", ".join(backend_names())} (or a plug-in of entry-point group '
        f'{ENTRY_POINT_GROUP!r}), got {value!r}'
    )


def _name(solver: SolverId) -> str:
    """
    Name a backend.

    :param solver: A :class:`SolverKind` or a name.
    :return: The name.
    """
    return solver.value if isinstance(solver, SolverKind) else solver


def _factory(name: str) -> BackendFactory:
    """
    Find the factory of a backend: in :data:`BACKENDS`, else among the plug-ins.

    :param name: A name :func:`parse_solver` accepted.
    :return: The factory.
    :raises ValueError: If no backend has the name, two plug-ins claim it, or the plug-in's entry
        point fails to load.
    """
    factory = BACKENDS.get(name)
    if factory is not None:
        return factory
    points = _plugin_entry_points(name)
    if not points:
        parse_solver(name)  # raises, listing the known names
    if len(points) > 1:
        values = ', '.join(repr(point.value) for point in points)
        raise ValueError(
            f'QP backend {name!r}: {len(points)} entry points of group {ENTRY_POINT_GROUP!r} '
            f'claim the name ({values})'
        )
    point = points[0]
    try:
        loaded = point.load()
    except Exception as err:  # a plug-in's import may fail in any way
        raise ValueError(
            f'QP backend plug-in {name!r} (entry point {point.value!r} of group '
            f'{ENTRY_POINT_GROUP!r}) failed to load: {type(err).__name__}: {err}'
        ) from err
    if not callable(loaded):
        raise ValueError(
            f'QP backend plug-in {name!r}: entry point {point.value!r} is not a zero-argument '
            f'factory, got {loaded!r}'
        )
    return loaded


def _instantiate(solver: SolverId) -> QpBackend:
    """
    Create a backend, available or not.

    :param solver: A :class:`SolverKind` or a name :func:`parse_solver` accepted.
    :return: A new backend, not yet set up.
    :raises ValueError: If the factory cannot be found or raises, or builds an object that is not
        a :class:`QpBackend` or carries another name.
    """
    name = _name(solver)
    factory = _factory(name)
    try:
        backend = factory()
    except Exception as err:  # a plug-in's factory may fail in any way
        raise ValueError(
            f'QP backend {name!r}: its factory {factory!r} raised {type(err).__name__}: {err}'
        ) from err
    if not isinstance(backend, QpBackend):
        raise ValueError(
            f'QP backend {name!r}: its factory {factory!r} returned {backend!r}, which lacks '
            f'what QpBackend requires (name, available, unavailable_reason, setup, solve)'
        )
    if backend.name != name:
        raise ValueError(
            f'QP backend {name!r}: its factory {factory!r} returned a backend named '
            f'{backend.name!r}'
        )
    return backend


def create_backend(solver: SolverKind | str) -> QpBackend:
    """
    Create the backend a value names, refusing one that cannot run here.

    :param solver: A :class:`SolverKind` or a backend's name.
    :return: A new backend, not yet set up.
    :raises ValueError: If nothing has that name, its plug-in fails to load, or it is not
        available (naming it and how to install it).
    """
    backend = _instantiate(parse_solver(solver))
    if not backend.available:
        raise ValueError(
            f'QP backend {backend.name!r} is not available: {backend.unavailable_reason}'
        )
    return backend


def build_chain(
    solver: SolverKind | str, num_constraints: int, velocity_scale: float
) -> tuple[tuple[SolverId, QpBackend], ...]:
    """
    Create and set up a backend and its fallbacks (:data:`FALLBACKS`), in the order asked.

    :param solver: The backend asked first (a :class:`SolverKind` or a name); it must be
        available.
    :param num_constraints: Number of rows of every problem, >= 0.
    :param velocity_scale: Typical speed, m/s, finite and > 0.
    :return: ``(id, backend)`` pairs, the first one's first; unavailable fallbacks skipped, a
        backend listed twice kept once.
    :raises ValueError: If the first backend cannot be created (see :func:`create_backend`) or a
        fallback names no backend or cannot be created.
    """
    first = parse_solver(solver)
    chain: list[tuple[SolverId, QpBackend]] = [(first, create_backend(first))]
    for name in FALLBACKS.get(_name(first), ()):
        try:
            fallback = parse_solver(name)
        except ValueError as err:
            raise ValueError(f'FALLBACKS[{_name(first)!r}]: {err}') from err
        if any(fallback == known for known, _ in chain):
            continue
        backend = _instantiate(fallback)
        if backend.available:
            chain.append((fallback, backend))
    for _, backend in chain:
        backend.setup(num_constraints, velocity_scale)
    return tuple(chain)


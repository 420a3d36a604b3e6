"""PIQP wrapper: set up once with the fixed matrices, update the vectors per tick.

The problem is

    min 1/2 z' P z + c' z   s.t.   A z = b,   h_l <= G z <= h_u,   x_l <= z <= x_u

Every call returns a :class:`QpResult`; a solver failure is a status, never an
exception, so the control loop can act on it (shift the previous plan).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import piqp

from hil.tables import Bound, check_bounds


class QpStatus(enum.Enum):
    SOLVED = "solved"
    MAX_ITER = "max_iter"
    PRIMAL_INFEASIBLE = "primal_infeasible"
    DUAL_INFEASIBLE = "dual_infeasible"
    NUMERICS = "numerics"
    UNSOLVED = "unsolved"
    INVALID_SETTINGS = "invalid_settings"
    INVALID_INPUT = "invalid_input"  #: a NaN/Inf reached the vectors; the solver was not called


_FROM_PIQP = {
    piqp.PIQP_SOLVED: QpStatus.SOLVED,
    piqp.PIQP_MAX_ITER_REACHED: QpStatus.MAX_ITER,
    piqp.PIQP_PRIMAL_INFEASIBLE: QpStatus.PRIMAL_INFEASIBLE,
    piqp.PIQP_DUAL_INFEASIBLE: QpStatus.DUAL_INFEASIBLE,
    piqp.PIQP_NUMERICS: QpStatus.NUMERICS,
    piqp.PIQP_UNSOLVED: QpStatus.UNSOLVED,
    piqp.PIQP_INVALID_SETTINGS: QpStatus.INVALID_SETTINGS,
}


@dataclass(frozen=True)
class SolverSettings:
    """The PIQP settings we change, chosen by measurement (see README, "Solver settings").

    The QP is scaled (unit-box variables, constraint rows in units of their
    own limits, cost of order one) before it reaches PIQP, so absolute tolerances mean the same on
    every configuration.
    """

    eps_abs: float = 1e-8
    eps_rel: float = 1e-9
    max_iter: int = 50  #: the paper's run needs at most 16; a stuck solve stays near 0.4 ms
    preconditioner_iter: int = 0  #: our own scaling makes PIQP's Ruiz equilibration redundant
    compute_timings: bool = True

    def __post_init__(self) -> None:
        check_bounds(self, SOLVER_BOUNDS, "mpc.solver")


SOLVER_BOUNDS = {
    "eps_abs": Bound(1e-12, 1e-3, "of the scaled QP, whose variables are fractions of the rate limit"),
    "eps_rel": Bound(0.0, 1e-3, "of the scaled QP"),
    "max_iter": Bound(1, 500, "bounds a stuck solve to about 4 ms, inside the deadline", integer=True),
    "preconditioner_iter": Bound(0, 100, "Ruiz iterations", integer=True),
}


class QpResult(NamedTuple):
    """One solve. (A named tuple, not a dataclass: it is made on every tick.)"""

    status: QpStatus
    z: np.ndarray  #: the solution, a copy; meaningful only when ``ok``
    iterations: int
    run_time_s: float  #: PIQP's own update + solve time (0 when timings are off)

    @property
    def ok(self) -> bool:
        return self.status is QpStatus.SOLVED


class DenseQp:
    """A PIQP ``DenseSolver`` holding one problem structure.

    ``P``, ``G``, ``A`` and the variable bounds are fixed at construction; only
    ``c``, ``h_l``, ``h_u`` and ``b`` change per :meth:`solve`.
    """

    def __init__(
        self,
        P: np.ndarray,
        G: np.ndarray,
        x_l: np.ndarray,
        x_u: np.ndarray,
        A: np.ndarray | None = None,
        settings: SolverSettings = SolverSettings(),
    ) -> None:
        n = P.shape[0]
        self.n_vars = n
        self.n_ineq = G.shape[0]
        self.n_eq = 0 if A is None else A.shape[0]
        self._solver = piqp.DenseSolver()
        s = self._solver.settings
        s.eps_abs = settings.eps_abs
        s.eps_rel = settings.eps_rel
        # The duality-gap test has tolerances of its own; left at PIQP's
        # defaults (1e-8, 1e-9) it, not eps_abs, would decide when to stop.
        s.eps_duality_gap_abs = settings.eps_abs
        s.eps_duality_gap_rel = settings.eps_rel
        s.max_iter = settings.max_iter
        s.preconditioner_iter = settings.preconditioner_iter
        s.compute_timings = settings.compute_timings
        zeros_n = np.zeros(n)
        zeros_g = np.zeros(self.n_ineq)
        self._solver.setup(
            np.asfortranarray(P),
            zeros_n,
            None if A is None else np.asfortranarray(A),
            None if A is None else np.zeros(self.n_eq),
            np.asfortranarray(G),
            zeros_g,
            zeros_g,
            np.asarray(x_l, dtype=float),
            np.asarray(x_u, dtype=float),
        )

    def solve(
        self,
        c: np.ndarray,
        h_l: np.ndarray,
        h_u: np.ndarray,
        b: np.ndarray | None = None,
        *,
        inputs_checked: bool = False,
    ) -> QpResult:
        """Solve with new vectors. NaN/Inf in them gives ``INVALID_INPUT``: PIQP
        itself would silently drop a row with a NaN bound and report "solved".
        A caller that has already checked everything the vectors derive from
        passes ``inputs_checked=True`` to save the check."""
        if not inputs_checked:
            # A sum is the cheapest full NaN/Inf check: a NaN anywhere, or an Inf
            # in c or b, makes it non-finite. Bounds may be infinite (-Inf below,
            # +Inf above), and h_u - h_l stays NaN-free unless one holds a NaN.
            finite = math.isfinite(c.sum()) and (b is None or math.isfinite(b.sum()))
            if not finite or math.isnan(h_u.sum() - h_l.sum()):
                return QpResult(QpStatus.INVALID_INPUT, np.zeros(self.n_vars), 0, 0.0)
        status = _FROM_PIQP.get(self._update_and_solve(c, h_l, h_u, b), QpStatus.UNSOLVED)
        result = self._solver.result
        info = result.info
        return QpResult(status, result.x.copy(), int(info.iter), float(info.run_time))

    def _update_and_solve(self, c, h_l, h_u, b) -> int:
        """PIQP's own calls and nothing else: new vectors, solve; PIQP's status."""
        solver = self._solver
        if b is None:
            solver.update(c=c, h_l=h_l, h_u=h_u)
        else:
            solver.update(c=c, h_l=h_l, h_u=h_u, b=b)
        return solver.solve()


class QpSnapshot(NamedTuple):
    """One solved QP, copied: to solve it again, as PIQP alone (``hil bench``)."""

    qp: DenseQp
    c: np.ndarray
    h_l: np.ndarray
    h_u: np.ndarray
    b: np.ndarray | None

    def solve_again(self) -> float:
        """Solve it again with PIQP's own calls only; PIQP's own run time, s."""
        self.qp._update_and_solve(self.c, self.h_l, self.h_u, self.b)
        return float(self.qp._solver.result.info.run_time)

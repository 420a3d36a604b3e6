"""The PIQP wrapper on its own: statuses, settings, and its NaN/Inf guard.

The MPC checks its parameter vector itself and passes ``inputs_checked=True``,
so the guard of :meth:`DenseQp.solve` is for every other caller; it is kept
(and tested here) because PIQP itself drops a row with a NaN bound and may
report "solved"."""

import math

import numpy as np
import pytest

from hil.control.qp import DenseQp, QpResult, QpStatus, SolverSettings

# min 1/2 |z|^2 + c'z  s.t.  h_l <= z1 + z2 <= h_u,  -1 <= z <= 1  (and z1 - z2 = b)
P = np.eye(2)
G = np.array([[1.0, 1.0]])
BOX = np.ones(2)
A = np.array([[1.0, -1.0]])


def qp(settings=SolverSettings(), equality=False):
    return DenseQp(P, G, -BOX, BOX, A if equality else None, settings)


def vectors(c=(-0.5, -0.25), h_l=-10.0, h_u=10.0):
    return np.array(c, dtype=float), np.array([h_l]), np.array([h_u])


def test_an_unconstrained_optimum_is_solved_exactly():
    res = qp().solve(*vectors())
    assert res.status is QpStatus.SOLVED and res.ok
    np.testing.assert_allclose(res.z, [0.5, 0.25], atol=1e-7)
    assert res.iterations > 0 and res.run_time_s > 0.0


def test_an_active_row_and_an_equality_are_respected():
    res = qp(equality=True).solve(*vectors(c=(-1.0, -1.0), h_u=1.0), b=np.array([0.5]))
    assert res.ok
    np.testing.assert_allclose(res.z, [0.75, 0.25], atol=1e-6)  # z1 + z2 = 1, z1 - z2 = 0.5


def test_sizes_are_reported():
    solver = qp(equality=True)
    assert (solver.n_vars, solver.n_ineq, solver.n_eq) == (2, 1, 1)
    assert qp().n_eq == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("where", ["c", "b"])
def test_a_non_finite_cost_or_equality_is_invalid_input(bad, where):
    c, h_l, h_u = vectors()
    b = np.array([0.0])
    (c if where == "c" else b)[0] = bad
    res = qp(equality=True).solve(c, h_l, h_u, b)
    assert res.status is QpStatus.INVALID_INPUT and not res.ok
    assert res.iterations == 0 and res.run_time_s == 0.0
    np.testing.assert_array_equal(res.z, np.zeros(2))


@pytest.mark.parametrize("where", ["h_l", "h_u"])
def test_a_nan_bound_is_invalid_input(where):
    c, h_l, h_u = vectors()
    (h_l if where == "h_l" else h_u)[0] = math.nan
    assert qp().solve(c, h_l, h_u).status is QpStatus.INVALID_INPUT


def test_infinite_bounds_on_their_own_side_are_no_bound():
    c, _, _ = vectors()
    res = qp().solve(c, np.array([-math.inf]), np.array([math.inf]))
    assert res.ok
    np.testing.assert_allclose(res.z, [0.5, 0.25], atol=1e-7)


def test_checked_inputs_skip_the_guard():
    # The caller vouches for the vectors: the solver runs (and here solves).
    res = qp().solve(*vectors(), inputs_checked=True)
    assert res.ok and res.iterations > 0


def test_the_iteration_limit_is_a_status():
    res = qp(SolverSettings(max_iter=1)).solve(*vectors())
    assert res.status is QpStatus.MAX_ITER and not res.ok


def test_an_infeasible_problem_is_a_status_not_an_exception():
    res = qp().solve(*vectors(h_l=3.0, h_u=4.0))  # z1 + z2 >= 3 with |z| <= 1
    assert res.status is QpStatus.PRIMAL_INFEASIBLE and not res.ok


def test_solutions_are_copies():
    solver = qp()
    first = solver.solve(*vectors())
    kept = first.z.copy()
    solver.solve(*vectors(c=(0.3, 0.3)))
    np.testing.assert_array_equal(first.z, kept)


def test_settings_reach_piqp():
    settings = SolverSettings(eps_abs=1e-6, eps_rel=1e-7, max_iter=17, preconditioner_iter=2, compute_timings=False)
    s = qp(settings)._solver.settings  # PIQP's own: what it was told
    assert (s.eps_abs, s.eps_rel, s.max_iter, s.preconditioner_iter) == (1e-6, 1e-7, 17, 2)
    # The duality-gap test follows eps_abs/eps_rel, or it would decide when to stop.
    assert (s.eps_duality_gap_abs, s.eps_duality_gap_rel) == (1e-6, 1e-7)
    assert s.compute_timings is False
    assert qp(settings).solve(*vectors()).run_time_s == 0.0


def test_default_settings_are_the_measured_ones():
    assert SolverSettings() == SolverSettings(
        eps_abs=1e-8, eps_rel=1e-9, max_iter=50, preconditioner_iter=0, compute_timings=True
    )


@pytest.mark.parametrize(
    "kwargs", [dict(eps_abs=1e-12), dict(eps_rel=0.0), dict(max_iter=1), dict(preconditioner_iter=0)]
)
def test_solver_settings_at_their_bounds_are_accepted(kwargs):
    SolverSettings(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(eps_abs=0.0), "eps_abs"),
        (dict(eps_abs=math.nan), "eps_abs"),
        (dict(eps_rel=-1e-12), "eps_rel"),
        (dict(max_iter=0), "max_iter"),
        (dict(max_iter=5.0), "max_iter"),
        (dict(preconditioner_iter=-1), "preconditioner_iter"),
        (dict(preconditioner_iter=1.0), "preconditioner_iter"),
    ],
)
def test_bad_solver_settings_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SolverSettings(**kwargs)


def test_a_result_is_ok_only_when_solved():
    z = np.zeros(2)
    assert [QpResult(s, z, 0, 0.0).ok for s in QpStatus] == [s is QpStatus.SOLVED for s in QpStatus]

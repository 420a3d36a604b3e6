"""The MPC's configuration, its diagnostics and what a tick returns when the QP
does not solve. Nothing here depends on how many variables or rows the QP
handed to PIQP has."""

import dataclasses
import math

import numpy as np
import pytest

from hil.control.mpc import Mpc, MpcConfig, condense
from hil.control.prediction import Horizon, lift
from hil.control.presets import PAPER_CASES
from hil.control.qp import QpStatus, SolverSettings

H_A = Horizon(8, 4, 3)


def mpc_for(fine_model, config):
    return Mpc(condense(lift(fine_model, config.horizon), config))


def tick_inputs(horizon, offset=0.3):
    x = np.array([offset, 0.0, 0.0, 0.0])
    ref = np.zeros((horizon.n_points, 3))
    return x, 0.001, ref


def test_defaults_are_the_papers_case():
    c = MpcConfig(horizon=H_A)
    assert c.q_diag == (50.0, 13.0, 1.0) and c.r == 200.0
    assert c.y_min == (-4.0, -0.3, -0.3) and c.y_max == (4.0, 0.3, 0.3)
    assert (c.u_max_rad, c.rate_max_rps, c.dt_s, c.terminal) == (0.007, 0.07, 0.01, False)
    assert c.du_max_rad == pytest.approx(0.0007) and c.a_lat_max_mps2 == math.inf
    assert c.solver == SolverSettings()


def test_vectors_are_stored_as_tuples_of_floats_and_checked_for_length():
    c = MpcConfig(horizon=H_A, q_diag=np.array([1, 2, 3]), y_min=[-1, -0.1, -0.2], y_max=np.array([1, 0.1, 0.2]))
    assert c.q_diag == (1.0, 2.0, 3.0) and c.y_min == (-1.0, -0.1, -0.2) and c.y_max == (1.0, 0.1, 0.2)
    assert all(type(v) is float for v in c.q_diag + c.y_min + c.y_max)
    for name in ("q_diag", "y_min", "y_max"):
        with pytest.raises(ValueError, match=name):
            MpcConfig(horizon=H_A, **{name: (1.0, 2.0)})


def test_weights_at_their_bounds():
    assert MpcConfig(horizon=H_A, q_diag=(0.0, 0.0, 0.0)).q_diag == (0.0, 0.0, 0.0)  # zero weight is allowed
    assert MpcConfig(horizon=H_A, r=0.5).r == 0.5
    with pytest.raises(ValueError, match="q_diag"):
        MpcConfig(horizon=H_A, q_diag=(-1e-9, 1.0, 1.0))
    with pytest.raises(ValueError, match="mpc.r"):
        MpcConfig(horizon=H_A, r=0.0)


def test_horizon_length_in_seconds():
    assert MpcConfig(horizon=H_A).horizon_s == pytest.approx((8 + 4 * 3) * 0.01)
    assert MpcConfig(horizon=Horizon(5), dt_s=0.02).horizon_s == pytest.approx(0.1)


def test_the_papers_constraint_count_eq_11():
    # Output, input and rate limits, each one-sided, plus three terminal equalities:
    # the paper's count of rows of G dU <= b, whatever the solver is handed.
    assert MpcConfig(horizon=H_A).n_constraints == 2 * (3 * 12 + 12 + 12) == 120
    assert MpcConfig(horizon=Horizon(5), terminal=True).n_constraints == 2 * (3 * 5 + 5 + 5) + 3


def test_the_physical_qp_is_the_condensed_qp_of_eq_12(fine_model, rng):
    config = PAPER_CASES["A"]
    lifted = lift(fine_model, config.horizon)
    qp = condense(lifted, config)
    npts = config.horizon.n_points
    x, u_prev, psi = rng.normal(size=4) * 0.1, 0.002, 0.01
    ref = rng.normal(size=3 * npts) * 0.1
    q = np.diag(np.tile(config.q_diag, npts))
    free = lifted.Psi @ x + lifted.Gamma * u_prev + lifted.Xi * psi
    H = 2 * (lifted.Theta.T @ q @ lifted.Theta + config.r * np.eye(npts))
    f = -2 * lifted.Theta.T @ q @ (ref - free)
    H_qp, f_qp, G, h_l, h_u, du_max = qp.physical(np.concatenate([x, [u_prev, psi], ref]))
    np.testing.assert_allclose(H_qp, H, rtol=1e-12)
    np.testing.assert_allclose(f_qp, f, rtol=1e-9, atol=1e-9 * np.abs(f).max())
    np.testing.assert_allclose(G[: 3 * npts], lifted.Theta, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(h_u[: 3 * npts], np.tile(config.y_max, npts) - free, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(h_l[3 * npts :], -config.u_max_rad - u_prev, rtol=1e-9)
    assert du_max == config.du_max_rad


def test_a_lower_output_bound_of_zero_without_an_upper_one_is_a_usable_row(fine_model):
    config = dataclasses.replace(
        PAPER_CASES["A"], y_min=(0.0, -0.3, -0.3), y_max=(math.inf, 0.3, 0.3)
    )  # e_yL >= 0: no finite magnitude to scale that row by
    mpc = mpc_for(fine_model, config)
    sol = mpc.solve(*tick_inputs(config.horizon))
    assert sol.ok and np.isfinite(sol.du).all()


@pytest.mark.parametrize("matrix", ["Theta", "Psi"])  # Psi reaches only W; Theta also P and G
def test_non_finite_model_matrices_are_refused_at_build_time(fine_model, matrix):
    lifted = lift(fine_model, H_A)
    broken = getattr(lifted, matrix).copy()
    broken[0, 0] = math.inf
    with np.errstate(all="ignore"), pytest.raises(ValueError, match="non-finite"):
        condense(dataclasses.replace(lifted, **{matrix: broken}), MpcConfig(horizon=H_A))


def test_the_solver_knows_its_horizon(fine_model):
    assert mpc_for(fine_model, PAPER_CASES["A"]).horizon == PAPER_CASES["A"].horizon


@pytest.mark.parametrize("terminal", [False, True])
def test_last_vectors_reproduce_the_last_solve(fine_model, terminal):
    config = dataclasses.replace(PAPER_CASES["A"], terminal=terminal)
    mpc = mpc_for(fine_model, config)
    sol = mpc.solve(*tick_inputs(config.horizon, offset=0.0))  # centred, steering 0.001 rad: feasible
    assert sol.status is QpStatus.SOLVED and np.abs(sol.du).max() > 1e-4
    snapshot = mpc.last_qp()
    assert (snapshot.b is not None) is terminal
    if terminal:
        assert snapshot.b.shape == (3,)  # y at the last point = r there: one equality per output
    assert snapshot.solve_again() > 0.0
    z = snapshot.qp.solve(snapshot.c, snapshot.h_l, snapshot.h_u, snapshot.b).z
    np.testing.assert_allclose(z[: len(sol.du)] * config.du_max_rad, sol.du, atol=1e-9)
    snapshot.c[:] = np.nan  # copies: the solver's own buffers are untouched
    assert mpc.solve(*tick_inputs(config.horizon, offset=0.0)).status is QpStatus.SOLVED


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_non_finite_tick_costs_nothing(fine_model, bad):
    mpc = mpc_for(fine_model, PAPER_CASES["A"])
    x, u_prev, ref = tick_inputs(H_A)
    x[1] = bad
    sol = mpc.solve(x, u_prev, ref)
    assert sol.status is QpStatus.INVALID_INPUT and not sol.ok
    assert sol.iterations == 0 and sol.solve_time_s == 0.0 and sol.u0 == u_prev
    np.testing.assert_array_equal(sol.du, np.zeros(H_A.n_points))


def test_a_qp_that_does_not_solve_plans_nothing_and_keeps_u_prev(fine_model):
    config = dataclasses.replace(PAPER_CASES["A"], solver=SolverSettings(max_iter=1))
    sol = mpc_for(fine_model, config).solve(*tick_inputs(config.horizon))
    assert sol.status is QpStatus.MAX_ITER and not sol.ok and not sol.relaxed
    np.testing.assert_array_equal(sol.du, np.zeros(config.horizon.n_points))
    assert sol.u0 == 0.001 and sol.iterations >= 1


def test_a_relaxed_tick_reports_the_iterations_of_both_qps(fine_model):
    # A terminal constraint no rate-limited plan can meet: 1 m off at the end of 0.2 s.
    terminal = dataclasses.replace(PAPER_CASES["A"], terminal=True)
    plain = dataclasses.replace(PAPER_CASES["A"], terminal=False)
    x, u_prev, ref = tick_inputs(terminal.horizon, offset=1.0)
    mpc = mpc_for(fine_model, terminal)
    sol = mpc.solve(x, u_prev, ref)
    assert sol.relaxed and sol.ok and sol.status is not QpStatus.SOLVED
    snapshot = mpc.last_qp()
    first = snapshot.qp.solve(snapshot.c, snapshot.h_l, snapshot.h_u, snapshot.b).iterations
    alone = mpc_for(fine_model, plain).solve(x, u_prev, ref)
    assert alone.ok
    np.testing.assert_allclose(sol.du, alone.du, atol=1e-9)  # the relaxation is the QP without the terminal rows
    assert sol.iterations == first + alone.iterations
    assert sol.solve_time_s > 0.0


def test_the_foreseen_error_is_the_largest_lateral_error_of_the_plans_own_prediction(fine_model):
    config = PAPER_CASES["A"]
    mpc = mpc_for(fine_model, config)
    x, u_prev, ref = tick_inputs(config.horizon, offset=0.3)
    ref[:, 0] = 0.05  # a reference off the lane centre: the error is against it, not against 0
    sol = mpc.solve(x, u_prev, ref, 0.02)
    assert sol.ok
    lifted = lift(fine_model, config.horizon)
    y = lifted.predict(x, sol.du, u_prev, 0.02)
    expected = np.max(np.abs(y[:, 0] - ref[:, 0]))
    assert mpc.foreseen_error(x, u_prev, ref, sol.du, 0.02) == pytest.approx(expected, abs=1e-12)
    assert expected > 0.2  # 0.3 m off at the start: the plan cannot close it at once
    assert mpc.foreseen_error(x, u_prev, ref.ravel(), sol.du, 0.02) == pytest.approx(expected, abs=1e-12)
    x[0] = math.nan
    assert mpc.foreseen_error(x, u_prev, ref, sol.du, 0.02) == math.inf

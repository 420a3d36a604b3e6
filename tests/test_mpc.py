import math
from dataclasses import replace

import numpy as np
import pytest
import quadprog

from hil.control.mpc import Mpc, MpcConfig, Plan, condense
from hil.control.prediction import Horizon, lift
from hil.control.presets import PAPER_CASES
from hil.control.qp import DenseQp, QpStatus

# The increments are up to 7e-4 rad. With constraints active the cost is very
# flat along some directions: two exact answers may differ by ~4e-7 rad while
# their costs agree to 1e-9 (relative), so the increments are compared loosely
# and the cost tightly.
TOL_DU = 1e-6  # rad
TOL_COST_REL = 1e-7


def reference_qp(lifted, cfg, x, u_prev, ref, q=0.0):
    """The QP of eqs. 4-12 written out in physical units, independently of `condense`:
    returns (H, f, C, b, meq) for quadprog (C' dU >= b, the first meq rows equalities)."""
    npts = lifted.horizon.n_points
    qd = np.tile(cfg.q_diag, npts)
    Th = lifted.Theta
    free = lifted.Psi @ x + lifted.Gamma * u_prev + lifted.Xi * q
    H = 2 * (Th.T @ np.diag(qd) @ Th + cfg.r * np.eye(npts))
    f = -2 * Th.T @ np.diag(qd) @ (np.ravel(ref) - free)
    Lt = np.tril(np.ones((npts, npts)))
    rows = [Th, -Th, Lt, -Lt, np.eye(npts), -np.eye(npts)]
    rhs = [
        np.tile(cfg.y_min, npts) - free,
        free - np.tile(cfg.y_max, npts),
        np.full(npts, -cfg.u_max_rad - u_prev),
        np.full(npts, u_prev - cfg.u_max_rad),
        np.full(npts, -cfg.du_max_rad),
        np.full(npts, -cfg.du_max_rad),
    ]
    meq = 0
    if cfg.terminal:
        rows.insert(0, Th[-3:])
        rhs.insert(0, np.ravel(ref)[-3:] - free[-3:])
        meq = 3
    return H, f, np.vstack(rows).T, np.concatenate(rhs), meq


def constraint_violation(lifted, cfg, x, u_prev, ref, du):
    """Largest violation of any constraint, in units of that constraint's bound."""
    npts = lifted.horizon.n_points
    y = (lifted.Psi @ x + lifted.Theta @ du + lifted.Gamma * u_prev).reshape(npts, 3)
    u = u_prev + np.cumsum(du)
    worst = max(
        np.max((y - cfg.y_max) / np.array(cfg.y_max)),
        np.max((np.array(cfg.y_min) - y) / np.abs(cfg.y_min)),
        np.max((np.abs(u) - cfg.u_max_rad) / cfg.u_max_rad),
        np.max((np.abs(du) - cfg.du_max_rad) / cfg.du_max_rad),
    )
    if cfg.terminal:
        worst = max(worst, np.max(np.abs(y[-1] - np.reshape(ref, (npts, 3))[-1])))
    return worst


def random_tick(rng, horizon, scale):
    x = rng.normal(size=4) * np.array([0.3, 0.2, 0.02, 0.02]) * scale
    ref = np.zeros((horizon.n_points, 3))
    ref[:, 0] = rng.normal() * 0.3 * scale
    ref[:, 1] = rng.normal() * 0.01 * scale
    u_prev = rng.uniform(-0.006, 0.006) * min(scale, 1.0)
    return x, float(u_prev), ref


CONFIGS = {
    "A": PAPER_CASES["A"],
    "B": PAPER_CASES["B"],
    "C": PAPER_CASES["C"],
    "tight_outputs": replace(PAPER_CASES["A"], y_min=(-0.6, -0.05, -0.03), y_max=(0.6, 0.05, 0.03)),
    "odd_horizon": replace(PAPER_CASES["A"], horizon=Horizon(3, 6, 4)),
}


@pytest.mark.parametrize("name", CONFIGS)
def test_piqp_agrees_with_an_active_set_solver(fine_model, rng, name):
    cfg = CONFIGS[name]
    lifted = lift(fine_model, cfg.horizon)
    mpc = Mpc(condense(lifted, cfg))
    n_active = n_free = n_infeasible = 0
    for i in range(150):
        scale = [0.003, 1.0, 4.0][i % 3]
        x, u_prev, ref = random_tick(rng, cfg.horizon, scale)
        sol = mpc.solve(x, u_prev, ref)
        H, f, C, b, meq = reference_qp(lifted, cfg, x, u_prev, ref)
        try:
            du_ref, _, _, _, multipliers, _ = quadprog.solve_qp(H, -f, C, b, meq)
        except ValueError:  # quadprog: "constraints are inconsistent, no solution"
            # No plan keeps every limit: the soft QP gives the one that leaves
            # the output limits least, by what it reports, within the rate box.
            n_infeasible += 1
            assert sol.status is not QpStatus.SOLVED
            assert sol.ok and sol.softened and sol.output_slack > 1e-6
            assert constraint_violation(lifted, cfg, x, u_prev, ref, sol.du) <= sol.output_slack + 1e-6
            assert np.abs(sol.du).max() <= cfg.du_max_rad + 1e-9  # the rate box stays hard
            continue
        assert not sol.softened
        assert sol.ok, sol.status
        np.testing.assert_allclose(sol.du, du_ref, atol=TOL_DU)
        assert sol.u0 == pytest.approx(u_prev + du_ref[0], abs=TOL_DU)
        cost, cost_ref = (0.5 * du @ H @ du + f @ du for du in (sol.du, du_ref))
        assert cost == pytest.approx(cost_ref, rel=TOL_COST_REL, abs=1e-12)
        assert constraint_violation(lifted, cfg, x, u_prev, ref, sol.du) < 1e-6
        if np.any(multipliers[meq:] > 1e-12):
            n_active += 1
        else:
            n_free += 1
    # The sample must exercise both regimes, or the test proves less than it says.
    assert n_active >= 30 and n_free >= 30, (n_active, n_free, n_infeasible)


def soft_solve(qp, x, u_prev, ref):
    """The soft QP of ``qp`` solved on its own (the Mpc only solves it when the hard one fails)."""
    soft = qp.soft
    solver = DenseQp(soft.P, soft.G, soft.v_lo, soft.v_hi, None, qp.config.solver)
    p = np.concatenate([x, [u_prev, 0.0], np.ravel(ref)])
    w = qp.W @ p
    n, ng = qp.n_vars, qp.G.shape[0]
    g = w[n : n + ng][soft.rows]
    res = solver.solve(np.concatenate([w[:n], soft.c_slack]), soft.lo + g, soft.hi + g)
    assert res.ok, res.status
    return res.z[:n] * qp.du_scale, res.z[n:]


@pytest.mark.parametrize("name", ["A", "tight_outputs"])
def test_the_soft_qp_equals_the_hard_one_where_that_one_is_feasible(fine_model, rng, name):
    # The exact penalty: softening changes nothing as long as every limit can be kept.
    cfg = CONFIGS[name]
    lifted = lift(fine_model, cfg.horizon)
    qp = condense(lifted, cfg)
    mpc = Mpc(qp)
    compared = 0
    for i in range(90):
        x, u_prev, ref = random_tick(rng, cfg.horizon, [0.003, 1.0, 4.0][i % 3])
        sol = mpc.solve(x, u_prev, ref)
        if sol.softened:
            continue
        du_soft, slacks = soft_solve(qp, x, u_prev, ref)
        np.testing.assert_allclose(du_soft, sol.du, atol=TOL_DU)
        assert np.all(slacks < 1e-6)
        compared += 1
    assert compared >= 40


def test_a_previous_input_beyond_its_limit_still_gets_a_plan_back_inside(fine_model):
    # The driver held the wheel at 0.05 rad before engaging: no plan can keep
    # |u| <= 0.007 at once under the rate limit, yet there must be a plan.
    cfg = PAPER_CASES["A"]
    mpc = Mpc(condense(lift(fine_model, cfg.horizon), cfg))
    sol = mpc.solve(np.zeros(4), 0.05, np.zeros((12, 3)))
    assert sol.ok and sol.softened
    u = 0.05 + np.cumsum(sol.du)
    assert np.all(np.diff(np.concatenate([[0.05], u])) <= 1e-9)  # heading back, as fast as the rate allows
    np.testing.assert_allclose(sol.du[:8], -cfg.du_max_rad, atol=1e-7)  # the near steps: full rate


def test_terminal_constraint_holds_when_feasible(fine_model, rng):
    cfg = PAPER_CASES["A_terminal"]
    lifted = lift(fine_model, cfg.horizon)
    mpc = Mpc(condense(lifted, cfg))
    solved = 0
    for _ in range(100):
        # Reaching the reference exactly in 0.2 s is only possible from close by.
        x, u_prev, ref = random_tick(rng, cfg.horizon, 0.0003)
        sol = mpc.solve(x, u_prev, ref)
        H, f, C, b, meq = reference_qp(lifted, cfg, x, u_prev, ref)
        try:
            du_ref = quadprog.solve_qp(H, -f, C, b, meq)[0]
        except ValueError:
            assert sol.status is not QpStatus.SOLVED
            continue
        assert sol.status is QpStatus.SOLVED and not sol.relaxed
        np.testing.assert_allclose(sol.du, du_ref, atol=TOL_DU)
        y_last = lifted.predict(x, sol.du, u_prev)[-1]
        np.testing.assert_allclose(y_last, ref[-1], atol=1e-6)
        solved += 1
    assert solved >= 50


def test_infeasible_terminal_constraint_falls_back_to_the_relaxed_qp(fine_model):
    cfg = PAPER_CASES["A_terminal"]
    lifted = lift(fine_model, cfg.horizon)
    mpc = Mpc(condense(lifted, cfg))
    plain = Mpc(condense(lifted, replace(cfg, terminal=False)))
    ref = np.zeros((12, 3))
    ref[:, 0] = 2.0  # two metres away in 0.2 s under a 0.0007 rad/step rate limit: unreachable
    sol = mpc.solve(np.zeros(4), 0.0, ref)
    assert sol.status is QpStatus.PRIMAL_INFEASIBLE
    assert sol.relaxed and sol.ok
    np.testing.assert_allclose(sol.du, plain.solve(np.zeros(4), 0.0, ref).du, atol=TOL_DU)


def unconstrained_gain(lifted, cfg):
    """du = K p with p = [x, u_prev, psi_dot_d, r~]: the minimiser of eq. 12 without constraints."""
    npts = lifted.horizon.n_points
    Q = np.diag(np.tile(cfg.q_diag, npts))
    Th = lifted.Theta
    H = 2 * (Th.T @ Q @ Th + cfg.r * np.eye(npts))
    track = np.hstack([-lifted.Psi, -lifted.Gamma[:, None], -lifted.Xi[:, None], np.eye(3 * npts)])
    return np.linalg.solve(H, 2 * Th.T @ Q @ track)


@pytest.mark.parametrize("name", ["A", "B", "C"])
def test_solution_without_active_constraints_is_the_unconstrained_gain(fine_model, rng, name):
    cfg = CONFIGS[name]
    lifted = lift(fine_model, cfg.horizon)
    mpc = Mpc(condense(lifted, cfg))
    K = unconstrained_gain(lifted, cfg)
    checked = 0
    for _ in range(50):
        x, u_prev, ref = random_tick(rng, cfg.horizon, 0.002)
        q = rng.normal() * 1e-3
        du_free = K @ np.concatenate([x, [u_prev, q], ref.ravel()])
        if np.abs(du_free).max() > 0.9 * cfg.du_max_rad:
            continue
        sol = mpc.solve(x, u_prev, ref, q)
        np.testing.assert_allclose(sol.du, du_free, atol=1e-9)
        checked += 1
    assert checked >= 40


def test_curvature_enters_through_xi(fine_model):
    cfg = PAPER_CASES["A"]
    lifted = lift(fine_model, cfg.horizon)
    mpc = Mpc(condense(lifted, cfg))
    # On a left curve (psi_dot_d > 0) at zero error the car has to steer left.
    sol = mpc.solve(np.zeros(4), 0.0, np.zeros((12, 3)), psi_dot_d=0.01)
    assert sol.ok and sol.u0 > 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_measurement_is_a_status_not_an_exception(fine_model, bad):
    cfg = PAPER_CASES["A"]
    mpc = Mpc(condense(lift(fine_model, cfg.horizon), cfg))
    sol = mpc.solve(np.array([0.1, bad, 0.0, 0.0]), 0.001, np.zeros((12, 3)))
    assert sol.status is QpStatus.INVALID_INPUT and not sol.ok
    assert sol.u0 == 0.001 and np.all(sol.du == 0)
    # The solver is still usable afterwards.
    assert mpc.solve(np.zeros(4), 0.0, np.zeros((12, 3))).ok


def test_solutions_do_not_alias_solver_memory(fine_model):
    cfg = PAPER_CASES["A"]
    mpc = Mpc(condense(lift(fine_model, cfg.horizon), cfg))
    first = mpc.solve(np.array([0.2, 0, 0, 0]), 0.0, np.zeros((12, 3)))
    kept = first.du.copy()
    mpc.solve(np.array([-0.2, 0, 0, 0]), 0.0, np.zeros((12, 3)))
    np.testing.assert_array_equal(first.du, kept)


def test_scaled_qp_is_well_conditioned(fine_model):
    # The point of the scaling: PIQP sees numbers of order one.
    qp = condense(lift(fine_model, Horizon(8, 4, 3)), PAPER_CASES["A"])
    assert np.mean(np.diag(qp.P)) == pytest.approx(1.0)
    np.testing.assert_allclose(qp.hi, 1.0)  # every row in units of its own limit
    np.testing.assert_allclose(qp.lo, -1.0)
    assert np.abs(qp.H).max() > 1e3  # ...whereas the physical H is not


def test_an_output_without_limits_has_no_rows(fine_model, capfd):
    cfg = replace(PAPER_CASES["A"], y_min=(-4.0, -math.inf, -0.3), y_max=(4.0, math.inf, 0.3))
    qp = condense(lift(fine_model, cfg.horizon), cfg)
    assert qp.G.shape[0] == 2 * 12 + 12  # e_yL and psi_dot rows, then input rows
    sol = Mpc(qp).solve(np.array([0.5, 0.0, 0.0, 0.0]), 0.0, np.zeros((12, 3)))
    assert sol.ok
    assert capfd.readouterr().out == ""  # PIQP had nothing to warn about


def test_a_one_sided_output_limit_is_scaled_to_its_finite_side(fine_model):
    cfg = replace(PAPER_CASES["A"], y_min=(-math.inf, -0.3, -0.3), y_max=(2.0, 0.3, 0.3))
    qp = condense(lift(fine_model, cfg.horizon), cfg)
    np.testing.assert_allclose(qp.hi[0:36:3], 1.0)
    assert np.all(np.isneginf(qp.lo[0:36:3]))
    x = np.array([1.9, 0.0, 0.0, 0.0])
    ref = np.zeros((12, 3))
    ref[:, 0] = 3.0  # asks for more than the limit allows
    sol = Mpc(qp).solve(x, 0.0, ref)
    y = qp.lifted.predict(x, sol.du, 0.0)
    assert sol.ok and y[:, 0].max() <= 2.0 + 1e-6


def test_shifted_plan_reads_the_input_in_force():
    plan = Plan(Horizon(8, 4, 3), u_prev=0.001, du=np.full(12, 1e-4))
    assert plan.input_at(0) == pytest.approx(0.0011)
    assert plan.input_at(7) == pytest.approx(0.0018)
    assert plan.input_at(10) == pytest.approx(0.0019)
    assert plan.input_at(99) == pytest.approx(0.0022)  # held beyond the plan


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(r=0.0), r"mpc.r must be in 0.001..1e\+06"),
        (dict(q_diag=(1.0, 2.0)), "mpc.q_diag must have 3 entries"),
        (dict(q_diag=(1.0, -2.0, 1.0)), r"mpc.q_diag must be in 0..1e\+06"),
        (dict(y_min=(4.0, -0.3, -0.3)), "mpc.y_min must be below mpc.y_max"),
        (dict(u_max_rad=0.0), "mpc.u_max_rad must be in"),
        (dict(rate_max_rps=math.nan), "mpc.rate_max_rps must be in"),
        (dict(dt_s=-0.01), "mpc.dt_s must be in"),
    ],
)
def test_bad_mpc_configuration_is_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MpcConfig(horizon=Horizon(8, 4, 3), **kwargs)


def test_condense_rejects_a_mismatched_horizon(fine_model):
    with pytest.raises(ValueError, match="different horizons"):
        condense(lift(fine_model, Horizon(12)), PAPER_CASES["A"])

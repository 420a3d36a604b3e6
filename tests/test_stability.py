"""The MPC's unconstrained linear law and the closed loop it makes: the
groundwork of `hil check` (issue "Stable wherever it may drive")."""

import numpy as np
import pytest

from hil.control.model import discretise, lateral_error_model
from hil.control.mpc import Mpc, condense
from hil.control.prediction import lift
from hil.control.presets import PAPER_CASES
from hil.control.stability import closed_loop, spectral_radius, tolerated_dead_steps, unconstrained_law
from hil.control.vehicle import SEDAN


def build(case: str, speed: float):
    cfg = PAPER_CASES[case]
    model = discretise(lateral_error_model(SEDAN, speed, 10.0), cfg.dt_s)
    return model, condense(lift(model, cfg.horizon), cfg)


@pytest.mark.parametrize("case", ["A", "B", "C"])
def test_the_law_is_the_qp_solution_where_no_limit_is_active(case):
    model, qp = build(case, 30.0)
    mpc, rng = Mpc(qp), np.random.default_rng(3)
    law = unconstrained_law(qp)
    for _ in range(20):
        x, u_prev = rng.normal(size=4) * 1e-4, rng.normal() * 1e-4
        ref = rng.normal(size=3 * qp.n_vars) * 1e-4
        sol = mpc.solve(x, u_prev, ref)
        assert sol.ok and not sol.softened
        p = np.concatenate([x, [u_prev, 0.0], ref])
        assert law @ p == pytest.approx(sol.du[0], rel=1e-6, abs=1e-12)


@pytest.mark.parametrize("dead", [0, 1, 2, 5])
def test_the_closed_loop_matrix_is_the_loop_stepped_by_hand(dead):
    model, qp = build("A", 20.0)
    law = unconstrained_law(qp)
    a = closed_loop(model, law, dead)
    rng = np.random.default_rng(dead)
    x, u_prev = rng.normal(size=4), rng.normal()
    in_flight = list(rng.normal(size=max(dead - 1, 0)))  # u(k-2), ..., u(k-d)
    history = [u_prev, *in_flight]  # u(k-1), u(k-2), ...
    s = np.concatenate([x, history]) if dead > 1 else np.concatenate([x, [u_prev]])
    for _ in range(5):
        p = np.concatenate([x, [history[0], 0.0], np.zeros(3 * qp.n_vars)])
        u = history[0] + law @ p
        applied = u if dead == 0 else history[dead - 1]
        x = model.Phi @ x + model.Gamma2 * applied
        history = [u, *history][: max(dead, 1)]
        s = a @ s
        assert np.allclose(s, np.concatenate([x, history]), atol=1e-12)


def test_the_papers_presets_are_stable_unconstrained_and_tolerate_a_dead_time():
    for speed in (5.0, 10.0, 20.0, 30.0, 40.0):
        model, qp = build("A", speed)
        law = unconstrained_law(qp)
        assert spectral_radius(closed_loop(model, law)) < 1.0
        assert tolerated_dead_steps(model, law) >= 2
        assert spectral_radius(closed_loop(model, law, 40)) > 1.0  # a long enough delay does break it

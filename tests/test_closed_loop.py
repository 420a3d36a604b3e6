import numpy as np
import pytest

from hil.control.presets import PAPER_CASES
from hil.control.qp import QpStatus
from hil.tools.closed_loop import PAPER_EXPERIMENT, case_summary, saturated_intervals, simulate


@pytest.fixture(scope="module")
def case_a():
    return simulate(PAPER_EXPERIMENT, PAPER_CASES["A"])


def test_case_a_tracks_the_double_lane_change(case_a):
    s = case_summary(PAPER_CASES["A"], case_a)
    assert s["qp_failures"] == 0
    assert s["rms_eyL_error_m"] < 0.05
    assert s["max_eyL_error_m"] < 0.2
    # It ends in the target lane, settled.
    assert case_a.y[-1, 0] == pytest.approx(-3.5, abs=1e-3)


def test_limits_hold_on_every_tick(case_a):
    cfg = PAPER_CASES["A"]
    assert np.abs(case_a.u).max() <= cfg.u_max_rad + 1e-15
    assert np.abs(case_a.du).max() <= cfg.du_max_rad + 1e-15


def test_steer_saturates_when_the_paper_says(case_a):
    # Paper sec. 4: saturated during about 20.5-22.5 s and 23-26 s.
    intervals = saturated_intervals(case_a.t, case_a.u, PAPER_CASES["A"].u_max_rad)
    assert len(intervals) == 2
    (a0, a1), (b0, b1) = intervals
    assert 20.0 < a0 < 21.0 and 21.5 < a1 < 22.5
    assert 23.0 < b0 < 23.7 and 24.5 < b1 < 26.0


def test_terminal_case_is_stable_and_reports_its_relaxations():
    cfg = PAPER_CASES["A_terminal"]
    traj = simulate(PAPER_EXPERIMENT, cfg)
    s = case_summary(cfg, traj)
    assert s["qp_failures"] == 0
    assert s["terminal_infeasible"] == int(traj.relaxed.sum()) > 0
    assert s["qp_status_counts"]["solved"] + s["terminal_infeasible"] == len(traj.t)
    assert s["rms_eyL_error_m"] < 0.05


def test_a_failing_solver_shifts_the_previous_plan(monkeypatch):
    # From 10 s on every QP fails: the controller reads the last plan as it
    # ages, then holds its last input, within the limits on every tick.
    import hil.control.mpc

    cfg = PAPER_CASES["A"]
    real_solve = hil.control.mpc.Mpc.solve
    calls = {"n": 0}

    def flaky(self, x, u_prev, reference, psi_dot_d=0.0):
        calls["n"] += 1
        sol = real_solve(self, x, u_prev, reference, psi_dot_d)
        if calls["n"] > 1005:
            return hil.control.mpc.MpcSolution(QpStatus.NUMERICS, np.zeros(12), u_prev, 50, 0.0)
        return sol

    monkeypatch.setattr(hil.control.mpc.Mpc, "solve", flaky)
    traj = simulate(PAPER_EXPERIMENT, cfg)
    s = case_summary(cfg, traj)
    assert s["qp_failures"] == len(traj.t) - 1005
    assert np.abs(traj.u).max() <= cfg.u_max_rad and np.abs(traj.du).max() <= cfg.du_max_rad + 1e-15
    assert np.all(traj.u[1005 + 20 :] == traj.u[1005 + 20])  # held once the plan ran out


def test_clock_is_injected_not_read():
    ticks = iter(range(0, 10**12, 1000))
    traj = simulate(PAPER_EXPERIMENT, PAPER_CASES["B"], clock_ns=lambda: next(ticks))
    np.testing.assert_allclose(traj.cycle_s, 1e-6)


@pytest.mark.parametrize(
    ("u", "expected"),
    [
        ([0, 0, 0], []),
        ([7e-3, 7e-3, 0, 0], [[0.0, 0.01]]),
        ([0, -6.9995e-3, 0, 7e-3], [[0.01, 0.01], [0.03, 0.03]]),
        ([0, -6.998e-3, 0], []),
    ],
)
def test_saturated_intervals(u, expected):
    t = np.arange(len(u)) * 0.01
    got = saturated_intervals(t, np.array(u), 7e-3)
    assert len(got) == len(expected)
    np.testing.assert_allclose(np.reshape(got, (-1, 2)), np.reshape(expected, (-1, 2)))

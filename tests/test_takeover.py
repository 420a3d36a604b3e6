"""CTRL_STATUS.Limited when the car cannot follow: a steer held at its limit,
a car far off its reference. The HMI's take-over request."""

import logging
import math

import pytest

from hil.control.shaping import SteerLimits
from hil.control.vehicle import SEDAN
from hil.supervisor.requests import FORESEEN_ERROR_M, HOLD_S, SATURATED_S, TRACKING_ERROR_M, LateralRequests
from hil.tools.pairing import run_pair
from hil.wire import frames as F
from plant.road import Segment
from plant.scenario import BUILTIN, Scenario

LIMITS = SteerLimits(0.007, 0.07, 4.0)


def requests() -> LateralRequests:
    return LateralRequests(SEDAN, LIMITS, 5.0)


def test_a_steer_at_its_limit_for_the_set_time_is_a_reason_and_a_shorter_one_is_not():
    r = requests()
    t = 0.0
    while t < SATURATED_S - 0.011:
        assert r.following(t, 0.007, 0.0, False) == ""
        t += 0.01
    assert r.following(t + 0.02, -0.007, 0.0, False) == f"the steer has been at its limit for {SATURATED_S:g} s"
    r.following(t + 0.03, 0.006, 0.0, False)  # off the limit: the clock starts again
    assert r.following(t + 0.04, 0.007, 0.0, False) == ""
    r.not_steering()
    assert r.following(t + SATURATED_S + 0.03, 0.007, 0.0, False) == ""


def test_a_car_off_its_reference_or_a_plan_out_of_its_limits_is_a_reason():
    assert TRACKING_ERROR_M <= 0.4  # the driver is warned before the car is 0.5 m off
    r = requests()
    assert r.following(0.0, 0.0, TRACKING_ERROR_M * 0.99, False) == ""
    assert "0.40 m off its reference" in r.following(0.0, 0.0, -0.4, False)
    assert "output limits" in r.following(0.0, 0.0, 0.0, True)


def test_a_plan_that_foresees_the_car_off_its_reference_is_a_reason_before_it_is():
    r = requests()
    assert FORESEEN_ERROR_M <= 0.5
    assert r.following(0.0, 0.0, 0.1, False, FORESEEN_ERROR_M * 0.99) == ""
    assert r.following(0.0, 0.0, 0.1, False, 0.5) == "the plan foresees the car 0.50 m off its reference"
    for no_plan in (float("inf"), float("nan")):
        assert r.following(0.0, 0.0, 0.1, False, no_plan) == ""  # no plan judged: the error now decides


def test_limited_stays_on_for_the_hold_after_its_reason_has_gone_and_a_new_reason_extends_it():
    r = requests()
    assert not r.report(0.0, "")
    assert r.report(1.0, "the car is 0.41 m off its reference")
    assert r.report(1.0 + HOLD_S - 0.01, "")  # 0.39 m, 0.41 m, ...: no flicker
    assert r.report(1.5, "the plan foresees the car 0.42 m off its reference")
    assert r.report(1.5 + HOLD_S - 0.01, "")
    assert not r.report(1.5 + HOLD_S, "")


def test_reported_once_per_episode_of_a_reason(caplog):
    r = requests()
    with caplog.at_level(logging.WARNING, logger="hil.supervisor.requests"):
        for k in range(10):
            assert r.report(k * 0.01, "the car is 1.20 m off its reference")
        assert r.report(0.1, "")  # the reason gone a moment: Limited held, a new episode of it
        assert r.report(0.11, "the car is 1.30 m off its reference")
    said = [m for m in caplog.messages if m.startswith("cannot follow")]
    assert said == [f"cannot follow: the car is {e} m off its reference" for e in ("1.20", "1.30")]


def test_a_bend_the_limits_cannot_hold_sets_limited_and_the_papers_lane_change_does_not(caplog):
    """Told the plant's truth (run_pair's default): the easy case, on purpose
    here, so that the flag is the only thing under test."""
    # R = 100 m at 20 m/s needs about 0.03 rad of steer; the paper's limit is 0.007.
    bend = Scenario(
        "tight_bend", duration_s=6.0, road=(Segment(40.0, 0.0), Segment(2000.0, 0.01)), speed=((0.0, 20.0),)
    )
    with caplog.at_level(logging.WARNING, logger="hil.supervisor.requests"):
        summary, emulator, _ = run_pair(bend, "takeover-bend")
    log = emulator.record.status_log
    first = min(k for k, (_, _, limited) in log.items() if limited)
    # The bend starts at step 200 (40 m at 20 m/s). The plan, at the limits,
    # foresees the car off at once (the error now took 0.26 s to reach 0.4 m).
    assert 200 <= first <= 203, first
    said = [m for m in caplog.messages if m.startswith("cannot follow")]
    assert said[0].startswith("cannot follow: the plan foresees the car"), said
    summary, _, _ = run_pair(BUILTIN["lane_change"], "takeover-paper")
    assert summary["controller"]["limited_cycles"] == 0


def test_an_error_counts_as_unflagged_only_while_the_controller_steers_and_does_not_say_limited():
    from plant.record import RunRecord

    record = RunRecord(False, False)

    def status(state, limited=False):
        record.status(F.ControllerStatus(state, 0, 100, 50, 5, 0, limited))

    def error(err):  # the row's e_yL and its reference: err apart
        record.step((0.0, 0.0, err, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0, 0.0, 0))

    error(3.0)  # before any status: the driver has the car
    status(F.ControllerState.INIT)
    error(2.5)  # a start off the lane, not yet engaged
    assert record.max_unflagged_error_m == 0.0
    status(F.ControllerState.ACTIVE, limited=True)
    error(2.0)  # steering, and saying it cannot follow
    assert record.max_unflagged_error_m == 0.0
    status(F.ControllerState.ACTIVE)
    error(0.7)  # steering, off, and silent
    assert record.max_unflagged_error_m == 0.7
    status(F.ControllerState.INIT)
    error(5.0)  # let go: counted as a dropout, not here
    assert record.max_unflagged_error_m == 0.7 and record.dropouts == 1
    assert record.final_error_m == 5.0


def test_the_takeover_lead_is_from_limited_raised_to_the_car_half_a_metre_off():
    from plant.record import RunRecord

    def run(events):
        record = RunRecord(False, False)
        for t, state, limited, err in events:  # the step at t, then the status of its cycle
            record.step((t, 0.0, err, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0, 0.0, 0))
            record.status(F.ControllerStatus(state, 0, 100, 50, 5, 0, limited))
        return record.takeover_lead_s

    A, INIT = F.ControllerState.ACTIVE, F.ControllerState.INIT
    # warned at 1.0 s, 0.5 m off at 1.8 s: 0.8 s ahead
    assert run([(0.5, A, False, 0.1), (1.0, A, True, 0.3), (1.8, A, True, 0.6), (2.0, A, False, 0.9)]) == 0.8
    # off at 1.0 s, warned at 1.3 s: 0.3 s late
    assert run([(0.5, A, False, 0.1), (1.0, A, False, 0.6), (1.3, A, True, 0.8)]) == pytest.approx(-0.3)
    # off and never warned; never off; off only before engaging
    assert run([(0.5, A, False, 0.1), (1.0, A, False, 0.6)]) == -math.inf
    assert run([(0.5, A, True, 0.1), (1.0, A, False, 0.4)]) is None
    assert run([(0.5, INIT, False, 2.0), (1.0, A, True, 0.4)]) is None
    # a warning that ended before the car went off does not count
    assert run([(0.5, A, True, 0.3), (1.0, A, False, 0.3), (1.5, A, False, 0.6), (1.6, A, True, 0.7)]) == pytest.approx(
        -0.1
    )

"""Requests shaped to the steer limits (hil/shaping.py), and the closed loop
on requests the limits cannot follow as asked (issue 9, item 1)."""

from dataclasses import replace

import numpy as np
import pytest

from hil.control.shaping import (
    ANGLE_MARGIN,
    OFFSET_MARGIN_M,
    PEAK_ACCEL_PER_M,
    PEAK_JERK_PER_M,
    SteerLimits,
    shape,
)
from hil.control.vehicle import SEDAN
from hil.tools.pairing import run_pair
from hil.wire.frames import ControllerState
from plant.scenario import BUILTIN, Request

PAPER = SteerLimits(angle_rad=0.007, rate_rps=0.07, offset_m=4.0)


def peak_angle(span, duration, speed):
    return SEDAN.steer_per_accel(speed) * PEAK_ACCEL_PER_M * abs(span) / duration**2


def test_the_papers_lane_changes_are_followed_as_asked():
    for start, target in ((0.0, -3.5), (-3.5, 3.5)):  # one lane, then two lanes back (offsets)
        shaped = shape(target, 5.0, start, 30.0, 0.0, SEDAN, PAPER)
        assert shaped == (target, 5.0, False, False, "")


def test_a_request_too_fast_for_the_angle_limit_is_stretched_to_just_fit():
    shaped = shape(-3.5, 2.0, 0.0, 30.0, 0.0, SEDAN, PAPER)
    assert shaped.limited and not shaped.refused and shaped.offset_m == -3.5
    assert peak_angle(3.5, 2.0, 30.0) > 3 * PAPER.angle_rad  # as asked: three times the limit
    assert peak_angle(3.5, shaped.duration_s, 30.0) == pytest.approx(ANGLE_MARGIN * PAPER.angle_rad)
    assert "stretched" in shaped.why


def test_a_request_too_fast_for_the_rate_limit_is_stretched_to_just_fit():
    slow_rate = PAPER._replace(angle_rad=0.5, rate_rps=0.01)
    shaped = shape(3.5, 1.0, 0.0, 30.0, 0.0, SEDAN, slow_rate)
    rate = SEDAN.steer_per_accel(30.0) * PEAK_JERK_PER_M * 3.5 / shaped.duration_s**3
    assert shaped.limited and rate == pytest.approx(0.01)


def test_the_same_move_takes_longer_at_a_lower_speed():
    fast = shape(3.5, 1.0, 0.0, 30.0, 0.0, SEDAN, PAPER).duration_s
    slow = shape(3.5, 1.0, 0.0, 10.0, 0.0, SEDAN, PAPER).duration_s
    assert slow > 1.5 * fast


def test_an_offset_beyond_the_output_limit_is_brought_inside_it():
    shaped = shape(-4.5, 10.0, 0.0, 30.0, 0.0, SEDAN, PAPER)
    assert shaped.offset_m == pytest.approx(-(4.0 - OFFSET_MARGIN_M)) and shaped.limited
    assert shape(9.9, 10.0, 0.0, 30.0, 0.0, SEDAN, PAPER).offset_m == pytest.approx(4.0 - OFFSET_MARGIN_M)


def test_a_move_in_a_bend_that_takes_the_whole_steer_is_refused():
    # 0.007 rad hold R = 600 m at 30 m/s with nothing to spare.
    shaped = shape(3.5, 5.0, 0.0, 30.0, 1 / 600, SEDAN, PAPER)
    assert shaped.refused and shaped.limited and shaped.offset_m == 0.0  # the current target is kept
    assert "refused" in shaped.why


def test_a_move_in_a_gentle_bend_takes_longer_than_on_the_straight():
    straight = shape(3.5, 1.0, 0.0, 30.0, 0.0, SEDAN, PAPER).duration_s
    bend = shape(3.5, 1.0, 0.0, 30.0, 0.0005, SEDAN, PAPER).duration_s
    assert bend > straight


def test_no_move_is_no_change():
    assert shape(1.0, 3.0, 1.0, 30.0, 0.0, SEDAN, PAPER) == (1.0, 3.0, False, False, "")


# -- the closed loop -----------------------------------------------------------------


def _run(requests, duration_s, channel):
    scenario = replace(BUILTIN["lane_change"], name=channel, duration_s=duration_s, requests=requests)
    summary, emulator, _ = run_pair(scenario, channel)
    rows = np.array([r[:2] for r in emulator.record.rows])  # t, e_yL
    states = [emulator.record.status_log[k] for k in sorted(emulator.record.status_log)]
    return summary, rows, states


def _never_lets_go(states):
    first = next(i for i, s in enumerate(states) if s[0] == ControllerState.ACTIVE)
    assert all(s[0] == ControllerState.ACTIVE for s in states[first:]), "released mid-manoeuvre"


@pytest.mark.parametrize(("target", "duration"), [(-3.5, 2.0), (3.5, 1.0)])
def test_a_lane_change_faster_than_the_limits_is_followed_without_letting_go(target, duration):
    # Before: the steer saturated, every QP was infeasible, the plan ran out and the
    # controller let go with 5 degrees of heading error, 14-55 m off the lane.
    summary, rows, states = _run((Request(2.0, target, duration),), 14.0, f"fast-{duration}")
    _never_lets_go(states)
    e_yl = rows[:, 1]
    assert abs(e_yl[-1] - (-target)) < 0.05  # there, and settled
    assert np.abs(e_yl).max() < abs(target) + 0.5  # no swing out of the next lane
    assert summary["controller"]["limited_cycles"] > 0  # CTRL_STATUS said it was shaped
    assert summary["frames"]["lost_commands"] == 0


def test_an_offset_beyond_the_output_limit_ends_inside_it_without_letting_go():
    summary, rows, states = _run((Request(2.0, -4.5, 5.0),), 14.0, "far")
    _never_lets_go(states)
    assert rows[-1, 1] == pytest.approx(4.0 - OFFSET_MARGIN_M, abs=0.05)
    assert np.abs(rows[:, 1]).max() < 4.0
    assert summary["controller"]["limited_cycles"] > 0

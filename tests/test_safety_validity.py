"""Receive validity, at its thresholds: the defaults the README documents, the
configuration bounds, the yaw-rate plausibility in either frame order, and the
stuck-sensor check (both branches, its threshold, its window and running sum).
Frames are made by the project's Codec, as a sender would."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.errors import UserError
from hil.inputs.validity import REQUIRED, VALIDITY_BOUNDS, InputMonitor, Reason, TurnWindow, ValidityConfig
from hil.wire import frames as F
from hil.wire.codec import Codec, Decoded, DecodeStatus
from hil.wire.receive import MessageMonitor

MS = 1_000_000
CYCLE = 10 * MS
DT = 0.01  # s, the camera period
HIGH = F.LaneQuality.HIGH
READY_EPS = F.EpsStatus(F.EpsState.READY, 0.0, 0.0)


class Senders:
    """The four required senders, each with its own counter, one frame each per cycle."""

    def __init__(self, matrix, config=ValidityConfig(), names=None):
        self.codec = Codec(matrix)
        self.inputs = InputMonitor(matrix, config) if names is None else InputMonitor(matrix, config, names)
        self.k = 0

    @property
    def t(self):
        return self.k * CYCLE

    def send(self, record, **encode):
        return self.inputs.on_frame(self.codec.decode(*self.codec.encode(record, **encode)), self.t)

    def cycle(self, heading=0.0, yaw=0.0, curvature=0.0, speed=30.0, accel=None, order=("imu", "speed", "eps", "cam")):
        """One cycle; the lateral acceleration agrees with the yaw rate unless given."""
        accel = speed * yaw if accel is None else accel
        records = {
            "imu": F.Imu(yaw, accel),
            "speed": F.VehicleSpeed(speed),
            "eps": READY_EPS,
            "cam": F.CameraLane(0.0, heading, curvature, HIGH),
        }
        for name in order:
            self.send(records[name])
        verdict = self.inputs.verdict(self.t)
        self.k += 1
        return verdict


@pytest.fixture
def senders(can_matrix):
    return lambda **kw: Senders(can_matrix, **kw)


# -- the reason codes (CTRL_STATUS carries them: 16 * input index + reason) ---------


def test_reason_codes_keep_their_published_values():
    # The codes a message's status can take (CTRL_STATUS carries them).
    published = {
        "OK": 0,
        "NEVER_RECEIVED": 1,
        "TIMEOUT": 2,
        "COUNTER_STUCK": 3,
        "WRONG_SEQUENCE": 4,
        "NOT_AUTHENTIC": 5,  # was WRONG_CRC's, which no status ever took (a frame verdict only)
        "WRONG_LENGTH": 6,
        "OUT_OF_RANGE": 7,
        "NOT_FINITE": 8,
        "IMPLAUSIBLE": 9,
        "LANE_LOST": 10,
        "MALFORMED": 11,
        "OUTSIDE_ENVELOPE": 12,  # VEH_SPEED only: 44 in CTRL_STATUS
        "WRONG_CRC": 13,  # frame verdicts only, never a status
        "NOT_SYNCED": 14,
    }
    assert {name: int(Reason[name]) for name in published} == published
    assert len(published) == len(Reason)
    assert all(0 <= int(r) < 16 for r in Reason)  # 16 * index + reason stays unambiguous
    assert REQUIRED == ("CAM_LANE", "IMU", "VEH_SPEED", "EPS_STATUS")


# -- defaults and bounds --------------------------------------------------------------


def test_default_thresholds_are_the_documented_ones():
    c = ValidityConfig()
    assert c.timeout_cycles == 2.5  # two missed periods plus jitter
    assert c.max_delta_counter == 3  # two lost frames in a row
    assert c.recover_frames == 3
    assert c.yaw_accel_tolerance_mps2 == 3.0
    assert c.sideslip_rate_rps == 0.18  # times the speed, where that is more
    assert c.plausibility_min_speed_mps == 5.0
    assert c.stuck_frames == 10
    assert c.turning_rps == 0.02
    assert c.drift_frames == 100  # 1 s of camera frames
    assert c.drift_rps == 0.014  # campaigns/gates.toml's peaks with half again as margin
    assert c.heading_lag_s == 0.25


def test_default_timeout_is_two_and_a_half_periods():
    c = ValidityConfig()
    m = MessageMonitor(
        "IMU",
        CYCLE,
        timeout_cycles=c.timeout_cycles,
        max_delta_counter=c.max_delta_counter,
        recover_frames=c.recover_frames,
    )
    m.on_frame(Decoded(DecodeStatus.OK, "IMU", F.Imu(0.0, 0.0), 0), 0)
    assert m.status(25 * MS) is Reason.OK
    assert m.status(25 * MS + 1) is Reason.TIMEOUT


def test_default_counter_tolerance_is_two_lost_frames(senders):
    s = senders()
    assert s.send(F.Imu(0.0, 0.0), counter=0) is Reason.OK
    assert s.send(F.Imu(0.0, 0.0), counter=3) is Reason.OK  # two lost
    assert s.send(F.Imu(0.0, 0.0), counter=7) is Reason.WRONG_SEQUENCE  # three lost


def test_default_recovery_takes_three_good_frames(senders):
    s = senders()
    s.cycle()
    assert s.send(F.Imu(1.305, 0.0), strict=False) is Reason.OUT_OF_RANGE  # beyond the DBC's 1.3 rad/s
    reasons = []
    for _ in range(3):
        reasons.append(dict(s.cycle(yaw=0.0, speed=2.0).reasons).get("IMU", Reason.OK))
    assert reasons == [Reason.OUT_OF_RANGE, Reason.OUT_OF_RANGE, Reason.OK]


def test_a_fault_before_any_good_frame_is_reported_as_itself(senders):
    s = senders()
    s.send(F.Imu(1.305, 0.0), strict=False)
    assert dict(s.inputs.verdict(0).reasons)["IMU"] is Reason.OUT_OF_RANGE


@pytest.mark.parametrize("key", sorted(VALIDITY_BOUNDS))
@pytest.mark.parametrize("edge", ["lo", "hi"])
def test_validity_configuration_at_its_bounds_is_accepted(key, edge):
    value = getattr(VALIDITY_BOUNDS[key], edge)
    assert getattr(ValidityConfig(**{key: value}), key) == value


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(timeout_cycles=0.999), "timeout_cycles"),
        (dict(timeout_cycles=math.inf), "timeout_cycles"),
        (dict(timeout_cycles=math.nan), "timeout_cycles"),
        (dict(max_delta_counter=3.0), "max_delta_counter"),
        (dict(recover_frames=3.0), "recover_frames"),
        (dict(yaw_accel_tolerance_mps2=0.0), "yaw_accel_tolerance"),
        (dict(yaw_accel_tolerance_mps2=math.inf), "yaw_accel_tolerance"),
        (dict(sideslip_rate_rps=-0.1), "sideslip_rate"),
        (dict(sideslip_rate_rps=math.nan), "sideslip_rate"),
        (dict(plausibility_min_speed_mps=-0.01), "plausibility_min_speed"),
        (dict(plausibility_min_speed_mps=math.inf), "plausibility_min_speed"),
        (dict(stuck_frames=1), "stuck_frames"),
        (dict(stuck_frames=10.0), "stuck_frames"),
        (dict(turning_rps=0.0), "turning_rps"),
        (dict(drift_frames=9), "drift_frames"),
        (dict(drift_frames=100.0), "drift_frames"),
        (dict(drift_rps=0.005), "drift_rps"),  # the envelope's own bias would be a fault
        (dict(drift_rps=math.nan), "drift_rps"),
        (dict(heading_lag_s=-0.01), "heading_lag_s"),
        (dict(heading_lag_s=0.51), "heading_lag_s"),
        (dict(turning_rps=math.inf), "turning_rps"),
    ],
)
def test_validity_configuration_beyond_its_bounds_is_rejected(kwargs, match):
    with pytest.raises(UserError, match=match):
        ValidityConfig(**kwargs)


# -- yaw rate against lateral acceleration -------------------------------------------


@pytest.mark.parametrize("order", [("imu", "speed", "eps", "cam"), ("speed", "imu", "eps", "cam")])
def test_an_implausible_imu_is_caught_in_either_frame_order(senders, order):
    s = senders()
    assert s.cycle(yaw=0.2, accel=6.0, order=order).valid
    verdict = s.cycle(yaw=0.2, accel=0.4, order=order)  # 6 m/s^2 expected at 30 m/s, 5.4 tolerated
    assert verdict.first == ("IMU", Reason.IMPLAUSIBLE)


def test_a_speed_frame_can_make_the_latest_imu_implausible(senders):
    s = senders()
    assert s.cycle(yaw=0.1, accel=4.0).valid  # 3 m/s^2 expected at 30 m/s: 1 off
    s.send(F.VehicleSpeed(5.0))  # 0.5 m/s^2 expected now, 4 measured: 3.5 off
    assert s.inputs.verdict(s.t).first == ("IMU", Reason.IMPLAUSIBLE)


@pytest.mark.parametrize(("accel", "plausible"), [(3.99, True), (4.01, False), (-1.99, True), (-2.01, False)])
def test_yaw_accel_tolerance_is_3_mps2_either_side(senders, accel, plausible):
    s = senders()
    assert s.cycle(yaw=0.1, speed=10.0, accel=accel).valid is plausible  # 1 m/s^2 expected


def test_the_largest_yaw_accel_residual_is_kept_as_is_and_over_the_tolerance_at_its_speed(senders):
    town, highway = senders(), senders()
    assert town.cycle(yaw=0.1, speed=10.0, accel=3.0).valid  # 2 m/s^2 off at 10 m/s: 2/3 of its 3
    town.cycle(yaw=0.1, speed=10.0, accel=1.5)
    assert highway.cycle(yaw=0.1, speed=30.0, accel=5.7).valid  # 2.7 off at 30 m/s: half of its 5.4
    for s, peaks in ((town, (2.0, 2 / 3)), (highway, (2.7, 0.5))):
        assert (s.inputs.peak_yaw_accel_residual_mps2, s.inputs.peak_yaw_accel_share) == pytest.approx(peaks)


@pytest.mark.parametrize(("accel", "plausible"), [(8.39, True), (8.41, False), (-2.39, True), (-2.41, False)])
def test_at_speed_the_tolerance_is_the_sideslip_rate_times_the_speed(senders, accel, plausible):
    # dv_y/dt = Vx dbeta/dt: at 30 m/s, 0.18 rad/s of sideslip rate is 5.4 m/s^2.
    s = senders()
    assert s.cycle(yaw=0.1, speed=30.0, accel=accel).valid is plausible  # 3 m/s^2 expected


@pytest.mark.parametrize("accel", [3.0, -3.0])
def test_exactly_the_tolerance_is_still_plausible(senders, accel):
    s = senders()
    assert s.cycle(yaw=0.0, speed=10.0, accel=accel).valid  # |a_y - Vx r| = 3 m/s^2, exact on the wire


@pytest.mark.parametrize(("speed", "checked"), [(5.0, True), (4.99, False)])
def test_the_plausibility_check_starts_at_5_mps(senders, speed, checked):
    s = senders()
    assert s.cycle(yaw=0.7, speed=speed, accel=0.0).valid is not checked  # 3.5 m/s^2 expected


def test_an_imu_before_any_speed_is_not_judged(senders):
    s = senders()
    assert s.send(F.Imu(0.5, 0.0)) is Reason.OK
    s.cycle(yaw=0.0)
    assert "IMU" not in dict(s.inputs.verdict(s.t).reasons)


# -- the stuck-sensor check -------------------------------------------------------------


def run_cycles(s, rows):
    """``rows`` of keyword arguments for :meth:`Senders.cycle`; the verdicts."""
    return [s.cycle(**row) for row in rows]


def test_a_frozen_camera_heading_while_the_imu_turns_is_a_stuck_camera(senders):
    s = senders()
    verdicts = run_cycles(s, [dict(heading=0.01, yaw=0.05)] * 12)
    # The window is stuck_frames + 1 = 11 camera frames: judged at the 11th.
    assert all(v.valid for v in verdicts[:10])
    assert verdicts[10].first == ("CAM_LANE", Reason.IMPLAUSIBLE)


def test_a_frozen_yaw_rate_while_the_heading_turns_is_a_stuck_imu(senders):
    s = senders()
    verdicts = run_cycles(s, [dict(heading=round(0.0005 * k, 5), yaw=0.0) for k in range(12)])
    assert all(v.valid for v in verdicts[:10])
    assert verdicts[10].first == ("IMU", Reason.IMPLAUSIBLE)


def test_a_frozen_yaw_rate_in_a_bend_is_a_stuck_imu(senders):
    s = senders()
    # The road turns (kappa = 0.002 1/m at 30 m/s) and the IMU says the car does
    # not: the heading error should grow at 0.06 rad/s; the camera says -0.05.
    rows = [dict(heading=round(-0.0005 * k, 5), yaw=0.0, curvature=0.002) for k in range(11)]
    assert run_cycles(s, rows)[-1].first == ("IMU", Reason.IMPLAUSIBLE)


def test_the_stuck_threshold_itself_is_still_fine(can_matrix):
    # turning_rps set to exactly what the check computes for a frozen heading
    # and a constant yaw rate: the mean of ten equal relative rates.
    codec = Codec(can_matrix)
    yaw = codec.decode(*codec.encode(F.Imu(0.013, 0.39))).record.yaw_rate_rps
    total = 0.0
    for _ in range(10):
        total += yaw - 30.0 * 0.0
    s = Senders(can_matrix, config=ValidityConfig(turning_rps=abs(total / 10)))
    assert all(v.valid for v in run_cycles(s, [dict(heading=0.0, yaw=0.013)] * 12))


def test_a_mismatch_without_a_frozen_signal_blames_no_one(senders):
    s = senders()
    rows = [dict(heading=round(0.0005 * k, 5), yaw=0.001 * (k % 2)) for k in range(15)]
    assert all(v.valid for v in run_cycles(s, rows))


def test_a_heading_that_turns_as_the_imu_says_is_fine_even_with_a_constant_yaw_rate(senders):
    s = senders()
    # d(e_psi)/dt = -(r - Vx kappa): r = 0.05 rad/s on a straight road.
    rows = [dict(heading=round(-0.0005 * k, 5), yaw=0.05) for k in range(30)]
    assert all(v.valid for v in run_cycles(s, rows))


def test_a_steady_bend_is_no_stuck_sensor(senders):
    s = senders()
    # r = Vx kappa: the car follows the bend, the heading error stays constant.
    rows = [dict(heading=0.004, yaw=0.06, curvature=0.002, speed=30.0)] * 30
    assert all(v.valid for v in run_cycles(s, rows))


def test_a_frozen_heading_in_a_bend_the_car_does_not_follow_is_caught(senders):
    s = senders()
    rows = [dict(heading=0.004, yaw=0.0, curvature=0.002, speed=30.0)] * 11
    assert run_cycles(s, rows)[-1].first == ("CAM_LANE", Reason.IMPLAUSIBLE)


@pytest.mark.parametrize(("yaw", "stuck"), [(0.019, False), (0.021, True), (-0.019, False), (-0.021, True)])
def test_the_stuck_threshold_is_0_02_rad_per_s(senders, yaw, stuck):
    s = senders()
    verdict = run_cycles(s, [dict(heading=0.0, yaw=yaw)] * 11)[-1]
    assert verdict.valid is not stuck


@pytest.mark.parametrize("stuck_frames", [2, 4])
def test_the_window_is_stuck_frames_plus_one_camera_frames(senders, stuck_frames):
    s = senders(config=ValidityConfig(stuck_frames=stuck_frames))
    verdicts = run_cycles(s, [dict(heading=0.01, yaw=0.05)] * (stuck_frames + 2))
    assert all(v.valid for v in verdicts[:stuck_frames])
    assert verdicts[stuck_frames].first == ("CAM_LANE", Reason.IMPLAUSIBLE)


def test_the_rate_sum_follows_the_window_as_it_slides(senders):
    # A hard turn that the heading follows exactly (each frame's heading step
    # is that frame's relative yaw rate), then straight on: judged over every
    # window position, the sum of rates must be of the window's own frames.
    s = senders()
    yaws = [0.3] * 15 + [0.0] * 25 + [0.1] * 15
    heading, rows = 0.0, []
    for k, yaw in enumerate(yaws):
        if k > 0:
            heading = round(heading - yaw * DT, 5)
        rows.append(dict(heading=heading, yaw=yaw))
    verdicts = run_cycles(s, rows)
    assert all(v.valid for v in verdicts), [i for i, v in enumerate(verdicts) if not v.valid]


def test_the_stuck_check_recovers_after_good_frames(senders):
    s = senders()
    run_cycles(s, [dict(heading=0.01, yaw=0.05)] * 11)
    rows = [dict(heading=round(0.01 - 0.0005 * k, 5), yaw=0.05) for k in range(1, 20)]
    assert run_cycles(s, rows)[-1].valid


def test_a_monitor_without_the_imu_or_the_speed_makes_no_cross_checks(can_matrix):
    for names in (("CAM_LANE", "VEH_SPEED"), ("CAM_LANE", "IMU")):
        s = Senders(can_matrix, names=names)
        for _ in range(15):
            s.send(F.Imu(0.5, 0.0))
            s.send(F.VehicleSpeed(30.0))
            s.send(F.CameraLane(0.0, 0.01, 0.0, HIGH))
            s.k += 1
        assert s.inputs.verdict(s.t - CYCLE).valid  # nothing judged implausible


def test_the_stuck_check_waits_for_the_speed(senders):
    s = senders()
    for _ in range(12):  # IMU and camera, no speed yet
        s.send(F.Imu(0.05, 1.5))
        s.send(F.CameraLane(0.0, 0.01, 0.0, HIGH))
        s.k += 1
    assert "CAM_LANE" not in dict(s.inputs.verdict(s.t - CYCLE).reasons)


def test_latest_is_the_last_accepted_record(senders):
    s = senders()
    assert s.inputs.latest("IMU") is None
    s.cycle(yaw=0.02)
    assert s.inputs.latest("IMU") == F.Imu(pytest.approx(0.02, abs=1e-5), pytest.approx(0.6, abs=1e-3))
    assert s.inputs.latest("VEH_SPEED") == F.VehicleSpeed(30.0)


def test_the_stuck_check_waits_for_imu_and_speed(senders):
    s = senders()
    for _ in range(12):  # camera frames only, frozen
        s.send(F.CameraLane(0.0, 0.01, 0.0, HIGH))
        s.k += 1
    assert "CAM_LANE" not in dict(s.inputs.verdict(s.t - CYCLE).reasons)
    verdicts = run_cycles(s, [dict(heading=0.01, yaw=0.0)] * 12)
    assert all(v.valid for v in verdicts)  # frozen, but nothing says it should move


# -- the yaw-rate drift check -----------------------------------------------------------


def turning(frames, true_rate=0.05, bias=0.0, lag_frames=0, curvature=0.0, speed=30.0, wobble=0.001):
    """Rows of a car turning at ``true_rate`` relative to the road (a rate
    that alternates by ``wobble``, so that neither signal is ever constant),
    as a camera ``lag_frames`` late sees its heading and an IMU with ``bias``
    measures its yaw rate."""
    rates = [true_rate + wobble * (k % 2) for k in range(frames)]
    headings = [0.0]
    for rate in rates[:-1]:
        headings.append(headings[-1] - rate * DT)
    return [
        dict(
            heading=round(headings[max(k - lag_frames, 0)], 5),
            yaw=rates[k] + speed * curvature + bias,
            curvature=curvature,
            speed=speed,
        )
        for k in range(frames)
    ]


def drifting_after(s, rows):
    """The drift flag after each of ``rows``; the verdicts stay valid (a drift is not a fault)."""
    flags = []
    for row in rows:
        assert s.cycle(**row).valid
        flags.append(s.inputs.drifting)
    return flags


def test_a_yaw_rate_bias_the_camera_does_not_see_is_found_when_the_window_is_full(senders):
    s = senders()
    flags = drifting_after(s, turning(102, bias=0.02))
    # The window is drift_frames + 1 = 101 camera frames: judged at the 101st.
    assert not any(flags[:100]) and flags[100]


@pytest.mark.parametrize(("bias", "found"), [(0.0135, False), (0.0145, True), (-0.0135, False), (-0.0145, True)])
def test_the_drift_threshold_is_0_014_rad_per_s(senders, bias, found):
    s = senders()
    # A constant rate (the heading turns, so neither is stuck): nothing
    # beyond the drift itself is allowed for.
    assert drifting_after(s, turning(101, bias=bias, wobble=0.0))[-1] is found


def test_the_envelopes_bias_is_never_a_drift_in_a_bend(senders):
    s = senders()
    assert not any(drifting_after(s, turning(400, true_rate=0.0, bias=0.005, curvature=0.002)))
    # 5 mrad over the 14 of drift and 0.75 allowed for the wobble (0.25 s
    # times 1 mrad/s, and half of it over each frame)
    assert s.inputs.peak_heading_drift_share == pytest.approx(5 / 14.75, rel=1e-3)


def test_a_bias_is_found_in_a_bend_the_car_follows(senders):
    s = senders()
    assert drifting_after(s, turning(101, true_rate=0.0, bias=-0.02, curvature=0.002))[-1]


def test_a_camera_150_ms_late_is_not_a_drifting_yaw_rate(senders):
    # The car starts to turn at 0.1 rad/s: the camera's heading follows 15
    # frames later, 15 mrad behind the IMU's sum, more than the 12 of drift
    # alone. The window slides over the start of the turn, and past it while
    # the camera's heading at the window's start is still before the turn.
    rows = turning(50, true_rate=0.0) + turning(250, true_rate=0.1)
    start = rows[50]["heading"]
    for row in rows[50:]:
        row["heading"] = round(row["heading"] + start, 5)
    late = [dict(r, heading=rows[max(k - 15, 0)]["heading"]) for k, r in enumerate(rows)]
    s = senders()
    assert not any(drifting_after(s, late))
    # 15 mrad over 14 + 0.25 s * 0.1 rad/s and the wobble's
    assert 0.35 < s.inputs.peak_heading_drift_share < 0.45
    # The same without the lag allowed for: a drift.
    s = senders(config=ValidityConfig(heading_lag_s=0.0))
    assert any(drifting_after(s, late))


def test_a_drift_found_holds_until_the_window_shows_less_than_half_the_tolerance(senders):
    s = senders()
    # Found at 0.02 rad/s; then 0.009: over half of 14 mrad, and of 16.75
    # while the step to it is in the window's yaw rates: still drifting.
    assert drifting_after(s, turning(101, bias=0.02))[-1]  # (the wobble: a constant yaw rate 0.02 off looks stuck)
    assert all(drifting_after(s, turning(300, bias=0.009, wobble=0.0)))
    # At 0.005 (under half), it clears once the window holds only that.
    flags = drifting_after(s, turning(300, bias=0.005, wobble=0.0))
    assert flags[0] and not any(flags[flags.index(False) :])
    assert 90 <= flags.index(False) <= 101


def test_a_drift_found_holds_over_a_camera_gap_until_a_full_window_judges(senders):
    s = senders()
    drifting_after(s, turning(101, bias=0.03))
    for _ in range(5):  # the camera gone: the window starts afresh
        s.cycle(yaw=0.05, order=("imu", "speed", "eps"))
    flags = []
    for row in turning(120, bias=0.0, wobble=0.0):
        s.cycle(**row)
        flags.append(s.inputs.drifting)
    assert all(flags[:100]) and not flags[-1]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([1] * 19 + [4]), st.floats(-1.3, 1.3)), min_size=20, max_size=300))
def test_the_running_yaw_rate_range_is_that_of_the_window_and_the_frames_before_it(frames):
    window = TurnWindow(10, longest_gap_ns=25 * MS, before=3)
    kept, t = [], 0
    for periods, yaw in frames:
        t += periods * CYCLE
        if periods > 2:  # longer than the gap: afresh
            kept = []
        window.append(0.0, yaw, 0.0, t)
        kept = (kept + [yaw])[-14:]
        assert window.yaw_rate_range() == max(kept) - min(kept)


def test_a_camera_gap_longer_than_its_timeout_starts_the_window_afresh(senders):
    # The car turns hard while the camera is gone for 10 frames: the IMU's
    # rate at the gap's two ends (0) says nothing of the 0.03 rad it turned.
    s = senders()
    rows = turning(60, true_rate=0.0) + turning(10, true_rate=0.3) + turning(150, true_rate=0.0)
    heading = 0.0
    for row in rows:
        row["heading"] = round(heading, 5)
        heading -= (row["yaw"]) * DT
    verdicts = []
    for k, row in enumerate(rows):
        gone = 60 <= k < 70
        verdict = s.cycle(**row, order=("imu", "speed", "eps") if gone else ("imu", "speed", "eps", "cam"))
        if not gone and k > 75:  # the camera's recovery frames passed
            verdicts.append(verdict)
    assert all(v.valid for v in verdicts)
    assert not s.inputs.drifting  # the 0.03 rad the IMU turned unseen is no drift


def drive(s, rates, bias):
    """(drifting, yaw_trusted) after each of ``rates`` (rad/s, relative to a
    straight road, with turning's wobble), the camera on time and its heading going on from where
    the last drive left it, the IMU ``bias`` off."""
    flags, heading, last = [], getattr(s, "heading", 0.0), getattr(s, "rate", None)
    for k, rate in enumerate(rates):
        rate += 0.001 * (k % 2)  # never constant: a constant yaw rate looks stuck (turning, above)
        if last is not None:
            heading -= 0.5 * (last + rate) * DT
        last = rate
        assert s.cycle(heading=round(heading, 5), yaw=rate + bias).valid
        flags.append((s.inputs.drifting, s.inputs.yaw_trusted))
    s.heading, s.rate = heading, last
    return flags


def weaving(frames, amplitude=0.1, period_frames=200):
    """Lane changes, reverse curves: a yaw rate that is a sine of ``amplitude``."""
    return [amplitude * math.sin(2 * math.pi * k / period_frames) for k in range(frames)]


def test_a_turn_finds_a_drift_but_never_clears_one(senders):
    s = senders()
    assert drive(s, [0.05] * 101, 0.03)[-1] == (True, False)
    # Weaving at +-0.1 rad/s: the allowance for the camera's lag (0.25 s
    # times the 0.2 rad/s range) is 50 mrad against 14 of drift. With the
    # bias still there the share falls under a half, and without it too:
    # neither clears the flag, nor trusts the yaw rate.
    for bias in (0.03, 0.0):
        assert set(drive(s, weaving(400), bias)) == {(True, False)}, bias
    # A quiet window (a straight road) that shows the bias gone clears it.
    assert drive(s, [0.0] * 150, 0.0)[-1] == (False, True)


def test_the_yaw_rate_is_trusted_only_once_a_quiet_window_judged_it_sound(senders):
    s = senders()
    # Weaving from the start, sound: nothing quiet enough to judge by.
    assert set(drive(s, weaving(400), 0.0)) == {(False, False)}
    assert drive(s, [0.0] * 150, 0.0)[-1] == (False, True)
    # A bias of 0.01 rad/s: under the drift threshold, but 0.7 of it: not trusted.
    flags = drive(s, [0.0] * 150, 0.01)
    assert flags[-1] == (False, False) and 0.6 < s.inputs.peak_heading_drift_share < 0.8


# -- the verdict ------------------------------------------------------------------------


def test_the_verdict_lists_required_messages_first_then_the_rest(senders):
    s = senders()
    s.cycle()
    s.send(F.LatRequest(20.0, 1.0), strict=False)  # out of range
    s.k += 3  # every 10 ms message has timed out, VEH_SPEED (20 ms) not yet
    verdict = s.inputs.verdict(s.t)
    assert not verdict.valid
    names = [n for n, _ in verdict.reasons]
    assert names == ["CAM_LANE", "IMU", "EPS_STATUS", "LAT_REQUEST"]
    assert dict(verdict.reasons)["LAT_REQUEST"] is Reason.OUT_OF_RANGE


def test_only_lat_request_invalid_is_still_valid(senders):
    s = senders()
    s.send(F.LatRequest(20.0, 1.0), strict=False)
    verdict = s.cycle()
    assert verdict.valid and verdict.first == ("LAT_REQUEST", Reason.OUT_OF_RANGE)


def test_a_timed_out_sender_that_repeats_its_counter_is_counter_stuck(senders):
    s = senders()
    s.send(F.Imu(0.0, 0.0), counter=5)
    for k in range(1, 4):
        s.k = k
        assert s.send(F.Imu(0.0, 0.0), counter=5) is Reason.COUNTER_STUCK
    assert dict(s.inputs.verdict(3 * CYCLE).reasons)["IMU"] is Reason.COUNTER_STUCK
    s.send(F.Imu(0.0, 0.0), counter=6)  # new data again
    assert "IMU" not in dict(s.inputs.verdict(3 * CYCLE).reasons)
    # A sender that then falls silent has timed out; its old repeats are forgotten.
    assert dict(s.inputs.verdict(6 * CYCLE).reasons)["IMU"] is Reason.TIMEOUT

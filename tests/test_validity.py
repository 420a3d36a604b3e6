import pytest

from hil.errors import UserError
from hil.inputs.validity import InputMonitor, MessageMonitor, Reason, ValidityConfig
from hil.wire import frames
from hil.wire.codec import Codec, Decoded, DecodeStatus
from hil.wire.matrix import CanMatrix

MS = 1_000_000
CYCLE = 10 * MS


@pytest.fixture(scope="module")
def matrix():
    return CanMatrix()


def good(counter, record=frames.Imu(0.01, 0.3)):
    return Decoded(DecodeStatus.OK, "IMU", record, counter)


def monitor(name="IMU", cycle_ns=CYCLE, **overrides):
    """A receive monitor with the controller's default thresholds, or ``overrides``."""
    config = ValidityConfig(**overrides)
    return MessageMonitor(
        name,
        cycle_ns,
        timeout_cycles=config.timeout_cycles,
        max_delta_counter=config.max_delta_counter,
        recover_frames=config.recover_frames,
    )


def test_never_received():
    assert monitor().status(0) is Reason.NEVER_RECEIVED


def test_fresh_until_the_timeout_then_timed_out():
    m = monitor(timeout_cycles=2.5)
    assert m.on_frame(good(0), 0) is Reason.OK
    assert m.status(25 * MS) is Reason.OK  # exactly at the timeout: still fresh
    assert m.status(25 * MS + 1) is Reason.TIMEOUT


def test_timeout_detected_within_two_missed_periods():
    # Frames every 10 ms, then none after t = 100 ms: the third missing frame is
    # not awaited (the one at 110 and 120 ms are missed, 125 ms is the verdict).
    m = monitor()
    for k in range(11):
        m.on_frame(good(k % 16), k * CYCLE)
    assert m.status(120 * MS) is Reason.OK
    assert m.status(126 * MS) is Reason.TIMEOUT


@pytest.mark.parametrize(
    ("status", "reason"),
    [
        (DecodeStatus.WRONG_CRC, Reason.WRONG_CRC),
        (DecodeStatus.WRONG_LENGTH, Reason.WRONG_LENGTH),
        (DecodeStatus.MALFORMED, Reason.MALFORMED),
    ],
)
def test_a_frame_that_is_not_the_senders_is_dropped_not_a_fault(status, reason):
    m = monitor()
    m.on_frame(good(0), 0)
    for k in range(1, 50):  # a babbling node between the sender's frames
        assert m.on_frame(Decoded(status, "IMU"), k * MS) is reason
    assert m.status(10 * MS) is Reason.OK and m.dropped == 49
    assert m.on_frame(good(1), 10 * MS) is Reason.OK
    # If only corrupt frames come, the message times out within two missed periods.
    for k in range(2, 5):
        m.on_frame(Decoded(status, "IMU"), k * 10 * MS)
    assert m.status(36 * MS) is Reason.TIMEOUT


def test_an_out_of_range_frame_invalidates_until_enough_good_frames():
    status, reason = DecodeStatus.OUT_OF_RANGE, Reason.OUT_OF_RANGE
    m = monitor(recover_frames=3)
    m.on_frame(good(0), 0)
    assert m.on_frame(Decoded(status, "IMU"), 10 * MS) is reason
    assert m.status(10 * MS) is reason
    m.on_frame(good(2), 20 * MS)  # one frame lost in between: tolerated
    m.on_frame(good(3), 30 * MS)
    assert m.status(30 * MS) is reason
    m.on_frame(good(4), 40 * MS)
    assert m.status(40 * MS) is Reason.OK


def test_lost_frames_within_the_tolerance_are_accepted():
    m = monitor(max_delta_counter=3)
    m.on_frame(good(0), 0)
    assert m.on_frame(good(3), 30 * MS) is Reason.OK  # two lost
    assert m.status(30 * MS) is Reason.OK


def test_a_counter_jump_is_a_wrong_sequence_and_resynchronises():
    m = monitor(max_delta_counter=3, recover_frames=2)
    m.on_frame(good(0), 0)
    assert m.on_frame(good(5), 10 * MS) is Reason.WRONG_SEQUENCE
    assert m.on_frame(good(6), 20 * MS) is Reason.OK
    assert m.status(20 * MS) is Reason.WRONG_SEQUENCE
    m.on_frame(good(7), 30 * MS)
    assert m.status(30 * MS) is Reason.OK


def test_a_repeated_frame_brings_no_new_data():
    m = monitor()
    m.on_frame(good(4, frames.Imu(0.01, 0.3)), 0)
    assert m.on_frame(good(4, frames.Imu(0.09, 2.7)), 10 * MS) is Reason.COUNTER_STUCK
    assert m.latest == frames.Imu(0.01, 0.3)
    assert m.status(10 * MS) is Reason.OK  # one repeat is not a fault...


def test_a_stuck_counter_times_out_with_its_own_reason():
    m = monitor()
    m.on_frame(good(4), 0)
    for k in range(1, 5):
        m.on_frame(good(4), k * CYCLE)  # ...but a sender stuck on one counter is
    assert m.status(40 * MS) is Reason.COUNTER_STUCK


def test_lane_lost():
    m = monitor("CAM_LANE")
    lane = frames.CameraLane(0.1, 0.0, 0.0, frames.LaneQuality.NONE)
    assert m.on_frame(Decoded(DecodeStatus.OK, "CAM_LANE", lane, 0), 0) is Reason.LANE_LOST
    assert m.status(0) is Reason.LANE_LOST


def test_not_finite_values_are_rejected():
    m = monitor()
    assert m.on_frame(good(0, frames.Imu(float("nan"), 0.0)), 0) is Reason.NOT_FINITE
    assert m.latest is None


def feed_all(inputs, codec, t_ns, imu=frames.Imu(0.02, 0.6), speed=frames.VehicleSpeed(30.0)):
    for record in (
        frames.CameraLane(0.0, 0.0, 0.0, frames.LaneQuality.HIGH),
        imu,
        speed,
        frames.EpsStatus(frames.EpsState.READY, 0.0, 0.0),
    ):
        inputs.on_frame(codec.decode(*codec.encode(record)), t_ns)


def test_verdict_needs_every_required_message(matrix):
    codec = Codec(matrix)
    inputs = InputMonitor(matrix)
    verdict = inputs.verdict(0)
    assert not verdict.valid
    assert verdict.first == ("CAM_LANE", Reason.NEVER_RECEIVED)
    feed_all(inputs, codec, 0)
    verdict = inputs.verdict(0)
    assert verdict.valid
    # LAT_REQUEST is optional: without it the target is the lane centre.
    assert verdict.reasons == (("LAT_REQUEST", Reason.NEVER_RECEIVED),)


def test_verdict_names_the_timed_out_message(matrix):
    codec = Codec(matrix)
    inputs = InputMonitor(matrix)
    feed_all(inputs, codec, 0)
    # VEH_SPEED is a 20 ms message: at 30 ms the 10 ms ones have timed out, it has not.
    verdict = inputs.verdict(30 * MS)
    assert not verdict.valid
    assert [name for name, _ in verdict.reasons[:3]] == ["CAM_LANE", "IMU", "EPS_STATUS"]
    assert all(reason is Reason.TIMEOUT for _, reason in verdict.reasons[:3])


def test_yaw_rate_implausible_against_speed_and_lateral_acceleration(matrix):
    codec = Codec(matrix)
    inputs = InputMonitor(matrix, ValidityConfig(yaw_accel_tolerance_mps2=2.0, sideslip_rate_rps=0.0))
    # 30 m/s * 0.1 rad/s = 3 m/s^2 expected, 0.2 measured.
    feed_all(inputs, codec, 0, imu=frames.Imu(0.1, 0.2))
    assert inputs.verdict(0).first == ("IMU", Reason.IMPLAUSIBLE)
    # Plausible again: valid after recover_frames good frames.
    for k in range(1, 4):
        feed_all(inputs, codec, k * CYCLE, imu=frames.Imu(0.1, 2.9))
    assert inputs.verdict(3 * CYCLE).valid


def test_no_plausibility_check_at_walking_pace(matrix):
    codec = Codec(matrix)
    inputs = InputMonitor(matrix)
    feed_all(inputs, codec, 0, imu=frames.Imu(0.5, 0.0), speed=frames.VehicleSpeed(2.0))
    assert inputs.verdict(0).valid


def test_frames_of_other_messages_are_ignored(matrix):
    codec = Codec(matrix)
    inputs = InputMonitor(matrix)
    assert inputs.on_frame(codec.decode(*codec.encode(frames.SteerCommand(0.0, False))), 0) is None
    assert inputs.on_frame(Decoded(DecodeStatus.UNKNOWN_ID), 0) is None


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(timeout_cycles=0.5), "timeout_cycles"),
        (dict(max_delta_counter=0), "max_delta_counter"),
        (dict(max_delta_counter=16), "max_delta_counter"),
        (dict(recover_frames=0), "recover_frames"),
        (dict(yaw_accel_tolerance_mps2=-1.0), "yaw_accel_tolerance"),
        (dict(plausibility_min_speed_mps=float("nan")), "plausibility_min_speed"),
    ],
)
def test_bad_validity_configuration_is_rejected(kwargs, match):
    with pytest.raises(UserError, match=match):
        ValidityConfig(**kwargs)


from collections import Counter  # noqa: E402

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from wire import P01_CRC, protect  # noqa: E402


def test_random_frame_streams_are_accepted_only_with_right_crc_and_counter(matrix):
    entry = matrix["IMU"]
    codec = Codec(matrix)
    reached = Counter()

    # Mostly 8-byte frames, half of them protected, with counter steps that are
    # in sequence half the time: enough accepted frames for the assertions to run.
    @settings(max_examples=300, deadline=None)
    @given(
        st.lists(
            st.tuples(
                st.one_of(st.binary(min_size=8, max_size=8), st.binary(min_size=0, max_size=9)),
                st.booleans(),
                st.one_of(st.integers(1, 3), st.integers(0, 15)),
            ),
            min_size=1,
            max_size=40,
        )
    )
    def check(stream):
        m = monitor("IMU", entry.cycle_ns, max_delta_counter=3)
        accepted_counter = None
        counter = 0
        for k, (payload, with_crc, step) in enumerate(stream):
            counter = (counter + step) % 16
            data = bytearray(payload)
            if with_crc and len(data) == 8:
                data[1] = (data[1] & 0xF0) | counter
                data = bytearray(protect(data, entry.data_id))
            verdict = m.on_frame(codec.decode(entry.frame_id, bytes(data)), k * CYCLE)
            reached[verdict] += 1
            if verdict is Reason.OK:
                assert len(data) == 8
                assert data[0] == P01_CRC.calc(bytes([entry.data_id & 0xFF, entry.data_id >> 8]) + bytes(data[1:]))
                c = data[1] & 0x0F
                if accepted_counter is not None:
                    reached["in sequence"] += 1
                    assert 1 <= (c - accepted_counter) % 16 <= 3
            if verdict in (Reason.OK, Reason.WRONG_SEQUENCE, Reason.NOT_FINITE, Reason.IMPLAUSIBLE):
                accepted_counter = data[1] & 0x0F  # the monitor re-synchronises on these

    check()
    # The assertions ran (accepted frames, and accepted after an accepted one), and so did the refusals.
    assert reached[Reason.OK] >= 50 and reached["in sequence"] >= 10, reached
    assert reached[Reason.WRONG_CRC] >= 50 and reached[Reason.WRONG_SEQUENCE] >= 10, reached


def test_a_lost_camera_frame_does_not_make_a_turning_car_look_stuck(matrix):
    # Found by mutation testing: the heading rate was taken over the nominal
    # period of the window, so one lost camera frame (a tolerated counter step)
    # made a steadily turning car's constant yaw rate look like a stuck IMU.
    from hil.wire.codec import Codec

    sender = Codec(matrix)
    inputs = InputMonitor(matrix, ValidityConfig())
    yaw = 0.3  # rad/s at 30 m/s: a_y = 9 m/s^2, bit for bit the same every frame
    camera_counter = 0
    for k in range(40):
        t = k * CYCLE
        inputs.on_frame(sender.decode(*sender.encode(frames.Imu(yaw, 30.0 * yaw))), t)
        if k % 2 == 0:
            inputs.on_frame(sender.decode(*sender.encode(frames.VehicleSpeed(30.0))), t)
        heading = -yaw * k * 0.01  # d(e_psi)/dt = -(r - V kappa): the heading turns as the IMU says
        lane = frames.CameraLane(0.0, heading, 0.0, frames.LaneQuality.HIGH)
        fid, data = sender.encode(lane, camera_counter % 16)
        camera_counter += 1
        if k == 20:
            continue  # this frame is lost on the bus: the next one steps the counter by 2
        inputs.on_frame(sender.decode(fid, data), t)
        bad = [name for name, _ in inputs.verdict(t).reasons if name in ("IMU", "CAM_LANE")]
        assert not bad, (k, inputs.verdict(t).reasons)


def _speed_monitor(matrix):
    from hil.wire.codec import Codec

    sender = Codec(matrix)
    inputs = InputMonitor(matrix, ValidityConfig())

    def speed(v, t_ns):
        inputs.on_frame(sender.decode(*sender.encode(frames.VehicleSpeed(v))), t_ns)
        return inputs.status("VEH_SPEED", t_ns)

    return speed


def test_a_speed_step_within_the_braking_limit_and_its_resolution_is_believed(matrix):
    # 15 m/s^2 over 20 ms is 0.30 m/s; two steps of the resolution (0.02) are not acceleration.
    speed = _speed_monitor(matrix)
    assert speed(30.0, 100 * 10**9) is Reason.OK
    assert speed(29.69, 100 * 10**9 + 20 * MS) is Reason.OK  # 0.31 m/s: 15.5 m/s^2, inside 0.32


def test_a_speed_step_beyond_the_braking_limit_is_implausible_late_in_a_drive(matrix):
    # The time between the two frames counts, not the time since the start.
    speed = _speed_monitor(matrix)
    assert speed(30.0, 100 * 10**9) is Reason.OK
    assert speed(29.6, 100 * 10**9 + 20 * MS) is Reason.IMPLAUSIBLE  # 20 m/s^2


def test_the_frames_that_were_not_their_senders_are_counted_over_all_messages(matrix):
    from hil.wire.codec import Codec

    sender = Codec(matrix)
    inputs = InputMonitor(matrix, ValidityConfig())
    for record in (frames.Imu(0.0, 0.0), frames.VehicleSpeed(30.0)):
        fid, data = sender.encode(record)
        inputs.on_frame(sender.decode(fid, bytes([data[0] ^ 1]) + data[1:]), 0)
    assert inputs.dropped == 2

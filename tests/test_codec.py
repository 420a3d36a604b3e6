import math
from collections import Counter

import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st
from wire import P01_CRC, pack, protect

from hil.wire import frames
from hil.wire.codec import Codec, DecodeStatus, EncodeRangeError
from hil.wire.matrix import CanMatrix

F = frames

# (record, counter, frame ID, data ID, independent layout (start, length, raw), golden bytes).
# The golden bytes were produced by tests/wire.py, which packs bits by hand and
# takes the CRC from crccheck; test_golden_bytes_match_the_independent_packer
# keeps the two in step.
GOLDEN = {
    "EPS_CMD": (
        F.SteerCommand(-0.006543, True), 5, 0x100, 0x1100,
        [(8, 4, 5), (12, 1, 1), (16, 20, -6543)],
        "151571e60f000000",
    ),
    "CAM_LANE": (
        F.CameraLane(1.234, -0.01234, 0.000321, F.LaneQuality.HIGH), 7, 0x120, 0x1120,
        [(8, 4, 7), (12, 2, 3), (14, 16, 1234), (30, 17, -1234), (47, 17, 321)],
        "c9b73481cbfea000",
    ),
    "IMU": (
        F.Imu(0.12345, -2.5), 0, 0x130, 0x1130,
        [(8, 4, 0), (12, 18, 12345), (30, 16, -2500)],
        "789003038f3d0000",
    ),
    "VEH_SPEED": (
        F.VehicleSpeed(27.78), 15, 0x140, 0x1140,
        [(8, 4, 15), (16, 16, 2778)],
        "230fda0a00000000",
    ),
    "EPS_STATUS": (
        F.EpsStatus(F.EpsState.ACTIVE, 0.004321, -1.5), 3, 0x150, 0x1150,
        [(8, 4, 3), (12, 2, 2), (14, 20, 4321), (34, 12, -150)],
        "3b633804a83d0000",
    ),
    "LAT_REQUEST": (
        F.LatRequest(-3.5, 4.5), 1, 0x180, 0x1180,
        [(8, 4, 1), (16, 16, -3500), (32, 16, 450)],
        "640154f2c2010000",
    ),
    "CTRL_STATUS": (
        F.ControllerStatus(F.ControllerState.ACTIVE, 0, 123, 45, 6, 3), 12, 0x200, 0x1200,
        [(8, 4, 12), (12, 3, 2), (15, 1, 0), (16, 6, 0), (22, 14, 123), (36, 14, 45), (50, 7, 6), (57, 7, 3)],
        "dc2cc01ed0021806",
    ),
    "CTRL_ADAPT": (
        F.Adaptation(7, 10, True, False, 1.234, -0.0087, True, True, -0.00125), 9, 0x201, 0x1210,
        [(8, 4, 9), (12, 1, 1), (13, 1, 0), (14, 1, 1), (15, 1, 1), (16, 5, 7), (21, 5, 10), (26, 12, 1234),
         (38, 14, -870), (52, 12, -250)],
        "b1d9474993266ff0",
    ),
}  # fmt: skip


@pytest.fixture(scope="module")
def matrix():
    return CanMatrix()


@pytest.fixture
def codec(matrix):
    return Codec(matrix)


@pytest.mark.parametrize("name", GOLDEN)
def test_golden_bytes_match_the_independent_packer(name):
    _, _, _, data_id, layout, golden = GOLDEN[name]
    assert protect(pack(layout), data_id).hex() == golden


@pytest.mark.parametrize("name", GOLDEN)
def test_golden_vectors_encode(codec, name):
    record, counter, frame_id, _, _, golden = GOLDEN[name]
    assert codec.encode(record, counter) == (frame_id, bytes.fromhex(golden))


@pytest.mark.parametrize("name", GOLDEN)
def test_golden_vectors_decode(codec, name):
    record, counter, frame_id, _, _, golden = GOLDEN[name]
    decoded = codec.decode(frame_id, bytes.fromhex(golden))
    assert decoded.status is DecodeStatus.OK
    assert decoded.name == name and decoded.counter == counter
    assert type(decoded.record) is type(record)
    for got, want in zip(decoded.record, record):
        assert got == pytest.approx(want, abs=1e-12)
        assert type(got) is type(want)


def test_crc_of_a_known_frame_computed_independently():
    # CAM_LANE golden frame: CRC over data ID 0x1120 (0x20, 0x11) and bytes 1..7.
    data = bytes.fromhex(GOLDEN["CAM_LANE"][-1])
    assert data[0] == P01_CRC.calc(b"\x20\x11" + data[1:]) == 0xC9


@pytest.mark.parametrize("name", GOLDEN)
def test_every_single_bit_flip_is_detected(codec, name):
    _, _, frame_id, _, _, golden = GOLDEN[name]
    good = bytes.fromhex(golden)
    for bit in range(64):
        bad = bytearray(good)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert codec.decode(frame_id, bytes(bad)).status is DecodeStatus.WRONG_CRC, bit


def test_a_frame_protected_with_another_data_id_is_rejected(codec, matrix):
    # A CAM_LANE payload protected with the IMU's data ID (masquerading).
    _, _, frame_id, _, layout, _ = GOLDEN["CAM_LANE"]
    forged = protect(pack(layout), matrix["IMU"].data_id)
    assert codec.decode(frame_id, forged).status is DecodeStatus.WRONG_CRC


def test_encoder_counter_runs_through_all_16_values_and_wraps(codec):
    counters = [codec.decode(*codec.encode(F.VehicleSpeed(10.0))).counter for _ in range(20)]
    assert counters == [i % 16 for i in range(20)]


def test_counters_are_per_message(codec):
    codec.encode(F.VehicleSpeed(10.0))
    assert codec.decode(*codec.encode(F.Imu(0.0, 0.0))).counter == 0


@pytest.mark.parametrize(
    ("kwargs", "status"),
    [
        (dict(is_error=True), DecodeStatus.NOT_DATA),
        (dict(is_remote=True), DecodeStatus.NOT_DATA),
        (dict(is_extended=True), DecodeStatus.UNKNOWN_ID),
    ],
)
def test_error_remote_and_extended_frames_never_reach_the_decoder(codec, kwargs, status):
    _, _, frame_id, _, _, golden = GOLDEN["CAM_LANE"]
    assert codec.decode(frame_id, bytes.fromhex(golden), **kwargs).status is status


def test_unknown_id(codec):
    assert codec.decode(0x7FF, bytes(8)).status is DecodeStatus.UNKNOWN_ID


@pytest.mark.parametrize("length", [0, 1, 7, 9, 64])
def test_wrong_length(codec, length):
    assert codec.decode(0x120, bytes(length)).status is DecodeStatus.WRONG_LENGTH


def test_value_outside_the_dbc_range_is_refused_on_encode(codec):
    with pytest.raises(EncodeRangeError, match="CAM_LANE"):
        codec.encode(F.CameraLane(10.5, 0.0, 0.0, F.LaneQuality.HIGH))


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_value_is_refused_on_encode(codec, bad):
    with pytest.raises(EncodeRangeError, match="cannot send"):
        codec.encode(F.SteerCommand(bad, True))


def test_value_outside_the_dbc_range_is_out_of_range_on_decode(codec):
    # Fault injection sends it anyway (strict=False); the raw bits carry 10.5 m.
    frame_id, data = codec.encode(F.CameraLane(10.5, 0.0, 0.0, F.LaneQuality.HIGH), strict=False)
    decoded = codec.decode(frame_id, data)
    assert decoded.status is DecodeStatus.OUT_OF_RANGE and decoded.record is None


def test_unknown_enum_value_is_out_of_range(codec, matrix):
    entry = matrix["CTRL_STATUS"]
    data = protect(pack([(8, 4, 0), (12, 3, 6)]), entry.data_id)  # state 6 does not exist
    assert codec.decode(entry.frame_id, data).status is DecodeStatus.OUT_OF_RANGE


def test_status_times_saturate_and_misses_wrap(codec):
    status = F.ControllerStatus(F.ControllerState.ACTIVE, 3, 20000, 99999, 300, 130)
    decoded = codec.decode(*codec.encode(status))
    assert decoded.record == F.ControllerStatus(F.ControllerState.ACTIVE, 3, 16383, 16383, 127, 2)


def test_values_round_to_the_nearest_step(codec):
    record = codec.decode(*codec.encode(F.SteerCommand(0.0012346, True))).record
    assert record.angle_rad == pytest.approx(0.001235, abs=1e-12)


KNOWN_IDS = [0x100, 0x120, 0x130, 0x140, 0x150, 0x180, 0x200, 0x7F0]
_ENTRIES = {e.frame_id: e for e in CanMatrix().by_name.values()}
NAMES = {frame_id: _ENTRIES[frame_id].name for frame_id in KNOWN_IDS}
NO_FLAGS = {"is_extended": False, "is_error": False, "is_remote": False}


def junk_frames():
    """Anything a bus can carry, on our IDs or any other: nearly never valid."""
    return st.tuples(
        st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x1FFFFFFF)),
        st.binary(min_size=0, max_size=64),
        st.fixed_dictionaries({flag: st.booleans() for flag in NO_FLAGS}),
    )


@st.composite
def right_frames_kept_or_broken(draw):
    """A frame with the right CRC by construction (a golden record with any
    counter, or any payload, protected by tests/wire.py), then kept as it is or
    broken in one way: a flipped bit, a wrong length, or a flag."""
    frame_id = draw(st.sampled_from(KNOWN_IDS))
    name = NAMES[frame_id]
    if name in GOLDEN and draw(st.booleans()):
        data = bytearray.fromhex(GOLDEN[name][5])  # in range: decodes OK with its CRC
        data[1] = (data[1] & 0xF0) | draw(st.integers(0, 15))
    else:
        data = bytearray(draw(st.binary(min_size=8, max_size=8)))  # about half of these are in range
    data = bytearray(protect(data, _ENTRIES[frame_id].data_id))
    flags = dict(NO_FLAGS)
    damage = draw(st.sampled_from(["none", "none", "none", "bit", "length", *NO_FLAGS]))
    if damage == "bit":
        bit = draw(st.integers(0, 63))
        data[bit // 8] ^= 1 << (bit % 8)
    elif damage == "length":
        data = data[: draw(st.integers(0, 7))] if draw(st.booleans()) else data + bytes(draw(st.integers(1, 56)))
    elif damage != "none":
        flags[damage] = True
    return frame_id, bytes(data), flags


def test_random_frames_never_raise_and_are_valid_only_with_the_right_crc(matrix):
    codec = Codec(matrix)
    reached = Counter()

    @settings(max_examples=3000, deadline=None)
    @given(frame=st.one_of(junk_frames(), right_frames_kept_or_broken()))
    def check(frame):
        frame_id, data, flags = frame
        decoded = codec.decode(frame_id, data, **flags)
        if decoded.ok:
            reached[decoded.name] += 1
            event(f"decoded OK: {decoded.name}")
            entry = matrix.by_frame_id[frame_id]
            assert not any(flags.values()) and len(data) == 8
            assert data[0] == P01_CRC.calc(bytes([entry.data_id & 0xFF, entry.data_id >> 8]) + data[1:])
            assert all(math.isfinite(v) for v in decoded.record)
        else:
            reached["refused"] += 1
            event("refused")

    check()
    # The assertions above ran, for every message, and so did the refusals.
    assert all(reached[name] >= 5 for name in NAMES.values()), reached
    assert reached["refused"] >= 300, reached


def test_random_payloads_with_a_right_crc_decode_or_are_out_of_range(matrix):
    # The CRC is right, so what is left to go wrong is the content.
    codec = Codec(matrix)
    reached = Counter()

    @settings(max_examples=1000, deadline=None)
    @given(frame_id=st.sampled_from(KNOWN_IDS), payload=st.binary(min_size=8, max_size=8))
    def check(frame_id, payload):
        entry = matrix.by_frame_id[frame_id]
        data = protect(bytearray(payload), entry.data_id)
        decoded = codec.decode(frame_id, data)
        assert decoded.status in (DecodeStatus.OK, DecodeStatus.OUT_OF_RANGE)
        assert decoded.counter == data[1] & 0x0F
        reached[decoded.status] += 1
        event(decoded.status.name)

    check()
    assert reached[DecodeStatus.OK] >= 100 and reached[DecodeStatus.OUT_OF_RANGE] >= 100, reached

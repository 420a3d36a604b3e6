"""The wire layer's edges that the golden vectors do not reach: the counter
nibble, the ``ok`` flag, the encoder's counters and its range handling."""

import pytest

from hil.wire import e2e
from hil.wire import frames as F
from hil.wire.codec import Codec, DecodeStatus, EncodeRangeError


@pytest.fixture
def codec(can_matrix):
    return Codec(can_matrix)


@pytest.mark.parametrize("counter", [0, 2, 6, 14])
def test_protect_replaces_the_whole_counter_nibble(counter):
    buf = bytearray(8)
    buf[1] = 0x5F  # data in the high nibble, a stale counter 15 in the low one
    e2e.protect(buf, 0x1120, counter)
    assert buf[1] == 0x50 | counter
    assert e2e.counter_of(buf) == counter and e2e.crc_ok(buf, 0x1120)


def test_decoded_ok_only_for_a_good_frame(codec):
    frame_id, data = codec.encode(F.Imu(0.01, 0.3))
    assert codec.decode(frame_id, data).ok is True
    bad = bytes([data[0] ^ 1]) + data[1:]
    assert codec.decode(frame_id, bad).ok is False
    assert codec.decode(frame_id, data, is_remote=True).ok is False


def test_next_counter_is_the_one_the_next_frame_carries(codec):
    for _ in range(20):
        expected = codec.next_counter("EPS_CMD")
        frame_id, data = codec.encode(F.SteerCommand(0.0, False))
        assert codec.decode(frame_id, data).counter == expected
        assert codec.next_counter("EPS_CMD") == (expected + 1) % 16


def test_an_explicit_counter_does_not_advance_the_own_one(codec):
    before = codec.next_counter("EPS_CMD")
    frame_id, data = codec.encode(F.SteerCommand(0.0, False), counter=9)
    assert codec.decode(frame_id, data).counter == 9
    assert codec.next_counter("EPS_CMD") == before


@pytest.mark.parametrize("angle", [0.6, 10.0, -10.0])
def test_a_value_the_raw_bits_cannot_carry_is_refused_even_for_fault_injection(codec, angle):
    with pytest.raises(EncodeRangeError, match="EPS_CMD"):
        codec.encode(F.SteerCommand(angle, True), strict=False)


def test_saturating_signals_clamp_on_both_sides(codec):
    status = F.ControllerStatus(F.ControllerState.INIT, 0, -5, -1, -3, 0)
    decoded = codec.decode(*codec.encode(status))
    assert decoded.status is DecodeStatus.OK
    assert decoded.record == F.ControllerStatus(F.ControllerState.INIT, 0, 0, 0, 0, 0)


def test_a_wrapping_signal_wraps_modulo_its_range(codec):
    for misses, sent in ((127, 127), (128, 0), (255, 127), (256, 0), (-1, 127)):
        status = F.ControllerStatus(F.ControllerState.ACTIVE, 0, 0, 0, 0, misses)
        assert codec.decode(*codec.encode(status)).record.deadline_misses == sent

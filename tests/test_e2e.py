import pytest
from crccheck.crc import Crc8SaeJ1850
from e2e.crc import calculate_crc8
from wire import P01_CRC

from hil.wire import e2e


def test_crc_library_is_sae_j1850():
    # The standard check value of CRC-8/SAE-J1850 over "123456789" is 0x4B.
    assert calculate_crc8(b"123456789") == 0x4B == Crc8SaeJ1850.calc(b"123456789")


@pytest.mark.parametrize("data_id", [0x0000, 0x1120, 0xFFFF, 0x00FF])
@pytest.mark.parametrize("payload", [bytes(8), bytes(range(8)), b"\xff" * 8, bytes.fromhex("00a55a0f1e2d3c4b")])
def test_protect_writes_the_profile_1_crc_and_the_counter(data_id, payload):
    buf = bytearray(payload)
    e2e.protect(buf, data_id, counter=9)
    assert buf[1] & 0x0F == 9 and buf[1] & 0xF0 == payload[1] & 0xF0  # the high nibble is data
    assert buf[2:] == payload[2:]
    assert buf[0] == P01_CRC.calc(bytes([data_id & 0xFF, data_id >> 8]) + bytes(buf[1:]))
    assert e2e.crc_ok(buf, data_id)


def test_wrong_data_id_fails_the_crc():
    buf = bytearray(8)
    e2e.protect(buf, 0x1120, counter=1)
    assert not e2e.crc_ok(buf, 0x1130)


def test_counter_wraps_modulo_16():
    buf = bytearray(8)
    e2e.protect(buf, 1, counter=17)
    assert e2e.counter_of(buf) == 1


EXPECTED = {0: e2e.Sequence.REPEATED, 1: e2e.Sequence.OK, 2: e2e.Sequence.OK_SOME_LOST, 3: e2e.Sequence.OK_SOME_LOST}


@pytest.mark.parametrize("previous", range(16))
@pytest.mark.parametrize("delta", range(16))
def test_counter_sweep_over_every_delta(previous, delta):
    expected = EXPECTED.get(delta, e2e.Sequence.WRONG_SEQUENCE)
    assert e2e.sequence(previous, (previous + delta) % 16, max_delta=3) is expected


def test_first_counter_is_initial():
    assert e2e.sequence(None, 7, max_delta=3) is e2e.Sequence.INITIAL


@pytest.mark.parametrize("max_delta", [1, 2, 15])
def test_max_delta_sets_how_many_losses_are_tolerated(max_delta):
    assert e2e.sequence(0, max_delta, max_delta) in (e2e.Sequence.OK, e2e.Sequence.OK_SOME_LOST)
    if max_delta < 15:
        assert e2e.sequence(0, max_delta + 1, max_delta) is e2e.Sequence.WRONG_SEQUENCE

"""End-to-end protection in the style of AUTOSAR E2E profile 1.

Byte 0 holds a CRC-8 (SAE J1850 polynomial 0x1D, computed as profile 1 does:
over the 16-bit data ID, low byte then high byte, and bytes 1.. of the
payload). The low nibble of byte 1 holds a 4-bit alive counter. Unlike profile
1, the counter uses all 16 values (0..15, then 0).

The CRC comes from the `autosar-e2e` package (a C implementation of the
AUTOSAR CRC library). Its profile-1 functions are not used as a whole because
they reject counter value 15; the data-ID inclusion of profile 1 ("both
bytes") is one line here, and the counter and sequence logic is ours.
"""

from __future__ import annotations

import enum
import functools

from e2e.crc import calculate_crc8

COUNTER_MODULO = 16
CRC_BYTE = 0
COUNTER_BYTE = 1


class Sequence(enum.Enum):
    """How a received counter relates to the last accepted one."""

    INITIAL = "initial"  #: no counter accepted before
    OK = "ok"  #: the next value
    REPEATED = "repeated"  #: the same value again: no new data
    OK_SOME_LOST = "ok_some_lost"  #: a gap of at most ``max_delta - 1`` frames
    WRONG_SEQUENCE = "wrong_sequence"  #: a larger jump


@functools.cache
def _head(data_id: int) -> int:
    """The CRC state after the data ID's two bytes (the same for every frame)."""
    return calculate_crc8(bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)), start_value=0xFF, first_call=False)


def crc(data: bytes | bytearray, data_id: int) -> int:
    """Profile-1 CRC of ``data`` (byte 0 excluded) under ``data_id``.

    Profile 1 runs AUTOSAR's ``Crc_CalculateCRC8`` as a continued call (start
    value 0xFF, not the first call) over data ID low byte, high byte and the
    payload, then XORs with 0xFF: in effect initial value 0 and no final XOR.
    The data ID part is computed once per ID and the call continued from it.
    """
    return calculate_crc8(bytes(data[1:]), start_value=_head(data_id), first_call=False) ^ 0xFF


def protect(buf: bytearray, data_id: int, counter: int) -> None:
    """Write ``counter`` into byte 1's low nibble, then the CRC into byte 0 (in place)."""
    buf[COUNTER_BYTE] = (buf[COUNTER_BYTE] & 0xF0) | (counter % COUNTER_MODULO)
    buf[CRC_BYTE] = crc(buf, data_id)


def crc_ok(data: bytes | bytearray, data_id: int) -> bool:
    """True if byte 0 is the CRC of ``data`` under ``data_id`` (at least two bytes)."""
    return data[CRC_BYTE] == crc(data, data_id)


def counter_of(data: bytes | bytearray) -> int:
    return data[COUNTER_BYTE] & 0x0F


def sequence(previous: int | None, counter: int, max_delta: int) -> Sequence:
    """Classify ``counter`` against the last accepted ``previous``.

    ``max_delta`` is the largest accepted step: ``max_delta = 3`` tolerates up
    to two lost frames between two accepted ones.
    """
    if previous is None:
        return Sequence.INITIAL
    delta = (counter - previous) % COUNTER_MODULO
    if delta == 0:
        return Sequence.REPEATED
    if delta == 1:
        return Sequence.OK
    if delta <= max_delta:
        return Sequence.OK_SOME_LOST
    return Sequence.WRONG_SEQUENCE

"""An independent reference for the wire format, for the golden-vector tests:
bit packing written out by hand from the DBC's layout, and the profile-1 CRC
from crccheck with its parameters spelled out (not from autosar-e2e)."""

from crccheck.crc import Crc

# CRC-8 with the SAE J1850 polynomial as AUTOSAR E2E profile 1 applies it:
# start value 0x00 and no final XOR, over data ID low byte, high byte, payload[1:].
P01_CRC = Crc(8, 0x1D, initvalue=0x00, xor_output=0x00)


def pack(fields: list[tuple[int, int, int]]) -> bytearray:
    """Little-endian (Intel) packing of ``(start_bit, length, raw)`` into 8 bytes."""
    word = 0
    for start, length, raw in fields:
        word |= (raw & ((1 << length) - 1)) << start
    return bytearray(word.to_bytes(8, "little"))


def protect(payload: bytearray, data_id: int) -> bytes:
    payload[0] = P01_CRC.calc(bytes([data_id & 0xFF, data_id >> 8]) + bytes(payload[1:]))
    return bytes(payload)

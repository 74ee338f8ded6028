"""Checksums and byte stuffing used on the wire.

- CRC-8/SAE-J1850 (poly 0x1D, init 0xFF, xorout 0xFF; check value of b"123456789" is 0x4B): the
  end-to-end CRC in byte 0 of every protected CAN message (the AUTOSAR E2E Profile 1 polynomial).
- CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no xorout; check 0x29B1): the CUT_TARGET commit's
  payload CRC and the trailer of every serial packet.
- COBS (consistent overhead byte stuffing): serial packets contain no 0x00, so 0x00 delimits them and
  a receiver resynchronises after any garbage at the next delimiter.
"""

from __future__ import annotations


def _table8(poly: int) -> tuple[int, ...]:
    out = []
    for byte in range(256):
        c = byte
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        out.append(c)
    return tuple(out)


def _table16(poly: int) -> tuple[int, ...]:
    out = []
    for byte in range(256):
        c = byte << 8
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFFFF if c & 0x8000 else (c << 1) & 0xFFFF
        out.append(c)
    return tuple(out)


_T8 = _table8(0x1D)
_T16 = _table16(0x1021)


def crc8_sae_j1850(data: bytes | bytearray, crc: int = 0xFF) -> int:
    for b in data:
        crc = _T8[crc ^ b]
    return crc ^ 0xFF


def crc16_ccitt_false(data: bytes | bytearray, crc: int = 0xFFFF) -> int:
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ _T16[((crc >> 8) ^ b) & 0xFF]
    return crc


class CobsError(ValueError):
    """The bytes are not a valid COBS encoding."""


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode `data` (output has no zero byte; the caller appends the 0x00 delimiter)."""
    out = bytearray()
    block = bytearray()
    for b in data:
        if b == 0:
            out.append(len(block) + 1)
            out += block
            block.clear()
        else:
            block.append(b)
            if len(block) == 254:
                out.append(255)
                out += block
                block.clear()
    out.append(len(block) + 1)
    out += block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of `cobs_encode` (without the delimiter); CobsError on a malformed input."""
    out = bytearray()
    i, n = 0, len(data)
    if n == 0:
        raise CobsError("empty packet")
    while i < n:
        code = data[i]
        if code == 0:
            raise CobsError(f"zero byte at {i}")
        end = i + code
        if end > n:
            raise CobsError(f"block at {i} runs past the end ({code} > {n - i})")
        block = data[i + 1:end]
        if 0 in block:
            raise CobsError("zero byte inside a block")
        out += block
        i = end
        if code < 255 and i < n:
            out.append(0)
    return bytes(out)

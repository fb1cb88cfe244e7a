"""The checksums of the protections the compiled receiver checks, as numba kernels.

E2E Profile 1 (CRC-8 SAE J1850, polynomial 0x1D, over the Data ID in one of four modes,
then bytes 1..; start 0, no final XOR, which is how the standard's chained calls come
out), E2E Profile 2 (CRC-8H2F, polynomial 0x2F, start and final XOR 0xFF, over bytes 1..
then the Data ID of the frame's counter) and Toyota's additive checksum.
tests/test_crc.py holds them to the `autosar-e2e` package and to the published Toyota
example, bit for bit.
"""

from __future__ import annotations

import numpy as np

from firmware_model.kernel_cache import flush_stale
from sbw_can._jit import KERNEL_SOURCES, kernel

ID_BOTH, ID_ALT, ID_LOW, ID_NIBBLE = range(4)  # E2E P01 Data ID modes, protection.P01_MODES' order


def _crc_table(poly: int) -> np.ndarray:
    table = np.zeros(256, dtype=np.uint8)
    for b in range(256):
        c = b
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        table[b] = c
    return table


CRC_TABLE = _crc_table(0x1D)  # CRC-8 SAE J1850 (E2E Profile 1)
CRC_H2F_TABLE = _crc_table(0x2F)  # CRC-8H2F (E2E Profile 2)


@kernel
def crc_p01(data, frame_id):
    """E2E Profile 1 CRC of an 8-byte frame with the CRC in byte 0 (Data ID mode BOTH)."""
    c = CRC_TABLE[frame_id & 0xFF]
    c = CRC_TABLE[c ^ ((frame_id >> 8) & 0xFF)]
    for b in range(1, 8):
        c = CRC_TABLE[c ^ data[b]]
    return c


@kernel
def crc_p01_mode(data, n, data_id, mode):
    """E2E Profile 1 CRC of an n-byte frame (CRC byte 0) in any Data ID mode: BOTH (low,
    high byte), LOW (low only), ALT (low with an even counter, high with an odd one),
    NIBBLE (low, then a zero byte; the high byte's low nibble is sent in byte 1)."""
    lo = data_id & 0xFF
    hi = (data_id >> 8) & 0xFF
    if mode == ID_ALT:
        c = CRC_TABLE[hi if data[1] & 1 else lo]
    else:
        c = CRC_TABLE[lo]
        if mode == ID_BOTH:
            c = CRC_TABLE[c ^ hi]
        elif mode == ID_NIBBLE:
            c = CRC_TABLE[c]
    for b in range(1, n):
        c = CRC_TABLE[c ^ data[b]]
    return c


@kernel
def crc_p02(data, n, data_id):
    """E2E Profile 2 CRC of an n-byte frame (CRC byte 0): CRC-8H2F over bytes 1.., then
    the Data ID of the frame's counter value."""
    c = 0xFF
    for b in range(1, n):
        c = CRC_H2F_TABLE[c ^ data[b]]
    return CRC_H2F_TABLE[c ^ data_id] ^ 0xFF


@kernel
def toyota_sum(data, n, frame_id):
    """Toyota's checksum of an n-byte frame: identifier bytes, length and bytes 0..n-2, mod 256."""
    c = n + (frame_id & 0xFF) + ((frame_id >> 8) & 0xFF)
    for b in range(n - 1):
        c += data[b]
    return c & 0xFF


flush_stale(globals(), KERNEL_SOURCES)  # cached kernels are stale when what they compile in changes

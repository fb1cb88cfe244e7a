"""Comparing status frames of a live monitor and of a replay.

The live monitor announces itself (MonitorState INIT) before its first input, and its
steps go on with the announcements' alive counter; a replay has no idle cycles and
starts at 0. Their frames are equal but for the counter and the CRC over it."""

from __future__ import annotations

import itertools

from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_protect


def counter_zero(data: bytes, frame_id: int) -> bytes:
    """The frame with its E2E Profile 1 alive counter set to 0 and the CRC over that."""
    out = bytearray(data)
    out[1] &= 0xF0
    e2e_p01_protect(out, frame_id, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
    return bytes(out)


def contiguous(frames: list[bytes]) -> bool:
    """Each frame's alive counter (byte 1, low nibble) one on from the last, mod 15."""
    return all(((b[1] & 15) - (a[1] & 15)) % 15 == 1 for a, b in itertools.pairwise(frames))


def _first_active(frames: list[bytes]) -> int:
    """Index of the first frame out of INIT (MonitorState, byte 2's high nibble), or -1."""
    return next((k for k, d in enumerate(frames) if d[2] >> 4), -1)


def aligned(live: list[bytes], replayed: list[bytes], frame_id: int) -> tuple[list[bytes], list[bytes]]:
    """Both with the counter set to 0, the live list from the frame the replay starts with:
    an announcement may go out after the first input's timestamp, before it is read. The
    frames of the warm-up are all alike (INIT, the residuals in a frame of their own), so
    the two are lined up at the first frame out of INIT."""
    live = [counter_zero(d, frame_id) for d in live]
    replayed = [counter_zero(d, frame_id) for d in replayed]
    start = _first_active(live) - _first_active(replayed)
    assert 0 <= start <= 3, f"live leaves INIT {start} frames after the replay"
    return live[start:], replayed

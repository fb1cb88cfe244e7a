"""The DBC's frame layouts compiled to arrays, and the compiled codec over them.

cantools reads the DBC (the contract) once; `Layout` turns every message into rows of
plain arrays (identifier, length, cycle, and per signal the bit positions, sign, scale,
offset and range), so that decoding, encoding and the AUTOSAR E2E Profile 1 check run
in numba at tens of nanoseconds a frame, live and in replay alike. Each message carries
its protection (a vehicle profile's, `sbw_can.bus.protection`; today's contract: E2E
Profile 1 on every message): none, an alive counter, Toyota's checksum, E2E P01 in any
Data ID mode or P02, all checked by the compiled receiver. The arithmetic
follows cantools exactly (decode raw * scale + offset; encode round((v - offset) /
scale), half to even, which is what its divmod-then-round rule gives) and the CRC is
Profile 1's (CRC-8 SAE J1850 over Data ID low, high, then bytes 1..7, start 0, no final
XOR; mode BOTH); tests/test_wire.py holds both to cantools and the `autosar-e2e`
package bit for bit.

Receiver state per message lives in two arrays (see `RX_*`), so that the one check in
`rx_check` serves the Python `Receiver` and the compiled monitor engine.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from firmware_model.kernel_cache import flush_stale
from sbw_can._jit import KERNEL_SOURCES, kernel
from sbw_can.bus.crc import ID_BOTH, crc_p01, crc_p01_mode, crc_p02, toyota_sum
from sbw_can.bus.frames import F_ERROR, F_EXTENDED, F_FD, F_REMOTE, F_UNAUTH

if TYPE_CHECKING:
    import cantools.database

    from sbw_can.bus.contract import Contract
    from sbw_can.bus.protection import Protection

COUNTER_MODULO = 15  # Profile 1 counter runs 0..14: our own frames' counter
# No lost frame is tolerated: the thresholds were calibrated on complete data, and a
# lost sensor frame holds a value one cycle too long, which the residuals can take for a
# fault. A gap is WRONG_SEQUENCE: the step is INPUT_INVALID.
MAX_DELTA_COUNTER = 1
TIMEOUT_CYCLES = 10  # a message is NO_NEW_DATA after 10 of its cycle times

# Status codes, in the order of codec.E2EStatus; NOT_VALID is a quantity's, not a
# frame's: its message's quality signal says the sender does not stand by the value;
# AUTH_FAILED: a secured input whose MAC or freshness failed (a profile's [auth]).
OK, REPEATED, WRONG_SEQUENCE, WRONG_CRC, NO_NEW_DATA, WRONG_DLC, STALE, NOT_VALID, AUTH_FAILED = range(9)
N_STATUS = 9
# Frames that are not checked at all, counted by kind
UNKNOWN_ID, OTHER_CONTRACT_ID, ERROR_FRAME, REMOTE_FRAME, FD_FRAME = range(5)
N_OTHER = 5

# Layout columns. msg_i: frame id, length, first signal row, signal count, protection
# (P_*), the counter (its signal row; CTR_E2E: the E2E header's nibble; -1 none), the
# counter's modulo, the E2E Data ID and Profile 1's Data ID mode (ID_*), then Profile 2's
# 16 Data IDs; msg_f: cycle, timeout (s); sig_i: bit count, signed, LSB of a contiguous
# Intel signal (-1: other layouts), then the bit positions LSB first; sig_f: scale,
# offset, minimum, maximum (NaN: none)
M_ID, M_LEN, M_FIRST, M_COUNT, M_PROT, M_CTR, M_MOD, M_DATA_ID, M_ID_MODE, M_P02, N_MI = (
    *range(9),
    9,
    9 + 16,
)
P_NONE, P_COUNTER, P_TOYOTA, P_E2E_P01, P_E2E_P02 = range(5)  # protection.NAMES' order
CTR_E2E = -2

M_CYCLE, M_TIMEOUT = range(2)
S_NBITS, S_SIGNED, S_LSB, S_POS0 = range(4)
S_SCALE, S_OFFSET, S_MIN, S_MAX = range(4)
MAX_BITS = 64

# rx_i columns: last counter (-1: none), failing status since the last good frame (-1:
# none), wanted (the receiver checks this message), then N_STATUS counts
RX_COUNTER, RX_BAD, RX_WANTED, RX_COUNTS = 0, 1, 2, 3
# rx_f columns: time of the last good frame (NaN: none), then the signals' values
RX_TS, RX_VALUES = 0, 1


def bit_positions(start: int, length: int, byte_order: str) -> list[int]:
    """Positions (byte * 8 + bit) of a signal's bits, least significant first, as cantools
    numbers them: Intel counts up from the LSB at `start`; Motorola starts at the MSB
    and walks the DBC's sawtooth (down a byte's bits, then to bit 7 of the next byte)."""
    if byte_order == "little_endian":
        return list(range(start, start + length))
    msb_first = []
    p = start
    for _ in range(length):
        msb_first.append(p)
        p = p - 1 if p % 8 else p + 15
    return msb_first[::-1]


@dataclass(frozen=True)
class Layout:
    """Every message of the contract as arrays; message m's signals are rows
    first[m] .. first[m] + count[m] of the signal arrays, in the DBC's order."""

    names: tuple[str, ...]
    signal_names: tuple[tuple[str, ...], ...]
    msg_i: np.ndarray  # (M, 4) int64, columns M_ID ..
    msg_f: np.ndarray  # (M, 2) float64, columns M_CYCLE, M_TIMEOUT
    sig_i: np.ndarray  # (S, S_POS0 + MAX_BITS) int64, columns S_NBITS ..
    sig_f: np.ndarray  # (S, 4) float64, columns S_SCALE ..
    id_map: np.ndarray  # (2048,) int64: message index of an 11-bit identifier, -1 none

    @property
    def max_signals(self) -> int:
        return int(self.msg_i[:, M_COUNT].max()) if len(self.names) else 0

    def index(self, name: str) -> int:
        return self.names.index(name)

    def frame_id(self, name: str) -> int:
        return int(self.msg_i[self.index(name), M_ID])

    def cycle_s(self, name: str) -> float:
        return float(self.msg_f[self.index(name), M_CYCLE])

    def timeout_s(self, name: str) -> float:
        return float(self.msg_f[self.index(name), M_TIMEOUT])

    def signal(self, message: str, signal: str) -> int:
        """Column of `signal` among its message's values (0-based)."""
        return self.signal_names[self.index(message)].index(signal)

    def rx_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Fresh receiver state for all messages, none wanted yet."""
        rx_i = np.zeros((len(self.names), RX_COUNTS + N_STATUS), dtype=np.int64)
        rx_i[:, RX_COUNTER] = -1
        rx_i[:, RX_BAD] = -1
        rx_f = np.full((len(self.names), RX_VALUES + self.max_signals), np.nan)
        return rx_i, rx_f


def physical_range(s: cantools.database.can.Signal) -> tuple[float, float]:
    """The range encoding saturates at: the DBC's minimum and maximum where the signal's
    bits can carry them, else (a raw-style annotation, as opendbc's [0|65535] on a 10-bit
    signal) what its bits carry."""
    raw = (-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed else (0, (1 << s.length) - 1)
    lo, hi = sorted(r * float(s.scale) + float(s.offset) for r in raw)
    if s.minimum is not None and s.maximum is not None and lo <= s.minimum < s.maximum <= hi:
        return float(s.minimum), float(s.maximum)
    return lo, hi


def compile_layout(contract: Contract) -> Layout:
    """The contract's messages as arrays (compile_messages)."""
    return compile_messages(contract.db.messages)


def compile_messages(
    messages: Iterable[cantools.database.can.Message], protections: Mapping[str, Protection] | None = None
) -> Layout:
    """cantools messages as arrays, each with its protection (`protections` by message
    name; None: today's contract, E2E Profile 1, Data ID the frame ID, mode BOTH, on every
    message with a CRC and a Counter). An E2E
    header's CRC and counter are the codec's, not values; any other counter or checksum
    signal is decoded as a value too. Raises ValueError for what the compiled codec does
    not carry (float or multiplexed signals, signals longer than 63 bits)."""
    from sbw_can.bus.protection import NAMES, P01_MODES, Protection

    names, sig_names, msg_i, msg_f, sig_i, sig_f = [], [], [], [], [], []
    id_map = np.full(2048, -1, dtype=np.int64)
    for msg in messages:
        if msg.is_extended_frame or msg.is_multiplexed():
            raise ValueError(f"{msg.name}: extended or multiplexed messages are not supported")
        if protections is not None:
            prot = protections[msg.name]
        elif {"CRC", "Counter"} <= {s.name for s in msg.signals}:
            prot = Protection("e2e-p01", "Counter", "CRC")
        else:  # the sync frames: their MAC and freshness are their protection (sbw_can.bus.secoc)
            prot = Protection("none")
        header = (prot.counter, prot.checksum) if prot.name.startswith("e2e") else ()
        sigs = [s for s in msg.signals if s.name not in header]
        id_map[msg.frame_id] = len(names)
        names.append(msg.name)
        sig_names.append(tuple(s.name for s in sigs))
        cycle = (msg.cycle_time or 0) / 1000.0
        by_name = {s.name: s for s in msg.signals}
        ctr = CTR_E2E if header else -1
        if prot.counter is not None and not header:
            ctr = len(sig_i) + [s.name for s in sigs].index(prot.counter)
        ids = list(prot.data_id_list) if prot.name == "e2e-p02" else [0] * 16
        data_id = msg.frame_id if prot.data_id is None else prot.data_id
        modulo = prot.counter_modulo(by_name.get(prot.counter or ""))
        msg_i.append((
            msg.frame_id, msg.length, len(sig_i), len(sigs), NAMES.index(prot.name), ctr, modulo,
            data_id, list(P01_MODES).index(prot.data_id_mode), *ids,
        ))  # fmt: skip
        msg_f.append((cycle, TIMEOUT_CYCLES * cycle if cycle else np.inf))
        for s in sigs:
            if s.is_float or s.length > 63:
                raise ValueError(f"{msg.name}.{s.name}: float or >63-bit signals are not supported")
            pos = bit_positions(s.start, s.length, s.byte_order)
            if max(pos) >= 8 * min(msg.length, 8) or min(pos) < 0:
                raise ValueError(f"{msg.name}.{s.name} lies outside the first 8 bytes of the frame")
            intel = pos == list(range(pos[0], pos[0] + s.length))
            sig_i.append(
                [s.length, int(s.is_signed), pos[0] if intel else -1, *pos, *([0] * (MAX_BITS - len(pos)))]
            )
            sig_f.append((float(s.scale), float(s.offset), *physical_range(s)))
    return Layout(
        tuple(names),
        tuple(sig_names),
        np.array(msg_i, dtype=np.int64).reshape(-1, N_MI),
        np.array(msg_f, dtype=np.float64).reshape(-1, 2),
        np.array(sig_i, dtype=np.int64).reshape(-1, S_POS0 + MAX_BITS),
        np.array(sig_f, dtype=np.float64).reshape(-1, 4),
        id_map,
    )


@kernel
def _word(data):
    """The first 8 bytes as one little-endian 64-bit word (bit p of the frame is bit p)."""
    w = np.uint64(0)
    for b in range(8):
        w |= np.uint64(data[b]) << np.uint64(8 * b)
    return w


@kernel
def decode_into(sig_i, sig_f, first, count, data, out, o):
    """Physical values (DBC units) of a message's signals into out[o:o + count]."""
    w = _word(data)
    for q in range(count):
        row = first + q
        out[o + q] = _raw(sig_i, row, w) * sig_f[row, S_SCALE] + sig_f[row, S_OFFSET]


@kernel
def decode_signal_rows(msg_i, sig_i, sig_f, m, row, ts, ids, flags, dlen, data, k, out_t, out_v):
    """Of frames 0..k-1, those of message m (its id and length, no flag) whose checksum
    holds: their times into out_t and signal row's value (DBC units) into out_v, in
    order; returns how many."""
    n = 0
    length = msg_i[m, M_LEN]
    for j in range(k):
        if ids[j] != msg_i[m, M_ID] or dlen[j] != length or flags[j] != 0:
            continue
        if checksum_ok(msg_i, m, data[j], length):
            out_t[n] = ts[j]
            decode_into(sig_i, sig_f, row, 1, data[j], out_v, n)  # the one signal, from row
            n += 1
    return n


@kernel
def _raw(sig_i, row, w):
    """Signal row's raw value (signed as the DBC says) in the frame's word w."""
    n = sig_i[row, S_NBITS]
    if sig_i[row, S_LSB] >= 0:
        raw = np.int64((w >> np.uint64(sig_i[row, S_LSB])) & np.uint64((1 << n) - 1))
    else:
        raw = 0
        for j in range(n):
            raw |= np.int64((w >> np.uint64(sig_i[row, S_POS0 + j])) & np.uint64(1)) << j
    if sig_i[row, S_SIGNED] and raw >> (n - 1):
        raw -= 1 << n
    return raw


@kernel
def frame_counter(msg_i, sig_i, m, data):
    """The alive counter of a frame of message m (-1: the message has none)."""
    row = msg_i[m, M_CTR]
    if row == CTR_E2E:
        return np.int64(data[1] & 0x0F)
    if row < 0:
        return np.int64(-1)
    return _raw(sig_i, row, _word(data))


@kernel
def checksum_ok(msg_i, m, data, n):
    """Whether a frame's checksum or CRC holds under message m's protection (n bytes)."""
    prot = msg_i[m, M_PROT]
    if prot == P_E2E_P01:
        return crc_p01_mode(data, n, msg_i[m, M_DATA_ID], msg_i[m, M_ID_MODE]) == data[0]
    if prot == P_E2E_P02:
        return crc_p02(data, n, msg_i[m, M_P02 + (data[1] & 0x0F)]) == data[0]
    if prot == P_TOYOTA:
        return toyota_sum(data, n, msg_i[m, M_ID]) == data[n - 1]
    return True


@kernel
def pack_word(sig_i, sig_f, first, count, values):
    """Physical values (DBC units) of a message's signals packed into one 64-bit word."""
    w = np.uint64(0)
    for q in range(count):
        row = first + q
        # Saturated at the signal's range (NaN bounds: none); a value that is not finite
        # packs as 0, as there is no bit pattern for "unknown" in these signals.
        v = values[q]
        if not np.isfinite(v):
            v = 0.0
        lo = sig_f[row, S_MIN]
        hi = sig_f[row, S_MAX]
        if lo == lo and v < lo:
            v = lo
        if hi == hi and v > hi:
            v = hi
        # cantools divides unless the value is an exact multiple of the scale, where its
        # divmod quotient is that same x / scale; then it rounds half to even, as round does.
        raw = round((v - sig_f[row, S_OFFSET]) / sig_f[row, S_SCALE])
        n = sig_i[row, S_NBITS]
        bits = np.uint64(raw & ((1 << n) - 1))
        if sig_i[row, S_LSB] >= 0:
            w |= bits << np.uint64(sig_i[row, S_LSB])
        else:
            for j in range(n):
                w |= ((bits >> np.uint64(j)) & np.uint64(1)) << np.uint64(sig_i[row, S_POS0 + j])
    return w


@kernel
def encode_into(sig_i, sig_f, first, count, frame_id, values, counter, data):
    """Pack physical values (DBC units) of a message's signals, the alive counter and the
    Profile 1 CRC into the 8 bytes `data`."""
    w = pack_word(sig_i, sig_f, first, count, values)
    w = (w & ~np.uint64(0xFFF)) | np.uint64((counter & 0x0F) << 8)  # CRC byte, counter nibble
    for b in range(8):
        data[b] = (w >> np.uint64(8 * b)) & np.uint64(0xFF)
    data[0] = crc_p01(data, frame_id)


@kernel
def seal_p01_rows(data, frame_id):
    """The E2E Profile 1 CRC (Data ID = frame ID, mode BOTH) of each 8-byte row, in byte 0."""
    for r in range(data.shape[0]):
        data[r, 0] = crc_p01(data[r], frame_id)


@kernel
def pack_rows(sig_i, sig_f, first, count, values, data):
    """Row r of values (n, count) packed into data[r] (8 bytes), no header: the signals only."""
    for r in range(values.shape[0]):
        w = pack_word(sig_i, sig_f, first, count, values[r])
        for b in range(8):
            data[r, b] = (w >> np.uint64(8 * b)) & np.uint64(0xFF)


@kernel
def rx_check(msg_i, sig_i, sig_f, id_map, rx_i, rx_f, other, ts, arbitration_id, flags, dlen, data):
    """Check one frame at the receiver; returns (message index or -1, status or -1).

    Error, remote and FD frames, unknown identifiers and messages this receiver does
    not want are counted in `other` and get status -1. A wanted message gets OK,
    REPEATED, WRONG_SEQUENCE, WRONG_CRC, WRONG_DLC or (flagged F_UNAUTH by the input
    verifier) AUTH_FAILED; an OK frame's values replace the held ones. A failing frame
    (not a repeat) marks the message bad until the next OK."""
    if flags & (F_ERROR | F_REMOTE | F_FD):
        other[ERROR_FRAME if flags & F_ERROR else REMOTE_FRAME if flags & F_REMOTE else FD_FRAME] += 1
        return -1, -1
    m = -1
    if not flags & F_EXTENDED and 0 <= arbitration_id < 2048:
        m = id_map[arbitration_id]
    if m < 0 or rx_i[m, RX_WANTED] == 0:
        # Other messages of the contract are traffic for other nodes, not an error.
        other[OTHER_CONTRACT_ID if m >= 0 else UNKNOWN_ID] += 1
        return -1, -1
    if dlen != msg_i[m, M_LEN]:
        rx_i[m, RX_COUNTS + WRONG_DLC] += 1
        rx_i[m, RX_BAD] = WRONG_DLC
        return m, WRONG_DLC
    if flags & F_UNAUTH:  # not authentic or not fresh: neither its values nor its counter count
        rx_i[m, RX_COUNTS + AUTH_FAILED] += 1
        rx_i[m, RX_BAD] = AUTH_FAILED
        return m, AUTH_FAILED
    if msg_i[m, M_PROT] == P_E2E_P01 and msg_i[m, M_ID_MODE] == ID_BOTH and dlen == 8:
        good = crc_p01(data, msg_i[m, M_DATA_ID]) == data[0]  # today's contract: the short way
    else:
        good = checksum_ok(msg_i, m, data, dlen)
    counter = frame_counter(msg_i, sig_i, m, data) if good else -1
    if not good:
        status = WRONG_CRC
    elif counter < 0:
        status = OK  # no counter: nothing to sequence
    else:
        modulo = msg_i[m, M_MOD]
        last = rx_i[m, RX_COUNTER]
        if counter >= modulo:
            status = WRONG_SEQUENCE
        elif last < 0:
            status = OK
        else:
            delta = (counter - last) % modulo
            status = REPEATED if delta == 0 else OK if delta <= MAX_DELTA_COUNTER else WRONG_SEQUENCE
        if status != REPEATED and counter < modulo:
            rx_i[m, RX_COUNTER] = counter  # re-synchronise on a wrong sequence, as Profile 1 does
    rx_i[m, RX_COUNTS + status] += 1
    if status == OK:
        decode_into(sig_i, sig_f, msg_i[m, M_FIRST], msg_i[m, M_COUNT], data, rx_f[m], RX_VALUES)
        rx_f[m, RX_TS] = ts
        rx_i[m, RX_BAD] = -1
    elif status != REPEATED:
        rx_i[m, RX_BAD] = status
    return m, status


@kernel
def rx_wanted(id_map, rx_i, arbitration_id, flags):
    """Message index of a frame the receiver checks, -1 for any other frame."""
    if flags & (F_ERROR | F_REMOTE | F_FD | F_EXTENDED) or not 0 <= arbitration_id < 2048:
        return -1
    m = id_map[arbitration_id]
    return m if m >= 0 and rx_i[m, RX_WANTED] else -1


@kernel
def rx_fresh(msg_f, rx_i, rx_f, m, t, max_age_s):
    """OK when message m's last frame was good and is within its timeout at time t;
    NO_NEW_DATA when it never came or timed out; else the status of the failing frame
    since the last good one (a repeat does not invalidate); STALE when good and within
    the timeout but older than max_age_s."""
    return fresh(rx_f[m, RX_TS], rx_i[m, RX_BAD], msg_f[m, M_TIMEOUT], t, max_age_s)


@kernel
def fresh(last_ts, bad, timeout_s, t, max_age_s):
    """`rx_fresh` on a receiver state held apart: time of the last good frame (NaN:
    none), the failing status since it (-1: none) and the message's timeout."""
    if not last_ts == last_ts or t - last_ts > timeout_s:
        return NO_NEW_DATA
    if bad >= 0:
        return bad
    return STALE if t - last_ts > max_age_s else OK


flush_stale(globals(), KERNEL_SOURCES)  # cached kernels are stale when what they compile in changes

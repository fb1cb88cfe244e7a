"""candump -l lines, parsed and written by compiled code over byte buffers.

A line is `(1700000000.123456) can0 123#DEADBEEF`, optionally followed by ` T` or ` R`
(direction); 4..8-digit identifiers are extended, `123#R` (`R5`) is a remote frame,
`123##1DEAD` a CAN FD frame (flags nibble, then data). `parse_block` turns a block of
bytes into the arrays of a `frames.Frames` block at a few tens of nanoseconds a line;
`sbw_can.bus.logs` reads the file into the block and reports.

Timestamps are exactly Python's `float(text)`: with at most 15 digits the decimal is an
integer N < 2^53 over 10^d, both exact in binary, so one IEEE division rounds it
correctly; longer timestamps are left to Python (`slow` rows).
"""

from __future__ import annotations

import numpy as np

from firmware_model.kernel_cache import flush_stale
from sbw_can._jit import KERNEL_SOURCES, kernel
from sbw_can.bus.frames import F_EXTENDED, F_FD, F_REMOTE, MAX_DATA

# ci: counters and state kept across blocks
CHAN_LEN, LINENO, FRAMES, OTHER_BUS, MALFORMED, SKIP, N_CI = range(7)
MAX_CHANNEL = 255
MAX_EXAMPLES = 10
# Outcome of one line
LINE_FRAME, LINE_BLANK, LINE_MALFORMED, LINE_OTHER_BUS = range(4)
_POW10 = np.array([10.0**k for k in range(16)])
_HEX_UPPER = np.frombuffer(b"0123456789ABCDEF", dtype=np.uint8).copy()
# Byte classes by table, not by comparisons: hex data is random, and a branch per digit
# mispredicted half the time cost more than the rest of the line.
_HEXVAL = np.full(256, -1, dtype=np.int64)
for _i, _c in enumerate(b"0123456789ABCDEF"):
    _HEXVAL[_c] = _i
for _i, _c in enumerate(b"abcdef"):
    _HEXVAL[_c] = 10 + _i
_SPACE = np.zeros(256, dtype=np.bool_)
_SPACE[[9, 10, 11, 12, 13, 32]] = True


@kernel
def _space(b):
    return _SPACE[b]


@kernel
def _hex(b):
    return _HEXVAL[b]


@kernel
def _line(buf, a, b):
    """Parse buf[a:b] (no newline). Returns (outcome, timestamp digits as an integer,
    fraction digits, all digits, timestamp start, end, channel start, end, identifier,
    flags, data start, data bytes); only scalars, so the loop around it stays tight."""
    p = a
    if p >= b or buf[p] != 40:  # "("
        while p < b and _space(buf[p]):
            p += 1
        return (LINE_BLANK if p == b else LINE_MALFORMED), 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
    p += 1
    ts_a = p
    nd = 0
    num = 0
    while p < b and 48 <= buf[p] <= 57:
        if nd < 18:
            num = num * 10 + (np.int64(buf[p]) - 48)
        nd += 1
        p += 1
    n_int = nd
    if n_int == 0:
        return LINE_MALFORMED, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
    if p < b and buf[p] == 46:  # "."
        p += 1
        while p < b and 48 <= buf[p] <= 57:
            if nd < 18:
                num = num * 10 + (np.int64(buf[p]) - 48)
            nd += 1
            p += 1
    ts_b = p
    if p >= b or buf[p] != 41 or p + 1 >= b or not _space(buf[p + 1]):  # ") "
        return LINE_MALFORMED, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
    p += 1
    while p < b and _space(buf[p]):
        p += 1
    ch_a = p
    while p < b and not _space(buf[p]):
        p += 1
    ch_b = p
    if ch_b == ch_a or ch_b - ch_a > MAX_CHANNEL or p >= b:
        return LINE_MALFORMED, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
    while p < b and _space(buf[p]):
        p += 1
    ident = 0
    n_id = 0
    while p < b:
        h = _hex(buf[p])
        if h < 0:
            break
        ident = ident * 16 + h
        n_id += 1
        p += 1
    if n_id == 0 or n_id > 8 or p >= b or buf[p] != 35:  # "#"
        return LINE_MALFORMED, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
    p += 1
    fl = F_EXTENDED if n_id > 3 else 0
    data_a = p
    n_hex = 0
    if p < b and buf[p] == 82:  # "R": remote frame, optional length digit
        fl |= F_REMOTE
        p += 1
        if p < b and 48 <= buf[p] <= 57:
            p += 1
        data_a = p
    else:
        if p < b and buf[p] == 35:  # "##": CAN FD, flags nibble first
            fl |= F_FD
            p += 1
            if p < b and _hex(buf[p]) >= 0:
                p += 1
        data_a = p
        while p < b and _hex(buf[p]) >= 0:
            n_hex += 1
            p += 1
        if n_hex % 2 or n_hex > 2 * MAX_DATA:
            return LINE_MALFORMED, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
    q = p
    while p < b and _space(buf[p]):
        p += 1
    if p > q and p < b and (buf[p] == 84 or buf[p] == 82):  # direction "T" / "R"
        p += 1
        while p < b and _space(buf[p]):
            p += 1
    if p != b:
        return LINE_MALFORMED, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0
    return LINE_FRAME, num, nd - n_int, nd, ts_a, ts_b, ch_a, ch_b, ident, fl, data_a, n_hex // 2


@kernel
def parse_block(buf, n, final, chan, ci, ts, ids, flags, dlen, data, mal, slow):
    """Lines of buf[:n] into frame rows. Returns (bytes consumed, frames, malformed
    examples, slow rows). Stops before an incomplete last line unless `final`, and when
    the frame rows are full. mal rows: (line number, start, end) of malformed lines."""
    cap = ts.shape[0]
    k = 0
    nm = 0
    ns = 0
    p = 0
    if ci[SKIP]:
        # The rest of an over-long line already reported malformed.
        while p < n and buf[p] != 10:
            p += 1
        if p == n and not final:
            return n, 0, 0, 0
        ci[SKIP] = 0
        p += 1
    while p < n and k < cap:
        q = p
        while q < n and buf[q] != 10:
            q += 1
        if q == n and not final:
            if p == 0 and n == buf.shape[0]:
                # No newline in a whole block: not a candump line; drop it up to the next newline.
                ci[LINENO] += 1
                ci[MALFORMED] += 1
                if nm < mal.shape[0]:
                    mal[nm, 0] = ci[LINENO]
                    mal[nm, 1] = p
                    mal[nm, 2] = min(n, p + 120)
                    nm += 1
                ci[SKIP] = 1
                return n, k, nm, ns
            break
        ci[LINENO] += 1
        outcome, num, n_frac, nd, ts_a, ts_b, ch_a, ch_b, ident, fl, data_a, n_data = _line(buf, p, q)
        if outcome == LINE_FRAME:
            # The first bus of the log is the one replayed, unless the caller named one.
            n_ch = ch_b - ch_a
            if ci[CHAN_LEN] == 0:
                for x in range(n_ch):
                    chan[x] = buf[ch_a + x]
                ci[CHAN_LEN] = n_ch
            if ci[CHAN_LEN] != n_ch:
                outcome = LINE_OTHER_BUS
            else:
                for x in range(n_ch):
                    if chan[x] != buf[ch_a + x]:
                        outcome = LINE_OTHER_BUS
                        break
        if outcome == LINE_FRAME:
            if nd <= 15:
                ts[k] = num / _POW10[n_frac] if n_frac else float(num)
            else:
                ts[k] = np.nan
                slow[ns, 0] = k
                slow[ns, 1] = ts_a
                slow[ns, 2] = ts_b
                ns += 1
            ids[k] = ident
            flags[k] = fl
            dlen[k] = n_data
            for x in range(n_data):
                data[k, x] = _hex(buf[data_a + 2 * x]) * 16 + _hex(buf[data_a + 2 * x + 1])
            k += 1
            ci[FRAMES] += 1
        elif outcome == LINE_OTHER_BUS:
            ci[OTHER_BUS] += 1
        elif outcome == LINE_MALFORMED:
            ci[MALFORMED] += 1
            if nm < mal.shape[0]:
                mal[nm, 0] = ci[LINENO]
                mal[nm, 1] = p
                mal[nm, 2] = q
                nm += 1
        p = q + 1
    return min(p, n), k, nm, ns


@kernel
def format_lines(t, ids, d, lens, n, chan, chan_len, out):
    """`(t) chan ID#DATA` lines, as `logs.candump_line` writes them, for rows 0..n-1 of
    (t, ids, d), row r's first lens[r] data bytes, into out; returns the bytes written.
    `t` >= 0 is printed as Python's %.6f."""
    p = 0
    for r in range(n):
        arbitration_id = ids[r]
        sec = np.floor(t[r])
        micro = round((t[r] - sec) * 1e6)  # the subtraction is exact; round half to even as %.6f
        s = np.int64(sec)
        if micro >= 1000000:
            s += 1
            micro -= 1000000
        out[p] = 40
        p += 1
        # integer seconds, most significant digit first
        digits = 1
        x = s
        while x >= 10:
            x //= 10
            digits += 1
        x = s
        for j in range(digits - 1, -1, -1):
            out[p + j] = 48 + x % 10
            x //= 10
        p += digits
        out[p] = 46
        p += 1
        for j in range(5, -1, -1):
            out[p + j] = 48 + micro % 10
            micro //= 10
        p += 6
        out[p] = 41
        out[p + 1] = 32
        p += 2
        for j in range(chan_len):
            out[p + j] = chan[j]
        p += chan_len
        out[p] = 32
        p += 1
        nd = 3
        while arbitration_id >> (4 * nd) and nd < 8:
            nd += 1
        for j in range(nd):
            out[p + j] = _HEX_UPPER[(arbitration_id >> (4 * (nd - 1 - j))) & 0xF]
        p += nd
        out[p] = 35
        p += 1
        for j in range(lens[r]):
            out[p] = _HEX_UPPER[d[r, j] >> 4]
            out[p + 1] = _HEX_UPPER[d[r, j] & 0xF]
            p += 2
        out[p] = 10
        p += 1
    return p


flush_stale(globals(), KERNEL_SOURCES)  # cached kernels are stale when what they compile in changes

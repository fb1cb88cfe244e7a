"""Which frame each step reads: the monitor's inputs sampled by their slot, not by arrival.

Every input message (stream) q has a lattice of send slots, t0 + n * period, which
follows the earliest arrivals (a frame is never early, it can be late: a loaded sender
or bus). A frame takes the slot after its predecessor's by its alive counter (E2E's or
the vehicle's own), within what its arrival allows, or without one the slot nearest its
arrival, and the receiver state after it is held in a ring by slot. A step at
time t uses, of every input, the held state of its latest slot at or before t, and only
that one: a value held over from an older slot would be a sample out of its time,
which the residuals read as a fault, so such a step gets no value (STALE). A stream
slower than the steps is so sampled as its latest slot's frame, whose age is then up to
one of its cycles.

The records here are numba namedtuples of arrays, one vector per field, built inside
the engine's compiled entry from its plain array arguments (at no cost there) and
passed by name from then on.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from firmware_model.kernel_cache import flush_stale
from sbw_can._jit import KERNEL_SOURCES, kernel
from sbw_can.bus import wire

CLOCK = 0  # the stream whose lattice the steps follow (sbw_can.diag.inputs)
# A lattice follows its message's earliest arrivals down at once and up by at most this
# fraction of a cycle per frame: a sender clock up to 1000 ppm slower than ours (crystals
# are within 100 ppm), while a late frame barely moves it.
LEAK = 1e-3
RING = 8  # receiver states held per input, by slot (more than the STALE limit's 4)
NO_SLOT = -(1 << 40)


class Lattice(NamedTuple):
    """Per stream q (vectors of S): its slot lattice and the columns a step reads."""

    t0_s: np.ndarray  # float64: origin of the lattice
    last_s: np.ndarray  # float64: arrival of the latest frame
    period_s: np.ndarray  # float64: the message's cycle
    inv_period: np.ndarray  # float64: 1 / period_s
    slot: np.ndarray  # int64: highest slot taken (NO_SLOT: none)
    counted_slot: np.ndarray  # int64: slot of the latest frame with a trusted counter
    cols: np.ndarray  # (S, C) int64: rx_f columns the ring holds (-1: none)


class Ring(NamedTuple):
    """Per stream q and ring row h (S x RING): the receiver state after a slot's frame."""

    slot: np.ndarray  # int64: the slot held in the row (NO_SLOT: none)
    bad: np.ndarray  # int64: failing status since the last good frame (-1: none)
    ts_s: np.ndarray  # float64: time of the last good frame
    v: np.ndarray  # (S, RING, C) float64: the values of the columns `cols`


def new_lattice(periods_s: np.ndarray, cols: np.ndarray) -> Lattice:
    """A lattice of the given periods, not anchored; cols (S, C) the rx_f columns held."""
    n = periods_s.shape[0]
    return Lattice(
        np.zeros(n), np.zeros(n), periods_s.astype(np.float64), 1.0 / periods_s,
        np.full(n, NO_SLOT, dtype=np.int64), np.full(n, NO_SLOT, dtype=np.int64),
        np.ascontiguousarray(cols, dtype=np.int64),
    )  # fmt: skip


def new_ring(n: int, n_cols: int) -> Ring:
    return Ring(
        np.full((n, RING), NO_SLOT, dtype=np.int64),
        np.zeros((n, RING), dtype=np.int64),
        np.zeros((n, RING)),
        np.zeros((n, RING, n_cols)),
    )


@kernel
def anchor(lat, ring, ts):
    """Every lattice anchored at time ts, no frame taken."""
    for q in range(lat.t0_s.shape[0]):
        lat.t0_s[q] = ts
        lat.last_s[q] = ts
        lat.slot[q] = NO_SLOT
        lat.counted_slot[q] = NO_SLOT
        for h in range(RING):
            ring.slot[q, h] = NO_SLOT


@kernel
def place(lat, ring, rx_i, rx_f, late_s, q, m, status, prev_counter, counter, modulo, ts):
    """Put the receiver state after a frame of stream q (message m) in the frame's slot.

    A frame with a counter (`counter` -1: its message has none; `modulo` its wrap) that
    is OK or WRONG_SEQUENCE takes the last counted slot plus the counter's step, the
    turn after a long gap told by the time elapsed; a repeat, the last counted slot; a
    frame of a message without a counter, the slot nearest its arrival; one without a
    trusted counter, the one after the last taken, within its arrival's window (not
    sent after it came, not later than the allowance plus half a cycle). Only an OK
    frame may come any time before its slot. None goes before a slot already taken:
    frames of one identifier keep their order on CAN. An OK frame moves the lattice to
    its arrival when early, and up by LEAK of a cycle at most when late."""
    period = lat.period_s[q]
    x = (ts - lat.t0_s[q]) * lat.inv_period[q]  # the arrival in cycles of the lattice
    latest_slot = math.floor(x + 0.5)
    earliest_slot = math.ceil(x - late_s * lat.inv_period[q] - 0.5)
    counted = lat.counted_slot[q] != NO_SLOT and prev_counter >= 0
    has_counter = (status == wire.OK or status == wire.WRONG_SEQUENCE) and 0 <= counter < modulo
    if status == wire.REPEATED and counted:
        n = min(max(lat.counted_slot[q], earliest_slot), latest_slot)
    elif has_counter and counted:
        # The counter gives the slot modulo its wrap (15 for E2E P01). The time since the
        # message's last frame picks the turn: cycles elapsed beyond what the counter
        # counts, within two of a multiple of the wrap, are frames the counter cannot see
        # (a stream out for that many cycles or more); not the lattice: a stalled
        # sender's frames come late by any amount, their counters in sequence. A counter
        # of 4 values or fewer cannot tell a turn from jitter: it counts within its turn.
        delta = (counter - prev_counter) % modulo
        n = lat.counted_slot[q] + delta
        unseen = round((ts - lat.last_s[q]) * lat.inv_period[q]) - delta
        turns = (unseen + 2) // modulo
        if modulo > 4 and turns > 0 and unseen - turns * modulo <= 2:
            n += turns * modulo
        # A frame in sequence takes its slot however early it comes (a sender catching up
        # on a backlog sends its frames back to back), and the lattice follows it down;
        # out of sequence, the arrival bounds it.
        if n > latest_slot and status != wire.OK:
            n = latest_slot
    elif counter < 0:
        # A message without a counter: its arrival is all there is, so a frame takes the
        # slot nearest it. One later than half a cycle leaves its own slot empty (its
        # steps STALE), rather than fill it with the next frame's, newer value.
        n = latest_slot
    elif lat.slot[q] != NO_SLOT:
        n = min(max(lat.slot[q] + 1, earliest_slot), latest_slot)
    else:
        n = latest_slot
    n = max(n, lat.slot[q])
    if has_counter or status == wire.REPEATED:
        lat.counted_slot[q] = n
    lat.slot[q] = n
    lat.last_s[q] = ts
    bad = rx_i[m, wire.RX_BAD]
    if status == wire.OK:
        lag = ts - (lat.t0_s[q] + n * period)
        lat.t0_s[q] += lag if lag < 0.0 else min(lag, LEAK * period)
        if lag < -0.5 * period:
            # Over half a cycle before its slot: a sender catching up on a backlog, whose
            # messages' lattices move down one after the other, so that for a while a step
            # cannot tell which frames belong together. Its steps are flagged (STALE: the
            # values are not of their time), not diagnosed.
            bad = wire.STALE
    h = n % RING
    ring.slot[q, h] = n
    ring.bad[q, h] = bad
    # Only what a step reads, not the whole rx_f row
    ring.ts_s[q, h] = rx_f[m, wire.RX_TS]
    for c in range(lat.cols.shape[1]):
        col = lat.cols[q, c]
        if col >= 0:
            ring.v[q, h, c] = rx_f[m, col]


@kernel
def slot_at(lat, q, t):
    """Input q's latest slot at or before time t."""
    return math.floor((t - lat.t0_s[q]) * lat.inv_period[q])


@kernel
def held(ring, q, need):
    """Ring row of input q's receiver state of its latest slot at or before `need`, -1
    when none is held."""
    h = need % RING
    if ring.slot[q, h] == need:
        return h  # the slot's own frame, the usual case
    best = -1
    best_slot = NO_SLOT
    for h in range(RING):
        slot = ring.slot[q, h]
        if best_slot < slot <= need:
            best = h
            best_slot = slot
    return best


@kernel
def held_status(msg_f, ring, m, q, h, t, max_age_s):
    """`wire.rx_fresh` of input q (message m) on its held receiver state h at time t."""
    if h < 0:
        return wire.NO_NEW_DATA
    return wire.fresh(ring.ts_s[q, h], ring.bad[q, h], msg_f[m, wire.M_TIMEOUT], t, max_age_s)


@kernel
def cause(msg_f, ring, inv, m, q, need, t, max_age_s):
    """Stream q's part of the cause of an invalid step at t, whose slot of q is
    `need` (0: its value is good); returns (cause bits, ring row)."""
    h = held(ring, q, need)
    st = held_status(msg_f, ring, m, q, h, t, max_age_s)
    if st == wire.OK and ring.slot[q, h] < need:
        # The step's own frame is not in (later than the allowance, or lost): no value.
        st = wire.STALE
    if st == wire.OK:
        return 0, h
    inv[m, st] += 1
    return (st + 1) << (4 * q), h


flush_stale(globals(), KERNEL_SOURCES)  # cached kernels are stale when what they compile in changes

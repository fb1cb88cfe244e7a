"""The monitor engine: frames in, one core step per T_s, fault-status frames out.

Time is the input frames' own timestamps, never the wall clock, so a live session and a
replay of its recording take the same steps with the same inputs. Only the monitor's
input messages drive the clock: the daemon's kernel filter keeps the rest from it, and
in a replay they are counted and passed over, so that both see the same frames.

Frames are sampled by their place in each message's sequence, not by when they came.
Every input message has a lattice of send slots, t0 + n * cycle, which follows the
earliest arrivals (a frame is never early, it can be late: a loaded sender or bus), and
a frame takes the slot after its predecessor's by its E2E counter, within what its
arrival time allows. Steps follow the actuator's lattice: step k sits half a step after
the actuator's slot k, t_k = t_0 + (k + 1/2) T_s, and uses of every message the
receiver state after the frame of the latest slot at or before t_k. It runs as soon as
those frames are in, or once a frame (live: the clock) is past t_k by the late-frame
allowance (20 ms): a frame late by up to that is still read in its own step. Sampled by
arrival, a frame late by more than the half step was read a step late, and the
residuals took that for a fault: false yaw-rate diagnoses in the CI guest, and in 4 of
5 logs with 1 % of instants 2.5-7.5 ms late (tests/test_replay.py::
test_late_frames_are_read_in_their_own_step holds the status frames to the clean log's).

Inputs failing E2E, or older than 4 cycle times (STALE; the receiver's NO_NEW_DATA comes
at 10), make the step INPUT_INVALID: the core gets no values from them (NaN) and
re-initialises when they recover. The driver's command only scales the adaptive
thresholds: without it the core assumes the worst case and goes on diagnosing.

The per-frame work (E2E check, decode, sampling, core step, DIAG encode) is one
numba function, `_feed`, over preallocated arrays: the live daemon calls it with one
batch of frames, replay with a block of parsed frames, so both take the same steps with
the same bits. `MonitorEngine` is the Python face of those arrays.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

import firmware_model as fm
from firmware_model.core import THR1, THR2, step_kernel
from sbw_can.bus import wire
from sbw_can.bus.codec import STATUSES, Receiver, frame_flags
from sbw_can.bus.contract import INPUTS, Contract
from sbw_can.bus.wire import Frames, kernel

# The sampled inputs, q: the steps follow the first's lattice; the core's values come
# from the first three (the sensors), the driver's command only scales its thresholds.
Q_ACT, Q_YAW, Q_SPD, Q_DRV, N_Q = range(5)
Q_NAMES = ("SBW_Actuator", "ESC_Yaw", "ESC_Speed", "SBW_DriverCmd")
SENSOR_INPUTS = Q_NAMES[:Q_DRV]
# A step uses a sensor's frame of its own slot or none (STALE): the core run on a value
# held through a gap drifts from the plant and reads the gap as a fault (seen 22 ms
# after a stream stopped, on a virtual bus; and after the CI guest stalled a sender).
# A good frame older than four cycles is STALE too, long before the receiver's 10-cycle
# NO_NEW_DATA, and a stream silent that long is not waited for.
STALE_CYCLES = 4.0
MAX_GAP_S = 10.0  # a timestamp jump beyond this re-anchors the step grid instead of stepping through it
# A step waits up to four steps (20 ms) for a late frame, and goes without it after
# that (STALE). In the CI guest frames came up to 18 ms late in a quiet run (p99.9 6 ms),
# over 100 ms in a loaded one; on a vehicle bus they are late by well under 1 ms. The
# wait holds back the status frames while an input is missing, and the supervisor
# declares a monitor silent after 50 ms.
LATE_CYCLES = 4.0
# A lattice follows its message's earliest arrivals down at once and up by at most this
# fraction of a cycle per frame: a sender clock up to 1000 ppm slower than ours (crystals
# are within 100 ppm), while a late frame barely moves it.
LEAK = 1e-3
RING = 8  # receiver states held per message, by slot (more than the STALE limit's 4)

NO_SLOT = -(1 << 40)
# lat_f columns: lattice origin t0, arrival of the latest frame, cycle and its inverse;
# lat_i: highest slot taken, slot of the latest frame with a counter, the rx_f columns
# of the (up to two) signals the core reads
L_T0, L_LAST, L_P, L_INV_P = range(4)
L_SLOT, L_CSLOT, L_COL0, L_COL1 = range(4)
# ring_i columns: slot, failing status (RX_BAD); ring_f: time of the last good frame
# (RX_TS), the two signals' values
R_SLOT, R_BAD = 0, 1
R_TS, R_V0, R_V1 = 0, 1, 2

# ef: float64 engine state (the grid's origin is the actuator lattice's, lat_f[Q_ACT, L_T0])
LAST_TS, PEND_TS, T_S, MAX_GAP, RESYNC, LATE, N_EF = range(7)
# ei: int64 engine state; PHASE is where a frame stopped when the output filled:
# 0 not started, 1 running the steps due before it, 2 taken (running the steps it completes);
# PEND_M is the message index of the frame in hand
(
    ANCHORED,
    K,
    STEPS,
    FRAMES,
    BACKWARDS,
    JUMPS,
    BAD_TS,
    PREV_STATUS,
    PREV_DIAG,
    TX_COUNTER,
    PHASE,
    REANCHOR,
    PEND_M,
    N_EI,
) = range(14)
# sel: message indices and value columns the engine reads and writes
(ACT, ACT_I, ACT_D, YAW, YAW_R, SPD, SPD_V, DRV, DRV_HW, DIAG, DG_R1, DG_R2, DG_DIAG, DG_STATE, N_SEL) = (
    range(15)
)
# events (ev_i columns): step, kind, old, new, cause; ev_f: t, a, b
EV_STATUS, EV_DIAGNOSIS, EV_TIMEBASE = range(3)
# out_f columns
O_T, O_RHO1, O_RHO2, O_THR1, O_THR2 = range(5)
# out_i columns
O_STEP, O_DIAG, O_STATUS = range(3)


@dataclass(frozen=True, slots=True)
class StatusFrame:
    """One DIAG_FaultStatus frame as the monitor emits it."""

    t_s: float  # step time (frame timebase)
    step: int
    arbitration_id: int
    data: bytes
    rho1_deg: float
    rho2_deg: float
    diagnosis: fm.Diagnosis
    status: fm.Status
    threshold1_deg: float
    threshold2_deg: float


@dataclass
class Transition:
    t_s: float
    step: int
    what: str  # "diagnosis", "status" or "timebase"
    old: str
    new: str
    cause: str = ""


@dataclass
class EngineStats:
    frames: int = 0
    steps: int = 0
    time_backwards: int = 0
    time_jumps: int = 0
    bad_timestamps: int = 0
    invalid_steps: Counter = field(default_factory=Counter)  # "<message>.<status>" -> steps


@dataclass
class Outputs:
    """Preallocated status-frame rows and events of one call of the kernel."""

    f: np.ndarray  # (cap, 5) float64: t, rho1, rho2, thr1, thr2 (deg)
    i: np.ndarray  # (cap, 3) int64: step, diagnosis, status
    d: np.ndarray  # (cap, 8) uint8: the DIAG_FaultStatus bytes
    ev_f: np.ndarray  # (2 cap + 1, 3)
    ev_i: np.ndarray  # (2 cap + 1, 5)

    @classmethod
    def empty(cls, cap: int) -> Outputs:
        return cls(
            np.zeros((cap, 5)),
            np.zeros((cap, 3), dtype=np.int64),
            np.zeros((cap, 8), dtype=np.uint8),
            np.zeros((2 * cap + 1, 3)),
            np.zeros((2 * cap + 1, 5), dtype=np.int64),
        )


@kernel
def _next_t(ef, ei, lat_f):
    """Time of the next step on the grid, t_0 + (k + 1/2) T_s."""
    return lat_f[Q_ACT, L_T0] + (ei[K] + 0.5) * ef[T_S]


@kernel
def _anchor(ei, lat_f, lat_i, ring_i, ts):
    """The grid and every lattice anchored at time ts, no frame taken."""
    ei[K] = 0
    for q in range(N_Q):
        lat_f[q, L_T0] = ts
        lat_f[q, L_LAST] = ts
        lat_i[q, L_SLOT] = NO_SLOT
        lat_i[q, L_CSLOT] = NO_SLOT
        for h in range(RING):
            ring_i[q, h, R_SLOT] = NO_SLOT


@kernel
def _place(lat_f, lat_i, ring_f, ring_i, late, rx_i, rx_f, q, m, status, prev_counter, counter, ts):
    """Put the receiver state after a frame of input q (message m) in the frame's slot.

    A frame with a counter (OK, WRONG_SEQUENCE) takes the last counted slot plus the
    counter's step, the turn after a long gap told by the time elapsed; a repeat, the
    last counted slot; a frame without a trusted counter, the one after the last taken,
    within its arrival's window (not sent after it came, not later than the allowance
    plus half a cycle). Only an OK frame may come any time before its slot. None goes
    before a slot already taken: frames of one identifier keep their order on CAN. An
    OK frame moves the lattice to its arrival when early, and up by LEAK of a cycle at
    most when late."""
    P = lat_f[q, L_P]
    x = (ts - lat_f[q, L_T0]) * lat_f[q, L_INV_P]
    hi = math.floor(x + 0.5)
    lo = math.ceil(x - late * lat_f[q, L_INV_P] - 0.5)
    counted = lat_i[q, L_CSLOT] != NO_SLOT and prev_counter >= 0
    M = wire.COUNTER_MODULO
    has_counter = (status == wire.OK or status == wire.WRONG_SEQUENCE) and counter < M
    if status == wire.REPEATED and counted:
        n = min(max(lat_i[q, L_CSLOT], lo), hi)
    elif has_counter and counted:
        # The counter gives the slot modulo 15. The time since the message's last frame
        # picks the turn: cycles elapsed beyond what the counter counts, within two of a
        # multiple of 15, are frames the counter cannot see (a stream out for 15 cycles
        # or more). Not the lattice: a stalled sender's frames come late by any amount,
        # their counters in sequence.
        delta = (counter - prev_counter) % M
        n = lat_i[q, L_CSLOT] + delta
        unseen = round((ts - lat_f[q, L_LAST]) * lat_f[q, L_INV_P]) - delta
        turns = (unseen + 2) // M
        if turns > 0 and unseen - turns * M <= 2:
            n += turns * M
        # A frame in sequence takes its slot however early it comes (a sender catching up
        # on a backlog sends its frames back to back), and the lattice follows it down;
        # out of sequence, the arrival bounds it.
        if n > hi and status != wire.OK:
            n = hi
    else:
        n = min(max(lat_i[q, L_SLOT] + 1, lo), hi) if lat_i[q, L_SLOT] != NO_SLOT else hi
    n = max(n, lat_i[q, L_SLOT])
    if has_counter or status == wire.REPEATED:
        lat_i[q, L_CSLOT] = n
    lat_i[q, L_SLOT] = n
    lat_f[q, L_LAST] = ts
    bad = rx_i[m, wire.RX_BAD]
    if status == wire.OK:
        lag = ts - (lat_f[q, L_T0] + n * P)
        lat_f[q, L_T0] += lag if lag < 0.0 else min(lag, LEAK * P)
        if lag < -0.5 * P:
            # Over half a cycle before its slot: a sender catching up on a backlog, whose
            # messages' lattices move down one after the other, so that for a while a step
            # cannot tell which frames belong together. Its steps are flagged (STALE: the
            # values are not of their time), not diagnosed.
            bad = wire.STALE
    h = n % RING
    ring_i[q, h, R_SLOT] = n
    ring_i[q, h, R_BAD] = bad
    # Only what a step reads, not the whole rx_f row
    ring_f[q, h, R_TS] = rx_f[m, wire.RX_TS]
    ring_f[q, h, R_V0] = rx_f[m, lat_i[q, L_COL0]]
    ring_f[q, h, R_V1] = rx_f[m, lat_i[q, L_COL1]]


@kernel
def _slot_at(lat_f, q, t):
    """Input q's latest slot at or before time t."""
    return math.floor((t - lat_f[q, L_T0]) * lat_f[q, L_INV_P])


@kernel
def _held(ring_i, q, need):
    """Ring row of input q's receiver state of its latest slot at or before `need`, -1
    when none is held."""
    h = need % RING
    if ring_i[q, h, R_SLOT] == need:
        return h  # the slot's own frame, the usual case
    best = -1
    best_slot = NO_SLOT
    for h in range(RING):
        slot = ring_i[q, h, R_SLOT]
        if best_slot < slot <= need:
            best = h
            best_slot = slot
    return best


@kernel
def _held_status(msg_f, ring_f, ring_i, m, q, h, t, max_age_s):
    """`wire.rx_fresh` of input q (message m) on its held receiver state h at time t."""
    if h < 0:
        return wire.NO_NEW_DATA
    return wire.fresh(ring_f[q, h, R_TS], ring_i[q, h, R_BAD], msg_f[m, 1], t, max_age_s)


@kernel
def _cause(msg_f, ring_f, ring_i, inv, m, q, need, t, max_age_s):
    """Sensor input q's part of the cause of an invalid step at t, whose slot of q is
    `need` (0: its value is good); returns (cause bits, ring row)."""
    h = _held(ring_i, q, need)
    st = _held_status(msg_f, ring_f, ring_i, m, q, h, t, max_age_s)
    if st == wire.OK and ring_i[q, h, R_SLOT] < need:
        # The step's own frame is not in (later than the allowance, or lost): a held
        # older value would be a sample out of its time, which the residuals read as a
        # fault (seen after stalls of the sender), so the step has no value from it.
        st = wire.STALE
    if st == wire.OK:
        return 0, h
    inv[m, st] += 1
    return (st + 1) << (4 * q), h


@kernel
def _ready(ef, ei, lat_f, lat_i):
    """The next step's frames are all in: every input has reached the slot the step
    uses, but for inputs silent past their STALE limit (not waited for; the actuator,
    whose slots are the steps, always is)."""
    t = _next_t(ef, ei, lat_f)
    for q in range(N_Q):
        if lat_i[q, L_SLOT] < _slot_at(lat_f, q, t):
            if q == Q_ACT or lat_f[q, L_LAST] >= t - STALE_CYCLES * lat_f[q, L_P]:
                return False
    return True


@kernel
def _step(
    c,
    s,
    msg_i,
    msg_f,
    sig_i,
    sig_f,
    lat_f,
    ring_f,
    ring_i,
    ef,
    ei,
    inv,
    sel,
    stale,
    scratch,
    o_f,
    o_i,
    o_d,
    n,
    ev_f,
    ev_i,
    e,
):
    """Step k of the grid into output row n and events from e; returns the new event count."""
    t = _next_t(ef, ei, lat_f)
    ca, ha = _cause(msg_f, ring_f, ring_i, inv, sel[ACT], Q_ACT, ei[K], t, stale[Q_ACT])
    cy, hy = _cause(msg_f, ring_f, ring_i, inv, sel[YAW], Q_YAW, _slot_at(lat_f, Q_YAW, t), t, stale[Q_YAW])
    cs, hs = _cause(msg_f, ring_f, ring_i, inv, sel[SPD], Q_SPD, _slot_at(lat_f, Q_SPD, t), t, stale[Q_SPD])
    hd = _held(ring_i, Q_DRV, _slot_at(lat_f, Q_DRV, t))
    cause = ca | cy | cs
    if cause:
        i = r = d = v = math.nan
    else:
        i = ring_f[Q_ACT, ha, R_V0]
        d = math.radians(ring_f[Q_ACT, ha, R_V1])
        r = math.radians(ring_f[Q_YAW, hy, R_V0])
        v = ring_f[Q_SPD, hs, R_V0]
    hw = math.nan
    if _held_status(msg_f, ring_f, ring_i, sel[DRV], Q_DRV, hd, t, math.inf) == wire.OK:
        hw = math.radians(ring_f[Q_DRV, hd, R_V0])
    y1, y2, dg, status = step_kernel(c, s, i, r, d, v, hw)
    rho1 = math.degrees(y1)
    rho2 = math.degrees(y2)
    dm = sel[DIAG]
    first = msg_i[dm, 2]
    # encode_into saturates at the signal's range (a residual beyond 32 deg is "large")
    scratch[sel[DG_R1]] = rho1
    scratch[sel[DG_R2]] = rho2
    scratch[sel[DG_DIAG]] = dg
    scratch[sel[DG_STATE]] = status
    wire.encode_into(sig_i, sig_f, first, msg_i[dm, 3], msg_i[dm, 0], scratch, ei[TX_COUNTER], o_d[n])
    ei[TX_COUNTER] = (ei[TX_COUNTER] + 1) % wire.COUNTER_MODULO
    step = ei[STEPS]
    o_f[n, O_T] = t
    o_f[n, O_RHO1] = rho1
    o_f[n, O_RHO2] = rho2
    o_f[n, O_THR1] = math.degrees(s[THR1])
    o_f[n, O_THR2] = math.degrees(s[THR2])
    o_i[n, O_STEP] = step
    o_i[n, O_DIAG] = dg
    o_i[n, O_STATUS] = status
    if status != ei[PREV_STATUS]:
        ev_f[e, 0] = t
        ev_i[e, 0] = step
        ev_i[e, 1] = EV_STATUS
        ev_i[e, 2] = ei[PREV_STATUS]
        ev_i[e, 3] = status
        ev_i[e, 4] = cause if status == 3 else 0
        ei[PREV_STATUS] = status
        e += 1
    if dg != ei[PREV_DIAG]:
        ev_f[e, 0] = t
        ev_f[e, 1] = rho1
        ev_f[e, 2] = rho2
        ev_i[e, 0] = step
        ev_i[e, 1] = EV_DIAGNOSIS
        ev_i[e, 2] = ei[PREV_DIAG]
        ev_i[e, 3] = dg
        ei[PREV_DIAG] = dg
        e += 1
    ei[K] += 1
    ei[STEPS] += 1
    return e


@kernel
def _run_steps(t, ready, c, s, msg_i, msg_f, sig_i, sig_f, lat_f, lat_i, ring_f, ring_i, ef, ei, inv, sel,
               stale, scratch, o_f, o_i, o_d, n, ev_f, ev_i, e):  # fmt: skip
    """The steps whose time is before t by more than the late-frame allowance and (ready)
    those whose frames are in, into output rows n.., events e..; returns (rows, events,
    complete), not complete when the outputs filled first."""
    while _next_t(ef, ei, lat_f) + ef[LATE] < t or (ready and _ready(ef, ei, lat_f, lat_i)):
        if n == o_f.shape[0] or e > ev_f.shape[0] - 3:  # room for one step's events
            return n, e, False
        e = _step(c, s, msg_i, msg_f, sig_i, sig_f, lat_f, ring_f, ring_i, ef, ei, inv, sel, stale,
                  scratch, o_f, o_i, o_d, n, ev_f, ev_i, e)  # fmt: skip
        n += 1
    return n, e, True


@kernel
def _feed(
    c, s, msg_i, msg_f, sig_i, sig_f, id_map, rx_i, rx_f, other, lat_f, lat_i, ring_f, ring_i, q_of,
    ef, ei, inv, sel, stale, scratch,
    ts_in, ids, flags, dlen, data, start, stop, t_until, o_f, o_i, o_d, ev_f, ev_i,
):  # fmt: skip
    """Frames start..stop-1 through the engine, then (t_until finite) the steps due by
    t_until. Returns (next frame, rows written, events written, done); stops early (not
    done), to be called again from the frame it returns, when the outputs are full."""
    ev_cap = ev_f.shape[0] - 3  # room for one frame's events
    n = 0
    e = 0
    j = start
    while j < stop:
        if ei[PHASE] == 0:
            if e > ev_cap:
                return j, n, e, False
            ei[FRAMES] += 1
            ei[PEND_M] = wire.rx_wanted(id_map, rx_i, ids[j], flags[j])
            if ei[PEND_M] < 0:
                # Not an input: counted, and it does not move the step clock either, as
                # the live daemon's kernel filter keeps it from the engine altogether.
                wire.rx_check(
                    msg_i, sig_i, sig_f, id_map, rx_i, rx_f, other, 0.0, ids[j], flags[j], dlen[j], data[j]
                )
                j += 1
                continue
            ts = ts_in[j]
            if not math.isfinite(ts):
                ei[BAD_TS] += 1
                j += 1
                continue
            ei[REANCHOR] = 0
            if ei[ANCHORED] == 0:
                ei[ANCHORED] = 1
                _anchor(ei, lat_f, lat_i, ring_i, ts)
            elif ts < ef[LAST_TS]:
                # Out of order: take the frame into the current step, do not step backwards.
                ei[BACKWARDS] += 1
                ts = ef[LAST_TS]
            elif ts - _next_t(ef, ei, lat_f) > ef[MAX_GAP]:
                ei[JUMPS] += 1
                ev_f[e, 0] = ts
                ev_f[e, 1] = ef[LAST_TS]
                ev_f[e, 2] = ts
                ev_i[e, 0] = ei[STEPS]
                ev_i[e, 1] = EV_TIMEBASE
                e += 1
                _anchor(ei, lat_f, lat_i, ring_i, ts)
            else:
                # Inputs silent past every timeout (all NO_NEW_DATA): step through the
                # silence, then anchor the lattices at this frame again, as at the start.
                ei[REANCHOR] = ts - ef[LAST_TS] > ef[RESYNC]
            ef[PEND_TS] = ts
            ei[PHASE] = 1
        ts = ef[PEND_TS]
        if ei[PHASE] == 1:
            # Steps past waiting for late frames (after a silence: every step before this
            # frame); the test first, as a call with all these arrays costs.
            t_due = ts + ef[LATE] if ei[REANCHOR] else ts
            if _next_t(ef, ei, lat_f) + ef[LATE] < t_due:
                n, e, complete = _run_steps(t_due, False, c, s, msg_i, msg_f, sig_i, sig_f, lat_f, lat_i,
                    ring_f, ring_i, ef, ei, inv, sel, stale, scratch, o_f, o_i, o_d, n, ev_f, ev_i,
                    e)  # fmt: skip
                if not complete:
                    return j, n, e, False
            if ei[REANCHOR]:
                _anchor(ei, lat_f, lat_i, ring_i, ts)
                ei[REANCHOR] = 0
            ef[LAST_TS] = ts
            prev_counter = rx_i[ei[PEND_M], wire.RX_COUNTER]
            m, status = wire.rx_check(
                msg_i, sig_i, sig_f, id_map, rx_i, rx_f, other, ts, ids[j], flags[j], dlen[j], data[j]
            )
            q = q_of[m]
            if q >= 0:
                _place(lat_f, lat_i, ring_f, ring_i, ef[LATE], rx_i, rx_f, q, m, status, prev_counter,
                       data[j, 1] & 0x0F, ts)  # fmt: skip
            ei[PHASE] = 2
        # The steps this frame completes
        if _ready(ef, ei, lat_f, lat_i):
            n, e, complete = _run_steps(ts, True, c, s, msg_i, msg_f, sig_i, sig_f, lat_f, lat_i, ring_f,
                ring_i, ef, ei, inv, sel, stale, scratch, o_f, o_i, o_d, n, ev_f, ev_i, e)  # fmt: skip
            if not complete:
                return j, n, e, False
        ei[PHASE] = 0
        j += 1
    if ei[ANCHORED] and math.isfinite(t_until):
        n, e, complete = _run_steps(t_until, True, c, s, msg_i, msg_f, sig_i, sig_f, lat_f, lat_i, ring_f,
            ring_i, ef, ei, inv, sel, stale, scratch, o_f, o_i, o_d, n, ev_f, ev_i, e)  # fmt: skip
        return j, n, e, complete
    return j, n, e, True


class MonitorEngine:
    """Deterministic frame-driven monitor around the core's step (`firmware_model`)."""

    def __init__(self, cal: fm.Calibration, contract: Contract, capacity: int = 4096) -> None:
        self.cal = cal
        self.contract = contract
        self.rx = Receiver(contract, INPUTS)
        self.state = fm.State()
        self.transitions: list[Transition] = []
        self._first_diag: StatusFrame | None = None
        lay = self.layout = contract.layout
        self.ef = np.zeros(N_EF)
        self.ef[T_S] = cal.T_s_s
        self.ef[MAX_GAP] = MAX_GAP_S
        self.ef[RESYNC] = max(contract.timeout_s(n) for n in SENSOR_INPUTS)
        if not math.isclose(contract.cycle_s(Q_NAMES[Q_ACT]), cal.T_s_s):
            raise ValueError(
                f"the steps follow {Q_NAMES[Q_ACT]}'s frames: its cycle must be T_s = {cal.T_s_s * 1e3:g} ms"
            )
        self.ef[LATE] = LATE_CYCLES * cal.T_s_s
        self.ef[LAST_TS] = -math.inf
        self.ei = np.zeros(N_EI, dtype=np.int64)
        self.ei[PREV_STATUS] = -1
        self.inv = np.zeros((len(lay.names), wire.N_STATUS), dtype=np.int64)
        self.sel = np.array(
            [
                lay.index("SBW_Actuator"),
                lay.signal("SBW_Actuator", "MotorCurrent"),
                lay.signal("SBW_Actuator", "SteerAngle"),
                lay.index("ESC_Yaw"),
                lay.signal("ESC_Yaw", "YawRate"),
                lay.index("ESC_Speed"),
                lay.signal("ESC_Speed", "VehicleSpeed"),
                lay.index("SBW_DriverCmd"),
                lay.signal("SBW_DriverCmd", "HandwheelAngle"),
                lay.index("DIAG_FaultStatus"),
                *(
                    lay.signal("DIAG_FaultStatus", s)
                    for s in ("Residual1", "Residual2", "Diagnosis", "MonitorState")
                ),
            ],
            dtype=np.int64,
        )
        self.stale = np.array([*(STALE_CYCLES * contract.cycle_s(n) for n in SENSOR_INPUTS), math.inf])
        self.q_of = np.full(len(lay.names), -1, dtype=np.int64)
        for q, name in enumerate(Q_NAMES):
            self.q_of[lay.index(name)] = q
        self.lat_i = np.zeros((N_Q, 4), dtype=np.int64)
        reads = ((ACT_I, ACT_D), (YAW_R, YAW_R), (SPD_V, SPD_V), (DRV_HW, DRV_HW))
        self.lat_i[:, L_COL0 : L_COL1 + 1] = wire.RX_VALUES + self.sel[np.array(reads)]
        self.lat_f = np.zeros((N_Q, 4))
        self.lat_f[:, L_P] = [contract.cycle_s(n) for n in Q_NAMES]
        self.lat_f[:, L_INV_P] = 1.0 / self.lat_f[:, L_P]
        self.ring_f = np.zeros((N_Q, RING, 3))
        self.ring_i = np.zeros((N_Q, RING, 2), dtype=np.int64)
        self.scratch = np.zeros(max(lay.max_signals, 1))
        self.out = Outputs.empty(capacity)
        self._one = Frames.empty(1)
        self.diag_id = int(lay.msg_i[self.sel[DIAG], 0])
        # The arrays are updated in place, so the argument lists are built once.
        self._state_args = (
            cal.buffer, self.state.s, lay.msg_i, lay.msg_f, lay.sig_i, lay.sig_f, lay.id_map, self.rx.rx_i,
            self.rx.rx_f, self.rx.other, self.lat_f, self.lat_i, self.ring_f, self.ring_i, self.q_of,
            self.ef, self.ei, self.inv, self.sel, self.stale, self.scratch,
        )  # fmt: skip
        o = self.out
        self._out_args = (o.f, o.i, o.d, o.ev_f, o.ev_i)
        # Load (or compile) the kernel now, not at the first frame: a daemon reports
        # READY after this, and its watchdog must not wait on a compiler.
        self._call(self._one, 0, 0, math.nan)

    @property
    def next_step_t(self) -> float | None:
        if not self.ei[ANCHORED]:
            return None
        return float(self.lat_f[Q_ACT, L_T0] + (self.ei[K] + 0.5) * self.ef[T_S])

    @property
    def last_frame_t(self) -> float | None:
        """Timestamp of the latest frame taken (the engine's timebase), None before any."""
        t = float(self.ef[LAST_TS])
        return t if math.isfinite(t) else None

    @property
    def empty_block(self) -> Frames:
        """A block to pass with stop=0 (steps only)."""
        return self._one

    @property
    def first_diagnosis(self) -> StatusFrame | None:
        """The status frame at which a diagnosis was first latched."""
        return self._first_diag

    @property
    def stats(self) -> EngineStats:
        inv: Counter = Counter()
        for m, name in enumerate(self.layout.names):
            for code, k in enumerate(self.inv[m].tolist()):
                if k:
                    inv[f"{name}.{STATUSES[code].value}"] = k
        ei = self.ei
        return EngineStats(
            int(ei[FRAMES]), int(ei[STEPS]), int(ei[BACKWARDS]), int(ei[JUMPS]), int(ei[BAD_TS]), inv
        )

    def _call(self, fr: Frames, start: int, stop: int, t_until: float) -> tuple[int, int, bool]:
        steps_before = int(self.ei[STEPS])
        j, n, e, done = _feed(
            *self._state_args,
            fr.ts,
            fr.ids,
            fr.flags,
            fr.dlen,
            fr.data,
            start,
            stop,
            t_until,
            *self._out_args,
        )
        if e:
            self._events(e, steps_before)
        return j, n, done

    def _events(self, e: int, steps_before: int) -> None:
        o = self.out
        for (t, a, b), (step, kind, old, new, cause) in zip(
            o.ev_f[:e].tolist(), o.ev_i[:e].tolist(), strict=True
        ):
            if kind == EV_TIMEBASE:
                self.transitions.append(
                    Transition(
                        t, step, "timebase", f"{a:.6f}", f"{b:.6f}", "timestamp jump, step grid re-anchored"
                    )
                )
            elif kind == EV_STATUS:
                why = ", ".join(
                    f"{name} {STATUSES[code - 1].value}"
                    for q, name in enumerate(SENSOR_INPUTS)
                    if (code := (cause >> (4 * q)) & 0xF)
                )
                old_name = fm.Status(old).name if old >= 0 else "-"
                self.transitions.append(Transition(t, step, "status", old_name, fm.Status(new).name, why))
            else:
                self.transitions.append(
                    Transition(
                        t,
                        step,
                        "diagnosis",
                        fm.Diagnosis(old).name,
                        fm.Diagnosis(new).name,
                        f"rho1' {a:+.3f} deg, rho2' {b:+.3f} deg",
                    )
                )
                if self._first_diag is None and new != 0:
                    self._first_diag = self.row(step - steps_before)

    def row(self, n: int) -> StatusFrame:
        """Row n of the last call's outputs as a StatusFrame."""
        f = self.out.f[n].tolist()
        step, dg, st = self.out.i[n].tolist()
        return StatusFrame(
            f[O_T], step, self.diag_id, self.out.d[n].tobytes(), f[O_RHO1], f[O_RHO2],
            fm.Diagnosis(dg), fm.Status(st), f[O_THR1], f[O_THR2],
        )  # fmt: skip

    def _frames(self, fr: Frames, stop: int, t_until: float) -> list[StatusFrame]:
        out: list[StatusFrame] = []
        for n in self.feed_block(fr, stop, t_until):
            out += [self.row(k) for k in range(n)]
        return out

    def feed(
        self,
        ts: float,
        arbitration_id: int,
        data: bytes,
        is_extended: bool = False,
        is_remote: bool = False,
        is_error: bool = False,
        is_fd: bool = False,
    ) -> list[StatusFrame]:
        """Take one received frame; returns the status frames of the steps it completes."""
        self._one.put(0, ts, arbitration_id, frame_flags(is_extended, is_remote, is_error, is_fd), data)
        return self._frames(self._one, 1, math.nan)

    def advance_to(self, t: float) -> list[StatusFrame]:
        """Run every step due by t: its frames in, or its time before t by more than the
        late-frame allowance (the live monitor calls this when the bus is silent)."""
        return self._frames(self._one, 0, t)

    def feed_block(self, fr: Frames, stop: int, t_until: float = math.nan) -> Iterator[int]:
        """Frames 0..stop-1 of a block (replay), then the steps before t_until: yields
        the number of rows written by each call; they are in `self.out` until the next."""
        j, done = 0, False
        while not done:
            j, n, done = self._call(fr, j, stop, t_until)
            if n:
                yield n

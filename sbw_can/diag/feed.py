"""The monitor engine's compiled part: frames in, core steps and status frames out.

`feed` is the one entry from Python (live daemon and replay alike). It takes the state
as plain arrays, which cost nothing to pass, and gathers them into named records
(`Core`, `Codec`, `Rx`, `Lattice`, `Ring`, `Grid`, `Out`) for the functions it calls.

Steps follow the clock stream's lattice (`sbw_can.diag.sampling`, `sbw_can.diag.inputs`):
step k sits half a step after its slot k, t_k = t_0 + (k + 1/2) T_s, and uses of every
stream the receiver state after the frame of its latest slot at or before t_k. It runs as soon as
those frames are in, or once a frame (live: the clock) is past t_k by the late-frame
allowance (20 ms): a frame late by up to that is still read in its own step.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from firmware_model.core import reset_kernel, step_kernel
from firmware_model.drift import slow_level
from firmware_model.enums import Status
from firmware_model.kernel_cache import flush_stale
from firmware_model.layout import ALLOW_B, EXC, FILT3, FILTB, S_SLOW, SL_1, SL_3, SL_B, THR1, THR2, THR3, THRB
from sbw_can._jit import KERNEL_SOURCES, kernel
from sbw_can.bus import wire
from sbw_can.diag.inputs import (
    CORE_QY,
    QM_QUAL,
    QM_STREAM,
    QM_V0,
    QM_V1,
    QY_ACT,
    QY_DRV,
    QY_HW,
    QY_SPD,
    QY_STEER,
    QY_YAW,
    STALE_CYCLES,
)
from sbw_can.diag.sampling import (
    CLOCK,
    Lattice,
    Ring,
    anchor,
    cause,
    held,
    held_status,
    place,
    slot_at,
)

MAX_GAP_S = 10.0  # a timestamp jump beyond this re-anchors the step grid instead of stepping through it
# A step waits up to four steps (20 ms) for a late frame, and goes without it after that
# (STALE): the wait holds back the status frames while an input is missing, and the
# supervisor declares a monitor silent after 50 ms.
LATE_CYCLES = 4.0
BACK_CONFIRM = 3  # frames in a row far behind the clock that make it a jump back

# Grid.ef: float64 engine state (the grid's origin is the clock stream's lattice's, t0_s[CLOCK])
LAST_TS, PEND_TS, T_S, MAX_GAP, RESYNC, LATE, N_EF = range(7)
# Grid.ei: int64 engine state; PHASE is where a frame stopped when the output filled:
# 0 not started, 1 running the steps due before it, 2 taken (running the steps it completes);
# PEND_M is the message index of the frame in hand; NEW_SESSIONS (configuration, replay):
# a jump of the clock starts a new session, with the core reset (its diagnosis unlatched);
# BACK_RUN counts the frames in a row that came far behind the clock
(
    ANCHORED, K, STEPS, FRAMES, BACKWARDS, JUMPS, BAD_TS, PREV_STATUS, PREV_DIAG, TX_COUNTER, PHASE,
    REANCHOR, PEND_M, NEW_SESSIONS, BACK_RUN, N_EI,
) = range(16)  # fmt: skip
# Grid.sel: the status message's index and value columns the engine writes (-1: not in
# this DBC's status frame: the slow flag before it was added, the residuals since SecOC)
DIAG, DG_R1, DG_R2, DG_DIAG, DG_STATE, DG_SLOW, N_SEL = range(7)
# events (Out.ev_i columns): step, kind, old, new, cause; Out.ev_f: t, a, b
EV_STATUS, EV_DIAGNOSIS, EV_TIMEBASE = range(3)
# Out.f columns
# the structured residuals after: rho3' (deg), rho_b' (deg/s) and their thresholds; then
# the slow channel's offset estimates of rho_b (deg/s), rho3, rho1 and the command's level
# (deg), and its flag (firmware_model.drift; zeros without one); thr_b's model-error allowance
O_T, O_RHO1, O_RHO2, O_THR1, O_THR2, O_EXC, O_V, O_RHO3, O_RHOB, O_THR3, O_THRB = range(11)
O_SLB, O_SL3, O_SL1, O_SLC, O_SLOW, O_ALLOWB, N_OF = range(11, 18)
# Out.i columns
O_STEP, O_DIAG, O_STATUS = range(3)


class Core(NamedTuple):
    """The core's calibration and state buffers (`firmware_model.core`)."""

    c: np.ndarray
    s: np.ndarray


class Codec(NamedTuple):
    """The contract's compiled layout (`sbw_can.bus.wire.Layout`)."""

    msg_i: np.ndarray
    msg_f: np.ndarray
    sig_i: np.ndarray
    sig_f: np.ndarray
    id_map: np.ndarray


class Rx(NamedTuple):
    """The receiver's state (`sbw_can.bus.wire` RX_* columns) and the engine's count of
    invalid steps per message and status."""

    rx_i: np.ndarray
    rx_f: np.ndarray
    other: np.ndarray
    inv: np.ndarray


class Grid(NamedTuple):
    """The step grid's state, what the engine reads of the streams (sbw_can.diag.inputs)
    and writes of the layout."""

    ef: np.ndarray  # (N_EF,) float64
    ei: np.ndarray  # (N_EI,) int64
    sel: np.ndarray  # (N_SEL,) int64
    stream_msg: np.ndarray  # (S,) int64: a stream's message index
    stale_s: np.ndarray  # (S,) float64: STALE limit per stream (inf: none, not the core's)
    stream_of: np.ndarray  # (messages,) int64: the stream of a message, -1 none
    qmap: np.ndarray  # (quantities, QM_*) int64: stream and ring value slots of each quantity
    qvalid: np.ndarray  # (quantities, 4) float64: its quality's valid values (NaN pads)
    qscale: np.ndarray  # (quantities,) float64: to SI (the actuator to A)
    rows: np.ndarray  # (S,) int64: scratch, the ring row of each stream a step reads
    scratch: np.ndarray  # (max signals,) float64: DIAG_FaultStatus values to encode


class Out(NamedTuple):
    """Preallocated status-frame rows and events of one call of the kernel."""

    # (cap, N_OF) float64: t, rho1, rho2, thr1, thr2 (deg), excitation E (deg), speed (m/s),
    # rho3, rho_b, thr3, thr_b (deg; rho_b's deg/s), the slow channel's columns O_SLB ..
    f: np.ndarray
    i: np.ndarray  # (cap, 3) int64: step, diagnosis, status
    d: np.ndarray  # (cap, 8) uint8: the DIAG_FaultStatus bytes
    ev_f: np.ndarray  # (2 cap + 1, 3)
    ev_i: np.ndarray  # (2 cap + 1, 5)


def empty_out(cap: int) -> Out:
    return Out(
        np.zeros((cap, N_OF)),
        np.zeros((cap, 3), dtype=np.int64),
        np.zeros((cap, 8), dtype=np.uint8),
        np.zeros((2 * cap + 1, 3)),
        np.zeros((2 * cap + 1, 5), dtype=np.int64),
    )


@kernel
def _next_t(grid, lat):
    """Time of the next step on the grid, t_0 + (k + 1/2) T_s."""
    return lat.t0_s[CLOCK] + (grid.ei[K] + 0.5) * grid.ef[T_S]


@kernel
def _anchor(grid, lat, ring, ts):
    """The grid and every lattice anchored at time ts, no frame taken."""
    grid.ei[K] = 0
    anchor(lat, ring, ts)


@kernel
def _ready(grid, lat):
    """The next step's frames are all in: every stream has reached the slot the step
    uses, but for streams silent past their STALE limit (not waited for; the clock,
    whose slots are the steps, always is)."""
    t = _next_t(grid, lat)
    for q in range(lat.t0_s.shape[0]):
        if lat.slot[q] < slot_at(lat, q, t):
            if q == CLOCK or lat.last_s[q] >= t - STALE_CYCLES * lat.period_s[q]:
                return False
    return True


@kernel
def _valid(grid, ring, k, q, h):
    """Whether quantity k's quality signal (if it has one) says valid in stream q's row h."""
    c = grid.qmap[k, QM_QUAL]
    if c < 0:
        return True
    x = ring.v[q, h, c]
    for j in range(grid.qvalid.shape[1]):
        if grid.qvalid[k, j] == x:
            return True
    return False


@kernel
def _value(grid, ring, k, h):
    """Quantity k in SI from its stream's ring row h (the second signal added if any)."""
    qm = grid.qmap[k]
    q = qm[QM_STREAM]
    x = ring.v[q, h, qm[QM_V0]]
    if qm[QM_V1] >= 0:
        x += ring.v[q, h, qm[QM_V1]]
    return x * grid.qscale[k]


@kernel
def _step(core, codec, rx, lat, ring, grid, out, n, e):
    """Step k of the grid into output row n and events from e; returns the new event count."""
    ei, sel, stale, msg_f = grid.ei, grid.sel, grid.stale_s, codec.msg_f
    rows, smsg = grid.rows, grid.stream_msg
    t = _next_t(grid, lat)
    why = 0
    for q in range(lat.t0_s.shape[0]):
        need = ei[K] if q == CLOCK else slot_at(lat, q, t)
        if stale[q] < math.inf:  # a stream of the core's values: its state is the step's
            c, rows[q] = cause(msg_f, ring, rx.inv, smsg[q], q, need, t, stale[q])
            why |= c
        else:
            rows[q] = held(ring, q, need)
    for k in CORE_QY:
        q = grid.qmap[k, QM_STREAM]
        if q >= 0 and not (why >> (4 * q)) & 0xF and not _valid(grid, ring, k, q, rows[q]):
            rx.inv[smsg[q], wire.NOT_VALID] += 1
            why |= (wire.NOT_VALID + 1) << (4 * q)
    if why:
        i = r = d = v = tq = math.nan
    else:
        qd = grid.qmap[QY_DRV, QM_STREAM]  # the driver's torque (N m) where the profile maps it (EPS)
        tq = _value(grid, ring, QY_DRV, rows[qd]) if qd >= 0 else math.nan
        d = _value(grid, ring, QY_STEER, rows[grid.qmap[QY_STEER, QM_STREAM]])  # rad
        i = _value(grid, ring, QY_ACT, rows[grid.qmap[QY_ACT, QM_STREAM]])  # A
        r = _value(grid, ring, QY_YAW, rows[grid.qmap[QY_YAW, QM_STREAM]])  # rad/s
        v = _value(grid, ring, QY_SPD, rows[grid.qmap[QY_SPD, QM_STREAM]])  # m/s
    hw = math.nan
    q = grid.qmap[QY_HW, QM_STREAM]
    if q >= 0:
        h = rows[q]
        fresh = held_status(msg_f, ring, smsg[q], q, h, t, math.inf) == wire.OK
        if fresh and _valid(grid, ring, QY_HW, q, h):
            hw = _value(grid, ring, QY_HW, h)  # rad
    y1, y2, dg, status = step_kernel(core.c, core.s, i, r, d, v, hw, tq)
    rho1 = math.degrees(y1)
    rho2 = math.degrees(y2)
    dm = sel[DIAG]
    scratch = grid.scratch
    # encode_into saturates at the signal's range (a residual beyond 32 deg is "large")
    scratch[sel[DG_DIAG]] = dg
    scratch[sel[DG_STATE]] = status
    for col, value in ((DG_R1, rho1), (DG_R2, rho2), (DG_SLOW, core.s[S_SLOW])):
        if sel[col] >= 0:  # -1: not in this DBC's status frame (the residuals have their own)
            scratch[sel[col]] = value
    msg_i = codec.msg_i
    wire.encode_into(
        codec.sig_i, codec.sig_f, msg_i[dm, wire.M_FIRST], msg_i[dm, wire.M_COUNT], msg_i[dm, wire.M_ID],
        scratch, ei[TX_COUNTER], out.d[n],
    )  # fmt: skip
    ei[TX_COUNTER] = (ei[TX_COUNTER] + 1) % wire.COUNTER_MODULO
    step = ei[STEPS]
    o_f, o_i, ev_f, ev_i = out.f, out.i, out.ev_f, out.ev_i
    o_f[n, O_T] = t
    o_f[n, O_RHO1] = rho1
    o_f[n, O_RHO2] = rho2
    o_f[n, O_THR1] = math.degrees(core.s[THR1])
    o_f[n, O_THR2] = math.degrees(core.s[THR2])
    o_f[n, O_EXC] = math.degrees(core.s[EXC])
    o_f[n, O_V] = v
    o_f[n, O_RHO3] = math.degrees(core.s[FILT3])
    o_f[n, O_RHOB] = math.degrees(core.s[FILTB])
    o_f[n, O_THR3] = math.degrees(core.s[THR3])
    o_f[n, O_THRB] = math.degrees(core.s[THRB])
    o_f[n, O_SLB] = math.degrees(core.s[SL_B])
    o_f[n, O_SL3] = math.degrees(core.s[SL_3])
    o_f[n, O_SL1] = math.degrees(core.s[SL_1])
    o_f[n, O_SLC] = math.degrees(slow_level(core.c, core.s, hw))
    o_f[n, O_SLOW] = core.s[S_SLOW]
    o_f[n, O_ALLOWB] = math.degrees(core.s[ALLOW_B])
    o_i[n, O_STEP] = step
    o_i[n, O_DIAG] = dg
    o_i[n, O_STATUS] = status
    if status != ei[PREV_STATUS]:
        ev_f[e, 0] = t
        ev_i[e, 0] = step
        ev_i[e, 1] = EV_STATUS
        ev_i[e, 2] = ei[PREV_STATUS]
        ev_i[e, 3] = status
        ev_i[e, 4] = why if status == Status.INPUT_INVALID else 0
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
def _run_steps(t, ready, core, codec, rx, lat, ring, grid, out, n, e):
    """The steps whose time is before t by more than the late-frame allowance and (ready)
    those whose frames are in, into output rows n.., events e..; returns (rows, events,
    complete), not complete when the outputs filled first."""
    while _next_t(grid, lat) + grid.ef[LATE] < t or (ready and _ready(grid, lat)):
        if n == out.f.shape[0] or e > out.ev_f.shape[0] - 3:  # room for one step's events
            return n, e, False
        e = _step(core, codec, rx, lat, ring, grid, out, n, e)
        n += 1
    return n, e, True


@kernel
def _jump(core, grid, lat, ring, out, e, ts):
    """A jump of the frames' clock to ts: an event, and the grid anchored at ts."""
    ef, ei = grid.ef, grid.ei
    if ei[NEW_SESSIONS]:
        reset_kernel(core.s)
    ei[JUMPS] += 1
    out.ev_f[e, 0] = ts
    out.ev_f[e, 1] = ef[LAST_TS]
    out.ev_f[e, 2] = ts
    out.ev_i[e, 0] = ei[STEPS]
    out.ev_i[e, 1] = EV_TIMEBASE
    _anchor(grid, lat, ring, ts)
    return e + 1


@kernel
def _timebase(core, grid, lat, ring, out, e, ts):
    """Take a frame's time into the grid; returns (the time to use, events written)."""
    ef, ei = grid.ef, grid.ei
    ei[REANCHOR] = 0
    far_behind = ef[LAST_TS] - ts > ef[RESYNC]
    if not far_behind:
        ei[BACK_RUN] = 0
    if ei[ANCHORED] == 0:
        ei[ANCHORED] = 1
        _anchor(grid, lat, ring, ts)
    elif far_behind:
        # Back by more than any input's timeout: not a reordering but a new session (a log
        # of sessions end to end) or a clock stepped back (NTP), once BACK_CONFIRM frames
        # in a row say so (one stray frame does not move the grid); until then the frame
        # goes into the current step.
        ei[BACKWARDS] += 1
        ei[BACK_RUN] += 1
        if ei[BACK_RUN] >= BACK_CONFIRM:
            ei[BACK_RUN] = 0
            e = _jump(core, grid, lat, ring, out, e, ts)
        else:
            ts = ef[LAST_TS]
    elif ts < ef[LAST_TS]:
        # Out of order: take the frame into the current step, do not step backwards.
        ei[BACKWARDS] += 1
        ts = ef[LAST_TS]
    elif ts - _next_t(grid, lat) > ef[MAX_GAP]:
        e = _jump(core, grid, lat, ring, out, e, ts)
    else:
        # Inputs silent past every timeout (all NO_NEW_DATA): step through the
        # silence, then anchor the lattices at this frame again, as at the start.
        ei[REANCHOR] = ts - ef[LAST_TS] > ef[RESYNC]
    return ts, e


@kernel
def feed(
    c, s, msg_i, msg_f, sig_i, sig_f, id_map, rx_i, rx_f, other, inv,
    t0_s, last_s, period_s, inv_period, slot, counted_slot, cols,
    ring_slot, ring_bad, ring_ts_s, ring_v,
    ef, ei, sel, stream_msg, stale_s, stream_of, qmap, qvalid, qscale, rows, scratch,
    ts_in, ids, flags, dlen, data, start, stop, t_until,
    out_f, out_i, out_d, out_ev_f, out_ev_i,
):  # fmt: skip
    """Frames start..stop-1 through the engine, then (t_until finite) the steps due by
    t_until. Returns (next frame, rows written, events written, done); stops early (not
    done), to be called again from the frame it returns, when the outputs are full.
    The arguments are the fields of the records in their order (Ring's and Out's with
    a prefix), as tests/test_engine.py checks: MonitorEngine passes them so."""
    core = Core(c, s)
    codec = Codec(msg_i, msg_f, sig_i, sig_f, id_map)
    rx = Rx(rx_i, rx_f, other, inv)
    lat = Lattice(t0_s, last_s, period_s, inv_period, slot, counted_slot, cols)
    ring = Ring(ring_slot, ring_bad, ring_ts_s, ring_v)
    grid = Grid(ef, ei, sel, stream_msg, stale_s, stream_of, qmap, qvalid, qscale, rows, scratch)
    out = Out(out_f, out_i, out_d, out_ev_f, out_ev_i)
    ev_cap = out_ev_f.shape[0] - 3  # room for one frame's events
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
            ts, e = _timebase(core, grid, lat, ring, out, e, ts)
            ef[PEND_TS] = ts
            ei[PHASE] = 1
        ts = ef[PEND_TS]
        if ei[PHASE] == 1:
            # Steps past waiting for late frames (after a silence: every step before this
            # frame); the test first, as a call with all these arrays costs.
            t_due = ts + ef[LATE] if ei[REANCHOR] else ts
            if _next_t(grid, lat) + ef[LATE] < t_due:
                n, e, complete = _run_steps(t_due, False, core, codec, rx, lat, ring, grid, out, n, e)
                if not complete:
                    return j, n, e, False
            if ei[REANCHOR]:
                _anchor(grid, lat, ring, ts)
                ei[REANCHOR] = 0
            ef[LAST_TS] = ts
            prev_counter = rx_i[ei[PEND_M], wire.RX_COUNTER]
            m, status = wire.rx_check(
                msg_i, sig_i, sig_f, id_map, rx_i, rx_f, other, ts, ids[j], flags[j], dlen[j], data[j]
            )
            q = stream_of[m]
            if q >= 0:
                counter = wire.frame_counter(msg_i, sig_i, m, data[j])
                modulo = msg_i[m, wire.M_MOD]
                place(lat, ring, rx_i, rx_f, ef[LATE], q, m, status, prev_counter, counter, modulo, ts)
            ei[PHASE] = 2
        # The steps this frame completes
        if _ready(grid, lat):
            n, e, complete = _run_steps(ts, True, core, codec, rx, lat, ring, grid, out, n, e)
            if not complete:
                return j, n, e, False
        ei[PHASE] = 0
        j += 1
    if ei[ANCHORED] and math.isfinite(t_until):
        n, e, complete = _run_steps(t_until, True, core, codec, rx, lat, ring, grid, out, n, e)
        return j, n, e, complete
    return j, n, e, True


flush_stale(globals(), KERNEL_SOURCES)  # cached kernels are stale when what they compile in changes

"""The monitor engine: frames in, one core step per T_s, fault-status frames out.

Time is the input frames' own timestamps, never the wall clock, so a live session and a
replay of its recording take the same steps with the same inputs. Only the monitor's
input messages drive the clock: the daemon's kernel filter keeps the rest from it, and
in a replay they are counted and passed over, so that both see the same frames.

The inputs are a vehicle profile's (`sbw_can.diag.inputs`; default today's contract):
streams at their own rates, each sampled as its latest slot at or before the step.
Inputs failing their protection (E2E, checksum, counter), flagged not valid by their
quality signal, or older than 4 cycle times (STALE; the receiver's NO_NEW_DATA comes at
10), make the step INPUT_INVALID: the core gets no values from them (NaN) and
re-initialises when they recover. The driver's command only scales the adaptive
thresholds: without it the core assumes the worst case and goes on diagnosing.

The per-frame work (E2E check, decode, sampling, core step, DIAG encode) is one
compiled function, `sbw_can.diag.feed.feed`, over preallocated arrays: the live daemon
calls it with one batch of frames, replay with a block of parsed frames, so both take
the same steps with the same bits. `MonitorEngine` is its Python face.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

import firmware_model as fm
from sbw_can.bus import wire
from sbw_can.bus.codec import STATUSES, Receiver
from sbw_can.bus.frames import Frames, frame_flags
from sbw_can.bus.wire import Layout
from sbw_can.diag.feed import (
    ANCHORED,
    BACKWARDS,
    BAD_TS,
    DG_DIAG,
    DG_R1,
    DG_R2,
    DG_SLOW,
    DG_STATE,
    DIAG,
    EV_STATUS,
    EV_TIMEBASE,
    FRAMES,
    JUMPS,
    LAST_TS,
    LATE,
    LATE_CYCLES,
    MAX_GAP,
    MAX_GAP_S,
    N_EF,
    N_EI,
    N_SEL,
    NEW_SESSIONS,
    O_RHO1,
    O_RHO2,
    O_SLOW,
    O_T,
    O_THR1,
    O_THR2,
    PREV_STATUS,
    RESYNC,
    STEPS,
    T_S,
    TX_COUNTER,
    Codec,
    Core,
    Grid,
    K,
    Rx,
    empty_out,
    feed,
)
from sbw_can.diag.inputs import InputSpec, default_spec, engine_inputs
from sbw_can.diag.sampling import CLOCK, new_lattice, new_ring

if TYPE_CHECKING:
    from sbw_can.bus.secured_inputs import InputGuard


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
    slow: bool = False  # the diagnosis is the slow channel's (the frame's SlowFault)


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


class MonitorEngine:
    """Deterministic frame-driven monitor around the core's step (`firmware_model`)."""

    def __init__(
        self,
        cal: fm.Calibration,
        layout: Layout,
        capacity: int = 4096,
        sessions: bool = False,
        spec: InputSpec | None = None,
        guard: InputGuard | None = None,
    ) -> None:
        """`spec`: what the engine reads of the bus (a vehicle profile's; default today's
        contract, profiles/sbw.toml), on `layout`, which holds its messages.
        `sessions` (replay): a jump of the frames' clock, back by more than any input's
        timeout or ahead by more than MAX_GAP_S, starts a new session with the core reset,
        so that each recording of a log of several is diagnosed; live (False), a stepped
        clock re-anchors the grid but keeps a latched diagnosis. `guard`: the profile's
        secured inputs, verified in each block before the compiled receiver takes it."""
        self.cal, self.guard = cal, guard
        self.layout = lay = layout
        self.spec = spec = spec or default_spec()
        self.inputs = inp = engine_inputs(spec, layout)
        self.rx = Receiver(layout, inp.streams)
        self.state = fm.State()
        self.transitions: list[Transition] = []
        self._first_diag: StatusFrame | None = None
        if not (math.isclose(inp.periods_s[CLOCK], cal.T_s_s) and math.isclose(spec.step_s, cal.T_s_s)):
            raise ValueError(
                f"the steps follow {inp.streams[CLOCK]}'s frames, one per {inp.periods_s[CLOCK] * 1e3:g} ms, "
                f"and the profile's step is {spec.step_s * 1e3:g} ms: the calibration's T_s = "
                f"{cal.T_s_s * 1e3:g} ms was made for another (sbw-can calibrate --profile P)"
            )
        ef = np.zeros(N_EF)
        ef[T_S] = cal.T_s_s
        ef[MAX_GAP] = MAX_GAP_S
        ef[RESYNC] = inp.resync_s
        ef[LATE] = LATE_CYCLES * cal.T_s_s
        ef[LAST_TS] = -math.inf
        ei = np.zeros(N_EI, dtype=np.int64)
        ei[PREV_STATUS] = -1
        ei[NEW_SESSIONS] = sessions
        sel = np.zeros(N_SEL, dtype=np.int64)
        sel[DIAG] = lay.index("DIAG_FaultStatus")
        names = lay.signal_names[lay.index("DIAG_FaultStatus")]
        signals = ("Residual1", "Residual2", "Diagnosis", "MonitorState", "SlowFault")
        for col, sig in zip((DG_R1, DG_R2, DG_DIAG, DG_STATE, DG_SLOW), signals, strict=True):
            sel[col] = names.index(sig) if sig in names else -1
        if sel[DG_DIAG] < 0 or sel[DG_STATE] < 0:
            raise ValueError("DIAG_FaultStatus needs Diagnosis and MonitorState")
        stream_of = np.full(len(lay.names), -1, dtype=np.int64)
        stream_of[inp.stream_msg] = np.arange(len(inp.streams))
        self.grid = Grid(
            ef, ei, sel, inp.stream_msg, inp.stale_s, stream_of, inp.qmap, inp.qvalid, inp.qscale,
            np.zeros(len(inp.streams), dtype=np.int64), np.zeros(max(lay.max_signals, 1)),
        )  # fmt: skip
        self.lattice = new_lattice(inp.periods_s, inp.cols)
        self.ring = new_ring(len(inp.streams), inp.cols.shape[1])
        self.inv = np.zeros((len(lay.names), wire.N_STATUS), dtype=np.int64)
        self.out = empty_out(capacity)
        self._one = Frames.empty(1)
        self.diag_id = lay.frame_id("DIAG_FaultStatus")
        # idle_frame's encoding, laid out once: it runs every cycle until inputs come
        self._diag_row = tuple(int(v) for v in lay.msg_i[lay.index("DIAG_FaultStatus"), : wire.M_PROT])
        self._idle_values = np.zeros(max(lay.max_signals, 1))
        self._idle_values[lay.signal("DIAG_FaultStatus", "MonitorState")] = int(fm.Status.INIT)
        self._idle_data = np.zeros(8, dtype=np.uint8)
        # DIAG_Residuals (when the DBC has it): one per status frame, packed per block
        self.residuals_id = lay.frame_id("DIAG_Residuals") if "DIAG_Residuals" in lay.names else None
        if self.residuals_id is not None:
            m = lay.index("DIAG_Residuals")
            self._res_sig = tuple(int(v) for v in lay.msg_i[m, wire.M_FIRST : wire.M_PROT])
            cols = {"Residual1": O_RHO1, "Residual2": O_RHO2}
            self._res_cols = [cols[n] for n in lay.signal_names[m]]
            self._res_data = np.zeros((capacity, 8), dtype=np.uint8)
            self._res_counter = 0
        # The arrays are updated in place, so the argument list is built once: the fields
        # of Core, Codec, Rx, Lattice, Ring and Grid, in feed's order.
        core = Core(cal.buffer, self.state.s)
        codec = Codec(lay.msg_i, lay.msg_f, lay.sig_i, lay.sig_f, lay.id_map)
        rx = Rx(self.rx.rx_i, self.rx.rx_f, self.rx.other, self.inv)
        self._state_args = (*core, *codec, *rx, *self.lattice, *self.ring, *self.grid)
        # Load (or compile) the kernel now, not at the first frame: a daemon reports
        # READY after this, and its watchdog must not wait on a compiler.
        self._call(self._one, 0, 0, math.nan)

    @property
    def next_step_t(self) -> float | None:
        ef, ei = self.grid.ef, self.grid.ei
        if not ei[ANCHORED]:
            return None
        return float(self.lattice.t0_s[CLOCK] + (ei[K] + 0.5) * ef[T_S])

    @property
    def last_frame_t(self) -> float | None:
        """Timestamp of the latest frame taken (the engine's timebase), None before any."""
        t = float(self.grid.ef[LAST_TS])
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
        ei = self.grid.ei
        return EngineStats(
            int(ei[FRAMES]), int(ei[STEPS]), int(ei[BACKWARDS]), int(ei[JUMPS]), int(ei[BAD_TS]), inv
        )

    def _call(self, fr: Frames, start: int, stop: int, t_until: float) -> tuple[int, int, bool]:
        steps_before = int(self.grid.ei[STEPS])
        j, n, e, done = feed(
            *self._state_args,
            fr.ts,
            fr.ids,
            fr.flags,
            fr.dlen,
            fr.data,
            start,
            stop,
            t_until,
            *self.out,
        )
        if e:
            self._events(e, steps_before)
        return j, n, done

    def _events(self, e: int, steps_before: int) -> None:
        o = self.out
        for (t, a, b), (step, kind, old, new, why) in zip(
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
                    for q, name in enumerate(self.inputs.streams)
                    if (code := (why >> (4 * q)) & 0xF)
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

    def idle_frame(self) -> bytes:
        """A DIAG_FaultStatus frame for a cycle without a step (no input yet): residuals 0,
        the latched diagnosis, MonitorState INIT. It takes the next value of the alive
        counter the steps' frames go on with: on the bus the message is one E2E stream.
        (A replay has no idle cycles: its frames equal the live ones but for the counter,
        shifted by the idle frames sent, and the CRC over it.)"""
        lay, values, data, ei = self.layout, self._idle_values, self._idle_data, self.grid.ei
        values[lay.signal("DIAG_FaultStatus", "Diagnosis")] = int(self.state.diagnosis)
        if self.grid.sel[DG_SLOW] >= 0:
            values[self.grid.sel[DG_SLOW]] = float(self.state.slow)
        frame_id, _, first, count = self._diag_row
        wire.encode_into(lay.sig_i, lay.sig_f, first, count, frame_id, values, ei[TX_COUNTER], data)
        ei[TX_COUNTER] = (ei[TX_COUNTER] + 1) % wire.COUNTER_MODULO
        return data.tobytes()

    def residual_rows(self, n: int) -> np.ndarray:
        """DIAG_Residuals frames of the last call's first n rows, (n, 8): rho1', rho2' (deg)
        with their own alive counter and E2E CRC. A view, valid until the next call."""
        data = self._res_data[:n]
        first, count = self._res_sig
        wire.pack_rows(
            self.layout.sig_i, self.layout.sig_f, first, count, self.out.f[:n, self._res_cols], data
        )
        data[:, 1] = (data[:, 1] & 0xF0) | ((self._res_counter + np.arange(n)) % wire.COUNTER_MODULO)
        self._res_counter = (self._res_counter + n) % wire.COUNTER_MODULO
        wire.seal_p01_rows(data, self.residuals_id)
        return data

    def row(self, n: int) -> StatusFrame:
        """Row n of the last call's outputs as a StatusFrame."""
        f = self.out.f[n].tolist()
        step, dg, st = self.out.i[n].tolist()
        return StatusFrame(
            f[O_T], step, self.diag_id, self.out.d[n].tobytes(), f[O_RHO1], f[O_RHO2],
            fm.Diagnosis(dg), fm.Status(st), f[O_THR1], f[O_THR2], f[O_SLOW] != 0.0,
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
        if self.guard is not None and stop:
            self.guard.screen(fr, stop)
        j, done = 0, False
        while not done:
            j, n, done = self._call(fr, j, stop, t_until)
            if n:
                yield n

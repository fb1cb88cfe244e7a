"""The monitor engine: frames in, one core step per T_s, fault-status frames out.

Time is the frames' own timestamps, never the wall clock, so a live session and a
replay of its recording take the same steps with the same inputs. Steps sit on a grid
t_k = t_0 + (k + 1/2) T_s anchored at the first frame (half a step after it, so that
frames sent on the cycle grid are never on a step boundary); step k uses the last good
value of every message received at or before t_k, and runs once a frame later than
t_k has been seen (or, live, once the bus has been silent past t_k: `advance_to`).

Inputs failing E2E, or older than 4 cycle times (STALE; the receiver's NO_NEW_DATA comes
at 10), make the step INPUT_INVALID: the core
gets no values from them (NaN) and re-initialises when they recover. The driver's
command only scales the adaptive thresholds: without it the core assumes the worst
case and goes on diagnosing.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import firmware_model as fm
from sbw_can.codec import E2EStatus, Receiver, Transmitter
from sbw_can.contract import INPUTS, Contract

SENSOR_INPUTS = ("SBW_Actuator", "ESC_Yaw", "ESC_Speed")
# A sensor value older than four of its cycles is not used, long before the receiver's
# 10-cycle NO_NEW_DATA timeout: a frame late by up to three cycles (jitter) is tolerated,
# but the core run on a value held through a gap drifts from the plant and reads the
# gap as a fault (seen 22 ms after a stream stopped, on a virtual bus).
STALE_CYCLES = 4.0
MAX_GAP_S = 10.0  # a timestamp jump beyond this re-anchors the step grid instead of stepping through it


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
    what: str  # "diagnosis" or "status"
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
    invalid_steps: Counter = field(default_factory=Counter)  # cause -> steps


class MonitorEngine:
    """Deterministic frame-driven monitor around `firmware_model.step`."""

    def __init__(self, cal: fm.Calibration, contract: Contract) -> None:
        self.cal = cal
        self.contract = contract
        self.rx = Receiver(contract, INPUTS)
        self.tx = Transmitter(contract)
        self.state = fm.State()
        self.stats = EngineStats()
        self.transitions: list[Transition] = []
        self._t0: float | None = None
        self._k = 0  # index of the next step on the grid
        self._last_ts = -math.inf
        self._diag = fm.Diagnosis.NONE
        self._status: fm.Status | None = None
        self._first_diag: StatusFrame | None = None
        diag = contract.message("DIAG_FaultStatus")
        # Residuals saturate at the signal's range (a residual beyond 32 deg is "large").
        self._stale_s = {n: STALE_CYCLES * contract.cycle_s(n) for n in SENSOR_INPUTS}
        self._limits = {
            s: (diag.get_signal_by_name(s).minimum, diag.get_signal_by_name(s).maximum)
            for s in ("Residual1", "Residual2")
        }

    @property
    def next_step_t(self) -> float | None:
        return None if self._t0 is None else self._t0 + (self._k + 0.5) * self.cal.T_s_s

    @property
    def first_diagnosis(self) -> StatusFrame | None:
        """The status frame at which a diagnosis was first latched."""
        return self._first_diag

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
        out: list[StatusFrame] = []
        self.stats.frames += 1
        if not math.isfinite(ts):
            self.stats.bad_timestamps += 1
            return out
        if self._t0 is None:
            self._anchor(ts)
        elif ts < self._last_ts:
            # Out of order: take the frame into the current step, do not step backwards.
            self.stats.time_backwards += 1
            ts = self._last_ts
        elif ts - self.next_step_t > MAX_GAP_S:
            self.stats.time_jumps += 1
            self.transitions.append(
                Transition(
                    ts,
                    self.stats.steps,
                    "timebase",
                    f"{self._last_ts:.6f}",
                    f"{ts:.6f}",
                    "timestamp jump, step grid re-anchored",
                )
            )
            self._anchor(ts)
        else:
            out = self.advance_to(ts)
        self._last_ts = ts
        self.rx.check(ts, arbitration_id, data, is_extended, is_remote, is_error, is_fd)
        return out

    def advance_to(self, t: float) -> list[StatusFrame]:
        """Run every step whose time is before t (the live monitor calls this when the bus is silent)."""
        out = []
        if self._t0 is None:
            return out
        while self.next_step_t < t:
            out.append(self._step())
        return out

    def _anchor(self, ts: float) -> None:
        self._t0 = ts
        self._k = 0

    def _step(self) -> StatusFrame:
        t = self.next_step_t
        rx = self.rx
        bad = [(n, s) for n in SENSOR_INPUTS if (s := rx.fresh(n, t, self._stale_s[n])) is not E2EStatus.OK]
        if bad:
            i = r = d = v = math.nan
            for n, s in bad:
                self.stats.invalid_steps[f"{n}.{s.value}"] += 1
        else:
            i = rx.value("SBW_Actuator", "MotorCurrent")
            d = math.radians(rx.value("SBW_Actuator", "SteerAngle"))
            r = math.radians(rx.value("ESC_Yaw", "YawRate"))
            v = rx.value("ESC_Speed", "VehicleSpeed")
        hw = (
            math.radians(rx.value("SBW_DriverCmd", "HandwheelAngle"))
            if rx.fresh("SBW_DriverCmd", t) is E2EStatus.OK
            else math.nan
        )
        y1, y2, diag, status = fm.step(self.cal, self.state, i, r, d, v, hw)
        rho1, rho2 = math.degrees(y1), math.degrees(y2)
        (lo1, hi1), (lo2, hi2) = self._limits["Residual1"], self._limits["Residual2"]
        arb, data = self.tx.encode(
            "DIAG_FaultStatus",
            {
                "Residual1": min(max(rho1, lo1), hi1) if math.isfinite(rho1) else 0.0,
                "Residual2": min(max(rho2, lo2), hi2) if math.isfinite(rho2) else 0.0,
                "Diagnosis": int(diag),
                "MonitorState": int(status),
            },
        )
        n = self.stats.steps
        thr1, thr2 = self.state.threshold_rad
        frame = StatusFrame(t, n, arb, data, rho1, rho2, diag, status, math.degrees(thr1), math.degrees(thr2))
        if status is not self._status:
            cause = ", ".join(f"{n} {s.value}" for n, s in bad) if status is fm.Status.INPUT_INVALID else ""
            self.transitions.append(
                Transition(
                    t, n, "status", self._status.name if self._status is not None else "-", status.name, cause
                )
            )
            self._status = status
        if diag is not self._diag:
            self.transitions.append(
                Transition(
                    t,
                    n,
                    "diagnosis",
                    self._diag.name,
                    diag.name,
                    f"rho1' {rho1:+.3f} deg, rho2' {rho2:+.3f} deg",
                )
            )
            self._diag = diag
            if self._first_diag is None and diag is not fm.Diagnosis.NONE:
                self._first_diag = frame
        self._k += 1
        self.stats.steps += 1
        return frame

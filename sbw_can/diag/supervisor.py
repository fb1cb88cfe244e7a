"""Supervisor: from the monitor's diagnosis to a redundancy mode.

State machine (`SupervisorLogic`), on DIAG_FaultStatus frames that pass E2E:

    NORMAL --STEER_ANGLE_SENSOR------> REDUNDANT_STEER_ANGLE_SENSOR
    NORMAL --YAW_RATE_SENSOR---------> REDUNDANT_YAW_RATE_SENSOR
    NORMAL --MOTOR_OR_CURRENT_SENSOR-> BACKUP_MOTOR_CHANNEL
    any degraded mode --a different diagnosis------------------------> SAFE_STOP
    any mode --no good DIAG_FaultStatus for 10 cycle times (50 ms)---> SAFE_STOP
    any mode --MonitorState INPUT_INVALID without pause for 500 ms---> SAFE_STOP
    SAFE_STOP is final until restart.

A silent monitor, or one whose frames fail E2E, is itself a fault: the steering is no
longer diagnosed. Before the first good frame the monitor gets a start-up grace
(1 s by default, `--startup-grace`). SUSPENDED (speed outside the model's range)
and INIT are not faults.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from enum import IntEnum

import can

import firmware_model as fm
from sbw_can.bus.codec import E2EStatus, Receiver, Transmitter
from sbw_can.bus.wire import Layout

log = logging.getLogger("sbw_can.diag.supervisor")


class Mode(IntEnum):
    NORMAL = 0
    REDUNDANT_STEER_ANGLE_SENSOR = 1
    REDUNDANT_YAW_RATE_SENSOR = 2
    BACKUP_MOTOR_CHANNEL = 3
    SAFE_STOP = 4


MODE_FOR = {
    fm.Diagnosis.STEER_ANGLE_SENSOR: Mode.REDUNDANT_STEER_ANGLE_SENSOR,
    fm.Diagnosis.YAW_RATE_SENSOR: Mode.REDUNDANT_YAW_RATE_SENSOR,
    fm.Diagnosis.MOTOR_OR_CURRENT_SENSOR: Mode.BACKUP_MOTOR_CHANNEL,
}
INVALID_LIMIT_S = 0.5
STARTUP_GRACE_S = 1.0


@dataclass
class ModeChange:
    t_s: float
    old: Mode
    new: Mode
    cause: str


@dataclass
class SupervisorLogic:
    """Pure state machine; times are frame timestamps (or the wall clock when silent)."""

    silence_s: float
    start_s: float
    invalid_limit_s: float = INVALID_LIMIT_S
    grace_s: float = STARTUP_GRACE_S
    mode: Mode = Mode.NORMAL
    diagnosis: fm.Diagnosis = fm.Diagnosis.NONE  # the one that set the degraded mode
    last_ok_s: float | None = None
    invalid_since_s: float | None = None
    changes: list[ModeChange] = field(default_factory=list)

    def _go(self, t: float, new: Mode, cause: str) -> None:
        if new is self.mode:
            return
        change = ModeChange(t, self.mode, new, cause)
        self.changes.append(change)
        log.info("t=%.4f (+%.3f s) %s -> %s: %s", t, t - self.start_s, change.old.name, new.name, cause)
        self.mode = new

    def on_status(self, t: float, diagnosis: int, monitor_state: int) -> None:
        """A DIAG_FaultStatus frame that passed the E2E check."""
        self.last_ok_s = t
        if self.mode is Mode.SAFE_STOP:
            return
        try:
            diag = fm.Diagnosis(diagnosis)
            state = fm.Status(monitor_state)
        except ValueError:
            self._go(
                t,
                Mode.SAFE_STOP,
                f"monitor sent undefined values (Diagnosis {diagnosis}, MonitorState {monitor_state})",
            )
            return
        if state is fm.Status.INPUT_INVALID:
            self.invalid_since_s = t if self.invalid_since_s is None else self.invalid_since_s
        else:
            self.invalid_since_s = None
        if diag is not fm.Diagnosis.NONE:
            if self.mode is Mode.NORMAL:
                self.diagnosis = diag
                self._go(t, MODE_FOR[diag], f"diagnosis {diag.name}")
            elif diag is not self.diagnosis:
                self._go(t, Mode.SAFE_STOP, f"second fault {diag.name} while in {self.mode.name}")
        self.tick(t)

    def tick(self, t: float) -> None:
        """Time-driven checks: silence and persistent invalid inputs."""
        if self.mode is Mode.SAFE_STOP:
            return
        if self.last_ok_s is None:
            if t - self.start_s > self.grace_s:
                self._go(t, Mode.SAFE_STOP, f"no valid DIAG_FaultStatus within {self.grace_s:g} s of start")
        elif t - self.last_ok_s > self.silence_s:
            self._go(
                t,
                Mode.SAFE_STOP,
                f"monitor silent or failing E2E for {1000 * (t - self.last_ok_s):.0f} ms "
                f"(limit {1000 * self.silence_s:.0f} ms)",
            )
        if self.invalid_since_s is not None and t - self.invalid_since_s > self.invalid_limit_s:
            self._go(
                t,
                Mode.SAFE_STOP,
                f"monitor inputs invalid for {1000 * (t - self.invalid_since_s):.0f} ms "
                f"(limit {1000 * self.invalid_limit_s:.0f} ms)",
            )


class Supervisor:
    """The supervisor on a bus: checks DIAG_FaultStatus, sends SUP_State every cycle."""

    def __init__(
        self, layout: Layout, start_s: float | None = None, grace_s: float = STARTUP_GRACE_S
    ) -> None:
        self.layout = layout
        self.rx = Receiver(layout, ("DIAG_FaultStatus",))
        self.tx = Transmitter(layout)
        self.logic = SupervisorLogic(
            silence_s=layout.timeout_s("DIAG_FaultStatus"),
            start_s=time.time() if start_s is None else start_s,
            grace_s=grace_s,
        )
        self.sent = 0

    def on_message(self, msg: can.Message) -> None:
        got = self.rx.check_message(msg)
        if got.name == "DIAG_FaultStatus" and got.status is E2EStatus.OK and got.signals is not None:
            self.logic.on_status(
                msg.timestamp, int(got.signals["Diagnosis"]), int(got.signals["MonitorState"])
            )
        else:
            self.logic.tick(msg.timestamp)  # any frame moves time on: silence counts from here too

    def state_frame(self) -> can.Message:
        arb, data = self.tx.encode("SUP_State", {"Mode": int(self.logic.mode)})
        return can.Message(arbitration_id=arb, data=data, is_extended_id=False)

    def run(self, bus: can.BusABC, stop: threading.Event) -> None:
        """Receive until `stop`; SUP_State on monotonic deadlines of the DBC cycle."""
        cycle = self.layout.cycle_s("SUP_State")
        start = time.monotonic()
        n = 0
        while not stop.is_set():
            deadline = start + n * cycle
            timeout = deadline - time.monotonic()
            if timeout > 0:
                msg = bus.recv(timeout=min(timeout, cycle))
                if msg is not None:
                    self.on_message(msg)
                    continue
                if time.monotonic() < deadline:
                    continue
            # Judge silence only on what is on the bus: take every queued frame first. A
            # supervisor behind on its queue otherwise compares the wall clock with an old
            # frame and reads its own lag as a silent monitor.
            for _ in range(1000):  # bounded: a flood must not hold SUP_State back
                msg = bus.recv(timeout=0.0)
                if msg is None:
                    break
                self.on_message(msg)
            self.logic.tick(time.time())
            try:
                bus.send(self.state_frame())
                self.sent += 1
            except can.CanError as exc:
                log.warning("SUP_State not sent: %s", exc)
            n += 1
            if time.monotonic() - (start + n * cycle) > 10 * cycle:
                n = int((time.monotonic() - start) / cycle) + 1  # overrun: skip, do not burst

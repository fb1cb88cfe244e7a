"""Supervisor: from the monitor's diagnosis and coverage to a redundancy mode.

State machine (`SupervisorLogic`), on DIAG_FaultStatus frames that pass authentication
(with a key: `sbw_can.bus.secoc`) and then E2E:

    NORMAL --STEER_ANGLE_SENSOR------> REDUNDANT_STEER_ANGLE_SENSOR
    NORMAL --YAW_RATE_SENSOR---------> REDUNDANT_YAW_RATE_SENSOR
    NORMAL --MOTOR_OR_CURRENT_SENSOR-> BACKUP_MOTOR_CHANNEL
    NORMAL --FAULT_UNISOLATED--------> SAFE_STOP (a fault, component unknown: docs/method.md)
    NORMAL --not diagnosing > 100 ms of the last 1 s--------------> MONITOR_DEGRADED
    MONITOR_DEGRADED --a diagnosis--------------------------------> its redundancy mode
    a redundancy mode --a different diagnosis, or not diagnosing--> SAFE_STOP
    any mode --no good DIAG_FaultStatus for 10 cycle times (50 ms)---> SAFE_STOP
    any mode --MonitorState INPUT_INVALID without pause for 500 ms---> SAFE_STOP
    any mode --more than 2,500 frames failing authentication in 10 s-> SAFE_STOP
    start --monitor not ACTIVE within the start-up window (10 s)----> SAFE_STOP
    SAFE_STOP and MONITOR_DEGRADED hold until the supervisor is reset (SIGUSR1, `reset`)
    or restarted.

Coverage: a step the monitor cannot diagnose (MonitorState INIT, INPUT_INVALID, or
SUSPENDED while the vehicle moves) leaves the steering unwatched for that step. The
budget is the fault-tolerant time interval of steering, 100 ms (ISO 26262's example):
not diagnosing for longer than that within any 1 s window, the system can no longer
count on a fault being caught in time, so it degrades, and stays degraded: the residuals
are high-pass filtered, so a sudden fault shows at its onset only, and one that began
while the monitor was blind stays unseen after it recovers. Before the monitor is first
ACTIVE (start-up: the monitor loading, the vehicle's ECUs starting, the 1 s warm-up)
nothing is counted, for at most the start-up window. Time is the supervisor's
monotonic clock: a frame's wall-clock receive stamp, which steps with NTP, only places it
within the cycle that takes it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum

import can

import firmware_model as fm
from sbw_can.bus.codec import E2EStatus, Received, Receiver, Transmitter
from sbw_can.bus.frames import FrameIO, Frames, frame_io
from sbw_can.bus.secoc import FAILED, SYNC_CYCLE_S, Sealer, Verdict, Verifier
from sbw_can.bus.wire import Layout
from sbw_can.diag.episodes import Episodes

log = logging.getLogger(__name__)


class Mode(IntEnum):
    NORMAL = 0
    REDUNDANT_STEER_ANGLE_SENSOR = 1
    REDUNDANT_YAW_RATE_SENSOR = 2
    BACKUP_MOTOR_CHANNEL = 3
    SAFE_STOP = 4
    MONITOR_DEGRADED = 5  # the monitor is not diagnosing enough of the time


REDUNDANCY_FOR = {
    fm.Diagnosis.STEER_ANGLE_SENSOR: Mode.REDUNDANT_STEER_ANGLE_SENSOR,
    fm.Diagnosis.YAW_RATE_SENSOR: Mode.REDUNDANT_YAW_RATE_SENSOR,
    fm.Diagnosis.MOTOR_OR_CURRENT_SENSOR: Mode.BACKUP_MOTOR_CHANNEL,
}
# A fault the monitor detected but could not place: switching one channel would keep the
# faulty part in the loop two times in three, and switching all spends every redundancy on
# backups nobody has cross-checked; the state machine's answer to an inconsistency is
# the safe stop, and this is one.
MODE_FOR = REDUNDANCY_FOR | {fm.Diagnosis.FAULT_UNISOLATED: Mode.SAFE_STOP}
REDUNDANT = frozenset(REDUNDANCY_FOR.values())
INVALID_LIMIT_S = 0.5
STARTUP_WINDOW_S = 10.0
COVERAGE_WINDOW_S = 1.0
BLIND_BUDGET_S = 0.100  # fault-tolerant time interval of steering (ISO 26262-1 example)
# The calibrated range starts at 3 m/s: below it the monitor suspends by design, and a
# SUSPENDED step is counted as blind only at or above this speed (or with it unknown).
MOVING_M_S = 3.0
BLIND = (fm.Status.INIT, fm.Status.INPUT_INVALID)
# Frames failing authentication (forged, replayed) in any 10 s, at most: a genuine stream
# has none; a lone spoof, a rogue at 100 Hz, NONE frames after each genuine one, a replay
# of up to 12 s of the monitor's own frames at their 200 Hz stay below and move nothing,
# their frames dropped. More is a flood past the monitor's own rate, or a brute force of
# the 24-bit MAC, which this bounds to 250 tries/s: 2^24 tries, 18.6 h on average, for
# one forged frame. Taken as the silent monitor it is. A window of 10 s, not 1 s: a
# replayed burst bunched by a stalled sender must not cross it.
AUTH_FAIL_LIMIT = 2500
AUTH_WINDOW_S = 10.0
AUTH_REPORT_S = 10.0  # a failing link's warnings, at most one per this
BATCH = 64  # frames read at a time
DRAIN_MAX = 1024  # frames taken before a cycle's SUP_State at most: a flood must not hold it back
# The vehicle speed it reads: message, signal, factor to m/s (a vehicle profile's speed)
SPEED_SIGNAL = ("ESC_Speed", "VehicleSpeed", 1.0)


def reads(speed: tuple[str, str, float] = SPEED_SIGNAL, authenticated: bool = False) -> tuple[str, ...]:
    """The messages the supervisor reads (its kernel filter): our status (and its link's
    sync frames when authenticated), the vehicle's speed."""
    return ("DIAG_FaultStatus", speed[0], *(("DIAG_FreshnessSync",) if authenticated else ()))


@dataclass
class ModeChange:
    t_s: float
    old: Mode
    new: Mode
    cause: str


@dataclass
class SupervisorLogic:
    """Pure state machine on the supervisor's clock (frame arrivals, or ticks when silent)."""

    silence_s: float
    start_s: float
    cycle_s: float = 0.005  # of DIAG_FaultStatus: the time one status frame stands for
    invalid_limit_s: float = INVALID_LIMIT_S
    grace_s: float = STARTUP_WINDOW_S  # start-up window: the monitor ACTIVE within it
    window_s: float = COVERAGE_WINDOW_S
    budget_s: float = BLIND_BUDGET_S
    mode: Mode = Mode.NORMAL
    diagnosis: fm.Diagnosis = fm.Diagnosis.NONE  # the one that set the redundancy mode
    last_ok_s: float | None = None
    invalid_since_s: float | None = None
    armed: bool = False  # the monitor has been ACTIVE since the start (or the reset)
    changes: list[ModeChange] = field(default_factory=list)
    auth_failures: int = 0
    _recent: deque = field(default_factory=deque)  # (t, blind) of the status frames in the window
    _failed: deque = field(default_factory=deque)  # times of the frames failing authentication
    _blind: int = 0

    def _go(self, t: float, new: Mode, cause: str) -> None:
        if new is self.mode:
            return
        change = ModeChange(t, self.mode, new, cause)
        self.changes.append(change)
        # journald's priority by what the vehicle must do: stop (error), fall back (warning)
        level = logging.WARNING if new is not Mode.NORMAL else logging.INFO
        level = logging.ERROR if new is Mode.SAFE_STOP else level
        log.log(level, "t=+%.3f s %s -> %s: %s", t - self.start_s, change.old.name, new.name, cause)
        self.mode = new

    @property
    def blind_s(self) -> float:
        """Time not diagnosed within the last window (status frames x their cycle)."""
        return self._blind * self.cycle_s

    def reset(self, t: float) -> None:
        """Back to NORMAL with a new start-up window (an operator's reset of the latch)."""
        cause = f"reset from {self.mode.name}"
        if self.mode is Mode.NORMAL:
            log.info(cause)
        self._go(t, Mode.NORMAL, cause)
        self.start_s, self.armed, self.diagnosis = t, False, fm.Diagnosis.NONE
        self.last_ok_s = self.invalid_since_s = None
        self._recent.clear()
        self._blind = 0

    def _count(self, t: float, blind: bool) -> None:
        self._recent.append((t, blind))
        self._blind += blind
        while self._recent and self._recent[0][0] <= t - self.window_s:
            self._blind -= self._recent.popleft()[1]

    def on_status(self, t: float, diagnosis: int, monitor_state: int, moving: bool = True) -> None:
        """A DIAG_FaultStatus frame that passed the E2E check; `moving`: the vehicle's speed
        is at or above MOVING_M_S, or unknown."""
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
        self.armed = self.armed or state is fm.Status.ACTIVE
        if self.armed:  # coverage counts from the monitor's first ACTIVE step on
            self._count(t, state in BLIND or (state is fm.Status.SUSPENDED and moving))
        if state is fm.Status.INPUT_INVALID:
            self.invalid_since_s = t if self.invalid_since_s is None else self.invalid_since_s
        else:
            self.invalid_since_s = None
        if diag is not fm.Diagnosis.NONE:
            if self.mode in (Mode.NORMAL, Mode.MONITOR_DEGRADED):
                self.diagnosis = diag
                self._go(t, MODE_FOR[diag], f"diagnosis {diag.name}")
                # the blindness before the diagnosis was the degraded mode's: the
                # redundancy mode's coverage counts from its own start
                self._recent.clear()
                self._blind = 0
            elif diag is not self.diagnosis:
                self._go(t, Mode.SAFE_STOP, f"second fault {diag.name} while in {self.mode.name}")
        self._coverage(t)
        self.tick(t)

    def on_auth_failure(self, t: float, cause: str) -> None:
        """A status frame that failed authentication: dropped, counted; a run of them is
        a silent monitor (AUTH_FAIL_LIMIT)."""
        self.auth_failures += 1
        self._failed.append(t)
        while self._failed and self._failed[0] <= t - AUTH_WINDOW_S:
            self._failed.popleft()
        if len(self._failed) > AUTH_FAIL_LIMIT and self.mode is not Mode.SAFE_STOP:
            self._go(
                t,
                Mode.SAFE_STOP,
                f"{len(self._failed)} DIAG_FaultStatus frames failed authentication within "
                f"{AUTH_WINDOW_S:g} s (last: {cause})",
            )
        self.tick(t)

    def _coverage(self, t: float) -> None:
        if not self.armed:
            return
        if self.blind_s > self.budget_s:
            why = (
                f"monitor not diagnosing {1000 * self.blind_s:.0f} ms of the last {self.window_s:g} s "
                f"(budget {1000 * self.budget_s:.0f} ms)"
            )
            if self.mode is Mode.NORMAL:
                self._go(t, Mode.MONITOR_DEGRADED, why)
            elif self.mode in REDUNDANT:
                self._go(t, Mode.SAFE_STOP, f"{why} while in {self.mode.name}")

    def silence_ends_s(self) -> float | None:
        """When the silence limit runs out with no good status frame before (None: not
        watched now: before the monitor is ACTIVE, or in SAFE_STOP)."""
        if not self.armed or self.last_ok_s is None or self.mode is Mode.SAFE_STOP:
            return None
        return self.last_ok_s + self.silence_s + 1e-4  # just past it: `tick` sees it crossed

    def tick(self, t: float) -> None:
        """Time-driven checks: start-up window, silence, persistent invalid inputs."""
        if self.mode is Mode.SAFE_STOP:
            return
        if not self.armed:
            if t - self.start_s > self.grace_s:
                what = "no valid DIAG_FaultStatus" if self.last_ok_s is None else "the monitor not ACTIVE"
                self._go(t, Mode.SAFE_STOP, f"{what} within {self.grace_s:g} s of start")
            return
        if t - self.last_ok_s > self.silence_s:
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
        self,
        layout: Layout,
        start_s: float | None = None,
        grace_s: float = STARTUP_WINDOW_S,
        budget_s: float = BLIND_BUDGET_S,
        speed: tuple[str, str, float] = SPEED_SIGNAL,
        verifier: Verifier | None = None,
        sealer: Sealer | None = None,
        speed_verifier: Verifier | None = None,
    ) -> None:
        """`speed`: where the vehicle's speed is (message, signal, factor to m/s);
        `verifier`: of the monitor's link (None: its frames are taken unauthenticated);
        `sealer`: of our own link, SUP_State's (None: sent unauthenticated);
        `speed_verifier`: of the speed message where a profile secures it ([auth])."""
        self.layout = layout
        self.speed = speed
        self.rx = Receiver(layout, reads(speed))
        self.verifier, self.sealer, self.speed_verifier = verifier, sealer, speed_verifier
        self._unreported, self._next_report_s = 0, -math.inf
        self.tx = Transmitter(layout)
        self.logic = SupervisorLogic(
            silence_s=layout.timeout_s("DIAG_FaultStatus"),
            start_s=time.monotonic() if start_s is None else start_s,
            cycle_s=layout.cycle_s("DIAG_FaultStatus"),
            grace_s=grace_s,
            budget_s=budget_s,
        )
        self.sent = 0
        self.reset_requested = threading.Event()  # set from a signal handler; taken by `run`

    def on_message(self, msg: can.Message, now: float | None = None) -> None:
        """A frame, at `now` on the supervisor's clock (default: the frame's timestamp)."""
        t = msg.timestamp if now is None else now
        if self._authentic(msg.arbitration_id, bytes(msg.data), t):
            self._take(self.rx.check_message(msg), t, msg.timestamp)

    def on_frame(self, fr: Frames, k: int, now: float) -> None:
        """Row k of a block of received frames, at `now` on the supervisor's clock."""
        if self._authentic(int(fr.ids[k]), fr.data[k, : fr.dlen[k]].tobytes(), now):
            self._take(self.rx.check_row(fr, k), now, float(fr.ts[k]))

    def _authentic(self, frame_id: int, data: bytes, t: float) -> bool:
        """Whether a frame goes on to the E2E check: any frame but the monitor link's,
        and those of its frames that verify. Verified first, so that a forged frame never
        reaches the E2E receiver's counter state. A secured speed frame that fails is not
        read (the speed then goes stale: the supervisor takes the car for moving)."""
        sv = self.speed_verifier
        if sv is not None and frame_id in (sv.status_id, sv.sync_id):
            got = sv.check(frame_id, data)
            if got.verdict in FAILED:
                self._report_failure(t, f"{self.speed[0]} {got.verdict.value}: {got.cause}")
            if got.verdict is not Verdict.OK:
                self.logic.tick(t)
            return got.verdict is Verdict.OK
        v = self.verifier
        if v is None or frame_id not in (v.status_id, v.sync_id):
            return True
        got = v.check(frame_id, data)
        if got.verdict is Verdict.OK:
            return True
        if got.verdict in FAILED:
            self._report_failure(t, f"DIAG link {got.verdict.value}: {got.cause}")
            if frame_id == v.status_id:
                self.logic.on_auth_failure(t, f"{got.verdict.value}, {got.cause}")
                return False
        elif got.verdict is Verdict.SYNCED:
            log.info("DIAG link synchronised at freshness %d", got.fv)
        self.logic.tick(t)
        return False

    def _take(self, got: Received, t: float, stamp: float) -> None:
        """A checked frame seen at `t`; `stamp`, its receive time, dates its freshness."""
        if got.name == "DIAG_FaultStatus" and got.status is E2EStatus.OK and got.signals is not None:
            message, signal, to_m_s = self.speed
            fresh = self.rx.fresh(message, stamp)
            moving = fresh is not E2EStatus.OK or self.rx.value(message, signal) * to_m_s >= MOVING_M_S
            self.logic.on_status(t, int(got.signals["Diagnosis"]), int(got.signals["MonitorState"]), moving)
        else:
            self.logic.tick(t)  # any frame moves time on: silence counts from here too

    def _report_failure(self, t: float, what: str) -> None:
        """One warning at the first failure, then at most one per AUTH_REPORT_S with the
        count since: a rogue beside the genuine stream must not flood the journal."""
        self._unreported += 1
        if t >= self._next_report_s:
            log.warning("%d frame(s) failed authentication since the last report; last %s",
                        self._unreported, what)  # fmt: skip
            self._unreported, self._next_report_s = 0, t + AUTH_REPORT_S

    def state(self) -> tuple[int, bytes]:
        """This cycle's SUP_State: (arbitration id, protected bytes); its counter moves on."""
        arb, data = self.tx.encode("SUP_State", {"Mode": int(self.logic.mode)})
        return arb, data if self.sealer is None else self.sealer.seal_bytes(data)

    def state_frame(self) -> can.Message:
        arb, data = self.state()
        return can.Message(arbitration_id=arb, data=data, is_extended_id=False)

    def take_queued(self, io: FrameIO, fr: Frames, since: float, rx: Episodes) -> float:
        """Every frame queued, up to DRAIN_MAX, each at its kernel receive time on the
        monotonic clock (not before `since`, the last cycle's); a failing bus reads as
        silence. Returns now."""
        for _ in range(DRAIN_MAX // BATCH):
            try:
                n = io.read(fr, 0.0)
            except (can.CanError, OSError) as exc:  # e.g. the interface went down: silence, not death
                now = time.monotonic()
                rx.failed(exc, now)
                return now
            now = time.monotonic()
            rx.ok(now)
            # Frames carry the kernel's wall-clock stamps. Clamped into this cycle, a step of
            # the wall clock moves a frame by one cycle at most, never into a silence.
            to_mono = now - time.time()
            for k in range(n):
                t = float(fr.ts[k]) + to_mono
                self.on_frame(fr, k, min(max(t, since), now) if math.isfinite(t) else now)
            if n < BATCH:
                return now
        return time.monotonic()

    def run(self, bus: can.BusABC, stop: threading.Event, on_cycle: Callable[[], None] | None = None) -> None:
        """Until `stop`, a cyclic task on monotonic deadlines of the DBC's SUP_State cycle:
        take the queued frames, judge, send SUP_State, call `on_cycle`. One wake a cycle,
        not one a frame: in the emulated CI guest a wake for each of 250 frames/s took
        half a core."""
        cycle = self.layout.cycle_s("SUP_State")
        io, fr = frame_io(bus), Frames.empty(BATCH)
        rx, tx = Episodes(log, "receive"), Episodes(log, "SUP_State send")
        start = last = time.monotonic()
        n, next_sync = 0, start
        while not stop.is_set():
            if self.reset_requested.is_set():
                self.reset_requested.clear()
                last = time.monotonic()  # frames queued before the reset count from it
                self.logic.reset(last)
            # Wake at the cycle, or earlier when the silence limit runs out before it: the
            # SAFE_STOP then goes out at once, not up to a cycle later (cyclic and on change).
            due = start + n * cycle
            silent = self.logic.silence_ends_s()
            early = silent is not None and last < silent < due
            if stop.wait(max((silent if early else due) - time.monotonic(), 0.0)):
                break
            # Judge silence only on what is on the bus: every queued frame first, so that
            # a supervisor late on its cycle does not read its own lag as silence.
            mode = self.logic.mode
            now = last = self.take_queued(io, fr, last, rx)
            self.logic.tick(now)
            if early and self.logic.mode is mode:
                continue  # a frame came in time: the cycle's frame goes out at its time
            try:
                # the link's full freshness, every SYNC_CYCLE_S and first after failed sends:
                # frames lost past the 8-bit window would fail at the receivers until it
                if self.sealer is not None and (now >= next_sync or tx.failures):
                    io.send(*self.sealer.sync_frame())
                    next_sync = max(next_sync + SYNC_CYCLE_S, now)
                io.send(*self.state())
                self.sent += 1
                tx.ok(now)
            except (can.CanError, OSError) as exc:
                tx.failed(exc, now)
            if early:
                continue  # the mode change's own frame: the cycle's still goes out at its time
            if on_cycle is not None:
                on_cycle()
            n += 1
            if time.monotonic() - (start + n * cycle) > 10 * cycle:
                n = int((time.monotonic() - start) / cycle) + 1  # overrun: skip, do not burst

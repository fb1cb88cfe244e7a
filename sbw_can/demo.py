"""`sbw-can demo`: emulator, monitor and supervisor on one python-can virtual bus.

Three threads, each with its own bus handle on the same virtual channel, exactly as the
three programs meet on a real bus; a fault is injected in the emulator and the
supervisor's transitions are printed as they happen.
"""

from __future__ import annotations

import gc
import logging
import math
import secrets
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field

import can

import firmware_model as fm
from sbw_can.bus.keys import Key
from sbw_can.bus.profile import Profile
from sbw_can.bus.secoc import sealer_for, verifier_for
from sbw_can.bus.wire import Layout
from sbw_can.diag.daemon import run_monitor
from sbw_can.diag.engine import MonitorEngine, StatusFrame
from sbw_can.diag.episodes import freeze_heap
from sbw_can.diag.inputs import InputSpec
from sbw_can.diag.supervisor import MODE_FOR, SPEED_SIGNAL, Mode, Supervisor
from sbw_can.sim.emulator import Frame, frames_from, send_live
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements

EXPECTED_MODE = {
    "none": Mode.NORMAL,
    "steer-angle-bias": MODE_FOR[fm.Diagnosis.STEER_ANGLE_SENSOR],
    "yaw-rate-bias": MODE_FOR[fm.Diagnosis.YAW_RATE_SENSOR],
    "current-sensor-bias": MODE_FOR[fm.Diagnosis.MOTOR_OR_CURRENT_SENSOR],
    "motor-constant-drop": MODE_FOR[fm.Diagnosis.MOTOR_OR_CURRENT_SENSOR],
    "steer-angle-drift": MODE_FOR[fm.Diagnosis.STEER_ANGLE_SENSOR],
    "yaw-rate-drift": MODE_FOR[fm.Diagnosis.YAW_RATE_SENSOR],
    "current-sensor-drift": MODE_FOR[fm.Diagnosis.MOTOR_OR_CURRENT_SENSOR],
    "motor-constant-fade": MODE_FOR[fm.Diagnosis.MOTOR_OR_CURRENT_SENSOR],
}


@dataclass
class DemoResult:
    scenario: Scenario
    final_mode: Mode
    diagnosis: fm.Diagnosis
    detection_delay_s: float | None
    switch_delay_s: float | None
    frames: int
    e2e_errors: int
    transitions: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.final_mode is EXPECTED_MODE[self.scenario.fault]

    def summary(self) -> dict:
        sc = self.scenario
        return {
            "fault": sc.fault,
            "magnitude": sc.magnitude_value,
            "onset_s": sc.onset_s if sc.fault != "none" else None,
            "expected_mode": EXPECTED_MODE[sc.fault].name,
            "final_mode": self.final_mode.name,
            "diagnosis": self.diagnosis.name,
            "detection_delay_s": self.detection_delay_s,
            "switch_delay_s": self.switch_delay_s,
            "frames": self.frames,
            "e2e_errors": self.e2e_errors,
            "ok": self.ok,
            "transitions": self.transitions,
        }


def run_demo(
    sc: Scenario,
    cal: fm.Calibration,
    layout: Layout,
    echo: bool = True,
    spec: InputSpec | None = None,
    profile: Profile | None = None,
    plant_T_s: float | None = None,
) -> DemoResult:
    """The three programs on one virtual bus; with a vehicle profile (`spec`, `profile`,
    `layout` its bus) the emulator speaks its layout, the plant stepping at plant_T_s."""
    channel = f"sbw-demo-{uuid.uuid4().hex[:8]}"
    buses = [can.Bus(interface="virtual", channel=channel) for _ in range(3)]
    emu_bus, mon_bus, sup_bus = buses
    stop = threading.Event()
    engine = MonitorEngine(cal, layout, spec=spec)
    plant_T_s = plant_T_s or cal.T_s_s
    meas = measurements(sc, plant_T_s)
    speed = SPEED_SIGNAL if profile is None else profile.speed_signal
    # The status links authenticated as deployed, with keys of this run only (in memory)
    diag_key, sup_key = (Key(link, secrets.token_bytes(16), "the demo") for link in ("diag", "sup"))
    sealer = sealer_for(layout, "diag", diag_key, None)
    supervisor = Supervisor(  # its start-up grace runs from here
        layout, speed=speed, verifier=verifier_for(layout, "diag", diag_key, None),
        sealer=sealer_for(layout, "sup", sup_key, None),
    )  # fmt: skip
    onset_wall: float | None = None  # when the emulator sent the first faulty frame (frame clock)
    onset_mono: float | None = None  # the same instant on the supervisor's monotonic clock
    diag_t: float | None = None  # frame time of the first diagnosis
    frames_on_bus = 0
    seen = 0  # transitions already echoed
    lock = threading.Lock()
    lines: list[str] = []

    def say(text: str) -> None:
        with lock:
            lines.append(text)
            if echo:
                print(text, flush=True)

    def on_sent(f: Frame, sent_at: float) -> None:
        nonlocal frames_on_bus, onset_wall, onset_mono
        frames_on_bus += 1
        if onset_wall is None and sc.fault != "none" and f.t_s >= sc.onset_s:
            onset_wall, onset_mono = sent_at, time.monotonic()
            say(f"[emulator]   t={f.t_s:7.3f} s  fault injected: {sc.fault} {sc.magnitude_value:g}")

    def on_status(frame: StatusFrame) -> None:
        nonlocal frames_on_bus, diag_t, seen
        frames_on_bus += 1
        if diag_t is None and frame.diagnosis is not fm.Diagnosis.NONE:
            # On the bus right after the frame that completed its step came in
            diag_t = engine.last_frame_t or math.nan
        for tr in engine.transitions[seen:]:
            if tr.what == "diagnosis":
                say(f"[monitor]    step {tr.step} diagnosis {tr.old} -> {tr.new} ({tr.cause})")
        seen = len(engine.transitions)

    class Echo(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            say(f"[supervisor] {record.getMessage()}")

    sup_log = logging.getLogger("sbw_can.diag.supervisor")
    handler = Echo()
    sup_log.addHandler(handler)
    saved = sup_log.level, sup_log.propagate
    sup_log.setLevel(logging.INFO)
    sup_log.propagate = False
    threads = [
        threading.Thread(
            target=run_monitor,
            args=(mon_bus, engine, stop, None, on_status),
            kwargs={"sealer": sealer},
            daemon=True,
        ),
        threading.Thread(target=supervisor.run, args=(sup_bus, stop), daemon=True),
    ]
    frames = list(frames_from(meas, layout, plant_T_s, 0.0, profile))  # encoded before the clock starts
    freeze_heap()  # as the daemons do: a full collection over the loaded heap would stall them
    # Three programs in one interpreter take turns at its lock: switching every 1 ms, not
    # Python's 5 ms, keeps each one's latency near what it has in a process of its own.
    switch = sys.getswitchinterval()
    sys.setswitchinterval(0.001)
    try:
        for t in threads:
            t.start()
        send_live(emu_bus, frames, stop, on_sent)
        # The scenario's outcome is the supervisor's mode once the last status frames are in:
        # after that the inputs are gone, the monitor goes INPUT_INVALID and, past the 100 ms
        # coverage budget, the supervisor rightly degrades; that is not the scenario's.
        time.sleep(0.03)
        final_mode = supervisor.logic.mode
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=2.0)
        for b in buses:
            b.shutdown()
        sup_log.removeHandler(handler)
        sup_log.setLevel(saved[0])
        sup_log.propagate = saved[1]
        gc.unfreeze()  # the demo may run inside a longer process (the tests)
        sys.setswitchinterval(switch)
    onset = onset_wall
    # Bus time (frame timestamps), onset to the first diagnosing status frame. Not the
    # step's own time: a step runs as soon as its frames are in, before its sampling instant.
    det = (diag_t - onset) if (diag_t is not None and onset is not None) else None
    change = next((c for c in supervisor.logic.changes if c.new is not Mode.NORMAL), None)
    switch = (change.t_s - onset_mono) if (change is not None and onset_mono is not None) else None
    return DemoResult(
        scenario=sc,
        final_mode=final_mode,
        diagnosis=engine.state.diagnosis,
        detection_delay_s=None if det is None or not math.isfinite(det) else round(det, 4),
        switch_delay_s=None if switch is None else round(switch, 4),
        frames=frames_on_bus + supervisor.sent,
        e2e_errors=engine.rx.e2e_errors + supervisor.rx.e2e_errors,
        transitions=lines,
    )

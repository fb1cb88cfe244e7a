"""The engine on the synthetic foreign vehicle's bus (tests/data/foreign.*), frame by frame.

Frames are built here with cantools and the Toyota checksum computed by its rule, not by
the emulator: an 80 Hz angle, 50 Hz torque, 100 Hz yaw rate with a quality flag (the
clock: steps of 10 ms), 40 Hz speed, a 50 Hz handwheel with a plain counter. Each step must
use, of every stream, its latest frame at or before the step's time (so a 40 Hz sample
is up to 25 ms old), and a missing, failing or flagged one makes the step INPUT_INVALID
with the cause, never a value held past its slot.
"""

from __future__ import annotations

import math
from pathlib import Path

import cantools
import numpy as np
import pytest

import firmware_model as fm
from sbw_can.bus.profile import load_profile
from sbw_can.cli.vehicle import spec_of
from sbw_can.diag.replay import replay
from sbw_can.sim.calibration import default_calibration

DATA = Path(__file__).resolve().parent / "data"
DURATION_S = 3.0
# message: (cycle s, first send time s); the speed's 2 ms offset keeps every step time
# at least 1.5 ms from a speed frame, so "latest at or before" has one answer
STREAMS = {
    "STEER_SENSOR": (0.0125, 0.0),
    "ACTUATOR_STATUS": (0.020, 0.001),
    "YAW_SENSOR": (0.010, 0.0005),
    "WHEEL_SPEED": (0.025, 0.002),
    "DRIVER_INPUT": (0.020, 0.0015),
}
SPEED0_KMH, SPEED_STEP_KMH = 54.0, 0.36  # frame n carries 15 + 0.1 n m/s


def toyota(frame_id: int, data: bytearray) -> None:
    """Toyota's rule, stated independently of the code: ID bytes + length + data bytes."""
    data[-1] = (frame_id & 0xFF) + (frame_id >> 8) + len(data) + sum(data[:-1]) & 0xFF


def bus(drop=(), flag=(), corrupt=(), skip_counter=()) -> list[tuple[float, int, bytes]]:
    """The frames, sorted by time; drop/flag/corrupt: (message, n) of frames to leave out,
    to send with YawRateQf 0, to send with a wrong checksum; skip_counter: DRIVER_INPUT
    frame numbers whose counter jumps by two."""
    db = cantools.database.load_file(str(DATA / "foreign.dbc"))
    out = []
    for name, (cycle, first) in STREAMS.items():
        msg = db.get_message_by_name(name)
        jump = 0
        for n in range(int(DURATION_S / cycle)):
            if (name, n) in drop:
                continue
            values = {s.name: 0 for s in msg.signals}
            if name == "STEER_SENSOR":
                values["RoadWheelAngle"] = 0.01
            elif name == "ACTUATOR_STATUS":
                values["MotorTorque"] = 5.0
            elif name == "YAW_SENSOR":
                values["YawRateQf"] = 0 if (name, n) in flag else 1
            elif name == "WHEEL_SPEED":
                values["VehSpeed"] = SPEED0_KMH + SPEED_STEP_KMH * n
            elif name == "DRIVER_INPUT":
                jump += n in skip_counter
                values["AliveCounter"] = (n + jump) % 16
            data = bytearray(msg.encode(values, strict=False))
            if name != "DRIVER_INPUT":
                toyota(msg.frame_id, data)
                if (name, n) in corrupt:
                    data[-1] ^= 0x5A
            out.append((round(first + n * cycle, 6), msg.frame_id, bytes(data)))
    return sorted(out)


@pytest.fixture(scope="module")
def setup():
    profile = load_profile(DATA / "foreign.toml")
    cal = default_calibration(None, profile.vehicle_path, profile.step_s)
    return cal, profile.layout(), spec_of(profile)


def run(setup, tmp_path, frames):
    cal, layout, spec = setup
    log = tmp_path / "bus.log"
    log.write_text("".join(f"({t:.6f}) can1 {i:03X}#{d.hex().upper()}\n" for t, i, d in frames))
    return replay(log, cal, layout, keep=True, spec=spec)


def test_each_step_reads_the_latest_frame_at_or_before_it(setup, tmp_path):
    engine, _, trace = run(setup, tmp_path, bus())
    cycle, first = STREAMS["WHEEL_SPEED"]
    assert trace.t_s.size == pytest.approx(DURATION_S / 0.01, abs=1)
    # the clock's lattice creeps up to its frames' 0.5 ms offset by 0.1 % of a cycle a frame
    assert np.all(np.diff(trace.t_s) == pytest.approx(0.01, abs=1.1e-5))
    valid = np.isfinite(trace.speed_m_s)
    assert valid.sum() >= trace.t_s.size - 2  # the first step or two wait for a first speed frame
    n = np.round((trace.speed_m_s[valid] - 15.0) / 0.1).astype(int)
    latest = np.floor((trace.t_s[valid] - first) / cycle).astype(int)
    assert np.array_equal(n, latest)
    age = trace.t_s[valid] - (first + n * cycle)
    assert 0.0015 <= age.min() and age.max() <= cycle
    assert engine.rx.counts == {"OK": len(bus())}
    assert fm.Status.ACTIVE in set(trace.status.tolist())


def _invalid(engine, trace, t_from, t_to):
    """Statuses of the steps in [t_from, t_to) and the INPUT_INVALID causes reported."""
    window = (trace.t_s >= t_from) & (trace.t_s < t_to)
    causes = {tr.cause for tr in engine.transitions if tr.what == "status" and tr.new == "INPUT_INVALID"}
    return set(trace.status[window].tolist()), causes


def test_a_missing_slow_frame_is_stale_not_held(setup, tmp_path):
    """WHEEL_SPEED frame 40 (sent 1.002 s) never comes: the steps whose latest slot is it
    (1.002 .. 1.027 s) get no speed, STALE, and nothing from frame 39."""
    engine, _, trace = run(setup, tmp_path, bus(drop={("WHEEL_SPEED", 40)}))
    statuses, causes = _invalid(engine, trace, 1.0025, 1.027)
    assert statuses == {fm.Status.INPUT_INVALID} and "WHEEL_SPEED STALE" in causes
    window = (trace.t_s >= 1.0025) & (trace.t_s < 1.027)
    assert np.isnan(trace.speed_m_s[window]).all()
    after = (trace.t_s >= 1.03) & (trace.t_s < 1.05)
    assert np.isfinite(trace.speed_m_s[after]).all()


def test_a_quality_flag_and_a_bad_checksum_invalidate_their_steps(setup, tmp_path):
    frames = bus(flag={("YAW_SENSOR", 150)}, corrupt={("STEER_SENSOR", 200)})
    engine, _, trace = run(setup, tmp_path, frames)
    # yaw frame 150 is sent at 1.5005 s: the step half a step later reads it
    statuses, causes = _invalid(engine, trace, 1.5005, 1.5105)
    assert statuses == {fm.Status.INPUT_INVALID} and "YAW_SENSOR NOT_VALID" in causes
    # steer frame 200 is sent at 2.5 s, a wrong checksum: the step after it has no angle
    statuses, causes = _invalid(engine, trace, 2.5, 2.5125)
    assert statuses == {fm.Status.INPUT_INVALID} and "STEER_SENSOR WRONG_CRC" in causes
    assert engine.rx.counts["WRONG_CRC"] == 1 and engine.stats.invalid_steps["YAW_SENSOR.NOT_VALID"] >= 1


def test_a_counter_jump_of_the_handwheel_counts_but_does_not_stop_diagnosis(setup, tmp_path):
    """The driver's command only scales the thresholds: its failing frame is counted
    (WRONG_SEQUENCE of a plain 4-bit counter, wrapping at 16), the steps go on."""
    engine, _, trace = run(setup, tmp_path, bus(skip_counter={100}))
    assert engine.rx.counts["WRONG_SEQUENCE"] == 1 and engine.rx.e2e_errors == 1
    assert fm.Status.INPUT_INVALID not in set(trace.status.tolist())
    assert math.isclose(engine.spec.step_s, 0.01)


def test_live_on_a_virtual_bus_status_frames_on_the_profiles_id(setup):
    """The monitor loop on a python-can virtual bus, the emulator sending the test
    vehicle's frames at their rates: DIAG_FaultStatus in dbc/sbw.dbc's layout on the
    profile's 0x7A0, E2E Profile 1 over that ID (autosar-e2e), one per 10 ms step."""
    import sys
    import threading
    import time
    import uuid

    import can
    from e2e.p01 import e2e_p01_check

    from sbw_can.bus.contract import load_contract
    from sbw_can.diag.daemon import run_monitor
    from sbw_can.diag.engine import MonitorEngine
    from sbw_can.sim.emulator import frames_from
    from sbw_can.sim.scenario import Scenario
    from sbw_can.sim.simulate import measurements

    cal, layout, spec = setup
    profile = load_profile(DATA / "foreign.toml")
    channel = f"foreign-{uuid.uuid4().hex[:6]}"
    emu, mon, listener = (can.Bus(interface="virtual", channel=channel) for _ in range(3))
    engine = MonitorEngine(cal, layout, spec=spec)
    stop = threading.Event()
    th = threading.Thread(target=run_monitor, args=(mon, engine, stop))
    plant_T_s = default_calibration().T_s_s
    meas = measurements(Scenario(duration_s=3.0, speed_m_s=15.0, seed=6), plant_T_s)
    # two programs in one interpreter: switch every 1 ms, as the demo does, so that the
    # sender's thread does not hold the monitor's frames back past their STALE limit
    switch = sys.getswitchinterval()
    sys.setswitchinterval(0.001)
    th.start()
    try:
        t0 = time.monotonic()
        for f in frames_from(meas, layout, plant_T_s, 0.0, profile):
            time.sleep(max(0.0, t0 + f.t_s - time.monotonic()))
            emu.send(can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False))
        time.sleep(0.1)
    finally:
        stop.set()
        th.join()
        sys.setswitchinterval(switch)
    status = []
    while (m := listener.recv(0)) is not None:
        if m.arbitration_id == 0x7A0:
            status.append(m)
    for b in (emu, mon, listener):
        b.shutdown()
    diag = load_contract().message("DIAG_FaultStatus")
    assert len(status) >= 3.0 / 0.01 - 5
    assert all(e2e_p01_check(bytearray(m.data), 0x7A0) for m in status)
    states = [diag.decode(bytes(m.data), decode_choices=False)["MonitorState"] for m in status]
    # ACTIVE after the 1 s warm-up (a stall of this machine may re-initialise it later)
    assert int(fm.Status.ACTIVE) in states

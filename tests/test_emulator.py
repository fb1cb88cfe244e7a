"""Emulator: the DBC's cycle times on the bus without drift, candump logs, bus load."""

import threading
import time
import uuid

import can
import numpy as np
import pytest

from sbw_can.sim.emulator import INPUTS, frames_from, send_live, write_log
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements


def test_frames_follow_the_dbc_cycles(contract, cal, layout, ids):
    meas = measurements(Scenario(duration_s=1.0), cal.T_s_s)
    frames = list(frames_from(meas, layout, cal.T_s_s))
    for name in INPUTS:
        msg = contract.message(name)
        ts = np.array([f.t_s for f in frames if f.arbitration_id == msg.frame_id])
        assert np.allclose(np.diff(ts), contract.cycle_s(name))
    # within one instant, by priority
    same = [f.arbitration_id for f in frames if f.t_s == 0.0]
    assert same == sorted(same) == [ids.actuator, ids.driver, ids.yaw, ids.speed]


def test_log_is_candump_format_read_back_by_python_can(contract, cal, tmp_path, layout, ids):
    meas = measurements(Scenario(duration_s=0.5), cal.T_s_s)
    path = tmp_path / "a.log"
    n = write_log(meas, layout, cal.T_s_s, path)
    first = path.read_text().splitlines()[0]
    data = first.split("#")[1]
    assert first == f"(0.000000) vcan0 {ids.actuator:03X}#{data}" and len(data) == 16
    msgs = list(can.LogReader(str(path)))
    assert len(msgs) == n == 0.5 / 0.005 * 2.25
    decoded = contract.db.decode_message(msgs[0].arbitration_id, msgs[0].data)
    assert decoded["SteerAngle"] == pytest.approx(np.degrees(meas.steer_angle_rad[0]), abs=0.005)


def test_live_schedule_is_drift_free(layout, cal, ids):
    """2 s live on a virtual bus: the Actuator period within 2 % of 5 ms and no drift."""
    meas = measurements(Scenario(duration_s=2.0), cal.T_s_s)
    channel = f"emu-{uuid.uuid4().hex[:6]}"
    tx, rx = can.Bus(interface="virtual", channel=channel), can.Bus(interface="virtual", channel=channel)
    stamps = []
    stop = threading.Event()

    def listen():
        while not stop.is_set():
            m = rx.recv(timeout=0.05)
            if m is not None and m.arbitration_id == ids.actuator:
                stamps.append(m.timestamp)

    th = threading.Thread(target=listen)
    th.start()
    t0 = time.monotonic()
    sent = send_live(tx, frames_from(meas, layout, cal.T_s_s))
    elapsed = time.monotonic() - t0
    time.sleep(0.1)
    stop.set()
    th.join()
    tx.shutdown()
    rx.shutdown()
    assert sent == 2.0 / 0.005 * 2.25
    periods = np.diff(stamps)
    assert len(stamps) == 400
    assert periods.mean() == pytest.approx(0.005, rel=0.02)
    assert elapsed == pytest.approx(2.0 - 0.005, abs=0.05)  # deadlines, not accumulated sleeps
    print(f"actuator period {1e3 * periods.mean():.3f} ms, jitter (std) {1e3 * periods.std():.3f} ms")


def test_info_prints_load(contract):
    from sbw_can.sim.emulator import info

    text = info(contract)
    assert "emulator total" in text and "12.15" in text

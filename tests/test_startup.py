"""Start-up order (issue 11): the monitor announces itself before its inputs come."""

import itertools
import threading
import time
import uuid

import can

import firmware_model as fm
from sbw_can.bus.codec import E2EStatus, Receiver
from sbw_can.diag.daemon import run_monitor
from sbw_can.diag.engine import MonitorEngine
from sbw_can.sim.emulator import frames_from, send_live
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements


def test_monitor_sends_init_from_the_start_then_its_steps(cal, layout, ids):
    """No input for 0.3 s: a DIAG_FaultStatus every cycle with MonitorState INIT; then the
    emulator starts and the engine's frames follow, going on with the idle frames' alive
    counter: one E2E stream, every frame OK at the receiver."""
    channel = f"startup-{uuid.uuid4().hex[:6]}"
    mon, emu, rec = (can.Bus(interface="virtual", channel=channel) for _ in range(3))
    stop = threading.Event()
    engine = MonitorEngine(cal, layout)
    th = threading.Thread(target=run_monitor, args=(mon, engine, stop))
    th.start()
    rx = Receiver(layout, ("DIAG_FaultStatus",))
    states, counters = [], []

    def take(until):
        while time.monotonic() < until:
            m = rec.recv(timeout=0.02)
            if m is not None and m.arbitration_id == ids.diag:
                got = rx.check_message(m)
                states.append((got.status, got.signals and int(got.signals["MonitorState"])))
                counters.append(m.data[1] & 0x0F)

    take(time.monotonic() + 0.3)
    idle = len(states)
    meas = measurements(Scenario(duration_s=1.5, seed=3), cal.T_s_s)
    sender = threading.Thread(target=send_live, args=(emu, frames_from(meas, layout, cal.T_s_s)))
    sender.start()
    take(time.monotonic() + 1.7)
    sender.join()
    stop.set()
    th.join()
    for b in (mon, emu, rec):
        b.shutdown()
    assert 0.3 / cal.T_s_s * 0.5 <= idle <= 0.3 / cal.T_s_s + 2  # one a cycle, a loaded machine may lag
    assert all(s == (E2EStatus.OK, fm.Status.INIT) for s in states[:idle])
    assert [s[0] for s in states if s[0] is not E2EStatus.OK] == []
    assert all((b - a) % 15 == 1 for a, b in itertools.pairwise(counters))
    assert any(s[1] == fm.Status.ACTIVE for s in states[idle:])  # the engine took over after its warm-up


def test_supervisor_latch_is_reset_by_sigusr1(tmp_path):
    """`sbw-can supervise` alone: SAFE_STOP when no monitor shows up within its start-up
    window; SIGUSR1 resets it to NORMAL with a new window; SIGTERM ends it with exit 0."""
    import os
    import signal
    import subprocess
    import sys

    err = tmp_path / "sup.err"
    channel = f"sup-reset-{uuid.uuid4().hex[:6]}"
    args = [
        sys.executable,
        "-m",
        "sbw_can",
        "supervise",
        "-i",
        "virtual",
        "-c",
        channel,
        "--startup-grace",
        "0.5",
    ]
    with open(err, "w") as f:
        proc = subprocess.Popen(args, stderr=f, env={**os.environ, "PYTHONUNBUFFERED": "1"})

    def wait_for(text, timeout=60.0, times=1):
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if err.read_text().count(text) >= times:
                return
            time.sleep(0.05)
        raise AssertionError(f"{text!r} not in {err.read_text()}")

    try:
        wait_for("no valid DIAG_FaultStatus within 0.5 s of start")
        proc.send_signal(signal.SIGUSR1)
        wait_for("SAFE_STOP -> NORMAL: reset from SAFE_STOP")
        wait_for("no valid DIAG_FaultStatus within 0.5 s of start", timeout=5.0, times=2)  # a new window
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=30)
    assert rc == 0
    assert err.read_text().count("reset from SAFE_STOP") == 1

"""candump replay: same engine as the live monitor, deterministic, bad input survives."""

import gzip
import itertools
import json
import math
import random
import subprocess
import sys
import threading
import time
import uuid

import can
import numpy as np
import pytest

from sbw_can.bus.logs import LogError, candump_line
from sbw_can.diag.daemon import run_monitor
from sbw_can.diag.engine import MonitorEngine
from sbw_can.diag.replay import replay, summary
from sbw_can.sim.emulator import frames_from, send_live, write_log
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements, run_scenario
from tests.e2e_support import aligned, contiguous


def _time(line: str) -> float:
    """The timestamp of a candump line."""
    return float(line[1 : line.index(")")])


def _restamped(line: str, t: float) -> str:
    """The candump line with the timestamp t."""
    return f"({t:.6f}){line[line.index(')') + 1 :]}"


def _status_lines(path) -> list[str]:
    """The DIAG_FaultStatus lines of a replay's output (each is followed by its DIAG_Residuals)."""
    return [line for line in path.read_text().splitlines() if " 090#" in line]


def _times(path) -> list[float]:
    return [_time(line) for line in _status_lines(path)]


def _payloads(path) -> list[str]:
    return [line.split("#")[1] for line in _status_lines(path)]


@pytest.fixture(scope="module")
def fault_log(tmp_path_factory, cal, layout):
    path = tmp_path_factory.mktemp("logs") / "a.log"
    sc = Scenario(fault="steer-angle-bias", onset_s=2.5, duration_s=4.0, seed=3)
    write_log(measurements(sc, cal.T_s_s), layout, cal.T_s_s, path)
    return sc, path


def test_replay_equals_simulate_and_is_repeatable(cal, layout, ids, fault_log, tmp_path):
    sc, path = fault_log
    eng, rep, _ = replay(path, cal, layout, tmp_path / "d1.log")
    s = summary(eng, rep)
    sim = run_scenario(sc, cal).summary()
    assert s["diagnosis"] == sim["diagnosis"] == "STEER_ANGLE_SENSOR"
    assert abs(s["detection_time_s"] - sim["detection_time_s"]) <= cal.T_s_s
    assert s["steps"] == 4.0 / cal.T_s_s and s["frames"] == 4.0 / cal.T_s_s * 2.25
    replay(path, cal, layout, tmp_path / "d2.log")
    assert (tmp_path / "d1.log").read_bytes() == (tmp_path / "d2.log").read_bytes()
    lines = (tmp_path / "d1.log").read_text().splitlines()
    assert len(lines) == 2 * s["steps"] and lines[0].startswith(f"(0.002500) vcan0 {ids.diag:03X}#")
    # each status frame, then its residuals at the same time, rho' as the trace has them
    status, residuals = lines[0::2], lines[1::2]
    assert all(
        " 090#" in a and " 094#" in b and _time(a) == _time(b) for a, b in zip(status, residuals, strict=True)
    )


def test_live_session_replays_to_the_same_status_frames(cal, layout, ids, tmp_path):
    """Emulator and monitor live on a virtual bus, everything recorded; the replay of the
    recording emits the live monitor's DIAG_FaultStatus frames, byte for byte."""
    channel = f"rec-{uuid.uuid4().hex[:6]}"
    emu, mon, rec = (can.Bus(interface="virtual", channel=channel) for _ in range(3))
    stop = threading.Event()
    recorded: list[can.Message] = []

    def record():
        while not stop.is_set():
            m = rec.recv(timeout=0.05)
            if m is not None:
                recorded.append(m)

    engine = MonitorEngine(cal, layout)
    threads = [
        threading.Thread(target=run_monitor, args=(mon, engine, stop)),
        threading.Thread(target=record),
    ]
    for t in threads:
        t.start()
    sc = Scenario(fault="yaw-rate-bias", onset_s=1.5, duration_s=2.0, seed=5)
    send_live(emu, frames_from(measurements(sc, cal.T_s_s), layout, cal.T_s_s))
    time.sleep(0.2)
    stop.set()
    for t in threads:
        t.join()
    for b in (emu, mon, rec):
        b.shutdown()
    # the steps' status frames: before the first input the monitor announces itself (INIT),
    # and one such frame may go out just after the input's timestamp, before the monitor read it
    first_input = min(m.timestamp for m in recorded if m.arbitration_id == ids.actuator)
    assert contiguous([bytes(m.data) for m in recorded if m.arbitration_id == ids.diag])  # one E2E stream
    live = [bytes(m.data) for m in recorded if m.arbitration_id == ids.diag and m.timestamp >= first_input]
    assert engine.state.diagnosis.name == "YAW_RATE_SENSOR"
    path = tmp_path / "session.log"
    with open(path, "w") as f:
        for m in recorded:
            f.write(candump_line(m.timestamp, "vcan0", m.arbitration_id, bytes(m.data)))
    eng2, _, _ = replay(path, cal, layout, tmp_path / "replayed.log")
    replayed = [bytes.fromhex(p) for p in _payloads(tmp_path / "replayed.log")]
    # The replay has no idle cycles: its alive counter starts at 0, the live one goes on from
    # the announcements'. Both run contiguously, and but for the counter (and the CRC over
    # it) the frames are equal (tests/e2e_support.py).
    assert contiguous(replayed)
    live, replayed = aligned(live, replayed, ids.diag)
    # The recorder stops with the monitor: the last few live frames may not be on record,
    # and the replay steps on through the record's last timestamps. Compare what both have.
    n = min(len(live), len(replayed))
    assert n >= 2.0 / cal.T_s_s - 2
    assert live[:n] == replayed[:n]
    assert eng2.first_diagnosis.step == engine.first_diagnosis.step


def test_malformed_lines_other_buses_and_time_faults(cal, layout, ids, fault_log, tmp_path):
    _, path = fault_log
    actuator, yaw = f"{ids.actuator:03X}", f"{ids.yaw:03X}"
    lines = path.read_text().splitlines(keepends=True)
    lines.insert(10, "garbage that is no frame\n")
    lines.insert(20, f"(12.5) vcan0 {actuator}#123\n")  # odd number of hex digits
    lines.insert(30, f"(0.1) can1 {actuator}#0011223344556677\n")  # another bus
    lines.insert(40, f"(0.0001) vcan0 {actuator}#0011223344556677\n")  # backwards in time, bad CRC too
    lines.append(f"(9999.0) vcan0 {yaw}#0011223344556677\n")  # a jump (an input: only inputs drive the clock)
    bad = tmp_path / "bad.log"
    bad.write_text("".join(lines))
    eng, rep, _ = replay(bad, cal, layout)
    s = summary(eng, rep)
    assert s["malformed_lines"] == 2
    assert [e["line"] for e in s["malformed_examples"]] == [11, 21]
    assert s["other_bus_frames"] == 1 and s["time_backwards"] == 1 and s["time_jumps"] == 1
    assert s["diagnosis"] == "STEER_ANGLE_SENSOR"  # the good frames still diagnose


def test_gzip_and_truncated_gzip(cal, layout, fault_log, tmp_path):
    _, path = fault_log
    gz = tmp_path / "a.log.gz"
    gz.write_bytes(gzip.compress(path.read_bytes()))
    full = summary(*replay(gz, cal, layout)[:2])
    assert full["frames"] == 4.0 / cal.T_s_s * 2.25 and not full["truncated"]
    cut = tmp_path / "cut.log.gz"
    cut.write_bytes(gz.read_bytes()[: len(gz.read_bytes()) // 2])
    part = summary(*replay(cut, cal, layout)[:2])
    assert part["truncated"] and 0 < part["frames"] < full["frames"]


def test_other_formats_through_logreader(cal, layout, fault_log, tmp_path):
    _, path = fault_log
    asc = tmp_path / "a.asc"
    with can.ASCWriter(str(asc)) as w:
        for m in can.LogReader(str(path)):
            w.on_message_received(m)
    s = summary(*replay(asc, cal, layout)[:2])
    assert s["diagnosis"] == "STEER_ANGLE_SENSOR"


@pytest.mark.parametrize("content", [None, b"\x00\x01binary nonsense\n" * 50])
def test_unreadable_input_exits_nonzero_with_message(cal, layout, tmp_path, content):
    path = tmp_path / "x.log"
    if content is not None:
        path.write_bytes(content)
    out = subprocess.run(
        [sys.executable, "-m", "sbw_can", "replay", str(path), "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2
    assert "cannot open" in out.stderr or "not a candump log" in out.stderr
    with pytest.raises(LogError):
        replay(path, cal, layout)


def test_cli_acceptance(tmp_path):
    a, d1, d2 = tmp_path / "a.log", tmp_path / "d.log", tmp_path / "d2.log"

    def run(*args):
        return subprocess.run(
            [sys.executable, "-m", "sbw_can", *args],
            capture_output=True,
            text=True,
            timeout=300,
            check=True,
        )

    run(
        "emulate",
        "--fault",
        "steer-angle-bias",
        "--onset",
        "5",
        "--duration",
        "10",
        "--seed",
        "3",
        "--output",
        str(a),
    )
    s = json.loads(run("replay", str(a), "--output", str(d1), "--json").stdout)
    run("replay", str(a), "--output", str(d2), "--json")
    assert s["diagnosis"] == "STEER_ANGLE_SENSOR" and 0 <= s["detection_time_s"] - 5.0 <= 0.020
    assert s["variant"] == "shipped"
    assert {
        "frames",
        "steps",
        "diagnosis",
        "detection_time_s",
        "transitions",
        "e2e_errors",
        "timeouts",
        "malformed_lines",
        "seconds",
        "frames_per_s",
    } <= s.keys()
    assert d1.read_bytes() == d2.read_bytes()


def test_only_input_frames_drive_the_step_clock(cal, layout, ids, fault_log, tmp_path):
    """Frames of other messages (here the supervisor's SUP_State for 30 s before the
    emulator starts) are counted but do not anchor or advance the steps: the live
    daemon's kernel filter keeps them from its engine, and replay must match it."""
    _, path = fault_log
    t0 = 1_700_000_000.0
    sup = [candump_line(t0 - 30.0 + 0.01 * k, "vcan0", ids.sup, bytes(8)) for k in range(3000)]
    shifted = [_restamped(line, _time(line) + t0) for line in path.read_text().splitlines(keepends=True)]
    mixed = tmp_path / "mixed.log"
    mixed.write_text("".join(sorted(sup + shifted, key=_time)))
    eng, _, _ = replay(mixed, cal, layout, tmp_path / "d.log")
    plain, _, _ = replay(path, cal, layout, tmp_path / "d0.log")
    assert eng.rx.counts["other_contract_id"] == 3000
    assert eng.stats.steps == plain.stats.steps  # no steps for the 30 s before the first input
    first = (tmp_path / "d.log").read_text().splitlines()[0]
    assert first.startswith(f"({t0 + cal.T_s_s / 2:.6f}) vcan0 {ids.diag:03X}#")
    assert eng.first_diagnosis.step == plain.first_diagnosis.step
    # the same status frames, byte for byte
    assert _payloads(tmp_path / "d.log") == _payloads(tmp_path / "d0.log")


def test_a_stream_that_restarts_after_a_silence_gets_the_grid_half_a_step_after_it(
    cal, layout, fault_log, tmp_path
):
    """Inputs silent past every timeout, then back at another phase of the step grid (a
    restarted sender): the grid is re-anchored half a step after the first frame back, so
    that the restarted frames do not sit on step boundaries."""
    _, path = fault_log
    lines = path.read_text().splitlines(keepends=True)
    gap = 5.0013  # a silence of 5 s, and 1.3 ms off the old grid
    moved = [_restamped(line, _time(line) + gap) if _time(line) >= 1.0 else line for line in lines]
    restarted = tmp_path / "restart.log"
    restarted.write_text("".join(moved))
    eng, _, _ = replay(restarted, cal, layout, tmp_path / "d.log")
    steps = _times(tmp_path / "d.log")
    back = 1.0 + gap
    after = [t for t in steps if t > back]
    assert after[0] == pytest.approx(back + cal.T_s_s / 2, abs=1e-6)
    assert all(b - a == pytest.approx(cal.T_s_s, abs=1e-6) for a, b in itertools.pairwise(after))
    # the silence itself was stepped through, flagged, on the old grid
    during = [t for t in steps if 1.0 + 0.2 < t < back]
    assert len(during) == pytest.approx((gap - 0.2) / cal.T_s_s, abs=2)
    assert eng.stats.invalid_steps["SBW_Actuator.NO_NEW_DATA"] > 0


def _restamp(path, out, stamp):
    """Copy a candump log with each instant's frames moved to stamp(t, k) (k: the instant's
    index), keeping their order; returns the new file."""
    k, prev_t, prev_new, moved = -1, None, -math.inf, []
    for line in path.read_text().splitlines(keepends=True):
        t = _time(line)
        if t != prev_t:
            k, prev_t = k + 1, t
        new = max(stamp(t, k), prev_new + 1e-6)  # a queue: a late frame delays the next ones
        prev_new = new
        moved.append(_restamped(line, new))
    out.write_text("".join(moved))
    return out


@pytest.mark.parametrize("fault", ["none", "yaw-rate-bias", "steer-angle-bias"])
def test_late_frames_are_read_in_their_own_step(cal, layout, tmp_path, fault):
    """A loaded sender: 5 % of the emulator's instants go out 2.5 to 19.5 ms late (the frames
    after them queue behind), all others up to 0.5 ms late. Within the 20 ms allowance
    every frame is still read in the step of its slot, so the status frames are the clean
    log's, byte for byte: no false diagnosis, the same detection step. (Sampling by
    arrival read 1 % of instants late by 2.5-7.5 ms as a yaw-rate fault in 4 of 5 logs.)"""
    sc = Scenario(fault=fault, onset_s=3.0, duration_s=6.0, seed=21)
    clean = tmp_path / "clean.log"
    write_log(measurements(sc, cal.T_s_s), layout, cal.T_s_s, clean)
    rng = random.Random(5)
    late = {k: rng.uniform(2.5e-3, 19.5e-3) for k in range(int(6.0 / cal.T_s_s)) if rng.random() < 0.05}
    jitter = [rng.uniform(0.0, 0.5e-3) for _ in range(int(6.0 / cal.T_s_s) + 1)]
    loaded = _restamp(clean, tmp_path / "late.log", lambda t, k: t + late.get(k, jitter[k]))
    e0, _, _ = replay(clean, cal, layout, tmp_path / "d0.log")
    e1, _, _ = replay(loaded, cal, layout, tmp_path / "d1.log")
    assert len(late) > 50
    assert e1.stats.steps == e0.stats.steps == 6.0 / cal.T_s_s
    assert _payloads(tmp_path / "d1.log") == _payloads(tmp_path / "d0.log")
    want = "NONE" if fault == "none" else fault.removesuffix("-bias").replace("-", "_").upper() + "_SENSOR"
    assert e1.state.diagnosis.name == want
    if fault != "none":
        assert e1.first_diagnosis.step == e0.first_diagnosis.step


@pytest.mark.parametrize("ppm", [-500.0, 500.0])
def test_sender_clock_drift_is_followed(cal, layout, tmp_path, ppm):
    """The sender's clock runs 500 ppm off ours (five times a crystal's tolerance): over a
    12 s log its frames drift 6 ms, more than a step, against the first one's grid. The
    lattices follow: the steps keep the sender's period and the status frames are those
    of the undrifted log, diagnosis included."""
    path = tmp_path / "a.log"
    sc = Scenario(fault="steer-angle-bias", onset_s=10.0, duration_s=12.0, seed=4)
    write_log(measurements(sc, cal.T_s_s), layout, cal.T_s_s, path)
    drifted = _restamp(path, tmp_path / "drift.log", lambda t, k: 50.0 + t * (1.0 + ppm * 1e-6))
    e0, _, _ = replay(path, cal, layout, tmp_path / "d0.log")
    e1, _, _ = replay(drifted, cal, layout, tmp_path / "d1.log")
    assert _payloads(tmp_path / "d1.log") == _payloads(tmp_path / "d0.log")
    assert e1.first_diagnosis.step == e0.first_diagnosis.step
    assert e1.state.diagnosis.name == "STEER_ANGLE_SENSOR"
    steps = _times(tmp_path / "d1.log")
    period = (steps[-1] - steps[0]) / (len(steps) - 1)
    assert period == pytest.approx(cal.T_s_s * (1.0 + ppm * 1e-6), rel=2e-5)  # on the sender's clock


@pytest.mark.parametrize("fault", ["none", "steer-angle-bias"])
def test_a_sender_catching_up_on_a_backlog_is_flagged_not_diagnosed(cal, layout, tmp_path, fault):
    """The sender stalls for the first 2 s and then sends its backlog 4 times as fast (the
    frames of one instant still together, counters running on): the frames come up to 2 s
    before their slots. Those steps are INPUT_INVALID (STALE), none diagnoses; once the
    sender is back on time the monitor re-initialises and diagnoses at the clean log's step.
    (Taken as they came, the compressed data drew a false yaw-rate diagnosis.)"""
    sc = Scenario(fault=fault, onset_s=5.0, duration_s=8.0, seed=8)
    clean = tmp_path / "clean.log"
    write_log(measurements(sc, cal.T_s_s), layout, cal.T_s_s, clean)
    late = _restamp(clean, tmp_path / "backlog.log", lambda t, k: max(t, 2.0 + 0.25 * t))
    e0, _, _ = replay(clean, cal, layout, None)
    e1, _, _ = replay(late, cal, layout, None)
    assert e1.stats.steps == e0.stats.steps == 8.0 / cal.T_s_s  # one step per actuator frame
    caught_up = 2.0 / 0.75  # 2 + t/4 = t
    flagged = [t for t in e1.transitions if t.what == "status" and t.new == "INPUT_INVALID"]
    assert flagged and "STALE" in flagged[0].cause
    back = [t for t in e1.transitions if t.what == "status" and t.new == "INIT" and t.step > 0]
    assert back[-1].step == pytest.approx(caught_up / cal.T_s_s, abs=5)  # within 25 ms of it
    if fault == "none":
        assert e1.first_diagnosis is None
    else:
        assert e1.first_diagnosis.step == e0.first_diagnosis.step
        assert e1.state.diagnosis == e0.state.diagnosis


@pytest.mark.parametrize("fault", ["none", "yaw-rate-bias"])
def test_a_stalling_sender_flags_the_steps_it_misses(cal, layout, tmp_path, fault):
    """The sender stalls four times for 25 to 60 ms (longer than the 20 ms a step waits)
    and then sends what it owes back to back. The steps whose own frames did not come in
    time are INPUT_INVALID (STALE): a held older value would be a sample out of its time.
    One step per actuator frame all the same, no false diagnosis, and a fault after the
    stalls (and the 1 s warm-up that follows them) is found at the clean log's step."""
    sc = Scenario(fault=fault, onset_s=6.5, duration_s=8.0, seed=11)
    clean = tmp_path / "clean.log"
    write_log(measurements(sc, cal.T_s_s), layout, cal.T_s_s, clean)
    stalls = [(1.3013, 0.030), (2.1027, 0.060), (3.7031, 0.025), (4.6042, 0.040)]

    def stamp(t, k):
        return next((s + d for s, d in stalls if s <= t < s + d), t)

    stalled = _restamp(clean, tmp_path / "stalled.log", stamp)
    e0, _, _ = replay(clean, cal, layout, None)
    e1, _, _ = replay(stalled, cal, layout, None)
    assert e1.stats.steps == e0.stats.steps == 8.0 / cal.T_s_s
    assert e1.stats.invalid_steps["SBW_Actuator.STALE"] > 0
    flagged = [t.step for t in e1.transitions if t.what == "status" and t.new == "INPUT_INVALID"]
    assert len(flagged) == len(stalls)
    if fault == "none":
        assert e1.first_diagnosis is None
    else:
        assert e1.first_diagnosis.step == e0.first_diagnosis.step
        assert e1.state.diagnosis.name == "YAW_RATE_SENSOR"


def test_a_recording_of_a_kernel_bus_replays_to_its_fault(cal, layout):
    """tests/data/vcan-guest-yaw-rate.log: `candump -L vcan0` in the CI guest (a real Linux
    kernel's SocketCAN timestamps, its jitter) while `sbw-can emulate --fault yaw-rate-bias
    --onset 4 --duration 8 --seed 31` sent. The replay isolates the yaw-rate sensor within
    the paper's reach of the onset (the campaigns: <= 22 ms) and reads every frame OK."""
    from pathlib import Path

    log = Path(__file__).parent / "data" / "vcan-guest-yaw-rate.log"
    eng, rep, _ = replay(log, cal, layout)
    first_frame = _time(log.read_text().splitlines()[0])
    assert rep.frames == 8.0 * 450 and eng.rx.counts["OK"] == rep.frames
    assert eng.state.diagnosis.name == "YAW_RATE_SENSOR"
    # the first frame leaves up to a step after the emulator's clock starts
    assert -0.005 <= eng.first_diagnosis.t_s - (first_frame + 4.0) <= 0.022


def test_the_residuals_frames_carry_the_steps_residuals(cal, layout, contract, fault_log, tmp_path):
    """DIAG_Residuals, decoded by cantools, is each step's rho1', rho2' to its 0.001 deg
    resolution (saturated at +-32.767 deg), in the order of the status frames."""
    _, path = fault_log
    _, _, trace = replay(path, cal, layout, tmp_path / "d.log", keep=True)
    msg = contract.message("DIAG_Residuals")
    frames = [bytes.fromhex(line.split("#")[1]) for line in (tmp_path / "d.log").read_text().splitlines()
              if " 094#" in line]  # fmt: skip
    got = np.array([[msg.decode(f)["Residual1"], msg.decode(f)["Residual2"]] for f in frames])
    want = np.clip(trace.rho_deg[:, :2], -32.768, 32.767)
    assert got.shape == want.shape and np.abs(got - want).max() <= 0.0005 + 1e-9
    assert np.abs(want).max() > 0.1  # the fault's residuals, not only zeros

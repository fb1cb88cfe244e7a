"""Never blind while NORMAL (issue 11): the newcomer report's reproductions, through the
monitor's engine (replay of real emulator logs, bad frames written into them) and the
supervisor's logic on the status frames that come out."""

import time

import pytest

from sbw_can.bus.codec import Transmitter
from sbw_can.diag.replay import replay
from sbw_can.diag.supervisor import BLIND_BUDGET_S, Mode, SupervisorLogic
from sbw_can.sim.emulator import write_log
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements

ONSET_S = 3.0


@pytest.fixture(scope="module")
def yaw_lines(tmp_path_factory, cal, layout):
    path = tmp_path_factory.mktemp("cov") / "y.log"
    sc = Scenario(fault="yaw-rate-bias", onset_s=ONSET_S, duration_s=6.0)
    write_log(measurements(sc, cal.T_s_s), layout, cal.T_s_s, path)
    return path.read_text().splitlines(keepends=True)


def t_of(line):
    return float(line[1 : line.index(")")])


def supervised(cal, layout, lines, tmp_path):
    """Replay the lines; the supervisor's logic on every status frame, at its step time."""
    log = tmp_path / "in.log"
    log.write_text("".join(sorted(lines, key=t_of)))
    eng, _, trace = replay(log, cal, layout, keep=True)
    logic = SupervisorLogic(silence_s=layout.timeout_s("DIAG_FaultStatus"), start_s=0.0)
    for t, dg, st in zip(trace.t_s.tolist(), trace.diagnosis.tolist(), trace.status.tolist(), strict=True):
        logic.on_status(t, dg, st)
    return eng, logic


def left_normal(logic):
    return next((c for c in logic.changes if c.old is Mode.NORMAL), None)


def test_clean_log_is_diagnosed_and_never_degraded(cal, layout, yaw_lines, tmp_path):
    eng, logic = supervised(cal, layout, yaw_lines, tmp_path)
    assert eng.state.diagnosis.name == "YAW_RATE_SENSOR"
    assert [c.new for c in logic.changes] == [Mode.REDUNDANT_YAW_RATE_SENSOR]


def test_a_300ms_yaw_gap_before_the_fault_leaves_normal_within_the_budget(
    cal, layout, yaw_lines, ids, tmp_path
):
    """The 0C0# frames of 2.0 <= t < 2.3 s dropped: the monitor re-initialises through the
    gap and its warm-up covers the 3 s onset, so the fast residuals never see the step (as
    the report found), but the supervisor leaves NORMAL 100 ms into the blindness, before
    the fault. The slow channel then finds the bias's offset after the warm-up and names
    the yaw-rate sensor, flagged slow."""
    yaw = f"{ids.yaw:03X}#"
    lines = [ln for ln in yaw_lines if not (yaw in ln and 2.0 <= t_of(ln) < 2.3)]
    eng, logic = supervised(cal, layout, lines, tmp_path)
    change = left_normal(logic)
    assert change is not None and change.new is Mode.MONITOR_DEGRADED
    assert 2.0 < change.t_s <= 2.0 + BLIND_BUDGET_S + 0.030  # the 20 ms late-frame wait, a step
    assert (eng.state.diagnosis.name, eng.state.slow) == ("YAW_RATE_SENSOR", True)
    named = logic.changes[-1]
    assert (named.old, named.new) == (Mode.MONITOR_DEGRADED, Mode.REDUNDANT_YAW_RATE_SENSOR)
    assert named.t_s > ONSET_S + 0.5  # after the warm-up: the offset's, not the step's


def test_one_bad_yaw_frame_every_900ms_leaves_normal_or_diagnoses(cal, layout, yaw_lines, ids, tmp_path):
    """A bad-CRC ESC_Yaw frame 1 ms after the genuine one every 0.9 s from 1.2 s: before, the
    monitor sat in INIT in 954 of 1053 steps while the supervisor said NORMAL."""
    bad = f"{ids.yaw:03X}#FF00000000000000\n"
    stamps = [1.2 + 0.9 * k for k in range(6)]
    genuine = [
        next(t_of(ln) for ln in yaw_lines if f"{ids.yaw:03X}#" in ln and t_of(ln) >= s) for s in stamps
    ]
    lines = yaw_lines + [f"({t + 0.001:.6f}) vcan0 {bad}" for t in genuine]
    _, logic = supervised(cal, layout, lines, tmp_path)
    change = left_normal(logic)
    assert change is not None
    if change.new is Mode.MONITOR_DEGRADED:
        assert change.t_s <= genuine[0] + BLIND_BUDGET_S + 0.030
    else:
        assert change.new is Mode.REDUNDANT_YAW_RATE_SENSOR


def test_a_2khz_flood_of_bad_actuator_frames_leaves_normal_within_the_budget(
    cal, layout, yaw_lines, ids, tmp_path
):
    """SBW_Actuator with a bad CRC at 2 kHz for a second from 1.5 s: the steps alternated
    INPUT_INVALID/INIT, so the 500 ms INPUT_INVALID rule never fired. Coverage counts the
    steps not diagnosed, whichever the state: NORMAL is left once they add up to 100 ms."""
    _, good = Transmitter(layout).encode("SBW_Actuator", {"SteerAngle": 0.0, "MotorCurrent": 0.0})
    rogue = bytes([good[0] ^ 0x5A]) + good[1:]
    flood = [
        f"({1.5 + 0.0005 * k + 0.0002:.6f}) vcan0 {ids.actuator:03X}#{rogue.hex().upper()}\n"
        for k in range(2000)
    ]
    eng, logic = supervised(cal, layout, yaw_lines + flood, tmp_path)
    change = left_normal(logic)
    assert change is not None and change.new is Mode.MONITOR_DEGRADED
    assert 1.5 + BLIND_BUDGET_S <= change.t_s < 1.5 + 3 * BLIND_BUDGET_S  # a third of the steps blind or more
    assert eng.rx.counts["SBW_Actuator.WRONG_CRC"] == 2000


def test_live_a_bad_yaw_frame_every_900ms_the_supervisor_does_not_stay_normal_and_blind(cal, layout, ids):
    """The same low-rate bad frames live: emulator, monitor loop and supervisor loop on one
    python-can virtual bus, a rogue sender putting a bad-CRC ESC_Yaw frame after the genuine
    one every 0.9 s. The supervisor ends diagnosed (REDUNDANT_YAW_RATE_SENSOR) or degraded,
    never NORMAL with a blind monitor."""
    import threading
    import uuid

    import can

    from sbw_can.diag.daemon import run_monitor
    from sbw_can.diag.engine import MonitorEngine
    from sbw_can.diag.supervisor import Supervisor
    from sbw_can.sim.emulator import frames_from, send_live

    # The drive is simulated first: on a cold numba cache its compilation takes longer than
    # the supervisor's start-up window, which would run from the Supervisor's construction.
    sc = Scenario(fault="yaw-rate-bias", onset_s=ONSET_S, duration_s=5.0)
    frames = list(frames_from(measurements(sc, cal.T_s_s), layout, cal.T_s_s))
    channel = f"cov-{uuid.uuid4().hex[:6]}"
    emu, mon, sup_bus, rogue = (can.Bus(interface="virtual", channel=channel) for _ in range(4))
    engine, supervisor, stop = MonitorEngine(cal, layout), Supervisor(layout), threading.Event()
    # Three Python threads share one GIL here: a 50 ms scheduling pause of this host would be a
    # silent monitor (SAFE_STOP, tested elsewhere), not the blind steps this test is about.
    supervisor.logic.silence_s = 0.5
    threads = [
        threading.Thread(target=run_monitor, args=(mon, engine, stop)),
        threading.Thread(target=supervisor.run, args=(sup_bus, stop)),
    ]
    for th in threads:
        th.start()
    # The rogue starts 0.2 s after the monitor is first ACTIVE (at 1.2 s offline), not at a
    # fixed 1.2 s: a monitor thread started late would get its first bad frame inside the
    # warm-up, stay in INIT and never arm the supervisor (a start-up, not this test's case).
    plan = {"due": None, "left": 4}

    def rogue_yaw(frame, sent_at):
        if frame.arbitration_id != ids.yaw or plan["left"] == 0:
            return
        if plan["due"] is None:
            if any(tr.what == "status" and tr.new == "ACTIVE" for tr in engine.transitions):
                plan["due"] = frame.t_s + 0.2
        elif frame.t_s >= plan["due"]:
            plan["due"] += 0.9
            plan["left"] -= 1
            rogue.send(can.Message(arbitration_id=ids.yaw, data=b"\xff" + bytes(7), is_extended_id=False))

    try:
        send_live(emu, frames, on_sent=rogue_yaw)
        time.sleep(0.03)
    finally:
        stop.set()
        for th in threads:
            th.join()
        for b in (emu, mon, sup_bus, rogue):
            b.shutdown()
    assert engine.rx.counts["ESC_Yaw.WRONG_CRC"] == 4, (plan, engine.transitions[:4])
    assert supervisor.logic.mode in (Mode.MONITOR_DEGRADED, Mode.REDUNDANT_YAW_RATE_SENSOR), (
        supervisor.logic.changes,
        supervisor.logic.armed,
        supervisor.logic.last_ok_s,
        engine.transitions[:6],
    )

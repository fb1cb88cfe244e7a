"""Supervisor state machine and its cycle on a virtual bus."""

import itertools
import logging
import threading
import time
import uuid

import can
import pytest

import firmware_model as fm
from sbw_can.bus.codec import Transmitter
from sbw_can.bus.frames import BusFrames, Frames
from sbw_can.diag.episodes import Episodes
from sbw_can.diag.supervisor import Mode, Supervisor, SupervisorLogic

D, S = fm.Diagnosis, fm.Status


def logic():
    return SupervisorLogic(silence_s=0.050, start_s=0.0)


def feed(lg, t0, t1, diag=D.NONE, state=S.ACTIVE, dt=0.005):
    """Status frames every dt from t0 while before t1; returns the time for the next one."""
    n = 0
    while t0 + n * dt < t1:
        lg.on_status(t0 + n * dt, int(diag), int(state))
        n += 1
    return t0 + n * dt


@pytest.mark.parametrize(
    ("diag", "mode"),
    [
        (D.STEER_ANGLE_SENSOR, Mode.REDUNDANT_STEER_ANGLE_SENSOR),
        (D.YAW_RATE_SENSOR, Mode.REDUNDANT_YAW_RATE_SENSOR),
        (D.MOTOR_OR_CURRENT_SENSOR, Mode.BACKUP_MOTOR_CHANNEL),
        (D.FAULT_UNISOLATED, Mode.SAFE_STOP),  # a fault nobody can place: no channel to switch
    ],
)
def test_diagnosis_selects_its_redundancy(diag, mode, caplog):
    lg = logic()
    t = feed(lg, 0.1, 1.0)
    assert lg.mode is Mode.NORMAL
    with caplog.at_level(logging.INFO, logger="sbw_can.diag.supervisor"):
        feed(lg, t, t + 0.5, diag)  # the latched diagnosis repeats every step: one transition
    assert lg.mode is mode and len(lg.changes) == 1 and lg.changes[0].t_s == pytest.approx(t)
    # its log line's priority (journald's, sbw_can.cli.journal): a stop is an error, a fallback a warning
    (record,) = [r for r in caplog.records if "->" in r.getMessage()]
    assert record.levelno == (logging.ERROR if mode is Mode.SAFE_STOP else logging.WARNING)


def test_second_different_fault_while_degraded_is_safe_stop():
    lg = logic()
    t = feed(lg, 0.1, 0.5, D.YAW_RATE_SENSOR)
    feed(lg, t, t + 0.1, D.STEER_ANGLE_SENSOR)
    assert lg.mode is Mode.SAFE_STOP and "second fault" in lg.changes[-1].cause
    feed(lg, t + 0.1, t + 0.2, D.NONE)
    assert lg.mode is Mode.SAFE_STOP  # final


def test_silent_monitor_is_safe_stop_after_50ms():
    lg = logic()
    last = feed(lg, 0.1, 0.5) - 0.005
    lg.tick(last + 0.049)
    assert lg.mode is Mode.NORMAL
    lg.tick(last + 0.051)
    assert lg.mode is Mode.SAFE_STOP and "silent" in lg.changes[-1].cause


def test_not_diagnosing_beyond_the_budget_degrades_and_stays_degraded():
    """100 ms of INPUT_INVALID (or INIT) within 1 s is the coverage budget: beyond it,
    NORMAL -> MONITOR_DEGRADED, held after the monitor recovers (a fault that began while
    it was blind would stay unseen), until a reset."""
    lg = logic()
    t = feed(lg, 0.1, 0.5)
    t = feed(lg, t, t + 0.100, state=S.INPUT_INVALID)  # 20 frames of 5 ms: at the budget
    assert lg.mode is Mode.NORMAL
    t = feed(lg, t, t + 0.010, state=S.INIT)
    assert lg.mode is Mode.MONITOR_DEGRADED and "not diagnosing 105 ms" in lg.changes[-1].cause
    t = feed(lg, t, t + 3.0)
    assert lg.mode is Mode.MONITOR_DEGRADED
    lg.reset(t)
    assert lg.mode is Mode.NORMAL


def test_a_diagnosis_while_degraded_takes_its_mode_and_blindness_then_is_safe_stop():
    lg = logic()
    t = feed(lg, 0.1, 0.5)
    t = feed(lg, t, t + 0.2, state=S.INIT)
    assert lg.mode is Mode.MONITOR_DEGRADED
    t = feed(lg, t, t + 0.1, D.YAW_RATE_SENSOR)
    assert lg.mode is Mode.REDUNDANT_YAW_RATE_SENSOR
    feed(lg, t + 1.0, t + 1.2, D.YAW_RATE_SENSOR, state=S.INPUT_INVALID)
    assert lg.mode is Mode.SAFE_STOP and "while in REDUNDANT_YAW_RATE_SENSOR" in lg.changes[-1].cause


def test_persistent_invalid_inputs_are_safe_stop_after_500ms():
    lg = logic()
    t = feed(lg, 0.1, 0.5)
    t = feed(lg, t, t + 0.3, state=S.INPUT_INVALID)
    t = feed(lg, t, t + 0.1, state=S.INIT)  # a recovery resets the clock
    assert lg.mode is Mode.MONITOR_DEGRADED
    feed(lg, t, t + 0.55, state=S.INPUT_INVALID)
    assert lg.mode is Mode.SAFE_STOP and "invalid" in lg.changes[-1].cause


def test_suspended_counts_as_blind_only_while_moving():
    lg = logic()
    t = feed(lg, 0.1, 0.5)
    for k in range(400):  # 2 s below 3 m/s: the monitor suspends by design
        lg.on_status(t + 0.005 * k, int(D.NONE), int(S.SUSPENDED), moving=False)
    assert lg.mode is Mode.NORMAL
    feed(lg, t + 2.0, t + 2.2, state=S.SUSPENDED)  # moving (over 40 m/s): not diagnosed
    assert lg.mode is Mode.MONITOR_DEGRADED


def test_start_up_window_for_monitor_and_vehicle():
    """Before the monitor's first ACTIVE step nothing is counted (it loads, the ECUs start,
    the core warms up), for at most the start-up window (10 s)."""
    lg = logic()
    lg.tick(9.9)
    assert lg.mode is Mode.NORMAL
    feed(lg, 1.0, 9.99, state=S.INIT)  # announcing INIT, no inputs yet
    assert lg.mode is Mode.NORMAL
    lg.tick(10.01)
    assert lg.mode is Mode.SAFE_STOP and "not ACTIVE within 10 s" in lg.changes[-1].cause
    silent = logic()
    silent.tick(10.01)
    assert silent.mode is Mode.SAFE_STOP and "no valid DIAG_FaultStatus within" in silent.changes[-1].cause


def test_reset_leaves_safe_stop_with_a_new_start_up_window():
    lg = logic()
    t = feed(lg, 0.1, 0.5)
    lg.tick(t + 0.1)
    assert lg.mode is Mode.SAFE_STOP
    lg.reset(t + 1.0)
    assert lg.mode is Mode.NORMAL and "reset from SAFE_STOP" in lg.changes[-1].cause
    feed(lg, t + 1.0, t + 2.0, state=S.INIT)  # the restarted monitor warms up
    assert lg.mode is Mode.NORMAL
    feed(lg, t + 2.0, t + 2.5)
    lg.tick(t + 2.6)
    assert lg.mode is Mode.SAFE_STOP  # silence is judged again once it was ACTIVE


def test_undefined_values_are_safe_stop():
    lg = logic()
    lg.on_status(0.1, 9, 1)
    assert lg.mode is Mode.SAFE_STOP


def test_frames_failing_e2e_count_as_silence(layout):
    sup = Supervisor(layout, start_s=0.0)
    tx = Transmitter(layout)
    arb, good = tx.encode(
        "DIAG_FaultStatus",
        {"Residual1": 0, "Residual2": 0, "Diagnosis": 0, "MonitorState": 1, "SlowFault": 0},
    )
    sup.on_message(can.Message(timestamp=0.1, arbitration_id=arb, data=good, is_extended_id=False))
    t = 0.1
    for _ in range(20):
        t += 0.005
        _, data = tx.encode(
            "DIAG_FaultStatus",
            {"Residual1": 0, "Residual2": 0, "Diagnosis": 2, "MonitorState": 1, "SlowFault": 0},
        )
        bad = bytearray(data)
        bad[0] ^= 0xFF  # a wrong CRC: its YAW_RATE_SENSOR must not be believed
        sup.on_message(can.Message(timestamp=t, arbitration_id=arb, data=bytes(bad), is_extended_id=False))
    assert sup.rx.counts["WRONG_CRC"] == 20
    assert sup.logic.mode is Mode.SAFE_STOP and "silent or failing E2E" in sup.logic.changes[0].cause


def test_sup_state_every_10ms_on_a_virtual_bus(contract, layout, ids):
    channel = f"sup-{uuid.uuid4().hex[:6]}"
    sup_bus = can.Bus(interface="virtual", channel=channel)
    listener = can.Bus(interface="virtual", channel=channel)
    stop = threading.Event()
    sup = Supervisor(layout)
    th = threading.Thread(target=sup.run, args=(sup_bus, stop))
    th.start()
    stamps = []
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:
        msg = listener.recv(timeout=0.05)
        if msg is not None and msg.arbitration_id == ids.sup:
            stamps.append(msg.timestamp)
    stop.set()
    th.join()
    sup_bus.shutdown()
    listener.shutdown()
    periods = [b - a for a, b in itertools.pairwise(stamps)]
    assert len(stamps) >= 90
    assert sum(periods) / len(periods) == pytest.approx(0.010, rel=0.02)
    # no monitor on this bus, and within the start-up window: NORMAL, as the frames say
    mode = contract.message("SUP_State").decode(sup.state_frame().data)["Mode"]
    assert str(mode) == "NORMAL" and sup.logic.armed is False


@pytest.mark.parametrize("step_s", [-100.0, 100.0])
def test_a_stepped_frame_clock_is_no_silence(layout, step_s):
    """Frames stamped by a realtime clock that steps by 100 s: the supervisor judges on its
    own clock (the arrival times), so a healthy monitor stays NORMAL (before: a +100 s step
    read as 100 s of silence and went SAFE_STOP at once)."""
    sup = Supervisor(layout, start_s=0.0)
    tx = Transmitter(layout)
    for k in range(600):  # 3 s of status frames, the clock stepping at 1.5 s
        stamp = 1_700_000_000.0 + 0.005 * k + (step_s if k >= 300 else 0.0)
        _, data = tx.encode(
            "DIAG_FaultStatus",
            {"Residual1": 0, "Residual2": 0, "Diagnosis": 0, "MonitorState": 1, "SlowFault": 0},
        )
        arb = layout.frame_id("DIAG_FaultStatus")
        sup.on_message(
            can.Message(timestamp=stamp, arbitration_id=arb, data=data, is_extended_id=False), 0.005 * k
        )
        sup.logic.tick(0.005 * k + 0.001)
    assert sup.logic.armed and sup.rx.counts["OK"] == 600
    assert sup.logic.mode is Mode.NORMAL and sup.logic.changes == []


def test_queued_frames_count_at_their_arrival_not_at_the_cycle_that_takes_them(layout):
    """The supervisor wakes once a cycle and takes what is queued: a status frame that
    waited 60 ms in the queue counts from when it came (its receive stamp on the
    monotonic clock), and a frame stamped by a wall clock that stepped lands inside the
    cycle, never before the last one or after now."""
    channel = f"sup-{uuid.uuid4().hex[:6]}"
    rx_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    monitor = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    sup, tx = Supervisor(layout), Transmitter(layout)
    io, fr, episodes = BusFrames(rx_bus), Frames.empty(8), Episodes(logging.getLogger("test"), "receive")
    ok = {"Residual1": 0, "Residual2": 0, "Diagnosis": 0, "MonitorState": 1, "SlowFault": 0}

    def send(stamp: float) -> None:
        arb, data = tx.encode("DIAG_FaultStatus", ok)
        monitor.send(can.Message(timestamp=stamp, arbitration_id=arb, data=data, is_extended_id=False))

    try:
        since = time.monotonic()
        sent_mono = time.monotonic()
        send(time.time())
        time.sleep(0.060)
        now = sup.take_queued(io, fr, since, episodes)
        assert sup.rx.counts["OK"] == 1
        assert sup.logic.last_ok_s == pytest.approx(sent_mono, abs=0.015)
        assert now - sup.logic.last_ok_s > 0.045
        for step_s in (100.0, -100.0):  # stamps of a wall clock stepped away and back
            since = now
            send(time.time() + step_s)
            time.sleep(0.010)
            now = sup.take_queued(io, fr, since, episodes)
            assert since <= sup.logic.last_ok_s <= now
    finally:
        rx_bus.shutdown()
        monitor.shutdown()

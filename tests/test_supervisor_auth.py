"""The supervisor with an authenticated monitor link: the attacks of issue 15 replayed on
its state machine (a spoof with the next counter, a rogue with its own counter at 100 Hz,
NONE frames masking a fault, recorded frames sent again, a brute force), each against a
genuine monitor stream sealed with the link's key."""

from __future__ import annotations

import os

import can
import pytest

import firmware_model as fm
from sbw_can.bus import keys, secoc
from sbw_can.bus.codec import Transmitter
from sbw_can.diag.supervisor import AUTH_FAIL_LIMIT, Mode, Supervisor

D, S = fm.Diagnosis, fm.Status
STATUS = {"Diagnosis": 0, "MonitorState": 1, "SlowFault": 0}


class Monitor:
    """The genuine sender: E2E by its Transmitter, then sealed."""

    def __init__(self, layout, key) -> None:
        self.tx = Transmitter(layout)
        self.sealer = secoc.sealer_for(layout, "diag", key, None)

    def frame(self, t: float, diagnosis: D = D.NONE) -> can.Message:
        arb, data = self.tx.encode("DIAG_FaultStatus", STATUS | {"Diagnosis": int(diagnosis)})
        return _msg(t, arb, self.sealer.seal_bytes(data))

    def sync(self, t: float) -> can.Message:
        return _msg(t, *self.sealer.sync_frame())


def _msg(t: float, arb: int, data: bytes) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=arb, data=data, is_extended_id=False)


@pytest.fixture
def link(layout):
    key = keys.Key("diag", os.urandom(16), "test")
    sup = Supervisor(layout, start_s=0.0, verifier=secoc.verifier_for(layout, "diag", key, None))
    return sup, Monitor(layout, key)


def _run(sup, mon, t0: float, t1: float, diagnosis: D = D.NONE, rogue=None) -> float:
    """Genuine frames every 5 ms from t0 to t1; `rogue(t)` -> a frame sent just after each."""
    t = t0
    while t < t1:
        sup.on_message(mon.frame(t, diagnosis))
        if rogue is not None and (m := rogue(t)) is not None:
            m.timestamp = t + 0.0001
            sup.on_message(m)
        t += 0.005
    return t


def test_genuine_stream_is_taken(link) -> None:
    sup, mon = link
    sup.on_message(mon.sync(0.0))
    t = _run(sup, mon, 0.001, 2.0)
    assert sup.logic.mode is Mode.NORMAL and sup.logic.armed and sup.rx.counts["OK"] > 390
    _run(sup, mon, t, t + 0.1, D.YAW_RATE_SENSOR)
    assert sup.logic.mode is Mode.REDUNDANT_YAW_RATE_SENSOR


def test_unsynchronised_frames_are_not_taken(link) -> None:
    sup, mon = link
    _run(sup, mon, 0.0, 0.5, D.YAW_RATE_SENSOR)
    assert sup.logic.mode is Mode.NORMAL and sup.logic.last_ok_s is None


def _forged(layout, diagnosis: D, counter: int) -> can.Message:
    """What any node can send: valid E2E CRC, the counter it wants, no key."""
    tx = Transmitter(layout)
    tx._counter["DIAG_FaultStatus"] = counter
    arb, data = tx.encode("DIAG_FaultStatus", STATUS | {"Diagnosis": int(diagnosis)})
    return _msg(0.0, arb, data)


def test_spoof_with_the_next_counter_moves_nothing(layout, link) -> None:
    """Issue 15: one spoofed frame with the next counter moved NORMAL -> REDUNDANT_YAW_RATE
    and made the genuine frame REPEATED. Now it fails authentication, the genuine frame
    after it is OK, the mode stays."""
    sup, mon = link
    sup.on_message(mon.sync(0.0))
    t = _run(sup, mon, 0.001, 1.5)
    next_counter = mon.tx._counter["DIAG_FaultStatus"]
    spoof = _forged(layout, D.YAW_RATE_SENSOR, next_counter)
    spoof.timestamp = t
    sup.on_message(spoof)
    repeated = sup.rx.counts["REPEATED"]
    _run(sup, mon, t + 0.001, t + 0.5)
    assert sup.logic.mode is Mode.NORMAL and sup.rx.counts["REPEATED"] == repeated == 0
    assert sup.logic.auth_failures == 1 and sup.verifier.counts[secoc.Verdict.AUTH_FAILED] == 1


def test_rogue_at_100_hz_and_masking_frames_move_nothing(layout, link) -> None:
    """A rogue with its own counter 0, 1, 2 ... at 100 Hz (issue 15: it took over in 41 ms),
    then NONE frames after each genuine one while the monitor names a fault (issue 15:
    masked it for 1.9 s): neither moves the supervisor; the genuine diagnosis is taken at
    once."""
    sup, mon = link
    sup.on_message(mon.sync(0.0))
    t = _run(sup, mon, 0.001, 1.5)
    counter = iter(range(10**6))

    def rogue(t: float):
        k = next(counter)
        return _forged(layout, D.YAW_RATE_SENSOR, k % 15) if k % 2 == 0 else None

    t = _run(sup, mon, t, t + 2.0, rogue=rogue)
    assert sup.logic.mode is Mode.NORMAL and 190 <= sup.logic.auth_failures <= 210
    t_fault = t
    _run(sup, mon, t, t + 0.2, D.STEER_ANGLE_SENSOR, rogue=lambda t: _forged(layout, D.NONE, 0))
    assert sup.logic.mode is Mode.REDUNDANT_STEER_ANGLE_SENSOR
    assert sup.logic.changes[-1].t_s == pytest.approx(t_fault, abs=1e-9)


def test_recorded_frames_sent_again_are_replays(link) -> None:
    """A recording of the monitor's frames naming a fault, sent again later: every frame
    REPLAYED, the mode stays."""
    sup, mon = link
    sup.on_message(mon.sync(0.0))
    recorded = [mon.frame(0.001 + 0.005 * k, D.YAW_RATE_SENSOR) for k in range(8)]
    t = _run(sup, mon, 0.1, 1.5)
    for k, m in enumerate(recorded):
        m.timestamp = t + 0.0001 * k
        sup.on_message(m)
    assert sup.verifier.counts[secoc.Verdict.REPLAYED] == 8
    _run(sup, mon, t + 0.001, t + 0.3)
    assert sup.logic.mode is Mode.NORMAL


def test_a_flood_of_failures_is_a_silent_monitor(layout, link) -> None:
    """A brute force of the MAC beside the genuine frames: at the monitor's own rate for
    12 s (2,000 failures in any 10 s) it stays below AUTH_FAIL_LIMIT; a burst past the
    limit -> SAFE_STOP, as a silent monitor."""
    sup, mon = link
    sup.on_message(mon.sync(0.0))
    t = _run(sup, mon, 0.001, 1.5)
    t = _run(sup, mon, t, t + 12.0, rogue=lambda t: _forged(layout, D.YAW_RATE_SENSOR, 3))
    assert sup.logic.mode is Mode.NORMAL and 2399 <= sup.logic.auth_failures <= 2401

    def burst(n: int) -> None:
        for k in range(n):
            m = _forged(layout, D.YAW_RATE_SENSOR, k % 15)
            m.timestamp = t
            sup.on_message(m)

    burst(AUTH_FAIL_LIMIT - 2000 - 100)  # the last 10 s's 2,000, and these: below
    assert sup.logic.mode is Mode.NORMAL
    burst(105)
    assert sup.logic.mode is Mode.SAFE_STOP
    assert "failed authentication within 10 s" in sup.logic.changes[-1].cause


def test_the_supervisor_s_metrics_are_its_counts(layout, link) -> None:
    """The mode, its changes, the frames by status and the link's verdicts, at a scrape,
    as the supervisor counted them (prometheus-client's own exposition and parser)."""
    from prometheus_client import generate_latest
    from prometheus_client.parser import text_string_to_metric_families

    from sbw_can.diag.metrics import SupervisorMetrics

    sup, mon = link
    metrics = SupervisorMetrics(sup)
    sup.on_message(mon.sync(0.0))
    sent: list[float] = []  # the rogue's frames, one after each genuine one for a second
    t = _run(sup, mon, 0.001, 1.0, rogue=lambda t: sent.append(t) or _forged(layout, D.YAW_RATE_SENSOR, 1))
    _run(sup, mon, t, t + 0.1, D.YAW_RATE_SENSOR)
    got = {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for fam in text_string_to_metric_families(generate_latest(metrics.registry).decode())
        for s in fam.samples
    }
    assert got[("sbw_can_supervisor_mode", (("mode", "REDUNDANT_YAW_RATE_SENSOR"),))] == 1.0
    assert got[("sbw_can_supervisor_mode", (("mode", "NORMAL"),))] == 0.0
    assert got[("sbw_can_supervisor_mode_changes_total", (("mode", "REDUNDANT_YAW_RATE_SENSOR"),))] == 1
    genuine, rogue = mon.sealer.sealed, len(sent)
    assert got[("sbw_can_auth_verdicts_total", (("verdict", "OK"),))] == sup.rx.counts["OK"] == genuine
    assert got[("sbw_can_auth_verdicts_total", (("verdict", "AUTH_FAILED"),))] == rogue
    assert got[("sbw_can_auth_verdicts_total", (("verdict", "SYNCED"),))] == 1
    assert got[("sbw_can_auth_failures_total", ())] == sup.logic.auth_failures == rogue
    assert got[("sbw_can_supervisor_frames_received_total", (("status", "OK"),))] == genuine

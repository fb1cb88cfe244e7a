"""Authenticated vehicle inputs (a profile's [auth], sbw_can.bus.secured_inputs): the
monitor reads a secured message's values only when its MAC and freshness hold.

The vehicle is tests/data/secured.toml: today's contract with ESC_Yaw and ESC_Speed
secured. A spoofed yaw rate (a bias written into the recorded frames by a node without
the key: valid CRC and counter, the recorded MAC) is diagnosed as a yaw-rate sensor fault
on the unsecured contract, and refused (AUTH_FAILED, no diagnosis) on the secured one;
the same fault written with the key is diagnosed; recorded frames sent again are REPLAYED.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest
from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

import firmware_model as fm
from sbw_can.bus.inject import inject
from sbw_can.bus.keys import Key
from sbw_can.bus.profile import ProfileError, load_profile
from sbw_can.bus.secured_inputs import InputGuard, InputSealer
from sbw_can.cli.keygen import input_guard
from sbw_can.cli.vehicle import spec_of
from sbw_can.diag.daemon import run_monitor
from sbw_can.diag.engine import MonitorEngine
from sbw_can.diag.replay import replay
from sbw_can.sim.emulator import frames_from, send_live, write_log
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements

DATA = Path(__file__).parent / "data"
SECURED = DATA / "secured.toml"
SECRET = bytes(range(16))
YAW, YAW_SYNC = 0x0C0, 0x0C1


@pytest.fixture(scope="module")
def prof():
    return load_profile(SECURED)


@pytest.fixture(scope="module")
def key():
    return Key("vehicle", SECRET, "test")


def _log(tmp: Path, prof, key, seed: int, speed: float, maneuver: str, name: str) -> Path:
    sc = Scenario(duration_s=8.0, seed=seed, speed_m_s=speed, maneuver=maneuver)
    path = tmp / f"{name}.log"
    sealer = InputSealer(prof.auth, key)
    write_log(measurements(sc, 0.005), prof.layout(), 0.005, path, profile=prof, sealer=sealer)
    return path


def _replay(path: Path, cal, prof, key=None):
    guard = InputGuard(prof.auth, key, None) if key is not None else None
    engine, _, _ = replay(path, cal, prof.layout(), spec=spec_of(prof), guard=guard)
    return engine, guard


def _inject(src: Path, dst: Path, prof, key=None, onset: float = 4.0, magnitude: float = 5.0) -> None:
    with open(src, "rb") as i, open(dst, "wb") as o:
        inject(i, o, prof, "yaw-rate-bias", magnitude, onset, key)


def test_the_secured_profile_and_its_layouts(prof):
    by = {s.message: s for s in prof.auth.inputs}
    assert prof.auth.key == "vehicle" and set(by) == {"ESC_Yaw", "ESC_Speed"}
    lay = by["ESC_Yaw"].layout  # CRC byte 0 outside, counter and yaw rate inside the MAC
    assert (lay.body, lay.fv_byte, lay.mac, lay.msg_len) == (slice(1, 4), 4, slice(5, 8), 10)
    assert prof.summary()["auth"] == {"key": "vehicle", "messages": {"ESC_Yaw": "ESC_YawSync",
                                                                   "ESC_Speed": "ESC_SpeedSync"}}  # fmt: skip


@pytest.mark.parametrize(
    ("auth", "says"),
    [
        ('key = "vehicle"\nmessages = { SBW_Actuator = "ESC_YawSync" }', "needs the signals Freshness"),
        ('key = "Vehicle Key"\nmessages = { ESC_Yaw = "ESC_YawSync" }', "the key's name"),
        ('key = "diag"\nmessages = { ESC_Yaw = "ESC_YawSync" }', "a status link's key"),
        ('key = "vehicle"\nmessages = { ESC_Yaw = "NO_SUCH" }', "sync message 'NO_SUCH' is not in the DBC"),
        ('key = "vehicle"\nmessages = { ESC_Yaw = "ESC_Speed" }', "needs 8 bytes, FreshnessValue"),
        ('key = "vehicle"\nmessages = { ESC_YawSync = "ESC_YawSync" }', "not a message the profile reads"),
        ('key = "vehicle"\nmac = 32\nmessages = { ESC_Yaw = "ESC_YawSync" }', "key = NAME and messages"),
    ],
)
def test_a_bad_auth_table_names_its_problem(tmp_path, auth, says):
    text = SECURED.read_text().replace('dbc = "secured.dbc"', f'dbc = "{DATA / "secured.dbc"}"')
    head, _, tail = text.partition("[auth]")
    bad = tmp_path / "bad.toml"
    bad.write_text(head + "[auth]\n" + auth + "\n\n[output]" + tail.partition("[output]")[2])
    with pytest.raises(ProfileError, match=says.replace("(", r"\(")):
        load_profile(bad)


def test_a_sealed_input_frame_is_cmac_over_id_body_and_freshness(prof, key):
    """The emulator's frames against `cryptography`'s own CMAC: frame k's freshness is
    2k + 2, its MAC the first 3 bytes of AES-CMAC(ID | bytes 1..3 | FV, 5 bytes)."""
    frames = list(frames_from(measurements(Scenario(duration_s=2.0, seed=1), 0.005), prof.layout(), 0.005,
                              profile=prof, sealer=InputSealer(prof.auth, key)))  # fmt: skip
    yaw = [f.data for f in frames if f.arbitration_id == YAW]
    syncs = [f for f in frames if f.arbitration_id == YAW_SYNC]
    assert len(yaw) == 200 and [f.t_s for f in syncs] == [0.0, 1.0]
    for k in (0, 1, 99, 100, 199):
        fv = 2 * k + 2
        c = CMAC(algorithms.AES(SECRET))
        c.update(YAW.to_bytes(2, "big") + yaw[k][1:4] + fv.to_bytes(5, "big"))
        assert yaw[k][4] == fv & 0xFF and yaw[k][5:8] == c.finalize()[:3]
    # the sync before frame 100 (t = 1 s) carries FV 201, little-endian, and its MAC
    c = CMAC(algorithms.AES(SECRET))
    c.update(YAW_SYNC.to_bytes(2, "big") + (201).to_bytes(5, "big"))
    assert syncs[1].data == (201).to_bytes(5, "little") + c.finalize()[:3]


CAMPAIGN = [(21, 15.0, "slalom"), (22, 25.0, "lane-change"), (23, 10.0, "constant-radius")]


@pytest.mark.parametrize(("seed", "speed", "maneuver"), CAMPAIGN)
def test_a_spoofed_yaw_rate_is_refused_and_never_diagnosed(tmp_path, cal, prof, key, seed, speed, maneuver):
    clean = _log(tmp_path, prof, key, seed, speed, maneuver, "clean")
    engine, guard = _replay(clean, cal, prof, key)
    assert engine.first_diagnosis is None
    assert guard.counts()["ESC_Yaw"] == {"SYNCED": 8, "OK": 800} and guard.flagged == 0
    # a node without the key: +5 deg/s from 4 s, CRC and counter right, the recorded MAC
    forged = tmp_path / "forged.log"
    _inject(clean, forged, prof)
    engine, guard = _replay(forged, cal, prof, key)
    assert engine.first_diagnosis is None, engine.transitions
    assert guard.counts()["ESC_Yaw"] == {"SYNCED": 8, "OK": 400, "AUTH_FAILED": 400}
    assert engine.rx.counts["AUTH_FAILED"] == 400 and engine.stats.invalid_steps["ESC_Yaw.AUTH_FAILED"] > 0
    became = [(tr.new, tr.cause) for tr in engine.transitions if tr.what == "status"]
    assert ("INPUT_INVALID", "ESC_Yaw AUTH_FAILED") in became
    # the same frames read unverified (no [auth]): the spoof is taken for a sensor fault
    plain, _ = _replay(forged, cal, load_profile(), None)
    assert plain.first_diagnosis is not None
    assert plain.first_diagnosis.diagnosis is fm.Diagnosis.YAW_RATE_SENSOR
    # with the key the fault is the vehicle's, written by its tester: diagnosed
    keyed = tmp_path / "keyed.log"
    _inject(clean, keyed, prof, key)
    engine, guard = _replay(keyed, cal, prof, key)
    assert guard.flagged == 0 and engine.first_diagnosis.diagnosis is fm.Diagnosis.YAW_RATE_SENSOR
    assert 4.0 < engine.first_diagnosis.t_s < 4.15


def test_recorded_frames_sent_again_are_replayed_not_read(tmp_path, cal, prof, key):
    """Two seconds of ESC_Yaw frames recorded at 1..3 s sent again at 5..7 s, in place of
    the genuine ones (valid CRC, MAC and counter each, as recorded): REPLAYED."""
    clean = _log(tmp_path, prof, key, 31, 20.0, "slalom", "clean")
    lines = clean.read_bytes().splitlines(keepends=True)
    yaw = [ln for ln in lines if b" 0C0#" in ln]
    t_of = [float(ln[1 : ln.index(b")")]) for ln in yaw]
    old = [ln for ln, t in zip(yaw, t_of, strict=True) if 1.0 <= t < 3.0]
    out, k = [], 0
    for ln in lines:
        t = float(ln[1 : ln.index(b")")])
        if b" 0C0#" in ln and 5.0 <= t < 7.0:
            ln = ln[: ln.index(b")") + 1] + old[k][old[k].index(b")") + 1 :]
            k += 1
        out.append(ln)
    again = tmp_path / "again.log"
    again.write_bytes(b"".join(out))
    engine, guard = _replay(again, cal, prof, key)
    counts = guard.counts()["ESC_Yaw"]
    assert counts["REPLAYED"] == 200 and counts.get("AUTH_FAILED", 0) == 0
    assert engine.first_diagnosis is None and engine.rx.counts["AUTH_FAILED"] == 200


def test_replay_exits_1_on_forged_inputs_and_needs_the_key(tmp_path, cal, prof, key):
    keys = tmp_path / "keys"
    keys.mkdir(mode=0o700)
    (keys / "vehicle.key").write_text(SECRET.hex())
    os.chmod(keys / "vehicle.key", 0o600)
    clean = _log(tmp_path, prof, key, 41, 15.0, "lane-change", "clean")
    forged = tmp_path / "forged.log"
    _inject(clean, forged, prof)
    sbw = [sys.executable, "-m", "sbw_can", "replay", "--profile", str(SECURED)]
    ok = subprocess.run([*sbw, str(clean), "--key-dir", str(keys)], capture_output=True, text=True)
    assert ok.returncode == 0 and "ESC_Yaw: recorded frames SYNCED 8, OK 800" in ok.stdout, ok.stderr
    bad = subprocess.run([*sbw, str(forged), "--key-dir", str(keys)], capture_output=True, text=True)
    assert bad.returncode == 1 and "failed authentication: ESC_Yaw 400" in bad.stderr
    none = subprocess.run([*sbw, str(clean)], capture_output=True, text=True, env={**os.environ,
                          "CREDENTIALS_DIRECTORY": ""})  # fmt: skip
    assert none.returncode == 2 and "give --key-dir DIR holding vehicle.key" in none.stderr
    with pytest.raises(ValueError, match="authenticates ESC_Yaw, ESC_Speed"):
        input_guard(argparse.Namespace(key_dir=None, state_dir=None), prof, None, live=False)


def test_live_a_rogue_on_the_virtual_bus_is_refused(tmp_path, cal, prof, key):
    """The emulator sends the secured vehicle on a python-can virtual bus, the monitor
    loop verifies it; from 2 s a rogue node sends a yaw-rate frame with the next counter,
    a valid CRC and 20 deg/s after each genuine one. Genuine frames stay OK, the rogue's
    are AUTH_FAILED, the diagnosis stays NONE."""
    channel = f"secured-{uuid.uuid4().hex[:6]}"
    emu, mon, rogue = (can.Bus(interface="virtual", channel=channel) for _ in range(3))
    lay = prof.layout()
    guard = InputGuard(prof.auth, key, tmp_path)
    engine = MonitorEngine(cal, lay, spec=spec_of(prof), guard=guard)
    stop = threading.Event()
    out = []
    th = threading.Thread(target=run_monitor, args=(mon, engine, stop), kwargs={"on_status": out.append})
    th.start()
    meas = measurements(Scenario(duration_s=4.0, seed=5, speed_m_s=20.0), 0.005)
    frames = list(frames_from(meas, lay, 0.005, profile=prof, sealer=InputSealer(prof.auth, key)))
    e2e = prof.messages["ESC_Yaw"].protection
    sent = []

    def on_sent(frame, _):
        if frame.arbitration_id == YAW and frame.t_s >= 2.0:
            data = bytearray(frame.data)  # the genuine frame's freshness and MAC, another payload:
            data[1] = (data[1] & 0xF0) | ((data[1] + 1) & 0x0F) % 15  # the next counter
            data[2:4] = (2000).to_bytes(2, "little", signed=True)  # 20 deg/s at 0.01 deg/s a bit
            e2e.seal(YAW, data)  # a valid CRC
            rogue.send(can.Message(arbitration_id=YAW, data=bytes(data), is_extended_id=False))
            sent.append(bytes(data))

    try:
        send_live(emu, iter(frames), on_sent=on_sent)
        time.sleep(0.1)
    finally:
        stop.set()
        th.join(5)
        for b in (emu, mon, rogue):
            b.shutdown()
    counts = guard.counts()["ESC_Yaw"]
    assert len(sent) == 200 and counts["AUTH_FAILED"] == 200 and counts["OK"] == 400, counts
    assert all(f.diagnosis is fm.Diagnosis.NONE for f in out)
    assert any(f.status is fm.Status.ACTIVE for f in out[:380])
    assert (tmp_path / "input-ESC_Yaw.rx").read_text().strip() == "601"  # the 3 s sync's FV, persisted
    from prometheus_client import generate_latest

    from sbw_can.diag.metrics import MonitorMetrics

    text = generate_latest(MonitorMetrics(engine).registry).decode()
    assert 'sbw_can_input_auth_verdicts_total{message="ESC_Yaw",verdict="AUTH_FAILED"} 200.0' in text
    assert 'sbw_can_frames_received_total{message="ESC_Yaw",status="AUTH_FAILED"} 200.0' in text


def test_the_supervisor_reads_only_an_authentic_speed(prof, key):
    """A forged ESC_Speed (0 m/s: the car standing, where a diagnosis is taken at once)
    with a valid CRC and the next counter is not read; the genuine speed stays."""
    from sbw_can.diag.supervisor import Supervisor

    lay = prof.layout()
    verifier = InputGuard(prof.auth, key, None).verifiers["ESC_Speed"]
    sup = Supervisor(lay, start_s=0.0, speed=prof.speed_signal, speed_verifier=verifier)
    meas = measurements(Scenario(duration_s=1.0, seed=6, speed_m_s=20.0), 0.005)
    frames = list(frames_from(meas, lay, 0.005, profile=prof, sealer=InputSealer(prof.auth, key)))
    speed = [f for f in frames if f.arbitration_id in (0x0D0, 0x0D1)]
    for f in speed[:20]:
        msg = can.Message(timestamp=f.t_s, arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False)
        sup.on_message(msg, now=f.t_s)
    assert sup.rx.value("ESC_Speed", "VehicleSpeed") == pytest.approx(20.0, abs=0.05)
    last = bytearray(speed[19].data)
    last[1] = (last[1] & 0xF0) | ((last[1] & 0x0F) + 1) % 15
    last[2:4] = (0).to_bytes(2, "little")
    prof.messages["ESC_Speed"].protection.seal(0x0D0, last)
    sup.on_message(
        can.Message(timestamp=0.4, arbitration_id=0x0D0, data=bytes(last), is_extended_id=False), now=0.4
    )
    assert sup.rx.value("ESC_Speed", "VehicleSpeed") == pytest.approx(20.0, abs=0.05)
    assert {k.value: c for k, c in verifier.counts.items()} == {"SYNCED": 1, "OK": 19, "AUTH_FAILED": 1}

"""`sbw-can inject`: a fault in one mapped signal, every other bit of the log as recorded."""

import io
import json
import subprocess
import sys
from pathlib import Path

import cantools
import numpy as np
import pytest
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check

from sbw_can.bus.inject import inject
from sbw_can.bus.profile import load_profile
from sbw_can.bus.wire import bit_positions

ROOT = Path(__file__).resolve().parents[1]
PROFILES = ROOT / "profiles"
REALLOGS = ROOT.parent / "shared" / "reallogs"
FORD_LOG = REALLOGS / "ford_fusion_2017" / "car_50km.log"
needs_reallogs = pytest.mark.skipif(
    not REALLOGS.exists(), reason=f"the shared recordings are not at {REALLOGS}"
)


def frames(lines: list[bytes]) -> list[tuple[float, int, bytes]]:
    out = []
    for line in lines:
        t, _, frame = line.split()
        ident, data = frame.split(b"#")
        out.append((float(t[1:-1]), int(ident, 16), bytes.fromhex(data.decode())))
    return out


def mask(msg, names) -> int:
    """The bits of the named signals, as one integer over the frame (bit p = byte p//8, bit p%8)."""
    m = 0
    for name in names:
        s = msg.get_signal_by_name(name)
        for p in bit_positions(s.start, s.length, s.byte_order):
            m |= 1 << p
    return m


def as_int(data: bytes) -> int:
    return int.from_bytes(data, "little")


def run_inject(profile, log_bytes: bytes, fault, magnitude, onset):
    out = io.BytesIO()
    report = inject(io.BytesIO(log_bytes), out, profile, fault, magnitude, onset)
    return report, out.getvalue()


@needs_reallogs
def test_a_steer_angle_bias_on_the_ford_clip_touches_only_the_handwheel_signal():
    """1 deg at the road wheels = 14.8 deg at the handwheel (the profile's ratio), 148 of the
    signal's 0.1 deg counts. Every line but the handwheel message's after the onset is as
    recorded; in those, only the signal's bits differ."""
    prof = load_profile(PROFILES / "ford-fusion-2017.toml")
    raw = FORD_LOG.read_bytes()
    report, new = run_inject(prof, raw, "steer-angle-bias", 1.0, 2.0)
    old_lines, new_lines = raw.splitlines(keepends=True), new.splitlines(keepends=True)
    assert len(old_lines) == len(new_lines) == report.lines
    msg = prof.db.get_message_by_name("Steering_Wheel_Data_CG1")
    bits = mask(msg, ["SteWhlRelInit_An_Sns"])
    t0 = frames(old_lines[:1])[0][0]
    changed = 0
    for a, b in zip(old_lines, new_lines, strict=True):
        (t, ident, da), (_, _, db) = frames([a])[0], frames([b])[0]
        if ident != 0x076 or t - t0 < 2.0:
            assert a == b
            continue
        changed += 1
        assert as_int(da) ^ as_int(db) & ~bits == 0 or (as_int(da) ^ as_int(db)) & ~bits == 0
        before = msg.decode(da)["SteWhlRelInit_An_Sns"]
        after = msg.decode(db)["SteWhlRelInit_An_Sns"]
        assert after - before == pytest.approx(14.8, abs=1e-9)
    assert changed == report.changed > 100 and report.before_onset > 50 and report.clipped == 0


def toyota_log(db, name: str, values: dict, n: int, cycle_s: float, rng) -> bytes:
    """Frames of a Toyota message with random bytes where no signal is and Toyota's
    checksum (computed here from its definition) in the last byte."""
    msg = db.get_message_by_name(name)
    lines = []
    for k in range(n):
        v = {s.name: 0 for s in msg.signals} | {key: f(k) for key, f in values.items()}
        data = bytearray(msg.encode(v, strict=False))
        free = ~mask(msg, [s.name for s in msg.signals]) & ((1 << (8 * msg.length)) - 1)
        noise = int.from_bytes(rng.bytes(msg.length), "little") & free
        data = bytearray((as_int(data) | noise).to_bytes(msg.length, "little"))
        if "CHECKSUM" in {s.name for s in msg.signals}:
            a = msg.frame_id
            data[-1] = (msg.length + (a & 0xFF) + (a >> 8) + sum(data[:-1])) & 0xFF
        lines.append(f"({100 + k * cycle_s:.6f}) can0 {msg.frame_id:03X}#{data.hex().upper()}\n".encode())
    return b"".join(lines)


@needs_reallogs
def test_an_actuator_bias_on_a_toyota_frame_recomputes_its_checksum():
    prof = load_profile(PROFILES / "toyota-rav4.toml")
    rng = np.random.default_rng(7)
    log = toyota_log(
        prof.db, "STEER_TORQUE_SENSOR", {"STEER_TORQUE_EPS": lambda k: (k % 200) - 100}, 300, 0.02, rng
    )
    report, new = run_inject(prof, log, "current-sensor-bias", 5.0, 1.0)
    msg = prof.db.get_message_by_name("STEER_TORQUE_SENSOR")
    bits = mask(msg, ["STEER_TORQUE_EPS", "CHECKSUM"])
    for (t, _, a), (_, _, b) in zip(frames(log.splitlines()), frames(new.splitlines()), strict=True):
        assert b[-1] == (8 + 0x60 + 0x02 + sum(b[:-1])) & 0xFF  # Toyota's checksum holds
        assert (as_int(a) ^ as_int(b)) & ~bits == 0
        delta = msg.decode(b)["STEER_TORQUE_EPS"] - msg.decode(a)["STEER_TORQUE_EPS"]
        assert delta == (5 if t >= 101.0 else 0)
    assert report.changed == 250 and report.before_onset == 50


@needs_reallogs
def test_a_steer_angle_bias_into_coarse_and_fine_signals():
    """Toyota's angle is 1.5 deg steps plus a 0.1 deg fraction: 1 deg at the road wheels is
    16.9 deg at the handwheel, written as the nearest sum (within half of 0.1 deg)."""
    prof = load_profile(PROFILES / "toyota-rav4.toml")
    rng = np.random.default_rng(8)
    angle = {"STEER_ANGLE": lambda k: 1.5 * ((k % 40) - 20), "STEER_FRACTION": lambda k: 0.1 * ((k % 15) - 7)}
    log = toyota_log(prof.db, "STEER_ANGLE_SENSOR", angle, 200, 0.0125, rng)
    _, new = run_inject(prof, log, "steer-angle-bias", 1.0, 0.0)
    msg = prof.db.get_message_by_name("STEER_ANGLE_SENSOR")
    bits = mask(msg, ["STEER_ANGLE", "STEER_FRACTION"])
    for (_, _, a), (_, _, b) in zip(frames(log.splitlines()), frames(new.splitlines()), strict=True):
        da, db_ = msg.decode(a), msg.decode(b)
        total = lambda d: d["STEER_ANGLE"] + d["STEER_FRACTION"]  # noqa: E731
        assert total(db_) - total(da) == pytest.approx(16.9, abs=0.05 + 1e-9)
        assert abs(db_["STEER_FRACTION"]) <= 0.75 and (as_int(a) ^ as_int(b)) & ~bits == 0


def emulate(tmp_path: Path, name: str, *args) -> Path:
    path = tmp_path / name
    cmd = [sys.executable, "-m", "sbw_can", "emulate", "--speed", "15", "--duration", "6", "--seed", "4"]
    subprocess.run([*cmd, *args, "--output", str(path)], check=True, capture_output=True)
    return path


def test_a_yaw_rate_bias_injected_on_the_bus_is_the_plants_fault(tmp_path, ids):
    """Our own bus (the default profile, E2E Profile 1): the plant's yaw-rate sensor bias
    is added to the reported value only, so the fault written into a fault-free log is
    the emulator's faulty log, frame for frame and CRC for CRC; the replay isolates it."""
    clean = emulate(tmp_path, "clean.log")
    faulty = emulate(tmp_path, "faulty.log", "--fault", "yaw-rate-bias", "--onset", "3")
    report, new = run_inject(load_profile(), clean.read_bytes(), "yaw-rate-bias", 2.8, 3.0)
    assert new == faulty.read_bytes()
    for _, ident, data in frames(new.splitlines()):
        assert e2e_p01_check(bytearray(data), ident, data_id_mode=E2E_P01_DATAID_BOTH)
    assert report.changed == 300 and report.before_onset == 300
    injected = tmp_path / "injected.log"
    injected.write_bytes(new)
    out = subprocess.run(
        [sys.executable, "-m", "sbw_can", "replay", str(injected), "--json"], capture_output=True, text=True
    )
    s = json.loads(out.stdout)
    assert s["diagnosis"] == "YAW_RATE_SENSOR" and 0 <= s["detection_time_s"] - 3.0 <= 0.050
    assert ids.yaw == report.frame_id


def test_a_drift_grows_from_the_onset(tmp_path):
    clean = emulate(tmp_path, "clean.log")
    _, new = run_inject(load_profile(), clean.read_bytes(), "yaw-rate-drift", 1.0, 2.0)
    db = cantools.database.load_file(str(ROOT / "dbc" / "sbw.dbc"))
    msg = db.get_message_by_name("ESC_Yaw")
    for (t, ident, a), (_, _, b) in zip(
        frames(clean.read_bytes().splitlines()), frames(new.splitlines()), strict=True
    ):
        if ident == msg.frame_id:
            added = msg.decode(b)["YawRate"] - msg.decode(a)["YawRate"]
            assert added == pytest.approx(max(t - 2.0, 0.0) * 1.0, abs=0.005 + 1e-9)


def test_the_plants_yaw_rate_drift_is_injects_within_one_lsb(tmp_path):
    """The plant's yaw-rate drift (added to the reported value only, then quantised) and
    the same drift written by inject into the fault-free log (added to the quantised
    value, then rounded): the same frames, but for one LSB where the two roundings part."""
    clean = emulate(tmp_path, "clean.log")
    faulty = emulate(tmp_path, "drift.log", "--fault", "yaw-rate-drift", "--rate", "0.5", "--onset", "2")
    _, new = run_inject(load_profile(), clean.read_bytes(), "yaw-rate-drift", 0.5, 2.0)
    db = cantools.database.load_file(str(ROOT / "dbc" / "sbw.dbc"))
    msg = db.get_message_by_name("ESC_Yaw")
    lsb = msg.get_signal_by_name("YawRate").scale
    n = 0
    for (t, ident, a), (_, _, b) in zip(
        frames(faulty.read_bytes().splitlines()), frames(new.splitlines()), strict=True
    ):
        if ident == msg.frame_id:
            assert msg.decode(a)["YawRate"] == pytest.approx(msg.decode(b)["YawRate"], abs=lsb * 1.001)
            n += t >= 2.0
        else:
            assert a == b  # every other frame as the emulator sent it
    assert n == 400  # 4 s of 100 Hz frames after the onset


def sbw(*args, **kw):
    return subprocess.run([sys.executable, "-m", "sbw_can", *map(str, args)], capture_output=True, **kw)


def test_inject_on_the_command_line_and_its_refusals(tmp_path):
    clean = emulate(tmp_path, "clean.log")
    lines = clean.read_bytes().splitlines(keepends=True)
    lines.insert(5, b"garbage that is no frame\n")
    odd = tmp_path / "odd.log"
    odd.write_bytes(b"".join(lines))
    out = sbw("inject", odd, "--fault", "steer-angle-bias", "--magnitude", 1, "--onset", 3, "--json")
    report = json.loads(out.stderr)
    assert out.returncode == 0 and report["lines_not_frames"] == 1 and report["frames_changed"] == 600
    assert out.stdout.splitlines(keepends=True)[5] == b"garbage that is no frame\n"
    refused = sbw("inject", odd, "--fault", "yaw-rate-bias", "--magnitude", 1, "--onset", 3, "--output", odd)
    assert refused.returncode == 2 and b"overwritten" in refused.stderr
    late = sbw("inject", odd, "--fault", "yaw-rate-bias", "--magnitude", 1, "--onset", 60)
    assert late.returncode == 3 and b"nothing was injected" in late.stderr
    missing = sbw("inject", tmp_path / "no.log", "--fault", "yaw-rate-bias", "--magnitude", 1, "--onset", 1)
    assert missing.returncode == 2 and b"no such file" in missing.stderr


@needs_reallogs
def test_a_quantity_the_vehicle_lacks_cannot_be_injected():
    out = sbw(
        "inject", FORD_LOG, "--profile", PROFILES / "ford-fusion-2017.toml",
        "--fault", "current-sensor-bias", "--magnitude", 5, "--onset", 1,
    )  # fmt: skip
    assert out.returncode == 2 and b"maps no actuator" in out.stderr and b"Traceback" not in out.stderr

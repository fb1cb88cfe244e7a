"""Issue 12's synthetic foreign vehicle (tests/data/foreign.dbc and .toml): other IDs and
names, Motorola layouts, rad, rad/s, km/h, 80/50/40/100 Hz, Toyota-style checksums, a
plain alive counter, a quality flag, no E2E. The emulator speaks it, `inject` writes faults
into its frames, `replay --profile` diagnoses it."""

import io
import json
import math
import subprocess
import sys
from pathlib import Path

import cantools
import numpy as np
import pytest

from sbw_can.bus.inject import inject
from sbw_can.bus.profile import load_profile
from sbw_can.sim.params import load_vehicle
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements

DATA = Path(__file__).resolve().parent / "data"
T_S = 0.005
CYCLES_S = {0x130: 0.010, 0x1F0: 0.0125, 0x2A0: 0.020, 0x3C0: 0.025, 0x3E0: 0.020}


def sbw(*args):
    return subprocess.run([sys.executable, "-m", "sbw_can", *map(str, args)], capture_output=True, text=True)


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    log = tmp_path_factory.mktemp("foreign") / "f.log"
    args = ["emulate", "--profile", DATA / "foreign.toml", "--speed", 15, "--maneuver", "lane-change",
            "--duration", 3, "--seed", 8, "--output", log]  # fmt: skip
    assert sbw(*args).returncode == 0
    frames = []
    for line in log.read_text().splitlines():
        t, chan, frame = line.split()
        ident, data = frame.split("#")
        frames.append((float(t[1:-1]), chan, int(ident, 16), bytes.fromhex(data)))
    meas = measurements(Scenario(speed_m_s=15.0, maneuver="lane-change", duration_s=3.0, seed=8), T_S)
    return log, frames, meas, cantools.database.load_file(str(DATA / "foreign.dbc"))


def test_rates_channel_checksums_counter_and_quality(foreign):
    _, frames, _, db = foreign
    assert {c for _, c, _, _ in frames} == {"can1"}
    for frame_id, cycle in CYCLES_S.items():
        t = np.array([f[0] for f in frames if f[2] == frame_id])
        assert t.size == math.ceil(3.0 / cycle) and np.allclose(np.diff(t), cycle, atol=1e-9)
    for _, _, frame_id, d in frames:
        if frame_id != 0x3E0:  # Toyota's sum: the ID's bytes, the length, the data bytes but the last
            assert d[-1] == (8 + (frame_id & 0xFF) + (frame_id >> 8) + sum(d[:-1])) & 0xFF
    counters = [db.decode_message(0x3E0, d)["AliveCounter"] for _, _, i, d in frames if i == 0x3E0]
    assert counters[:18] == [k % 16 for k in range(18)]
    assert all(db.decode_message(0x130, d, decode_choices=False)["YawRateQf"] == 1
               for _, _, i, d in frames if i == 0x130)  # fmt: skip


def test_the_plants_values_in_the_vehicles_units(foreign):
    _, frames, meas, db = foreign
    k_t = load_vehicle().torque_per_amp_N_m_A
    expect = {
        0x1F0: ("RoadWheelAngle", meas.steer_angle_rad, 0.00005),
        0x130: ("YawRate", meas.yaw_rate_rad_s, 0.00005),
        0x3C0: ("VehSpeed", 3.6 * meas.speed_m_s, 0.005),
        0x2A0: ("MotorTorque", k_t * meas.current_A, 0.005),
        0x3E0: ("HandwheelAngle", np.degrees(meas.handwheel_rad), 0.05),
    }
    for frame_id, (signal, truth, half_lsb) in expect.items():
        for t, _, i, d in frames:
            if i == frame_id:
                step = math.floor(t / T_S + 1e-9)
                assert abs(db.decode_message(i, d)[signal] - truth[step]) <= half_lsb + 1e-9, (signal, t)


@pytest.mark.parametrize(("fault", "magnitude", "frame_id", "signal", "added"), [
    ("steer-angle-bias", 1.0, 0x1F0, "RoadWheelAngle", math.radians(1.0)),
    ("current-sensor-bias", 5.0, 0x2A0, "MotorTorque", 5.0),  # N m on a torque-reporting actuator
    ("yaw-rate-bias", 2.8, 0x130, "YawRate", math.radians(2.8)),
])  # fmt: skip
def test_inject_into_the_foreign_frames(foreign, fault, magnitude, frame_id, signal, added):
    log, frames, _, db = foreign
    out = io.BytesIO()
    profile = load_profile(DATA / "foreign.toml")
    report = inject(io.BytesIO(log.read_bytes()), out, profile, fault, magnitude, 1.5)
    assert report.clipped == 0 and report.changed == sum(
        1 for t, _, i, _ in frames if i == frame_id and t >= 1.5
    )
    lsb = float(db.get_message_by_frame_id(frame_id).get_signal_by_name(signal).scale)
    for (t, _, i, a), line in zip(frames, out.getvalue().decode().splitlines(), strict=True):
        b = bytes.fromhex(line.split("#")[1])
        if i != frame_id or t < 1.5:
            assert a == b
            continue
        assert b[-1] == (8 + (i & 0xFF) + (i >> 8) + sum(b[:-1])) & 0xFF
        assert (
            abs(db.decode_message(i, b)[signal] - db.decode_message(i, a)[signal] - added) <= lsb / 2 + 1e-9
        )
        assert a[2:7] == b[2:7]  # only the signal's bytes (0-1) and the checksum changed


def test_replay_diagnoses_it_at_its_own_rates(foreign):
    """replay --profile runs the monitor engine on the foreign frames: every frame passes
    its checksum (and the driver's counter its sequence), one step per 10 ms (the 100 Hz
    yaw rate's lattice), the core ACTIVE after its 1 s warm-up."""
    log = foreign[0]
    out = sbw("replay", log, "--profile", DATA / "foreign.toml", "--json")
    s = json.loads(out.stdout)
    assert out.returncode == 0, out.stderr
    assert s["frames"] == sum(math.ceil(3.0 / c) for c in CYCLES_S.values())
    assert s["receiver"] == {"OK": s["frames"]} and s["e2e_errors"] == 0
    assert s["steps"] == pytest.approx(3.0 / 0.01, abs=1)
    became = [(t["from"], t["to"]) for t in s["transitions"] if t["what"] == "status"]
    assert became[:2] == [("-", "INIT"), ("INIT", "ACTIVE")]

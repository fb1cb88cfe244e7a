"""The emulator speaks any profile: the plant's signals in a vehicle's own messages, rates,
units and protections, read back by cantools and checked by independent formulas."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sbw_can.bus.profile import load_profile
from sbw_can.sim.emulator import frame_arrays
from sbw_can.sim.params import load_vehicle
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements

ROOT = Path(__file__).resolve().parents[1]
REALLOGS = ROOT.parent / "shared" / "reallogs"
pytestmark = pytest.mark.skipif(not REALLOGS.exists(), reason=f"the shared DBCs are not at {REALLOGS}")
T_S = 0.005


def toyota_checksum(frame_id: int, data: bytes) -> int:
    """Written out from its definition: the ID's bytes, the length, the data bytes but the last."""
    return (len(data) + (frame_id & 0xFF) + (frame_id >> 8) + sum(data[:-1])) & 0xFF


@pytest.fixture(scope="module")
def toyota():
    prof = load_profile(ROOT / "profiles" / "toyota-rav4.toml")
    meas = measurements(Scenario(speed_m_s=15.0, maneuver="lane-change", duration_s=4.0, seed=6), T_S)
    return prof, meas, frame_arrays(meas, prof.layout(), T_S, profile=prof)


def frames_of(f, frame_id):
    sel = f.ids == frame_id
    return f.t[sel], [f.data[k, : f.lens[k]].tobytes() for k in np.flatnonzero(sel)]


def test_each_message_at_its_own_rate_and_length(toyota):
    prof, _, f = toyota
    for name, spec in prof.messages.items():
        t, frames = frames_of(f, spec.frame_id)
        assert np.allclose(np.diff(t), spec.cycle_s, atol=1e-9), name
        assert len(frames) == math.ceil(4.0 / spec.cycle_s) and {len(d) for d in frames} == {spec.length}
    assert np.all(np.diff(f.t) >= 0)


def test_values_read_back_by_cantools_are_the_plants(toyota):
    """At each frame's time, the step it falls in: yaw rate within half of 0.244 deg/s,
    speed within half of 0.01 km/h, the coarse + fine handwheel angle within half of 0.1
    deg of the steer angle times the ratio, the EPS torque within half a count of the
    current times the torque per ampere."""
    prof, meas, f = toyota
    db = prof.db
    step = lambda t: np.floor(np.asarray(t) / T_S + 1e-9).astype(int)  # noqa: E731
    t, frames = frames_of(f, 0x024)
    yaw = np.array([db.decode_message(0x024, d)["YAW_RATE"] for d in frames])
    assert np.max(np.abs(yaw - np.degrees(meas.yaw_rate_rad_s[step(t)]))) <= 0.122 + 1e-9
    t, frames = frames_of(f, 0x0B4)
    speed = np.array([db.decode_message(0x0B4, d)["SPEED"] for d in frames])
    assert np.max(np.abs(speed - 3.6 * meas.speed_m_s[step(t)])) <= 0.005 + 1e-9
    t, frames = frames_of(f, 0x025)
    hw = np.array(
        [sum(db.decode_message(0x025, d)[s] for s in ("STEER_ANGLE", "STEER_FRACTION")) for d in frames]
    )
    assert np.max(np.abs(hw - 16.9 * np.degrees(meas.steer_angle_rad[step(t)]))) <= 0.05 + 1e-9
    t, frames = frames_of(f, 0x260)
    torque = np.array([db.decode_message(0x260, d)["STEER_TORQUE_EPS"] for d in frames])
    expect = meas.current_A[step(t)] * load_vehicle().torque_per_amp_N_m_A
    assert np.max(np.abs(torque - expect)) <= 0.5 + 1e-9


def test_toyota_checksums_hold(toyota):
    _, _, f = toyota
    for frame_id in (0x0B4, 0x260):
        _, frames = frames_of(f, frame_id)
        assert all(d[-1] == toyota_checksum(frame_id, d) for d in frames)


def test_ford_quality_flags_and_handwheel(tmp_path):
    """The Ford's steer angle is its handwheel's over the ratio; its quality flags read OK (3);
    its vehicle file has a column, so the EPS plant runs and the column torque is its sensor's."""
    prof = load_profile(ROOT / "profiles" / "ford-fusion-2017.toml")
    out = tmp_path / "ford.log"
    args = ["emulate", "--profile", prof.path, "--speed", "15", "--duration", "2", "--output", out]
    subprocess.run([sys.executable, "-m", "sbw_can", *map(str, args)], check=True, capture_output=True)
    meas = measurements(Scenario(speed_m_s=15.0, duration_s=2.0), T_S, load_vehicle(prof.vehicle_path))
    assert np.isfinite(meas.driver_torque_N_m).all()
    lines = out.read_text().splitlines()
    assert all(line.split()[1] == "can0" for line in lines)
    for line in lines:
        t, _, frame = line.split()
        ident, data = frame.split("#")
        d = prof.db.decode_message(int(ident, 16), bytes.fromhex(data), decode_choices=False)
        k = int(float(t[1:-1]) / T_S + 1e-9)
        if ident == "091":
            assert d["VehYawWActl_D_Qf"] == 3
        elif ident == "415":
            assert d["VehVActlBrk_D_Qf"] == 3 and abs(d["Veh_V_ActlBrk"] - 3.6 * meas.speed_m_s[k]) <= 0.005
        elif ident == "076":
            assert (
                abs(d["SteWhlRelInit_An_Sns"] - 14.8 * math.degrees(meas.steer_angle_rad[k])) <= 0.05 + 1e-9
            )
        elif ident == "082":  # EPAS_INFO: 0.0625 N m a count
            assert abs(d["SteeringColumnTorque"] - meas.driver_torque_N_m[k]) <= 0.03125 + 1e-9


def test_inject_into_the_emulated_toyota_log(toyota, tmp_path):
    """End to end on a foreign bus: 2.8 deg/s written into KINEMATICS.YAW_RATE (0.244 deg/s
    steps, so within half of one), through negative yaw rates too, none clipped."""
    import io

    from sbw_can.bus.inject import inject
    from sbw_can.bus.logs import write_frames

    prof, _, f = toyota
    buf = io.BytesIO()
    write_frames(buf, f.t, f.ids, f.data, "can0", f.lens)
    out = io.BytesIO()
    report = inject(io.BytesIO(buf.getvalue()), out, prof, "yaw-rate-bias", 2.8, 1.0)
    assert report.changed == 240 and report.clipped == 0
    before, after = buf.getvalue().splitlines(), out.getvalue().splitlines()
    seen_negative = False
    for a, b in zip(before, after, strict=True):
        t, _, fa = a.decode().split()
        _, _, fb = b.decode().split()
        if fa.startswith("024#") and float(t[1:-1]) >= 1.0:
            ya = prof.db.decode_message(0x024, bytes.fromhex(fa[4:]))["YAW_RATE"]
            yb = prof.db.decode_message(0x024, bytes.fromhex(fb[4:]))["YAW_RATE"]
            seen_negative |= ya < -1.0
            assert abs(yb - ya - 2.8) <= 0.122 + 1e-9
        else:
            assert a == b
    assert seen_negative

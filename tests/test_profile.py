"""Vehicle profiles: the bundled ones load and map what their DBCs say; a bad one lists
every problem at once; the protections agree with independent references."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_protect

from sbw_can.bus.profile import DEG, ProfileError, load_profile
from sbw_can.bus.protection import Protection, toyota_checksum

ROOT = Path(__file__).resolve().parents[1]
PROFILES = ROOT / "profiles"
REALLOGS = ROOT.parent / "shared" / "reallogs"
needs_reallogs = pytest.mark.skipif(
    not REALLOGS.exists(), reason=f"the shared recordings are not at {REALLOGS}"
)


def test_the_default_profile_is_todays_contract(contract):
    """profiles/sbw.toml against dbc/sbw.dbc read by cantools (the contract): the signals,
    their resolutions in SI, the DBC's cycles, E2E Profile 1 on every input."""
    prof = load_profile()
    assert prof.path.name == "sbw.toml" and prof.missing == ()
    expect = {
        "steer_angle": ("SBW_Actuator", "SteerAngle", DEG),
        "actuator": ("SBW_Actuator", "MotorCurrent", 1.0),
        "yaw_rate": ("ESC_Yaw", "YawRate", DEG),
        "speed": ("ESC_Speed", "VehicleSpeed", 1.0),
        "handwheel": ("SBW_DriverCmd", "HandwheelAngle", DEG),
        "lat_accel": ("ESC_Yaw", "LatAccel", 1.0),
    }
    for q, (msg, sig, to_si) in expect.items():
        m = prof.quantities[q]
        assert (m.message, m.signals, m.frame_id) == (msg, (sig,), contract.message(msg).frame_id)
        assert m.to_si == pytest.approx(to_si, rel=1e-15)
        assert m.lsb_si == pytest.approx(contract.lsb(msg, sig) * to_si, rel=1e-12)
    for name, spec in prof.messages.items():
        assert spec.cycle_s == contract.cycle_s(name) and spec.protection.name == "e2e-p01"
    assert prof.outputs == {n: contract.message(n).frame_id for n in prof.outputs}
    assert set(prof.outputs) == {"DIAG_FaultStatus", "SUP_State", "DIAG_Residuals", "DIAG_FreshnessSync",
                                 "SUP_FreshnessSync"}  # fmt: skip
    assert prof.step_s == 0.005 and prof.vehicle_path.name == "corvette_c5.toml"


def test_the_same_profile_from_the_repository_and_the_package():
    assert load_profile(PROFILES / "sbw.toml").summary() | {"name": ""} == load_profile().summary() | {
        "name": ""
    }


@needs_reallogs
def test_the_ford_profile_maps_the_readme_signal_map():
    """The shared README's table: handwheel 0.1 deg (road wheel through 14.8), yaw rate
    0.0002 rad/s with its quality flag, speed 0.01 km/h; no actuator effort on the bus."""
    prof = load_profile(PROFILES / "ford-fusion-2017.toml")
    q = prof.quantities
    assert q["steer_angle"].from_handwheel and q["steer_angle"].to_si == pytest.approx(DEG / 14.8)
    assert q["steer_angle"].lsb_si == pytest.approx(0.1 * DEG / 14.8)
    assert (q["yaw_rate"].frame_id, q["yaw_rate"].to_si, q["yaw_rate"].lsb_si) == (
        0x091,
        1.0,
        pytest.approx(2e-4),
    )
    assert q["yaw_rate"].quality == ("VehYawWActl_D_Qf", (3,))
    assert (q["speed"].frame_id, q["speed"].to_si) == (0x415, pytest.approx(1 / 3.6))
    assert prof.missing == ("actuator", "lat_accel")
    assert (q["driver_torque"].frame_id, q["driver_torque"].to_si, q["driver_torque"].lsb_si) == (
        0x082, 1.0, pytest.approx(0.0625),
    )  # fmt: skip
    assert {n: s.cycle_s for n, s in prof.messages.items()} == {
        "Steering_Wheel_Data_CG1": 0.02, "Yaw_Data_FD1": 0.01, "BrakeSysFeatures": 0.02, "EPAS_INFO": 0.02,
    }  # fmt: skip


@needs_reallogs
def test_the_ford_profile_decodes_the_clips():
    """Every mapped message is in the recording, and its values are the car's: 45-73 km/h."""
    import cantools

    prof = load_profile(PROFILES / "ford-fusion-2017.toml")
    speeds = []
    counts = dict.fromkeys(prof.messages, 0)
    by_id = {s.frame_id: n for n, s in prof.messages.items()}
    for line in (REALLOGS / "ford_fusion_2017" / "car_50km.log").read_text().splitlines():
        _, chan, frame = line.split()
        ident, data = frame.split("#")
        name = by_id.get(int(ident, 16))
        if name and chan == prof.channel:
            counts[name] += 1
            if name == "BrakeSysFeatures":
                v = prof.db.decode_message(name, bytes.fromhex(data))["Veh_V_ActlBrk"]
                speeds.append(v * prof.quantities["speed"].to_si)
    assert all(n > 100 for n in counts.values()), counts
    assert 40 / 3.6 < min(speeds) and max(speeds) < 75 / 3.6
    assert isinstance(cantools.__version__, str)


@needs_reallogs
def test_the_toyota_profile_sums_coarse_and_fine_angle():
    prof = load_profile(PROFILES / "toyota-rav4.toml")
    hw = prof.quantities["handwheel"]
    assert hw.signals == ("STEER_ANGLE", "STEER_FRACTION") and hw.lsb_si == pytest.approx(0.1 * DEG)
    assert prof.quantities["yaw_rate"].lsb_si == pytest.approx(0.244 * DEG)
    protections = {n: s.protection.name for n, s in prof.messages.items()}
    assert protections == {"STEER_ANGLE_SENSOR": "none", "KINEMATICS": "none"} | {
        "SPEED": "toyota",
        "STEER_TORQUE_SENSOR": "toyota",
    }


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "p.toml"
    p.write_text(text)
    return p


@needs_reallogs
def test_a_bad_profile_lists_every_problem_at_once(tmp_path):
    dbc = REALLOGS / "dbc" / "ford_fusion_2017_veloz_subset.dbc"
    p = write(
        tmp_path,
        f'''
dbc = "{dbc}"
chanel = "can0"
[steer_angle]
message = "Steering_Wheel_Data_CG1"
signal = "NoSuchSignal"
unit = "deg"
[speed]
message = "BrakeSysFeatures"
signal = "Veh_V_ActlBrk"
unit = "m/s"
[actuator]
message = "NoSuchMessage"
signal = "X"
unit = "A"
[messages.BrakeSysFeatures]
protection = "crc32"
''',
    )
    with pytest.raises(ProfileError) as err:
        load_profile(p)
    text = str(err.value)
    for expected in (
        "unknown key 'chanel'",
        "Steering_Wheel_Data_CG1 has no signal 'NoSuchSignal'",
        "unit mismatch: the profile says 'm/s', the DBC's Veh_V_ActlBrk 'kph'",
        "message 'NoSuchMessage' is not in the DBC",
        "[yaw_rate]: missing",
        "protection = 'crc32'",
        "[messages.BrakeSysFeatures]: no cycle",
        "[output] status_sync_id 0x091 is the vehicle's Yaw_Data_FD1",  # our default, taken there
    ):
        assert expected in text, text
    assert "8 problem(s)" in text
    out = subprocess.run([sys.executable, "-m", "sbw_can", "profile", str(p)], capture_output=True, text=True)
    assert out.returncode == 2 and "unknown key 'chanel'" in out.stderr and "Traceback" not in out.stderr


def test_a_dbc_that_does_not_load_is_one_clear_problem(tmp_path):
    (tmp_path / "bad.dbc").write_text("BO_ this is not a DBC\n")
    p = write(tmp_path, 'dbc = "bad.dbc"\nstep_s = -1\n')
    with pytest.raises(ProfileError) as err:
        load_profile(p)
    assert "bad.dbc: does not load" in str(err.value) and "step_s = -1" in str(err.value)
    with pytest.raises(ProfileError, match="not TOML"):
        load_profile(write(tmp_path, "dbc = [unclosed"))
    with pytest.raises(ProfileError, match="cannot read it"):
        load_profile(tmp_path / "absent.toml")


def test_protection_fields_must_be_where_the_protection_keeps_them(tmp_path):
    """Toyota's checksum in the last byte, E2E's CRC at bit 0 and counter at bit 8."""
    dbc = tmp_path / "v.dbc"
    dbc.write_text("""VERSION ""
BU_: A
BO_ 256 M: 8 A
 SG_ CHECKSUM : 7|8@0+ (1,0) [0|255] "" A
 SG_ Counter : 12|4@1+ (1,0) [0|15] "" A
 SG_ Angle : 23|16@0- (0.1,0) [-3200|3200] "deg" A
""")
    base = 'dbc = "v.dbc"\n[steer_angle]\nmessage = "M"\nsignal = "Angle"\nunit = "deg"\n'
    for prot, expected in (
        ('protection = "toyota"', "the Toyota checksum is the last byte"),
        ('protection = "e2e-p01"\ncounter = "Counter"\nchecksum = "CHECKSUM"', "E2E keeps the CRC at bit 0"),
        ('protection = "e2e-p02"\ncounter = "Counter"\nchecksum = "CHECKSUM"', "16 values 0..255"),
        ('protection = "counter"', "names its counter signal"),
    ):
        with pytest.raises(ProfileError, match=expected):
            load_profile(write(tmp_path, base + "[messages.M]\n" + prot + "\n"))


def test_toyota_checksum_against_the_ioactive_example():
    """Miller & Valasek (IOActive, 2013): ID 0x2E4, length 5, data f8 00 00 00 -> 0xE3."""
    assert toyota_checksum(0x2E4, bytes([0xF8, 0, 0, 0, 0])) == 0xE3
    frame = bytearray([0xF8, 0, 0, 0, 0])
    Protection("toyota", checksum="CHECKSUM").seal(0x2E4, frame)
    assert frame[-1] == 0xE3 and Protection("toyota").check(0x2E4, bytes(frame))


def test_e2e_p01_seal_is_the_libraries_protect(layout, ids):
    from sbw_can.bus.codec import Transmitter

    _, data = Transmitter(layout).encode("ESC_Yaw", {"YawRate": 3.0, "LatAccel": -1.0})
    p = Protection("e2e-p01", "Counter", "CRC")
    assert p.check(ids.yaw, data)
    bad = bytearray(data)
    bad[3] ^= 0x10
    assert not p.check(ids.yaw, bytes(bad))
    p.seal(ids.yaw, bad)
    ref = bytearray(bad)
    e2e_p01_protect(ref, ids.yaw, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
    assert bad == ref and p.check(ids.yaw, bytes(bad)) and (bad[1] & 15) == (data[1] & 15)


def test_the_profile_command_prints_the_map():
    out = subprocess.run(
        [sys.executable, "-m", "sbw_can", "profile", "--json"], capture_output=True, text=True
    )
    s = json.loads(out.stdout)
    assert out.returncode == 0 and s["quantities"]["yaw_rate"]["id"] == "0x0C0"
    assert math.isclose(s["quantities"]["yaw_rate"]["to_si"], DEG)


def test_commands_that_diagnose_refuse_a_profile_the_monitor_cannot_diagnose(tmp_path):
    """monitor and demo take --profile; today's contract runs, a vehicle without actuator
    effort (as the Ford) is refused with the reason, before any bus is opened."""
    foreign = ROOT / "tests" / "data" / "foreign.toml"
    text = foreign.read_text().replace('dbc = "foreign.dbc"', f'dbc = "{foreign.with_suffix(".dbc")}"')
    start = text.index("[actuator]")
    no_actuator = text[:start] + text[text.index("[yaw_rate]") :]
    no_actuator = no_actuator.replace('[messages.ACTUATOR_STATUS]\nprotection = "toyota"\n', "")
    eps = tmp_path / "eps.toml"
    eps.write_text(no_actuator)
    runs = (["monitor", "-i", "virtual", "-c", "refused"], ["demo", "--duration", "2", "--json"])
    for args in runs:
        out = subprocess.run([sys.executable, "-m", "sbw_can", *args, "--profile", str(eps)],
                             capture_output=True, text=True, timeout=120)  # fmt: skip
        assert out.returncode == 2 and "no actuator effort" in out.stderr, out.stderr
    ok = subprocess.run(
        [sys.executable, "-m", "sbw_can", "demo", "--onset", "1.5", "--duration", "2", "--json",
         "--profile", str(PROFILES / "sbw.toml")], capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert ok.returncode == 0 and json.loads(ok.stdout)["diagnosis"] == "STEER_ANGLE_SENSOR", ok.stderr

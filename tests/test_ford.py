"""The shared Ford Fusion clips with profiles/ford-fusion-2017.toml: every mapped signal
decoded, no crash, and where the car lacks an input the method needs (its EPS motor
current is not on the bus), the monitor says so instead of diagnosing."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CLIPS = ROOT.parent / "shared" / "reallogs" / "ford_fusion_2017"
PROFILE = ROOT / "profiles" / "ford-fusion-2017.toml"
pytestmark = pytest.mark.skipif(not CLIPS.exists(), reason=f"the shared Ford clips are not at {CLIPS}")


def replay(log: Path) -> tuple[int, dict, str]:
    out = subprocess.run(
        [sys.executable, "-m", "sbw_can", "replay", str(log), "--profile", str(PROFILE), "--json"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    return out.returncode, json.loads(out.stdout), out.stderr


@pytest.mark.parametrize("clip", ["car_50km", "car_60km", "lkast_activated", "collision_assist_activated"])
def test_every_clip_is_decoded_and_not_diagnosed_for_want_of_the_motor_current(clip):
    """The README's rates: the yaw rate at 100 Hz, handwheel and speed at 50 Hz, so twice as
    many yaw frames; nothing fails its length or quality flag; 45-73 km/h."""
    rc, s, err = replay(CLIPS / f"{clip}.log")
    assert rc == 3 and not s["diagnosable"] and "no actuator effort" in s["reason"] and "Traceback" not in err
    m = s["messages"]
    assert all(v["frames"] > 150 and v["wrong_length"] == 0 and v["bad_checksum"] == 0 for v in m.values())
    assert m["Yaw_Data_FD1"]["frames"] == pytest.approx(2 * m["Steering_Wheel_Data_CG1"]["frames"], abs=3)
    q = s["quantities"]
    assert q["yaw_rate"]["decoded"] == m["Yaw_Data_FD1"]["frames"] and q["yaw_rate"]["quality_not_valid"] == 0
    assert 44 / 3.6 <= q["speed"]["min_si"] <= q["speed"]["max_si"] <= 74 / 3.6  # the README's 45-73, rounded
    assert s["missing"] == ["actuator", "lat_accel"]


def test_a_steer_angle_bias_injected_into_a_clip(tmp_path):
    """1 deg at the road wheels from 2 s on: the handwheel signal's decoded range moves by
    up to 14.8 deg (1 deg road wheel through the ratio); still no diagnosis without a current."""
    faulty = tmp_path / "steer.log"
    args = ["inject", CLIPS / "lkast_activated.log", "--profile", PROFILE, "--fault", "steer-angle-bias",
            "--magnitude", "1", "--onset", "2", "--output", faulty]  # fmt: skip
    subprocess.run([sys.executable, "-m", "sbw_can", *map(str, args)], check=True, capture_output=True)
    _, clean, _ = replay(CLIPS / "lkast_activated.log")
    rc, s, _ = replay(faulty)
    assert rc == 3 and not s["diagnosable"]
    shift = s["quantities"]["steer_angle"]["max_si"] - clean["quantities"]["steer_angle"]["max_si"]
    assert shift == pytest.approx(0.0174533, abs=0.1 * 0.0174533 / 14.8 + 1e-9)


def test_calibrating_on_the_ford_is_refused_with_the_reason(tmp_path):
    """Issue 12's acceptance command: no motor current, so no residuals to calibrate on."""
    args = ["calibrate", CLIPS / "car_50km.log", CLIPS / "car_60km.log", "--profile", PROFILE,
            "--output", tmp_path / "ford.toml"]  # fmt: skip
    out = subprocess.run([sys.executable, "-m", "sbw_can", *map(str, args)], capture_output=True, text=True)
    assert (
        out.returncode == 2 and "no actuator effort" in out.stderr and not (tmp_path / "ford.toml").exists()
    )


def test_identify_on_the_clips_says_they_do_not_steer_enough(tmp_path):
    """Four clips of 4-10 s at 45-73 km/h: 0.06 deg of road-wheel angle rms about each one's
    own zero (the angle is relative to power-up, so lkast_activated's steady curve is an
    unknown offset, not a cornering), nothing to fit the model on; identify says so and
    writes the profile's vehicle file back unchanged."""
    from sbw_can.bus.profile import load_profile
    from sbw_can.sim.params import load_vehicle

    out = subprocess.run(
        [sys.executable, "-m", "sbw_can", "identify", *sorted(CLIPS.glob("*.log")), "--profile", str(PROFILE),
         "--output", str(tmp_path / "ford.toml"), "--holdout-every", "0", "--json"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["stretches_fit"] == 4 and report["estimates"] == []
    assert any("hardly steer" in w for w in report["warnings"])
    assert load_vehicle(tmp_path / "ford.toml") == load_vehicle(load_profile(PROFILE).vehicle_path)

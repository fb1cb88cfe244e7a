"""The new-vehicle workflow of the README on the synthetic foreign vehicle, by the command
line: emulate fault-free logs in its layout, calibrate on them, replay another clean
(no diagnosis), then `inject | replay` a yaw-rate sensor bias (isolated in time)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parent / "data"
PROFILE = DATA / "foreign.toml"
MANEUVERS = ("slalom", "lane-change", "constant-radius", "slalom-1hz")


def sbw(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "sbw_can", *map(str, args)], capture_output=True, text=True, **kw
    )


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    d = tmp_path_factory.mktemp("foreign-cal")
    logs = []
    for k, maneuver in enumerate(MANEUVERS):
        log = d / f"{maneuver}.log"
        out = sbw("emulate", "--profile", PROFILE, "--speed", 15, "--maneuver", maneuver, "--duration", 30,
                  "--seed", 40 + k, "--output", log)  # fmt: skip
        assert out.returncode == 0, out.stderr
        logs.append(log)
    cal = d / "foreign-cal.toml"
    out = sbw("calibrate", *logs[:3], "--profile", PROFILE, "--output", cal, "--json")
    assert out.returncode == 0, out.stderr
    return logs, cal, json.loads(out.stdout)


def test_calibrate_sets_the_15_m_s_bin_at_the_profiles_step(calibrated):
    _, cal, report = calibrated
    assert report["step_s"] == 0.01 and report["logs"] == 3
    bins = {b["speed_m_s"]: b for b in report["bins"]}
    assert bins[15.0]["calibrated"] and bins[15.0]["active_s"] >= 60
    assert not bins[30.0]["calibrated"]  # no data there: SUSPENDED
    # the plant's yaw-rate noise (0.05 deg/s rms) measured on the foreign frames (LSB 0.0057 deg/s)
    assert report["yaw_noise_deg_s"] == pytest.approx(0.05, rel=0.15)
    assert "step_s = 0.01" in cal.read_text()


def test_a_clean_log_replays_clean_and_an_injected_yaw_bias_is_isolated(calibrated):
    logs, cal, _ = calibrated
    clean = sbw("replay", logs[3], "--profile", PROFILE, "--calibration", cal, "--json")
    assert clean.returncode == 0 and json.loads(clean.stdout)["diagnosis"] == "NONE", clean.stderr
    inject = subprocess.Popen(
        [sys.executable, "-m", "sbw_can", "inject", str(logs[3]), "--profile", str(PROFILE),
         "--fault", "yaw-rate-bias", "--magnitude", "2.8", "--onset", "15"],
        stdout=subprocess.PIPE,
    )  # fmt: skip
    out = sbw("replay", "-", "--profile", PROFILE, "--calibration", cal, "--json", stdin=inject.stdout)
    inject.wait()
    s = json.loads(out.stdout)
    assert inject.returncode == 0 and out.returncode == 0, out.stderr
    # issue 2's 50 ms, plus one period of the 100 Hz yaw message
    assert s["diagnosis"] == "YAW_RATE_SENSOR" and 15.0 <= s["detection_time_s"] <= 15.06


def test_the_demo_on_the_foreign_vehicle_reaches_the_matching_mode(calibrated):
    """emulator, monitor and supervisor in one process on the test vehicle's bus, with
    its calibration: a yaw-rate sensor bias moves the supervisor to its redundancy."""
    _, cal, _ = calibrated
    out = sbw("demo", "--profile", PROFILE, "--calibration", cal, "--fault", "yaw-rate-bias", "--speed", 15,
              "--onset", 3, "--duration", 4, "--json", timeout=120)  # fmt: skip
    s = json.loads(out.stdout)
    assert out.returncode == 0 and s["final_mode"] == "REDUNDANT_YAW_RATE_SENSOR", out.stderr
    assert s["e2e_errors"] == 0 and s["detection_delay_s"] <= 0.06


def test_the_calibration_is_refused_for_another_profile(calibrated):
    logs, cal, _ = calibrated
    out = sbw("replay", logs[3], "--calibration", cal, "--json")
    assert out.returncode == 2 and "was made for the profile" in out.stderr

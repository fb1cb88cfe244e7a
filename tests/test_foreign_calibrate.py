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


def _lose_yaw_frames(src: Path, dst: Path, seed: int) -> int:
    """src with one YAW_SENSOR frame (0x130, the steps' clock) dropped every 0.25-0.75 s from
    2 s on; returns how many."""
    import random

    rng = random.Random(seed)
    lines = src.read_text().splitlines(keepends=True)
    t0, kept, next_drop = float(lines[0][1 : lines[0].index(")")]), [], 2.0 + rng.uniform(0.0, 0.5)
    for line in lines:
        t = float(line[1 : line.index(")")]) - t0
        if " 130#" in line and t >= next_drop:
            next_drop = t + rng.uniform(0.25, 0.75)
            continue
        kept.append(line)
    dst.write_text("".join(kept))
    return len(lines) - len(kept)


def test_the_signature_variant_rides_over_lost_yaw_frames(calibrated, tmp_path):
    """Calibrated for the signature rule (`--variant shipped`), the file runs it. Clean
    slaloms stay NONE with one YAW_SENSOR frame lost every 0.5 s, with the variant's 20 ms
    wait after a gap and without it: the lost sample's correction restored once the frames
    return (firmware_model.ride) takes rho3's transient away (seed 20 drew FAULT_UNISOLATED
    with neither, docs/isolation.md). A yaw-rate bias on such a log is named."""
    logs, _, _ = calibrated
    cal = tmp_path / "signature.toml"
    out = sbw("calibrate", *logs[:3], "--profile", PROFILE, "--variant", "shipped", "--output", cal)
    assert out.returncode == 0, out.stderr
    text = cal.read_text()
    no_wait = tmp_path / "no-wait.toml"
    no_wait.write_text(text.replace("\nsettle_s = 0.02\n", "\nsettle_s = 0.0\n", 1))
    assert no_wait.read_text() != text
    for seed in (17, 18, 20):
        log, gappy = tmp_path / f"clean{seed}.log", tmp_path / f"gappy{seed}.log"
        out = sbw("emulate", "--profile", PROFILE, "--speed", 15, "--duration", 14, "--seed", seed,
                  "--output", log)  # fmt: skip
        assert out.returncode == 0, out.stderr
        assert _lose_yaw_frames(log, gappy, seed) >= 20
        for p, c in ((log, cal), (gappy, cal), (gappy, no_wait)):
            s = sbw("replay", p, "--profile", PROFILE, "--calibration", c, "--json")
            assert s.returncode == 0 and json.loads(s.stdout)["diagnosis"] == "NONE", (
                p.name,
                c.name,
                s.stdout,
            )
    faulty = tmp_path / "faulty.log"
    out = sbw("inject", gappy, "--profile", PROFILE, "--fault", "yaw-rate-bias", "--magnitude", "2.8",
              "--onset", "9", "--output", faulty)  # fmt: skip
    assert out.returncode == 0, out.stderr
    s = json.loads(sbw("replay", faulty, "--profile", PROFILE, "--calibration", cal, "--json").stdout)
    assert s["diagnosis"] == "YAW_RATE_SENSOR" and 9.0 <= s["detection_time_s"] <= 9.06, s

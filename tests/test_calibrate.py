"""`sbw-can calibrate`: thresholds from the user's own fault-free logs, tested on others.

A plant whose yaw-rate and steer-angle sensors are twice as noisy as ours (0.1 deg/s,
0.02 deg rms): the shipped calibration, fit to our own sensors, false-alarms on it;
calibrated on its own logs, it does not, and still isolates the paper's faults."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

import firmware_model as fm
from sbw_can.bus.contract import load_layout
from sbw_can.bus.logs import white_noise_rms
from sbw_can.sim.calibration import default_calibration
from sbw_can.sim.emulator import run_pieces, write_log
from sbw_can.sim.scenario import NO_FAULT_SET, Scenario
from sbw_can.sim.thresholds import bin_edges, row_speeds, staircase

NOISY = {"yaw_noise_deg_s": 0.10, "steer_noise_deg": 0.02}


def log(path, **kw):
    sc = Scenario(**{"duration_s": 60.0, **NOISY, **kw})
    write_log(run_pieces(sc, 0.005), load_layout(None), 0.005, path)
    return path


def sbw(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "sbw_can", *map(str, args)], capture_output=True, text=True, **kw
    )


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    """Six fault-free minutes at 15 m/s over the manoeuvre set to calibrate on, three
    others to test with, and the calibration written from the six."""
    d = tmp_path_factory.mktemp("noisy")
    train = [
        log(d / f"t{k}.log", speed_m_s=15.0, maneuver=NO_FAULT_SET[k % 4], seed=200 + k) for k in range(6)
    ]
    test = [
        log(d / f"v{k}.log", speed_m_s=15.0, maneuver=NO_FAULT_SET[k % 4], seed=300 + k) for k in range(3)
    ]
    out = d / "noisy.toml"
    r = sbw("calibrate", *train, "--output", out, "--json")
    assert r.returncode == 0, r.stderr
    return {"dir": d, "train": train, "test": test, "file": out, "report": json.loads(r.stdout)}


def test_the_shipped_calibration_false_alarms_on_a_noisier_plant(noisy):
    cal, layout = default_calibration(), load_layout(None)
    from sbw_can.diag.replay import replay

    false = [replay(p, cal, layout)[0].state.diagnosis.name for p in noisy["test"]]
    assert sum(d != "NONE" for d in false) >= 2, false


def test_calibrated_on_its_own_logs_it_does_not(noisy):
    """The yaw-rate noise is measured (0.1 deg/s, within 5 %), the noise ratios scaled by
    (0.05 / 0.1)^2; the held-out log and three others stay NONE; only the 15 m/s bin has data."""
    r = noisy["report"]
    assert r["yaw_noise_deg_s"] == pytest.approx(0.10, rel=0.05)
    assert r["ratio2"] == pytest.approx(3e7 * (0.05 / r["yaw_noise_deg_s"]) ** 2, rel=1e-6)
    assert r["held_out_false_diagnoses"] == 0 and len(r["held_out"]) == 1
    assert [b["speed_m_s"] for b in r["bins"] if b["calibrated"]] == [15.0]
    for p in noisy["test"]:
        out = sbw("replay", p, "--calibration", noisy["file"], "--json")
        assert out.returncode == 0 and json.loads(out.stdout)["diagnosis"] == "NONE", out.stderr


@pytest.mark.parametrize(
    ("fault", "expect", "deadline_s", "least"),
    [("steer-angle-bias", "STEER_ANGLE_SENSOR", 0.020, 3), ("yaw-rate-bias", "YAW_RATE_SENSOR", 0.050, 3),
     ("current-sensor-bias", "MOTOR_OR_CURRENT_SENSOR", 0.080, 2)],
)  # fmt: skip
def test_the_calibrated_monitor_isolates_the_papers_faults(noisy, fault, expect, deadline_s, least):
    """Three onsets each. The current's bias is named once rho3 has crossed as well as
    rho1 (the signature rule; docs/isolation.md: 18 of 20 at 15 m/s on the plant, up to
    72 ms); otherwise it is FAULT_UNISOLATED, never another component."""
    named = 0
    for seed in range(3):
        onset = 5.0 + 0.8 * seed
        p = log(noisy["dir"] / f"{fault}-{seed}.log", speed_m_s=15.0, fault=fault, onset_s=onset,
                duration_s=onset + 2.0, seed=400 + seed)  # fmt: skip
        s = json.loads(sbw("replay", p, "--calibration", noisy["file"], "--json").stdout)
        assert s["diagnosis"] in (expect, "FAULT_UNISOLATED") and s["detection_time_s"] >= onset, s
        named += s["diagnosis"] == expect and s["detection_time_s"] - onset <= deadline_s
    assert named >= least


def test_a_speed_the_logs_did_not_cover_is_suspended(noisy):
    p = log(noisy["dir"] / "fast.log", speed_m_s=30.0, duration_s=5.0)
    out = sbw("replay", p, "--calibration", noisy["file"])
    assert out.returncode == 3 and "SUSPENDED" in out.stderr and "no data for" in out.stderr


def test_a_calibration_for_another_profile_is_refused(noisy, tmp_path):
    other = tmp_path / "other.toml"
    text = noisy["file"].read_text()
    other.write_text(text.replace('profile_fingerprint = "', 'profile_fingerprint = "0'))
    out = sbw("replay", noisy["test"][0], "--calibration", other)
    assert out.returncode == 2 and "was made for the profile" in out.stderr


def test_a_calibration_runs_the_variant_it_was_fitted_for(noisy, tmp_path):
    """Fitted for another variant than the default (--variant paper-rule), the file runs
    that one without being told: its test logs stay NONE, where the default variant's
    bundled thresholds (our own plant's) false-alarm on them (the first test). Another
    --variant with it is refused."""
    out = tmp_path / "paper-rule.toml"
    r = sbw("calibrate", *noisy["train"], "--variant", "paper-rule", "--output", out)
    assert r.returncode == 0, r.stderr
    for p in noisy["test"]:
        s = sbw("replay", p, "--calibration", out, "--json")
        assert s.returncode == 0, s.stderr
        assert (json.loads(s.stdout)["diagnosis"], json.loads(s.stdout)["variant"]) == ("NONE", "paper-rule")
    wrong = sbw("replay", noisy["test"][0], "--calibration", out, "--variant", "shipped")
    assert wrong.returncode == 2 and "was fitted for the variant 'paper-rule'" in wrong.stderr


def test_a_cusum_variant_is_whitened_on_the_vehicles_own_logs(noisy, tmp_path):
    """--variant cusum: the change detection's whitening and h are fitted on these logs (a
    noisier plant: not the bundled fit of our own), h at least the 10 h horizon's at the
    profile's step and a margin above the logs' peak g; the test logs replay NONE with it."""
    from sbw_can.sim.cusum import horizon_threshold
    from sbw_can.sim.params import load_settings

    out = tmp_path / "cusum.toml"
    r = sbw("calibrate", *noisy["train"], "--variant", "cusum", "--output", out, "--json")
    assert r.returncode == 0, r.stderr
    fit = json.loads(r.stdout)["cusum"]
    assert fit["h_theory"] == pytest.approx(horizon_threshold(1.0, 10.0, 0.005))
    for h, peak in zip(fit["h"], fit["peak"], strict=True):
        assert h >= max(fit["h_theory"], 1.25 * peak) - 1e-9
    written, bundled = load_settings(out)["cusum"]["cusum"], load_settings(None)["cusum"]["cusum"]
    assert written["ar_1"] != bundled["ar_1"] and written["h"] == pytest.approx(fit["h"], abs=1e-3)
    for p in noisy["test"]:
        s = json.loads(sbw("replay", p, "--calibration", out, "--json").stdout)
        assert (s["diagnosis"], s["variant"]) == ("NONE", "cusum")
    # settings without a fit yet (a user's copy made before it): calibrate makes one
    import os
    import re

    from sbw_can.sim.thresholds import bundled_settings_path

    bare = tmp_path / "bare.toml"
    text = bundled_settings_path().read_text()
    bare.write_text(re.sub(r"# BEGIN cusum\.cusum\n.*?# END cusum\.cusum\n", "", text, flags=re.S))
    assert "cusum" not in load_settings(bare).get("cusum", {})
    again = tmp_path / "again.toml"
    env = {**os.environ, "SBW_CAN_SETTINGS": str(bare)}
    r = sbw("calibrate", *noisy["train"], "--variant", "cusum", "--output", again, env=env)
    assert r.returncode == 0, r.stderr
    assert load_settings(again)["cusum"]["cusum"]["h"] == pytest.approx(fit["h"], abs=1e-3)


def one_vehicle_log(path, vehicle, **kw):
    """A log of one truth vehicle (`vehicle`, no draw of its own): the seed changes the
    driver and the noise only, as a vehicle's own fleet of logs does."""
    from sbw_can.sim.simulate import measurements

    sc = Scenario(**{"duration_s": 60.0, "mismatch": 0.0, **NOISY, **kw})
    write_log([measurements(sc, 0.005, nominal=vehicle)], load_layout(None), 0.005, path)
    return path


def test_a_slow_channel_is_fitted_on_the_vehicles_own_logs(tmp_path):
    """The shipped variant on eight fault-free minutes of one vehicle 5-8 % off the parameter
    file (a noisier plant too): the slow schedule is fitted over the bin the logs cover,
    NaN elsewhere; other logs of that vehicle replay NONE with it, and its steer-angle
    drift of 0.1 deg/s is named within 20 s, flagged slow in the status frame."""
    from sbw_can.sim.params import load_settings, load_vehicle

    vehicle = load_vehicle().scaled(
        m_kg=1.07, Iz_kg_m2=0.93, C_af_N_rad=0.92, C_ar_N_rad=1.08, t_p_m=1.06, J_w_kg_m2=0.94, k_m_N_m_A=1.05
    )
    train = [one_vehicle_log(tmp_path / f"t{k}.log", vehicle, speed_m_s=15.0, maneuver=NO_FAULT_SET[k % 4],
                             seed=500 + k) for k in range(8)]  # fmt: skip
    out = tmp_path / "slow.toml"
    r = sbw("calibrate", *train, "--output", out, "--json")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["slow"] is True and report["held_out_false_diagnoses"] == 0
    written, bundled = load_settings(out)["slow"]["shipped"], load_settings(None)["slow"]["shipped"]
    speeds = written["speeds_m_s"]
    fitted = [k for k, t in enumerate(written["rhob_deg_s"]) if not math.isnan(t)]
    assert len(fitted) == 2 and all(12.0 < speeds[k] < 17.5 for k in fitted)  # the 15 m/s bin, flat
    assert all(written["rho1_deg"][k] > 0 and written["gain3"][k] >= 0 for k in fitted)
    assert written["rhob_deg_s"][fitted[0]] != pytest.approx(bundled["rhob_deg_s"][4])
    for k in range(4):
        m = NO_FAULT_SET[k]
        p = one_vehicle_log(tmp_path / f"v{k}.log", vehicle, speed_m_s=15.0, maneuver=m, seed=600 + k)
        s = json.loads(sbw("replay", p, "--calibration", out, "--json").stdout)
        assert (s["diagnosis"], s["variant"]) == ("NONE", "shipped"), NO_FAULT_SET[k]
    drift = one_vehicle_log(tmp_path / "drift.log", vehicle, speed_m_s=15.0, fault="steer-angle-drift",
                            onset_s=10.0, seed=700)  # fmt: skip
    s = json.loads(sbw("replay", drift, "--calibration", out, "--json").stdout)
    assert (s["diagnosis"], s["slow"]) == ("STEER_ANGLE_SENSOR", True)
    assert s["detection_time_s"] - 10.0 <= 20.0


def test_too_short_too_quiet_and_a_single_log_are_refused(tmp_path):
    short = log(tmp_path / "short.log", speed_m_s=15.0, duration_s=5.0)
    quiet = [log(tmp_path / f"q{k}.log", speed_m_s=15.0, maneuver="straight", duration_s=30.0, seed=k)
             for k in range(2)]  # fmt: skip
    r = sbw("calibrate", short, quiet[0], "--output", tmp_path / "c.toml")
    assert r.returncode == 2 and "short.log: diagnosed (ACTIVE) for 4.0 s" in r.stderr
    r = sbw("calibrate", *quiet, "--output", tmp_path / "c.toml")
    assert r.returncode == 2 and "too quiet" in r.stderr
    r = sbw("calibrate", quiet[0], "--output", tmp_path / "c.toml")
    assert r.returncode == 2 and "at least two logs" in r.stderr
    assert not (tmp_path / "c.toml").exists()


def test_the_noise_estimate_against_known_noise():
    """White noise of 0.1 on a 0.4 Hz sine of amplitude 15 at 100 Hz, then quantised at
    0.05: sqrt(0.1^2 + 0.05^2 / 12), within 3 %."""
    rng = np.random.default_rng(1)
    t = np.arange(60_000) * 0.01
    x = 15.0 * np.sin(2 * math.pi * 0.4 * t) + rng.normal(0.0, 0.1, t.size)
    assert white_noise_rms(x) == pytest.approx(0.1, rel=0.03)
    q = np.round(x / 0.05) * 0.05
    assert white_noise_rms(q) == pytest.approx(math.hypot(0.1, 0.05 / math.sqrt(12)), rel=0.03)


def test_the_staircase_gives_each_grid_row_its_bins_values(cal):
    """Designed from a staircase, every grid row inside a covered bin reads that bin's
    thresholds; rows of an uncovered bin read NaN, where the core is SUSPENDED."""
    from sbw_can.sim.campaign import N_RES, THRESHOLD_SPEEDS_M_S, Thresholds

    speeds = THRESHOLD_SPEEDS_M_S
    nb = len(speeds)
    thr = Thresholds(speeds, np.arange(N_RES * nb, dtype=float).reshape(nb, N_RES) * 1e-3 + 1e-3,
                     np.full((nb, N_RES), 0.1), np.zeros((nb, 2)), 1.25)  # fmt: skip
    covered = np.array([b % 2 == 0 for b in range(nb)])
    edges = bin_edges(speeds, cal.v_min_m_s, cal.v_max_m_s)
    st = staircase(thr, edges, covered)
    grid = np.array(cal.speed_grid_m_s())
    rows = row_speeds(cal.speed_grid_m_s(), grid)
    assert np.array_equal(rows, grid)
    values = np.interp(grid, st.speeds, st.thr0[:, 0])
    which = np.searchsorted(edges[1:-1], grid)
    for k, b in enumerate(which):
        if covered[b]:
            assert values[k] == thr.thr0[b, 0]
        else:
            assert math.isnan(values[k])


def test_the_core_is_suspended_where_its_thresholds_are_nan(cal):
    import dataclasses

    grid = np.array(cal.speed_grid_m_s())
    holes = tuple(math.nan if 10 < v < 20 else t for v, t in zip(grid, cal.threshold1_rad, strict=True))
    same = lambda values: tuple(math.nan if 10 < v < 20 else t for v, t in zip(grid, values, strict=True))  # noqa: E731
    gappy = dataclasses.replace(
        cal, threshold1_rad=holes, threshold2_rad=same(cal.threshold2_rad),
        threshold_gain1=same(cal.threshold_gain1), threshold_gain2=same(cal.threshold_gain2),
        threshold3_rad=same(cal.threshold3_rad), threshold_gain3=same(cal.threshold_gain3),
        threshold_b_rad_s=same(cal.threshold_b_rad_s), threshold_gain_b=same(cal.threshold_gain_b),
    )  # fmt: skip
    n = 400
    for v, status in ((15.0, fm.Status.SUSPENDED), (25.0, fm.Status.ACTIVE)):
        tr = fm.run(gappy, fm.State(), np.zeros(n), np.zeros(n), np.zeros(n), np.full(n, v), np.zeros(n))
        assert fm.Status(int(tr.status[-1])) is status

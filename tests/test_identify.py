"""`sbw-can identify` where the truth is known: candump logs of the truth plants, read back
through a profile whose vehicle file is 30 % off in every unknown parameter (issue 14).

The truth plants' tyres here are linear (friction coefficient 1000): with saturating tyres
the identification returns the linear model that fits the driving best, an effective
stiffness below the small-slip one (docs/identify.md), and the truth of a linear model
would not be known. Everything else is the plants' own: Coulomb friction, sensor noise,
quantisation and each message's cycle on the bus."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sbw_can.sim import eps, plant
from sbw_can.sim.emulator import write_log
from sbw_can.sim.params import bundled_vehicle_path, load_vehicle, vehicle_toml
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.stream import PlantStream
from sbw_can.sim.vehicle_campaign import PROFILES, off_params, profile_with

REPO = Path(__file__).resolve().parents[1]
T_S = 0.005
RUNS = [("slalom", 6.5), ("slalom-1hz", 12.0), ("lane-change", 20.0), ("constant-radius", 30.0),
        ("slalom", 9.0), ("lane-change", 15.0), ("slalom-1hz", 25.0)]  # fmt: skip


def sbw(*args):
    return subprocess.run([sys.executable, "-m", "sbw_can", *map(str, args)], capture_output=True, text=True)


def _truth_value(p, name: str) -> float:
    return p.C3_N_m_rad if name == "C3_N_m_rad" else getattr(p, name)


def _logs(tmp: Path, kind: str, runs, monkeypatch) -> tuple[list[Path], Path, object]:
    """Fault-free logs of the truth (the bundled file, no spread) in the kind's profile, and
    that profile with a vehicle file OFF from the truth."""
    truth = load_vehicle(bundled_vehicle_path(kind))
    (tmp / "off.toml").write_text(vehicle_toml(off_params(kind), {}, "30 % off the truth"))
    profile_path = profile_with(PROFILES[kind], tmp / "off.toml", tmp / "profile.toml")
    from sbw_can.bus.profile import load_profile

    profile = load_profile(profile_path)
    monkeypatch.setattr(eps, "DEFAULT_EPS", dataclasses.replace(eps.DEFAULT_EPS, mu=1000.0))
    linear = dataclasses.replace(plant.DEFAULT_EXTRAS, mu=1000.0)
    logs = []
    for k, (maneuver, speed) in enumerate(runs):
        sc = Scenario(maneuver=maneuver, speed_m_s=speed, duration_s=30.0, mismatch=0.0, seed=600 + k,
                      lat_accel_m_s2=2.0)  # fmt: skip
        run = PlantStream(sc, T_S, truth, linear)
        path = tmp / f"{kind}{k}.log"
        write_log(run.pieces(), profile.layout(), T_S, path, profile=profile)
        logs.append(path)
    return logs, profile_path, truth


@pytest.mark.parametrize("kind", ["sbw", "eps"])
def test_identify_recovers_the_truth_within_its_intervals(kind, tmp_path, monkeypatch):
    logs, profile, truth = _logs(tmp_path, kind, RUNS, monkeypatch)
    out = sbw("identify", *logs, "--profile", profile, "--output", tmp_path / "id.toml", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    est = {e["name"]: e for e in report["estimates"]}
    assert est["C_af_N_rad"]["used"] and est["C_ar_N_rad"]["used"] and est["C3_N_m_rad"]["used"]
    # with a driver's torque the balance has its scale: the effort's torque per ampere too
    # (without it the balance's scale, held by construction, is no estimate)
    assert ("torque_per_amp_N_m_A" in est and est["torque_per_amp_N_m_A"]["used"]) == (kind == "eps")
    for e in report["estimates"]:
        if e["used"]:
            assert abs(e["value"] - _truth_value(truth, e["name"])) <= e["ci95_half_width"], e
    # what the logs do not excite is held and said: on steer-by-wire, where the position loop
    # makes the angle smooth, the inertia's term is 2 % of the balance's
    assert est["J_w_kg_m2"]["used"] == (kind == "eps")
    for e in report["estimates"]:
        assert e["used"] or (e["why_held"] and any(e["name"] in w for w in report["warnings"]))
    quality = report["held_out_quality"]
    assert quality["yaw_sim_r2"] > 0.999 and quality["yaw_step_r2"] > 0.5 and quality["steer_step_r2"] > 0
    written = load_vehicle(tmp_path / "id.toml")
    assert written.C_af_N_rad == pytest.approx(est["C_af_N_rad"]["value"])
    assert written.m_kg == truth.m_kg and written.a_m == truth.a_m  # what is known stays
    if kind == "eps":
        assert written.torque_per_amp_N_m_A == pytest.approx(est["torque_per_amp_N_m_A"]["value"])


def test_identify_warns_and_holds_on_straight_driving(tmp_path, monkeypatch):
    """Straight driving tells nothing of the cornering stiffnesses: said, and the file's kept."""
    logs, profile, _ = _logs(tmp_path, "sbw", [("straight", 15.0), ("straight", 25.0)], monkeypatch)
    out = sbw("identify", *logs, "--profile", profile, "--output", tmp_path / "id.toml", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["estimates"] == [] and any("hardly steer" in w for w in report["warnings"])
    assert load_vehicle(tmp_path / "id.toml") == load_vehicle(tmp_path / "off.toml")


def test_identify_refuses_what_it_cannot_read(tmp_path):
    out = sbw("identify", tmp_path / "none.log", "--output", tmp_path / "id.toml")
    assert out.returncode == 2 and "no such file" in out.stderr
    bad = tmp_path / "bad.log"
    bad.write_text("this is no candump log\n")
    out = sbw("identify", bad, "--output", tmp_path / "id.toml")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert not (tmp_path / "id.toml").exists()

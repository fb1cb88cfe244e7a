"""Issue 14's targets the way a user reaches them, one vehicle at a time: fault-free logs of
that vehicle on the bus, `sbw-can identify` from a parameter file 30 % off, `sbw-can
calibrate` on the same logs with the identified file; then that vehicle's faults and its
fault-free manoeuvre set on the calibration made. Each vehicle is a truth drawn within the
design's +-10 % spread about the bundled file, one per validation seed.

Nothing of the truth reaches the calibration but what the logs carry: the parameter file
the monitor runs on is identify's, its thresholds calibrate's (scripts/targets.py
--identified prints the tables)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

from sbw_can.bus.profile import load_profile
from sbw_can.sim.campaign import onset_for
from sbw_can.sim.params import bundled_vehicle_path, load_vehicle, vehicle_toml
from sbw_can.sim.scenario import NO_FAULT_SET, Scenario

REPO = Path(__file__).resolve().parents[2]
PROFILES = {"sbw": REPO / "profiles" / "sbw.toml", "eps": REPO / "profiles" / "eps.toml"}
# what the user does not know: each off by 30 % in the file identify starts from
OFF = {
    "C_af_N_rad": 1.3,
    "C_ar_N_rad": 0.7,
    "J_w_kg_m2": 1.3,
    "b_w_N_m_s_rad": 0.7,
    "t_p_m": 1.3,
    "t_m_m": 1.3,
}
LOG_SEED = 5000  # the user's logs: seeds LOG_SEED + 100 v + k, never a validation run's
N_LOGS = 20
LOG_S = 60.0
# a user's driving holds straight stretches too: without them the thresholds' low-excitation
# part (thr0) is set on the few seconds between lane changes, and missed the noise's tail
MANEUVERS = ("slalom", "slalom-1hz", "lane-change", "constant-radius", "straight")
ID_SPEEDS_M_S = (9.0, 22.0)  # beside the target speeds: the boost's change with speed


def _sbw(*args: object) -> dict:
    """Run an sbw-can command (on the bundled settings, as a user starts); its --json report."""
    from sbw_can.sim.calibration import SETTINGS_ENV

    argv = [sys.executable, "-m", "sbw_can", *map(str, args), "--json"]
    env = {k: v for k, v in os.environ.items() if k != SETTINGS_ENV}
    out = subprocess.run(argv, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"sbw-can {args[0]}: {out.stderr.strip()}")
    return json.loads(out.stdout)


def off_params(kind: str):
    """The bundled file of a vehicle kind with every unknown OFF (and, where the driver's
    torque gives the balance its scale, the effort's torque per ampere too)."""
    more = {"k_m_N_m_A": 0.7} if kind == "eps" else {}
    return load_vehicle(bundled_vehicle_path(kind)).scaled(**OFF, **more)


def profile_with(base: Path, vehicle: Path, to: Path) -> Path:
    """The kind's profile with its DBC named absolutely and `vehicle` as its parameter file."""
    text = base.read_text().replace('dbc = "../dbc/sbw.dbc"', f'dbc = "{REPO / "dbc" / "sbw.dbc"}"')
    for line in text.splitlines():
        if line.startswith("vehicle = "):
            text = text.replace(line, f'vehicle = "{vehicle}"')
    to.write_text(text)
    return to


def _user_logs(work: Path, kind: str, vehicle: int, speeds: tuple[float, ...]) -> list[Path]:
    """The vehicle's fault-free logs on its bus: every manoeuvre at each speed in turn."""
    from sbw_can.sim.emulator import write_log
    from sbw_can.sim.stream import PlantStream

    profile = load_profile(profile_with(PROFILES[kind], bundled_vehicle_path(kind), work / "bus.toml"))
    nominal = load_vehicle(bundled_vehicle_path(kind))
    out = []
    for k in range(N_LOGS):
        speed = speeds[(k // len(MANEUVERS)) % len(speeds)]
        sc = Scenario(maneuver=MANEUVERS[k % len(MANEUVERS)], speed_m_s=speed,
                      duration_s=LOG_S, seed=LOG_SEED + 100 * vehicle + k, vehicle_seed=vehicle)  # fmt: skip
        path = work / f"free{k}.log"
        write_log(PlantStream(sc, profile.step_s, nominal).pieces(), profile.layout(), profile.step_s, path,
                  profile=profile)  # fmt: skip
        out.append(path)
    return out


def one_vehicle(args: tuple) -> dict:
    """The whole workflow on vehicle `vehicle`: logs, identify, calibrate, then its runs."""
    kind, vehicle, faults, speeds, margin, variant = args
    from sbw_can.sim.calibration import SETTINGS_ENV, default_calibration
    from sbw_can.sim.simulate import run_scenario

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        off = work / "off-params.toml"
        off.write_text(vehicle_toml(off_params(kind), {}, ""))
        logs = _user_logs(work, kind, vehicle, tuple(speeds) + ID_SPEEDS_M_S)
        ident = _sbw("identify", *logs, "--profile", profile_with(PROFILES[kind], off, work / "off.toml"),
                     "--output", work / "params.toml")  # fmt: skip
        profile = profile_with(PROFILES[kind], work / "params.toml", work / "identified.toml")
        more = ("--margin", margin) if margin is not None else ()
        cal = _sbw("calibrate", *logs, "--profile", profile, "--output", work / "cal.toml", *more)
        os.environ[SETTINGS_ENV] = str(work / "cal.toml")
        calibration = default_calibration(variant, work / "params.toml", load_profile(profile).step_s)
    nominal = load_vehicle(bundled_vehicle_path(kind))
    runs = []
    for j, fault in enumerate(faults):  # onsets spread over a slalom period across vehicles
        for v in speeds:
            sc = Scenario(fault=fault, speed_m_s=v, seed=vehicle, vehicle_seed=vehicle,
                          onset_s=onset_for((vehicle + j) % 20, 20))  # fmt: skip
            runs.append(_row(run_scenario(sc, calibration, nominal).summary()))
    clean = [_row(run_scenario(Scenario(speed_m_s=v, maneuver=m, duration_s=60.0, seed=vehicle,
                                        vehicle_seed=vehicle), calibration, nominal).summary())
             for v in speeds for m in NO_FAULT_SET]  # fmt: skip
    estimates = {e["name"]: (e["value"], e["ci95_half_width"], e["used"]) for e in ident["estimates"]}
    return {"vehicle": vehicle, "estimates": estimates, "identify_s": ident["seconds"], "runs": runs,
            "clean": clean, "calibrated_bins": sum(b["calibrated"] for b in cal["bins"])}  # fmt: skip


def _row(s: dict) -> dict:
    return {
        k: s[k] for k in ("fault", "speed_m_s", "maneuver", "diagnosis", "detection_delay_s", "false_alarm")
    }


def campaign(kind: str, vehicles, faults, speeds, margin: float | None = None, variant: str | None = None):
    """one_vehicle over the vehicles, on the machine's cores."""
    jobs = [(kind, v, tuple(faults), tuple(speeds), margin, variant) for v in vehicles]
    with ProcessPoolExecutor(os.cpu_count() or 1, mp_context=get_context("spawn")) as ex:
        return list(ex.map(one_vehicle, jobs))

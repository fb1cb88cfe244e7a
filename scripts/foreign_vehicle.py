"""Issue 12's first target: the synthetic foreign vehicle, end to end through the command line.

tests/data/foreign.toml (other IDs, Motorola layouts, rad, rad/s, km/h, an 80 Hz angle,
50 Hz torque, 100 Hz yaw rate, 40 Hz speed, Toyota checksums, no E2E; steps of 12.5 ms):
the emulator writes fault-free 60 s logs in that layout (15 and 30 m/s, the manoeuvre
set); `sbw-can calibrate` on 10 of them; 10 others at each speed are replayed clean (false
diagnoses counted), then each gets the paper's sensor faults written into its frames by
`sbw-can inject` (1 deg steer angle, 2.8 deg/s yaw rate, 5 A of current as the torque it
gives) and is replayed: isolated, by when, against the issue-2 deadlines plus one period
of the faulty signal's message. Prints a table and one JSON line.

    python scripts/foreign_vehicle.py [--logs 10] [--workdir DIR] [--profile P]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from sbw_can.bus.profile import load_profile
from sbw_can.sim.calibration import default_calibration
from sbw_can.sim.emulator import run_pieces, write_log
from sbw_can.sim.params import load_vehicle
from sbw_can.sim.scenario import NO_FAULT_SET, Scenario

PROFILE = Path(__file__).resolve().parents[1] / "tests" / "data" / "foreign.toml"
SPEEDS = (15.0, 30.0)
DURATION_S = 60.0
# fault: (quantity, magnitude in the paper's units, issue-2 deadline s, expected diagnosis)
FAULTS = {
    "steer-angle-bias": ("steer_angle", 1.0, 0.020, "STEER_ANGLE_SENSOR"),
    "yaw-rate-bias": ("yaw_rate", 2.8, 0.050, "YAW_RATE_SENSOR"),
    "current-sensor-bias": ("actuator", 5.0, 0.060, "MOTOR_OR_CURRENT_SENSOR"),
}


def sbw(*args: str | Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "sbw_can", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True)


def emulate(path: Path, speed: float, maneuver: str, seed: int, T_s: float) -> Path:
    profile = load_profile(PROFILE)  # one per thread: cantools objects are not shared
    sc = Scenario(speed_m_s=speed, maneuver=maneuver, duration_s=DURATION_S, seed=seed)
    write_log(run_pieces(sc, T_s), profile.layout(), T_s, path, "can1", profile=profile)
    return path


def replay(log: Path, cal: Path) -> dict:
    out = sbw("replay", log, "--profile", PROFILE, "--calibration", cal, "--json")
    if out.returncode not in (0, 3):
        raise RuntimeError(f"replay {log}: {out.stderr}")
    return json.loads(out.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", type=int, default=10, help="calibration logs, and test logs per speed")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--profile", type=Path, default=None, help="another profile (default the test vehicle's)")
    args = ap.parse_args()
    global PROFILE
    PROFILE = args.profile or PROFILE
    t0 = time.perf_counter()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="foreign-"))
    work.mkdir(parents=True, exist_ok=True)
    profile = load_profile(PROFILE)
    T_s = default_calibration().T_s_s  # the plant's step; frames at the profile's own rates
    per_amp = load_vehicle(profile.vehicle_path).torque_per_amp_N_m_A
    n = args.logs
    jobs = [(work / f"cal-{k}.log", SPEEDS[k % 2], NO_FAULT_SET[(k // 2) % 4], 4000 + k) for k in range(n)]
    jobs += [(work / f"test-{v:g}-{k}.log", v, NO_FAULT_SET[k % 4], 5000 + 100 * int(v) + k)
             for v in SPEEDS for k in range(n)]  # fmt: skip
    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        logs = list(pool.map(lambda j: emulate(*j, T_s), jobs))
    cal_logs, test_logs = logs[:n], logs[n:]
    cal = work / "foreign-cal.toml"
    out = sbw("calibrate", *cal_logs, "--profile", PROFILE, "--output", cal, "--json")
    if out.returncode:
        raise SystemExit(f"calibrate failed: {out.stderr}")
    report = json.loads(out.stdout)
    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        clean = list(pool.map(lambda p: replay(p, cal), test_logs))
    false_clean = [str(p) for p, s in zip(test_logs, clean, strict=True) if s["diagnosis"] != "NONE"]

    def faulty(item: tuple[str, Path, int]) -> tuple[str, float, dict]:
        fault, log, k = item
        quantity, mag, _, _ = FAULTS[fault]
        magnitude = mag * per_amp if profile.quantities[quantity].kind == "torque" else mag
        onset = 20.0 + 3.7 * k  # spread over the manoeuvres' phases
        bad = log.with_name(f"{log.stem}-{fault}.log")
        r = sbw("inject", log, "--profile", PROFILE, "--fault", fault, "--magnitude", f"{magnitude:g}",
                "--onset", f"{onset:g}", "--output", bad)  # fmt: skip
        if r.returncode:
            raise RuntimeError(f"inject {log}: {r.stderr}")
        s = replay(bad, cal)
        bad.unlink()
        return fault, onset, s

    items = [(f, log, k % n) for f in FAULTS for k, log in enumerate(test_logs)]
    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:
        results = list(pool.map(faulty, items))
    table: dict[str, dict[str, dict]] = {}
    for (fault, log, _), (_, onset, s) in zip(items, results, strict=True):
        quantity, _, deadline, expect = FAULTS[fault]
        period = profile.messages[profile.quantities[quantity].message].cycle_s
        speed = "15" if "-15-" in log.name else "30"
        zero = {"in_time": 0, "worst_delay_s": None, "late": 0, "wrong": 0, "false": 0, "none": 0}
        row = table.setdefault(fault, {}).setdefault(speed, zero)
        t = s["detection_time_s"]
        delay = None if t is None else t - onset  # the emulated logs begin at t = 0
        if t is None:
            row["none"] += 1
        elif delay < 0:
            row["false"] += 1
        elif s["diagnosis"] != expect:
            row["wrong"] += 1
        elif delay <= deadline + period:
            row["in_time"] += 1
            row["worst_delay_s"] = max(row["worst_delay_s"] or 0.0, delay)
        else:
            row["late"] += 1
    print(f"profile {profile.name}: steps {profile.step_s * 1e3:g} ms")
    print(f"calibrated on {n} fault-free {DURATION_S:g} s logs (held out inside: "
          f"{report['held_out_false_diagnoses']} false of {len(report['held_out'])}); yaw-rate noise "
          f"{report['yaw_noise_deg_s']:.3f} deg/s")  # fmt: skip
    for b in report["bins"]:
        if b["calibrated"]:
            print(f"  bin {b['speed_m_s']:g} m/s: {b['active_s']:.0f} s, rho1 {b['rho1_deg']:.3f} + "
                  f"{b['gain1']:.3f} E, rho2 {b['rho2_deg']:.3f} + {b['gain2']:.3f} E deg")  # fmt: skip
    print(f"{len(test_logs)} other fault-free logs replayed: {len(false_clean)} false diagnoses")
    print("faults injected into them (inject), isolated within the deadline + one input period:")
    for fault, speeds in table.items():
        _, mag, deadline, _ = FAULTS[fault]
        cells = []
        for v, r in sorted(speeds.items()):
            worst = "-" if r["worst_delay_s"] is None else f"{1e3 * r['worst_delay_s']:.1f} ms"
            rest = ", ".join(f"{r[k]} {k}" for k in ("late", "wrong", "false", "none") if r[k])
            cells.append(f"{v} m/s {r['in_time']}/{n} (worst {worst}{'; ' + rest if rest else ''})")
        print(f"  {fault:>24s} {mag:g}: " + ";  ".join(cells))
    print(f"took {time.perf_counter() - t0:.0f} s")
    print(json.dumps({"false_clean": false_clean, "held_out": report["held_out"], "faults": table,
                      "logs": n}))  # fmt: skip


if __name__ == "__main__":
    main()

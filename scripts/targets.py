"""Measure the diagnostic core against the targets of the core issue and print them.

At 6.5, 15 and 30 m/s, 20 validation seeds each (never used to set thresholds),
random +-10 % mismatch, onset phase varied over a slalom period:
  1 deg steer-angle bias       -> STEER_ANGLE_SENSOR       <= 20 ms
  2.8 deg/s yaw-rate bias      -> YAW_RATE_SENSOR          <= 50 ms
  5 A current-sensor bias      -> MOTOR_OR_CURRENT_SENSOR  <= 60 ms
  50 % motor-constant drop     -> MOTOR_OR_CURRENT_SENSOR  <= 60 ms (current flowing at onset)
and no fault over the manoeuvre set, 60 s each: never a diagnosis.

With --identified the vehicle is reached as a user reaches a new one (issue 14,
sbw_can.sim.vehicle_campaign): fault-free logs of the truth plant, `sbw-can identify` from a
parameter file 30 % off, `sbw-can calibrate` on logs with its result; then the same table
on that calibration, for the steer-by-wire plant or (--vehicle eps) the EPS plant, whose
actuator effort is the assist motor's current (5 A of it: the Corvette's 5 A at the wheels).

Usage: python scripts/targets.py [--variant shipped|paper] [--seeds 20] [--json]
       python scripts/targets.py --identified [--vehicle sbw|eps] [--seeds 20] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

from sbw_can.sim.campaign import EXPECTED, VAL_SEEDS, calibration_for, fault_runs, pool_map, shipped_choice
from sbw_can.sim.scenario import NO_FAULT_SET, Scenario
from sbw_can.sim.simulate import run_scenario

DEADLINE_S = {
    "steer-angle-bias": 0.020,
    "yaw-rate-bias": 0.050,
    "current-sensor-bias": 0.060,
    "motor-constant-drop": 0.060,
}
SPEEDS = (6.5, 15.0, 30.0)


def _false_alarm_job(args):
    choice, sc = args
    s = run_scenario(sc, calibration_for(choice)).summary()
    return s["false_alarm"]


def _cell(
    fault: str, v: float, expected: str, runs: list[tuple[str, bool, float | None]]
) -> tuple[dict, str]:
    """One row of the table from (diagnosis, false alarm, delay) per run: its record and line."""
    good = [delay for diag, false_alarm, delay in runs if diag == expected and not false_alarm]
    delays = [d for d in good if d is not None]
    timely = [d for d in delays if d <= DEADLINE_S[fault] + 1e-9]
    other: dict[str, int] = {}
    for diag, _, _ in runs:
        if diag != expected:
            other[diag] = other.get(diag, 0) + 1
    worst = max(delays) if delays else None
    cell = {
        "correct": len(good),
        "in_time": len(timely),
        "runs": len(runs),
        "worst_delay_s": worst,
        "other": other,
    }
    wd = f"{1000 * worst:.0f} ms" if worst is not None else "-"
    n = len(runs)
    line = f"{fault:>22s} {v:6.1f} {len(good):>4d}/{n:<4d} {len(timely):>4d}/{n:<4d} {wd:>12s}  {other or ''}"
    return cell, line


def _no_fault_line(report: dict, v: float) -> str:
    cells = report["no_fault"][str(v)]
    return "  ".join(f"{m} {cells[m]['false_alarms']}/{cells[m]['runs']}" for m in NO_FAULT_SET)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", default=None)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--identified", action="store_true", help="identify and calibrate from logs first")
    ap.add_argument("--vehicle", choices=("sbw", "eps"), default="sbw", help="with --identified")
    ap.add_argument("--margin", type=float, default=None, help="with --identified: calibrate's margin")
    args = ap.parse_args()
    if args.identified:
        identified(args)
        return
    choice = shipped_choice(args.variant)
    seeds = tuple(VAL_SEEDS)[: args.seeds]
    t0 = time.perf_counter()
    report: dict = {"variant": choice.variant, "seeds": len(seeds), "faults": {}, "no_fault": {}}
    print(
        f"variant {choice.variant}: ratio2 {choice.ratio2:g}, window {choice.isolation_window_steps} steps, "
        f"{len(seeds)} validation seeds"
    )
    print(
        f"{'fault':>22s} {'speed':>6s} {'correct':>9s} {'in time':>9s} {'worst delay':>12s}  other diagnoses"
    )
    for fault, expected in EXPECTED.items():
        runs = fault_runs(choice, fault, SPEEDS, seeds)
        for v in SPEEDS:
            mine = [r for r in runs if r.speed_m_s == v]
            cell, line = _cell(fault, v, expected, [(r.diagnosis, r.false_alarm, r.delay_s) for r in mine])
            cell["rho1_crossed"] = rho1_crossed = sum(r.rho1_crossed for r in mine)
            report["faults"].setdefault(fault, {})[str(v)] = cell
            print(line + (f"  (rho1 crossed in {rho1_crossed})" if fault == "yaw-rate-bias" else ""))
    jobs = [
        (choice, Scenario(fault="none", speed_m_s=v, maneuver=m, duration_s=60.0, seed=s))
        for v in SPEEDS
        for m in NO_FAULT_SET
        for s in seeds
    ]
    alarms = pool_map(_false_alarm_job, jobs)
    k = 0
    for v in SPEEDS:
        for m in NO_FAULT_SET:
            n = sum(alarms[k : k + len(seeds)])
            k += len(seeds)
            report["no_fault"].setdefault(str(v), {})[m] = {"false_alarms": int(n), "runs": len(seeds)}
    print("no fault, 60 s each (false alarms / runs):")
    for v in SPEEDS:
        print(f"  {v:5.1f} m/s: {_no_fault_line(report, v)}")
    report["seconds"] = round(time.perf_counter() - t0, 1)
    print(f"took {report['seconds']} s")
    if args.json:
        print(json.dumps(report))


def identified(args) -> None:
    """The table on vehicles each reached by identify and calibrate (vehicle_campaign)."""
    from sbw_can.sim.vehicle_campaign import campaign

    t0 = time.perf_counter()
    speeds = SPEEDS if args.vehicle == "sbw" else (15.0, 30.0)
    faults = dict(EXPECTED) if args.vehicle == "sbw" else {
        f: EXPECTED[f] for f in ("steer-angle-bias", "yaw-rate-bias", "current-sensor-bias")}  # fmt: skip
    seeds = tuple(VAL_SEEDS)[: args.seeds]
    per_vehicle = campaign(args.vehicle, seeds, faults, speeds, args.margin, args.variant)
    runs = [r for pv in per_vehicle for r in pv["runs"]]
    clean = [r for pv in per_vehicle for r in pv["clean"]]
    slowest = max(pv["identify_s"] for pv in per_vehicle)
    print(f"{args.vehicle}: {len(seeds)} vehicles, each identified from a file 30 % off on its own 20 "
          f"fault-free logs and calibrated on them (identify: {slowest:.1f} s at most)")  # fmt: skip
    names = sorted({n for pv in per_vehicle for n in pv["estimates"]})
    for n in names:
        used = [pv["estimates"][n] for pv in per_vehicle if n in pv["estimates"] and pv["estimates"][n][2]]
        vals = [u[0] for u in used]
        span = f"{min(vals):.4g}-{max(vals):.4g}" if vals else "-"
        print(f"  {n:>22s}: fit on {len(used)}/{len(per_vehicle)} vehicles, {span}")
    report: dict = {"vehicle": args.vehicle, "per_vehicle": per_vehicle, "faults": {}, "no_fault": {}}
    print(
        f"{'fault':>22s} {'speed':>6s} {'correct':>9s} {'in time':>9s} {'worst delay':>12s}  other diagnoses"
    )
    for fault, expected in faults.items():
        for v in speeds:
            mine = [(r["diagnosis"], r["false_alarm"], r["detection_delay_s"])
                    for r in runs if r["fault"] == fault and r["speed_m_s"] == v]  # fmt: skip
            cell, line = _cell(fault, v, expected, mine)
            report["faults"].setdefault(fault, {})[str(v)] = cell
            print(line)
    for v in speeds:
        for m in NO_FAULT_SET:
            mine = [r for r in clean if r["speed_m_s"] == v and r["maneuver"] == m]
            n = sum(r["diagnosis"] != "NONE" for r in mine)  # no fault: any diagnosis is false
            report["no_fault"].setdefault(str(v), {})[m] = {"false_alarms": n, "runs": len(mine)}
        print(f"  no fault {v:5.1f} m/s: {_no_fault_line(report, v)}")
    report["seconds"] = round(time.perf_counter() - t0, 1)
    print(f"took {report['seconds']} s")
    if args.json:
        print(json.dumps(report))


if __name__ == "__main__":
    main()

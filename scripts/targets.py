"""Measure the diagnostic core against the targets of the core issue and print them.

At 6.5, 15 and 30 m/s, 20 validation seeds each (never used to set thresholds),
random +-10 % mismatch, onset phase varied over a slalom period:
  1 deg steer-angle bias       -> STEER_ANGLE_SENSOR       <= 20 ms
  2.8 deg/s yaw-rate bias      -> YAW_RATE_SENSOR          <= 50 ms
  5 A current-sensor bias      -> MOTOR_OR_CURRENT_SENSOR  <= 60 ms
  50 % motor-constant drop     -> MOTOR_OR_CURRENT_SENSOR  <= 60 ms (current flowing at onset)
and no fault over the manoeuvre set, 60 s each: never a diagnosis.

Usage: python scripts/targets.py [--variant shipped|paper] [--seeds 20] [--json]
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", default=None)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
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
            good = [r for r in mine if r.diagnosis == expected and not r.false_alarm]
            timely = [r for r in good if r.delay_s is not None and r.delay_s <= DEADLINE_S[fault] + 1e-9]
            delays = [r.delay_s for r in good if r.delay_s is not None]
            other: dict[str, int] = {}
            for r in mine:
                if r.diagnosis != expected:
                    other[r.diagnosis] = other.get(r.diagnosis, 0) + 1
            worst = max(delays) if delays else None
            rho1_crossed = sum(r.rho1_crossed for r in mine)
            report["faults"].setdefault(fault, {})[str(v)] = {
                "correct": len(good),
                "in_time": len(timely),
                "runs": len(mine),
                "worst_delay_s": worst,
                "other": other,
                "rho1_crossed": rho1_crossed,
            }
            wd = f"{1000 * worst:.0f} ms" if worst is not None else "-"
            print(
                f"{fault:>22s} {v:6.1f} {len(good):>4d}/{len(mine):<4d} {len(timely):>4d}/{len(mine):<4d}"
                f" {wd:>12s}  {other or ''}"
                + (f"  (rho1 crossed in {rho1_crossed})" if fault == "yaw-rate-bias" else "")
            )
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
        cells = "  ".join(
            f"{m} {report['no_fault'][str(v)][m]['false_alarms']}/{len(seeds)}" for m in NO_FAULT_SET
        )
        print(f"  {v:5.1f} m/s: {cells}")
    report["seconds"] = round(time.perf_counter() - t0, 1)
    print(f"took {report['seconds']} s")
    if args.json:
        print(json.dumps(report))


if __name__ == "__main__":
    main()

"""Issue 12's second target: a plant with twice the yaw-rate and steer-angle sensor noise.

Fault-free 60 s logs of that plant (the emulator, at 15 and 30 m/s over the manoeuvre
set) replayed with the shipped calibration count false diagnoses; `sbw-can calibrate` on
10 of them, and the replay of 10 others with the file it wrote count them again; then the
paper's faults on the noisy plant, isolated or not with each calibration, against the
issue-2 deadlines. Prints a table and one JSON line.

    python scripts/calibrate_noisy.py [--seeds 20] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from sbw_can.bus.contract import load_layout
from sbw_can.diag.replay import replay
from sbw_can.sim.calibration import SETTINGS_ENV, default_calibration
from sbw_can.sim.campaign import current_flowing_onset, onset_for, shipped_choice
from sbw_can.sim.emulator import run_pieces, write_log
from sbw_can.sim.scenario import NO_FAULT_SET, Scenario

NOISE = {"yaw_noise_deg_s": 0.10, "steer_noise_deg": 0.02}  # twice the plant's 0.05 deg/s, 0.01 deg
SPEEDS = (15.0, 30.0)
DEADLINE_S = {"steer-angle-bias": 0.020, "yaw-rate-bias": 0.050, "current-sensor-bias": 0.060,
              "motor-constant-drop": 0.060}  # fmt: skip
MOTOR = "MOTOR_OR_CURRENT_SENSOR"
EXPECT = {"steer-angle-bias": "STEER_ANGLE_SENSOR", "yaw-rate-bias": "YAW_RATE_SENSOR",
          "current-sensor-bias": MOTOR, "motor-constant-drop": MOTOR}  # fmt: skip


def log_of(sc: Scenario, path: Path, T_s: float) -> Path:
    write_log(run_pieces(sc, T_s), load_layout(None), T_s, path)
    return path


def fault_free(workdir: Path, first_seed: int, n: int, T_s: float) -> list[Path]:
    """n fault-free 60 s logs: the speeds alternate, the manoeuvres rotate."""
    out = []
    for k in range(n):
        sc = Scenario(speed_m_s=SPEEDS[k % 2], maneuver=NO_FAULT_SET[(k // 2) % len(NO_FAULT_SET)],
                      duration_s=60.0, seed=first_seed + k, **NOISE)  # fmt: skip
        out.append(log_of(sc, workdir / f"free-{first_seed + k}.log", T_s))
    return out


def false_diagnoses(logs: list[Path], cal) -> int:
    layout = load_layout(None)
    return sum(replay(p, cal, layout)[0].state.diagnosis.name != "NONE" for p in logs)


def faults(workdir: Path, seeds: int, cal, T_s: float) -> dict[str, dict[float, dict]]:
    """Per fault and speed: runs isolated within the deadline and their worst delay, runs
    isolated late, runs read as another component, runs with no diagnosis."""
    layout = load_layout(None)
    out: dict[str, dict[float, dict]] = {}
    for fault in DEADLINE_S:
        out[fault] = {}
        for v in SPEEDS:
            ok, late, wrong, false, worst = 0, 0, 0, 0, None
            for j in range(seeds):
                sc = Scenario(fault=fault, speed_m_s=v, onset_s=onset_for(j, seeds), duration_s=9.5,
                              seed=1000 + j, **NOISE)  # fmt: skip
                if fault == "motor-constant-drop":  # as scripts/targets.py: with current flowing
                    sc = replace(sc, onset_s=current_flowing_onset(sc, shipped_choice(), j, seeds))
                onset = sc.onset_s
                path = log_of(sc, workdir / f"{fault}-{v:g}-{j}.log", T_s)
                engine, _, _ = replay(path, cal, layout)
                first = engine.first_diagnosis
                if first is not None and first.t_s < onset:
                    false += 1
                elif first is not None and first.diagnosis.name == EXPECT[fault]:
                    delay = first.t_s - onset
                    if 0.0 <= delay <= DEADLINE_S[fault]:
                        ok += 1
                        worst = delay if worst is None else max(worst, delay)
                    else:
                        late += 1
                elif first is not None:
                    wrong += 1
            out[fault][v] = {"in_time": ok, "worst_delay_s": worst, "late": late, "wrong": wrong,
                             "false alarm": false, "none": seeds - ok - late - wrong - false}  # fmt: skip
    return out


def cell(r: dict) -> str:
    worst = "-" if r["worst_delay_s"] is None else f"{1e3 * r['worst_delay_s']:.0f} ms"
    rest = ", ".join(f"{r[k]} {k}" for k in ("false alarm", "late", "wrong", "none") if r[k])
    return f"{r['in_time']} ({worst}{'; ' + rest if rest else ''})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20, help="fault runs per fault and speed")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--settings", type=Path, default=None, help="design settings to calibrate with")
    args = ap.parse_args()
    t0 = time.perf_counter()
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="calnoisy-"))
    workdir.mkdir(parents=True, exist_ok=True)
    shipped = default_calibration()
    T_s = shipped.T_s_s
    cal_logs = fault_free(workdir, 2000, 10, T_s)
    val_logs = fault_free(workdir, 3000, 10, T_s)
    shipped_false = false_diagnoses(cal_logs + val_logs, shipped)
    out = workdir / "noisy.toml"
    cmd = [sys.executable, "-m", "sbw_can", "calibrate", *map(str, cal_logs), "--output", str(out), "--json"]
    env = {**os.environ, SETTINGS_ENV: str(args.settings)} if args.settings else None
    report = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True, env=env).stdout)

    os.environ[SETTINGS_ENV] = str(out)
    mine = default_calibration()
    mine_false = false_diagnoses(val_logs, mine)
    with_shipped = faults(workdir, args.seeds, shipped, T_s)
    with_mine = faults(workdir, args.seeds, mine, T_s)
    yaw, steer = NOISE["yaw_noise_deg_s"], NOISE["steer_noise_deg"]
    print(f"plant noise: yaw rate {yaw} deg/s, steer angle {steer} deg rms")
    print(f"fault-free 60 s logs, shipped calibration: {shipped_false} of 20 with a false diagnosis")
    print(f"calibrated on 10 (held out inside: {report['held_out_false_diagnoses']} false of "
          f"{len(report['held_out'])}); the other 10 replayed: {mine_false} false")  # fmt: skip
    for b in report["bins"]:
        if b["calibrated"]:
            r1 = f"rho1 {b['rho1_deg']:.3f} + {b['gain1']:.3f} E"
            r2 = f"rho2 {b['rho2_deg']:.3f} + {b['gain2']:.3f} E"
            print(f"  bin {b['speed_m_s']:g} m/s: {b['active_s']:.0f} s, {r1}, {r2} deg")
    print(f"faults, {args.seeds} seeds each, isolated in the issue-2 deadline: shipped | calibrated")
    for fault in DEADLINE_S:
        cells = []
        for v in SPEEDS:
            cells.append(f"{v:g} m/s {cell(with_shipped[fault][v])} | {cell(with_mine[fault][v])}")
        print(f"  {fault:>20s}: " + ";  ".join(cells))
    print(f"took {time.perf_counter() - t0:.0f} s")
    print(json.dumps({
        "shipped_false": shipped_false, "calibrated_false": mine_false, "held_out": report["held_out"],
        "faults_shipped": {f: {str(v): r for v, r in d.items()} for f, d in with_shipped.items()},
        "faults_calibrated": {f: {str(v): r for v, r in d.items()} for f, d in with_mine.items()},
        "seeds": args.seeds,
    }))  # fmt: skip


if __name__ == "__main__":
    main()

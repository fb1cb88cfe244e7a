"""Benchmark candump replay against the baseline a user would write today.

Generates a log of at least 1,000,000 frames with the emulator (the 6.5 m/s slalom,
a steer-angle fault half way), then in the same run times
  (a) `sbw-can replay LOG --output OUT --json` end to end (a fresh process), and
  (b) the baseline: can.LogReader + cantools decode_message + the core step per frame
      (holding the last value of each signal, one step per SBW_Actuator frame).
Last line: {"frames": ..., "replay_frames_per_s": ..., "baseline_frames_per_s": ..., "ratio": ...}

Usage: python scripts/bench_replay.py [--frames 1000000] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can

import firmware_model as fm
from sbw_can.calibration import default_calibration
from sbw_can.contract import load_contract
from sbw_can.emulator import write_log
from sbw_can.simulate import Scenario, measurements


def baseline(path: Path) -> tuple[int, float, str]:
    """What one writes today: LogReader, cantools decode, hold the values, step the core."""
    contract = load_contract()
    db = contract.db
    cal = default_calibration()
    state = fm.State()
    held: dict[str, float] = {}
    n = 0
    t0 = time.perf_counter()
    diag = fm.Diagnosis.NONE
    for msg in can.LogReader(str(path)):
        n += 1
        try:
            held.update(db.decode_message(msg.arbitration_id, msg.data))
        except (KeyError, ValueError):
            continue
        if msg.arbitration_id == 0xA0 and {"YawRate", "VehicleSpeed"} <= held.keys():
            _, _, diag, _ = fm.step(
                cal,
                state,
                held["MotorCurrent"],
                math.radians(held["YawRate"]),
                math.radians(held["SteerAngle"]),
                held["VehicleSpeed"],
                math.radians(held.get("HandwheelAngle", math.nan)),
            )
    return n, time.perf_counter() - t0, diag.name


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--keep", type=Path, default=None, help="directory to keep the generated log in")
    args = ap.parse_args()
    cal = default_calibration()
    duration = math.ceil(args.frames / 450.0 / 10) * 10  # 450 frames per second of bus time
    work = args.keep or Path(tempfile.mkdtemp(prefix="sbw-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    log = work / "bench.log"
    t0 = time.perf_counter()
    meas = measurements(
        Scenario(fault="steer-angle-bias", onset_s=duration / 2, duration_s=duration, seed=1), cal.T_s_s
    )
    frames = write_log(meas, load_contract(), cal.T_s_s, log)
    gen_s = time.perf_counter() - t0
    print(
        f"generated {frames} frames ({duration} s of bus time, "
        f"{log.stat().st_size / 1e6:.1f} MB) in {gen_s:.1f} s"
    )

    t0 = time.perf_counter()
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "sbw_can.cli",
            "replay",
            str(log),
            "--output",
            str(work / "out.log"),
            "--json",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    replay_s = time.perf_counter() - t0
    rep = json.loads(out.stdout)
    print(
        f"replay: {rep['frames']} frames, {rep['steps']} steps, "
        f"{rep['diagnosis']} at {rep['detection_time_s']} s, "
        f"{replay_s:.2f} s end to end (inner loop {rep['seconds']:.2f} s)"
    )

    n_base, base_s, base_diag = baseline(log)
    print(f"baseline: {n_base} frames, {base_diag}, {base_s:.2f} s")
    replay_fps = rep["frames"] / replay_s
    base_fps = n_base / base_s
    print(
        f"replay {replay_fps:,.0f} frames/s end to end; baseline {base_fps:,.0f} frames/s; "
        f"ratio {replay_fps / base_fps:.2f} (target >= 1,000,000 frames/s and >= 4x)"
    )
    print(
        json.dumps(
            {
                "frames": rep["frames"],
                "replay_frames_per_s": round(replay_fps),
                "baseline_frames_per_s": round(base_fps),
                "ratio": round(replay_fps / base_fps, 3),
            }
        )
    )


if __name__ == "__main__":
    main()

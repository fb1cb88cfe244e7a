"""`sbw-can calibrate` over N fault-free logs, in one process and on a local cluster:
the two calibration files compared byte for byte (thresholds, CUSUM, provenance).

The logs (emulated, --seconds each, speeds 5-35 m/s drawn per log, the fault-free
manoeuvres in turn, distinct seeds) are written once into --dir, in ten directories,
every tenth gzipped. Printed: each run's wall time and whether the files are identical.

Usage: python scripts/fleet_calibrate.py [--logs 1000] [--seconds 15] [--workers 2] [--dir DIR]
"""

from __future__ import annotations

import argparse
import gzip
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def make_logs(d: Path, n: int, seconds: float) -> None:
    import numpy as np

    from sbw_can.bus.contract import load_layout
    from sbw_can.sim.emulator import run_pieces, write_log
    from sbw_can.sim.scenario import NO_FAULT_SET, Scenario

    layout, speeds = load_layout(None), np.random.default_rng(16).uniform(5.0, 35.0, n)
    for k in range(n):
        sub = d / f"day{k % 10}"
        sub.mkdir(parents=True, exist_ok=True)
        path = sub / f"drive{k:04d}.log"
        if path.exists() or path.with_suffix(".log.gz").exists():
            continue
        sc = Scenario(duration_s=seconds, speed_m_s=round(float(speeds[k]), 1),
                      maneuver=NO_FAULT_SET[k % 4], seed=5000 + k)  # fmt: skip
        write_log(run_pieces(sc, 0.005), layout, 0.005, path)
        if k % 10 == 9:
            path.with_suffix(".log.gz").write_bytes(gzip.compress(path.read_bytes()))
            path.unlink()


def calibrate(d: Path, workers: int, out: Path) -> float:
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "sbw_can", "calibrate", str(d), "--output", str(out)]
    cmd += ["--workers", str(workers)]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", type=int, default=1000)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--dir", type=Path, default=None)
    args = ap.parse_args()
    d = args.dir or Path(tempfile.mkdtemp(prefix="sbw-fleet-cal-"))
    t0 = time.perf_counter()
    make_logs(d, args.logs, args.seconds)
    print(f"{args.logs} logs of {args.seconds:g} s in {d} ({time.perf_counter() - t0:.0f} s to make or find)")
    here, there = d.parent / f"{d.name}-serial.toml", d.parent / f"{d.name}-cluster.toml"
    serial_s = calibrate(d, 0, here)
    print(f"one process: {serial_s:.0f} s", flush=True)
    cluster_s = calibrate(d, args.workers, there)
    same = here.read_bytes() == there.read_bytes()
    print(f"local cluster of {args.workers}: {cluster_s:.0f} s; the files identical: {same}")
    sys.exit(0 if same else 1)


if __name__ == "__main__":
    main()

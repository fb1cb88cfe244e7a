"""Fleet replay on Dask against the same logs serially, same run, same machine.

N logs of about F frames each (emulated fault-free and faulty drives, distinct seeds,
written once into --dir) are replayed serially in one process (`workers=0`), then on a
local cluster of one worker process per core, start-up included. Printed: frames/s of
both and their ratio; the cluster's start-up; the overhead per task (tasks of one-frame
logs on the running cluster: their wall time per task times the workers); each worker's
peak memory after half the logs and after all (flat: nothing accumulates per log); and
the model of 100 workers over 10,000 hours of logs.

Usage: python scripts/bench_fleet.py [--logs 200] [--frames 100000] [--workers 2] [--dir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
FRAMES_PER_S = 450  # the emulator's bus (dbc/sbw.dbc): 200 + 100 + 100 + 50 frames a second
LOADED_BUS_FRAMES_PER_H = 16e6  # a loaded 500 kbit/s bus, the figure


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def make_logs(d: Path, n: int, frames: int) -> list[Path]:
    from sbw_can.bus.contract import load_layout
    from sbw_can.sim.emulator import write_log
    from sbw_can.sim.scenario import Scenario
    from sbw_can.sim.simulate import measurements

    d.mkdir(parents=True, exist_ok=True)
    layout, duration = load_layout(), round(frames / FRAMES_PER_S)
    paths = []
    faults = ("none", "yaw-rate-bias", "steer-angle-bias", "none")
    for k in range(n):
        path = d / f"drive{k:04d}.log"
        if not path.exists():
            sc = Scenario(fault=faults[k % 4], onset_s=duration / 2, duration_s=duration, seed=1000 + k)
            write_log(measurements(sc, 0.005), layout, 0.005, path)
        paths.append(path)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", type=int, default=200)
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--dir", type=Path, default=None)
    args = ap.parse_args()
    from dask.distributed import Client, LocalCluster

    from sbw_can.fleet.run import run
    from sbw_can.fleet.table import DIAGNOSTIC
    from sbw_can.fleet.task import ReplaySettings

    work = args.dir or Path(tempfile.mkdtemp(prefix="sbw-fleet-"))
    t0 = time.perf_counter()
    paths = make_logs(work, args.logs, args.frames)
    print(f"{len(paths)} logs in {work} ({time.perf_counter() - t0:.0f} s to make or find)", flush=True)
    settings = ReplaySettings()
    run(paths[:1], settings, workers=0)  # this process's engine loaded: the serial run's start-up is its own
    t0 = time.perf_counter()
    serial = run(paths, settings, workers=0)
    serial_s = time.perf_counter() - t0
    frames = sum(r["frames"] for r in serial)
    rate = frames / serial_s / 1e6
    print(f"serial, one process: {frames} frames in {serial_s:.1f} s, {rate:.2f} M frames/s", flush=True)
    t0 = time.perf_counter()
    cluster = LocalCluster(
        n_workers=args.workers, threads_per_worker=1, processes=True, dashboard_address=None
    )
    client = Client(cluster)
    start_s = time.perf_counter() - t0
    try:
        half = run(paths[: len(paths) // 2], settings, client=client)
        mem_half = client.run(peak_rss_mib)
        rest = run(paths[len(paths) // 2 :], settings, client=client)
        cluster_s = time.perf_counter() - t0
        mem_all = client.run(peak_rss_mib)
        rows = sorted(half + rest, key=lambda r: r["path"])
        same = [{c: r[c] for c in DIAGNOSTIC} for r in rows] == [
            {c: r[c] for c in DIAGNOSTIC} for r in serial
        ]
        tiny = work / "tiny"
        tiny.mkdir(exist_ok=True)
        one = []
        for k in range(200):  # one-frame logs: a task's cost without the work
            p = tiny / f"one{k:03d}.log"
            p.write_text("(0.000000) vcan0 0A0#0000000000000000\n")
            one.append(p)
        run(one[:10], settings, client=client)
        t1 = time.perf_counter()
        run(one, settings, client=client)
        overhead_ms = (time.perf_counter() - t1) / len(one) * args.workers * 1e3
    finally:
        client.close()
        cluster.close()
    speedup = serial_s / cluster_s
    print(f"local cluster, {args.workers} workers: {frames} frames in {cluster_s:.1f} s with its start-up "
          f"({start_s:.2f} s), {frames / cluster_s / 1e6:.2f} M frames/s, {speedup:.2f}x serial; "
          f"rows identical to serial: {same}")  # fmt: skip
    print(f"overhead per task: {overhead_ms:.1f} ms (one-frame logs, wall per task x workers)")
    print("peak memory per worker, MiB, after half / all the logs: "
          + ", ".join(f"{mem_half[w]:.0f} / {mem_all[w]:.0f}" for w in mem_all))  # fmt: skip
    # The model: 100 workers, 10,000 h of a loaded bus in 1 h logs; each worker at this
    # machine's per-worker rate; tasks spread evenly; I/O keeps up (about 0.75 GB of
    # candump text per hour of log: 100 workers read ~2 GB/s at this rate).
    per_worker = frames / cluster_s / args.workers
    total = 10_000 * LOADED_BUS_FRAMES_PER_H
    model_h = (total / (100 * per_worker) + 10_000 * overhead_ms / 1e3 / 100 + start_s) / 3600
    print(f"model, 100 workers at {per_worker / 1e6:.2f} M frames/s each over 10,000 h of logs "
          f"({total:.2e} frames, 10,000 tasks): {model_h:.1f} h")  # fmt: skip
    figures = {
        "logs": len(paths), "frames": frames, "serial_s": round(serial_s, 2),
        "cluster_s": round(cluster_s, 2), "start_s": round(start_s, 2), "speedup": round(speedup, 2),
        "identical": same,
        "overhead_ms_per_task": round(overhead_ms, 2), "peak_mib_half": mem_half, "peak_mib_all": mem_all,
        "model_hours": round(model_h, 2),
    }  # fmt: skip
    print(json.dumps(figures))


if __name__ == "__main__":
    main()

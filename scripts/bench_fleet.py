"""Fleet replay on Dask against the same logs serially, same run, same machine.

N logs of about F frames each (emulated fault-free and faulty drives, distinct seeds,
written once into --dir) are replayed by the command a user runs, start-up included:
`sbw-can replay LOGS --workers 0` (serially, one process) and `--workers W` (a local
cluster), alternated --rounds times, since this shared machine's speed drifts by ±15 %
within a minute; each round's ratio and their median are the target's figure. Then, in
this process, on one running cluster: the overhead per task (tasks of one-frame logs:
wall per task times the workers), each worker's peak memory after half the logs and after
all (flat: nothing accumulates per log), the logs again with a worker process killed at a
random row of every 50 (rows lost, duplicated, equal to serial), and the model of 100
workers over 10,000 hours of logs.

Usage: python scripts/bench_fleet.py [--logs 200] [--frames 100000] [--workers 2] [--rounds 3] [--dir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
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


def command(work: Path, workers: int, out: Path) -> tuple[float, list[dict]]:
    """`sbw-can replay` of the logs with --workers, its wall time (start-up included) and rows."""
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "sbw_can", "replay", str(work / "drive*.log"), "--workers", str(workers),
           "--output", str(out), "--json"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, json.loads(done.stdout)["rows"]


def commands(work: Path, workers: int, rounds: int) -> tuple[list[tuple[float, float]], bool, int]:
    """Serial and cluster command times, alternated; whether every run's rows are equal."""
    from sbw_can.fleet.table import DIAGNOSTIC

    times, tables = [], []
    for k in range(rounds):
        serial_s, a = command(work, 0, work / f"serial{k}.parquet")
        cluster_s, b = command(work, workers, work / f"cluster{k}.parquet")
        times.append((serial_s, cluster_s))
        tables += [[{c: r[c] for c in DIAGNOSTIC} for r in rows] for rows in (a, b)]
        print(f"round {k + 1}: serial {serial_s:.1f} s, cluster {cluster_s:.1f} s: "
              f"{serial_s / cluster_s:.2f}x", flush=True)  # fmt: skip
    return times, all(t == tables[0] for t in tables), sum(r["frames"] for r in a)


def on_one_cluster(work: Path, paths: list[Path], workers: int) -> dict:
    """Start-up, overhead per task, peak memory per worker, and the run with workers killed."""
    from dask.distributed import Client, LocalCluster

    from sbw_can.fleet.run import run
    from sbw_can.fleet.table import DIAGNOSTIC
    from sbw_can.fleet.task import ReplaySettings
    from tests.fleet_support import WorkerKiller

    settings = ReplaySettings()
    serial = run(paths, settings, workers=0)
    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    client = Client(cluster)
    start_s = time.perf_counter() - t0
    try:
        half = run(paths[: len(paths) // 2], settings, client=client)
        mem_half = client.run(peak_rss_mib)
        rest = run(paths[len(paths) // 2 :], settings, client=client)
        mem_all = client.run(peak_rss_mib)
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
        overhead_ms = (time.perf_counter() - t1) / len(one) * workers * 1e3
        killer = WorkerKiller(every=50, seed=16)  # the resilience target: SIGKILL once per 50 rows
        killed_rows = run(paths, settings, client=client, on_row=killer)
    finally:
        client.close()
        cluster.close()

    def same(rows: list[dict]) -> bool:
        return [{c: r[c] for c in DIAGNOSTIC} for r in rows] == [
            {c: r[c] for c in DIAGNOSTIC} for r in serial
        ]

    seen = [r["path"] for r in killed_rows]
    return {
        "start_s": round(start_s, 2), "overhead_ms_per_task": round(overhead_ms, 2),
        "peak_mib_half": list(mem_half.values()), "peak_mib_all": list(mem_all.values()),
        "identical_in_process": same(half + rest), "killed": len(killer.killed),
        "killed_lost": len(set(map(str, paths)) - set(seen)), "killed_duplicated": len(seen) - len(set(seen)),
        "killed_identical": same(killed_rows),
    }  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--logs", type=int, default=200)
    ap.add_argument("--frames", type=int, default=100_000)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--dir", type=Path, default=None)
    args = ap.parse_args()
    work = args.dir or Path(tempfile.mkdtemp(prefix="sbw-fleet-"))
    t0 = time.perf_counter()
    paths = make_logs(work, args.logs, args.frames)
    print(f"{len(paths)} logs in {work} ({time.perf_counter() - t0:.0f} s to make or find)", flush=True)
    times, identical, frames = commands(work, args.workers, args.rounds)
    ratios = [s / c for s, c in times]
    serial_rate = statistics.median(frames / s for s, _ in times) / 1e6
    cluster_rate = statistics.median(frames / c for _, c in times) / 1e6
    print(f"sbw-can replay of {len(paths)} logs ({frames} frames), start-up included, median of "
          f"{args.rounds}: serial {serial_rate:.2f} M frames/s, local cluster of {args.workers} "
          f"{cluster_rate:.2f} M frames/s; ratio {statistics.median(ratios):.2f}x (rounds: "
          f"{', '.join(f'{r:.2f}' for r in ratios)}); tables identical: {identical}", flush=True)  # fmt: skip
    f = on_one_cluster(work, paths, args.workers)
    print(f"local cluster start-up {f['start_s']:.2f} s; overhead per task "
          f"{f['overhead_ms_per_task']:.1f} ms (one-frame logs, wall per task x workers)")  # fmt: skip
    print(
        "peak memory per worker, MiB, after half / all the logs: "
        + ", ".join(f"{a:.0f} / {b:.0f}" for a, b in zip(f["peak_mib_half"], f["peak_mib_all"], strict=True))
    )
    print(f"{f['killed']} workers killed in a run of {len(paths)} logs: {f['killed_lost']} rows lost, "
          f"{f['killed_duplicated']} duplicated, rows identical to serial: "
          f"{f['killed_identical']}")  # fmt: skip
    # The model: 100 workers, 10,000 h of a loaded bus in 1 h logs; each worker at this
    # machine's per-worker rate on the cluster; tasks spread evenly; I/O keeps up (about
    # 0.75 GB of candump text per hour of log: 100 workers read ~2 GB/s at this rate).
    per_worker = cluster_rate * 1e6 / args.workers
    total = 10_000 * LOADED_BUS_FRAMES_PER_H
    model_h = (
        total / (100 * per_worker) + 10_000 * f["overhead_ms_per_task"] / 1e3 / 100 + f["start_s"]
    ) / 3600
    print(f"model, 100 workers at {per_worker / 1e6:.2f} M frames/s each over 10,000 h of logs "
          f"({total:.2e} frames, 10,000 tasks): {model_h:.1f} h")  # fmt: skip
    figures = {
        "logs": len(paths), "frames": frames, "rounds_s": times,
        "ratio_median": round(statistics.median(ratios), 2),
        "serial_M_frames_s": round(serial_rate, 3), "cluster_M_frames_s": round(cluster_rate, 3),
        "identical": identical, **f, "model_hours": round(model_h, 2),
    }  # fmt: skip
    print(json.dumps(figures))


if __name__ == "__main__":
    main()

"""Fleet replay on Dask against the same logs serially, same run, same machine.

N logs of about F frames each (emulated fault-free and faulty drives, distinct seeds,
written once into --dir) are replayed by the command a user runs, start-up included:
`sbw-can replay LOGS --workers 0` (serially, one process), `--workers W` (a local
cluster of W threads on Dask's threaded scheduler, the default) and `--workers W
--processes`, alternated --rounds times, since this shared machine's speed drifts by
±15 % within a minute; each round's ratios and their medians are the target's figures. Then,
in this process, on one running cluster of each shape: the overhead per task (tasks of
one-frame logs: wall per task times the workers), the memory after half the logs and
after all (flat: nothing accumulates per log; each worker process's peak, or for threads
this process's resident set), for processes the logs again with a worker process killed
at a random row of every 50 (rows lost, duplicated, equal to serial), and the model of
100 workers over 10,000 hours of logs.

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


def command(work: Path, workers: int, out: Path, *shape: str) -> tuple[float, list[dict]]:
    """`sbw-can replay` of the logs with --workers, its wall time (start-up included) and rows."""
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "sbw_can", "replay", str(work / "drive*.log"), "--workers", str(workers),
           *shape, "--output", str(out), "--json"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, json.loads(done.stdout)["rows"]


def commands(work: Path, workers: int, rounds: int) -> tuple[list[tuple[float, float, float]], bool, int]:
    """Serial, thread-cluster and process-cluster command times, alternated; whether every
    run's rows are equal."""
    from sbw_can.fleet.table import DIAGNOSTIC

    times, tables = [], []
    for k in range(rounds):
        serial_s, a = command(work, 0, work / f"serial{k}.parquet")
        threads_s, b = command(work, workers, work / f"threads{k}.parquet")
        procs_s, c = command(work, workers, work / f"processes{k}.parquet", "--processes")
        times.append((serial_s, threads_s, procs_s))
        tables += [[{c: r[c] for c in DIAGNOSTIC} for r in rows] for rows in (a, b, c)]
        print(f"round {k + 1}: serial {serial_s:.1f} s, {workers} threads {threads_s:.1f} s "
              f"({serial_s / threads_s:.2f}x), {workers} processes {procs_s:.1f} s "
              f"({serial_s / procs_s:.2f}x)", flush=True)  # fmt: skip
    return times, all(t == tables[0] for t in tables), sum(r["frames"] for r in a)


def rss_mib() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def on_one_cluster(work: Path, paths: list[Path], workers: int, processes: bool) -> dict:
    """Start-up, overhead per task, memory (each worker process's peak; for threads, this
    process's resident set) after half and after all the logs, and, for processes, the
    run with workers killed."""
    from sbw_can.fleet.run import run, session
    from sbw_can.fleet.table import DIAGNOSTIC
    from sbw_can.fleet.task import ReplaySettings
    from tests.fleet_support import WorkerKiller

    settings = ReplaySettings()
    serial = run(paths, settings, workers=0)
    killed_rows, killer = None, WorkerKiller(every=50, seed=16)  # the resilience target: SIGKILL per 50 rows
    t0 = time.perf_counter()
    with session(workers, None, processes) as client:
        start_s = time.perf_counter() - t0
        memory = (lambda: list(client.run(peak_rss_mib).values())) if processes else (lambda: [rss_mib()])
        half = run(paths[: len(paths) // 2], settings, client=client)
        mem_half = memory()
        rest = run(paths[len(paths) // 2 :], settings, client=client)
        mem_all = memory()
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
        if processes:
            killed_rows = run(paths, settings, client=client, on_row=killer)

    def same(rows: list[dict]) -> bool:
        return [{c: r[c] for c in DIAGNOSTIC} for r in rows] == [
            {c: r[c] for c in DIAGNOSTIC} for r in serial
        ]

    f = {
        "start_s": round(start_s, 2), "overhead_ms_per_task": round(overhead_ms, 2),
        "mib_half": [round(m) for m in mem_half], "mib_all": [round(m) for m in mem_all],
        "identical_in_process": same(half + rest),
    }  # fmt: skip
    if killed_rows is not None:
        seen = [r["path"] for r in killed_rows]
        f |= {
            "killed": len(killer.killed), "killed_lost": len(set(map(str, paths)) - set(seen)),
            "killed_duplicated": len(seen) - len(set(seen)), "killed_identical": same(killed_rows),
        }  # fmt: skip
    return f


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
    rates = [statistics.median(frames / t[k] for t in times) / 1e6 for k in range(3)]
    ratios = {shape: [t[0] / t[k] for t in times] for k, shape in ((1, "threads"), (2, "processes"))}
    print(f"sbw-can replay of {len(paths)} logs ({frames} frames), start-up included, median of "
          f"{args.rounds}: serial {rates[0]:.2f} M frames/s; local cluster of {args.workers} threads "
          f"{rates[1]:.2f} M frames/s, {statistics.median(ratios['threads']):.2f}x; of {args.workers} "
          f"processes {rates[2]:.2f} M frames/s, {statistics.median(ratios['processes']):.2f}x; tables "
          f"identical: {identical}", flush=True)  # fmt: skip
    clusters = {shape: on_one_cluster(work, paths, args.workers, shape == "processes") for shape in ratios}
    for shape, f in clusters.items():
        memory = "this process's resident set" if shape == "threads" else "peak per worker process"
        print(f"{args.workers} {shape}: start-up {f['start_s']:.2f} s; overhead per task "
              f"{f['overhead_ms_per_task']:.1f} ms (one-frame logs, wall per task x workers); "
              f"{memory}, MiB, after half / all the logs: "
              + ", ".join(f"{a} / {b}" for a, b in zip(f["mib_half"], f["mib_all"], strict=True))
              )  # fmt: skip
    f = clusters["processes"]
    print(f"{f['killed']} worker processes killed in a run of {len(paths)} logs: {f['killed_lost']} rows "
          f"lost, {f['killed_duplicated']} duplicated, rows identical to serial: "
          f"{f['killed_identical']}")  # fmt: skip
    # The model: 100 workers, 10,000 h of a loaded bus in 1 h logs; each worker at this
    # machine's per-thread rate on the local cluster; tasks spread evenly; I/O keeps up (about
    # 0.75 GB of candump text per hour of log: 100 workers read ~2 GB/s at this rate).
    per_worker = rates[1] * 1e6 / args.workers
    total = 10_000 * LOADED_BUS_FRAMES_PER_H
    f = clusters["processes"]  # a cluster of machines is a distributed one: its overhead and start
    model_h = (
        total / (100 * per_worker) + 10_000 * f["overhead_ms_per_task"] / 1e3 / 100 + f["start_s"]
    ) / 3600
    print(f"model, 100 workers at {per_worker / 1e6:.2f} M frames/s each over 10,000 h of logs "
          f"({total:.2e} frames, 10,000 tasks): {model_h:.1f} h")  # fmt: skip
    figures = {
        "logs": len(paths), "frames": frames, "rounds_s": times,
        "ratio_median": {k: round(statistics.median(v), 2) for k, v in ratios.items()},
        "M_frames_s": dict(zip(("serial", "threads", "processes"), map(round, rates, [3] * 3), strict=True)),
        "identical": identical, "clusters": clusters, "model_hours": round(model_h, 2),
    }  # fmt: skip
    print(json.dumps(figures))


if __name__ == "__main__":
    main()

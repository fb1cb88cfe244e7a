"""Worst pause of the monitor's receive loop, with and without `gc.freeze()` after start-up.

Runs the daemon's loop (`sbw_can.diag.daemon.run_monitor` around a `MonitorEngine`) on a
python-can `virtual` bus, the emulator (`sbw_can.sim.emulator.send_live`) playing a
fault-free slalom onto the same bus from a thread of this process, twice for --minutes
each: first as the heap is after start-up (baseline), then after `gc.collect()` and
`gc.freeze()`, as `sbw-can monitor` does once its engine and bus are up. Reported per run:

  loop gap:  time between consecutive returns of the loop (its `on_batch` callback,
             `time.monotonic()`): worst, p99.9, p99, and how many exceeded 20 ms (the
             late-frame allowance, four steps);
  gc pause:  each collection, from gc.callbacks' "start" to "stop": worst, per generation;
  full gc:   one explicit `gc.collect()` in this process just before the run (median of 5).

In-process, not separate processes: python-can's virtual bus reaches only the buses of
its own process, and this machine has no SocketCAN (vcan) to join processes with. The
emulator thread shares the GIL with the loop, so its sends appear in the gaps of both
runs alike. The emulator's frames are computed by a child process (`--frames-to`) and
loaded as arrays, so the simulator's modules (scipy and the plant) do not enlarge this
process's heap beyond what the monitor's own process holds (~110 k objects).

--collect-every S adds a full `gc.collect()` inside the loop every S seconds: in a steady
run the loop allocates so little that the collector runs no full collection of its own
(3 young ones in 10 minutes, measured), so this shows what one costs the loop when a
burst of allocations (a flood of logged transitions, say) sets one off.

Usage: python scripts/bench_pauses.py [--minutes 10] [--collect-every S]
Last line: {"baseline": {...}, "frozen": {...}, ...}
"""

from __future__ import annotations

import argparse
import gc
import itertools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from collections.abc import Iterator
from pathlib import Path

LATE_MS = 20.0  # the late-frame allowance of the monitor: four 5 ms steps


def write_frames(path: Path, minutes: float) -> None:
    """The emulator's frames of a fault-free slalom (t, ids, data) into an .npz file."""
    import numpy as np

    from sbw_can.bus.contract import load_layout
    from sbw_can.sim.emulator import frame_arrays
    from sbw_can.sim.params import load_settings
    from sbw_can.sim.scenario import Scenario
    from sbw_can.sim.simulate import measurements

    T_s = float(load_settings()["core"]["T_s_s"])
    meas = measurements(Scenario(duration_s=60.0 * minutes, seed=21), T_s, cache=False)
    t, ids, data, _ = frame_arrays(meas, load_layout(), T_s)
    np.savez(path, t=t, ids=ids, data=data)


def percentile(xs: array, q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] if s else float("nan")


def full_collect_ms(repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        gc.collect()
        times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times)


def run_once(frames: dict, minutes: float, freeze: bool, collect_every_s: float = 0.0) -> dict:
    """One run of --minutes: the loop and the emulator on a fresh engine and bus."""
    import can

    from sbw_can.bus.contract import INPUTS, load_layout
    from sbw_can.diag.daemon import run_monitor
    from sbw_can.diag.engine import MonitorEngine
    from sbw_can.sim.calibration import default_calibration
    from sbw_can.sim.emulator import Frame, send_live

    layout = load_layout()
    engine = MonitorEngine(default_calibration(), layout)
    channel = f"bench-pauses-{os.getpid()}-{int(freeze)}"
    filters = [{"can_id": layout.frame_id(n), "can_mask": 0x7FF, "extended": False} for n in INPUTS]
    rx = can.Bus(interface="virtual", channel=channel, can_filters=filters)
    tx = can.Bus(interface="virtual", channel=channel)
    t, ids, data = frames["t"], frames["ids"], frames["data"]
    end = int((t < t[0] + 60.0 * minutes).sum())

    def emulated() -> Iterator[Frame]:
        for k in range(end):
            yield Frame(float(t[k]), int(ids[k]), data[k].tobytes())

    if freeze:
        gc.collect()
        gc.freeze()
    collect_ms = full_collect_ms()
    objects = len(gc.get_objects()) + gc.get_freeze_count()
    stop = threading.Event()
    marks = array("d")
    pauses: dict[int, array] = {0: array("d"), 1: array("d"), 2: array("d")}
    spans = array("d")  # monotonic start, stop of each collection

    def on_gc(phase: str, info: dict) -> None:
        spans.append(time.monotonic())
        if phase == "stop":
            pauses[info["generation"]].append(1000 * (spans[-1] - spans[-2]))

    def drain(frame: Frame, sent_at: float) -> None:
        # The monitor's DIAG_FaultStatus frames reach the emulator's bus too: taken off
        # its queue as they come, so that they do not pile up in this heap.
        while tx.recv(0.0) is not None:
            pass

    def emulate() -> None:
        try:
            send_live(tx, emulated(), stop, on_sent=drain)
        finally:
            stop.set()

    last_collect = [time.monotonic()]

    def on_batch() -> None:
        now = time.monotonic()
        marks.append(now)
        if collect_every_s and now - last_collect[0] >= collect_every_s:
            gc.collect()  # a full collection inside the loop, as the collector's own would be
            last_collect[0] = time.monotonic()

    gc.callbacks.append(on_gc)
    sender = threading.Thread(target=emulate, name="emulator", daemon=True)
    cpu0, wall0 = time.process_time(), time.monotonic()
    try:
        sender.start()
        run_monitor(rx, engine, stop, None, on_batch=on_batch)
    finally:
        gc.callbacks.remove(on_gc)
        stop.set()
        sender.join(timeout=10)
        rx.shutdown()
        tx.shutdown()
    cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
    if freeze:
        gc.unfreeze()
    gaps = array("d", (1000 * (b - a) for a, b in itertools.pairwise(marks)))
    worst_at = max(range(len(gaps)), key=gaps.__getitem__, default=0)
    in_worst = 0.0  # ms of collection inside the worst gap: the rest is not the collector's
    if gaps:
        lo, hi = marks[worst_at], marks[worst_at + 1]
        for a, b in zip(spans[0::2], spans[1::2], strict=True):
            in_worst += 1000 * max(0.0, min(b, hi) - max(a, lo))
    worst_gc = {g: max(p, default=0.0) for g, p in pauses.items()}
    return {
        "freeze": freeze,
        "wall_s": round(wall, 1),
        "cpu_share": round(cpu / wall, 3),
        "batches": len(marks),
        "steps": engine.stats.steps,
        "gap_worst_ms": round(max(gaps, default=float("nan")), 3),
        "gap_worst_at_s": round(marks[worst_at] - marks[0], 1) if gaps else None,
        "gc_in_worst_gap_ms": round(in_worst, 3),
        "gap_p999_ms": round(percentile(gaps, 0.999), 3),
        "gap_p99_ms": round(percentile(gaps, 0.99), 3),
        "gaps_over_20ms": sum(1 for g in gaps if g > LATE_MS),
        "gc_worst_ms": round(max(worst_gc.values()), 3),
        "gc_worst_ms_by_gen": {str(g): round(v, 3) for g, v in worst_gc.items()},
        "gc_count_by_gen": {str(g): len(p) for g, p in pauses.items()},
        "full_collect_ms": round(collect_ms, 3),
        "tracked_objects": objects,
    }


def show(name: str, r: dict) -> None:
    print(
        f"{name}: {r['wall_s']:.0f} s, {r['batches']} loop returns, {r['steps']} steps, "
        f"CPU {100 * r['cpu_share']:.1f} % of one core, {r['tracked_objects']} objects on the heap"
    )
    print(
        f"  loop gap: worst {r['gap_worst_ms']:.2f} ms (at {r['gap_worst_at_s']} s, "
        f"{r['gc_in_worst_gap_ms']:.2f} ms of it in gc), p99.9 {r['gap_p999_ms']:.2f} ms, "
        f"p99 {r['gap_p99_ms']:.2f} ms, {r['gaps_over_20ms']} over {LATE_MS:g} ms"
    )
    by_gen = ", ".join(
        f"gen{g} {r['gc_count_by_gen'][g]}x worst {r['gc_worst_ms_by_gen'][g]:.2f} ms" for g in "012"
    )
    print(f"  gc pauses: worst {r['gc_worst_ms']:.2f} ms ({by_gen})")
    print(f"  one full gc.collect(): {r['full_collect_ms']:.2f} ms (median of 5)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="length of each of the two runs")
    ap.add_argument(
        "--collect-every",
        type=float,
        default=0.0,
        metavar="S",
        help="also run a full gc.collect() inside the loop every S seconds (default: never; in a "
        "steady run the loop allocates so little that the collector itself runs no full collection)",
    )
    ap.add_argument("--frames-to", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.frames_to is not None:
        write_frames(args.frames_to, args.minutes)
        return
    import numpy as np

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.npz"
        cmd = [sys.executable, __file__, "--minutes", str(args.minutes), "--frames-to", str(path)]
        subprocess.run(cmd, check=True)
        with np.load(path) as f:
            frames = {k: f[k] for k in ("t", "ids", "data")}
    load = os.getloadavg()
    baseline = run_once(frames, args.minutes, False, args.collect_every)
    frozen = run_once(frames, args.minutes, True, args.collect_every)
    load_after = os.getloadavg()
    forced = f", a full gc.collect() in the loop every {args.collect_every:g} s" if args.collect_every else ""
    print(
        f"{args.minutes:g} min per run{forced}, {os.cpu_count()} CPUs, load average {load[0]:.2f} "
        f"before, {load_after[0]:.2f} after (other processes share the CPUs)"
    )
    show("without gc.freeze (baseline)", baseline)
    show("with gc.collect() + gc.freeze() after start-up", frozen)
    summary = {
        "minutes": args.minutes,
        "collect_every_s": args.collect_every,
        "load_before": round(load[0], 2),
        "load_after": round(load_after[0], 2),
        "baseline": baseline,
        "frozen": frozen,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()

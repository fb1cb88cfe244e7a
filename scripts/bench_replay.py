"""Benchmark candump replay against the baseline a user would write today.

Generates a log of at least 1,000,000 frames with the emulator (the 6.5 m/s slalom, a
steer-angle fault half way) and a long log of R copies of it end to end (timestamps
shifted by its length, which is a multiple of 15 cycles of every message, so counters
run on without a seam: one continuous log; 16 copies = 16 M frames, the issue's hour
of a loaded bus). Then in the same run it times
  (a) `sbw-can replay LOG --output OUT --json` end to end, a fresh process, on both logs
      (with its peak memory: flat in the log's length), and its start-up alone: the best
      of three replays of a log of one 20 ms bus cycle (imports, calibration, DBC layout,
      kernels loaded from numba's cache, process exit), and
  (b) the baseline: can.LogReader + cantools decode_message + the core step per frame
      (holding the last value of each signal, one step per SBW_Actuator frame).
Last line: {"frames": ..., "replay_frames_per_s": ..., "baseline_frames_per_s": ..., "ratio": ...}
for the long log; the 1 M-frame figures are printed above it and carried in the JSON too.

With --profile P (a vehicle profile the emulator can speak, e.g. tests/data/foreign.toml)
the logs are in that vehicle's layout and rates, with frames of two identifiers the
profile does not map (a third of the frames) among them; replay runs with --profile P and
the baseline decodes with the profile's DBC and steps on its clock message.

Usage: python scripts/bench_replay.py [--frames 1000000] [--repeat 16] [--keep DIR] [--profile P]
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
import numpy as np

import firmware_model as fm
from sbw_can.bus.contract import load_layout
from sbw_can.bus.logs import write_frames
from sbw_can.sim.calibration import default_calibration
from sbw_can.sim.emulator import frame_arrays
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements

# Copies join without a gap when a log is a whole number of every counter's turn: 15 values
# of our slowest message (20 ms: 3 s); 16 of the foreign vehicle's 50 Hz counter and every
# cycle of its 80 and 40 Hz messages (1.6 s)
SEAMLESS_S = 24.0
UNMAPPED = ((0x1A4, 0.010), (0x3B7, 0.020))  # identifiers no profile here maps, and their cycles


def baseline(path: Path, profile=None) -> tuple[int, float, str]:
    """What one writes today: LogReader, cantools decode, hold the values, step the core on
    each frame of the clock message (today's contract: SBW_Actuator)."""
    from sbw_can.bus.profile import load_profile
    from sbw_can.sim.params import load_vehicle

    prof = profile or load_profile()
    db = prof.db
    cal = default_calibration(None, prof.vehicle_path, prof.step_s) if profile else default_calibration()
    per_amp = load_vehicle(prof.vehicle_path).torque_per_amp_N_m_A
    q = prof.quantities
    clock = next(q[k].frame_id for k in ("actuator", "steer_angle", "yaw_rate", "speed") if math.isclose(
        prof.messages[q[k].message].cycle_s, prof.step_s))  # fmt: skip
    state = fm.State()
    held: dict[str, float] = {}
    n = 0
    t0 = time.perf_counter()
    diag = fm.Diagnosis.NONE
    need = {q[k].signals[0] for k in ("steer_angle", "actuator", "yaw_rate", "speed")}

    def si(k: str) -> float:
        m = q[k]
        x = sum(held[s] for s in m.signals) * m.to_si
        return x / per_amp if m.kind == "torque" else x

    for msg in can.LogReader(str(path)):
        n += 1
        try:
            held.update(db.decode_message(msg.arbitration_id, msg.data))
        except (KeyError, ValueError):
            continue
        if msg.arbitration_id == clock and need <= held.keys():
            hw = si("handwheel") if "handwheel" in q and q["handwheel"].signals[0] in held else math.nan
            _, _, diag, _ = fm.step(
                cal, state, si("actuator"), si("yaw_rate"), si("steer_angle"), si("speed"), hw
            )
    return n, time.perf_counter() - t0, diag.name


def with_unmapped(t: np.ndarray, ids: np.ndarray, data: np.ndarray, duration: float):
    """The frames with those of UNMAPPED merged in by time (random payloads)."""
    rng = np.random.default_rng(5)
    parts = [(t, ids, data)]
    for ident, cycle in UNMAPPED:
        tt = np.arange(round(duration / cycle)) * cycle + 0.0007
        parts.append((tt, np.full(tt.size, ident), rng.integers(0, 256, (tt.size, 8), dtype=np.uint8)))
    tt = np.concatenate([p[0] for p in parts])
    order = np.argsort(tt, kind="stable")
    return (
        tt[order],
        np.concatenate([p[1] for p in parts])[order],
        np.concatenate([p[2] for p in parts])[order],
    )


def write_copies(
    t: np.ndarray, ids: np.ndarray, data: np.ndarray, period_s: float, copies: int, path: Path
) -> int:
    with open(path, "wb") as out:
        return sum(write_frames(out, t + c * period_s, ids, data) for c in range(copies))


# `sbw-can replay` as the console script runs it, reporting its own peak memory at exit
# (VmHWM of its address space: getrusage's maxrss would carry the forking parent's over exec)
_CLI = (
    "import sys\n"
    "from sbw_can.cli import main\n"
    "rc = main(sys.argv[1:])\n"
    "hwm = [line.split()[1] for line in open('/proc/self/status') if line.startswith('VmHWM')][0]\n"
    "print('maxrss_kib', hwm, file=sys.stderr)\n"
    "sys.exit(rc)\n"
)


def replay_process(
    log: Path, out: Path, ok: tuple[int, ...] = (0,), profile: Path | None = None
) -> tuple[dict, float, float]:
    """`sbw-can replay` in a fresh process: (its JSON, wall seconds, peak RSS in MiB); `ok`:
    the exit codes that are no failure."""
    t0 = time.perf_counter()
    more = ["--profile", str(profile)] if profile else []
    proc = subprocess.run(
        [sys.executable, "-c", _CLI, "replay", str(log), "--output", str(out), "--json", *more],
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    if proc.returncode not in ok:
        raise SystemExit(f"replay failed: {proc.stderr}")
    rss_kib = next(int(line.split()[1]) for line in proc.stderr.splitlines() if line.startswith("maxrss_kib"))
    return json.loads(proc.stdout), wall, rss_kib / 1024


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=16, help="copies in the long log (0: none)")
    ap.add_argument("--keep", type=Path, default=None, help="directory to keep the generated logs in")
    ap.add_argument("--profile", type=Path, default=None, help="a vehicle profile (default today's contract)")
    args = ap.parse_args()
    cal = default_calibration()  # the plant's step
    profile = layout = None
    if args.profile:
        from sbw_can.bus.profile import load_profile

        profile = load_profile(args.profile)
        layout = profile.layout()
    frames_per_s = 450.0  # today's contract
    if profile is not None:
        frames_per_s = sum(1 / s.cycle_s for s in profile.messages.values()) + sum(1 / c for _, c in UNMAPPED)
    duration = math.ceil(args.frames / frames_per_s / SEAMLESS_S) * SEAMLESS_S
    work = args.keep or Path(tempfile.mkdtemp(prefix="sbw-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    meas = measurements(
        Scenario(fault="steer-angle-bias", onset_s=duration / 2, duration_s=duration, seed=1), cal.T_s_s
    )
    if profile is None:
        t, ids, data, _ = frame_arrays(meas, load_layout(), cal.T_s_s)
    else:
        t, ids, data, _ = frame_arrays(meas, layout, cal.T_s_s, 0.0, profile)
        t, ids, data = with_unmapped(t, ids, data, duration)
    log = work / "bench.log"
    frames = write_copies(t, ids, data, duration, 1, log)
    long_log = work / "bench-long.log"
    long_frames = write_copies(t, ids, data, duration, args.repeat, long_log) if args.repeat else 0
    print(
        f"generated {frames} frames ({duration:g} s of bus time, {log.stat().st_size / 1e6:.1f} MB)"
        + (f" and {long_frames} frames ({long_log.stat().st_size / 1e6:.0f} MB)" if long_frames else "")
        + f" in {time.perf_counter() - t0:.1f} s"
    )

    tiny = work / "tiny.log"
    cycle = t < 0.020  # one cycle of the slowest message: every input once
    write_copies(t[cycle], ids[cycle], data[cycle], duration, 1, tiny)
    # 4 steps, all warm-up: replay says so with exit 3 (never ACTIVE), which is no failure here
    startup = min(replay_process(tiny, work / "tiny-out.log", (0, 3), args.profile)[1] for _ in range(3))
    print(f"start-up: {startup:.3f} s (best of 3 replays of a {int(cycle.sum())}-frame log)")
    rep, wall, rss = replay_process(log, work / "out.log", profile=args.profile)
    print(
        f"replay 1x: {rep['frames']} frames, {rep['steps']} steps, {rep['diagnosis']} at "
        f"{rep['detection_time_s']} s (fault at {duration / 2:g} s), {wall:.2f} s end to end "
        f"(of which reading and diagnosing {rep['seconds']:.2f} s, start-up {wall - rep['seconds']:.2f} s), "
        f"peak memory {rss:.0f} MiB"
    )
    fps_1 = rep["frames"] / wall
    fps_long = None
    if long_frames:
        rep_l, wall_l, rss_l = replay_process(long_log, work / "out-long.log", profile=args.profile)
        fps_long = rep_l["frames"] / wall_l
        print(
            f"replay {args.repeat}x: {rep_l['frames']} frames, {rep_l['steps']} steps, {rep_l['diagnosis']}, "
            f"{wall_l:.2f} s end to end (reading and diagnosing {rep_l['seconds']:.2f} s), "
            f"peak memory {rss_l:.0f} MiB"
        )
        (work / "out-long.log").unlink()
    n_base, base_s, base_diag = baseline(log, profile)
    base_fps = n_base / base_s
    print(f"baseline: {n_base} frames, {base_diag}, {base_s:.2f} s")
    print(f"replay 1x {fps_1:,.0f} frames/s end to end, ratio {fps_1 / base_fps:.2f} to the baseline")
    if fps_long is not None:
        print(f"replay {args.repeat}x {fps_long:,.0f} frames/s end to end, ratio {fps_long / base_fps:.2f}")
    print(f"baseline {base_fps:,.0f} frames/s (target: replay >= 1,000,000 frames/s and >= 4x)")
    if args.keep is None:
        for p in (log, long_log, work / "out.log", tiny, work / "tiny-out.log"):
            p.unlink(missing_ok=True)
    best = fps_long if fps_long is not None else fps_1
    print(
        json.dumps(
            {
                "frames": long_frames or rep["frames"],
                "replay_frames_per_s": round(best),
                "baseline_frames_per_s": round(base_fps),
                "ratio": round(best / base_fps, 3),
                "startup_s": round(startup, 3),
                "frames_1x": rep["frames"],
                "replay_1x_frames_per_s": round(fps_1),
                "ratio_1x": round(fps_1 / base_fps, 3),
            }
        )
    )


if __name__ == "__main__":
    main()

"""The cost of authentication (sbw_can.bus.secoc), each figure beside its baseline from the
same run.

Live, per frame: the monitor seals one status frame (`Sealer.seal_bytes`) against its E2E
encode alone (`Transmitter.encode`); the supervisor verifies one (`Verifier.check`)
against its E2E check alone (`Receiver.check`); `cryptography`'s own CMAC of the same
10 bytes (keyed context copied, the anchors review's 0.67 us) as the reference.
Replay, per frame: sealing a block of 4,096 status rows, and the audit of a recording
(`Verifier.check_block`) over its link frames.
End to end: `sbw-can replay LOG --output OUT --json` on the benchmark log of
scripts/bench_replay.py (default 16 M frames), without and with `--key-dir`; then a
recording of the bus as it is with the monitor on it (the inputs, the sealed status,
residuals and sync frames, merged by time) replayed with `--key-dir`, which verifies its
status frames too.
Secured inputs (a profile's [auth], sbw_can.bus.secured_inputs): the guard's check of a
live batch of one frame and of a replay block of 4,096, and `sbw-can replay` of an
emulated log of tests/data/secured.toml (ESC_Yaw and ESC_Speed secured, every copy with
freshness values of its own) with `--key-dir`, beside the same log read by the bundled
profile, which verifies nothing.

Usage: python scripts/bench_auth.py [--frames 1000000] [--repeat 16] [--keep DIR]
"""

from __future__ import annotations

import argparse
import heapq
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def per_call_us(fn, n: int) -> float:
    """Best of 5 rounds of n calls, microseconds per call."""
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def micro() -> dict[str, float]:
    from cryptography.hazmat.primitives import cmac
    from cryptography.hazmat.primitives.ciphers import algorithms

    from sbw_can.bus.codec import Receiver, Transmitter
    from sbw_can.bus.contract import load_layout
    from sbw_can.bus.keys import Key
    from sbw_can.bus.secoc import sealer_for, verifier_for

    lay = load_layout()
    key = Key("diag", os.urandom(16), "bench")
    sealer, verifier = sealer_for(lay, "diag", key, None), verifier_for(lay, "diag", key, None)
    verifier.check(*sealer.sync_frame())
    tx, rx = Transmitter(lay), Receiver(lay, ("DIAG_FaultStatus",))
    status = {"Diagnosis": 0, "MonitorState": 1, "SlowFault": 0}
    frames = [sealer.seal_bytes(tx.encode("DIAG_FaultStatus", status)[1]) for _ in range(20_000)]
    keyed = cmac.CMAC(algorithms.AES(key.secret))
    msg = bytes(10)

    def reference() -> bytes:
        c = keyed.copy()
        c.update(msg)
        return c.finalize()

    out = {
        "e2e_encode_us": per_call_us(lambda: tx.encode("DIAG_FaultStatus", status), 20_000),
        "encode_and_seal_us": per_call_us(
            lambda: sealer.seal_bytes(tx.encode("DIAG_FaultStatus", status)[1]), 20_000
        ),
        "cryptography_cmac_us": per_call_us(reference, 20_000),
    }
    out["e2e_check_us"] = per_call_us(lambda: rx.check(0.0, 0x090, frames[0]), 20_000)
    # verify in order: each call takes the next frame of the sealed stream
    best = float("inf")
    for _ in range(5):
        v = verifier_for(lay, "diag", key, None)
        v.last = sealer.freshness.next - len(frames) - 1
        t0 = time.perf_counter()
        for f in frames:
            v.check(0x090, f)
        best = min(best, (time.perf_counter() - t0) / len(frames))
        assert v.counts[next(iter(v.counts))] == len(frames)
    out["verify_us"] = best * 1e6
    rows = np.zeros((4096, 8), dtype=np.uint8)
    out["seal_block_ns_per_frame"] = per_call_us(lambda: sealer.seal(rows), 50) * 1e3 / 4096
    ids = np.full(4096, sealer.status_id, dtype=np.int64)
    dlen = np.full(4096, 8, dtype=np.int64)
    block = np.zeros((4096, 8), dtype=np.uint8)
    audit = verifier_for(lay, "diag", key, None)
    audit.check(*sealer.sync_frame())
    sealer.seal(block)
    t0 = time.perf_counter()
    audit.check_block(ids, block, dlen)
    out["audit_block_ns_per_frame"] = (time.perf_counter() - t0) * 1e9 / 4096
    return out


def replay_json(log: Path, out: Path, *more: str) -> tuple[dict, float]:
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "sbw_can", "replay", str(log), "--output", str(out), "--json", *more],
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    if proc.returncode not in (0,):
        raise SystemExit(f"replay failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return json.loads(proc.stdout), wall


def merged(a: Path, b: Path, out: Path) -> int:
    """Two candump logs merged by timestamp: the bus with the monitor's frames on it."""

    def key(line: bytes) -> float:
        return float(line[1 : line.index(b")")])

    n = 0
    with open(a, "rb") as fa, open(b, "rb") as fb, open(out, "wb") as fo:
        for line in heapq.merge(fa, fb, key=key):
            fo.write(line)
            n += 1
    return n


def end_to_end(args: argparse.Namespace) -> dict:
    spec = importlib.util.spec_from_file_location("bench_replay", ROOT / "scripts" / "bench_replay.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    work = args.keep or Path(tempfile.mkdtemp(prefix="sbw-auth-"))
    work.mkdir(parents=True, exist_ok=True)
    keys = work / "keys"
    if not (keys / "vehicle.key").exists():
        cmd = [sys.executable, "-m", "sbw_can", "keygen", str(keys), "--force"]
        subprocess.run(
            [*cmd, "--link", "diag", "--link", "sup", "--link", "vehicle"], check=True, capture_output=True
        )
    from sbw_can.bus.contract import load_layout
    from sbw_can.sim.calibration import default_calibration
    from sbw_can.sim.emulator import frame_arrays
    from sbw_can.sim.scenario import Scenario
    from sbw_can.sim.simulate import measurements

    cal = default_calibration()
    duration = np.ceil(args.frames / 450.0 / bench.SEAMLESS_S) * bench.SEAMLESS_S
    meas = measurements(
        Scenario(fault="steer-angle-bias", onset_s=duration / 2, duration_s=duration, seed=1), cal.T_s_s
    )
    t, ids, data, _ = frame_arrays(meas, load_layout(), cal.T_s_s)
    log = work / f"bench-{args.repeat}.log"
    if not log.exists():
        bench.write_copies(t, ids, data, duration, max(args.repeat, 1), log)
    res = {}
    for name, more in (("plain", ()), ("sealed", ("--key-dir", str(keys)))):
        s, wall = replay_json(log, work / f"out-{name}.log", *more)
        res[name] = {
            "frames": s["frames"],
            "wall_s": round(wall, 2),
            "frames_per_s": round(s["frames"] / wall),
        }
        print(
            f"replay {name:>6s}: {s['frames']} frames, {wall:.2f} s, "
            f"{s['frames'] / wall / 1e6:.2f} M frames/s end to end ({s['diagnosis']})",
            flush=True,
        )
    bus = work / "bus.log"
    n = merged(log, work / "out-sealed.log", bus)
    s, wall = replay_json(bus, work / "out-bus.log", "--key-dir", str(keys))
    res["recorded_bus"] = {
        "frames": s["frames"],
        "wall_s": round(wall, 2),
        "frames_per_s": round(s["frames"] / wall),
        "authentication": s["authentication"],
    }
    print(
        f"replay of the recorded bus ({n} frames, status frames verified): {wall:.2f} s, "
        f"{s['frames'] / wall / 1e6:.2f} M frames/s; {s['authentication']}",
        flush=True,
    )
    res.update(secured_inputs(args, keys, work))
    return res


def secured_inputs(args: argparse.Namespace, keys: Path, work: Path) -> dict:
    from sbw_can.bus.frames import Frames
    from sbw_can.bus.keys import read_key
    from sbw_can.bus.logs import write_frames
    from sbw_can.bus.profile import load_profile
    from sbw_can.bus.secured_inputs import InputGuard, InputSealer
    from sbw_can.sim.emulator import frame_arrays
    from sbw_can.sim.scenario import Scenario
    from sbw_can.sim.simulate import measurements

    profile = load_profile(ROOT / "tests" / "data" / "secured.toml")
    key = read_key(keys / "vehicle.key", "vehicle")
    duration = 600.0
    meas = measurements(Scenario(duration_s=duration, seed=2, speed_m_s=20.0), 0.005)
    sealer, log = InputSealer(profile.auth, key), work / f"secured-{args.repeat}.log"
    per_copy = round(duration / 0.01)  # frames of the fastest secured message (ESC_Yaw)
    one_copy = frame_arrays(meas, profile.layout(), 0.005, 0.0, profile, InputSealer(profile.auth, key))
    copies = -(-args.frames * max(args.repeat, 1) // len(one_copy.t))  # as many frames as the other log
    if not log.exists():
        with open(log, "wb") as out:
            for c in range(copies):
                sealer.base = c * 2 * (per_copy + 1)  # each copy's values above the last's
                f = frame_arrays(meas, profile.layout(), 0.005, c * duration, profile, sealer)
                write_frames(out, f.t, f.ids, f.data, "vcan0", f.lens)
    # the guard alone: a live batch of one ESC_Yaw frame, and a block of 4,096 frames
    f = one_copy
    block = Frames.empty(4096)
    for k in range(4096):
        block.put(k, float(f.t[k]), int(f.ids[k]), 0, f.data[k, : f.lens[k]].tobytes())
    guard = InputGuard(profile.auth, key, None)
    guard.screen(block, 4096)  # synced by the block's first frames
    t0 = time.perf_counter()
    guard.screen(block, 4096)  # the same frames again: replays, each judged alone
    replayed_us = (time.perf_counter() - t0) * 1e6
    fresh = InputGuard(profile.auth, key, None)
    t0 = time.perf_counter()
    fresh.screen(block, 4096)
    block_ns = (time.perf_counter() - t0) * 1e9 / 4096
    one = Frames.empty(1)
    yaw = np.flatnonzero(f.ids == 0x0C0)
    state = InputGuard(profile.auth, key, None)
    state.screen(block, int(yaw[0]) + 1)  # synced
    k = iter(yaw[1:])

    def live() -> None:
        r = next(k)
        one.put(0, float(f.t[r]), 0x0C0, 0, f.data[r, :8].tobytes())
        state.screen(one, 1)

    live_us = per_call_us(live, 2000)
    res = {"guard_live_frame_us": round(live_us, 2), "guard_block_ns_per_frame": round(block_ns, 1),
           "guard_block_of_replays_us": round(replayed_us)}  # fmt: skip
    print(f"secured inputs: a live batch of one secured frame {live_us:.1f} us; a replay block "
          f"{block_ns:.0f} ns a frame (4,096; of replays: {replayed_us / 1e3:.1f} ms)")  # fmt: skip
    secured = ("--profile", str(ROOT / "tests" / "data" / "secured.toml"), "--key-dir", str(keys))
    for name, more in (("unverified", ()), ("verified", secured)):
        s, wall = replay_json(log, work / f"out-in-{name}.log", *more)
        res[f"inputs_{name}"] = {"frames": s["frames"], "wall_s": round(wall, 2),
                                 "frames_per_s": round(s["frames"] / wall)}  # fmt: skip
        rate = s["frames"] / wall / 1e6
        print(f"replay of secured inputs, {name:>10s}: {s['frames']} frames, {wall:.2f} s, "
              f"{rate:.2f} M frames/s ({s.get('authentication', {})})", flush=True)  # fmt: skip
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=16)
    ap.add_argument("--keep", type=Path, default=None)
    args = ap.parse_args()
    m = micro()
    print(
        f"live, one frame: E2E encode {m['e2e_encode_us']:.2f} us, "
        f"encode + seal {m['encode_and_seal_us']:.2f} us; "
        f"E2E check {m['e2e_check_us']:.2f} us, verify {m['verify_us']:.2f} us; "
        f"cryptography CMAC (keyed copy) {m['cryptography_cmac_us']:.2f} us"
    )
    print(
        f"replay, per frame: seal in blocks of 4096 {m['seal_block_ns_per_frame']:.0f} ns, "
        f"audit {m['audit_block_ns_per_frame']:.0f} ns",
        flush=True,
    )
    print(json.dumps({"micro": {k: round(v, 3) for k, v in m.items()}, "replay": end_to_end(args)}))


if __name__ == "__main__":
    main()

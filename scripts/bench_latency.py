"""Latency of the monitor on SocketCAN: frame in -> DIAG_FaultStatus out, and its CPU share.
Starts `sbw-can monitor -i socketcan -c vcan0` as a process, plays the emulator's frames
onto vcan0 from this process for --seconds, records the bus with `candump -L` (kernel
timestamps; a Python recorder loses frames in the emulated guest), and reports, per
status frame:
  processing latency: the status frame's timestamp minus that of the last input frame
                      before it (the frame that let the step run: receive, step, send);
  data age:           minus the SBW_Actuator frame whose values the step used (step k
                      uses the k-th actuator frame: the steps follow its slots).
CPU share: the monitor's user+system time over the wall time of the run (/proc).
Inside ../shared/tools/vcan-vm the guest is emulated in software (~16x slower than the
host), so these are not hardware figures; they are printed as such.
Last line: {"p50_ms": ..., "p99_ms": ..., "p999_ms": ..., "cpu_share": ..., ...}
Usage: python scripts/bench_latency.py [--seconds 20] [--channel vcan0]
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can

from sbw_can.bus.contract import INPUTS, load_layout
from sbw_can.sim.emulator import frames_from, send_live
from sbw_can.sim.params import load_settings
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def percentile(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--channel", default="vcan0")
    args = ap.parse_args()
    layout = load_layout()
    T_s = float(load_settings()["core"]["T_s_s"])
    meas = measurements(Scenario(duration_s=args.seconds, seed=21), T_s, cache=True)
    name = f"sbw-lat-{os.getpid()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)  # abstract namespace: the VM's 9p file systems take no sockets
    sock.settimeout(600)
    mon = subprocess.Popen(
        [sys.executable, "-m", "sbw_can", "monitor", "-i", "socketcan", "-c", args.channel],
        env={**os.environ, "NOTIFY_SOCKET": "@" + name},
        stderr=subprocess.DEVNULL,
    )
    while sock.recv(64) != b"READY=1":
        pass
    tx = can.Bus(interface="socketcan", channel=args.channel)
    # Encoded before the clock starts: the first encode loads compiled code (seconds in
    # the guest), and the drift-free sender would then dump that backlog back to back.
    frames = list(frames_from(meas, layout, T_s))
    # tmpfs: the guest's /tmp is 9p, where candump's writes fall behind the bus
    tmp = Path("/dev/shm") if Path("/dev/shm").is_dir() else Path(tempfile.gettempdir())
    rec = tmp / f"{name}.log"
    with rec.open("w") as out:
        dump = subprocess.Popen(["candump", "-L", args.channel], stdout=out, stderr=subprocess.DEVNULL)
        time.sleep(0.5)  # candump up before the first frame
        cpu0, wall0 = cpu_seconds(mon.pid), time.monotonic()
        send_live(tx, frames)
        cpu1, wall1 = cpu_seconds(mon.pid), time.monotonic()
        time.sleep(0.3)
        dump.send_signal(signal.SIGINT)
        dump.wait(timeout=10)
    mon.terminate()
    mon.wait(timeout=10)
    tx.shutdown()
    seen = [(m.timestamp, m.arbitration_id) for m in can.io.CanutilsLogReader(str(rec))]
    rec.unlink()
    input_ids = {layout.frame_id(n) for n in INPUTS}
    inputs = sorted(t for t, i in seen if i in input_ids)
    actuator = sorted(t for t, i in seen if i == layout.frame_id("SBW_Actuator"))
    # the steps' status frames: before the first input the monitor announces itself (INIT)
    diag = sorted(t for t, i in seen if i == layout.frame_id("DIAG_FaultStatus") and t >= actuator[0])
    t_last_input = inputs[-1]
    proc, age = [], []
    for k, t in enumerate(diag):
        if t > t_last_input or k >= len(actuator):
            break  # after the traffic the monitor steps on the silence timer: not frame-driven
        j = bisect.bisect_left(inputs, t) - 1
        if j >= 0:
            proc.append(1000 * (t - inputs[j]))
            age.append(1000 * (t - actuator[k]))
    share = (cpu1 - cpu0) / (wall1 - wall0)
    vm = (
        "software-emulated VM: not hardware figures"
        if not Path("/dev/kvm").exists() or os.environ.get("VCANVM")
        else "this machine"
    )
    print(
        f"{len(diag)} status frames, {len(inputs)} input frames ({len(actuator)} actuator) over"
        f" {wall1 - wall0:.1f} s ({vm})"
    )
    print(
        f"processing latency (last input frame -> status frame): p50 {percentile(proc, 0.5):.3f} ms, "
        f"p99 {percentile(proc, 0.99):.3f} ms, p99.9 {percentile(proc, 0.999):.3f} ms"
    )
    print(
        f"data age (actuator frame used -> status frame): p50 {percentile(age, 0.5):.3f} ms, "
        f"p99 {percentile(age, 0.99):.3f} ms, p99.9 {percentile(age, 0.999):.3f} ms"
    )
    print(f"monitor CPU share: {100 * share:.1f} % of one core")
    print(
        json.dumps(
            {
                "p50_ms": round(percentile(proc, 0.5), 3),
                "p99_ms": round(percentile(proc, 0.99), 3),
                "p999_ms": round(percentile(proc, 0.999), 3),
                "data_age_p50_ms": round(percentile(age, 0.5), 3),
                "data_age_p99_ms": round(percentile(age, 0.99), 3),
                "cpu_share": round(share, 4),
                "status_frames": len(diag),
                "actuator_frames": len(actuator),
                "note": vm,
            }
        )
    )


if __name__ == "__main__":
    main()

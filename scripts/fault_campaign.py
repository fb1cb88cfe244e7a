"""The faults a daemon meets in a vehicle, on a real kernel's vcan0 (issue 15, part 2): run
in the CI guest, `../shared/tools/vcan-vm python scripts/fault_campaign.py`. One session
(candump records, emulator, monitor, supervisor as a user starts them), then each fault in
turn; prints one row per fault: what was done, what was expected, what was measured,
pass or fail.

Rows (this first part of the campaign; the interface, flood and authenticated rows are
tests/test_vcan.py's today and come here with the SecOC work):
- a forged DIAG_FaultStatus (valid E2E CRC, the next counter, Diagnosis YAW_RATE_SENSOR),
  sent by another node without any key: the supervisor's mode must not move;
- the emulator stopped (SIGSTOP) for 300 ms, then continued: no diagnosis;
- the monitor killed (SIGKILL): the supervisor in SAFE_STOP within 60 ms of its last frame;
- the monitor started again, as systemd's Restart= does: time to READY=1 and to its first
  ACTIVE status frame.

The guest runs Python ~16-20x slower than the host: its times are not hardware figures.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.vcan_scenarios import CAMPAIGN, GUEST_SUPERVISOR, emulate_args  # the harness lives in tests/
from tests.vcan_support import (
    BUS,
    SBW,
    Notify,
    end_record,
    good,
    read_candump,
    record,
    start,
    stop,
    vcan_reason,
    workdir,
)

SAFE_STOP, NORMAL = 4, 0


def forged_status(contract, last_counter: int) -> bytes:
    """What any node on the bus can send: DIAG_FaultStatus naming the yaw-rate sensor, its
    E2E Profile 1 counter the next one, its CRC computed (the Data ID is in the DBC)."""
    from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_protect

    from sbw_can.bus.codec import Transmitter

    _, data = Transmitter(contract.layout).encode(
        "DIAG_FaultStatus",
        {"Residual1": 0.0, "Residual2": 3.0, "Diagnosis": 2, "MonitorState": 1, "SlowFault": 0},
    )
    b = bytearray(data)
    b[1] = (b[1] & 0xF0) | ((last_counter + 1) % 15)
    e2e_p01_protect(b, contract.message("DIAG_FaultStatus").frame_id, data_id_mode=E2E_P01_DATAID_BOTH,
                    increment_counter=False)  # fmt: skip
    return bytes(b)


def last_status(bus, diag_id: int, timeout: float = 5.0) -> bytes:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        msg = bus.recv(0.5)
        if msg is not None and msg.arbitration_id == diag_id:
            return bytes(msg.data)
    raise TimeoutError("no DIAG_FaultStatus on the bus")


def time_to_ready(bus_args: list[str]) -> float:
    """Seconds from starting `sbw-can monitor` to its READY=1."""
    import subprocess

    notify = Notify()
    t0 = time.monotonic()
    proc = subprocess.Popen([*SBW, "monitor", *bus_args], stderr=subprocess.DEVNULL,
                            env={**os.environ, "NOTIFY_SOCKET": notify.path})  # fmt: skip
    try:
        notify.wait(b"READY=1", timeout=120)
        return time.monotonic() - t0
    finally:
        stop(proc)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--keep", type=Path, default=None, help="copy the records and logs here")
    args = ap.parse_args()
    reason = vcan_reason()
    if reason:  # the host: only the restart's row, on python-can's virtual bus
        print(f"fault campaign: {reason}; here only the monitor's restart, on a virtual bus", file=sys.stderr)
        took = [time_to_ready(["-i", "virtual", "-c", "campaign"]) for _ in range(3)]
        print("| done | expected | measured | result |\n|---|---|---|---|")
        measured, result = ", ".join(f"{t:.2f} s" for t in took), "pass" if max(took) <= 2.0 else "FAIL"
        print(f"| monitor started on a virtual bus, 3 times | READY=1 within 2 s | {measured} | {result} |")
        return 0 if max(took) <= 2.0 else 1
    import can

    from sbw_can.bus.contract import load_contract

    contract = load_contract()
    diag_id = contract.message("DIAG_FaultStatus").frame_id
    d = workdir()
    rec = d / "candump.log"
    dump = record(rec)
    notify = Notify()
    mon = start([*SBW, "monitor", *BUS], d / "monitor.err", {"NOTIFY_SOCKET": notify.path})
    sup = start([*SBW, "supervise", *BUS, *GUEST_SUPERVISOR], d / "supervisor.err")
    notify.wait(b"READY=1", timeout=600)
    emu = start([*SBW, "emulate", *BUS, *emulate_args(CAMPAIGN)], d / "emulator.err")
    bus = can.Bus(interface="socketcan", channel=BUS[-1], receive_own_messages=False)
    events: dict[str, float] = {}
    try:
        # wait for the monitor's ACTIVE frames (the emulator starts slowly in the guest)
        t_end = time.monotonic() + 600
        while time.monotonic() < t_end:
            data = last_status(bus, diag_id, 60)
            if contract.message("DIAG_FaultStatus").decode(data, decode_choices=False)["MonitorState"] == 1:
                break
        time.sleep(3.0)
        data = last_status(bus, diag_id)
        forged = forged_status(contract, data[1] & 0x0F)
        events["forged"] = time.time()
        bus.send(can.Message(arbitration_id=diag_id, data=forged, is_extended_id=False))
        time.sleep(1.0)
        sup.send_signal(signal.SIGUSR1)  # an operator's reset, should the forgery have moved it
        time.sleep(2.0)
        events["sigstop"] = time.time()
        emu.send_signal(signal.SIGSTOP)
        time.sleep(0.3)
        emu.send_signal(signal.SIGCONT)
        events["sigcont"] = time.time()
        time.sleep(3.0)
        sup.send_signal(signal.SIGUSR1)
        time.sleep(2.0)
        events["sigkill"] = time.time()
        os.kill(mon.pid, signal.SIGKILL)
        mon.wait(timeout=30)
        time.sleep(1.0)
        events["restart"] = time.time()
        notify2 = Notify()
        mon = start([*SBW, "monitor", *BUS], d / "monitor2.err", {"NOTIFY_SOCKET": notify2.path})
        notify2.wait(b"READY=1", timeout=600)
        events["ready"] = time.time()
        time.sleep(5.0)
    finally:
        bus.shutdown()
        for proc in (mon, emu, sup):
            if proc.poll() is None:
                stop(proc)
        time.sleep(0.3)
        end_record(dump)
    frames = read_candump(rec)
    modes = [(t, sig["Mode"]) for t, _, sig in good(frames, contract, "SUP_State")]
    status = [(t, sig) for t, _, sig in good(frames, contract, "DIAG_FaultStatus")]
    rows = []

    def row(done: str, expected: str, measured: str, ok: bool) -> None:
        rows.append((done, expected, measured, "pass" if ok else "FAIL"))

    t0, t1 = events["forged"], events["forged"] + 1.0
    moved = sorted({m for t, m in modes if t0 < t < t1} - {NORMAL})
    row("forged DIAG_FaultStatus, no key (valid CRC, next counter, YAW_RATE_SENSOR)",
        "supervisor stays NORMAL", f"modes after it: {moved or 'NORMAL only'}", not moved)  # fmt: skip
    t0, t1 = events["sigstop"], events["sigcont"] + 2.0
    named = sorted({s["Diagnosis"] for t, s in status if t0 < t < t1} - {0})
    states = sorted({s["MonitorState"] for t, s in status if t0 < t < t1})
    row("emulator SIGSTOP 300 ms, SIGCONT", "no diagnosis",
        f"diagnoses {named or 'none'}; monitor states {states}", not named)  # fmt: skip
    last = max(t for t, _ in status if t < events["restart"])
    to_stop = next((t for t, m in modes if m == SAFE_STOP and t > last), None)
    delay = None if to_stop is None else to_stop - last
    took = "never" if delay is None else f"{1000 * delay:.0f} ms"
    row("monitor SIGKILL", "supervisor SAFE_STOP within 60 ms of the last status frame", took,
        delay is not None and delay <= 0.060)  # fmt: skip
    active = next((t for t, s in status if t > events["restart"] and s["MonitorState"] == 1), None)
    ready_s = events["ready"] - events["restart"]
    active_s = "never" if active is None else f"{active - events['restart']:.1f} s"
    row("monitor started again (as Restart= does)", "READY=1, then ACTIVE status frames",
        f"READY=1 after {ready_s:.1f} s, ACTIVE after {active_s} (guest)", active is not None)  # fmt: skip
    print(f"fault campaign on {BUS[-1]} ({time.strftime('%Y-%m-%d')}, qemu guest, software emulation)")
    print("| done | expected | measured | result |\n|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    if args.keep:
        import shutil

        shutil.copytree(d, args.keep / d.name, dirs_exist_ok=True)
    return 0 if all(r[3] == "pass" for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())

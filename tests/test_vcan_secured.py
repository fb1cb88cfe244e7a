"""Secured inputs on a real kernel's SocketCAN (vcan0, in the CI guest): the emulator
sends tests/data/secured.toml's vehicle (ESC_Yaw and ESC_Speed authenticated), the
monitor runs with --profile and --key-dir under its kernel filter, and from 4 s a rogue
node sends after each genuine ESC_Yaw frame a forged one: the next counter, a valid CRC,
20 deg/s, the genuine frame's MAC. The monitor takes the sync frames through its filter,
refuses every forged frame and never diagnoses."""

from __future__ import annotations

import ast
import os
import re
import threading
import time
from pathlib import Path

import can

from tests.vcan_scenarios import SECURED, emulate_args
from tests.vcan_support import (
    BUS,
    IFACE,
    SBW,
    Notify,
    end_record,
    keep,
    read_candump,
    record,
    start,
    stop,
    vcan_marks,
    workdir,
)

pytestmark = vcan_marks()
PROFILE = Path(__file__).resolve().parent / "data" / "secured.toml"
YAW, ROGUE_FROM_S = 0x0C0, 4.0


def _rogue(stop: threading.Event, sent: list[bytes]) -> None:
    from sbw_can.bus.profile import load_profile

    e2e = load_profile(PROFILE).messages["ESC_Yaw"].protection
    bus = can.Bus(interface="socketcan", channel=IFACE, can_filters=[{"can_id": YAW, "can_mask": 0x7FF}])
    t_first = None
    try:
        while not stop.is_set():
            msg = bus.recv(0.1)
            if msg is None or msg.arbitration_id != YAW or len(msg.data) != 8:
                continue
            t_first = t_first if t_first is not None else msg.timestamp
            if msg.timestamp - t_first < ROGUE_FROM_S or bytes(msg.data) in sent:
                continue  # before its start, or its own frame looped back
            data = bytearray(msg.data)
            data[1] = (data[1] & 0xF0) | ((data[1] & 0x0F) + 1) % 15
            data[2:4] = (2000).to_bytes(2, "little", signed=True)
            e2e.seal(YAW, data)
            sent.append(bytes(data))
            bus.send(can.Message(arbitration_id=YAW, data=bytes(data), is_extended_id=False))
    finally:
        bus.shutdown()


def test_forged_yaw_frames_on_vcan0_are_refused_and_never_diagnosed():
    d = workdir()
    keys, state_mon, state_emu = d / "keys", d / "state-monitor", d / "state-emulator"
    keys.mkdir(mode=0o700)
    for link in ("vehicle", "diag"):  # the inputs' key, and the monitor's own status link's
        (keys / f"{link}.key").write_text(os.urandom(16).hex())
        os.chmod(keys / f"{link}.key", 0o600)
    auth = ["--profile", str(PROFILE), "--key-dir", str(keys)]
    rec = d / "candump.log"
    dump = record(rec)
    notify = Notify()
    mon = start([*SBW, "monitor", *BUS, *auth, "--state-dir", str(state_mon)], d / "monitor.err",
                {"NOTIFY_SOCKET": notify.path})  # fmt: skip
    notify.wait(b"READY=1", timeout=300)
    halt, sent = threading.Event(), []
    rogue = threading.Thread(target=_rogue, args=(halt, sent))
    rogue.start()
    emu = start([*SBW, "emulate", *BUS, *auth, "--state-dir", str(state_emu), *emulate_args(SECURED)],
                d / "emulator.err")  # fmt: skip
    emu.wait(timeout=SECURED["duration"] + 300)
    time.sleep(0.5)
    halt.set()
    rogue.join(5)
    stop(mon)
    end_record(dump)
    keep(d)
    err = (d / "monitor.err").read_text()
    counts = re.search(r"secured inputs: (\{.*\})", err)
    assert counts is not None, err[-3000:]
    seen = ast.literal_eval(counts[1])  # the monitor's log of its counts: {'ESC_Yaw': {'SYNCED': n, ...}}
    yaw = seen["ESC_Yaw"]
    print(f"secured inputs on vcan0: rogue sent {len(sent)}, monitor's verdicts {seen}")
    assert yaw["SYNCED"] >= SECURED["duration"] - 2 and seen["ESC_Speed"]["SYNCED"] >= SECURED["duration"] - 2
    assert len(sent) > 300 and yaw["AUTH_FAILED"] >= len(sent) - 2, (len(sent), seen, err[-3000:])
    assert yaw["OK"] >= 100 * (SECURED["duration"] - 1)  # the genuine frames taken
    frames = read_candump(rec)
    status = [b for _, i, b in frames if i == 0x090]
    assert status and all(b[2] & 0x0F == 0 for b in status), "a diagnosis under a forged yaw rate"
    assert any((b[2] >> 4) & 0x0F == 1 for b in status)  # ACTIVE before the rogue came

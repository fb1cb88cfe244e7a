"""The faults a daemon meets in a vehicle, on a real kernel's vcan0 (issue 15, part 2): run
in the CI guest, `../shared/tools/vcan-vm python scripts/fault_campaign.py`. One session
(candump records, emulator, monitor, supervisor as a user starts them, the status links
authenticated with keys of `sbw-can keygen`), then each fault in turn; prints one row per
fault: what was done, what was expected, what was measured, pass or fail.

Rows:
- forged DIAG_FaultStatus without the key (valid E2E CRC, next counter, YAW_RATE_SENSOR)
  once; a rogue with its own counter at 100 Hz for 2 s; the monitor's own frames, recorded,
  sent again 1 s later; forged SUP_State (Mode SAFE_STOP): none moves the supervisor, each
  is refused (the recording audited with the keys);
- the emulator stopped (SIGSTOP) for 300 ms, then continued: no diagnosis;
- `ip link set vcan0 down`, 2 s, `up`: both daemons live, status frames come back, the
  supervisor reads the silence as SAFE_STOP;
- cangen's flood for --flood-s (60 s; the issue's 600), a frame every --flood-gap ms (0.222:
  4,500 frames/s, a 500 kbit/s bus full; 0: as fast as it goes): the bus's rate (interface
  counters), status frames missed (E2E counter gaps), diagnoses, steps ACTIVE, monitor CPU;
- the monitor killed (SIGKILL): the supervisor in SAFE_STOP within 60 ms of its last frame;
- the monitor started again, as systemd's Restart= does: time to READY=1 and to ACTIVE; its
  freshness above every value sent before; the supervisor, reset, takes its frames again.

The guest runs Python ~16-20x slower than the host: its times are not hardware figures.
"""

from __future__ import annotations

import argparse
import itertools
import os
import re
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
    authentic,
    end_record,
    read_candump,
    record,
    start,
    stop,
    vcan_reason,
    workdir,
)

SAFE_STOP, NORMAL = 4, 0


def forged(contract, name: str, signals: dict, counter: int) -> bytes:
    """What any node on the bus can send: a frame of our message with its E2E Profile 1
    counter as it likes and its CRC computed (the Data ID is in the DBC), no key."""
    from sbw_can.bus.codec import Transmitter

    tx = Transmitter(contract.layout)
    tx._counter[name] = counter % 15
    return tx.encode(name, signals)[1]


def last_status(bus, diag_id: int, timeout: float = 5.0) -> bytes:
    """The first status frame received from now on (not one queued before: see capture)."""
    t_end, t_wall = time.monotonic() + timeout, time.time()
    while time.monotonic() < t_end:
        msg = bus.recv(0.5)
        if msg is not None and msg.arbitration_id == diag_id and msg.timestamp >= t_wall:
            return bytes(msg.data)
    raise TimeoutError("no DIAG_FaultStatus on the bus")


def capture(bus, ids: tuple[int, ...], seconds: float) -> list:
    """The frames of these identifiers seen for `seconds`: (monotonic time, id, data). The
    socket's queue holds frames of long before (the campaign's bus reads only now and
    then): those received before the start (kernel stamps) are not taken."""
    out, t_end, t_wall = [], time.monotonic() + seconds, time.time()
    while time.monotonic() < t_end:
        msg = bus.recv(0.05)
        if msg is not None and msg.arbitration_id in ids and msg.timestamp >= t_wall:
            out.append((time.monotonic(), msg.arbitration_id, bytes(msg.data)))
    return out


def send(bus, frame_id: int, data: bytes) -> None:
    import can

    bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (/proc/PID/stat, fields 14 and 15)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def bus_frames() -> int:
    """Frames the interface has carried (vcan counts each frame sent as received too)."""
    return int(Path(f"/sys/class/net/{BUS[-1]}/statistics/rx_packets").read_text())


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


def host_rows() -> int:
    """Without vcan0: only the restart's row, on python-can's virtual bus."""
    took = [time_to_ready(["-i", "virtual", "-c", "campaign"]) for _ in range(3)]
    print("| done | expected | measured | result |\n|---|---|---|---|")
    measured, result = ", ".join(f"{t:.2f} s" for t in took), "pass" if max(took) <= 2.0 else "FAIL"
    print(f"| monitor started on a virtual bus, 3 times | READY=1 within 2 s | {measured} | {result} |")
    return 0 if max(took) <= 2.0 else 1


NORMAL_STATUS = {"Diagnosis": 0, "MonitorState": 1, "SlowFault": 0}
# a mode change in the supervisor's log: its stamp, then new mode and cause
CHANGE = re.compile(r"(\S+ \S+),(\d{3}) sbw_can\.diag\.supervisor \w+ t=\+\S+ s \w+ -> (\w+): (.*)")
YAW_RATE = {"Diagnosis": 2, "MonitorState": 1, "SlowFault": 0}
FLOOD_ID = 0x7FF


class Session:
    """The daemons on vcan0 with their keys, the recording, and what the campaign did."""

    def __init__(self, d: Path, flood_s: float, flood_gap_ms: str) -> None:
        import subprocess

        from sbw_can.bus.contract import load_contract

        self.d, self.flood_s, self.flood_gap_ms = d, flood_s, flood_gap_ms
        self.contract = c = load_contract()
        self.diag_id, self.diag_sync = (
            c.message(n).frame_id for n in ("DIAG_FaultStatus", "DIAG_FreshnessSync")
        )
        self.keys = d / "keys"
        subprocess.run([*SBW, "keygen", str(self.keys)], check=True, capture_output=True)
        self.events: dict[str, float] = {}
        self.injected = {"diag": 0, "sup": 0}
        self.record = d / "candump.log"  # one, through the interface's down and up
        self.dump = record(self.record, without=FLOOD_ID)
        self.flood_frames = 0  # frames on the bus during the flood, by the interface's counter

    def auth(self, who: str) -> list[str]:
        return ["--key-dir", str(self.keys), "--state-dir", str(self.d / f"state-{who}")]

    def monitor(self, log: str):
        notify = Notify()
        proc = start(
            [*SBW, "monitor", *BUS, *self.auth("monitor")], self.d / log, {"NOTIFY_SOCKET": notify.path}
        )
        notify.wait(b"READY=1", timeout=600)
        return proc

    def mark(self, what: str) -> None:
        self.events[what] = time.time()

    def attacks(self, bus, sup) -> None:
        """Forged once, a rogue at 100 Hz, the monitor's own frames sent again, forged SUP_State."""
        data = last_status(bus, self.diag_id)
        self.mark("forged")
        send(bus, self.diag_id, forged(self.contract, "DIAG_FaultStatus", YAW_RATE, (data[1] & 0x0F) + 1))
        time.sleep(1.0)
        self.mark("rogue")
        for k in range(200):
            send(bus, self.diag_id, forged(self.contract, "DIAG_FaultStatus", YAW_RATE, k))
            time.sleep(0.010)
        self.mark("rogue_end")
        time.sleep(1.0)
        recorded = capture(bus, (self.diag_id, self.diag_sync), 1.2)
        time.sleep(1.0)
        self.mark("replay")
        t0 = time.monotonic()
        for t, i, data in recorded:
            time.sleep(max(0.0, t0 + (t - recorded[0][0]) - time.monotonic()))
            send(bus, i, data)
        self.mark("replay_end")
        sup_id = self.contract.message("SUP_State").frame_id
        for k in range(5):
            send(bus, sup_id, forged(self.contract, "SUP_State", {"Mode": 4}, k))
        self.injected = {"diag": 201 + len(recorded), "sup": 5}
        time.sleep(1.0)
        sup.send_signal(signal.SIGUSR1)  # an operator's reset, should any of it have moved it
        time.sleep(2.0)

    def link_down_up(self) -> None:
        import subprocess

        self.mark("down")
        subprocess.run(["ip", "link", "set", BUS[-1], "down"], check=True)
        time.sleep(2.0)
        subprocess.run(["ip", "link", "set", BUS[-1], "up"], check=True)
        self.mark("up")

    def flood(self, mon) -> float:
        """cangen for flood_s, a frame every flood_gap_ms; the monitor's CPU share meanwhile."""
        import subprocess

        cpu0, n0, self.events["flood"] = cpu_s(mon.pid), bus_frames(), time.time()
        gen = subprocess.Popen(
            ["cangen", BUS[-1], "-g", self.flood_gap_ms, "-I", f"{FLOOD_ID:X}", "-L", "8", "-D", "r"]
        )
        time.sleep(self.flood_s)
        gen.terminate()
        gen.wait(timeout=10)
        self.mark("flood_end")
        self.flood_frames = bus_frames() - n0
        return (cpu_s(mon.pid) - cpu0) / (self.events["flood_end"] - self.events["flood"])


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--keep", type=Path, default=None, help="copy the records and logs here")
    ap.add_argument("--flood-s", type=float, default=60.0, help="length of the flood (the issue's: 600)")
    ap.add_argument("--flood-gap", default="0.222", metavar="MS", help="cangen's gap (0: as fast as it goes)")
    args = ap.parse_args()
    reason = vcan_reason()
    if reason:
        print(f"fault campaign: {reason}; here only the monitor's restart, on a virtual bus", file=sys.stderr)
        return host_rows()
    import can

    d = workdir()
    s = Session(d, args.flood_s, args.flood_gap)
    mon = s.monitor("monitor.err")
    sup = start([*SBW, "supervise", *BUS, *GUEST_SUPERVISOR, *s.auth("supervisor")], d / "supervisor.err")
    emu = start([*SBW, "emulate", *BUS, *emulate_args(CAMPAIGN | {"duration": 240 + args.flood_s})],
                d / "emulator.err")  # fmt: skip
    bus = can.Bus(interface="socketcan", channel=BUS[-1], receive_own_messages=False)
    cpu = 0.0
    try:
        t_end = time.monotonic() + 600  # the monitor's ACTIVE frames (the emulator starts slowly here)
        while time.monotonic() < t_end:
            data = last_status(bus, s.diag_id, 60)
            if s.contract.message("DIAG_FaultStatus").decode(data, decode_choices=False)["MonitorState"] == 1:
                break
        time.sleep(3.0)
        s.attacks(bus, sup)
        s.mark("sigstop")
        emu.send_signal(signal.SIGSTOP)
        time.sleep(0.3)
        emu.send_signal(signal.SIGCONT)
        s.mark("sigcont")
        time.sleep(3.0)
        bus.shutdown()
        s.link_down_up()
        bus = can.Bus(interface="socketcan", channel=BUS[-1], receive_own_messages=False)
        time.sleep(8.0)
        sup.send_signal(signal.SIGUSR1)
        time.sleep(2.0)
        cpu = s.flood(mon)
        time.sleep(2.0)
        sup.send_signal(signal.SIGUSR1)
        time.sleep(2.0)
        s.mark("sigkill")
        os.kill(mon.pid, signal.SIGKILL)
        mon.wait(timeout=30)
        time.sleep(1.0)
        s.mark("restart")
        mon = s.monitor("monitor2.err")
        s.mark("ready")
        time.sleep(5.0)
        sup.send_signal(
            signal.SIGUSR1
        )  # the SIGKILL's SAFE_STOP reset: the restarted monitor's frames taken?
        s.mark("reset")
        time.sleep(4.0)
        s.mark("end")  # the teardown's SAFE_STOP (the monitor stopped first) is not judged
    finally:
        bus.shutdown()
        for proc in (mon, emu, sup):
            if proc.poll() is None:
                stop(proc)
        time.sleep(0.3)
        end_record(s.dump)
    rows = judge(s, cpu)
    print(f"fault campaign on {BUS[-1]} ({time.strftime('%Y-%m-%d')}, qemu guest, software emulation)")
    print("| done | expected | measured | result |\n|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    if args.keep:
        import shutil

        shutil.copytree(d, args.keep / d.name, dirs_exist_ok=True)
    return 0 if all(r[3] == "pass" for r in rows) else 1


def missed(status) -> int:
    """Status frames missing from a run of them: the gaps of their E2E counter (0..14)."""
    counters = [d[1] & 0x0F for _, d, _ in status]
    return sum((b - a - 1) % 15 for a, b in itertools.pairwise(counters))


def after(t: float | None, t0: float) -> str:
    return "never" if t is None else f"{t - t0:.2f} s"


class Judge:
    """The recording read back, verified with the keys as the receivers verify it."""

    def __init__(self, s: Session) -> None:
        self.s, self.ev, c = s, s.events, s.contract
        self.frames = read_candump(s.record)
        sup, self.sup_counts = authentic(self.frames, c, "sup", s.keys)
        self.modes = [(t, sig["Mode"]) for t, _, sig in sup]
        self.status, self.diag_counts = authentic(self.frames, c, "diag", s.keys)
        self.rows: list[tuple[str, str, str, str]] = []

    def row(self, done: str, expected: str, measured: str, ok: bool) -> None:
        self.rows.append((done, expected, measured, "pass" if ok else "FAIL"))

    def changes(self, t0: float, t1: float) -> list[tuple[str, str]]:
        """The supervisor's mode changes between t0 and t1 as its log gives them: (new
        mode, cause). Its stamps are local time to the millisecond, as time.time()'s."""
        out = []
        for line in (self.s.d / "supervisor.err").read_text().splitlines():
            if m := CHANGE.match(line):
                t = time.mktime(time.strptime(m[1], "%Y-%m-%d %H:%M:%S")) + int(m[2]) / 1000
                if t0 < t < t1:
                    out.append((m[3], m[4]))
        return out

    def refused(self, counts) -> int:
        return sum(n for v, n in counts.items() if v.value in ("AUTH_FAILED", "REPLAYED"))

    def attacks(self) -> None:
        ev = self.ev
        for done, t0, t1 in (
            ("forged DIAG_FaultStatus, no key (valid CRC, next counter, YAW_RATE_SENSOR)", "forged", "rogue"),
            ("rogue DIAG_FaultStatus at 100 Hz for 2 s, its own counter 0, 1, 2, ...", "rogue", "rogue_end"),
            ("the monitor's own frames of 1.2 s, recorded, sent again 1 s later", "replay", "replay_end"),
        ):
            # moved by them: to the forged diagnosis' mode, or for their failed authentication;
            # a change of another cause in the window (the guest's stalls) is shown with it
            got = self.changes(ev[t0], ev[t1] + 0.5)
            ok = not any(new == "REDUNDANT_YAW_RATE_SENSOR" or "authentication" in why for new, why in got)
            said = "; ".join(f"{new} ({why})" for new, why in got) or "NORMAL only"
            self.row(done, "supervisor's mode not moved by them", f"modes: {said}", ok)
        n = self.refused(self.sup_counts)
        self.row(
            "5 forged SUP_State (Mode SAFE_STOP, valid CRC, no key)",
            "each refused by verification",
            f"{n} of 5 refused",
            n == self.s.injected["sup"],
        )

    def stall_and_link(self) -> None:
        ev = self.ev
        during = [sig for t, _, sig in self.status if ev["sigstop"] < t < ev["sigcont"] + 2.0]
        named = sorted({sig["Diagnosis"] for sig in during} - {0})
        states = sorted({sig["MonitorState"] for sig in during})
        self.row(
            "emulator SIGSTOP 300 ms, SIGCONT",
            "no diagnosis",
            f"diagnoses {named or 'none'}; monitor states {states}",
            not named,
        )
        back = next((t for t, _, _ in self.status if t > ev["up"]), None)
        stopped = any(m == SAFE_STOP for t, m in self.modes if ev["down"] < t < ev["up"] + 5.0)
        self.row(
            "ip link set vcan0 down, 2 s, up",
            "status frames again; supervisor SAFE_STOP (silence)",
            f"status frames {after(back, ev['up'])} after up; SAFE_STOP {stopped}",
            back is not None and stopped,
        )

    def flood(self, cpu: float) -> None:
        t0, t1 = self.ev["flood"], self.ev["flood_end"]
        during = [f for f in self.status if t0 <= f[0] <= t1]
        named = sorted({sig["Diagnosis"] for _, _, sig in during} - {0})
        gaps = missed(during)
        rate = self.s.flood_frames / (t1 - t0)  # all of the bus's, the flood's and the rest
        active = sum(sig["MonitorState"] == 1 for _, _, sig in during) / max(len(during), 1)
        self.row(
            f"flood of ID 0x{FLOOD_ID:X}, cangen -g {self.s.flood_gap_ms}, for {t1 - t0:.0f} s",
            "0 status frames missed, no diagnosis",
            f"{rate:,.0f} frames/s on the bus; {len(during)} status frames, {gaps} missed; diagnoses "
            f"{named or 'none'}; inputs intact (ACTIVE) {100 * active:.1f} % of steps; monitor CPU "
            f"{100 * cpu:.0f} % (guest)",
            gaps == 0 and not named and bool(during),
        )

    def kill_and_restart(self) -> None:
        ev, c = self.ev, self.s.contract
        last = max(t for t, _, _ in self.status if t < ev["restart"])
        to_stop = next((t for t, m in self.modes if m == SAFE_STOP and t > last), None)
        delay = None if to_stop is None else to_stop - last
        self.row(
            "monitor SIGKILL",
            "supervisor SAFE_STOP within 60 ms of the last status frame",
            "never" if delay is None else f"{1000 * delay:.0f} ms",
            delay is not None and delay <= 0.060,
        )
        active = next(
            (t for t, _, sig in self.status if t > ev["restart"] and sig["MonitorState"] == 1), None
        )
        sync = c.message("DIAG_FreshnessSync")
        fv = [(t, sync.decode(d)["FreshnessValue"]) for t, i, d in self.frames if i == self.s.diag_sync]
        before = max((v for t, v in fv if t < ev["restart"]), default=0)
        first = min((v for t, v in fv if t > ev["restart"]), default=0)
        normal = [m for t, m in self.modes if ev["reset"] + 1.0 < t < ev["end"]]
        self.row(
            "monitor started again (as Restart= does), supervisor reset",
            "READY=1, ACTIVE; freshness above all before; NORMAL again",
            f"READY=1 after {ev['ready'] - ev['restart']:.1f} s, ACTIVE after {after(active, ev['restart'])} "
            f"(guest); first sync freshness {first} > {before}; NORMAL in {normal.count(NORMAL)} of "
            f"{len(normal)} SUP_State after the reset",
            active is not None and first > before and bool(normal) and set(normal) == {NORMAL},
        )

    def injected(self) -> None:
        inj = self.s.injected
        got = {"diag": self.refused(self.diag_counts), "sup": self.refused(self.sup_counts)}
        verdicts = {v.value: n for v, n in self.diag_counts.items()}
        self.row(
            f"all injected frames ({inj['diag']} on the DIAG link, {inj['sup']} SUP_State)",
            "0 accepted (the recording verified with the keys)",
            f"refused {got['diag']} + {got['sup']}; DIAG link verdicts {verdicts}",
            got == inj,
        )


def judge(s: Session, cpu: float) -> list[tuple[str, str, str, str]]:
    j = Judge(s)
    j.attacks()
    j.stall_and_link()
    j.flood(cpu)
    j.kill_and_restart()
    j.injected()
    return j.rows


if __name__ == "__main__":
    raise SystemExit(main())

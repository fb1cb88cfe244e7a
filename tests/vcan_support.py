"""The harness of the SocketCAN tests (tests/test_vcan.py): whether vcan0 and can-utils are
there, the programs started as a user starts them, candump's records read back."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import can

IFACE = os.environ.get("SBW_VCAN", "vcan0")
TOOLS = ("candump", "cansend", "cangen", "canplayer")
SBW = [sys.executable, "-m", "sbw_can"]
BUS = ["-i", "socketcan", "-c", IFACE]


def vcan_reason() -> str | None:
    """Why the SocketCAN tests cannot run here, or None."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    if not Path(f"/sys/class/net/{IFACE}").exists():
        return f"no {IFACE} interface (sudo bash scripts/setup-vcan.sh, or run in ../shared/tools/vcan-vm)"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        s.bind((IFACE,))
        s.close()
    except OSError as exc:
        return f"cannot open a CAN_RAW socket on {IFACE}: {exc}"
    missing = [t for t in TOOLS if shutil.which(t) is None]
    if missing:
        return f"can-utils missing ({', '.join(missing)}): apt-get install -y can-utils"
    return None


def vcan_marks() -> list:
    """The marks of a SocketCAN test module: `vcan`, and skipped where vcan0 is not there;
    with SBW_REQUIRE_VCAN set (CI, in the VM) a module that cannot run fails instead of
    passing by skipping."""
    import pytest

    reason = vcan_reason()
    if reason is not None and os.environ.get("SBW_REQUIRE_VCAN"):
        raise RuntimeError(f"SBW_REQUIRE_VCAN is set but the SocketCAN tests cannot run: {reason}")
    return [pytest.mark.vcan, pytest.mark.skipif(reason is not None, reason=reason or "")]


def workdir() -> Path:
    """Recordings and logs go to a tmpfs where there is one: in the VM the root file system
    is 9p with dirsync, and candump writing there cannot keep up with the bus."""
    shm = Path("/dev/shm")
    return Path(tempfile.mkdtemp(prefix="sbw-vcan-", dir=shm if shm.is_dir() else None))


def keep(d: Path) -> None:
    """SBW_VCAN_KEEP=DIR: copy a test's recordings and process logs there (out of the VM's tmpfs)."""
    if os.environ.get("SBW_VCAN_KEEP"):
        shutil.copytree(d, Path(os.environ["SBW_VCAN_KEEP"]) / d.name, dirs_exist_ok=True)


class Tail:
    """Waits for a text in a growing file, reading only what was appended."""

    def __init__(self, path: Path) -> None:
        self.path, self.pos, self.buf = path, 0, ""

    def wait_for(self, text: str, timeout: float) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            try:
                with open(self.path) as f:
                    f.seek(self.pos)
                    chunk = f.read()
                    self.pos = f.tell()
            except OSError:
                chunk = ""
            self.buf = (self.buf + chunk)[-200:]
            if text in self.buf:
                self.buf = self.buf[self.buf.index(text) + len(text) :]  # the next wait looks further on
                return
            time.sleep(0.2)
        raise TimeoutError(f"{text!r} not in {self.path}")


class Notify:
    """A NOTIFY_SOCKET the monitor reports READY=1 to: in the abstract namespace, since the
    VM's file systems (9p) take no socket files."""

    def __init__(self) -> None:
        self.path = f"@sbw-test-{uuid.uuid4().hex}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.path[1:])

    def wait(self, what: bytes, timeout: float) -> None:
        self.sock.settimeout(timeout)
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.sock.recv(256) == what:
                return
        raise TimeoutError(what)


def start(args: list[str], log: Path, env: dict | None = None) -> subprocess.Popen:
    """A program with its stderr in `log` (its stdout beside it, as .out)."""
    return subprocess.Popen(
        args,
        stdout=open(log.with_suffix(".out"), "w"),
        stderr=open(log, "w"),
        env={**os.environ, **(env or {})},
    )


def start_monitor(d: Path) -> tuple[subprocess.Popen, Notify]:
    """`sbw-can monitor` on the bus, its stderr in d/monitor.err; the Notify gets its READY=1."""
    notify = Notify()
    mon = start([*SBW, "monitor", *BUS], d / "monitor.err", {"NOTIFY_SOCKET": notify.path})
    return mon, notify


def stop(proc: subprocess.Popen, sig=signal.SIGTERM, timeout: float = 10.0) -> tuple[int, float]:
    """Signal a program; its exit code and how long it took to exit (killed after `timeout`)."""
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        rc = proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        rc = proc.wait()
    return rc, time.monotonic() - t0


def record(path: Path, without: int | None = None) -> subprocess.Popen:
    """candump -L of everything on the bus (but the identifier `without`, refused by the
    kernel's filter before candump's queue: a flood of it cannot make candump drop the
    rest), into path; -D: on through the interface going down and up (without it candump
    ends, and a recording started after `up` misses the first frames)."""
    where = IFACE if without is None else f"{IFACE},{without:03X}~7FF"
    return subprocess.Popen(["candump", "-D", "-L", where], stdout=open(path, "w"), stderr=subprocess.DEVNULL)


def end_record(dump: subprocess.Popen) -> None:
    dump.send_signal(signal.SIGINT)
    dump.wait(timeout=10)


def frame(arbitration_id: int, data: bytes) -> str:
    """A standard frame as cansend takes it: 0A0#0011..."""
    return f"{arbitration_id:03X}#{data.hex()}"


def read_candump(path: Path) -> list[tuple[float, int, bytes]]:
    """(timestamp, id, data) of each frame of a candump -L log, by python-can's reader
    (the timestamps are float() of the text, as written)."""
    with can.io.CanutilsLogReader(path) as reader:
        return [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in reader]


def good(frames, contract, name: str):
    """The frames of one message that pass E2E (random traffic may use its id too), decoded."""
    from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check

    msg = contract.message(name)
    return [
        (t, d, msg.decode(d, decode_choices=False))
        for t, i, d in frames
        if i == msg.frame_id
        and len(d) == 8
        and e2e_p01_check(bytearray(d), i, data_id_mode=E2E_P01_DATAID_BOTH)
    ]


def authentic(frames, contract, link: str, key_dir: Path):
    """The frames of a link's secured message that verify under its key (taken in the
    recording's order, as its receiver takes them) and pass E2E, decoded; and the verdict
    counts of all the link's frames (sbw_can.bus.secoc.Verdict)."""
    from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check

    from sbw_can.bus.keys import load_key
    from sbw_can.bus.secoc import LINK_MESSAGES, Verdict, verifier_for

    verifier = verifier_for(contract.layout, link, load_key(key_dir, link), None)
    msg = contract.message(LINK_MESSAGES[link][0])
    out = []
    for t, i, d in frames:
        if i in (verifier.status_id, verifier.sync_id) and verifier.check(i, d).verdict is Verdict.OK:
            if e2e_p01_check(bytearray(d), i, data_id_mode=E2E_P01_DATAID_BOTH):
                out.append((t, d, msg.decode(d, decode_choices=False)))
    return out, verifier.counts

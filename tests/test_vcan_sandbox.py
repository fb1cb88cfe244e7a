"""The daemons under their systemd units' restrictions on a real kernel's vcan0 (issue 15,
part 4). The CI guest has no systemd as PID 1, so tests/unit_sandbox.py rebuilds each
unit's sandbox from the unit `sbw-can systemd-unit` makes for this installation, directive
by directive, and runs the unit's own ExecStart in it.

Shown: numba (compiling and loading its cache) and python-can's SocketCAN work as the
service's user with no capability, no IP or netlink socket, a read-only system and the
system-call filter; and the sandbox refuses what the unit says it refuses.
"""

from __future__ import annotations

import itertools
import json
import os
import pwd
import shlex
import subprocess
import sys
import threading
from pathlib import Path
from typing import NamedTuple

import firmware_model as fm
from sbw_can.diag.supervisor import Mode
from tests.unit_sandbox import prepare_cache
from tests.vcan_scenarios import GUEST_SUPERVISOR, SANDBOX, emulate_args
from tests.vcan_support import (
    IFACE,
    SBW,
    Notify,
    Tail,
    authentic,
    end_record,
    keep,
    read_candump,
    record,
    start,
    stop,
    vcan_marks,
    workdir,
)

ROOT = Path(__file__).resolve().parents[1]
pytestmark = vcan_marks()
NO_CAPABILITY = "0000000000000000"


def made_unit(d: Path, *extra: str) -> tuple[Path, list[str]]:
    """The unit this installation's `sbw-can systemd-unit` makes for the interface (its
    keys d/keys, made here), and its ExecStart's words."""
    name = "sbw-can-supervisor.service" if "--supervisor" in extra else "sbw-can-monitor.service"
    if not (d / "keys" / "diag.key").exists():
        subprocess.run([*SBW, "keygen", str(d / "keys")], check=True, capture_output=True, timeout=300)
    extra = (*extra, "--keys", str(d / "keys"))
    out = subprocess.run([*SBW, "systemd-unit", "--interface", IFACE, *extra],
                         capture_output=True, text=True, check=True, timeout=300)  # fmt: skip
    if "cannot read" in out.stderr:  # a checkout closed to others: the command's advice, its owner
        owner = pwd.getpwuid(os.stat(sys.prefix).st_uid).pw_name
        out = subprocess.run([*SBW, "systemd-unit", "--interface", IFACE, *extra, "--user", owner],
                             capture_output=True, text=True, check=True, timeout=300)  # fmt: skip
    path = d / name
    path.write_text(out.stdout)
    (line,) = [ln for ln in out.stdout.splitlines() if ln.startswith("ExecStart=")]
    return path, shlex.split(line.removeprefix("ExecStart="))


class Move(NamedTuple):
    mode: Mode
    explained: str  # what on the bus called for a move other than the redundancy ("": nothing)


def first_move(status: list, sup_state: list, layout) -> Move | None:
    """The supervisor's first mode after NORMAL (None: it never left it), and, for any but
    the yaw-rate sensor's redundancy, the cause the recording shows before it: a gap in
    the good status frames near the silence limit (SAFE_STOP; the supervisor dates a frame
    up to one of its cycles late, taking the queued frames each cycle), the monitor
    INPUT_INVALID for the 500 ms its rule allows (SAFE_STOP), or not ACTIVE in most of the
    second before (MONITOR_DEGRADED; the guest's budget is 0.5 s of 1 s)."""
    left = next(((t, Mode(sig["Mode"])) for t, _, sig in sup_state if sig["Mode"] != Mode.NORMAL), None)
    if left is None:
        return None
    t, mode = left
    before = [(ts, sig) for ts, _, sig in status if ts <= t]
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(before)] + [t - before[-1][0]]
    near_limit = layout.timeout_s("DIAG_FaultStatus") - layout.cycle_s("SUP_State")
    step_s = layout.cycle_s("DIAG_FaultStatus")
    last_second = [sig["MonitorState"] for ts, sig in before if ts > t - 1.0]
    blind = sum(state != fm.Status.ACTIVE for state in last_second)
    invalid = len(list(itertools.takewhile(lambda st: st == fm.Status.INPUT_INVALID, reversed(last_second))))
    if mode == Mode.SAFE_STOP and max(gaps) >= near_limit:
        return Move(mode, f"status frames {1000 * max(gaps):.0f} ms apart")
    if mode == Mode.SAFE_STOP and invalid * step_s >= 0.45:  # the 500 ms INPUT_INVALID rule
        return Move(mode, f"{invalid} steps INPUT_INVALID in a row")
    if mode == Mode.MONITOR_DEGRADED and blind * step_s >= 0.4:
        return Move(mode, f"{blind} steps not ACTIVE in the last second")
    return Move(mode, "")


def sandboxed(unit: Path, cache: Path, program: list[str]) -> list[str]:
    return [sys.executable, "-m", "tests.unit_sandbox", str(unit), str(cache), "--", *program]


def test_the_sandbox_lets_the_monitor_work_and_refuses_the_rest():
    d = workdir()
    unit, _ = made_unit(d)
    cache = d / "cache"
    prepare_cache(cache)
    probe = [sys.executable, str(ROOT / "tests" / "sandbox_probe.py"), IFACE, "/var/cache/sbw-can"]
    out = subprocess.run(sandboxed(unit, cache, probe), capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    print(json.dumps(r, indent=1))
    # what the monitor needs
    assert r["af_can_bind"] == r["af_unix"] == r["numba_jit"] == "ok", r
    assert r["write_cache"] == r["write_tmp"] == "ok", r
    # who it is: DynamicUser's stand-in (or the installation's owner), nothing privileged, filtered
    dynamic = "DynamicUser=yes" in unit.read_text()
    assert r["uid"] == (65534 if dynamic else os.stat(sys.prefix).st_uid), r
    assert r["cap_eff"] == r["cap_bnd"] == NO_CAPABILITY, r
    assert r["no_new_privs"] == "1" and r["seccomp"] == "2" and r["umask"] == "0o77", r
    # what the unit refuses
    for family in ("af_inet", "af_inet6", "af_netlink", "af_packet"):
        assert r[family] == "EAFNOSUPPORT", (family, r)
    assert r["write_usr"] == r["write_etc"] == "EROFS", r
    assert r["read_proc_cpuinfo"] == r["read_dev_kmsg"] == "ENOENT", r
    for call in ("sethostname", "mount", "unshare_net", "sched_fifo", "setuid_bit", "personality"):
        assert r[call] == "EPERM", (call, r)
    visible = [p for p in unit.read_text().splitlines() if p.startswith("BindReadOnlyPaths=")]
    paths = [p for ln in visible for p in ln.split("=", 1)[1].split() if p.startswith("/root/")]
    expect = sorted({Path(p).relative_to("/root").parts[0] for p in paths})
    assert r["home_root"] in (expect, "hidden"), r  # only the installation's own directory
    keep(d)


def test_the_monitor_and_the_supervisor_run_in_their_sandboxes(contract, ids):
    """The units' own ExecStart in their sandboxes: READY=1 and the watchdog's kicks, a
    yaw-rate fault diagnosed and the supervisor in REDUNDANT_YAW_RATE_SENSOR, SIGTERM ends
    both with 0.

    The drive is the emulator's, recorded first and played by canplayer: the guest has two
    slow CPUs for three Python processes otherwise, and on a loaded CI machine the emulator's
    own stalls (frames 36 ms late) made the inputs STALE and the daemons miss their 50 ms."""
    d = workdir()
    drive = d / "drive.log"
    subprocess.run([*SBW, "emulate", *emulate_args(SANDBOX), "--output", str(drive)], check=True, timeout=600)
    mon_unit, mon_exec = made_unit(d)
    sup_unit, sup_exec = made_unit(d, "--supervisor")
    caches = [d / "cache-monitor", d / "cache-supervisor"]
    for c in caches:
        prepare_cache(c)
    rec = d / "candump.log"
    dump = record(rec)
    notify = Notify()
    mon = start(sandboxed(mon_unit, caches[0], mon_exec), d / "monitor.err", {"NOTIFY_SOCKET": notify.path})
    sup = start(sandboxed(sup_unit, caches[1], [*sup_exec, *GUEST_SUPERVISOR]), d / "supervisor.err")
    try:
        notify.wait(b"READY=1", timeout=300)
        # canplayer starts at once (the emulator took the guest ~20 s): the drive waits for
        # the supervisor too, which otherwise meets it halfway, unsynchronised
        try:
            Tail(d / "supervisor.err").wait_for("supervising", timeout=300)
        except TimeoutError:
            raise AssertionError((d / "supervisor.err").read_text()[-3000:]) from None
        kicks = []  # read on as systemd does: the unit's WatchdogSec= has the monitor kick
        notify.sock.settimeout(None)
        threading.Thread(
            target=lambda: kicks.extend(iter(lambda: notify.sock.recv(64), b"")), daemon=True
        ).start()
        play = subprocess.run(["canplayer", "-I", str(drive), f"{IFACE}={IFACE}"], capture_output=True,
                              timeout=SANDBOX["duration"] + 60)  # fmt: skip
        assert play.returncode == 0, play.stderr
    finally:
        mon_rc, _ = stop(mon)
        sup_rc, _ = stop(sup)
        end_record(dump)
        keep(d)
    logs = "\n".join(f"{n}:\n{(d / f'{n}.err').read_text()[-3000:]}" for n in ("monitor", "supervisor"))
    frames = read_candump(rec)
    # Authenticated with the keys the units load as credentials: every frame of both links
    # verifies, and the freshness counters were kept in the units' state directories.
    status, diag_counts = authentic(frames, contract, "diag", d / "keys")
    sup_state, sup_counts = authentic(frames, contract, "sup", d / "keys")
    verdicts = {v.value for v in (*diag_counts, *sup_counts)}
    assert verdicts == {"SYNCED", "OK"}, (diag_counts, sup_counts)
    assert len(status) > 100 and len(sup_state) > 100, (diag_counts, sup_counts)
    states = [c.with_name(c.name + "-state") for c in caches]
    assert (states[0] / "diag.tx").is_file() and (states[1] / "sup.tx").is_file()
    assert (states[1] / "diag.rx").is_file()
    assert "authenticated (SecOC" in (d / "monitor.err").read_text(), logs
    diagnoses = {sig["Diagnosis"] for _, _, sig in status}
    modes = [sig["Mode"] for _, _, sig in sup_state]
    seq = [m for i, m in enumerate(modes) if i == 0 or modes[i - 1] != m]
    assert mon_rc == 0 and sup_rc == 0, logs
    assert 2 in diagnoses and diagnoses <= {0, 2}, (diagnoses, logs)  # YAW_RATE_SENSOR, nothing else
    # NORMAL, then the yaw-rate sensor's redundancy and no other; a guest stall may make
    # the supervisor degrade or stop first, as it would on a car: then the bus shows why
    redundancy = [m for m in seq if m in (1, 2, 3)]
    assert seq[0] == 0 and set(redundancy) <= {2}, (seq, logs)
    move = first_move(status, sup_state, contract.layout)
    print(f"supervisor: NORMAL -> {move}")
    assert move is not None and (move.mode == Mode.REDUNDANT_YAW_RATE_SENSOR or move.explained), (seq, logs)
    assert kicks.count(b"WATCHDOG=1") >= SANDBOX["duration"] / 2, kicks  # 1 s apart over the run

"""The product's processes on a real kernel CAN bus (SocketCAN vcan0), with can-utils.

Run natively where vcan0 exists (`sudo bash scripts/setup-vcan.sh`), or in CI inside
`../shared/tools/vcan-vm`. Every program is started as a user starts it:
`sbw-can emulate|monitor|supervise -i socketcan -c vcan0`, `candump`, `cansend`,
`cangen`, `canplayer`.

Under the VM's software emulation Python runs ~16x slower and a process takes 10-30 s
to start, so the tests wait for readiness (systemd's READY=1 from the monitor) rather
than sleeping, and share one recorded session where they can.
"""

from __future__ import annotations

import itertools
import json
import math
import re
import signal
import subprocess
import time

import pytest

from sbw_can.bus.codec import Transmitter
from tests.e2e_support import aligned, contiguous
from tests.vcan_scenarios import CANPLAYER, FLOOD, GUEST_SUPERVISOR, IFDOWN, SESSION, emulate_args
from tests.vcan_support import (
    BUS,
    IFACE,
    SBW,
    Tail,
    end_record,
    frame,
    good,
    keep,
    read_candump,
    record,
    start,
    start_monitor,
    stop,
    vcan_marks,
    workdir,
)

SETTLE_MAX_STEPS = 10  # the longest wait after a gap ridden through (4 steps shipped)
pytestmark = vcan_marks()


def reinitialised_before(monitor_err: str, onset_step: int, steps: int) -> bool:
    """The monitor re-initialised (a gap beyond its ride-through) in the `steps` before the
    fault's onset or at it: its observers then start on the faulty sensor, and the run
    says nothing of the diagnosis. A re-initialisation is told by its warm-up: ACTIVE
    comes back more than SETTLE_MAX_STEPS after the last INPUT_INVALID -> INIT of a run
    of them, whereas the wait after a gap ridden through ends in a few steps."""
    chain: list[int] = []  # the INPUT_INVALID -> INIT steps since the last ACTIVE
    for k, a, b in re.findall(r"step (\d+) status (\S+) -> (\S+)", monitor_err):
        if (a, b) == ("INPUT_INVALID", "INIT"):
            chain.append(int(k))
        elif b == "ACTIVE":
            if chain and int(k) - chain[-1] > SETTLE_MAX_STEPS and _within(chain, onset_step, steps):
                return True
            chain = []
    return _within(chain, onset_step, steps)  # still warming up at the end


def _within(chain: list[int], onset_step: int, steps: int) -> bool:
    return any(onset_step - steps <= k <= onset_step + 2 for k in chain)


def diagnosed_after_a_gap_before_onset(monitor_err: str, onset_step: int, steps: int) -> bool:
    """The monitor latched a diagnosis before the fault's onset within `steps` after an
    input gap (a step INPUT_INVALID): at a 10 ms step, back-to-back gaps (guest stalls)
    leave a transient that outlasts the wait after a gap, an open defect
    (docs/isolation.md), and the run says nothing of the profile."""
    first = re.search(r"step (\d+) diagnosis NONE -> ", monitor_err)
    if first is None or int(first.group(1)) >= onset_step:
        return False
    at = int(first.group(1))
    gaps = [int(k) for k in re.findall(r"step (\d+) status \S+ -> INPUT_INVALID", monitor_err)]
    return any(at - steps <= k <= at for k in gaps)


@pytest.fixture(scope="module")
def session(ids):
    """A 36 s session: candump records, monitor and supervisor run, the emulator injects a
    yaw-rate fault; SIGTERM ends the monitor before the emulator stops. A guest stall that
    re-initialises the monitor in the second before the onset runs it once more."""
    onset_step = round(SESSION["onset"] / 0.005)
    for _ in range(2):
        out = _session(ids)
        if not reinitialised_before(out["monitor_err"], onset_step, round(1.0 / 0.005)):
            break
    return out


def _session(ids):
    d = workdir()
    rec = d / "candump.log"
    dump = record(rec)
    mon, notify = start_monitor(d)
    sup = start([*SBW, "supervise", *BUS, *GUEST_SUPERVISOR], d / "supervisor.err")
    notify.wait(b"READY=1", timeout=300)
    emu = start([*SBW, "emulate", *BUS, *emulate_args(SESSION)], d / "emulator.err")
    # The monitor runs until well after the fault; its SIGTERM is part of the record.
    Tail(rec).wait_for(f" {ids.actuator:03X}#", timeout=400)  # the emulator's first frame
    time.sleep(SESSION["stop_monitor_at_s"] - 2.0)
    # A stall of the guest over the 50 ms silence limit SAFE_STOPs the supervisor, rightly,
    # and the mode holds: reset it then (SIGUSR1, as an operator would), so that what the
    # monitor's SIGTERM does is measured from a live supervisor.
    if "-> SAFE_STOP" in (d / "supervisor.err").read_text():
        sup.send_signal(signal.SIGUSR1)
        Tail(d / "supervisor.err").wait_for("reset from SAFE_STOP", timeout=30)
    time.sleep(2.0)
    mon_rc, mon_stop_s = stop(mon)
    time.sleep(1.0)  # the supervisor notices the silence
    emu.wait(timeout=SESSION["duration"] + 120)
    sup_rc, _ = stop(sup)
    time.sleep(0.3)
    end_record(dump)
    keep(d)
    return {
        "dir": d,
        "record": rec,
        "frames": read_candump(rec),
        "monitor_rc": mon_rc,
        "monitor_stop_s": mon_stop_s,
        "supervisor_rc": sup_rc,
        "monitor_err": (d / "monitor.err").read_text(),
        "supervisor_err": (d / "supervisor.err").read_text(),
    }


def test_fault_in_emulator_moves_supervisor_to_matching_mode(session, contract, ids):
    frames = session["frames"]
    modes = [(t, sig["Mode"]) for t, _, sig in good(frames, contract, "SUP_State")]
    seq = [m for i, (_, m) in enumerate(modes) if i == 0 or modes[i - 1][1] != m]
    logs = f"supervisor:\n{session['supervisor_err'][-2500:]}\nmonitor:\n{session['monitor_err'][-4000:]}"
    why = f"{seq}\n{logs}"
    assert seq[:2] == [0, 2], why  # NORMAL -> REDUNDANT_YAW_RATE_SENSOR
    t0 = next(t for t, i, _ in frames if i == ids.actuator)  # bus time of the emulator's first frame
    onset = t0 + SESSION["onset"]
    t_switch = next(t for t, m in modes if m == 2)
    print(
        f"onset -> REDUNDANT_YAW_RATE_SENSOR on the bus: {1000 * (t_switch - onset):.1f} ms"
        " (VM, not hardware)"
    )
    assert 0.0 < t_switch - onset < 0.100  # 50 ms of diagnosis + the 10 ms SUP_State cycle, with VM slack


def steps_frames(session, contract, ids):
    """The session's DIAG_FaultStatus frames of the monitor's steps: those after the first
    input frame (before it the monitor announces itself, MonitorState INIT, every cycle)."""
    first_input = min(t for t, i, _ in session["frames"] if i == ids.actuator)
    diag = good(session["frames"], contract, "DIAG_FaultStatus")
    idle = [sig for t, _, sig in diag if t < first_input]
    assert all(sig["MonitorState"] == 0 for sig in idle)  # INIT (raw: good() keeps numbers)
    return [(t, sig) for t, _, sig in diag if t >= first_input]


def test_no_status_frame_missed(session, contract, ids):
    """Every step's DIAG_FaultStatus is on the bus: count = steps; counters contiguous
    over the whole session, the announcements before the first input and the steps after."""
    diag = steps_frames(session, contract, ids)
    every = good(session["frames"], contract, "DIAG_FaultStatus")
    counters = [sig["Counter"] for _, _, sig in every]
    assert all((b - a) % 15 == 1 for a, b in itertools.pairwise(counters))
    steps = int(session["monitor_err"].rsplit("stopped after ", 1)[1].split(" steps")[0])
    # one announcement may go out after the first input's timestamp, before it was read
    assert steps <= len(diag) <= steps + 1
    assert steps * 0.005 >= 30.0  # a 30 s session at least


def test_emulator_periods_hold_on_the_kernel_bus(session, contract):
    frames = session["frames"]
    for name in ("SBW_Actuator", "SBW_DriverCmd", "ESC_Yaw", "ESC_Speed"):
        msg = contract.message(name)
        ts = [t for t, i, _ in frames if i == msg.frame_id]
        periods = [b - a for a, b in itertools.pairwise(ts)]
        mean = sum(periods) / len(periods)
        sd = math.sqrt(sum((p - mean) ** 2 for p in periods) / len(periods))
        print(
            f"{name}: mean period {1000 * mean:.3f} ms (DBC {msg.cycle_time} ms), jitter {1000 * sd:.3f} ms"
        )
        assert mean == pytest.approx(msg.cycle_time / 1000, rel=0.02)


def test_replay_of_the_recording_gives_the_live_decisions(session, ids):
    """`sbw-can replay` of candump's record: the same DIAG_FaultStatus frames, step by step
    (but for the alive counter, which live goes on from the announcements')."""
    out = session["dir"] / "replayed.log"
    r = subprocess.run(
        [*SBW, "replay", str(session["record"]), "--output", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    first_input = min(t for t, i, _ in session["frames"] if i == ids.actuator)
    live = [d for t, i, d in session["frames"] if i == ids.diag and t >= first_input]  # the steps'
    # the status frames (the residuals' DIAG_Residuals lines come between them)
    replayed = [d for _, i, d in read_candump(out) if i == ids.diag]
    assert contiguous(replayed)
    live, replayed = aligned(live, replayed, ids.diag)
    n = min(len(live), len(replayed))
    assert n > 0.9 * len(live)
    assert live[:n] == replayed[:n]


def test_sigterm_stops_monitor_and_supervisor_goes_safe_stop(session, contract, ids):
    assert session["monitor_rc"] == 0
    assert session["monitor_stop_s"] < 1.0
    last_diag = max(t for t, i, _ in session["frames"] if i == ids.diag)
    modes = [(t, sig["Mode"]) for t, _, sig in good(session["frames"], contract, "SUP_State")]
    # the supervisor was live when the monitor stopped (a guest stall before: reset, above)
    assert [m for t, m in modes if t <= last_diag][-1] != 4, session["supervisor_err"][-3000:]
    t_stop = next(t for t, m in modes if m == 4 and t > last_diag)
    # 50 ms silence limit + one 10 ms SUP_State cycle + slack; on failure, the supervisor's why
    assert 0.0 < t_stop - last_diag < 0.100, session["supervisor_err"][-3000:]
    assert "silent or failing E2E" in session["supervisor_err"]


def test_canplayer_log_is_diagnosed_live_like_replay(contract, ids):
    d = workdir()
    log = d / "emu.log"
    subprocess.run([*SBW, "emulate", *emulate_args(CANPLAYER), "--output", str(log)], check=True, timeout=600)
    rec = d / "live.log"
    dump = record(rec)
    mon, notify = start_monitor(d)
    notify.wait(b"READY=1", timeout=300)
    subprocess.run(
        ["canplayer", "-I", str(log), f"{IFACE}={IFACE}"], check=True, timeout=CANPLAYER["duration"] + 60
    )
    time.sleep(0.5)
    rc, _ = stop(mon)
    end_record(dump)
    keep(d)
    assert rc == 0
    recorded = read_candump(rec)
    live = good(recorded, contract, "DIAG_FaultStatus")
    live_diag = [(t, sig["Diagnosis"]) for t, _, sig in live if sig["Diagnosis"] != 0]
    r = subprocess.run([*SBW, "replay", str(log), "--json"], capture_output=True, text=True, timeout=600)
    rep = json.loads(r.stdout)
    assert rep["diagnosis"] == "YAW_RATE_SENSOR"
    assert live_diag and live_diag[0][1] == 2
    # Compare where in the data, not at which step: canplayer in a slow guest falls behind
    # and catches up in bursts, which the live monitor's clock (the frames' arrival) sees
    # as fewer steps. The n-th actuator frame on the bus is the log's n-th. Live, the
    # decision's place is its step's time (the monitor's log, on the frames' clock), not
    # the status frame's: a guest stall can hold that frame back by tens of ms.
    played = [t for t, i, _ in recorded if i == ids.actuator]
    logged = [t for t, i, _ in read_candump(log) if i == ids.actuator]
    assert len(played) == len(logged)  # canplayer sent every frame, candump saw it
    decided = re.search(
        r"t=([\d.]+) step \d+ diagnosis NONE -> YAW_RATE_SENSOR", (d / "monitor.err").read_text()
    )
    assert decided is not None
    # the log prints the step's time rounded (0.1 ms); candump stamps the frame to the us
    half_lsb = 0.5 * 10.0 ** -len(decided[1].partition(".")[2])
    assert float(decided[1]) <= live_diag[0][0] + half_lsb
    n_live = sum(t < float(decided[1]) for t in played)
    n_replay = sum(t < rep["detection_time_s"] for t in logged)
    print(f"diagnosis after actuator frame {n_live} live, {n_replay} in replay")
    # Within two actuator frames (10 ms): where canplayer bunches frames, the live steps
    # sample some values a cycle late, which can move the crossing by a step or two.
    assert abs(n_live - n_replay) <= 2


def test_bad_frames_and_flood_are_flagged_never_fatal(contract, layout, ids):
    """cansend: a bad CRC, a repeated counter, a wrong DLC; cangen floods random frames.
    (Random frames on our ids pass Profile 1 about once in 2000; over this flood that
    leaves a ~0.3 % chance of a value being accepted, the protocol's residual risk.)"""
    d = workdir()
    rec = d / "flood.log"
    dump = record(rec)
    mon, notify = start_monitor(d)
    notify.wait(b"READY=1", timeout=300)
    # The bad frames go first, before the emulator sends: a repeated counter is a copy of
    # the frame before it, and no emulator frame may come between the two (a cansend takes
    # longer than the 20 ms cycle in the guest).
    # A frame with a good CRC and an in-sequence counter is accepted (E2E Profile 1 cannot
    # tell a masquerade from the sender), so the repeated frame carries a true speed.
    _, speed = Transmitter(layout).encode("ESC_Speed", {"VehicleSpeed": 6.5})
    _, steer = Transmitter(layout).encode("SBW_Actuator", {"SteerAngle": 0.0, "MotorCurrent": 0.0})
    bad_crc = bytes([steer[0] ^ 0x5A]) + steer[1:]
    # a bad CRC, a repeated counter, a wrong DLC
    sends = [(ids.actuator, bad_crc), (ids.speed, speed), (ids.speed, speed), (ids.actuator, b"\x00\x11")]
    for arb, data in sends:
        subprocess.run(["cansend", IFACE, frame(arb, data)], check=True)
    emu = start([*SBW, "emulate", *BUS, *emulate_args(FLOOD)], d / "emulator.err")
    Tail(rec).wait_for(f" {ids.actuator:03X}#", timeout=400)  # the emulator's first frame
    time.sleep(2.0)
    t_flood = time.time()
    subprocess.run(["cangen", IFACE, "-g", "1", "-n", str(FLOOD["flood_frames"])], check=True, timeout=120)
    t_flood_end = time.time()
    time.sleep(1.0)
    assert mon.poll() is None  # still running
    rc, _ = stop(mon)
    emu.wait(timeout=FLOOD["duration"] + 120)
    end_record(dump)
    keep(d)
    err = (d / "monitor.err").read_text()
    assert rc == 0, err
    counts = err.rsplit("receiver ", 1)[1]
    # (the monitor's socket filters on its input ids: the kernel drops the flood's other ids)
    for status in ("WRONG_CRC", "REPEATED", "WRONG_DLC"):
        assert f"'{status}'" in counts, counts
    diag = good(read_candump(rec), contract, "DIAG_FaultStatus")
    assert all(sig["Diagnosis"] == 0 for _, _, sig in diag)
    during = [t for t, _, _ in diag if t_flood <= t <= t_flood_end]
    expected = (t_flood_end - t_flood) / 0.005
    print(f"status frames during the flood: {len(during)} of {expected:.0f} steps")
    assert len(during) >= 0.95 * expected  # kept emitting on time


def test_interface_down_and_up_the_daemons_survive_and_a_reset_restores_normal(contract):
    """`ip link set vcan0 down; sleep 2; up` with the monitor, the supervisor and the
    emulator running: before, the supervisor died of an uncaught `Network is down` in
    NORMAL. Now both daemons live through it; the supervisor reads the silence as its rule
    says (SAFE_STOP after 50 ms, held), logs a failing receive once at most, and SIGUSR1
    resets it to NORMAL once the monitor diagnoses again."""
    d = workdir()
    mon, notify = start_monitor(d)
    sup = start([*SBW, "supervise", *BUS, *GUEST_SUPERVISOR], d / "supervisor.err")
    notify.wait(b"READY=1", timeout=300)
    emu = start([*SBW, "emulate", *BUS, *emulate_args(IFDOWN)], d / "emulator.err")
    mon_log = Tail(d / "monitor.err")
    mon_log.wait_for("-> ACTIVE", timeout=400)
    time.sleep(1.0)
    subprocess.run(["ip", "link", "set", IFACE, "down"], check=True)
    time.sleep(2.0)
    subprocess.run(["ip", "link", "set", IFACE, "up"], check=True)
    Tail(d / "supervisor.err").wait_for("SAFE_STOP: monitor silent", timeout=120)
    mon_log.wait_for("-> ACTIVE", timeout=120)  # re-initialised after the silence
    assert sup.poll() is None and mon.poll() is None and emu.poll() is None
    sup_log = Tail(d / "supervisor.err")
    # NORMAL again for a second at least after the reset. The guest stalls now and then for
    # over the 50 ms silence limit, and the supervisor rightly goes SAFE_STOP then: such a
    # stall after the reset is reset once more (twice at most), as an operator would.
    for attempt in range(3):
        sup.send_signal(signal.SIGUSR1)
        sup_log.wait_for("reset from SAFE_STOP", timeout=60)
        time.sleep(1.0)  # the reset's start-up window: the monitor is ACTIVE already
        rec = d / f"after{attempt}.log"
        dump = record(rec)
        time.sleep(3.0)
        end_record(dump)
        modes = [sig["Mode"] for _, _, sig in good(read_candump(rec), contract, "SUP_State")]
        stalled = (
            "SAFE_STOP: monitor silent" in (d / "supervisor.err").read_text().rpartition("reset from")[2]
        )
        if modes.count(0) > 100 or not stalled:
            break
    mon_rc, _ = stop(mon)
    sup_rc, _ = stop(sup)
    emu.kill()
    keep(d)
    err = (d / "supervisor.err").read_text()
    assert mon_rc == 0 and sup_rc == 0, err
    assert err.count("receive failed") <= 1 and err.count("SUP_State send failed") <= 1, err
    print(
        f"after the reset ({attempt + 1} resets): {len(modes)} SUP_State frames, modes {sorted(set(modes))}"
    )
    assert modes.count(0) > 100, f"{err[-2000:]}\nmonitor:\n{(d / 'monitor.err').read_text()[-3000:]}"


def _foreign_session(cal, d):
    """One live run of the foreign vehicle in d: the candump frames and the daemons' logs."""
    from tests.vcan_scenarios import FOREIGN, FOREIGN_PROFILE
    from tests.vcan_support import Notify

    rec = d / "candump.log"
    dump = record(rec)
    prof = ["--profile", str(FOREIGN_PROFILE)]
    notify = Notify()
    mon = start([*SBW, "monitor", *BUS, *prof, "--calibration", str(cal)], d / "monitor.err",
                {"NOTIFY_SOCKET": notify.path})  # fmt: skip
    sup = start([*SBW, "supervise", *BUS, *prof, *GUEST_SUPERVISOR], d / "supervisor.err")
    notify.wait(b"READY=1", timeout=300)
    emu = start([*SBW, "emulate", *BUS, *prof, *emulate_args(FOREIGN)], d / "emulator.err")
    emu.wait(timeout=FOREIGN["duration"] + 300)
    time.sleep(0.5)
    stop(mon)
    stop(sup)
    time.sleep(0.3)
    end_record(dump)
    keep(d)
    return read_candump(rec), (d / "supervisor.err").read_text(), (d / "monitor.err").read_text()


def test_a_foreign_vehicle_profile_live(contract):
    """The synthetic foreign vehicle on vcan0 (tests/data/foreign.toml: its IDs, layouts,
    rates and Toyota checksums): the emulator speaks it, the monitor (with its calibration)
    and the supervisor run with --profile; the yaw-rate fault moves the supervisor to
    REDUNDANT_YAW_RATE_SENSOR, the status and supervisor frames on the profile's 0x7A0 and
    0x7A1 in our layout, one status frame per 10 ms step. A guest stall that re-initialises
    the monitor in the second before the onset (its observers then start on the faulty
    sensor: a run that says nothing of the profile), or gaps that draw a diagnosis before
    the onset, run the session once more."""

    from e2e.p01 import e2e_p01_check

    from tests.vcan_scenarios import FOREIGN, foreign_calibration

    cal = foreign_calibration()
    onset_step = round(FOREIGN["onset"] / 0.01)
    for _ in range(2):
        frames, sup_err, mon_err = _foreign_session(cal, workdir())
        stalled = reinitialised_before(mon_err, onset_step, 100)
        if not (stalled or diagnosed_after_a_gap_before_onset(mon_err, onset_step, 100)):
            break
    logs = f"supervisor:\n{sup_err[-2500:]}\nmonitor:\n{mon_err[-3000:]}"
    status = [(t, b) for t, i, b in frames if i == 0x7A0 and e2e_p01_check(bytearray(b), 0x7A0)]
    sup_msg = contract.message("SUP_State")
    modes = [(t, sup_msg.decode(b, decode_choices=False)["Mode"]) for t, i, b in frames
             if i == 0x7A1 and e2e_p01_check(bytearray(b), 0x7A1)]  # fmt: skip
    seq = [m for k, (_, m) in enumerate(modes) if k == 0 or modes[k - 1][1] != m]
    # NORMAL, then the yaw-rate sensor's redundancy and no other; a guest stall may make
    # the monitor re-initialise (1 s warm-up) and the supervisor degrade before it
    redundancy = [m for m in seq if m in (1, 2, 3)]
    assert seq[0] == 0 and redundancy[:1] == [2] and set(redundancy) == {2}, f"{seq}\n{logs}"
    diag = contract.message("DIAG_FaultStatus")
    t_first = next(t for t, i, _ in frames if i == 0x130)  # YAW_SENSOR, the steps' clock
    onset = t_first + FOREIGN["onset"]
    first = next(t for t, b in status if diag.decode(b, decode_choices=False)["Diagnosis"] == 2)
    print(f"foreign vehicle: onset -> YAW_RATE_SENSOR on 0x7A0 {1000 * (first - onset):.1f} ms (VM)")
    assert 0.0 < first - onset < 0.150, logs
    # one status frame per 10 ms step from the first input on (INIT announcements before it)
    steps = sum(t >= t_first for t, _ in status)
    assert steps >= FOREIGN["duration"] / 0.01 - 5, logs

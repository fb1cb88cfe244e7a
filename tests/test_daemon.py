"""The monitor as a daemon: signals, systemd notification, bus options."""

import os
import re
import signal
import socket
import subprocess
import sys
import time

import pytest

from sbw_can.diag.daemon import SystemdNotifier

SBW = [sys.executable, "-m", "sbw_can"]


@pytest.fixture
def notify(tmp_path):
    """A NOTIFY_SOCKET for the monitor's READY=1 and WATCHDOG=1."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify.sock"))
    sock.settimeout(30.0)
    yield sock
    sock.close()


@pytest.fixture
def start_monitor(tmp_path):
    """start_monitor(*args, env={...}): `sbw-can monitor ARGS` with these variables added to
    the environment; a monitor still running at the end of the test is killed."""
    procs = []

    def start(*args, env):
        proc = subprocess.Popen(
            [*SBW, "monitor", *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, **env},
            cwd=tmp_path,
        )
        procs.append(proc)
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_monitor_within_1s_exit_0(notify, start_monitor, sig):
    env = {"NOTIFY_SOCKET": notify.getsockname(), "WATCHDOG_USEC": "200000"}
    proc = start_monitor("-i", "virtual", "-c", "daemon-test", env=env)
    assert notify.recv(64) == b"READY=1"
    t0 = time.monotonic()
    kicks = 0
    while time.monotonic() - t0 < 0.5:
        if notify.recv(64) == b"WATCHDOG=1":
            kicks += 1
    assert kicks >= 4  # every 100 ms, half of WATCHDOG_USEC
    t0 = time.monotonic()
    proc.send_signal(sig)
    rc = proc.wait(timeout=5)
    assert time.monotonic() - t0 < 1.0
    assert rc == 0, proc.stderr.read()


@pytest.mark.parametrize("command", ["monitor", "supervise"])
def test_sigterm_during_startup_exits_0_with_a_log_line(tmp_path, command):
    """The handlers are the first thing the command installs: a SIGTERM while the engine
    and the bus are still loading ends the start-up there (exit 0, a log line), not by the
    default action (exit 143, nothing logged)."""
    t0 = time.monotonic()
    proc = subprocess.Popen(
        [*SBW, command, "-i", "virtual", "-c", "startup-test"],
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    first = proc.stderr.readline()  # logged right after the handlers are in
    proc.send_signal(signal.SIGTERM)
    sent = time.monotonic()
    rc = proc.wait(timeout=10)
    rest = proc.stderr.read()
    assert "starting" in first and sent - t0 < 2.0, first
    assert rc == 0, first + rest
    assert "SIGTERM: stopped during start-up" in rest and "monitoring" not in rest, rest
    assert time.monotonic() - sent < 1.0


def test_a_signal_a_library_swallows_during_startup_is_sent_again(tmp_path):
    """A raise inside a ctypes callback (numba's compiler has them) is printed and
    dropped by Python: the start-up would go on. The signal comes again and ends it."""
    code = (
        "import ctypes, os, signal, sys, time\n"
        "from sbw_can.cli.monitor import DaemonSignals, StartupStopped\n"
        "signals = DaemonSignals()\n"
        "def callback():\n"
        "    os.kill(os.getpid(), signal.SIGTERM)\n"
        "    time.sleep(0.05)\n"
        "swallowing = ctypes.CFUNCTYPE(None)(callback)\n"
        "t0 = time.monotonic()\n"
        "try:\n"
        "    swallowing()\n"
        "    print('went on', flush=True)\n"
        "    time.sleep(10)\n"
        "except StartupStopped as exc:\n"
        "    signals.started()\n"
        "    print(f'stopped by {exc} after {time.monotonic() - t0:.2f} s', flush=True)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr
    assert "Exception ignored" in out.stderr and "StartupStopped" in out.stderr  # the first raise
    lines = out.stdout.splitlines()
    assert lines[0] == "went on" and lines[1].startswith("stopped by SIGTERM after"), out.stdout
    assert float(lines[1].split()[-2]) < 2.0


def test_monitor_freezes_its_heap_after_startup(notify, start_monitor):
    """gc.freeze() once the engine and the bus are up: the start-up's ~110 k objects are
    out of every later collection (a full one over them took 17-28 ms)."""
    proc = start_monitor("-i", "virtual", "-c", "freeze-test", env={"NOTIFY_SOCKET": notify.getsockname()})
    assert notify.recv(64) == b"READY=1"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=5) == 0
    found = re.search(r"monitoring .*\(start-up [\d.]+ s; (\d+) objects frozen\)", proc.stderr.read())
    assert found and int(found.group(1)) > 50_000


def test_no_interface_is_a_clear_error(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["HOME"] = str(tmp_path)  # no python-can config file either
    out = subprocess.run(
        [*SBW, "monitor"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=60,
    )
    assert out.returncode == 2 and "no CAN interface" in out.stderr


def test_a_bus_that_cannot_open_is_a_clear_error(tmp_path):
    """No SocketCAN in the kernel (EAFNOSUPPORT), or no such interface (ENODEV): exit 2
    with the bus named and the reason, not the parsed options."""
    out = subprocess.run(
        [*SBW, "monitor", "-i", "socketcan", "-c", "nosuch0"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=60,
    )
    assert out.returncode == 2
    assert "{'command'" not in out.stderr and "Namespace" not in out.stderr, out.stderr
    assert "socketcan" in out.stderr and "nosuch0" in out.stderr


def test_notifier_is_silent_without_systemd():
    n = SystemdNotifier(environ={})
    n.notify("READY=1")
    n.kick()
    assert n.watchdog_interval_s is None


def test_notifier_abstract_socket_and_watchdog_pid():
    n = SystemdNotifier(
        environ={"NOTIFY_SOCKET": "@sbw-test", "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}
    )
    assert n.watchdog_interval_s is None  # the watchdog is for another process
    n.close()


def test_a_manager_that_stops_reading_never_stalls_the_notifier(caplog):
    """A unix datagram queue holds ~10 messages (net.unix.max_dgram_qlen): a manager that
    stops reading must cost the loop dropped notifications, not a sendto() that blocks
    (found in the CI guest: a watchdog kick a second froze the monitor after 11 s, and
    SIGTERM could not end it). 1000 notifications to a reader that never reads return at
    once, with one warning."""
    import threading
    import uuid

    name = f"sbw-test-{uuid.uuid4().hex}"
    reader = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    reader.bind("\0" + name)
    n = SystemdNotifier(environ={"NOTIFY_SOCKET": "@" + name})
    done = threading.Event()

    def flood() -> None:
        for _ in range(1000):
            n.notify("WATCHDOG=1")
        done.set()

    with caplog.at_level("WARNING"):
        threading.Thread(target=flood, daemon=True).start()
        assert done.wait(10.0), "sd_notify blocked on a full queue"
    assert sum("not reading NOTIFY_SOCKET" in r.message for r in caplog.records) == 1
    assert reader.recv(64) == b"WATCHDOG=1"  # what fitted in the queue was sent
    n.close()
    reader.close()


def test_python_can_environment_configures_the_bus(notify, start_monitor):
    """No -i/-c: python-can's own configuration (here CAN_INTERFACE/CAN_CHANNEL) is used."""
    env = {"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "env-test", "NOTIFY_SOCKET": notify.getsockname()}
    proc = start_monitor(env=env)
    assert notify.recv(64) == b"READY=1"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=5) == 0
    assert "env-test" in proc.stderr.read()


def test_emulate_output_writes_a_log_without_a_bus(tmp_path, ids):
    log = tmp_path / "a.log"
    out = subprocess.run(
        [
            *SBW,
            "emulate",
            "--fault",
            "steer-angle-bias",
            "--onset",
            "1",
            "--duration",
            "2",
            "--seed",
            "3",
            "--output",
            str(log),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    lines = log.read_text().splitlines()
    assert len(lines) == 2 / 0.005 * 2.25 and lines[0].startswith(f"(0.000000) vcan0 {ids.actuator:03X}#")
    bad = subprocess.run(
        [*SBW, "emulate", "--output", str(tmp_path / "no" / "x.log")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "cannot write" in bad.stderr

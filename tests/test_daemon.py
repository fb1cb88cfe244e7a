"""The monitor as a daemon: signals, systemd notification, bus options."""

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from sbw_can.diag.daemon import SystemdNotifier


def start_monitor(tmp_path, env_extra=None):
    env = {**os.environ, **(env_extra or {})}
    return subprocess.Popen(
        [sys.executable, "-m", "sbw_can", "monitor", "-i", "virtual", "-c", "daemon-test"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=tmp_path,
    )


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_monitor_within_1s_exit_0(tmp_path, sig):
    sock_path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(30.0)
    proc = start_monitor(tmp_path, {"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "200000"})
    try:
        assert sock.recv(64) == b"READY=1"
        t0 = time.monotonic()
        kicks = 0
        while time.monotonic() - t0 < 0.5:
            if sock.recv(64) == b"WATCHDOG=1":
                kicks += 1
        assert kicks >= 4  # every 100 ms, half of WATCHDOG_USEC
        t0 = time.monotonic()
        proc.send_signal(sig)
        rc = proc.wait(timeout=5)
        assert time.monotonic() - t0 < 1.0
        assert rc == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()


def test_no_interface_is_a_clear_error(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["HOME"] = str(tmp_path)  # no python-can config file either
    out = subprocess.run(
        [sys.executable, "-m", "sbw_can", "monitor"],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=60,
    )
    assert out.returncode == 2 and "no CAN interface" in out.stderr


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


def test_python_can_environment_configures_the_bus(tmp_path):
    """No -i/-c: python-can's own configuration (here CAN_INTERFACE/CAN_CHANNEL) is used."""
    sock_path = tmp_path / "n.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(30.0)
    env = {
        **os.environ,
        "CAN_INTERFACE": "virtual",
        "CAN_CHANNEL": "env-test",
        "NOTIFY_SOCKET": str(sock_path),
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "sbw_can", "monitor"],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    try:
        assert sock.recv(64) == b"READY=1"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
        assert "env-test" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()


def test_emulate_output_writes_a_log_without_a_bus(tmp_path):
    log = tmp_path / "a.log"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "sbw_can",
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
    assert len(lines) == 2 / 0.005 * 2.25 and lines[0].startswith("(0.000000) vcan0 0A0#")
    bad = subprocess.run(
        [sys.executable, "-m", "sbw_can", "emulate", "--output", str(tmp_path / "no" / "x.log")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert bad.returncode == 2 and "cannot write" in bad.stderr

"""`sbw-can systemd-unit`: a unit that runs this installation, checked as systemd checks it.

`systemd-analyze verify` and `security --offline=true` work on the unit file alone (no
systemd as PID 1 needed); the tests that use them are skipped where it is not installed.
"""

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import sbw_can

SBW = [sys.executable, "-m", "sbw_can"]
ROOT = Path(__file__).resolve().parents[1]
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")


def unit(*args: str, env: dict[str, str] | None = None) -> str:
    """The command's unit; the environment without $SBW_CAN_SETTINGS unless `env` sets it."""
    environ = {k: v for k, v in os.environ.items() if k != "SBW_CAN_SETTINGS"} | (env or {})
    out = subprocess.run(
        [*SBW, "systemd-unit", *args], capture_output=True, text=True, timeout=60, env=environ
    )
    assert out.returncode == 0, out.stderr
    return out.stdout


def directives(text: str) -> dict[str, list[str]]:
    """`Key=value` lines by key, in order (comments and section headers left out)."""
    found: dict[str, list[str]] = {}
    for line in text.splitlines():
        if line and not line.startswith(("#", "[")):
            key, _, value = line.partition("=")
            found.setdefault(key, []).append(value)
    return found


def exec_start(text: str) -> list[str]:
    (line,) = directives(text)["ExecStart"]
    return line.split()


def write_unit(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


EXPOSURE_GATE = 1.5  # issue 15: `systemd-analyze security --offline=yes --threshold=15`


def gate(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [ANALYZE, "security", "--offline=yes", "--threshold=15", str(path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def exposure(path: Path) -> float:
    out = subprocess.run(
        [ANALYZE, "security", "--offline=true", str(path)], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    return float(re.search(r"Overall exposure level for \S+: (\d+\.\d)", out.stdout).group(1))


def test_exec_start_is_this_installations_program():
    argv = exec_start(unit("--interface", "can0"))
    program = argv[: argv.index("monitor")]
    assert program == [sys.executable, "-m", "sbw_can"]
    assert Path(program[0]).is_absolute() and Path(program[0]).is_file()
    assert shutil.which(program[0]) == program[0]  # executable
    version = subprocess.run([*program, "--version"], capture_output=True, text=True, timeout=60)
    assert version.stdout.strip() == f"sbw-can {sbw_can.__version__}"
    where = subprocess.run(
        [program[0], "-c", "import sbw_can; print(sbw_can.__file__)"], capture_output=True, text=True
    )
    assert where.stdout.strip() == sbw_can.__file__


def test_the_interface_is_where_it_must_be():
    text = unit("--interface", "can0")
    d = directives(text)
    device = "sys-subsystem-net-devices-can0.device"
    assert d["BindsTo"] == [device] and device in d["After"]
    assert d["WantedBy"] == [f"multi-user.target {device}"]  # started when the interface appears
    assert exec_start(text)[-5:] == ["monitor", "-i", "socketcan", "-c", "can0"]
    assert "vcan0" not in text
    assert d["Type"] == ["notify"] and d["WatchdogSec"] == ["2s"] and d["Restart"] == ["on-failure"]


def test_interface_names_are_escaped_as_systemd_names_devices():
    d = directives(unit("--interface", "can-1"))
    assert d["BindsTo"] == [r"sys-subsystem-net-devices-can\x2d1.device"]
    if ANALYZE is not None:
        out = subprocess.run(
            ["systemd-escape", "--path", "/sys/subsystem/net/devices/can-1"], capture_output=True, text=True
        )
        if out.returncode == 0:
            assert d["BindsTo"] == [out.stdout.strip() + ".device"]


@pytest.mark.parametrize("bad", ["", "a b", "x/y", "a:b", "sixteen-chars-xx", ".."])
def test_a_name_linux_refuses_is_a_clear_error(bad):
    out = subprocess.run(
        [*SBW, "systemd-unit", "--interface", bad], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 2 and "not a network interface name" in out.stderr and not out.stdout


def test_options_reach_the_unit(tmp_path):
    dbc = ROOT / "sbw_can" / "data" / "sbw.dbc"
    mon = directives(unit("--interface", "can0", "--user", "sbw", "--watchdog", "3", "--dbc", str(dbc)))
    assert mon["User"] == ["sbw"] and "DynamicUser" not in mon and mon["WatchdogSec"] == ["3s"]
    assert mon["ExecStart"][0].endswith(f"--dbc {dbc.resolve()}")
    sup = directives(unit("--interface", "can0", "--supervisor", "--startup-grace", "5"))
    assert sup["ExecStart"][0].endswith("supervise -i socketcan -c can0 --startup-grace 5")
    assert sup["Type"] == ["exec"] and "WatchdogSec" not in sup
    assert "sbw-can-monitor.service" in sup["After"] and sup["Wants"] == ["sbw-can-monitor.service"]
    assert "BindsTo" in sup and "sbw-can-monitor.service" not in sup["BindsTo"]


def test_an_installation_in_a_home_directory_is_made_visible_read_only():
    text = unit("--interface", "can0", "--exec", "/home/someone/.venv/bin/sbw-can", "--user", "someone")
    d = directives(text)
    assert d["ProtectHome"] == ["tmpfs"] and d["BindReadOnlyPaths"] == ["/home/someone/.venv"]


def test_the_calibration_file_of_this_shell_goes_with_the_monitor(tmp_path):
    settings = tmp_path / "calibration.toml"
    settings.write_bytes((ROOT / "sbw_can" / "data" / "calibration.toml").read_bytes())
    text = unit("--interface", "can0", env={"SBW_CAN_SETTINGS": str(settings)})
    assert f"Environment=SBW_CAN_SETTINGS={settings.resolve()}" in text.splitlines()
    assert f"made by `SBW_CAN_SETTINGS={settings.resolve()} sbw-can systemd-unit" in text


@pytest.mark.parametrize("name", ["sbw-can-monitor.service", "sbw-can-supervisor.service"])
def test_the_shipped_units_are_the_commands_output(name):
    """The lines of the shipped unit (after its comment) are those the command makes for
    vcan0 and /usr/local/bin/sbw-can: the two cannot drift apart."""
    shipped = (ROOT / "scripts" / name).read_text()
    extra = ["--supervisor"] if "supervisor" in name else []
    made = unit("--interface", "vcan0", "--exec", "/usr/local/bin/sbw-can", *extra)
    assert shipped[shipped.index("[Unit]") :] == made[made.index("[Unit]") :]
    assert "sbw-can systemd-unit" in shipped[: shipped.index("[Unit]")]  # the comment points to it


@needs_analyze
@pytest.mark.parametrize(
    "args",
    [
        ("--interface", "can0"),
        ("--interface", "can-1", "--user", "daemon", "--variant", "paper"),
        ("--interface", "can0", "--supervisor"),
        ("--interface", "can0", "--metrics-port", "9105", "--metrics-textfile", "/var/lib/prom/sbw-can.prom"),
    ],
    ids=["monitor", "monitor-user", "supervisor", "metrics"],
)
def test_systemd_analyze_verify_passes(tmp_path, args):
    name = "sbw-can-supervisor.service" if "--supervisor" in args else "sbw-can-monitor.service"
    path = write_unit(tmp_path, name, unit(*args))
    out = subprocess.run([ANALYZE, "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and not out.stderr.strip(), out.stderr


@needs_analyze
def test_verify_fails_for_a_program_that_is_not_there(tmp_path):
    """The check that would catch a wrong ExecStart (the shipped unit's path, absent here)."""
    text = unit("--interface", "can0", "--exec", str(tmp_path / "bin" / "sbw-can"))
    path = write_unit(tmp_path, "sbw-can-monitor.service", text)
    out = subprocess.run([ANALYZE, "verify", str(path)], capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "is not executable" in out.stderr


@needs_analyze
@pytest.mark.parametrize(
    "args",
    [
        ("--interface", "can0"),
        ("--interface", "can0", "--user", "daemon"),
        ("--interface", "can0", "--supervisor"),
        ("--interface", "can0", "--exec", "/home/someone/.venv/bin/sbw-can", "--user", "someone"),
        ("--interface", "can0", "--metrics-port", "9105", "--metrics-textfile", "/var/lib/prom/sbw-can.prom"),
        ("--interface", "can0", "--supervisor", "--metrics-port", "9106"),
    ],
    ids=["monitor", "monitor-user", "supervisor", "home", "metrics", "supervisor-metrics"],
)
def test_every_unit_is_within_the_exposure_gate(tmp_path, args):
    """Issue 15's gate, as .ci/run applies it: exposure <= 1.5 (`--threshold=15`, systemd's
    0-100 scale) for the shipped units and every unit the command makes."""
    for name in ("sbw-can-monitor.service", "sbw-can-supervisor.service"):
        assert exposure(ROOT / "scripts" / name) <= EXPOSURE_GATE, name
    made = write_unit(tmp_path, "sbw-can-unit.service", unit(*args))
    assert exposure(made) <= EXPOSURE_GATE
    assert gate(made).returncode == 0


@needs_analyze
def test_the_gate_stops_a_unit_that_loses_its_system_call_filter(tmp_path):
    """Without its SystemCallFilter= lines the unit scores above 1.5 and the gate fails:
    the check CI runs can stop a regression."""
    text = unit("--interface", "can0")
    weaker = "".join(line for line in text.splitlines(True) if not line.startswith("SystemCallFilter="))
    path = write_unit(tmp_path, "sbw-can-monitor.service", weaker)
    assert exposure(path) > EXPOSURE_GATE
    assert gate(path).returncode != 0


def test_metrics_open_ipv4_to_the_loopback_alone_and_the_textfile_s_directory():
    """An IP socket only with --metrics-port, and then to 127.0.0.1 only; a textfile's
    directory writable, nothing else (ProtectSystem=strict)."""
    plain = directives(unit("--interface", "can0"))
    assert plain["RestrictAddressFamilies"] == ["AF_CAN AF_UNIX"] and "IPAddressAllow" not in plain
    made = directives(
        unit("--interface", "can0", "--metrics-port", "9105", "--metrics-textfile", "/var/lib/p/s.prom")
    )
    assert made["RestrictAddressFamilies"] == ["AF_CAN AF_UNIX AF_INET"]
    assert made["IPAddressDeny"] == ["any"] and made["IPAddressAllow"] == ["localhost"]
    assert made["ReadWritePaths"] == ["/var/lib/p"]
    assert "--metrics-port 9105 --metrics-textfile /var/lib/p/s.prom" in made["ExecStart"][0]


def test_an_installation_closed_to_others_is_warned_of(tmp_path):
    """A program under a 0700 directory (a checkout made by mktemp -d): the transient user
    of DynamicUser=yes could not exec it, so the command says so; --user silences it."""
    closed = tmp_path / "closed"
    (closed / "bin").mkdir(parents=True)
    program = closed / "bin" / "sbw-can"
    program.write_text("#!/bin/sh\n")
    program.chmod(0o755)
    closed.chmod(0o700)
    args = [*SBW, "systemd-unit", "--interface", "can0", "--exec", str(program)]
    out = subprocess.run(args, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "cannot read" in out.stderr and str(closed) in out.stderr
    out = subprocess.run([*args, "--user", "root"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "cannot read" not in out.stderr
    closed.chmod(0o755)
    tmp_path.chmod(0o755)
    opened = subprocess.run(args, capture_output=True, text=True, timeout=60)
    if all(os.stat(p).st_mode & 0o001 for p in tmp_path.parents):  # pytest's own base may be 0700
        assert "cannot read" not in opened.stderr


def test_the_units_load_their_keys_as_credentials_and_keep_their_freshness(tmp_path):
    """LoadCredential= for each key the daemon needs (the supervisor both links', the
    monitor its own), a StateDirectory= per unit; a missing key is a warning that says how
    to make it."""
    keys = tmp_path / "keys"
    mon = unit("--interface", "can0", "--keys", str(keys))
    sup = unit("--interface", "can0", "--supervisor", "--keys", str(keys))
    assert f"LoadCredential=diag.key:{keys}/diag.key" in mon.splitlines()
    assert not any(ln.startswith("LoadCredential=sup.key") for ln in mon.splitlines())
    assert {f"LoadCredential={k}.key:{keys}/{k}.key" for k in ("diag", "sup")} <= set(sup.splitlines())
    assert "StateDirectory=sbw-can-monitor" in mon and "StateDirectory=sbw-can-supervisor" in sup
    out = subprocess.run([*SBW, "systemd-unit", "--interface", "can0", "--keys", str(keys)],
                         capture_output=True, text=True)  # fmt: skip
    assert f"sbw-can keygen {keys}" in out.stderr
    bad = subprocess.run([*SBW, "systemd-unit", "--interface", "can0", "--keys", "rel/keys"],
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode == 2 and "absolute" in bad.stderr

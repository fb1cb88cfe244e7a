"""`sbw-can systemd-unit`: a systemd unit that runs the monitor (or the supervisor) of
this very installation on one SocketCAN interface.

ExecStart is `sys.executable -m sbw_can`, the interpreter running this command, its
path not resolved. That is this installation by construction, however the command was
started: in a venv or a pipx environment `sys.executable` is the environment's
`bin/python`, whose `pyvenv.cfg` gives it the environment's packages (resolving the
symbolic link would give the base interpreter without them). The alternatives name
another program: `sys.argv[0]` is `sbw_can/__main__.py` (not executable) under
`python -m sbw_can`, and `shutil.which("sbw-can")` the first `sbw-can` on this
shell's PATH (root's under sudo), maybe another installation. `--exec PATH` names the
program instead (an image's /usr/local/bin/sbw-can).

The unit is sandboxed (HARDENING; `systemd-analyze security` 0.9 SAFE, gated at 1.5 in
CI and tests/test_systemd_unit.py; docs/hardening.md). An installation in a home
directory, hidden by ProtectHome=, is made visible read-only: ProtectHome=tmpfs and
BindReadOnlyPaths= (the same score).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import pwd
import shlex
import stat
import sys
from collections.abc import Iterable
from pathlib import Path

from sbw_can import __version__
from sbw_can.cli import add_variant, check_variant, positive, prom_file, tcp_port

HOME_DIRS = ("/home", "/root", "/run/user")  # what ProtectHome=yes hides
KEYS_DIR = Path("/etc/sbw-can/keys")
MONITOR_UNIT = "sbw-can-monitor.service"
SUPERVISOR_UNIT = "sbw-can-supervisor.service"

# The sandbox (systemd 252 `systemd-analyze security`: 0.9 SAFE; the anchors review, 2.6).
# What stays exposed, and why: the CAN device lives in the host's network namespace (no
# PrivateNetwork=); AF_CAN and AF_UNIX (sd_notify) are needed; numba's JIT maps code
# executable, so MemoryDenyWriteExecute= would stop it. python-can's SocketCAN needs no
# AF_NETLINK and no capability (a raw CAN socket is unprivileged). RemoveIPC= and
# RestrictSUIDSGID= are implied by DynamicUser=yes; written out so that --user keeps them.
# tests/unit_sandbox.py rebuilds this sandbox in the CI guest and runs the monitor in it.
HARDENING = (
    "NoNewPrivileges=yes",
    "CapabilityBoundingSet=",
    "AmbientCapabilities=",
    "ProtectSystem=strict",
    "PrivateTmp=yes",
    "PrivateDevices=yes",
    "DevicePolicy=closed",
    "PrivateUsers=yes",
    "PrivateMounts=yes",
    "PrivateIPC=yes",
    "ProtectClock=yes",
    "ProtectHostname=yes",
    "ProtectKernelTunables=yes",
    "ProtectKernelModules=yes",
    "ProtectKernelLogs=yes",
    "ProtectControlGroups=yes",
    "ProtectProc=invisible",
    "ProcSubset=pid",
    "RestrictAddressFamilies=AF_CAN AF_UNIX",
    "RestrictNamespaces=yes",
    "RestrictRealtime=yes",
    "LockPersonality=yes",
    "SystemCallArchitectures=native",
    "SystemCallFilter=@system-service",
    "SystemCallFilter=~@privileged @resources",
    "SystemCallErrorNumber=EPERM",
    "IPAddressDeny=any",
    "KeyringMode=private",
    "UMask=0077",
    "RemoveIPC=yes",
    "RestrictSUIDSGID=yes",
)


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser(
        "systemd-unit",
        help="print a systemd unit that runs this installation's monitor (or supervisor) on an interface",
    )
    p.add_argument(
        "--interface",
        dest="netdev",
        required=True,
        metavar="IFACE",
        help="the SocketCAN network interface, e.g. can0: the unit starts when it appears, stops with it",
    )
    p.add_argument(
        "--supervisor", action="store_true", help=f"the supervisor's unit ({SUPERVISOR_UNIT}) instead"
    )
    p.add_argument(
        "--user",
        default=None,
        metavar="U",
        help="run as user U (default DynamicUser=yes, a transient user, which cannot read a home directory)",
    )
    add_variant(p)
    p.add_argument(
        "--dbc", type=Path, default=None, help="bus contract the daemon reads (default: the bundled)"
    )
    p.add_argument(
        "--watchdog",
        type=positive(float),
        default=2.0,
        metavar="S",
        help="the monitor's WatchdogSec= (default 2 s; it sends WATCHDOG=1 at half of it)",
    )
    p.add_argument(
        "--startup-grace",
        type=positive(float),
        default=None,
        metavar="S",
        help="--supervisor: supervise's --startup-grace (default its own, 1 s)",
    )
    p.add_argument(
        "--metrics-port", type=tcp_port, default=None, metavar="PORT",
        help="the daemon's --metrics-port: the unit then allows AF_INET, to 127.0.0.1 only",
    )  # fmt: skip
    p.add_argument(
        "--metrics-textfile", type=prom_file, default=None, metavar="FILE",
        help="the daemon's --metrics-textfile (absolute): the unit may write FILE's directory",
    )  # fmt: skip
    p.add_argument(
        "--keys", type=Path, default=KEYS_DIR, metavar="DIR",
        help=f"the links' keys (sbw-can keygen DIR), passed as credentials (default {KEYS_DIR})",
    )  # fmt: skip
    p.add_argument(
        "--exec",
        dest="program",
        type=Path,
        default=None,
        metavar="PATH",
        help="the sbw-can program to run, an absolute path (default: this installation, python -m sbw_can)",
    )
    p.set_defaults(func=run)


def device_unit(netdev: str) -> str:
    """The device unit systemd makes for network interface `netdev` (udev tags every one),
    its name escaped as `systemd-escape` does; ValueError for a name Linux refuses."""
    if not 0 < len(netdev) <= 15 or netdev in (".", "..") or any(c in "/:" for c in netdev):
        raise ValueError(f"--interface {netdev!r}: not a network interface name (1-15 characters, no / or :)")
    if not all(c.isascii() and c.isprintable() and not c.isspace() for c in netdev):
        raise ValueError(f"--interface {netdev!r}: not a network interface name (printable ASCII, no spaces)")
    escaped = "".join(
        c if c.isalnum() or (c in ":_." and not (i == 0 and c == ".")) else f"\\x{ord(c):02x}"
        for i, c in enumerate(netdev)
    )
    return f"sys-subsystem-net-devices-{escaped}.device"


def exec_word(arg: str) -> str:
    """One word of ExecStart=, as systemd splits and expands them (specifiers %, variables $)."""
    if any(not c.isprintable() for c in arg):
        raise ValueError(f"cannot put {arg!r} in a unit file")
    word = arg.replace("%", "%%").replace("$", "$$")
    if word and not any(c in word for c in " \"'\\;"):
        return word
    return '"' + word.replace("\\", "\\\\").replace('"', '\\"') + '"'


def program_of(exe: Path | None) -> list[str]:
    """The words of ExecStart= before the command: --exec, else this installation."""
    if exe is None:
        if not os.path.isabs(sys.executable) or not os.access(sys.executable, os.X_OK):
            raise ValueError(f"this interpreter, {sys.executable!r}, is not an executable path: give --exec")
        return [sys.executable, "-m", "sbw_can"]
    if not exe.is_absolute():
        raise ValueError(f"--exec {exe}: systemd needs an absolute path")
    return [str(exe)]


def installation_dirs(exe: Path | None) -> list[str]:
    """The directories the service must see to run the program (its interpreter, the
    environment, the packages' source, for an editable install), outermost only."""
    if exe is not None:
        where = os.path.dirname(os.path.realpath(exe))
        # a program in PREFIX/bin (a venv's, pipx's, /usr/local's) runs on the whole PREFIX
        found = {os.path.dirname(where) if os.path.basename(where) == "bin" else where}
    else:
        found = {sys.prefix, sys.base_prefix, os.path.dirname(os.path.realpath(sys.executable))}
        for package in ("sbw_can", "firmware_model"):
            spec = importlib.util.find_spec(package)
            if spec is not None and spec.origin is not None:
                found.add(str(Path(spec.origin).resolve().parents[1]))
    return outermost(found)


def outermost(dirs: Iterable[str]) -> list[str]:
    """The real paths of `dirs`, without those inside another."""
    ordered = sorted({os.path.realpath(d) for d in dirs})
    return [d for d in ordered if not any(d != o and d.startswith(o.rstrip("/") + "/") for o in ordered)]


def under(path: str, roots: tuple[str, ...]) -> bool:
    return any(path == r or path.startswith(r + "/") for r in roots)


def others_can_read(path: str) -> bool:
    """Whether a user other than the owner can reach and read `path` (DynamicUser's case)."""
    p = Path(path)
    try:
        if not p.stat().st_mode & stat.S_IROTH:
            return False
        return all(d.stat().st_mode & stat.S_IXOTH for d in (p, *p.parents))
    except OSError:
        return False


def unit_text(args: argparse.Namespace) -> tuple[str, list[str]]:
    """The unit for the parsed options, and the warnings to print with it."""
    device = device_unit(args.netdev)
    warnings = []
    environment: list[str] = []
    program = program_of(args.program)
    seen = installation_dirs(args.program)  # directories the service must see
    command = ["supervise" if args.supervisor else "monitor", "-i", "socketcan", "-c", args.netdev]
    if args.dbc is not None:
        if not args.dbc.is_file():
            raise ValueError(f"--dbc {args.dbc}: no such file")
        command += ["--dbc", str(args.dbc.resolve())]
        seen.append(str(args.dbc.resolve().parent))
    hardening = list(HARDENING)
    if args.metrics_port is not None:
        command += ["--metrics-port", str(args.metrics_port)]
        # the endpoint's socket: IPv4 on the loopback alone (exposure 1.2, under the 1.5 gate)
        hardening = [h + " AF_INET" if h.startswith("RestrictAddressFamilies=") else h for h in hardening]
        hardening.append("IPAddressAllow=localhost")
    if args.metrics_textfile is not None:
        if not args.metrics_textfile.is_absolute():
            raise ValueError(f"--metrics-textfile {args.metrics_textfile}: systemd needs an absolute path")
        command += ["--metrics-textfile", str(args.metrics_textfile)]
        hardening.append(f"ReadWritePaths={exec_word(str(args.metrics_textfile.parent))}")
    if args.supervisor:
        if args.variant is not None:
            raise ValueError("--variant is the monitor's: the supervisor has no calibration")
        if args.watchdog != 2.0:
            raise ValueError("--watchdog is the monitor's: the supervisor sends no sd_notify")
        if args.startup_grace is not None:
            command += ["--startup-grace", f"{args.startup_grace:g}"]
        name, cache = SUPERVISOR_UNIT, "sbw-can-supervisor"
    else:
        if args.startup_grace is not None:
            raise ValueError("--startup-grace is the supervisor's: give --supervisor")
        from sbw_can.sim.calibration import SETTINGS_ENV, settings_path

        check_variant(args.variant)
        if args.variant is not None:
            command += ["--variant", args.variant]
        settings = settings_path()
        if settings is not None:  # the calibration file this shell's monitor would run with
            environment.append(f"{SETTINGS_ENV}={settings.resolve()}")
            seen.append(str(settings.resolve().parent))
        name, cache = MONITOR_UNIT, "sbw-can"
    if not args.keys.is_absolute():
        raise ValueError(f"--keys {args.keys}: systemd needs an absolute path")
    links = ("diag", "sup") if args.supervisor else ("diag",)
    missing = [str(args.keys / f"{k}.key") for k in links if not (args.keys / f"{k}.key").exists()]
    if missing:
        warnings.append(
            f"no key {', '.join(missing)} here now: sudo sbw-can keygen {args.keys}, before starting"
        )
    if not Path("/sys/class/net", args.netdev).exists():
        warnings.append(f"no interface {args.netdev} here now: the service starts once it appears")
    if args.user is not None:
        try:
            pwd.getpwnam(args.user)
        except KeyError:
            warnings.append(f"no user {args.user!r} on this machine: create it before starting the service")
    hidden = [d for d in outermost(seen) if under(d, HOME_DIRS)]
    private = [d for d in outermost(seen) if under(d, ("/tmp", "/var/tmp"))]
    if private:
        warnings.append(f"the service has its own /tmp (PrivateTmp=yes): it cannot see {', '.join(private)}")
    if hidden and args.user is None and not all(others_can_read(d) for d in hidden):
        warnings.append(
            f"this installation is in a home directory ({', '.join(hidden)}) that DynamicUser's transient "
            "user cannot read: give --user with its owner"
        )
    # outside the homes nothing is bound in: a directory on the way closed to others (a
    # checkout made by mktemp -d is 0700) stops the transient user at exec
    closed = [d for d in outermost(seen) if not under(d, HOME_DIRS) and not others_can_read(d)]
    if closed and args.user is None:
        warnings.append(
            f"DynamicUser's transient user cannot read {', '.join(closed)} (a directory on the way is "
            "closed to others): give --user with its owner, or open the way (chmod o+rx)"
        )
    made_by = ["sbw-can", "systemd-unit", "--interface", args.netdev]
    for option, value in (
        ("--supervisor", args.supervisor or None),
        ("--user", args.user),
        ("--variant", args.variant),
        ("--dbc", args.dbc),
        ("--watchdog", None if args.supervisor or args.watchdog == 2.0 else f"{args.watchdog:g}"),
        ("--startup-grace", args.startup_grace),
        ("--metrics-port", args.metrics_port),
        ("--metrics-textfile", args.metrics_textfile),
        ("--keys", None if args.keys == KEYS_DIR else args.keys),
        ("--exec", args.program),
    ):
        if value is not None:
            made_by += [option] if value is True else [option, str(value)]
    made = shlex.join([*environment, *made_by])
    lines = [
        f"# {name}: made by `{made}` (sbw-can {__version__})",
        f"# for the installation of {program[0]}.",
        "#",
        f"#   {made} | sudo tee /etc/systemd/system/{name}",
        f"#   sudo systemctl daemon-reload && sudo systemctl enable --now {name.removesuffix('.service')}",
        f"#   journalctl -u {name.removesuffix('.service')} -f",
        "",
        "[Unit]",
    ]
    if args.supervisor:
        lines += [
            f"Description=sbw-can supervisor on {args.netdev}: DIAG_FaultStatus in, SUP_State out",
            "After=network.target",
            "# Start only once the CAN interface exists, stop with it.",
            f"BindsTo={device}",
            f"After={device}",
            "# After the monitor is READY (kernels loaded, bus open); not bound to it: a monitor",
            "# that stops is a fault that the supervisor reports (SAFE_STOP).",
            f"Wants={MONITOR_UNIT}",
            f"After={MONITOR_UNIT}",
            "",
            "[Service]",
            "# The supervisor sends no sd_notify: started once executed, no watchdog.",
            "Type=exec",
            f"ExecStart={' '.join(exec_word(w) for w in (*program, *command))}",
        ]
    else:
        lines += [
            f"Description=sbw-can steer-by-wire diagnostic monitor on {args.netdev}",
            "After=network.target",
            "# Start only once the CAN interface exists, stop with it.",
            f"BindsTo={device}",
            f"After={device}",
            "",
            "[Service]",
            "Type=notify",
            "NotifyAccess=main",
            f"ExecStart={' '.join(exec_word(w) for w in (*program, *command))}",
            f"WatchdogSec={args.watchdog:g}s",
        ]
    lines += [
        "Restart=on-failure",
        "RestartSec=1s",
        "# SIGTERM ends the loop (during start-up, the start-up); it exits 0 within a step or two.",
        "KillSignal=SIGTERM",
        "TimeoutStopSec=5s",
        f"SyslogIdentifier={name.removesuffix('.service')}",
        "# The compiled kernels (and the calibration) are cached here: restarts do not recompile.",
        f"CacheDirectory={cache}",
        f"Environment=NUMBA_CACHE_DIR=/var/cache/{cache} SBW_CAN_CACHE_DIR=/var/cache/{cache}",
        *(f"Environment={exec_word(e)}" for e in environment),
        "# The links' keys, readable by this service alone in $CREDENTIALS_DIRECTORY; the",
        "# freshness counters, kept across restarts so that a restart opens no replay window.",
        *(f"LoadCredential={k}.key:{exec_word(str(args.keys / f'{k}.key'))}" for k in links),
        f"StateDirectory={name.removesuffix('.service')}",
        "DynamicUser=yes" if args.user is None else f"User={exec_word(args.user)}",
    ]
    if hidden:
        lines += [
            "# The installation is in a home directory: only it is visible there, read-only.",
            "ProtectHome=tmpfs",
            f"BindReadOnlyPaths={' '.join(exec_word(d) for d in hidden)}",
        ]
    else:
        lines.append("ProtectHome=yes")
    lines += [*hardening, "", "[Install]", f"WantedBy=multi-user.target {device}", ""]
    return "\n".join(lines), warnings


def run(args: argparse.Namespace) -> int:
    text, warnings = unit_text(args)
    for w in warnings:
        print(f"sbw-can systemd-unit: warning: {w}", file=sys.stderr)
    sys.stdout.write(text)
    return 0

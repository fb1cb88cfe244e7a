"""Run inside the unit's sandbox (tests/unit_sandbox.py): what the sandbox lets the process
do, as JSON on stdout. Each entry is the outcome ("ok" or the errno's name) of one thing
the monitor needs or one thing the unit forbids; tests/test_vcan.py asserts them."""

from __future__ import annotations

import ctypes
import errno
import json
import os
import socket
import sys


def outcome(fn) -> str:
    try:
        fn()
    except OSError as exc:
        return errno.errorcode.get(exc.errno or 0, str(exc))
    return "ok"


def _can_bind() -> None:
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
        s.bind((sys.argv[1],))


def _family(fam: int) -> None:
    socket.socket(fam, socket.SOCK_STREAM if fam != socket.AF_NETLINK else socket.SOCK_RAW).close()


def _write(path: str) -> None:
    with open(path, "w") as f:
        f.write("x")
    os.unlink(path)


def _libc(name: str, *args) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    if getattr(libc, name)(*args) != 0:
        e = ctypes.get_errno()
        raise OSError(e, os.strerror(e))


def _jit() -> None:
    from numba import njit

    @njit
    def f(x):  # compiled here, in the sandbox: the JIT must map code executable
        return 2 * x + 1

    if f(20) != 41:
        raise OSError(errno.EIO, "wrong result")


def _status(field: str) -> str:
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return line.split()[1]
    return "?"


def main() -> None:
    cache = sys.argv[2]
    report = {
        "uid": os.getuid(),
        "cap_eff": _status("CapEff"),
        "cap_bnd": _status("CapBnd"),
        "no_new_privs": _status("NoNewPrivs"),
        "seccomp": _status("Seccomp"),
        "umask": oct(os.umask(0o077)),
        "af_can_bind": outcome(_can_bind),
        "af_unix": outcome(lambda: _family(socket.AF_UNIX)),
        "af_inet": outcome(lambda: _family(socket.AF_INET)),
        "af_inet6": outcome(lambda: _family(socket.AF_INET6)),
        "af_netlink": outcome(lambda: _family(socket.AF_NETLINK)),
        "af_packet": outcome(lambda: _family(socket.AF_PACKET)),
        "numba_jit": outcome(_jit),
        "write_cache": outcome(lambda: _write(os.path.join(cache, "probe"))),
        "write_tmp": outcome(lambda: _write("/tmp/probe")),
        "write_usr": outcome(lambda: _write("/usr/probe")),
        "write_etc": outcome(lambda: _write("/etc/probe")),
        "read_proc_cpuinfo": outcome(lambda: open("/proc/cpuinfo").close()),
        "read_dev_kmsg": outcome(lambda: open("/dev/kmsg").close()),
        "home_root": sorted(os.listdir("/root")) if os.access("/root", os.R_OK) else "hidden",
        "sethostname": outcome(lambda: socket.sethostname("sandbox")),
        "mount": outcome(lambda: _libc("mount", b"none", b"/tmp", b"tmpfs", 0, None)),
        "unshare_net": outcome(lambda: _libc("unshare", 0x40000000)),
        "sched_fifo": outcome(lambda: os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))),
        "setuid_bit": outcome(lambda: open("/tmp/s", "w").close() or os.chmod("/tmp/s", 0o4755)),
        "personality": outcome(lambda: _libc("personality", 0x0040000)),  # ADDR_NO_RANDOMIZE
    }
    print(json.dumps(report))


if __name__ == "__main__":
    main()

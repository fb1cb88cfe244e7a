"""A systemd unit's sandbox rebuilt without systemd, for the CI guest (its init is busybox,
not systemd): issue 15 asks that the daemons be run once under their units' restrictions,
to show that numba and python-can work inside them.

    python -m tests.unit_sandbox UNIT CACHE -- PROGRAM ARG...

As root, it reads UNIT's [Service] directives, enters new mount, IPC and UTS namespaces,
builds the file system the directives describe (everything read-only, private /tmp and
/dev, /proc with only processes, homes hidden, CACHE as the writable CacheDirectory=,
CACHE-state as the StateDirectory=, LoadCredential='s files copied into a private
read-only $CREDENTIALS_DIRECTORY the service's user alone reads),
joins a private keyring, sets the umask, drops to the service's user and every
capability, sets no-new-privileges, loads the system-call filter (the groups as
`systemd-analyze syscall-filter` lists them, address families, namespaces, personality,
realtime, set-uid bits) and execs PROGRAM with a service's environment.

Every directive of the unit is either rebuilt here or in NOT_REBUILT with the reason it
changes nothing the process can do in the guest; any other directive stops the run, so
that a restriction added to the unit cannot escape this proof.
"""

from __future__ import annotations

import ctypes
import errno
import os
import pwd
import shlex
import socket
import stat
import subprocess
import sys
from pathlib import Path

REBUILT = {
    "NoNewPrivileges", "CapabilityBoundingSet", "AmbientCapabilities", "ProtectSystem", "PrivateTmp",
    "PrivateDevices", "PrivateMounts", "PrivateIPC", "ProtectClock", "ProtectHostname",
    "ProtectKernelTunables", "ProtectKernelModules", "ProtectKernelLogs", "ProtectControlGroups",
    "ProtectProc", "ProcSubset", "RestrictAddressFamilies", "RestrictNamespaces", "RestrictRealtime",
    "LockPersonality", "SystemCallArchitectures", "SystemCallFilter", "SystemCallErrorNumber",
    "KeyringMode", "UMask", "RestrictSUIDSGID", "ProtectHome", "BindReadOnlyPaths", "DynamicUser", "User",
    "CacheDirectory", "Environment", "ExecStart", "WatchdogSec", "StateDirectory", "LoadCredential",
}  # fmt: skip
NOT_REBUILT = {
    # the service manager's business, not a restriction of the process
    "Type": "start-up protocol", "NotifyAccess": "who may notify (the test's socket takes the main pid's)",
    "Restart": "restart policy", "RestartSec": "restart policy", "KillSignal": "stop protocol",
    "TimeoutStopSec": "stop protocol", "SyslogIdentifier": "log naming",
    # cgroup-based (no systemd cgroup here), and covered by what is rebuilt
    "IPAddressDeny": "cgroup BPF on IP traffic; no IP socket can be made (RestrictAddressFamilies)",
    "DevicePolicy": "cgroup device ACL; the private /dev holds only the pseudo-devices it allows",
    "RemoveIPC": "clean-up after the service stops",
    "PrivateUsers": "a user namespace mapping only root and the service's user: no file the service "
    "reads belongs to another user but root (read-only system files)",
}  # fmt: skip

libc = ctypes.CDLL(None, use_errno=True)
CLONE_NEWNS, CLONE_NEWUTS, CLONE_NEWIPC = 0x00020000, 0x04000000, 0x08000000
# every namespace flag of clone(2): RestrictNamespaces=yes refuses them all
# (NEWNS, NEWUTS, NEWIPC, NEWUSER, NEWPID, NEWNET, NEWCGROUP, NEWTIME)
CLONE_NS_FLAGS = 0x00020000 | 0x04000000 | 0x08000000 | 0x10000000 | 0x20000000 | 0x40000000 | 0x02000000
CLONE_NS_FLAGS |= 0x80
MS_RDONLY, MS_NOSUID, MS_NODEV, MS_NOEXEC, MS_REMOUNT, MS_BIND, MS_REC = 1, 2, 4, 8, 32, 4096, 16384
MS_PRIVATE = 1 << 18
PR_CAPBSET_DROP, PR_SET_NO_NEW_PRIVS, PR_CAP_AMBIENT, PR_CAP_AMBIENT_CLEAR_ALL = 24, 38, 47, 4
SYS_KEYCTL, KEYCTL_JOIN_SESSION_KEYRING = 250, 1  # x86-64
AF_MAX = 46
SERVICE_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
HOMES = ("/home", "/root", "/run/user")
NOBODY = 65534  # DynamicUser=yes stands in as nobody:nogroup
CREDENTIALS = "/run/credentials/sbw-can"  # systemd's is /run/credentials/<unit>


def service_directives(text: str) -> list[tuple[str, str]]:
    """(key, value) of the [Service] section, in order."""
    out, section = [], None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line
        elif section == "[Service]":
            key, _, value = line.partition("=")
            out.append((key, value))
    unknown = sorted({k for k, _ in out} - REBUILT - set(NOT_REBUILT))
    if unknown:
        raise SystemExit(f"unit_sandbox: directives not rebuilt here: {', '.join(unknown)}")
    return out


def _check(rc: int, what: str) -> None:
    """libc's failure: -1 with errno (keyctl returns the keyring's serial on success)."""
    if rc == -1:
        e = ctypes.get_errno()
        raise OSError(e, f"{what}: {os.strerror(e)}")


def _mount(src: str | None, target: str, fstype: str | None, flags: int, data: str | None = None) -> None:
    enc = lambda s: s.encode() if s is not None else None  # noqa: E731
    _check(
        libc.mount(enc(src), enc(target), enc(fstype), ctypes.c_ulong(flags), enc(data)), f"mount {target}"
    )


def _mount_points() -> list[tuple[str, int]]:
    """Mount points of this namespace (octal escapes undone) with their nosuid/nodev/noexec."""
    out = []
    for line in Path("/proc/self/mountinfo").read_text().splitlines():
        fields = line.split()
        point = fields[4].encode().decode("unicode_escape")
        opts = fields[5].split(",")
        keep = (MS_NOSUID if "nosuid" in opts else 0) | (MS_NODEV if "nodev" in opts else 0)
        out.append((point, keep | (MS_NOEXEC if "noexec" in opts else 0)))
    return out


def read_only_everything() -> None:
    """ProtectSystem=strict, ProtectKernelTunables=, ProtectControlGroups=: every mount
    read-only (/dev and /proc are replaced after)."""
    for point, keep in _mount_points():
        try:
            _mount(None, point, None, MS_BIND | MS_REMOUNT | MS_RDONLY | keep)
        except OSError as exc:
            if exc.errno not in (errno.ENOENT, errno.EACCES):  # a mount hidden under another
                raise


def private_dev() -> None:
    """PrivateDevices=yes: a /dev of null, zero, full, random, urandom, tty, shm and pts."""
    _mount("tmpfs", "/dev", "tmpfs", MS_NOSUID | MS_NOEXEC, "mode=755")
    for name, major, minor in (("null", 1, 3), ("zero", 1, 5), ("full", 1, 7), ("random", 1, 8),
                               ("urandom", 1, 9), ("tty", 5, 0)):  # fmt: skip
        os.mknod(f"/dev/{name}", 0o666 | stat.S_IFCHR, os.makedev(major, minor))
        os.chmod(f"/dev/{name}", 0o666)
    for d in ("shm", "pts"):
        os.mkdir(f"/dev/{d}")
    _mount("tmpfs", "/dev/shm", "tmpfs", MS_NOSUID | MS_NODEV, "mode=1777")
    _mount("devpts", "/dev/pts", "devpts", MS_NOSUID | MS_NOEXEC, "newinstance,ptmxmode=0666,mode=620")
    for name, to in (("fd", "/proc/self/fd"), ("stdin", "/proc/self/fd/0"), ("stdout", "/proc/self/fd/1"),
                     ("stderr", "/proc/self/fd/2"), ("ptmx", "pts/ptmx")):  # fmt: skip
        os.symlink(to, f"/dev/{name}")


def hide_homes(mode: str, visible: list[str]) -> None:
    """ProtectHome=yes: the homes empty and inaccessible; tmpfs: empty, with BindReadOnlyPaths=
    made visible read-only inside (bound from descriptors opened before they are hidden)."""
    held = {p: os.open(p, os.O_PATH) for p in visible}
    for home in (h for h in HOMES if os.path.isdir(h)):
        _mount("tmpfs", home, "tmpfs", MS_NOSUID | MS_NODEV, "mode=755" if mode == "tmpfs" else "mode=000")
        for path, fd in held.items():
            if path == home or path.startswith(home + "/"):
                os.makedirs(path, exist_ok=True)
                _mount(f"/proc/self/fd/{fd}", path, None, MS_BIND | MS_REC)
                _mount(None, path, None, MS_BIND | MS_REMOUNT | MS_RDONLY)
        _mount(None, home, None, MS_REMOUNT | MS_RDONLY | MS_NOSUID | MS_NODEV)
    for fd in held.values():
        os.close(fd)


def syscall_groups() -> dict[str, list[str]]:
    """systemd's groups (`systemd-analyze syscall-filter`): name -> members (calls or @groups)."""
    text = subprocess.run(
        ["systemd-analyze", "syscall-filter"], capture_output=True, text=True, check=True
    ).stdout
    groups: dict[str, list[str]] = {}
    current = None
    for line in text.splitlines():
        if line.startswith("@"):
            current = line.strip()
            groups[current] = []
        elif current and line.strip() and not line.strip().startswith("#"):
            groups[current].append(line.strip())
    return groups


def expand(names: list[str], groups: dict[str, list[str]]) -> set[str]:
    out: set[str] = set()
    for n in names:
        out |= expand(groups[n], groups) if n.startswith("@") else {n}
    return out


def build_filter(d: list[tuple[str, str]]):
    """The unit's seccomp filter: SystemCallFilter= allow- then deny-lists (EPERM, the
    SystemCallErrorNumber=), and the rules systemd adds for the other directives."""
    import pyseccomp as sc

    keys = {k: v for k, v in d}
    err = getattr(errno, keys.get("SystemCallErrorNumber", "EPERM"))
    groups = syscall_groups()
    allowed: set[str] = set()
    for k, v in d:
        if k == "SystemCallFilter":
            names = v.removeprefix("~").split()
            named = expand(names, groups)
            allowed = (allowed - named) if v.startswith("~") else (allowed | named)
    deny = {"ProtectClock": ["@clock"], "ProtectKernelModules": ["@module"], "ProtectKernelLogs": ["syslog"],
            "ProtectHostname": ["sethostname", "setdomainname"], "PrivateDevices": ["@raw-io"]}  # fmt: skip
    for k, names in deny.items():
        if keys.get(k) == "yes":
            allowed -= expand(names, groups)
    conditional = {"socket", "clone", "clone3", "unshare", "setns", "personality", "sched_setscheduler",
                   "sched_setattr", "chmod", "fchmod", "fchmodat"}  # fmt: skip
    f = sc.SyscallFilter(sc.ERRNO(err))
    for name in sorted(allowed - conditional):
        try:
            f.add_rule(sc.ALLOW, name)
        except (ValueError, OSError):
            pass  # not a call of this architecture
    families = {getattr(socket, fam) for fam in keys.get("RestrictAddressFamilies", "").split()}
    for fam in range(AF_MAX):
        f.add_rule(
            sc.ALLOW if fam in families else sc.ERRNO(errno.EAFNOSUPPORT), "socket", sc.Arg(0, sc.EQ, fam)
        )
    if keys.get("RestrictNamespaces") == "yes":
        f.add_rule(sc.ALLOW, "clone", sc.Arg(0, sc.MASKED_EQ, CLONE_NS_FLAGS, 0))
        f.add_rule(sc.ERRNO(errno.ENOSYS), "clone3")  # its flags are behind a pointer: glibc falls back
    if keys.get("LockPersonality") == "yes":
        for persona in (0, 0xFFFFFFFF):  # PER_LINUX, and the query
            f.add_rule(sc.ALLOW, "personality", sc.Arg(0, sc.EQ, persona))
    if keys.get("RestrictRealtime") == "yes":
        for policy in (0, 3, 5):  # SCHED_OTHER, SCHED_BATCH, SCHED_IDLE; sched_setattr refused
            f.add_rule(sc.ALLOW, "sched_setscheduler", sc.Arg(1, sc.EQ, policy))
    if keys.get("RestrictSUIDSGID") == "yes":
        for name, arg in (("chmod", 1), ("fchmod", 1), ("fchmodat", 2)):
            f.add_rule(sc.ALLOW, name, sc.Arg(arg, sc.MASKED_EQ, stat.S_ISUID | stat.S_ISGID, 0))
    return f


def drop_capabilities(last: int) -> None:
    """CapabilityBoundingSet= (empty), AmbientCapabilities= (empty): capabilities 0..last."""
    for cap in range(last + 1):
        _check(libc.prctl(PR_CAPBSET_DROP, cap, 0, 0, 0), f"drop capability {cap}")
    _check(libc.prctl(PR_CAP_AMBIENT, PR_CAP_AMBIENT_CLEAR_ALL, 0, 0, 0), "clear ambient capabilities")


def clear_capability_sets() -> None:
    """capset(2) to nothing: a service left as root (User=root) keeps no capability either."""
    header = (ctypes.c_uint32 * 2)(0x20080522, 0)  # _LINUX_CAPABILITY_VERSION_3, this process
    data = (ctypes.c_uint32 * 6)()  # effective, permitted, inheritable of both 32-bit words
    _check(libc.capset(header, data), "capset")


def enter(d: list[tuple[str, str]], cache: Path) -> dict[str, str]:
    """Everything but the system-call filter; returns the service's environment."""
    keys = {k: v for k, v in d}
    if keys.get("DynamicUser") == "yes":
        uid = gid = NOBODY
        user = "nobody"
    else:
        pw = pwd.getpwnam(keys.get("User", "root"))
        uid, gid, user = pw.pw_uid, pw.pw_gid, pw.pw_name
    last_cap = int(Path("/proc/sys/kernel/cap_last_cap").read_text())  # before /proc shows only pids
    _check(libc.unshare(CLONE_NEWNS | CLONE_NEWIPC | CLONE_NEWUTS), "unshare")  # PrivateMounts/IPC, Hostname
    _mount(None, "/", None, MS_REC | MS_PRIVATE)
    for where, dirs, files in os.walk(cache):  # CacheDirectory= is the service user's
        for name in (".", *dirs, *files):
            os.chown(os.path.join(where, name), uid, gid)
    state = keys.get("StateDirectory", "").split()
    state_src = cache.with_name(cache.name + "-state")  # made and given to the service user while writable
    if state:
        state_src.mkdir(exist_ok=True)
        os.chown(state_src, uid, gid)
    creds = [v.split(":", 1) for k, v in d if k == "LoadCredential"]
    if creds:  # a mount point made before the system goes read-only (the guest's /run is throwaway)
        os.makedirs(CREDENTIALS, exist_ok=True)
    read_only_everything()
    if creds:  # LoadCredential=: copies in a private read-only tmpfs, 0400, the service user's
        _mount("tmpfs", CREDENTIALS, "tmpfs", MS_NOSUID | MS_NODEV | MS_NOEXEC, "mode=0500")
        for name, path in creds:
            dst = os.path.join(CREDENTIALS, name)
            with open(path, "rb") as f_in, open(dst, "wb") as f_out:
                f_out.write(f_in.read())
            os.chmod(dst, 0o400)
            os.chown(dst, uid, gid)
        os.chown(CREDENTIALS, uid, gid)
        _mount(None, CREDENTIALS, None, MS_REMOUNT | MS_RDONLY | MS_NOSUID | MS_NODEV | MS_NOEXEC)
    for tmp in ("/tmp", "/var/tmp"):  # PrivateTmp=yes
        _mount("tmpfs", tmp, "tmpfs", MS_NOSUID | MS_NODEV, "mode=1777")
    names = keys.get("CacheDirectory", "").split()
    if names:  # CacheDirectory=: writable; the rest of /var/cache is hidden (stricter than systemd)
        _mount("tmpfs", "/var/cache", "tmpfs", MS_NOSUID | MS_NODEV, "mode=755")
        os.mkdir(f"/var/cache/{names[0]}")
        _mount(str(cache), f"/var/cache/{names[0]}", None, MS_BIND)
        # a bind keeps its source's flags, made read-only above: writable again
        _mount(None, f"/var/cache/{names[0]}", None, MS_BIND | MS_REMOUNT | MS_NOSUID | MS_NODEV)
    if state:  # StateDirectory=: writable, the service user's; the rest of /var/lib hidden
        _mount("tmpfs", "/var/lib", "tmpfs", MS_NOSUID | MS_NODEV, "mode=755")
        os.mkdir(f"/var/lib/{state[0]}")
        _mount(str(state_src), f"/var/lib/{state[0]}", None, MS_BIND)
        _mount(None, f"/var/lib/{state[0]}", None, MS_BIND | MS_REMOUNT | MS_NOSUID | MS_NODEV)
    hide_homes(keys.get("ProtectHome", "no"), keys.get("BindReadOnlyPaths", "").split())
    private_dev()
    opts = [f"hidepid={keys['ProtectProc']}"] if "ProtectProc" in keys else []
    opts += [f"subset={keys['ProcSubset']}"] if keys.get("ProcSubset", "all") != "all" else []
    _mount("proc", "/proc", "proc", MS_NOSUID | MS_NODEV | MS_NOEXEC, ",".join(opts) or None)
    if keys.get("KeyringMode") == "private":
        _check(libc.syscall(SYS_KEYCTL, KEYCTL_JOIN_SESSION_KEYRING, None), "keyctl join session keyring")
    os.umask(int(keys.get("UMask", "0022"), 8))
    drop_capabilities(last_cap)
    os.setgroups([])
    os.setresgid(gid, gid, gid)
    os.setresuid(uid, uid, uid)
    clear_capability_sets()
    if keys.get("NoNewPrivileges") == "yes":
        _check(libc.prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0), "no_new_privs")
    env = {"PATH": SERVICE_PATH, "LANG": "C.UTF-8", "USER": user, "LOGNAME": user, "HOME": "/"}
    for k, v in d:
        if k == "Environment":
            env.update(w.split("=", 1) for w in shlex.split(v))
    if state:
        env["STATE_DIRECTORY"] = f"/var/lib/{state[0]}"
    if creds:
        env["CREDENTIALS_DIRECTORY"] = CREDENTIALS
    if "WatchdogSec" in keys:
        env |= {"WATCHDOG_USEC": str(round(float(keys["WatchdogSec"].rstrip("s")) * 1e6)),
                "WATCHDOG_PID": str(os.getpid())}  # fmt: skip
    return env


def prepare_cache(dst: Path) -> None:
    """The CacheDirectory= a started service would have: the caches this installation
    filled (sbw-can's; numba's kernels, laid out as under NUMBA_CACHE_DIR), copied to
    `dst`, so that the sandboxed daemon loads rather than compiles (the unit's
    Environment= points numba and sbw-can there)."""
    import shutil

    from numba.core.caching import _CacheLocator

    from sbw_can._cache import cache_dir

    dst.mkdir(parents=True, exist_ok=True)
    if cache_dir().is_dir():
        for f in cache_dir().iterdir():
            if f.is_file() and not f.name.startswith("measurements-"):
                shutil.copy2(f, dst / f.name)
    root = Path(__file__).resolve().parents[1]
    for pycache in [*root.glob("firmware_model/__pycache__"), *root.glob("sbw_can/**/__pycache__")]:
        files = [f for f in pycache.iterdir() if f.suffix in (".nbi", ".nbc", ".depends")]
        if files:
            sub = dst / _CacheLocator.get_suitable_cache_subpath(str(pycache.parent / "x.py"))
            sub.mkdir(exist_ok=True)
            for f in files:
                shutil.copy2(f, sub / f.name)


def main(argv: list[str]) -> None:
    unit, cache, sep, *program = argv
    if sep != "--" or not program:
        raise SystemExit("usage: python -m tests.unit_sandbox UNIT CACHE -- PROGRAM ARG...")
    d = service_directives(Path(unit).read_text())
    f = build_filter(d)  # before the mounts: it runs systemd-analyze
    env = enter(d, Path(cache).resolve())
    # what the harness passes on: the notify socket, and the CPU the caches were compiled for
    env |= {k: os.environ[k] for k in ("NOTIFY_SOCKET", "NUMBA_CPU_NAME") if k in os.environ}
    f.load()
    os.execve(program[0], program, env)


if __name__ == "__main__":
    main(sys.argv[1:])

"""Keys and freshness state of the authenticated links (`sbw_can.bus.secoc`).

A link's key is 16 bytes (AES-128) in a file of its own, `<link>.key`: 32 hex digits, or
the 16 raw bytes. It is looked up in `--key-dir`, else in `$CREDENTIALS_DIRECTORY`
(systemd's `LoadCredential=diag.key:/etc/sbw-can/keys/diag.key`). A key file that group or
others may read, or that is not a regular file, is refused: a key anyone on the host can
read authenticates nothing. Key bytes never reach a log line, an error or a repr.

Freshness: the sender's counter is persisted write-ahead: the file holds the end of a
reserved block of values, written before any of them is used, so that a crash at any
point never reuses a value (it skips at most a block). The receiver's file holds the last
freshness value it accepted, so that after a restart it takes no older frame for new.
Both live in the state directory (`--state-dir`, else `$STATE_DIRECTORY`, systemd's
`StateDirectory=`), written atomically (temporary file, fsync, rename).
"""

from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path

KEY_BYTES = 16
LINKS = ("diag", "sup")  # monitor -> supervisor, supervisor -> the vehicle
RESERVE = 1 << 16  # freshness values reserved per write: one write per 5.5 min at 200 Hz


class KeyFileError(ValueError):
    """A key that is missing, unreadable, malformed or too widely readable."""


class Key:
    """A link's AES-128 key; its bytes are not shown by repr or str."""

    __slots__ = ("_bytes", "link", "source")

    def __init__(self, link: str, secret: bytes, source: str) -> None:
        if len(secret) != KEY_BYTES:
            raise KeyFileError(f"the {link} key from {source} is {len(secret)} bytes, not {KEY_BYTES}")
        self.link, self.source, self._bytes = link, source, bytes(secret)

    @property
    def secret(self) -> bytes:
        return self._bytes

    def __repr__(self) -> str:
        return f"Key({self.link!r}, from {self.source}, 16 bytes hidden)"

    __str__ = __repr__


def key_dir(arg: Path | None) -> Path | None:
    """Where keys are: the option, else systemd's credentials directory, else None."""
    if arg is not None:
        return arg
    creds = os.environ.get("CREDENTIALS_DIRECTORY")
    return Path(creds) if creds else None


def read_key(path: Path, link: str) -> Key:
    """The key in `path`, checked: a regular file, no access for group or others,
    32 hex digits (whitespace around them allowed) or 16 raw bytes. Raises KeyFileError."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError as exc:
        raise KeyFileError(f"cannot open the {link} key {path}: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"the {link} key {path} is not a regular file")
        if st.st_mode & 0o077:
            raise KeyFileError(
                f"the {link} key {path} is open to group or others (mode {stat.S_IMODE(st.st_mode):04o}): "
                f"chmod 600 {path}"
            )
        raw = os.read(fd, 4 * KEY_BYTES + 1)
    finally:
        os.close(fd)
    text = raw.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return Key(link, bytes.fromhex(text.decode("ascii")), str(path))
        except (UnicodeDecodeError, ValueError):
            pass  # not hex: maybe 32 raw bytes, refused below by length
    if len(raw) == KEY_BYTES:
        return Key(link, raw, str(path))
    raise KeyFileError(f"the {link} key {path} holds neither 32 hex digits nor 16 bytes (sbw-can keygen)")


def load_key(directory: Path | None, link: str) -> Key | None:
    """`<link>.key` in `directory` (None: no key configured). Raises KeyFileError when the
    directory is given but the key is missing or bad: a daemon told to authenticate never
    falls back to sending in clear."""
    if directory is None:
        return None
    return read_key(directory / f"{link}.key", link)


def write_key(path: Path, force: bool = False) -> None:
    """A new random key in `path` (hex, mode 0600, created with it: never readable by
    others even for a moment). Refuses to overwrite unless `force`."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_CLOEXEC | (os.O_TRUNC if force else os.O_EXCL)
    fd = os.open(path, flags, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, (secrets.token_bytes(KEY_BYTES).hex() + "\n").encode())
    finally:
        os.close(fd)


def state_dir(arg: Path | None) -> Path | None:
    if arg is not None:
        return arg
    env = os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(env) if env else None


def _write_int(path: Path, value: int) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o600)
    try:
        os.write(fd, f"{value}\n".encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    tmp.replace(path)


def _read_int(path: Path) -> int:
    """The value in a state file; 0 for none. Raises ValueError on a damaged one: a
    freshness state that cannot be read must not be taken for a fresh start."""
    try:
        text = path.read_text().strip()
    except FileNotFoundError:
        return 0
    except OSError as exc:
        raise ValueError(f"cannot read the freshness state {path}: {exc.strerror or exc}") from None
    if not text.isdigit():
        raise ValueError(
            f"the freshness state {path} is damaged ({text[:20]!r}); see docs/bus.md, key rotation"
        )
    return int(text)


class TxFreshness:
    """The sender's freshness counter of one link, reserved ahead in `path` (None: in
    memory only, for tests and the in-process demo)."""

    def __init__(self, path: Path | None, reserve: int = RESERVE) -> None:
        self.path, self.reserve = path, reserve
        # The file holds the end of the last run's reservation: no value from there on was
        # used. Values start at 1: a receiver's floor of 0 means none accepted yet.
        self.next = max(_read_int(path) if path is not None else 0, 1)
        self._reserve(self.next)

    def _reserve(self, need: int) -> None:
        """Cover the values below `need` and a block more, on disk before any is sent."""
        self.reserved = need + self.reserve
        if self.path is not None:
            _write_int(self.path, self.reserved)

    def take(self, n: int) -> int:
        """The first of n consecutive unused values."""
        if self.next + n > self.reserved:
            self._reserve(self.next + n)
        first = self.next
        self.next += n
        return first


class RxFreshness:
    """The receiver's last accepted freshness value of one link, persisted on `save`."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.floor = _read_int(path) if path is not None else 0  # from before the start
        self.saved = self.floor

    def save(self, value: int) -> None:
        if self.path is not None and value > self.saved:
            _write_int(self.path, value)
            self.saved = value

"""Authenticated vehicle inputs: the frames a profile's `[auth]` table says are secured.

E2E and checksums catch corruption; a node that masquerades as the yaw-rate sensor
computes them as easily as the sensor does. Where the vehicle's ECUs authenticate their
frames, the monitor verifies them before it reads a value (docs/profiles.md, [auth]):

    [auth]
    key = "vehicle"                          # vehicle.key in --key-dir / the credentials
    messages = { ESC_Yaw = "ESC_YawSync" }   # secured message = its freshness sync message

The scheme is the one of our status links (`sbw_can.bus.secoc`: SecOC profile 1 sizes):
each secured message has its own 40-bit freshness value (FV), its DBC signals
`Freshness` (8 bits, one whole byte: the FV's low bits) and `Authenticator` (3 whole
bytes: the first 24 bits of AES-128 CMAC over frame ID | the authentic bytes | FV). The
authentic bytes are the frame's other bytes, which must be contiguous and hold every
signal the frame carries but its checksum: a value the MAC does not cover could be
altered at will. The checksum (E2E CRC in byte 0, Toyota's in the last) is sealed last,
over the MAC. Its sync message carries the full FV (`FreshnessValue`, bytes 0..4) and its
MAC (bytes 5..7) once a second.

In the monitor's frame path a block of frames is verified before the compiled receiver
(one AES call per run of genuine frames, `Verifier.check_block`); a frame that fails is
flagged F_UNAUTH and the receiver gives its message the status AUTH_FAILED: its values
and counter are never read, and, as after a frame failing its CRC, the message is invalid
until its next authentic frame (the steps between are INPUT_INVALID with that cause). A
bus on which a node forges the yaw rate is not one to diagnose on; the monitor says why.
Frames before a message's first sync are UNSYNCED, and refused the same way.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sbw_can.bus.frames import F_ERROR, F_EXTENDED, F_FD, F_REMOTE, F_UNAUTH, Frames
from sbw_can.bus.keys import LINKS, Key, RxFreshness, TxFreshness
from sbw_can.bus.secoc import SYNC_CYCLE_S, TAG_BYTES, Cmac, SecuredLayout, Verifier, mac_rows, sync_data

if TYPE_CHECKING:
    from sbw_can.bus.profile import MessageSpec

KEY_NAME = re.compile(r"[a-z0-9][a-z0-9_-]{0,31}")
FV_SIGNAL, MAC_SIGNAL = "Freshness", "Authenticator"
SYNC_FV_SIGNAL = "FreshnessValue"
# The checksum's byte of each protection: outside the MAC, sealed after it
CHECKSUM_BYTE = {"e2e-p01": 0, "e2e-p02": 0, "toyota": -1}


@dataclass(frozen=True)
class SecuredInput:
    message: str
    frame_id: int
    sync: str
    sync_id: int
    layout: SecuredLayout
    protection: Any  # sbw_can.bus.protection.Protection


@dataclass(frozen=True)
class InputAuth:
    """A profile's [auth]: the key's name and the secured input messages."""

    key: str
    inputs: tuple[SecuredInput, ...]

    @property
    def messages(self) -> tuple[str, ...]:
        return tuple(s.message for s in self.inputs)

    def summary(self) -> dict[str, Any]:
        return {"key": self.key, "messages": {s.message: s.sync for s in self.inputs}}


def _bytes_of(sig: Any) -> set[int]:
    from sbw_can.bus.wire import bit_positions

    return {p // 8 for p in bit_positions(sig.start, sig.length, sig.byte_order)}


def _whole_bytes(sig: Any, n: int) -> list[int] | None:
    """The n consecutive bytes a signal fills exactly, else None."""
    from sbw_can.bus.wire import bit_positions

    pos = sorted(bit_positions(sig.start, sig.length, sig.byte_order))
    first = pos[0] // 8 if pos else 0
    return list(range(first, first + n)) if pos == list(range(8 * first, 8 * (first + n))) else None


def input_auth(
    db: Any, table: Any, messages: dict[str, MessageSpec], problems: list[str]
) -> InputAuth | None:
    """The profile's [auth] table checked against the DBC (None: no table); problems are
    appended to `problems`, as the profile's loader does."""
    if table is None:
        return None
    where = "[auth]"
    if not isinstance(table, dict) or set(table) - {"key", "messages"}:
        problems.append(f"{where}: key = NAME and messages = {{ MESSAGE = SYNC_MESSAGE, ... }}")
        return None
    key, pairs = table.get("key"), table.get("messages")
    if not isinstance(key, str) or not KEY_NAME.fullmatch(key):
        problems.append(f"{where} key = {key!r}: the key's name (a-z, 0-9, _ and -), read from NAME.key")
    elif key in LINKS:  # one key per link: the vehicle's ECUs never hold ours
        problems.append(f"{where} key = {key!r}: that is a status link's key; name the vehicle's own")
    if not isinstance(pairs, dict) or not pairs or not all(isinstance(v, str) for v in pairs.values()):
        problems.append(f"{where} messages: a table of secured message = its sync message")
        return None
    before = len(problems)
    inputs = [s for name, sync in pairs.items() if (s := _secured(db, name, sync, messages, problems))]
    if len(problems) > before or not isinstance(key, str):
        return None
    return InputAuth(key, tuple(inputs))


def _secured(db: Any, name: str, sync: str, messages: dict[str, MessageSpec], problems: list[str]):
    where = f"[auth] messages.{name}"
    spec = messages.get(name)
    if spec is None:
        problems.append(f"{where}: not a message the profile reads a quantity from")
        return None
    msg = db.get_message_by_name(name)
    sigs = {s.name: s for s in msg.signals}
    fv, mac = sigs.get(FV_SIGNAL), sigs.get(MAC_SIGNAL)
    if fv is None or mac is None:
        problems.append(f"{where}: the DBC's {name} needs the signals {FV_SIGNAL} and {MAC_SIGNAL}")
        return None
    fv_bytes, mac_bytes = _whole_bytes(fv, 1), _whole_bytes(mac, TAG_BYTES)
    if fv_bytes is None or mac_bytes is None:
        problems.append(f"{where}: {FV_SIGNAL} must fill one byte and {MAC_SIGNAL} {TAG_BYTES} whole bytes")
        return None
    prot = spec.protection
    check = CHECKSUM_BYTE.get(prot.name)
    outside = {*fv_bytes, *mac_bytes, *(() if check is None else (check % msg.length,))}
    body = [b for b in range(msg.length) if b not in outside]
    problem = None
    if not body or body != list(range(body[0], body[-1] + 1)):
        problem = f"its authentic bytes {body} are not one run of bytes"
    elif 2 + len(body) + 5 > 16:
        problem = f"{len(body)} authentic bytes: the MAC's input (ID, bytes, FV) must fit 16 bytes"
    else:
        for s in msg.signals:
            if s.name not in (FV_SIGNAL, MAC_SIGNAL, prot.checksum) and not _bytes_of(s) <= set(body):
                problem = f"{s.name} lies outside the authenticated bytes {body[0]}..{body[-1]}"
    if problem is not None:
        problems.append(f"{where}: {problem}")
        return None
    try:
        smsg = db.get_message_by_name(sync)
    except KeyError:
        problems.append(f"{where}: its sync message {sync!r} is not in the DBC")
        return None
    ssig = {s.name: s for s in smsg.signals}
    if (
        smsg.length != 8
        or SYNC_FV_SIGNAL not in ssig
        or MAC_SIGNAL not in ssig
        or _whole_bytes(ssig[SYNC_FV_SIGNAL], 5) != [0, 1, 2, 3, 4]
        or _whole_bytes(ssig[MAC_SIGNAL], TAG_BYTES) != [5, 6, 7]
    ):
        problems.append(f"{where}: the sync message {sync} needs 8 bytes, {SYNC_FV_SIGNAL} in 0..4, "
                        f"{MAC_SIGNAL} in 5..7")  # fmt: skip
        return None
    mac_at = slice(mac_bytes[0], mac_bytes[-1] + 1)
    lay = SecuredLayout(msg.length, slice(body[0], body[-1] + 1), fv_bytes[0], mac_at)
    return SecuredInput(name, msg.frame_id, sync, smsg.frame_id, lay, prot)


NOT_CHECKED = F_EXTENDED | F_REMOTE | F_ERROR | F_FD  # never one of our 11-bit data frames


class InputGuard:
    """The monitor's verifier of secured inputs: flags the frames that fail (F_UNAUTH) in a
    block before the compiled receiver takes it. Receiver floors in `state`/input-<message>.rx."""

    def __init__(self, auth: InputAuth, key: Key, state: Path | None) -> None:
        self.auth = auth
        self.verifiers = {s.message: self._verifier(s, key, state) for s in auth.inputs}
        self.sync_ids = tuple(s.sync_id for s in auth.inputs)
        self.frame_ids = tuple(s.frame_id for s in auth.inputs)
        self._ids = np.array(self.frame_ids + self.sync_ids, dtype=np.int64)
        self.flagged = 0

    @staticmethod
    def _verifier(s: SecuredInput, key: Key, state: Path | None) -> Verifier:
        floor = RxFreshness(state / f"input-{s.message}.rx" if state else None)
        e2e = s.protection.name.startswith("e2e")
        return Verifier(key, s.frame_id, s.sync_id, floor, s.layout, s.protection.check, e2e)

    def screen(self, fr: Frames, n: int) -> int:
        """Verify the secured frames among rows 0..n-1 of a block; returns how many failed."""
        ids = fr.ids[:n]
        if n == 1:  # live: a frame at a time, no array to build
            if int(ids[0]) not in self.sync_ids and int(ids[0]) not in self.frame_ids:
                return 0
        elif not np.isin(ids, self._ids).any():
            return 0
        ids = np.where(fr.flags[:n] & NOT_CHECKED, -1, ids)
        bad = 0
        for v in self.verifiers.values():
            rows = v.check_block(ids, fr.data[:n], fr.dlen[:n])
            fr.flags[rows] |= F_UNAUTH
            bad += len(rows)
        self.flagged += bad
        return bad

    def counts(self) -> dict[str, dict[str, int]]:
        """Verdicts per secured message (OK, SYNCED, UNSYNCED, AUTH_FAILED, REPLAYED)."""
        return {m: {k.value: c for k, c in v.counts.items()} for m, v in self.verifiers.items()}


class InputSealer:
    """The emulated ECUs' side: frame k of a secured message (numbered from the run's
    start) carries FV base + 2k + 2; a sync frame with FV base + 2k + 1 goes first at the
    time of the first frame of each second of bus time. The values follow from the frame
    numbers, so a run sealed in pieces is the run sealed whole."""

    def __init__(self, auth: InputAuth, key: Key, freshness: TxFreshness | None = None) -> None:
        self.inputs = {s.message: s for s in auth.inputs}
        self.cmac = Cmac(key)
        self.freshness = freshness
        self.base = freshness.take(1) if freshness is not None else 0

    def seal(self, name: str, t: np.ndarray, ks: np.ndarray, data: np.ndarray, cycle_s: float):
        """Frames `data` (n, length) of message `name` at times t, numbers ks, sealed in
        place (checksum after the MAC); returns the sync frames to send with them as
        (t, data rows), or None when the message is not secured."""
        s = self.inputs.get(name)
        if s is None or not len(ks):
            return None
        fv = (self.base + 2 * ks + 2).astype(np.uint64)
        mac_rows(self.cmac, s.frame_id, s.layout, data, fv)
        s.protection.seal_rows(s.frame_id, data)
        if self.freshness is not None:  # persisted ahead of use, as the monitor's own sender
            self.freshness.take(max(0, int(fv[-1]) + 1 - self.freshness.next))
        second = np.floor(t / SYNC_CYCLE_S + 1e-9)
        due = np.flatnonzero((ks == 0) | (second != np.floor((t - cycle_s) / SYNC_CYCLE_S + 1e-9)))
        rows = np.zeros((len(due), 8), dtype=np.uint8)
        for r, k in enumerate(due):
            rows[r] = np.frombuffer(sync_data(self.cmac, s.sync_id, int(fv[k]) - 1), dtype=np.uint8)
        return t[due], np.full(len(due), s.sync_id, dtype=np.int64), rows

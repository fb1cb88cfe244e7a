"""Authenticated status frames: AUTOSAR SecOC's Profile 1 sizes on our own messages.

E2E (CRC and alive counter) catches corruption, not masquerade: any node can compute a
CRC. So DIAG_FaultStatus and SUP_State carry a freshness value and a MAC (dbc/sbw.dbc):

    byte 0      E2E Profile 1 CRC over bytes 1..7, computed last (as on every message)
    bytes 1..3  the authentic payload: counter, the status, flags
    byte 4      Freshness: the 8 low bits of the link's 40-bit freshness value (FV)
    bytes 5..7  Authenticator: AES-128 CMAC (RFC 4493), first 24 bits, over
                Data ID (the frame id, 2 bytes) | bytes 1..3 | FV (5 bytes, big-endian)

The CRC is outside the MAC because it is a function of the bytes it covers and the Data
ID: it adds nothing to authenticate, and keeping it over the whole frame as on every other
message keeps a bit error a WRONG_CRC, not an attack. The receiver verifies first and
gives the E2E check only authentic frames, so that a forged frame cannot move the E2E
counter state (a spoof with the next counter made the genuine frame REPEATED).

Freshness: each link has one 40-bit counter, every secured frame of the link takes the
next value (174 years at 200 Hz). The receiver keeps the full value: the 8 bits sent are
placed above the last accepted value (the next 256 values are the window); a frame whose
MAC holds for an older value with those bits is REPLAYED, one that holds for none is
AUTH_FAILED. The full value comes in a sync frame (`*_FreshnessSync`: FV in bytes 0..4,
little-endian, and the MAC over Data ID | FV), sent at the start and every second; a
receiver takes status frames only once synchronised, and a sync only when its FV is
newer than anything accepted before, across restarts (`sbw_can.bus.keys`).

A MAC of a message of at most one block is one AES encryption of the padded message XOR
the subkey (RFC 4493, 2.4), so a block of frames is one ECB call of `cryptography`: in
replay and live alike, no Python per frame. tests/test_secoc.py holds it to
`cryptography`'s own CMAC and to RFC 4493's vectors.
"""

from __future__ import annotations

import hmac
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from sbw_can.bus.keys import Key, RxFreshness, TxFreshness

if TYPE_CHECKING:
    from sbw_can.bus.wire import Layout

FV_BITS = 40
FV_TX_BITS = 8
MAC_TX_BITS = 24
BODY = slice(1, 4)  # the authentic bytes: after the CRC, before the freshness
FV_BYTE = 4
MAC_BYTES = slice(5, 8)
SYNC_FV = slice(0, 5)
FV_BYTES = FV_BITS // 8
SYNC_CYCLE_S = 1.0
WINDOW = 1 << FV_TX_BITS
REPLAY_EPOCHS = 4  # older windows tried on a failed MAC: to tell a replay from a forgery
FEW_ROWS = 8  # fewer frames of a link in a block are verified one by one (numpy's per-call cost)
# The links: secured message, its sync message (dbc/sbw.dbc)
LINK_MESSAGES = {
    "diag": ("DIAG_FaultStatus", "DIAG_FreshnessSync"),
    "sup": ("SUP_State", "SUP_FreshnessSync"),
}
SECURED_SIGNALS = ("Freshness", "Authenticator")  # filled by the sealer, not by the sender's values
_FV_SHIFTS = np.arange(8 * (FV_BITS // 8 - 1), -1, -8, dtype=np.uint64)  # big-endian bytes


def _double(block: bytes) -> bytes:
    """RFC 4493's subkey step: shift left one bit, XOR 0x87 into the last byte on a carry."""
    v = int.from_bytes(block, "big") << 1
    if v >> 128:
        v ^= (1 << 128) | 0x87
    return v.to_bytes(16, "big")


class Cmac:
    """AES-128 CMAC of many short messages at once (each at most one 16-byte block)."""

    def __init__(self, key: Key) -> None:
        from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes

        # ECB is CMAC's block primitive here, applied to one block per message; it never
        # encrypts data of more than one block.
        self._ecb = Cipher(algorithms.AES(key.secret), modes.ECB()).encryptor()
        k1 = _double(self._ecb.update(bytes(16)))
        self._k1 = np.frombuffer(k1, dtype=np.uint8)
        self._k2 = np.frombuffer(_double(k1), dtype=np.uint8)
        self._k1_int, self._k2_int = int.from_bytes(k1, "big"), int.from_bytes(_double(k1), "big")

    def tag(self, msg: bytes) -> bytes:
        """The MAC of one message of at most 16 bytes (a frame live: no array to build)."""
        if len(msg) == 16:
            block = int.from_bytes(msg, "big") ^ self._k1_int
        else:
            block = int.from_bytes(msg + b"\x80" + bytes(15 - len(msg)), "big") ^ self._k2_int
        return self._ecb.update(block.to_bytes(16, "big"))

    def tags(self, msgs: np.ndarray, length: int) -> np.ndarray:
        """(n, 16) MACs of the rows msgs[:, :length] of an (n, 16) uint8 array, 0 < length
        <= 16. Pads the rows in place (RFC 4493: 0x80 then zeros, with K2; a full block K1)."""
        if length == 16:
            blocks = msgs ^ self._k1
        else:
            msgs[:, length] = 0x80
            msgs[:, length + 1 :] = 0
            blocks = msgs ^ self._k2
        return np.frombuffer(self._ecb.update(blocks.tobytes()), dtype=np.uint8).reshape(-1, 16)


def _fv_bytes(fv: np.ndarray) -> np.ndarray:
    return ((fv[:, None] >> _FV_SHIFTS) & np.uint64(0xFF)).astype(np.uint8)


@dataclass(frozen=True, slots=True)
class SecuredLayout:
    """Where a secured frame of `length` bytes keeps the authentic bytes (`body`), the
    freshness value's low byte and the truncated MAC; its checksum, if any, is in none of
    them (sealed last, outside the MAC)."""

    length: int
    body: slice
    fv_byte: int
    mac: slice

    @property
    def msg_len(self) -> int:
        """Bytes of the MAC's input: Data ID (2) | body | FV (5); at most one AES block."""
        return 2 + self.body.stop - self.body.start + FV_BYTES


STATUS_LAYOUT = SecuredLayout(8, BODY, FV_BYTE, MAC_BYTES)  # DIAG_FaultStatus and SUP_State (dbc/sbw.dbc)


def mac_messages(data_id: int, bodies: np.ndarray, fv: np.ndarray) -> np.ndarray:
    """(n, 16) MAC inputs of secured frames: Data ID | body | FV (big-endian)."""
    width = bodies.shape[1]
    msgs = np.zeros((len(fv), 16), dtype=np.uint8)
    msgs[:, 0], msgs[:, 1] = (data_id >> 8) & 0xFF, data_id & 0xFF
    msgs[:, 2 : 2 + width] = bodies
    msgs[:, 2 + width : 2 + width + FV_BYTES] = _fv_bytes(fv)
    return msgs


def sync_messages(data_id: int, fv: np.ndarray) -> np.ndarray:
    """(n, 16) MAC inputs of sync frames: Data ID | FV (7 bytes used)."""
    msgs = np.zeros((len(fv), 16), dtype=np.uint8)
    msgs[:, 0], msgs[:, 1] = (data_id >> 8) & 0xFF, data_id & 0xFF
    msgs[:, 2:7] = _fv_bytes(fv)
    return msgs


SYNC_MSG_LEN = 7
TAG_BYTES = MAC_TX_BITS // 8


def mac_rows(cmac: Cmac, data_id: int, lay: SecuredLayout, rows: np.ndarray, fv: np.ndarray) -> None:
    """Freshness byte and MAC into rows (n, length) uint8 at the values `fv` (n,) uint64,
    in place; the checksum is the caller's to seal after."""
    rows[:, lay.fv_byte] = (fv & np.uint64(0xFF)).astype(np.uint8)
    rows[:, lay.mac] = cmac.tags(mac_messages(data_id, rows[:, lay.body], fv), lay.msg_len)[:, :TAG_BYTES]


def sync_data(cmac: Cmac, sync_id: int, fv: int) -> bytes:
    """A sync frame's 8 bytes: FV little-endian in bytes 0..4 (the DBC's Intel signal),
    the MAC over sync ID | FV in bytes 5..7."""
    data = np.zeros(8, dtype=np.uint8)
    one = np.array([fv], dtype=np.uint64)
    data[SYNC_FV] = _fv_bytes(one)[0, ::-1]
    data[MAC_BYTES] = cmac.tags(sync_messages(sync_id, one), SYNC_MSG_LEN)[0, :TAG_BYTES]
    return data.tobytes()


class Sealer:
    """The sender's side of a link: freshness and MAC into its frames."""

    def __init__(self, key: Key, status_id: int, sync_id: int, freshness: TxFreshness) -> None:
        from e2e.p01 import e2e_p01_protect  # one frame: the C implementation, no array to build

        from sbw_can.bus.wire import seal_p01_rows  # a block: the compiled CRC, as the engine's

        self.cmac, self.status_id, self.sync_id, self.freshness = Cmac(key), status_id, sync_id, freshness
        self._seal_crc, self._protect = seal_p01_rows, e2e_p01_protect
        self._data_id = status_id.to_bytes(2, "big")
        self.sealed = 0

    def seal(self, rows: np.ndarray) -> None:
        """Rows (n, 8) uint8 of the secured message, encoded with counter and payload, in
        place: byte 4 the FV's low bits, bytes 5..7 the MAC, byte 0 the E2E CRC again."""
        n = len(rows)
        if not n:
            return
        fv = np.uint64(self.freshness.take(n)) + np.arange(n, dtype=np.uint64)
        mac_rows(self.cmac, self.status_id, STATUS_LAYOUT, rows, fv)
        self._seal_crc(rows, self.status_id)
        self.sealed += n

    def seal_bytes(self, data: bytes) -> bytes:
        """One frame sealed, as `seal` does a block (live: a frame at a time)."""
        fv = self.freshness.take(1)
        mac = self.cmac.tag(self._data_id + data[BODY] + fv.to_bytes(FV_BYTES, "big"))
        out = bytearray(data[:FV_BYTE])
        out += bytes((fv & 0xFF,)) + mac[:TAG_BYTES]
        self._protect(out, self.status_id, increment_counter=False)  # the CRC over it all, as `seal`'s
        self.sealed += 1
        return bytes(out)

    def sync_frame(self) -> tuple[int, bytes]:
        """(arbitration id, data) of a sync frame; it takes the link's next FV."""
        return self.sync_id, sync_data(self.cmac, self.sync_id, self.freshness.take(1))


class Verdict(Enum):
    OK = "OK"  # authentic and fresh: goes on to the E2E check
    SYNCED = "SYNCED"  # an authentic sync frame newer than all before
    UNSYNCED = "UNSYNCED"  # a status frame before the first sync: not judged, not taken
    AUTH_FAILED = "AUTH_FAILED"  # the MAC holds for no freshness value near the window
    REPLAYED = "REPLAYED"  # the MAC holds for an older value: a recorded frame sent again


FAILED = (Verdict.AUTH_FAILED, Verdict.REPLAYED)


@dataclass(frozen=True, slots=True)
class Verified:
    verdict: Verdict
    fv: int  # the full freshness value it was checked at (-1: none)
    cause: str = ""


class Verifier:
    """The receiver's side of a link: verifies its secured and sync frames. `lay`: where
    the secured frames keep their parts; `checksum_ok(frame_id, data)`: the frame's own
    checksum, for the evidence a failed frame gives (default: our E2E Profile 1 CRC);
    `e2e_counter`: the frames carry Profile 1's counter in byte 1's low nibble."""

    def __init__(
        self,
        key: Key,
        status_id: int,
        sync_id: int,
        state: RxFreshness,
        lay: SecuredLayout = STATUS_LAYOUT,
        checksum_ok: Callable[[int, bytes], bool] | None = None,
        e2e_counter: bool = True,
    ) -> None:
        self.cmac, self.status_id, self.sync_id, self.state = Cmac(key), status_id, sync_id, state
        self.lay, self.e2e_counter = lay, e2e_counter
        self.last: int | None = None  # last accepted FV; None until the first sync
        self.last_counter = -1  # E2E counter of the last authentic status frame
        self.counts: Counter[Verdict] = Counter()
        self._checksum_ok = checksum_ok or _p01_ok
        self._data_id, self._sync_id = status_id.to_bytes(2, "big"), sync_id.to_bytes(2, "big")

    def check(self, frame_id: int, data: bytes) -> Verified:
        """Verify a frame of the link (its status or its sync message)."""
        got = self._check(frame_id, data)
        self.counts[got.verdict] += 1
        return got

    def _tag(self, head: bytes, fv: int) -> bytes:
        return self.cmac.tag(head + fv.to_bytes(FV_BYTES, "big"))[:TAG_BYTES]

    def _check(self, frame_id: int, data: bytes) -> Verified:
        lay = self.lay
        if frame_id == self.sync_id:
            if len(data) != 8:
                return Verified(Verdict.AUTH_FAILED, -1, f"sync frame of {len(data)} bytes, not 8")
            return self._sync(data)
        if len(data) != lay.length:
            return Verified(Verdict.AUTH_FAILED, -1, f"{len(data)} bytes, not {lay.length}")
        if self.last is None:
            return Verified(Verdict.UNSYNCED, -1, "no sync frame yet")
        # The FV whose low bits these are, above the last accepted one; then older windows
        base = (self.last & ~(WINDOW - 1)) | data[lay.fv_byte]
        fv0 = base if base > self.last else base + WINDOW
        head, sent = self._data_id + data[lay.body], data[lay.mac]
        if hmac.compare_digest(self._tag(head, fv0), sent):
            self.last, self.last_counter = fv0, data[1] & 0x0F
            return Verified(Verdict.OK, fv0)
        for k in range(1, REPLAY_EPOCHS + 1):
            fv = fv0 - k * WINDOW
            if fv >= 0 and hmac.compare_digest(self._tag(head, fv), sent):
                return Verified(Verdict.REPLAYED, fv, f"a recorded frame (freshness {fv})")
        return Verified(Verdict.AUTH_FAILED, fv0, self._evidence(frame_id, data))

    def check_block(self, ids: np.ndarray, data: np.ndarray, dlen: np.ndarray) -> np.ndarray:
        """Verify the link's frames among a block of frames (replay's audit, the monitor's
        secured inputs), counting the verdicts; returns the rows of the block's secured
        frames that are not authentic and fresh (OK). A run of genuine frames in sequence
        is one AES call; any other frame (a sync, the first failure of a run) goes through
        `check`. The tags of a run are compared with ==, not in constant time: a forger
        learns nothing from the time of a block he did not send alone."""
        lay, span = self.lay, self.lay.length
        rows = np.flatnonzero((ids == self.status_id) | (ids == self.sync_id))
        syncs = ids[rows] == self.sync_id
        failed: list[int] = []
        few = len(rows) < FEW_ROWS  # a live batch: a frame or two, cheaper one by one
        k = 0
        while k < len(rows):
            r = rows[k]
            if few or self.last is None or syncs[k] or dlen[r] != span:
                got = self.check(int(ids[r]), data[r, : max(dlen[r], 0)].tobytes())
                if not syncs[k] and got.verdict is not Verdict.OK:
                    failed.append(int(r))
                k += 1
                continue
            nxt = np.flatnonzero(syncs[k:] | (dlen[rows[k:]] != span))
            seg = data[rows[k : k + (nxt[0] if len(nxt) else len(rows) - k)], :span]
            lsb = seg[:, lay.fv_byte].astype(np.int64)
            prev = np.concatenate(([self.last & (WINDOW - 1)], lsb[:-1]))
            fv = (self.last + np.cumsum((lsb - prev - 1) % WINDOW + 1)).astype(np.uint64)
            tags = self.cmac.tags(mac_messages(self.status_id, seg[:, lay.body], fv), lay.msg_len)
            ok = (tags[:, :TAG_BYTES] == seg[:, lay.mac]).all(axis=1)
            good = len(ok) if ok.all() else int(np.argmin(ok))
            if good:
                self.last, self.last_counter = int(fv[good - 1]), int(seg[good - 1, 1] & 0x0F)
                self.counts[Verdict.OK] += good
                k += good
            if good < len(ok):  # the first that fails: judged on its own, the run goes on after it
                r = rows[k]
                if self.check(int(ids[r]), data[r, :span].tobytes()).verdict is not Verdict.OK:
                    failed.append(int(r))
                k += 1
        return np.array(failed, dtype=np.int64)

    def _sync(self, data: bytes) -> Verified:
        fv = int.from_bytes(data[SYNC_FV], "little")
        if not hmac.compare_digest(self._tag(self._sync_id, fv), data[MAC_BYTES]):
            return Verified(Verdict.AUTH_FAILED, fv, "sync frame's MAC: a wrong key, or forged")
        floor = self.last if self.last is not None else self.state.floor
        if fv <= floor:
            return Verified(Verdict.REPLAYED, fv, f"sync freshness {fv} not newer than {floor}")
        self.last = fv
        self.state.save(fv)
        return Verified(Verdict.SYNCED, fv)

    def _evidence(self, frame_id: int, data: bytes) -> str:
        """What a failed frame says of its sender: a valid checksum means it was computed,
        not corrupted on the wire; its E2E counter against the genuine stream's."""
        if not self._checksum_ok(frame_id, data):
            return "MAC and checksum wrong: corrupted on the bus, or a careless sender"
        if not self.e2e_counter:
            return "second sender or wrong key: valid checksum, MAC wrong"
        counter = data[1] & 0x0F
        if counter == self.last_counter:
            return f"second sender: valid CRC, repeated counter {counter} with another payload"
        if self.last_counter >= 0 and counter != (self.last_counter + 1) % 15:
            return f"second sender: valid CRC, counter {counter} out of sequence (last {self.last_counter})"
        return "second sender or wrong key: valid CRC and counter, MAC wrong"


def _p01_ok(frame_id: int, data: bytes) -> bool:
    from sbw_can.bus.wire import crc_p01

    row = np.frombuffer(data, dtype=np.uint8)
    return bool(crc_p01(row, frame_id) == row[0])


def _ids(layout: Layout, link: str) -> tuple[int, int]:
    status, sync = LINK_MESSAGES[link]
    return layout.frame_id(status), layout.frame_id(sync)


def sealer_for(layout: Layout, link: str, key: Key, state: Path | None) -> Sealer:
    """The sending end of `link` on this layout's IDs, its freshness in `state`/<link>.tx."""
    return Sealer(key, *_ids(layout, link), TxFreshness(state / f"{link}.tx" if state else None))


def verifier_for(layout: Layout, link: str, key: Key, state: Path | None) -> Verifier:
    """The receiving end of `link`, its floor in `state`/<link>.rx."""
    return Verifier(key, *_ids(layout, link), RxFreshness(state / f"{link}.rx" if state else None))

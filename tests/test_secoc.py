"""SecOC-style authentication (sbw_can.bus.secoc, sbw_can.bus.keys): the batch CMAC held to
RFC 4493 and to `cryptography`'s CMAC, the frame layout to cantools and autosar-e2e, and
the receiver's verdicts on genuine, forged, corrupted and replayed frames."""

from __future__ import annotations

import os
import stat
import threading
import time
from collections import Counter

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check

from sbw_can.bus import keys, secoc
from sbw_can.bus.codec import Transmitter
from sbw_can.bus.contract import load_contract

RFC_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")


def _key(secret: bytes = RFC_KEY, link: str = "diag") -> keys.Key:
    return keys.Key(link, secret, "test")


def _reference(secret: bytes, msg: bytes) -> bytes:
    c = cmac.CMAC(algorithms.AES(secret))
    c.update(msg)
    return c.finalize()


def test_rfc4493_subkeys_and_one_block_vector() -> None:
    """RFC 4493 section 4: K1, K2 of its key, and example 2 (one full block)."""
    mac = secoc.Cmac(_key())
    assert mac._k1.tobytes().hex() == "fbeed618357133667c85e08f7236a8de"
    assert mac._k2.tobytes().hex() == "f7ddac306ae266ccf90bc11ee46d513b"
    block = (
        np.frombuffer(bytes.fromhex("6bc1bee22e409f96e93d7e117393172a"), dtype=np.uint8).reshape(1, 16).copy()
    )
    assert mac.tags(block, 16)[0].tobytes().hex() == "070a16b46b4d4144f79bdd9dd04a287c"


@pytest.mark.parametrize("length", [1, 7, 10, 15, 16])
def test_batch_cmac_equals_cryptography_cmac(length: int) -> None:
    rng = np.random.default_rng(length)
    for _ in range(20):
        secret = rng.bytes(16)
        msgs = rng.integers(0, 256, (64, 16), dtype=np.uint8)
        want = [_reference(secret, msgs[k, :length].tobytes()) for k in range(64)]
        got = secoc.Cmac(_key(secret)).tags(msgs.copy(), length)
        assert [g.tobytes() for g in got] == want


def _link(tmp_path, name: str = "diag"):
    contract = load_contract()
    status, sync = (contract.message(n).frame_id for n in secoc.LINK_MESSAGES[name])
    tx_state = keys.TxFreshness(tmp_path / f"{name}.tx")
    rx_state = keys.RxFreshness(tmp_path / f"{name}.rx")
    k = _key(os.urandom(16))
    return contract, secoc.Sealer(k, status, sync, tx_state), secoc.Verifier(k, status, sync, rx_state), k


def _status(tx: Transmitter, diagnosis: int) -> bytes:
    return tx.encode("DIAG_FaultStatus", {"Diagnosis": diagnosis, "MonitorState": 1, "SlowFault": 0})[1]


def test_sealed_frame_decodes_with_cantools_and_passes_e2e(tmp_path) -> None:
    contract, sealer, _verifier, k = _link(tmp_path)
    tx = Transmitter(contract.layout)
    data = sealer.seal_bytes(_status(tx, 2))
    msg = contract.message("DIAG_FaultStatus")
    sig = msg.decode(data, decode_choices=False)
    fv = sealer.freshness.next - 1
    assert sig["Diagnosis"] == 2 and sig["Freshness"] == fv & 0xFF
    mac_input = msg.frame_id.to_bytes(2, "big") + data[1:4] + fv.to_bytes(5, "big")
    assert sig["Authenticator"] == int.from_bytes(_reference(k.secret, mac_input)[:3], "big")
    assert e2e_p01_check(bytearray(data), msg.frame_id, data_id_mode=E2E_P01_DATAID_BOTH)
    sync_id, sync = sealer.sync_frame()
    s = contract.message("DIAG_FreshnessSync").decode(sync)
    mac_input = sync_id.to_bytes(2, "big") + int(s["FreshnessValue"]).to_bytes(5, "big")
    assert s["Authenticator"] == int.from_bytes(_reference(k.secret, mac_input)[:3], "big")


def test_verdicts_genuine_forged_corrupted_replayed(tmp_path) -> None:
    contract, sealer, verifier, _ = _link(tmp_path)
    tx = Transmitter(contract.layout)
    status_id = sealer.status_id
    early = sealer.seal_bytes(_status(tx, 0))
    assert verifier.check(status_id, early).verdict is secoc.Verdict.UNSYNCED
    assert verifier.check(*sealer.sync_frame()).verdict is secoc.Verdict.SYNCED
    frames = [sealer.seal_bytes(_status(tx, 0)) for _ in range(600)]  # more than two windows
    assert all(verifier.check(status_id, f).verdict is secoc.Verdict.OK for f in frames)
    # A frame sent again, of any age within the epochs tried, is a replay; the receiver
    # is not moved by it and takes the next genuine frame.
    for old in (frames[-1], frames[-200], frames[-300]):
        assert verifier.check(status_id, old).verdict is secoc.Verdict.REPLAYED
    # Every single-bit change of the authenticated bytes fails, CRC recomputed or not.
    genuine = sealer.seal_bytes(_status(tx, 0))
    for bit in range(8, 64):
        forged = bytearray(genuine)
        forged[bit // 8] ^= 1 << (bit % 8)
        assert verifier.check(status_id, bytes(forged)).verdict is secoc.Verdict.AUTH_FAILED
    assert verifier.check(status_id, genuine).verdict is secoc.Verdict.OK
    # A forger with a valid CRC and the next counter but no key: evidence of a second sender
    rogue = bytearray(_status(Transmitter(contract.layout), 2))
    got = verifier.check(status_id, bytes(rogue))
    assert got.verdict is secoc.Verdict.AUTH_FAILED and "second sender" in got.cause
    assert verifier.check(status_id, genuine[:7]).verdict is secoc.Verdict.AUTH_FAILED


def test_restarts_open_no_replay_window(tmp_path) -> None:
    """The sender's write-ahead reservation and the receiver's saved floor: after either
    restarts, old syncs and old frames are refused, new ones taken."""
    contract, sealer, verifier, k = _link(tmp_path)
    tx = Transmitter(contract.layout)
    old_sync = sealer.sync_frame()
    assert verifier.check(*old_sync).verdict is secoc.Verdict.SYNCED
    old = sealer.seal_bytes(_status(tx, 2))
    assert verifier.check(sealer.status_id, old).verdict is secoc.Verdict.OK
    # the sender restarts: it goes on above its reservation, never below a value used
    used = sealer.freshness.next
    sealer2 = secoc.Sealer(k, sealer.status_id, sealer.sync_id, keys.TxFreshness(tmp_path / "diag.tx"))
    assert sealer2.freshness.next >= used
    # the receiver restarts too: the old sync is refused, the new one taken
    verifier2 = secoc.Verifier(k, sealer.status_id, sealer.sync_id, keys.RxFreshness(tmp_path / "diag.rx"))
    assert verifier2.check(*old_sync).verdict is secoc.Verdict.REPLAYED
    assert verifier2.check(sealer.status_id, old).verdict is secoc.Verdict.UNSYNCED
    assert verifier2.check(*sealer2.sync_frame()).verdict is secoc.Verdict.SYNCED
    assert verifier2.check(sealer.status_id, old).verdict is not secoc.Verdict.OK
    assert verifier2.check(sealer.status_id, sealer2.seal_bytes(_status(tx, 0))).verdict is secoc.Verdict.OK


def test_another_key_never_verifies(tmp_path) -> None:
    _contract, sealer, _, _ = _link(tmp_path)
    wrong = secoc.Verifier(_key(os.urandom(16)), sealer.status_id, sealer.sync_id, keys.RxFreshness(None))
    got = wrong.check(*sealer.sync_frame())
    assert got.verdict is secoc.Verdict.AUTH_FAILED and "wrong key" in got.cause


def test_key_files(tmp_path) -> None:
    path = tmp_path / "diag.key"
    keys.write_key(path)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    k = keys.load_key(tmp_path, "diag")
    assert len(k.secret) == 16 and k.secret.hex() not in repr(k) + str(k)
    with pytest.raises(FileExistsError):
        keys.write_key(path)
    path.chmod(0o640)
    with pytest.raises(keys.KeyFileError, match="chmod 600"):
        keys.load_key(tmp_path, "diag")
    raw = tmp_path / "sup.key"
    raw.write_bytes(bytes(range(16)))
    raw.chmod(0o400)
    assert keys.load_key(tmp_path, "sup").secret == bytes(range(16))
    raw.chmod(0o600)
    raw.write_text("not a key\n")
    with pytest.raises(keys.KeyFileError, match="neither") as err:
        keys.load_key(tmp_path, "sup")
    assert "not a key" not in str(err.value)  # the content is never echoed
    with pytest.raises(keys.KeyFileError, match="cannot open"):
        keys.load_key(tmp_path / "nowhere", "diag")
    (tmp_path / "link.key").symlink_to(path)
    with pytest.raises(keys.KeyFileError):
        keys.load_key(tmp_path, "link")


def test_damaged_freshness_state_is_an_error(tmp_path) -> None:
    state = tmp_path / "diag.tx"
    state.write_text("12x\n")
    with pytest.raises(ValueError, match="damaged"):
        keys.TxFreshness(state)
    state.write_text("70000\n")
    fv = keys.TxFreshness(state, reserve=100)
    assert fv.take(1) == 70000 and int(state.read_text()) == 70100
    assert fv.take(150) == 70001 and int(state.read_text()) == 70251


def test_block_audit_equals_frame_by_frame(tmp_path) -> None:
    """Replay's audit (one AES call per run of genuine frames) gives every verdict that
    frame-by-frame verification gives, on a recording with syncs, forged, replayed and
    short frames among 2000 genuine ones."""
    contract, sealer, _, k = _link(tmp_path)
    tx = Transmitter(contract.layout)
    rng = np.random.default_rng(7)
    frames: list[tuple[int, bytes]] = [(0x0C0, bytes(8))]  # an input frame, not the link's
    frames.append((sealer.status_id, sealer.seal_bytes(_status(tx, 0))))  # before any sync
    genuine = []
    for n in range(2000):
        if n % 200 == 0:
            frames.append(sealer.sync_frame())
        f = sealer.seal_bytes(_status(tx, int(rng.integers(0, 3))))
        genuine.append(f)
        frames.append((sealer.status_id, f))
        if n % 97 == 5:
            frames.append((sealer.status_id, bytes(rng.integers(0, 256, 8, dtype=np.uint8))))
        if n % 131 == 7:
            frames.append((sealer.status_id, genuine[max(0, n - 40)]))
        if n == 1500:
            frames.append((sealer.status_id, f[:6]))
    one = secoc.Verifier(k, sealer.status_id, sealer.sync_id, keys.RxFreshness(None))
    for frame_id, data in frames:
        if frame_id in (sealer.status_id, sealer.sync_id):
            one.check(frame_id, data)
    block = secoc.Verifier(k, sealer.status_id, sealer.sync_id, keys.RxFreshness(None))
    ids = np.array([i for i, _ in frames], dtype=np.int64)
    dlen = np.array([len(d) for _, d in frames], dtype=np.int64)
    data = np.zeros((len(frames), 8), dtype=np.uint8)
    for r, (_, d) in enumerate(frames):
        data[r, : len(d)] = np.frombuffer(d, dtype=np.uint8)
    for start in range(0, len(frames), 333):  # blocks that cut runs anywhere
        block.check_block(ids[start : start + 333], data[start : start + 333], dlen[start : start + 333])
    assert block.counts == one.counts
    assert one.counts[secoc.Verdict.OK] == 2000 and one.counts[secoc.Verdict.SYNCED] == 10
    assert one.counts[secoc.Verdict.REPLAYED] == 16 and one.counts[secoc.Verdict.UNSYNCED] == 1


def test_a_frame_sealed_alone_equals_one_sealed_in_a_block(tmp_path) -> None:
    """seal_bytes (live, pure bytes) and seal (a block, arrays) give the same frames for
    the same freshness values."""
    contract, sealer, _, k = _link(tmp_path)
    tx = Transmitter(contract.layout)
    frames = [_status(tx, n % 5) for n in range(300)]
    one = [sealer.seal_bytes(f) for f in frames]
    again = secoc.Sealer(k, sealer.status_id, sealer.sync_id, keys.TxFreshness(None))
    rows = np.array([np.frombuffer(f, dtype=np.uint8) for f in frames])
    again.seal(rows)
    assert [r.tobytes() for r in rows] == one


class _Unplugged(VirtualBus):
    """python-can's virtual bus whose sends fail, as SocketCAN's with its interface down."""

    down = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.down:
            raise can.CanOperationError("Network is down", error_code=100)
        super().send(msg, timeout)


def test_after_the_interface_comes_back_every_status_frame_verifies(cal, layout) -> None:
    """The monitor's sends fail for 2 s (400 status frames' freshness taken, past the 8-bit
    window of 256): a sync goes out before the next block is sealed, so the receiver takes
    every frame after the outage. (A frame may be refused if the interface comes back in
    the microseconds between a failed sync and the block's sends: at most two here; before
    the rule, up to 1 s of frames, until the periodic sync.)"""
    from sbw_can.diag.daemon import run_monitor
    from sbw_can.diag.engine import MonitorEngine

    channel = f"unplug-{os.getpid()}"
    mon = _Unplugged(channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    key = _key(os.urandom(16))
    engine = MonitorEngine(cal, layout)
    stop = threading.Event()
    sealer = secoc.sealer_for(layout, "diag", key, None)
    th = threading.Thread(target=run_monitor, args=(mon, engine, stop), kwargs={"sealer": sealer})
    th.start()
    verifier = secoc.verifier_for(layout, "diag", key, None)
    ids = (verifier.status_id, verifier.sync_id)
    verdicts: list[list[secoc.Verdict]] = [[], []]  # before the outage, after it
    for phase, seconds in ((0, 1.0), (None, 2.0), (1, 1.5)):
        mon.down = phase is None
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            m = rx.recv(0.05)
            if m is not None and m.arbitration_id in ids and phase is not None:
                verdicts[phase].append(verifier.check(m.arbitration_id, bytes(m.data)).verdict)
    stop.set()
    th.join()
    for b in (mon, rx):
        b.shutdown()
    after = Counter(verdicts[1])
    assert Counter(verdicts[0])[secoc.Verdict.OK] > 100  # idle INIT frames at 200 Hz, sealed
    assert after[secoc.Verdict.OK] > 150 and after[secoc.Verdict.SYNCED] >= 1
    first_sync = verdicts[1].index(secoc.Verdict.SYNCED)
    assert first_sync <= 2 and set(verdicts[1][:first_sync]) <= {secoc.Verdict.AUTH_FAILED}
    assert set(verdicts[1][first_sync:]) == {secoc.Verdict.OK, secoc.Verdict.SYNCED}, after

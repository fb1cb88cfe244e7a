"""The compiled codec against the references: cantools for the signals, autosar-e2e for Profile 1."""

from pathlib import Path

import cantools
import numpy as np
import pytest
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check, e2e_p01_protect

from sbw_can.bus import wire
from sbw_can.bus.codec import E2EStatus, Receiver, Transmitter
from sbw_can.bus.contract import Contract

# Intel and Motorola signals, signed and unsigned, offsets, odd lengths, a byte-crossing
# Motorola signal, and a signal in the high nibble of the counter's byte.
OTHER_LAYOUTS = """VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 291 MIXED: 8 A
 SG_ CRC : 0|8@1+ (1,0) [0|255] "" B
 SG_ Counter : 8|4@1+ (1,0) [0|14] "" B
 SG_ Nibble : 12|4@1+ (1,0) [0|15] "" B
 SG_ MotoSigned : 23|12@0- (0.25,-3) [-515|508.75] "" B
 SG_ MotoCross : 27|10@0+ (0.1,5) [5|107.3] "" B
 SG_ IntelOdd : 45|13@1- (0.02,0) [-81.92|81.9] "" B
 SG_ Flag : 58|1@1+ (1,0) [0|1] "" B
"""


@pytest.fixture(scope="module")
def mixed(tmp_path_factory):
    path = tmp_path_factory.mktemp("dbc") / "mixed.dbc"
    path.write_text(OTHER_LAYOUTS)
    return Contract(cantools.database.load_file(str(path)), Path(path))


def random_values(msg, rng, n):
    """Physical values on the signal's grid, off it, on exact half-LSB ties and at the limits."""
    out = []
    sigs = [s for s in msg.signals if s.name not in ("CRC", "Counter")]
    for k in range(n):
        row = {}
        for s in sigs:
            lo, hi = s.minimum, s.maximum
            kind = k % 4
            if kind == 0:
                v = rng.uniform(lo, hi)
            elif kind == 1:
                v = s.offset + s.scale * int(
                    rng.integers(round((lo - s.offset) / s.scale), round((hi - s.offset) / s.scale))
                )
            elif kind == 2:
                v = s.offset + s.scale * (int(rng.integers(-50, 50)) + 0.5)
                v = min(max(v, lo), hi)
            else:
                v = lo if rng.random() < 0.5 else hi
            row[s.name] = v
        out.append(row)
    return out


@pytest.mark.parametrize("which", ["bundled", "mixed"])
def test_encode_equals_cantools_and_e2e(contract, mixed, which):
    c = contract if which == "bundled" else mixed
    rng = np.random.default_rng(7)
    for msg in c.db.messages:
        tx = Transmitter(c.layout)
        if not {"CRC", "Counter"} <= {s.name for s in msg.signals}:  # a sync frame: the Sealer's
            with pytest.raises(ValueError, match="no E2E header"):
                tx.encode(msg.name, {})
            continue
        for n, values in enumerate(random_values(msg, rng, 400)):
            arb, data = tx.encode(msg.name, values)
            ref = bytearray(msg.encode({**values, "CRC": 0, "Counter": n % 15}, scaling=True, strict=False))
            e2e_p01_protect(ref, msg.frame_id, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
            assert (arb, data) == (msg.frame_id, bytes(ref)), (msg.name, values)


@pytest.mark.parametrize("which", ["bundled", "mixed"])
def test_decode_equals_cantools_on_random_payloads(contract, mixed, which):
    c = contract if which == "bundled" else mixed
    lay = c.layout
    rng = np.random.default_rng(11)
    for msg in c.db.messages:
        m = lay.index(msg.name)
        _, _, first, count = (int(v) for v in lay.msg_i[m, : wire.M_PROT])
        out = np.zeros(count)
        for payload in rng.integers(0, 256, size=(500, 8), dtype=np.uint8):
            wire.decode_into(lay.sig_i, lay.sig_f, first, count, payload, out, 0)
            ref = msg.decode(payload.tobytes(), decode_choices=False, scaling=True)
            assert out.tolist() == [ref[s] for s in lay.signal_names[m]], msg.name


def test_crc_and_check_equal_profile1(layout, ids):
    rng = np.random.default_rng(3)
    for frame_id in (0x000, 0x0A0, 0x123, 0x7FF):
        for payload in rng.integers(0, 256, size=(300, 8), dtype=np.uint8):
            ref = bytearray(payload.tobytes())
            e2e_p01_protect(ref, frame_id, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
            assert wire.crc_p01(payload, frame_id) == ref[0]
    # the receiver's verdict on corrupted frames is the library's verdict
    rx = Receiver(layout, ("ESC_Yaw",))
    _, good = Transmitter(layout).encode("ESC_Yaw", {"YawRate": 3.0, "LatAccel": -1.0})
    for k in range(2000):
        bad = bytearray(good)
        for _ in range(1 + k % 3):
            bad[int(rng.integers(0, 8))] ^= int(rng.integers(1, 256))
        ref = bytearray(bad)
        e2e_p01_protect(ref, ids.yaw, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
        crc_ok = ref[0] == bad[0]
        status = rx.check(0.0, ids.yaw, bytes(bad)).status
        assert (status is not E2EStatus.WRONG_CRC) == crc_ok
        if crc_ok and bad[1] & 0x0F < 15:  # the library also refuses counter 15, as the receiver does
            assert e2e_p01_check(bytearray(bad), ids.yaw, data_id_mode=E2E_P01_DATAID_BOTH)


def test_layout_refuses_what_it_cannot_carry(tmp_path):
    path = tmp_path / "float.dbc"
    path.write_text(
        OTHER_LAYOUTS.split("BO_")[0]
        + 'BO_ 292 FLOATY: 8 A\n SG_ CRC : 0|8@1+ (1,0) [0|255] "" B\n'
        + ' SG_ Counter : 8|4@1+ (1,0) [0|14] "" B\n SG_ Value : 16|32@1- (1,0) [0|0] "" B\n\n'
        + "SIG_VALTYPE_ 292 Value : 1;\n"
    )
    with pytest.raises(ValueError, match="float"):
        wire.compile_layout(Contract(cantools.database.load_file(str(path)), path))


def test_a_signal_over_a_log_is_cantools_of_its_frames_whose_crc_holds(contract, layout, ids, tmp_path):
    """signal_series (one compiled pass a block of frames) against the references frame by
    frame: a yaw-rate frame counts when its id and length are ESC_Yaw's and autosar-e2e's
    CRC agrees, and its value is cantools' decoding; other ids, short frames, remote
    frames and corrupted ones are left out; times in log order."""
    from sbw_can.bus.logs import signal_series

    rng = np.random.default_rng(5)
    msg = contract.db.get_message_by_name("ESC_Yaw")
    tx = Transmitter(layout)
    lines, ref_t, ref_v = [], [], []
    for k in range(3000):
        t = 0.01 * k
        _, good = tx.encode("ESC_Yaw", {"YawRate": float(rng.uniform(-60, 60)), "LatAccel": 0.5})
        data = bytearray(good)
        kind = k % 9
        if kind == 3:  # a corrupted byte: the CRC fails unless the flip happens to keep it
            data[int(rng.integers(1, 8))] ^= int(rng.integers(1, 256))
        if kind == 5:
            lines.append(f"({t:.6f}) vcan0 {ids.yaw:03X}#{data[:6].hex().upper()}")  # short
            continue
        if kind == 6:
            lines.append(f"({t:.6f}) vcan0 {ids.yaw:03X}#R")  # remote
            continue
        if kind == 7:
            lines.append(f"({t:.6f}) vcan0 {ids.speed:03X}#{data.hex().upper()}")  # another id
            continue
        lines.append(f"({t:.6f}) vcan0 {ids.yaw:03X}#{data.hex().upper()}")
        check = bytearray(data)
        e2e_p01_protect(check, ids.yaw, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
        if check[0] == data[0]:
            ref_t.append(float(f"{t:.6f}"))
            ref_v.append(msg.decode(bytes(data), decode_choices=False, scaling=True)["YawRate"])
    path = tmp_path / "yaw.log"
    path.write_text("\n".join(lines) + "\n")
    t, v = signal_series(path, layout, "ESC_Yaw", "YawRate")
    assert 1600 < len(ref_t) < 2000  # six kinds of nine kept, most corrupted ones dropped
    assert t.tolist() == ref_t and v.tolist() == ref_v

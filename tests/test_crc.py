"""The compiled receiver's checksums against their references: the `autosar-e2e` package
for E2E Profiles 1 (all four Data ID modes) and 2, the published Toyota example, and a
profile's protections carried into the compiled layout."""

from __future__ import annotations

from pathlib import Path

import cantools
import numpy as np
import pytest
from e2e.p01 import e2e_p01_protect
from e2e.p02 import e2e_p02_protect

from sbw_can.bus import crc, wire
from sbw_can.bus.contract import load_layout
from sbw_can.bus.profile import load_profile
from sbw_can.bus.protection import P01_MODES, Protection, toyota_checksum

DATA = Path(__file__).resolve().parent / "data"
RNG = np.random.default_rng(12)


@pytest.mark.parametrize("mode", list(P01_MODES))
def test_p01_in_every_data_id_mode_equals_autosar_e2e(mode):
    for _ in range(300):
        data = bytearray(RNG.integers(0, 256, 8, dtype=np.uint8).tobytes())
        data[1] = (data[1] & 0xF0) | int(RNG.integers(0, 15))
        data_id = int(RNG.integers(0, 1 << 16))
        e2e_p01_protect(data, data_id, data_id_mode=P01_MODES[mode], increment_counter=False)
        code = list(P01_MODES).index(mode)
        assert crc.crc_p01_mode(np.frombuffer(bytes(data), np.uint8), 8, data_id, code) == data[0]


@pytest.mark.parametrize("length", [3, 8])
def test_p02_equals_autosar_e2e(length):
    for _ in range(300):
        data = bytearray(RNG.integers(0, 256, length, dtype=np.uint8).tobytes())
        ids = RNG.integers(0, 256, 16, dtype=np.uint8).tobytes()
        e2e_p02_protect(data, ids, length=length, increment_counter=False)
        padded = np.zeros(8, np.uint8)
        padded[:length] = np.frombuffer(bytes(data), np.uint8)
        assert crc.crc_p02(padded, length, ids[data[1] & 0x0F]) == data[0]


def test_toyota_checksum_of_the_published_example():
    """IOActive's 2013 report (Miller and Valasek): ID 0x2E4, data f8 00 00 00, checksum 0xE3."""
    frame = np.zeros(8, np.uint8)
    frame[:5] = [0xF8, 0, 0, 0, 0xE3]
    assert crc.toyota_sum(frame, 5, 0x2E4) == 0xE3 == toyota_checksum(0x2E4, bytes(frame[:5]))


@pytest.mark.parametrize(
    "prot",
    [
        Protection("e2e-p01", data_id=0x1234, data_id_mode="alt"),
        Protection("e2e-p01", data_id=0x0BCD, data_id_mode="low"),
        Protection("e2e-p01", data_id=0x0A5A, data_id_mode="nibble"),
        Protection("e2e-p02", data_id_list=tuple(range(7, 23))),
        Protection("toyota"),
        Protection("none"),
    ],
    ids=lambda p: f"{p.name}-{p.data_id_mode}",
)
def test_a_profiles_protection_reaches_the_compiled_receiver(prot):
    """Frames sealed by Protection.seal (autosar-e2e, Toyota's rule) pass the compiled
    check of a layout compiled with that protection; one bit flipped fails it (but with
    no protection)."""
    db = cantools.database.load_file(str(DATA / "foreign.dbc"))
    lay = wire.compile_messages(db.messages, {m.name: prot for m in db.messages})
    m = lay.index("YAW_SENSOR")
    frame_id = lay.frame_id("YAW_SENSOR")
    for _ in range(100):
        data = bytearray(RNG.integers(0, 256, 8, dtype=np.uint8).tobytes())
        if prot.name.startswith("e2e"):
            data[1] = (data[1] & 0xF0) | int(RNG.integers(0, 15))
            if prot.data_id_mode == "nibble":
                data[1] = (data[1] & 0x0F) | (((0x0A5A >> 8) & 0x0F) << 4)
        prot.seal(frame_id, data)
        assert prot.check(frame_id, bytes(data))
        assert wire.checksum_ok(lay.msg_i, m, np.frombuffer(bytes(data), np.uint8), 8)
        data[3] ^= 0x10
        bad = wire.checksum_ok(lay.msg_i, m, np.frombuffer(bytes(data), np.uint8), 8)
        assert bad == (prot.name == "none") == prot.check(frame_id, bytes(data))


def test_the_default_profiles_layout_is_todays_contract():
    """One path: the compiled bus of profiles/sbw.toml is the bundled DBC's compiled
    layout, array for array (the monitor loads the latter from its cache)."""
    a, b = load_profile().layout(), load_layout()
    assert a.names == b.names and a.signal_names == b.signal_names
    for k in ("msg_i", "msg_f", "sig_i", "sig_f", "id_map"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k

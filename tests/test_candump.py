"""The compiled candump parser and writer against plain-Python references: a regex of
candump's line, and python-can's `CanutilsLogReader` for the lines candump writes."""

import math
import struct

import can
import numpy as np
import pytest

from sbw_can.bus import candump
from sbw_can.bus.logs import candump_line
from tests.candump_reference import parsed, random_line, reference


# Blocks longer than the longest line (~180 bytes) but short enough to cut lines often.
@pytest.mark.parametrize("block", [(256, 3), (301, 1000), (4096, 7), (1 << 20, 1 << 15)])
def test_parser_equals_the_reference_on_random_and_corrupted_lines(tmp_path, block):
    rng = np.random.default_rng(block[0])
    first = b"(1.000000) vcan0 0A0#0011223344556677"  # the bus replayed
    text = b"\n".join([first, *(random_line(rng) for _ in range(3000))]) + b"\n"
    path = tmp_path / "random.log"
    path.write_bytes(text)
    ref_frames, ref_malformed, ref_other = reference(text)
    frames, report = parsed(path, block_bytes=block[0], block_frames=block[1])
    assert frames == ref_frames  # the same frames, timestamps equal to float(text) to the bit
    assert report.malformed_lines == len(ref_malformed)
    assert [n for n, _ in report.malformed_examples] == ref_malformed[:10]
    assert report.other_bus_frames == ref_other
    assert len(frames) > 1000 and len(ref_malformed) > 300  # the mix exercises both sides


FD_LENGTHS = (0, 1, 5, 8, 12, 16, 20, 24, 32, 48, 64)


def candump_l_line(rng) -> str:
    """A line as candump -L writes it: standard and extended, data, remote and FD frames,
    on one of two buses, with the optional direction of candump -x."""
    sec = int(rng.integers(0, 2_000_000_000))
    ts = rng.choice(
        [f"{sec}.{int(rng.integers(0, 10**6)):06d}"] * 3
        + [f"{sec}.{int(rng.integers(0, 10**9)):09d}", f"{sec}", f"{sec}."]
    )
    ch = rng.choice(["vcan0", "vcan0", "vcan0", "can1"])
    if rng.random() < 0.3:
        ident = f"{int(rng.integers(0, 1 << 29)):08X}"
    else:
        ident = f"{int(rng.integers(0, 1 << 11)):03X}"
    kind = rng.random()
    if kind < 0.1:
        body = "R" + rng.choice(["", *"012345678"])
    elif kind < 0.3:  # FD flags: BRS, ESI, FDF (the kernel's bits, 0-7)
        n = int(rng.choice(FD_LENGTHS))
        body = f"#{int(rng.integers(0, 8))}" + bytes(rng.integers(0, 256, n, dtype=np.uint8)).hex().upper()
    else:
        body = bytes(rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8)).hex().upper()
    return f"({ts}) {ch} {ident}#{body}{rng.choice(['', '', ' T', ' R'])}"


def test_parser_equals_python_can_on_candump_lines(tmp_path):
    """python-can's reader, an implementation of its own, reads the same frames. It is no
    reference for bad lines (it reads "123#001" as two bytes and stops on others with an
    exception), for FD flags A-F (it reads the flag nibble as a decimal digit), a tab
    before the direction, or identifiers above 29 bits (error frames to it): the regex
    covers those."""
    rng = np.random.default_rng(1)
    path = tmp_path / "candump.log"
    path.write_text("".join(candump_l_line(rng) + "\n" for _ in range(3000)))
    frames, report = parsed(path)
    with can.io.CanutilsLogReader(path) as reader:
        msgs = list(reader)
    bus = msgs[0].channel
    theirs = [
        (m.timestamp, m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_remote_frame, m.is_fd)
        for m in msgs
        if m.channel == bus
    ]
    assert frames == theirs
    assert report.malformed_lines == 0 and report.other_bus_frames == len(msgs) - len(theirs)
    kinds = {(f[3], f[4], f[5]) for f in frames}
    assert {(False, False, False), (True, False, False), (False, True, False), (True, False, True)} <= kinds


def test_timestamps_are_pythons_float(tmp_path):
    rng = np.random.default_rng(5)
    stamps = [
        f"{int(rng.integers(0, 10**a))}.{int(rng.integers(0, 10**b)):0{b}d}"
        for a in range(1, 11)
        for b in range(0, 13)
        for _ in range(20)
    ]
    path = tmp_path / "ts.log"
    path.write_bytes(b"".join(f"({s}) can0 123#00\n".encode() for s in stamps))
    frames, _ = parsed(path)
    got = [f[0] for f in frames]
    assert [struct.pack("<d", x) for x in got] == [struct.pack("<d", float(s)) for s in stamps]


def test_a_line_longer_than_a_block_is_one_malformed_line(tmp_path):
    path = tmp_path / "long.log"
    path.write_bytes(b"(1.000000) can0 0A0#00\n" + b"x" * 10_000 + b"\n(2.000000) can0 0A0#11\n")
    frames, report = parsed(path, block_bytes=256)
    assert [f[0] for f in frames] == [1.0, 2.0]
    assert report.malformed_lines == 1 and report.malformed_examples[0][0] == 2


def test_writer_equals_candump_line():
    rng = np.random.default_rng(9)
    t = np.concatenate(
        [
            rng.uniform(0, 2e9, 3000),
            rng.integers(0, 10**6, 1000) / 1e6 + 1.7e9,
            np.array([0.0, 0.0078125, 1.0078125, 0.9999995, 0.9999994999, 123.0000005, 2.0**-20]),
            1700000000.0 + (np.arange(1000) + 0.5) * 0.005,
        ]
    )
    ids = rng.integers(0, 0x20000000, t.shape[0])
    ids[: t.shape[0] // 2] &= 0x7FF
    data = rng.integers(0, 256, (t.shape[0], 8), dtype=np.uint8)
    chan = np.frombuffer(b"vcan0", dtype=np.uint8)
    out = np.zeros(t.shape[0] * 64, dtype=np.uint8)
    lens = rng.integers(0, 9, t.shape[0])  # frames of every classic length, 0 to 8 bytes
    n = candump.format_lines(t, ids, data, lens, t.shape[0], chan, len(chan), out)
    ours = out[:n].tobytes().decode().splitlines(keepends=True)
    assert ours == [
        candump_line(float(x), "vcan0", int(i), d[:k].tobytes())
        for x, i, d, k in zip(t, ids, data, lens, strict=True)
    ]
    assert not any(math.isnan(x) for x in t)

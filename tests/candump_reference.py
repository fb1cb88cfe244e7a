"""References for the compiled candump parser: candump -l's line as a regular expression
with Python's float for the time, a generator of random and corrupted lines, and the
compiled reader's frames in the reference's tuples (tests/test_candump.py, scripts/fuzz.py)."""

import re

import numpy as np

from sbw_can.bus.frames import F_EXTENDED, F_FD, F_REMOTE, Frames
from sbw_can.bus.logs import CandumpReader

# The reference: candump -l's line as a regular expression, Python's float for the time.
LINE = re.compile(
    rb"^\((?P<ts>[0-9]+(?:\.[0-9]*)?)\)\s+(?P<ch>\S+)\s+(?P<id>[0-9A-Fa-f]{1,8})"
    rb"#(?P<body>#?[0-9A-Fa-f]*|R[0-9]?)(?:\s+[TR])?\s*$"
)


def reference(text: bytes):
    """(frames, malformed line numbers, other-bus count) of a log, by the regex."""
    frames, malformed, other, channel = [], [], 0, None
    lines = text.split(b"\n")
    for n, line in enumerate(lines, 1):
        if n == len(lines) and line == b"":
            break
        m = LINE.match(line)
        if m is None:
            if line.strip():
                malformed.append(n)
            continue
        body = m["body"]
        remote, fd = body[:1] == b"R", body[:1] == b"#"
        hexdata = b"" if remote else (body[2:] if fd else body)
        if len(hexdata) % 2 or len(hexdata) > 128:
            malformed.append(n)
            continue
        channel = channel or m["ch"]
        if m["ch"] != channel:
            other += 1
            continue
        frames.append(
            (float(m["ts"]), int(m["id"], 16), bytes.fromhex(hexdata.decode()), len(m["id"]) > 3, remote, fd)
        )
    return frames, malformed, other


def random_line(rng) -> bytes:
    sec = int(rng.integers(0, 2_000_000_000))
    ts = rng.choice(
        [
            f"{sec}.{int(rng.integers(0, 10**6)):06d}",
            f"{sec}.{int(rng.integers(0, 10**9)):09d}",
            f"{sec}",
            f"{sec}.",
            "0.5",
        ]
    )
    ch = rng.choice(["vcan0", "vcan0", "vcan0", "can1", "any0"])
    n_id = int(rng.choice([3, 3, 3, 8, 1, 2, 5]))
    ident = "".join(rng.choice(list("0123456789ABCDEFabcdef"), n_id))
    kind = rng.random()
    if kind < 0.1:
        body = rng.choice(["R", "R5", "R0"])
    else:
        n = int(rng.choice([8, 8, 8, 0, 1, 7, 12, 64, 65]))
        data = bytes(rng.integers(0, 256, n, dtype=np.uint8)).hex()
        data = data.upper() if rng.random() < 0.8 else data
        body = ("#" + rng.choice(list("0123456789AF")) + data) if kind < 0.2 else data
    sep = rng.choice([" ", " ", "\t", "  "])
    suffix = rng.choice(["", "", " T", " R", "  ", "\t", "\r", " X"])
    line = f"({ts}){sep}{ch}{sep}{ident}#{body}{suffix}"
    if rng.random() < 0.25:  # corrupt it
        pos = int(rng.integers(0, len(line)))
        what = rng.random()
        junk = chr(int(rng.integers(32, 127)))
        line = line[:pos] + (junk if what < 0.66 else "") + line[pos + (what > 0.33) :]
    if rng.random() < 0.03:
        line = rng.choice(["", "   ", "\t", "garbage"])
    return line.encode()


def parsed(path, channel=None, block_bytes=None, block_frames=1 << 15):
    """Every frame of a log through CandumpReader, in blocks of the given sizes."""
    reader = CandumpReader(path, channel, **({"block_bytes": block_bytes} if block_bytes else {}))
    fr = Frames.empty(block_frames)
    frames = []
    while k := reader.read(fr):
        for j in range(k):
            n = int(fr.dlen[j])
            fl = int(fr.flags[j])
            frames.append(
                (
                    float(fr.ts[j]),
                    int(fr.ids[j]),
                    fr.data[j, :n].tobytes(),
                    bool(fl & F_EXTENDED),
                    bool(fl & F_REMOTE),
                    bool(fl & F_FD),
                )
            )
    reader.close()
    return frames, reader.report

"""Bus logs in and out: candump -l (plain or gzip) by compiled code, python-can's other
formats (.asc, .blf, .trc, ...) through `can.LogReader`.

A log reader is a frame source like a bus (`read(fr, timeout)`, `sbw_can.bus.frames`):
it fills a block with the next frames of one bus of the log and returns their count, 0
at the end. Bad input never stops a reader: malformed lines are counted with examples,
frames of other buses are counted, and a log whose data ends early (a cut gzip) ends the
reading where its data ends, flagged `truncated`. A file that cannot be read at all
raises `LogError`. The path `-` is standard input, a candump -l log (gzip or not).
"""

from __future__ import annotations

import gzip
import io
import math
import os
import sys
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

import numpy as np

from sbw_can.bus import candump
from sbw_can.bus.frames import Frames

if TYPE_CHECKING:
    from sbw_can.bus.wire import Layout

CANDUMP_SUFFIXES = (".log", ".candump", ".txt")
STDIN = "-"
BLOCK_BYTES = 1 << 20
BLOCK_FRAMES = 1 << 15
# Bytes of a candump line but its channel name and data: "(" 20 digits "." 6 digits ") "
# and " " 8 hex digits "#" "\n", rounded up
LINE_OVERHEAD = 48


class LogError(Exception):
    """The log cannot be read at all."""


@dataclass
class LogReport:
    """What a reader met on its way through a log."""

    frames: int = 0
    other_bus_frames: int = 0
    malformed_lines: int = 0
    malformed_examples: list[tuple[int, str]] = field(default_factory=list)
    truncated: bool = False
    channel: str | None = None
    bytes_read: int = 0  # of the (decompressed) text, for a progress bar

    def malformed(self, lineno: int, line: bytes, count: bool = True) -> None:
        self.malformed_lines += count
        if len(self.malformed_examples) < candump.MAX_EXAMPLES:
            self.malformed_examples.append((lineno, line.decode(errors="replace").rstrip()[:120]))


def is_candump(path: Path) -> bool:
    """A candump -l log by its name (.log, .candump, .txt, none; each also .gz)."""
    name = path.name.lower()
    name = name.removesuffix(".gz")
    return name.endswith(CANDUMP_SUFFIXES) or "." not in name


class _Prefixed(io.RawIOBase):
    """Bytes already read from a stream, then the rest of it."""

    def __init__(self, head: bytes, rest: BinaryIO) -> None:
        self._head, self._rest = head, rest

    def readable(self) -> bool:
        return True

    def readinto(self, b: bytearray | memoryview) -> int:  # type: ignore[override]
        if self._head:
            n = min(len(b), len(self._head))
            b[:n], self._head = self._head[:n], self._head[n:]
            return n
        return self._rest.readinto1(b)  # type: ignore[attr-defined]

    def close(self) -> None:
        self._rest.close()
        super().close()


def open_bytes(path: Path) -> tuple[BinaryIO, BinaryIO]:
    """(the log's bytes, the file under them): decompressed when it is a gzip, told by its
    magic, not its name. The file is opened once, so a pipe works as well as a file; `-`
    is standard input."""
    try:
        if str(path) == STDIN:
            raw = open(sys.stdin.fileno(), "rb", closefd=False)
        else:
            raw = open(path, "rb")
    except OSError as exc:
        raise LogError(f"cannot open {path}: {exc.strerror or exc}") from exc
    head = raw.peek(2)[:2]
    if len(head) == 1:  # a pipe that has given one byte so far: wait for the second
        head = raw.read(1) + raw.read(1)
        raw = io.BufferedReader(_Prefixed(head, raw))  # type: ignore[arg-type]
    if head == b"\x1f\x8b":
        return gzip.GzipFile(fileobj=raw, mode="rb"), raw  # type: ignore[return-value]
    return raw, raw


class CandumpReader:
    """Frames of one bus of a candump -l log: the first bus seen, or `channel`."""

    def __init__(self, path: Path, channel: str | None = None, block_bytes: int = BLOCK_BYTES) -> None:
        self.path = path
        self.report = LogReport()
        self._file, self._raw = open_bytes(path)
        self._buf = np.zeros(block_bytes, dtype=np.uint8)
        self._view = memoryview(self._buf)
        self._chan = np.zeros(candump.MAX_CHANNEL + 1, dtype=np.uint8)
        self._ci = np.zeros(candump.N_CI, dtype=np.int64)
        if channel:
            name = channel.encode()[: candump.MAX_CHANNEL]
            self._chan[: len(name)] = np.frombuffer(name, dtype=np.uint8)
            self._ci[candump.CHAN_LEN] = len(name)
        self._mal = np.zeros((candump.MAX_EXAMPLES, 3), dtype=np.int64)
        self._slow = np.zeros((0, 3), dtype=np.int64)
        self._fill = 0
        self._eof = False
        self._done = False
        self._ended: str | None = None  # why a compressed log ended early

    def _top_up(self) -> None:
        """Read until the buffer is full or the data ends; readinto1, as a gzip that ends
        early still gives the data before the cut."""
        view, size = self._view, self._buf.shape[0]
        while not self._eof and self._fill < size:
            try:
                got = self._file.readinto1(view[self._fill :])  # type: ignore[attr-defined]
            except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
                got, self._ended = 0, str(exc) or type(exc).__name__
            except OSError as exc:
                if self.report.bytes_read == 0 and self._fill == 0:
                    raise LogError(f"cannot read {self.path}: {exc}") from exc
                got, self._ended = 0, str(exc)
            if not got:
                self._eof = True
                if self._ended is not None:
                    # The line the data ends in is cut: not a frame.
                    self._fill = bytes(view[: self._fill]).rfind(b"\n") + 1
            self._fill += got

    def read(self, fr: Frames, timeout: float = 0.0) -> int:
        """The next frames into fr from row 0 (a log does not wait: `timeout` is unused)."""
        rep, ci = self.report, self._ci
        while not self._done:
            self._top_up()
            if self._slow.shape[0] < len(fr):
                self._slow = np.zeros((len(fr), 3), dtype=np.int64)
            used, k, nm, ns = candump.parse_block(
                self._buf, self._fill, self._eof, self._chan, ci,
                fr.ts, fr.ids, fr.flags, fr.dlen, fr.data, self._mal, self._slow,
            )  # fmt: skip
            view = self._view
            for lineno, a, b in self._mal[:nm].tolist():
                rep.malformed(lineno, bytes(view[a:b]), count=False)
            for row, a, b in self._slow[:ns].tolist():
                fr.ts[row] = float(bytes(view[a:b]))  # over 15 digits: Python's float()
            if ci[candump.CHAN_LEN] and rep.channel is None:
                rep.channel = bytes(self._chan[: ci[candump.CHAN_LEN]]).decode(errors="replace")
            rep.bytes_read += used
            rep.frames = int(ci[candump.FRAMES])
            rep.other_bus_frames = int(ci[candump.OTHER_BUS])
            rep.malformed_lines = int(ci[candump.MALFORMED])
            self._buf[: self._fill - used] = self._buf[used : self._fill]
            self._fill -= used
            if self._eof and (self._fill == 0 or (used == 0 and k == 0)):
                self._finish()
            if k:
                return k
        return 0

    def _finish(self) -> None:
        self._done = True
        if self._ended is not None:
            self.report.truncated = True
            lineno = int(self._ci[candump.LINENO]) + 1
            self.report.malformed(lineno, f"<compressed data ends: {self._ended}>".encode())

    def close(self) -> None:
        self._file.close()
        self._raw.close()


class PythonCanLogReader:
    """python-can's other log formats, through can.LogReader: one bus, the first seen or `channel`."""

    def __init__(self, path: Path, channel: str | None = None) -> None:
        import can

        self.report = LogReport(channel=channel)
        try:
            self._reader = can.LogReader(str(path))
            self._messages = iter(self._reader)
        except (OSError, ValueError, NotImplementedError) as exc:
            raise LogError(f"cannot read {path}: {exc}") from exc

    def read(self, fr: Frames, timeout: float = 0.0) -> int:
        rep = self.report
        k = 0
        try:
            for msg in self._messages:
                ch = None if msg.channel is None else str(msg.channel)
                if rep.channel is None:
                    rep.channel = ch
                if ch != rep.channel:
                    rep.other_bus_frames += 1
                    continue
                rep.frames += 1
                fr.put_message(k, msg)
                k += 1
                if k == len(fr):
                    break
        except (EOFError, ValueError, zlib.error) as exc:
            rep.truncated = True
            rep.malformed(0, f"<log ends: {exc}>".encode())
            self._messages = iter(())
        return k

    def close(self) -> None:
        self._reader.stop()


def open_log(path: Path, channel: str | None = None) -> CandumpReader | PythonCanLogReader:
    """A reader of the log at `path` by its name: candump -l, else python-can's formats;
    `-`: standard input, candump -l."""
    path = Path(path)
    if str(path) == STDIN:
        return CandumpReader(path, channel)
    if not path.exists():
        raise LogError(f"cannot open {path}: no such file")
    return CandumpReader(path, channel) if is_candump(path) else PythonCanLogReader(path, channel)


def survey(path: Path, max_frames: int = 1 << 17) -> tuple[Counter[tuple[str | None, int]], int]:
    """What the first `max_frames` frames of a log are: frames per (channel, identifier),
    and the frames looked at. A second pass, in Python, for the message about a log that
    drove no monitor step; nothing for standard input or a pipe (read once already)."""
    counts: Counter[tuple[str | None, int]] = Counter()
    n = 0
    if str(path) == STDIN or not os.path.isfile(path):
        return counts, n
    try:
        if is_candump(Path(path)):
            text, raw = open_bytes(Path(path))
            with raw, text:
                for line in text:
                    f = line.split()
                    if len(f) < 3 or not f[0].startswith(b"(") or b"#" not in f[2]:
                        continue
                    try:
                        ident = int(f[2].split(b"#", 1)[0], 16)
                    except ValueError:
                        continue
                    counts[f[1].decode(errors="replace"), ident] += 1
                    n += 1
                    if n >= max_frames:
                        break
        else:
            import can

            reader = can.LogReader(str(path))
            try:
                for msg in reader:
                    counts[None if msg.channel is None else str(msg.channel), msg.arbitration_id] += 1
                    n += 1
                    if n >= max_frames:
                        break
            finally:
                reader.stop()
    except (OSError, EOFError, ValueError, NotImplementedError, zlib.error, LogError):
        pass  # what was counted before the log ended stands
    return counts, n


def candump_line(t_s: float, channel: str, arbitration_id: int, data: bytes) -> str:
    """One line of `candump -l`, `(timestamp) channel ID#DATA`, written by Python: the
    reference the compiled writer is held to."""
    return f"({t_s:.6f}) {channel} {arbitration_id:03X}#{data.hex().upper()}\n"


class CandumpWriter:
    """Frames of one channel as candump -l lines into a binary file, by compiled code."""

    def __init__(self, out: BinaryIO, channel: str, rows: int = 1 << 16, data_bytes: int = 8) -> None:
        self.out = out
        self._chan = np.frombuffer(channel.encode()[: candump.MAX_CHANNEL], dtype=np.uint8)
        self.rows = rows
        self._buf = np.zeros(rows * (LINE_OVERHEAD + len(self._chan) + 2 * data_bytes), np.uint8)
        self._full = np.full(rows, data_bytes, dtype=np.int64)

    def write(
        self, t: np.ndarray, ids: np.ndarray, data: np.ndarray, n: int, lens: np.ndarray | None = None
    ) -> None:
        """Rows 0..n-1 of (t, ids, data), n <= self.rows; `lens`: each row's data length
        (default: every byte of the writer's width)."""
        lens = self._full if lens is None else lens
        nb = candump.format_lines(t, ids, data, lens, n, self._chan, len(self._chan), self._buf)
        self.out.write(memoryview(self._buf)[:nb])


def write_frames(
    out: BinaryIO,
    t: np.ndarray,
    ids: np.ndarray,
    data: np.ndarray,
    channel: str = "vcan0",
    lens: np.ndarray | None = None,
) -> int:
    """Frames (t, ids, data rows; `lens`: data lengths, default the rows' width) as
    candump -l lines into a binary file; returns the count."""
    writer = CandumpWriter(out, channel, data_bytes=data.shape[1])
    for a in range(0, t.shape[0], writer.rows):
        n = min(writer.rows, t.shape[0] - a)
        part = None if lens is None else lens[a : a + n]
        writer.write(t[a : a + n], ids[a : a + n], data[a : a + n], n, part)
    return int(t.shape[0])


def signal_series(path: Path, layout: Layout, message: str, signal: str) -> tuple[np.ndarray, np.ndarray]:
    """(t, value in DBC units) of one signal over a log: the frames of `message` with its
    length whose checksum holds under the layout's protection, in log order."""
    from sbw_can.bus import wire

    m = layout.index(message)
    row = int(layout.msg_i[m, wire.M_FIRST]) + layout.signal(message, signal)  # its row of sig_i
    fr = Frames.empty(BLOCK_FRAMES)
    t_block, v_block = np.empty(BLOCK_FRAMES), np.empty(BLOCK_FRAMES)
    ts, vals = [np.empty(0)], [np.empty(0)]
    reader = open_log(path)
    while k := reader.read(fr):
        n = wire.decode_signal_rows(layout.msg_i, layout.sig_i, layout.sig_f, m, row, fr.ts, fr.ids, fr.flags,
                                    fr.dlen, fr.data, k, t_block, v_block)  # fmt: skip
        ts.append(t_block[:n].copy())
        vals.append(v_block[:n].copy())
    return np.concatenate(ts), np.concatenate(vals)


def white_noise_rms(values: np.ndarray) -> float:
    """The rms of a sampled signal's white noise (its quantisation included), from its
    second differences: var(x[k+1] - 2 x[k] + x[k-1]) = 6 sigma^2 for white noise, while a
    vehicle's motion, slow beside the sample rate, adds little to them (a 0.4 Hz, 15 deg/s
    slalom sampled at 100 Hz: 0.01 deg/s)."""
    if values.size < 3:
        return math.nan
    d2 = values[2:] - 2.0 * values[1:-1] + values[:-2]
    return float(np.sqrt(np.mean(d2 * d2) / 6.0))

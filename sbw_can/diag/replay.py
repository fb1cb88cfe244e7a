"""candump replay: a recorded bus log through the monitor's own engine.

`candump -l` logs (plain or .gz) are read in blocks of bytes, parsed by compiled code
(`sbw_can.bus.candump`) into frame arrays and fed block by block to the same compiled
engine the live monitor runs, so a recorded session replays to the same fault-status
frames, and memory does not grow with the log. python-can's other formats (.asc, .blf,
.trc, ...) go through `can.LogReader` into the same blocks.

Bad input never stops a replay: malformed lines are reported with their line numbers,
frames of other buses are counted, timestamps that run backwards or jump are handled
by the engine, and a truncated gzip ends the replay where the data ends, flagged.
"""

from __future__ import annotations

import gzip
import io
import math
import os
import sys
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import firmware_model as fm
from sbw_can.bus import candump
from sbw_can.bus.codec import message_flags
from sbw_can.bus.contract import Contract
from sbw_can.bus.wire import Frames
from sbw_can.diag.engine import O_RHO1, O_RHO2, O_T, O_THR1, O_THR2, MonitorEngine

CANDUMP_SUFFIXES = (".log", ".candump", ".txt")
BLOCK_BYTES = 1 << 20
BLOCK_FRAMES = 1 << 15
LINE_BYTES = 320  # longest status line: timestamp, a 255-byte channel name, ID, 8 bytes


@dataclass
class ReplayReport:
    frames: int = 0
    other_bus_frames: int = 0
    malformed_lines: int = 0
    malformed_examples: list[tuple[int, str]] = field(default_factory=list)
    truncated: bool = False
    channel: str | None = None
    seconds: float = 0.0
    bytes_read: int = 0  # of the (decompressed) text, for the progress bar


class ReplayError(Exception):
    """The file cannot be read at all."""


def _open_text(path: Path) -> io.BufferedIOBase:
    """The log's bytes, decompressed when it is a gzip (by its magic, not its name)."""
    try:
        with open(path, "rb") as probe:
            magic = probe.read(2)
        return gzip.open(path, "rb") if magic == b"\x1f\x8b" else open(path, "rb")
    except OSError as exc:
        raise ReplayError(f"cannot open {path}: {exc.strerror or exc}") from exc


def _example(report: ReplayReport, lineno: int, line: bytes) -> None:
    if len(report.malformed_examples) < candump.MAX_EXAMPLES:
        report.malformed_examples.append((lineno, line.decode(errors="replace").rstrip()[:120]))


def _malformed(report: ReplayReport, lineno: int, line: bytes) -> None:
    report.malformed_lines += 1
    _example(report, lineno, line)


def _is_candump(path: Path) -> bool:
    name = path.name.lower()
    name = name[:-3] if name.endswith(".gz") else name
    return name.endswith(CANDUMP_SUFFIXES) or "." not in name


class _Progress:
    """A progress bar (tqdm) on the bytes of the log, only on a terminal. The size of a
    compressed log's text is not known ahead, so its bar counts without a total."""

    def __init__(self, path: Path, enabled: bool) -> None:
        self.bar = None
        self._shown = 0
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            total = (
                None if path.name.lower().endswith(".gz") or not _is_candump(path) else os.path.getsize(path)
            )
            self.bar = tqdm(total=total, unit="B", unit_scale=True, desc=path.name, file=sys.stderr)

    def update(self, report: ReplayReport) -> None:
        if self.bar is not None:
            self.bar.update(report.bytes_read - self._shown)
            self._shown = report.bytes_read
            self.bar.set_postfix(frames=report.frames, refresh=False)

    def close(self, report: ReplayReport) -> None:
        if self.bar is not None:
            self.bar.update(report.bytes_read - self._shown)
            self.bar.set_postfix(frames=report.frames, refresh=False)
            self.bar.close()


@dataclass
class StatusTrace:
    """What a plot needs of the status frames of a replay, as arrays."""

    t_s: np.ndarray
    rho_deg: np.ndarray  # (n, 2)
    threshold_deg: np.ndarray  # (n, 2)
    diagnosis: np.ndarray
    status: np.ndarray


class _Sink:
    """Writes the engine's status rows as candump lines; keeps them for a plot if asked."""

    def __init__(self, engine: MonitorEngine, output: Path | None, keep: bool) -> None:
        self.engine = engine
        self.file = open(output, "wb") if output is not None else None
        self.buf = np.zeros(len(engine.out.f) * LINE_BYTES, dtype=np.uint8)
        self.ids = np.full(len(engine.out.f), engine.diag_id, dtype=np.int64)
        self.chunks: list[tuple[np.ndarray, np.ndarray]] | None = [] if keep else None
        self.channel: str | None = None  # of the log, for the status lines (can0 until known)

    def rows(self, n: int) -> None:
        out = self.engine.out
        if self.file is not None:
            chan = np.frombuffer((self.channel or "can0").encode()[: candump.MAX_CHANNEL], dtype=np.uint8)
            nb = candump.format_lines(out.f[:, O_T], self.ids, out.d, n, chan, len(chan), self.buf)
            self.file.write(memoryview(self.buf)[:nb])
        if self.chunks is not None:
            self.chunks.append((out.f[:n].copy(), out.i[:n].copy()))

    def trace(self) -> StatusTrace | None:
        if self.chunks is None:
            return None
        f = np.concatenate([c[0] for c in self.chunks]) if self.chunks else np.zeros((0, 5))
        i = np.concatenate([c[1] for c in self.chunks]) if self.chunks else np.zeros((0, 3), dtype=np.int64)
        return StatusTrace(f[:, O_T], f[:, [O_RHO1, O_RHO2]], f[:, [O_THR1, O_THR2]], i[:, 1], i[:, 2])

    def close(self) -> None:
        if self.file is not None:
            self.file.close()


def _feed(engine: MonitorEngine, sink: _Sink, fr: Frames, k: int, t_until: float = math.nan) -> None:
    for n in engine.feed_block(fr, k, t_until):
        sink.rows(n)


def candump_blocks(
    path: Path,
    report: ReplayReport,
    channel: str | None = None,
    block_bytes: int = BLOCK_BYTES,
    block_frames: int = BLOCK_FRAMES,
) -> Iterator[tuple[Frames, int]]:
    """Blocks of frames of one bus of a candump -l log (plain or gzip): yields the block
    and its frame count; the block's arrays are reused for the next one."""
    buf = np.zeros(block_bytes, dtype=np.uint8)
    view = memoryview(buf)
    fr = Frames.empty(block_frames)
    chan = np.zeros(candump.MAX_CHANNEL + 1, dtype=np.uint8)
    ci = np.zeros(candump.N_CI, dtype=np.int64)
    if channel:
        name = channel.encode()[: candump.MAX_CHANNEL]
        chan[: len(name)] = np.frombuffer(name, dtype=np.uint8)
        ci[candump.CHAN_LEN] = len(name)
    mal = np.zeros((candump.MAX_EXAMPLES, 3), dtype=np.int64)
    slow = np.zeros((block_frames, 3), dtype=np.int64)
    fill = 0
    eof = False
    ended: str | None = None  # why a compressed log ended early
    with _open_text(path) as f:
        while True:
            # readinto1: a gzip that ends early still gives the data before the cut
            while not eof and fill < block_bytes:
                try:
                    got = f.readinto1(view[fill:])
                except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
                    got, ended = 0, str(exc) or type(exc).__name__
                except OSError as exc:
                    if report.bytes_read == 0 and fill == 0:
                        raise ReplayError(f"cannot read {path}: {exc}") from exc
                    got, ended = 0, str(exc)
                if not got:
                    eof = True
                    if ended is not None:
                        # The line the data ends in is cut: not a frame.
                        fill = bytes(view[:fill]).rfind(b"\n") + 1
                fill += got
            used, k, nm, ns = candump.parse_block(
                buf, fill, eof, chan, ci, fr.ts, fr.ids, fr.flags, fr.dlen, fr.data, mal, slow
            )
            for lineno, a, b in mal[:nm].tolist():
                _example(report, lineno, bytes(view[a:b]))
            for row, a, b in slow[:ns].tolist():
                fr.ts[row] = float(bytes(view[a:b]))
            if ci[candump.CHAN_LEN] and report.channel is None:
                report.channel = bytes(chan[: ci[candump.CHAN_LEN]]).decode(errors="replace")
            report.bytes_read += used
            report.frames = int(ci[candump.FRAMES])
            report.other_bus_frames = int(ci[candump.OTHER_BUS])
            report.malformed_lines = int(ci[candump.MALFORMED])
            yield fr, k
            buf[: fill - used] = buf[used:fill]
            fill -= used
            if eof and (fill == 0 or (used == 0 and k == 0)):
                break
    if ended is not None:
        report.truncated = True
        _malformed(report, int(ci[candump.LINENO]) + 1, f"<compressed data ends: {ended}>".encode())


def logreader_blocks(
    path: Path, report: ReplayReport, channel: str | None = None
) -> Iterator[tuple[Frames, int]]:
    """python-can's other log formats, through can.LogReader, as the same blocks."""
    import can

    try:
        reader = can.LogReader(str(path))
    except (OSError, ValueError, NotImplementedError) as exc:
        raise ReplayError(f"cannot read {path}: {exc}") from exc
    fr = Frames.empty(BLOCK_FRAMES)
    k = 0
    try:
        for msg in reader:
            ch = None if msg.channel is None else str(msg.channel)
            if report.channel is None:
                report.channel = channel or ch
            if ch != report.channel:
                report.other_bus_frames += 1
                continue
            report.frames += 1
            fr.put(k, msg.timestamp, msg.arbitration_id, message_flags(msg), bytes(msg.data))
            k += 1
            if k == BLOCK_FRAMES:
                yield fr, k
                k = 0
    except (EOFError, ValueError, zlib.error) as exc:
        report.truncated = True
        _malformed(report, 0, f"<log ends: {exc}>".encode())
    yield fr, k


def replay(
    path: Path,
    cal: fm.Calibration,
    contract: Contract,
    output: Path | None = None,
    channel: str | None = None,
    progress: bool = False,
    keep: bool = False,
) -> tuple[MonitorEngine, ReplayReport, StatusTrace | None]:
    """Feed every frame of the log to a fresh engine; write its status frames as a
    candump log. With `keep`, the status frames come back as arrays (for a plot)."""
    path = Path(path)
    if not path.exists():
        raise ReplayError(f"cannot open {path}: no such file")
    report = ReplayReport()
    engine = MonitorEngine(cal, contract)
    sink = _Sink(engine, output, keep)
    bar = _Progress(path, progress)
    t0 = time.perf_counter()
    try:
        blocks = candump_blocks if _is_candump(path) else logreader_blocks
        for fr, k in blocks(path, report, channel):
            if report.channel is not None and sink.channel is None:
                sink.channel = report.channel
            _feed(engine, sink, fr, k)
            bar.update(report)
        if engine.last_frame_t is not None:
            # The step that holds the last frame completes too (the one step in [last, last + T_s)).
            _feed(engine, sink, engine.empty_block, 0, engine.last_frame_t + cal.T_s_s)
    finally:
        bar.close(report)
        sink.close()
    report.seconds = time.perf_counter() - t0
    if report.frames == 0 and report.malformed_lines > 0 and not report.truncated:
        raise ReplayError(f"{path}: not a candump log (no frame in {report.malformed_lines} lines)")
    return engine, report, sink.trace()


def summary(engine: MonitorEngine, report: ReplayReport) -> dict:
    first = engine.first_diagnosis
    return {
        "frames": report.frames,
        "steps": engine.stats.steps,
        "diagnosis": engine.state.diagnosis.name,
        "detection_time_s": None if first is None else first.t_s,
        "detection_step": None if first is None else first.step,
        "transitions": [
            {
                "time": tr.t_s,
                "step": tr.step,
                "what": tr.what,
                "from": tr.old,
                "to": tr.new,
                "cause": tr.cause,
            }
            for tr in engine.transitions
        ],
        "e2e_errors": engine.rx.e2e_errors,
        "timeouts": sum(v for k, v in engine.stats.invalid_steps.items() if k.endswith("NO_NEW_DATA")),
        "receiver": dict(engine.rx.counts),
        "malformed_lines": report.malformed_lines,
        "malformed_examples": [{"line": n, "text": t} for n, t in report.malformed_examples],
        "other_bus_frames": report.other_bus_frames,
        "time_backwards": engine.stats.time_backwards,
        "time_jumps": engine.stats.time_jumps,
        "truncated": report.truncated,
        "channel": report.channel,
        "seconds": round(report.seconds, 4),
        "frames_per_s": round(report.frames / report.seconds) if report.seconds > 0 else None,
    }

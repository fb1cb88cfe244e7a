"""candump replay: a recorded bus log through the monitor's own engine.

`candump -l` logs (plain or .gz) are parsed here, line by line and streamed (memory
does not grow with the log); python-can's other formats (.asc, .blf, .trc, ...) go
through `can.LogReader`. Every frame is fed to the same `MonitorEngine` the live
monitor runs, so a recorded session replays to the same fault-status frames.

Bad input never stops a replay: malformed lines are reported with their line numbers,
frames of other buses are counted, timestamps that run backwards or jump are handled
by the engine, and a truncated gzip ends the replay where the data ends, flagged.
"""

from __future__ import annotations

import gzip
import io
import math
import os
import re
import sys
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import firmware_model as fm
from sbw_can.contract import Contract
from sbw_can.emulator import candump_line
from sbw_can.engine import MonitorEngine

# (1700000000.123456) can0 123#DEADBEEF [T|R]; 8-digit IDs are extended; ##F... is CAN FD;
# R after # is a remote frame.
_LINE = re.compile(
    rb"^\((?P<ts>[0-9]+(?:\.[0-9]*)?)\)\s+(?P<ch>\S+)\s+(?P<id>[0-9A-Fa-f]{1,8})"
    rb"#(?P<body>#?[0-9A-Fa-f]*|R[0-9]?)(?:\s+[TR])?\s*$"
)
CANDUMP_SUFFIXES = (".log", ".candump", ".txt")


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


def candump_frames(path: Path, report: ReplayReport, channel: str | None) -> Iterator[tuple]:
    """(ts, arbitration_id, data, is_extended, is_remote, is_fd) of one bus of a candump -l log."""
    with _open_text(path) as f:
        lineno = 0
        try:
            for line in f:
                lineno += 1
                report.bytes_read += len(line)
                m = _LINE.match(line)
                if m is None:
                    if line.strip():
                        _malformed(report, lineno, line)
                    continue
                ch = m["ch"].decode()
                if report.channel is None:
                    report.channel = channel or ch
                if ch != report.channel:
                    report.other_bus_frames += 1
                    continue
                body = m["body"]
                ident = m["id"]
                is_remote = body[:1] == b"R"
                is_fd = body[:1] == b"#"
                hexdata = b"" if is_remote else (body[2:] if is_fd else body)
                if len(hexdata) % 2:
                    _malformed(report, lineno, line)
                    continue
                ts = float(m["ts"])
                report.frames += 1
                yield ts, int(ident, 16), bytes.fromhex(hexdata.decode()), len(ident) > 3, is_remote, is_fd
        except (EOFError, zlib.error, gzip.BadGzipFile) as exc:
            report.truncated = True
            _malformed(report, lineno + 1, f"<compressed data ends: {exc}>".encode())
        except OSError as exc:
            if lineno == 0:
                raise ReplayError(f"cannot read {path}: {exc}") from exc
            report.truncated = True


def _malformed(report: ReplayReport, lineno: int, line: bytes) -> None:
    report.malformed_lines += 1
    if len(report.malformed_examples) < 10:
        report.malformed_examples.append((lineno, line.decode(errors="replace").rstrip()[:120]))


def logreader_frames(path: Path, report: ReplayReport, channel: str | None) -> Iterator[tuple]:
    """Frames of python-can's other log formats, through can.LogReader."""
    import can

    try:
        reader = can.LogReader(str(path))
    except (OSError, ValueError, NotImplementedError) as exc:
        raise ReplayError(f"cannot read {path}: {exc}") from exc
    try:
        for msg in reader:
            ch = None if msg.channel is None else str(msg.channel)
            if report.channel is None:
                report.channel = channel or ch
            if ch != report.channel:
                report.other_bus_frames += 1
                continue
            report.frames += 1
            yield (
                msg.timestamp,
                msg.arbitration_id,
                bytes(msg.data),
                msg.is_extended_id,
                msg.is_remote_frame,
                msg.is_fd,
            )
    except (EOFError, ValueError, zlib.error) as exc:
        report.truncated = True
        _malformed(report, 0, f"<log ends: {exc}>".encode())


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
        if self.bar is not None and report.frames % 10000 == 0:
            self.bar.update(report.bytes_read - self._shown)
            self._shown = report.bytes_read
            self.bar.set_postfix(frames=report.frames, refresh=False)

    def close(self, report: ReplayReport) -> None:
        if self.bar is not None:
            self.bar.update(report.bytes_read - self._shown)
            self.bar.set_postfix(frames=report.frames, refresh=False)
            self.bar.close()


def replay(
    path: Path,
    cal: fm.Calibration,
    contract: Contract,
    output: Path | None = None,
    channel: str | None = None,
    progress: bool = False,
    keep: list | None = None,
) -> tuple[MonitorEngine, ReplayReport]:
    """Feed every frame of the log to a fresh engine; write its status frames as a candump log.
    `keep`, if given, collects the StatusFrames (for a plot)."""
    path = Path(path)
    if not path.exists():
        raise ReplayError(f"cannot open {path}: no such file")
    report = ReplayReport()
    engine = MonitorEngine(cal, contract)
    frames = (
        candump_frames(path, report, channel)
        if _is_candump(path)
        else logreader_frames(path, report, channel)
    )
    out = open(output, "w") if output is not None else None
    bar = _Progress(path, progress)
    t0 = time.perf_counter()
    last_ts = -math.inf
    try:
        for ts, arb, data, ext, rtr, fd in frames:
            for st in engine.feed(ts, arb, data, ext, rtr, False, fd):
                if out is not None:
                    out.write(candump_line(st.t_s, report.channel or "can0", st.arbitration_id, st.data))
                if keep is not None:
                    keep.append(st)
            last_ts = max(last_ts, ts)
            bar.update(report)
        if math.isfinite(last_ts):
            # The step that holds the last frame completes too (the one step in [last, last + T_s)).
            for st in engine.advance_to(last_ts + cal.T_s_s):
                if out is not None:
                    out.write(candump_line(st.t_s, report.channel or "can0", st.arbitration_id, st.data))
                if keep is not None:
                    keep.append(st)
    finally:
        bar.close(report)
        if out is not None:
            out.close()
    report.seconds = time.perf_counter() - t0
    if report.frames == 0 and report.malformed_lines > 0 and not report.truncated:
        raise ReplayError(f"{path}: not a candump log (no frame in {report.malformed_lines} lines)")
    return engine, report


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

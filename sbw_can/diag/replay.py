"""Replay: a recorded bus log through the monitor's own engine.

The log is read in blocks (`sbw_can.bus.logs`: candump -l plain or gzip by compiled
code, python-can's other formats through `can.LogReader`) and each block goes to the
same compiled engine the live monitor runs, so a recorded session replays to the same
fault-status frames, and memory does not grow with the log. Bad input never stops a
replay: the reader counts it, and timestamps that run backwards or jump are the
engine's to handle.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import firmware_model as fm
from firmware_model.batch import less_allowance
from sbw_can.bus.frames import Frames
from sbw_can.bus.logs import BLOCK_FRAMES, CandumpWriter, LogError, LogReport, is_candump, open_log
from sbw_can.bus.secoc import SYNC_CYCLE_S, Sealer, Verifier
from sbw_can.bus.secured_inputs import InputGuard
from sbw_can.bus.wire import Layout
from sbw_can.diag.engine import MonitorEngine
from sbw_can.diag.feed import (
    N_OF,
    O_ALLOWB,
    O_EXC,
    O_RHO1,
    O_RHO2,
    O_RHO3,
    O_RHOB,
    O_SL1,
    O_SL3,
    O_SLB,
    O_SLC,
    O_T,
    O_THR1,
    O_THR2,
    O_THR3,
    O_THRB,
    O_V,
    Out,
)
from sbw_can.diag.inputs import InputSpec


class _Progress:
    """A progress bar (tqdm) on the bytes of the log, only on a terminal. The size of a
    compressed log's text is not known ahead, so its bar counts without a total."""

    def __init__(self, path: Path, enabled: bool) -> None:
        self.bar = None
        self._shown = 0
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            sized = is_candump(path) and not path.name.lower().endswith(".gz") and path.is_file()
            total = os.path.getsize(path) if sized else None
            self.bar = tqdm(total=total, unit="B", unit_scale=True, desc=path.name, file=sys.stderr)

    def update(self, report: LogReport) -> None:
        if self.bar is not None:
            self.bar.update(report.bytes_read - self._shown)
            self._shown = report.bytes_read
            self.bar.set_postfix(frames=report.frames, refresh=False)

    def close(self, report: LogReport) -> None:
        if self.bar is not None:
            self.update(report)
            self.bar.close()


@dataclass
class StatusTrace:
    """What a plot needs of the status frames of a replay, as arrays."""

    t_s: np.ndarray
    rho_deg: np.ndarray  # (n, 4) rho1', rho2', rho3' (deg) and the bicycle's rho_b' (deg/s)
    threshold_deg: np.ndarray  # (n, 4) their thresholds in force
    diagnosis: np.ndarray
    status: np.ndarray
    excitation_deg: np.ndarray  # E, the driver's filtered steering activity the thresholds grow with
    speed_m_s: np.ndarray  # the speed the core stepped with (NaN: no valid input)
    # (n, 4) the slow channel's offset estimates of rho_b (deg/s), rho3, rho1 (deg) and the
    # command's level its thresholds used (deg); zeros without one (firmware_model.drift)
    slow_deg: np.ndarray
    allowance_b_deg_s: np.ndarray  # the part of thr_b that is rho_b's model-error allowance

    def uncovered_rho_deg(self, margin: float) -> np.ndarray:
        """|rho_deg| less rho_b's model-error allowance over the fit's `margin`, floored at 0:
        the samples the scheduled line thr0 + g E is fitted above (as Trace.uncovered_abs)."""
        return less_allowance(np.abs(self.rho_deg), self.allowance_b_deg_s, margin)


class _Sink:
    """Writes the engine's status rows as candump lines, each DIAG_FaultStatus followed by
    its DIAG_Residuals, sealed as the live monitor seals them when given the link's
    sealer (with a sync frame first and every SYNC_CYCLE_S of the log's time); keeps
    the rows for a plot if asked."""

    def __init__(self, engine: MonitorEngine, output: Path | None, keep: bool, sealer: Sealer | None) -> None:
        self.engine, self.sealer = engine, sealer
        self.file = open(output, "wb") if output is not None else None
        self.writer: CandumpWriter | None = None
        cap = len(engine.out.f)
        ours = [engine.diag_id] if engine.residuals_id is None else [engine.diag_id, engine.residuals_id]
        self.per = len(ours)
        self.ids = np.tile(np.array(ours, dtype=np.int64), cap)
        self.t = np.zeros(self.per * cap)
        self.d = np.zeros((self.per * cap, 8), dtype=np.uint8)
        self.next_sync_s = -math.inf
        self.chunks: list[tuple[np.ndarray, np.ndarray]] | None = [] if keep else None
        self.channel: str | None = None  # of the log, for the status lines (can0 until known)

    def rows(self, n: int) -> None:
        out = self.engine.out
        if self.file is not None:
            self._write(out, n)
        if self.chunks is not None:
            self.chunks.append((out.f[:n].copy(), out.i[:n].copy()))

    def _write(self, out: Out, n: int) -> None:
        if self.writer is None:
            self.writer = CandumpWriter(self.file, self.channel or "can0", rows=len(self.ids))
        res = self.engine.residual_rows(n) if self.per == 2 else None
        t, k = out.f[:n, O_T], 0
        while k < n:
            j = n if self.sealer is None else self._seal(out, t, k, n)
            m = self.per * (j - k)
            for c in range(self.per):
                self.t[c : m : self.per] = t[k:j]
                self.d[c : m : self.per] = out.d[k:j] if c == 0 else res[k:j]
            self.writer.write(self.t, self.ids, self.d, m)
            k = j

    def _seal(self, out: Out, t: np.ndarray, k: int, n: int) -> int:
        """Seal rows k.. up to the next sync frame due (written first if due now); returns
        where the sealed rows end."""
        if t[k] >= self.next_sync_s:
            sync_id, data = self.sealer.sync_frame()
            self.writer.write(t[k : k + 1], np.array([sync_id]), np.frombuffer(data, np.uint8)[None], 1)
            self.next_sync_s = t[k] + SYNC_CYCLE_S
        due = np.flatnonzero(t[k:n] >= self.next_sync_s)
        j = k + int(due[0]) if len(due) else n
        self.sealer.seal(out.d[k:j])
        return j

    def trace(self) -> StatusTrace | None:
        if self.chunks is None:
            return None
        f = np.concatenate([c[0] for c in self.chunks]) if self.chunks else np.zeros((0, N_OF))
        i = np.concatenate([c[1] for c in self.chunks]) if self.chunks else np.zeros((0, 3), dtype=np.int64)
        rho, thr = f[:, [O_RHO1, O_RHO2, O_RHO3, O_RHOB]], f[:, [O_THR1, O_THR2, O_THR3, O_THRB]]
        slow = f[:, [O_SLB, O_SL3, O_SL1, O_SLC]]
        allow = f[:, O_ALLOWB]
        return StatusTrace(f[:, O_T], rho, thr, i[:, 1], i[:, 2], f[:, O_EXC], f[:, O_V], slow, allow)

    def close(self) -> None:
        if self.file is not None:
            self.file.close()


def _drain_to_sink(engine: MonitorEngine, sink: _Sink, fr: Frames, k: int, t_until: float = math.nan) -> None:
    for n in engine.feed_block(fr, k, t_until):
        sink.rows(n)


@dataclass
class ReplayReport(LogReport):
    """The reader's report and the replay's own wall time."""

    seconds: float = 0.0


def replay(
    path: Path,
    cal: fm.Calibration,
    layout: Layout,
    output: Path | None = None,
    channel: str | None = None,
    progress: bool = False,
    keep: bool = False,
    spec: InputSpec | None = None,
    sealer: Sealer | None = None,
    audit: tuple[Verifier, ...] = (),
    guard: InputGuard | None = None,
) -> tuple[MonitorEngine, ReplayReport, StatusTrace | None]:
    """Feed every frame of the log to a fresh engine (reading the bus as `spec` says, a
    vehicle profile's; default today's contract); write its status frames as a candump
    log (sealed by `sealer`, as live). With `keep`, the status frames come back as arrays
    (for a plot). `audit`: verifiers of the links whose recorded frames are checked
    (their `counts`); `guard`: the profile's secured inputs, verified before the engine
    reads them. Raises LogError when the log cannot be read at all."""
    path = Path(path)
    engine = MonitorEngine(cal, layout, sessions=True, spec=spec, guard=guard)
    reader = open_log(path, channel)
    sink = _Sink(engine, output, keep, sealer)
    bar = _Progress(path, progress)
    fr = Frames.empty(BLOCK_FRAMES)
    t0 = time.perf_counter()
    try:
        while k := reader.read(fr):
            if sink.channel is None:
                sink.channel = reader.report.channel
            _drain_to_sink(engine, sink, fr, k)
            for verifier in audit:
                verifier.check_block(fr.ids[:k], fr.data[:k], fr.dlen[:k])
            bar.update(reader.report)
        if engine.last_frame_t is not None:
            # The step that holds the last frame completes too (the one step in [last, last + T_s)).
            _drain_to_sink(engine, sink, engine.empty_block, 0, engine.last_frame_t + cal.T_s_s)
    finally:
        bar.close(reader.report)
        sink.close()
        reader.close()
    report = ReplayReport(**vars(reader.report), seconds=time.perf_counter() - t0)
    if report.frames == 0 and report.malformed_lines > 0 and not report.truncated:
        raise LogError(f"{path}: not a candump log (no frame in {report.malformed_lines} lines)")
    return engine, report, sink.trace()


def sessions(engine: MonitorEngine) -> list[dict]:
    """The log's sessions (split where the frames' clock jumped) that took steps, each with
    its first step, steps, diagnosis and detection time."""
    out: list[dict] = [{"start_time": None, "first_step": 0, "diagnosis": "NONE", "detection_time_s": None}]
    for tr in engine.transitions:
        if tr.what == "timebase":
            out.append(
                {"start_time": tr.t_s, "first_step": tr.step, "diagnosis": "NONE", "detection_time_s": None}
            )
        elif tr.what == "diagnosis":
            out[-1]["diagnosis"] = tr.new
            if tr.new != "NONE" and out[-1]["detection_time_s"] is None:
                out[-1]["detection_time_s"] = tr.t_s
    ends = [s["first_step"] for s in out[1:]] + [engine.stats.steps]
    for s, end in zip(out, ends, strict=True):
        s["steps"] = end - s["first_step"]
    return [s for s in out if s["steps"] > 0]


def summary(engine: MonitorEngine, report: ReplayReport) -> dict:
    """The replay's results; `diagnosis` is the first session's that found a fault."""
    first = engine.first_diagnosis
    parts = sessions(engine)
    return {
        "variant": engine.cal.variant,
        "frames": report.frames,
        "steps": engine.stats.steps,
        "diagnosis": next((p["diagnosis"] for p in parts if p["diagnosis"] != "NONE"), "NONE"),
        "detection_time_s": None if first is None else first.t_s,
        "detection_step": None if first is None else first.step,
        "slow": None if first is None else first.slow,  # drawn by the slow channel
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
        "sessions": parts,
        "truncated": report.truncated,
        "channel": report.channel,
        "seconds": round(report.seconds, 4),
        "frames_per_s": round(report.frames / report.seconds) if report.seconds > 0 else None,
    }

"""Prometheus metrics of the running monitor (issue 15, part 5).

The counts are the engine's own arrays, read when a scrape (or the textfile's writer)
asks: frames per message and receiver status, frames of other kinds, steps, invalid steps
by message and cause, clock events. The receive path does nothing for them. Per batch of
frames (not per frame) the loop adds what the arrays do not hold: the status frames sent
and failed, the steps by status and diagnosis, and one observation each of the
frame-to-status latency (the batch's last frame's kernel stamp to its status frames sent)
and of the step's compute time (the batch's engine call over its steps).

Names follow Prometheus' conventions: the `sbw_can_` prefix, `_total` counters, seconds.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

import firmware_model as fm
from sbw_can.bus import wire
from sbw_can.bus.codec import OTHER_KINDS, STATUSES
from sbw_can.diag.engine import MonitorEngine
from sbw_can.diag.feed import O_DIAG, O_STATUS

if TYPE_CHECKING:
    from sbw_can.bus.secoc import Sealer
    from sbw_can.diag.supervisor import Supervisor

# frame to status frame: the monitor's budget is a step (5 ms); the guest's tail is 100 ms
LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.01, 0.02, 0.05, 0.1, 0.5)
STEP_BUCKETS_S = (1e-6, 2e-6, 5e-6, 1e-5, 2e-5, 5e-5, 1e-4, 1e-3)
TEXTFILE_EVERY_S = 15.0  # node-exporter reads its directory at each scrape (15 s typical)
log = logging.getLogger("sbw_can.diag.daemon")


def _prometheus():
    try:
        import prometheus_client
    except ImportError as exc:
        raise ValueError(
            "metrics need the prometheus-client package: pip install 'sbw-can[metrics]'"
        ) from exc
    return prometheus_client


class Exporter:
    """A registry with this collector in it, served on localhost or written to a textfile."""

    def __init__(self) -> None:
        self.registry = _prometheus().CollectorRegistry()
        self._next_textfile = 0.0
        self._textfile_failing = False

    def serve(self, port: int) -> None:
        """The /metrics endpoint on 127.0.0.1:port (a thread of prometheus_client's)."""
        _prometheus().start_http_server(port, addr="127.0.0.1", registry=self.registry)

    def write_textfile(self, path: Path, force: bool = False, strict: bool = False) -> None:
        """The metrics into `path` for node-exporter's textfile collector (atomic: a
        temporary file renamed), at most every TEXTFILE_EVERY_S unless `force`. OSError
        only if `strict` (the start-up's check); otherwise a failed write is logged once
        per episode and the daemon goes on: metrics never stop its work."""
        now = time.monotonic()
        if not (force or now >= self._next_textfile):
            return
        self._next_textfile = now + TEXTFILE_EVERY_S
        try:
            _prometheus().write_to_textfile(str(path), self.registry)
            self._textfile_failing = False
        except OSError as exc:
            if strict:
                raise
            if not self._textfile_failing:
                log.warning("metrics not written to %s: %s (the daemon goes on)", path, exc.strerror or exc)
            self._textfile_failing = True


class MonitorMetrics(Exporter):
    """A Prometheus collector over one engine, and the per-batch figures beside it."""

    def __init__(self, engine: MonitorEngine, sealer: Sealer | None = None) -> None:
        super().__init__()
        pc = _prometheus()
        self.engine, self.sealer = engine, sealer
        self.sent = self.send_failed = 0
        self.by_status = np.zeros(max(int(s) for s in fm.Status) + 1, dtype=np.int64)
        self.by_diagnosis = np.zeros(max(int(d) for d in fm.Diagnosis) + 1, dtype=np.int64)
        self.latency = pc.Histogram(
            "sbw_can_frame_to_status_seconds", "Last input frame of a batch to its status frames",
            buckets=LATENCY_BUCKETS_S, registry=self.registry,
        )  # fmt: skip
        self.step_time = pc.Histogram(
            "sbw_can_step_seconds", "Engine time per step, one observation per batch",
            buckets=STEP_BUCKETS_S, registry=self.registry,
        )  # fmt: skip
        self.registry.register(self)

    def batch(self, rows: int, sent: int, failed: int, t_last_frame: float, compute_s: float) -> None:
        """After a batch's status frames went out: `rows` steps, of which `sent` sent."""
        self.sent += sent
        self.send_failed += failed
        if rows:
            out = self.engine.out.i[:rows]
            self.by_status += np.bincount(out[:, O_STATUS], minlength=self.by_status.size)[
                : self.by_status.size
            ]
            self.by_diagnosis += np.bincount(out[:, O_DIAG], minlength=self.by_diagnosis.size)[
                : self.by_diagnosis.size
            ]
            self.step_time.observe(compute_s / rows)
            if t_last_frame == t_last_frame:  # not NaN: a batch with frames
                self.latency.observe(max(time.time() - t_last_frame, 0.0))

    def collect(self) -> Iterator:
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

        eng, lay = self.engine, self.engine.layout
        rx = eng.rx
        frames = CounterMetricFamily("sbw_can_frames_received", "Input frames by message and receiver status",
                                     labels=("message", "status"))  # fmt: skip
        for m, name in enumerate(lay.names):
            if rx.rx_i[m, wire.RX_WANTED]:
                for code, st in enumerate(STATUSES[: wire.N_STATUS]):
                    if code not in (wire.NO_NEW_DATA, wire.STALE, wire.NOT_VALID):  # a frame's verdicts
                        frames.add_metric((name, st.value), int(rx.rx_i[m, wire.RX_COUNTS + code]))
        yield frames
        other = CounterMetricFamily("sbw_can_frames_ignored", "Frames not checked, by kind", labels=("kind",))
        for kind, k in zip(OTHER_KINDS, rx.other.tolist(), strict=True):
            other.add_metric((kind,), k)
        yield other
        stats = eng.stats
        yield CounterMetricFamily("sbw_can_steps", "Core steps", value=stats.steps)
        steps = CounterMetricFamily(
            "sbw_can_steps_by_status", "Steps by the core's status", labels=("status",)
        )
        for s in fm.Status:
            steps.add_metric((s.name,), int(self.by_status[int(s)]))
        yield steps
        diag = CounterMetricFamily(
            "sbw_can_steps_by_diagnosis", "Steps by the latched diagnosis", labels=("diagnosis",)
        )
        for d in fm.Diagnosis:
            diag.add_metric((d.name,), int(self.by_diagnosis[int(d)]))
        yield diag
        invalid = CounterMetricFamily(
            "sbw_can_steps_input_invalid",
            "Steps with an invalid input, by message and cause",
            labels=("message", "cause"),
        )
        for key, k in sorted(stats.invalid_steps.items()):
            message, _, cause = key.partition(".")
            invalid.add_metric((message, cause), k)
        yield invalid
        clock = CounterMetricFamily("sbw_can_clock_events", "Frame clock events", labels=("kind",))
        for kind, k in (
            ("backwards", stats.time_backwards),
            ("jump", stats.time_jumps),
            ("bad", stats.bad_timestamps),
        ):
            clock.add_metric((kind,), k)
        yield clock
        yield CounterMetricFamily(
            "sbw_can_status_frames_sent", "DIAG_FaultStatus frames sent", value=self.sent
        )
        yield CounterMetricFamily("sbw_can_status_frames_send_failed", "DIAG_FaultStatus sends that failed",
                                  value=self.send_failed)  # fmt: skip
        if self.sealer is not None:
            yield CounterMetricFamily("sbw_can_frames_sealed", "Status frames authenticated",
                                      value=self.sealer.sealed)  # fmt: skip
        if eng.guard is not None:  # a profile's secured inputs ([auth])
            verdicts = CounterMetricFamily("sbw_can_input_auth_verdicts", "Secured input frames by verdict",
                                           labels=("message", "verdict"))  # fmt: skip
            for message, counts in eng.guard.counts().items():
                for verdict, k in counts.items():
                    verdicts.add_metric((message, verdict), k)
            yield verdicts
        moves = CounterMetricFamily("sbw_can_transitions", "Transitions of the monitor", labels=("what",))
        for what in ("status", "diagnosis", "timebase"):
            moves.add_metric((what,), sum(tr.what == what for tr in eng.transitions))
        yield moves
        now = GaugeMetricFamily("sbw_can_diagnosis", "The latched diagnosis (1 for the one in force)",
                                labels=("diagnosis",))  # fmt: skip
        latched = next((tr.new for tr in reversed(eng.transitions) if tr.what == "diagnosis"), "NONE")
        for d in fm.Diagnosis:
            now.add_metric((d.name,), 1.0 if d.name == latched else 0.0)
        yield now


class SupervisorMetrics(Exporter):
    """A Prometheus collector over the supervisor: its mode and mode changes, the status
    frames by E2E status, and the monitor link's verdicts, read at the scrape."""

    def __init__(self, supervisor: Supervisor) -> None:
        super().__init__()
        self.supervisor = supervisor
        self.registry.register(self)

    def collect(self) -> Iterator:
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

        from sbw_can.bus.secoc import Verdict
        from sbw_can.diag.supervisor import Mode

        sup, logic = self.supervisor, self.supervisor.logic
        mode = GaugeMetricFamily("sbw_can_supervisor_mode", "The mode in force (1 for it)", labels=("mode",))
        for m in Mode:
            mode.add_metric((m.name,), 1.0 if m is logic.mode else 0.0)
        yield mode
        changes = CounterMetricFamily("sbw_can_supervisor_mode_changes", "Mode changes, by the mode entered",
                                      labels=("mode",))  # fmt: skip
        for m in Mode:
            changes.add_metric((m.name,), sum(c.new is m for c in logic.changes))
        yield changes
        frames = CounterMetricFamily("sbw_can_supervisor_frames_received", "Frames by receiver status",
                                     labels=("status",))  # fmt: skip
        for status, k in sorted(sup.rx.counts.items()):
            frames.add_metric((status,), k)
        yield frames
        if sup.verifier is not None:
            auth = CounterMetricFamily("sbw_can_auth_verdicts", "DIAG link frames by verdict",
                                       labels=("verdict",))  # fmt: skip
            for v in Verdict:
                auth.add_metric((v.value,), sup.verifier.counts[v])
            yield auth
        yield CounterMetricFamily("sbw_can_auth_failures", "Status frames failing authentication",
                                  value=logic.auth_failures)  # fmt: skip
        yield CounterMetricFamily("sbw_can_state_frames_sent", "SUP_State frames sent", value=sup.sent)

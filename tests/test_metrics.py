"""Prometheus metrics of the monitor (issue 15, part 5): read from the engine's arrays, so
their figures are the engine's own; served on 127.0.0.1 and written as a textfile, both
in the exposition format prometheus_client's own parser reads back."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
import uuid

import can
import pytest
from prometheus_client.parser import text_string_to_metric_families

import firmware_model as fm
from sbw_can.diag.daemon import run_monitor
from sbw_can.diag.engine import MonitorEngine
from sbw_can.diag.metrics import MonitorMetrics
from sbw_can.sim.emulator import frames_from, send_live
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements

SBW = [sys.executable, "-m", "sbw_can"]


def samples(text: str) -> dict[tuple[str, tuple], float]:
    """(sample name, sorted labels) -> value of an exposition text."""
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for fam in text_string_to_metric_families(text)
        for s in fam.samples
    }


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_live_run_s_metrics_are_the_engine_s_counts(cal, layout, ids, tmp_path):
    """A yaw-rate fault sent on a virtual bus to the running loop: the frames per message,
    the steps, the status frames and the latched diagnosis as the engine counted them, over
    HTTP and in the textfile alike."""
    channel = f"metrics-{uuid.uuid4().hex[:6]}"
    emu, mon = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    engine = MonitorEngine(cal, layout)
    metrics = MonitorMetrics(engine)
    port = free_port()
    metrics.serve(port)
    stop = threading.Event()
    th = threading.Thread(target=run_monitor, args=(mon, engine, stop), kwargs={"metrics": metrics})
    th.start()
    sc = Scenario(fault="yaw-rate-bias", onset_s=1.5, duration_s=2.5, seed=4)
    frames = list(frames_from(measurements(sc, cal.T_s_s), layout, cal.T_s_s))
    send_live(emu, frames)
    time.sleep(0.2)
    stop.set()
    th.join()
    for b in (emu, mon):
        b.shutdown()
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    got = samples(text)
    actuator = sum(f.arbitration_id == ids.actuator for f in frames)
    assert got[("sbw_can_frames_received_total", (("message", "SBW_Actuator"), ("status", "OK")))] == actuator
    assert got[("sbw_can_steps_total", ())] == engine.stats.steps > 2.0 / cal.T_s_s
    by_status = sum(v for (name, _), v in got.items() if name == "sbw_can_steps_by_status_total")
    assert by_status == engine.stats.steps
    sent = got[("sbw_can_status_frames_sent_total", ())]
    assert sent >= engine.stats.steps and got[("sbw_can_status_frames_send_failed_total", ())] == 0
    assert engine.state.diagnosis is fm.Diagnosis.YAW_RATE_SENSOR
    assert got[("sbw_can_diagnosis", (("diagnosis", "YAW_RATE_SENSOR"),))] == 1.0
    assert got[("sbw_can_diagnosis", (("diagnosis", "NONE"),))] == 0.0
    assert got[("sbw_can_steps_by_diagnosis_total", (("diagnosis", "YAW_RATE_SENSOR"),))] > 0
    assert got[("sbw_can_transitions_total", (("what", "diagnosis"),))] == 1
    assert got[("sbw_can_frame_to_status_seconds_count", ())] > 0
    assert got[("sbw_can_step_seconds_count", ())] > 0
    path = tmp_path / "sbw-can.prom"
    metrics.write_textfile(path, force=True)
    from_file = samples(path.read_text())
    assert from_file[("sbw_can_steps_total", ())] == engine.stats.steps


@pytest.fixture
def monitor_with(tmp_path):
    procs = []

    def start(*args):
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(str(tmp_path / f"notify-{len(procs)}.sock"))
        sock.settimeout(60.0)
        env = {**os.environ, "NOTIFY_SOCKET": sock.getsockname()}
        proc = subprocess.Popen([*SBW, "monitor", "-i", "virtual", "-c", "metrics-cli", *args],
                                stderr=subprocess.PIPE, text=True, env=env)  # fmt: skip
        procs.append(proc)
        assert sock.recv(64) == b"READY=1"
        return proc

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()


def test_the_monitor_serves_metrics_on_localhost_and_writes_the_textfile(monitor_with, tmp_path):
    """`sbw-can monitor --metrics-port P --metrics-textfile F` as a user runs it: GET
    /metrics answers on 127.0.0.1 (the monitor announces itself before any input, so status
    frames are counted), and F holds the metrics after SIGTERM."""
    port, path = free_port(), tmp_path / "sbw-can.prom"
    mon = monitor_with("--metrics-port", str(port), "--metrics-textfile", str(path))
    time.sleep(0.5)
    got = samples(urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode())
    assert got[("sbw_can_status_frames_sent_total", ())] > 0
    assert got[("sbw_can_steps_total", ())] == 0  # no input yet: announced, not stepped
    mon.send_signal(signal.SIGTERM)
    assert mon.wait(timeout=30) == 0
    assert samples(path.read_text())[("sbw_can_status_frames_sent_total", ())] > 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("--metrics-textfile", "metrics.txt"), "node-exporter reads only *.prom"),
        (("--metrics-port", "70000"), "a TCP port is 1-65535"),
        (("--metrics-textfile", "/nonexistent/dir/m.prom"), "--metrics-textfile"),
    ],
)
def test_bad_metrics_options_are_clear_errors(args, message):
    out = subprocess.run([*SBW, "monitor", "-i", "virtual", "-c", "x", *args], capture_output=True, text=True,
                         timeout=120)  # fmt: skip
    assert out.returncode == 2 and message in out.stderr, out.stderr


def test_a_textfile_that_cannot_be_written_never_stops_the_monitor(cal, layout, tmp_path, caplog):
    """The directory gone while running: one warning for the episode, no exception; at
    start-up (strict) the same failure is the clear error the command reports."""
    import logging
    import shutil

    metrics = MonitorMetrics(MonitorEngine(cal, layout))
    where = tmp_path / "node-exporter"
    where.mkdir()
    metrics.write_textfile(where / "sbw-can.prom", force=True, strict=True)
    shutil.rmtree(where)
    with caplog.at_level(logging.WARNING):
        for _ in range(3):
            metrics.write_textfile(where / "sbw-can.prom", force=True)
    assert sum("metrics not written" in r.getMessage() for r in caplog.records) == 1
    with pytest.raises(OSError):
        metrics.write_textfile(where / "sbw-can.prom", force=True, strict=True)

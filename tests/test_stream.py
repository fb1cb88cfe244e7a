"""A run in pieces is the run whole: the emulator streams long runs with flat memory."""

import json
import math
import subprocess
import sys
from dataclasses import fields

import numpy as np
import pytest

from sbw_can.sim.emulator import frame_arrays, frames_ahead, frames_from, write_log
from sbw_can.sim.maneuvers import RoadWheelCommand
from sbw_can.sim.params import load_vehicle
from sbw_can.sim.scenario import Measurements, Scenario
from sbw_can.sim.simulate import measurements
from sbw_can.sim.stream import PlantStream

FAULTY = Scenario(fault="yaw-rate-bias", onset_s=3.0, duration_s=7.3, seed=5, maneuver="lane-change")


def joined(pieces: list[Measurements]) -> Measurements:
    return Measurements(
        **{f.name: np.concatenate([getattr(p, f.name) for p in pieces]) for f in fields(Measurements)}
    )


def assert_same(a: Measurements, b: Measurements) -> None:
    for f in fields(Measurements):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert x.shape == y.shape and np.array_equal(x, y, equal_nan=True), f.name  # NaN: unknown


@pytest.mark.parametrize("piece_steps", [4, 20, 200, 1000])
def test_any_split_of_a_run_gives_the_same_samples(cal, piece_steps):
    """Bit for bit: the plant's state, the driver's filter and each noise source's
    generator carry over; 7.3 s is no whole number of pieces, the last one is shorter."""
    whole = measurements(FAULTY, cal.T_s_s)
    pieces = list(PlantStream(FAULTY, cal.T_s_s).pieces(piece_steps))
    assert len(pieces) == math.ceil(whole.t_s.shape[0] / max(piece_steps, 4))
    assert_same(joined(pieces), whole)


def test_a_piece_may_not_split_a_message_cycle(cal):
    run = PlantStream(FAULTY, cal.T_s_s)  # ESC_Speed every 4 steps
    with pytest.raises(ValueError, match="splits a message cycle"):
        run.take(6)


def test_a_run_begins_the_same_whatever_its_length(cal):
    short = measurements(Scenario(duration_s=5.0, seed=3), cal.T_s_s)
    long = measurements(Scenario(duration_s=20.0, seed=3), cal.T_s_s)
    n = short.t_s.shape[0]
    assert_same(short, Measurements(**{f.name: getattr(long, f.name)[:n] for f in fields(Measurements)}))


def test_the_drivers_correction_has_its_stated_rms():
    """0.1 deg rms by the filter's stationary gain (sum of its impulse response squared):
    a straight run's command is the correction alone; over 600 s of a 1 Hz process the
    sample rms is within a few per cent of it."""
    cmd = RoadWheelCommand("straight", load_vehicle(), 20.0, 0.001, np.random.default_rng(1))
    corr_deg = np.degrees(np.concatenate([cmd.take(100_000) for _ in range(6)]))
    assert np.sqrt(np.mean(corr_deg[5000:] ** 2)) == pytest.approx(0.1, rel=0.08)


def test_a_log_written_in_pieces_is_the_log_whole(cal, layout, tmp_path):
    """Times, alive counters (each message's continuing across pieces) and CRCs alike."""
    whole, pieces = tmp_path / "whole.log", tmp_path / "pieces.log"
    n = write_log(measurements(FAULTY, cal.T_s_s), layout, cal.T_s_s, whole)
    assert write_log(PlantStream(FAULTY, cal.T_s_s).pieces(24), layout, cal.T_s_s, pieces) == n
    assert pieces.read_bytes() == whole.read_bytes()
    out = subprocess.run(
        [sys.executable, "-m", "sbw_can", "replay", str(pieces), "--json"], capture_output=True, text=True
    )
    summary = json.loads(out.stdout)
    assert summary["e2e_errors"] == 0 and summary["diagnosis"] == "YAW_RATE_SENSOR"


def test_frames_ahead_hands_over_every_frame_in_order(cal, layout):
    import threading

    stop = threading.Event()
    ahead = list(frames_ahead(PlantStream(FAULTY, cal.T_s_s).pieces(40), layout, cal.T_s_s, stop, depth=2))
    assert ahead == list(frames_from(measurements(FAULTY, cal.T_s_s), layout, cal.T_s_s))


def test_frames_ahead_raises_the_producers_error_in_the_consumer(cal, layout):
    import threading

    def pieces():
        yield measurements(Scenario(duration_s=0.5), cal.T_s_s)
        raise RuntimeError("plant failed")

    frames = frames_ahead(pieces(), layout, cal.T_s_s, threading.Event())
    with pytest.raises(RuntimeError, match="plant failed"):
        for _ in frames:
            pass


def test_frame_arrays_of_a_piece_number_its_steps_from_its_time(cal, layout):
    whole = measurements(FAULTY, cal.T_s_s)
    t, ids, data, _ = frame_arrays(whole, layout, cal.T_s_s)
    piece = Measurements(**{f.name: getattr(whole, f.name)[400:800] for f in fields(Measurements)})
    tp, idp, datap, _ = frame_arrays(piece, layout, cal.T_s_s)
    inside = (t >= 2.0 - 1e-9) & (t < 4.0 - 1e-9)
    assert np.array_equal(tp, t[inside]) and np.array_equal(idp, ids[inside])
    assert np.array_equal(datap, data[inside])


def peak_rss_kb(*args: str) -> int:
    code = (
        "import resource, runpy, sys; sys.argv = ['sbw-can', *sys.argv[1:]]\n"
        "try:\n    runpy.run_module('sbw_can', run_name='__main__')\n"
        "except SystemExit as e:\n    assert not e.code, e.code\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr
    return int(out.stdout.split()[-1])


def test_the_emulator_streams_a_long_run_with_flat_memory(tmp_path):
    """An hour of bus time (1.62 M frames, 60x the minute) in the minute's memory; the
    log reads back whole."""
    minute = peak_rss_kb("emulate", "--duration", "60", "--output", str(tmp_path / "m.log"))
    hour = peak_rss_kb("emulate", "--duration", "3600", "--output", str(tmp_path / "h.log"))
    assert hour - minute < 30_000, (minute, hour)
    with open(tmp_path / "h.log", "rb") as log:
        lines = log.readlines()
    n, last = len(lines), lines[-1]
    assert n == 3600 * 450 and last.startswith(b"(3599.995000) vcan0 ")


def test_the_emulator_refuses_a_log_the_disk_cannot_hold(tmp_path):
    args = ["emulate", "--duration", "1e9", "--output", str(tmp_path / "x.log")]
    out = subprocess.run([sys.executable, "-m", "sbw_can", *args], capture_output=True, text=True)
    assert out.returncode == 2 and "GiB free" in out.stderr and "Traceback" not in out.stderr
    assert list(tmp_path.iterdir()) == []

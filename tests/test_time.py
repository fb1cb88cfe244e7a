"""The frames' clock steps (issue 11): SocketCAN stamps frames with the realtime clock,
which NTP or GNSS step after boot, and logs of several sessions run end to end."""

import pytest

from sbw_can.bus.frames import Frames
from sbw_can.bus.logs import BLOCK_FRAMES, CandumpReader
from sbw_can.diag.engine import MonitorEngine
from sbw_can.diag.replay import replay, summary
from sbw_can.sim.emulator import write_log
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements

ONSET_S = 3.0
DETECT_S = ONSET_S + 0.0075  # the clean log's detection of this scenario (the bicycle's yaw residual)


@pytest.fixture(scope="module")
def yaw_log(tmp_path_factory, cal, layout):
    path = tmp_path_factory.mktemp("time") / "y.log"
    sc = Scenario(fault="yaw-rate-bias", onset_s=ONSET_S, duration_s=6.0, seed=0)
    write_log(measurements(sc, cal.T_s_s), layout, cal.T_s_s, path)
    return path


def live(cal, layout, path):
    """A live monitor's engine (no new sessions) over the frames of a log."""
    eng = MonitorEngine(cal, layout)
    reader = CandumpReader(path)
    fr = Frames.empty(BLOCK_FRAMES)
    while k := reader.read(fr):
        for _ in eng.feed_block(fr, k):
            pass
    reader.close()
    return eng


EPOCH_S = 1_700_000_000.0  # a realtime clock's frames; candump has no negative times


def stepped(src, dst, at_s, by_s):
    """The log on the realtime clock, stepped by `by_s` from its time `at_s` on."""
    lines = src.read_text().splitlines(keepends=True)
    out = []
    for line in lines:
        t = float(line[1 : line.index(")")])
        out.append(f"({EPOCH_S + t + (by_s if t >= at_s else 0.0):.6f}){line[line.index(')') + 1 :]}")
    dst.write_text("".join(out))
    return dst


def test_the_clean_log_detects_at_the_reference_time(cal, layout, yaw_log):
    eng, _, _ = replay(yaw_log, cal, layout)
    assert eng.first_diagnosis.t_s == pytest.approx(DETECT_S, abs=1e-9)


def test_sessions_end_to_end_are_each_diagnosed(cal, layout, yaw_log, tmp_path):
    """`cat y.log y.log`: the second session's clock restarts 6 s back. Before, its steps
    were all INPUT_INVALID (one timestamp) and its fault missed; now each session is
    diagnosed at its own onset, with one step per actuator frame."""
    both = tmp_path / "yy.log"
    both.write_text(yaw_log.read_text() * 2)
    eng, rep, _ = replay(both, cal, layout)
    s = summary(eng, rep)
    assert s["steps"] == pytest.approx(2 * 6.0 / cal.T_s_s, abs=2)
    assert [x["steps"] for x in s["sessions"]] == pytest.approx([6.0 / cal.T_s_s] * 2, abs=2)
    assert [x["diagnosis"] for x in s["sessions"]] == ["YAW_RATE_SENSOR"] * 2
    assert [x["detection_time_s"] for x in s["sessions"]] == pytest.approx([DETECT_S] * 2, abs=1e-9)
    assert s["time_jumps"] == 1 and s["sessions"][1]["start_time"] == 0.0
    invalid = sum(v for k, v in eng.stats.invalid_steps.items())
    assert invalid <= 4  # the steps at the seam, not a session


@pytest.mark.parametrize("by_s", [-100.0, 100.0])
def test_a_live_clock_stepped_by_100s_keeps_diagnosing(cal, layout, yaw_log, tmp_path, by_s):
    """The realtime clock steps by 100 s at 2 s, before the fault at 3 s: the live engine
    re-anchors its grid and diagnoses the fault at the stepped clock's onset."""
    eng = live(cal, layout, stepped(yaw_log, tmp_path / "step.log", 2.0, by_s))
    assert eng.state.diagnosis.name == "YAW_RATE_SENSOR"
    assert eng.first_diagnosis.t_s == pytest.approx(EPOCH_S + DETECT_S + by_s, abs=0.010)
    assert eng.stats.time_jumps == 1
    assert eng.stats.steps == pytest.approx(6.0 / cal.T_s_s, abs=2)


def test_a_live_clock_step_keeps_a_latched_diagnosis(cal, layout, yaw_log, tmp_path):
    """Live, a clock step is no new session: the fault found before it stays latched."""
    eng = live(cal, layout, stepped(yaw_log, tmp_path / "late-step.log", 4.0, -100.0))
    assert eng.state.diagnosis.name == "YAW_RATE_SENSOR"
    assert eng.first_diagnosis.t_s == pytest.approx(EPOCH_S + DETECT_S, abs=1e-6)

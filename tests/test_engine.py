"""The monitor engine on frames: same answer as the simulation; bad input flagged, never fatal."""

import inspect
import itertools
import math
import threading
import time
import uuid

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import firmware_model as fm
from sbw_can.bus.codec import Transmitter
from sbw_can.bus.contract import load_contract
from sbw_can.diag.daemon import run_monitor
from sbw_can.diag.engine import MonitorEngine
from sbw_can.sim.emulator import Frame, frames_from, send_live
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import measurements, run_scenario

# For the strategies, which are built before any fixture: the ids of three inputs.
INPUT_IDS = [load_contract().message(name).frame_id for name in ("SBW_Actuator", "ESC_Yaw", "ESC_Speed")]


@pytest.fixture(scope="module")
def clean_frames(layout, cal):
    return list(frames_from(measurements(Scenario(duration_s=4.0, seed=2), cal.T_s_s), layout, cal.T_s_s))


def run(cal, layout, frames):
    eng = MonitorEngine(cal, layout)
    out = []
    for f in frames:
        out += eng.feed(f.t_s, f.arbitration_id, f.data)
    out += eng.advance_to(frames[-1].t_s + 1e-3)
    return eng, out


@pytest.mark.parametrize("fault", ["steer-angle-bias", "yaw-rate-bias"])
def test_bus_path_diagnoses_like_the_simulation(cal, contract, fault, layout):
    sc = Scenario(fault=fault, onset_s=2.5, duration_s=3.5, seed=7)
    sim = run_scenario(sc, cal)
    k_sim = int(np.flatnonzero(sim.trace.diagnosis != 0)[0])
    eng, out = run(cal, layout, list(frames_from(sim.meas, layout, cal.T_s_s)))
    first = eng.first_diagnosis
    assert first is not None and first.diagnosis.name == sim.summary()["diagnosis"]
    assert abs(first.step - k_sim) <= 1
    assert [f.step for f in out] == list(range(len(out)))  # one status frame per step, none skipped


def test_clean_stream_is_all_ok(cal, layout, clean_frames):
    eng, out = run(cal, layout, clean_frames)
    assert eng.rx.counts["OK"] == len(clean_frames) and eng.rx.e2e_errors == 0
    assert {f.status for f in out[200:]} == {fm.Status.ACTIVE}
    assert all(f.diagnosis is fm.Diagnosis.NONE for f in out)
    assert len(out) == pytest.approx(4.0 / cal.T_s_s, abs=1)


def inject(frames, t, frame):
    """Insert `frame` just after time t."""
    k = next(i for i, f in enumerate(frames) if f.t_s > t)
    return [*frames[:k], frame, *frames[k:]]


def status_after(out, t, n=3):
    return [f.status for f in out if f.t_s > t][:n]


def test_corrupted_crc_flags_the_step_and_no_diagnosis(cal, layout, ids, clean_frames):
    victim = next(f for f in clean_frames if f.t_s >= 2.0 and f.arbitration_id == ids.actuator)
    bad = bytearray(victim.data)
    bad[2] ^= 0x40
    frames = [Frame(f.t_s, f.arbitration_id, bytes(bad)) if f is victim else f for f in clean_frames]
    eng, out = run(cal, layout, frames)
    assert eng.rx.counts["WRONG_CRC"] == 1
    assert status_after(out, victim.t_s, 1) == [fm.Status.INPUT_INVALID]
    assert eng.stats.invalid_steps["SBW_Actuator.WRONG_CRC"] == 1
    assert all(f.diagnosis is fm.Diagnosis.NONE for f in out)


def test_repeated_counter_is_ignored_not_invalid(cal, layout, ids, clean_frames):
    victim = next(f for f in clean_frames if f.t_s >= 2.0 and f.arbitration_id == ids.yaw)
    frames = inject(clean_frames, victim.t_s, Frame(victim.t_s + 1e-4, victim.arbitration_id, victim.data))
    eng, out = run(cal, layout, frames)
    assert eng.rx.counts["REPEATED"] == 1
    assert fm.Status.INPUT_INVALID not in {f.status for f in out}
    assert all(f.diagnosis is fm.Diagnosis.NONE for f in out)


def test_wrong_dlc_and_unknown_id_are_counted(cal, layout, ids, clean_frames):
    victim = next(f for f in clean_frames if f.t_s >= 2.0 and f.arbitration_id == ids.actuator)
    frames = [Frame(f.t_s, f.arbitration_id, f.data[:6]) if f is victim else f for f in clean_frames]
    frames = inject(frames, 2.5, Frame(2.5001, 0x321, b"\x01\x02"))
    eng, out = run(cal, layout, frames)
    assert eng.rx.counts["WRONG_DLC"] == 1 and eng.rx.counts["unknown_id"] == 1
    assert status_after(out, victim.t_s, 1) == [fm.Status.INPUT_INVALID]
    assert all(f.diagnosis is fm.Diagnosis.NONE for f in out)


def test_100ms_gap_times_out_inputs_then_recovers(cal, layout, clean_frames):
    frames = [f for f in clean_frames if not (2.0 <= f.t_s < 2.1)]
    eng, out = run(cal, layout, frames)
    during = [f for f in out if 2.06 < f.t_s < 2.1]
    assert during and all(f.status is fm.Status.INPUT_INVALID for f in during)
    assert eng.stats.invalid_steps["SBW_Actuator.NO_NEW_DATA"] > 0
    after = [f.status for f in out if f.t_s > 2.1 and f.status is not fm.Status.INPUT_INVALID]
    assert after[0] is fm.Status.INIT and after[-1] is fm.Status.ACTIVE  # re-initialised, 1 s warm-up
    assert all(f.diagnosis is fm.Diagnosis.NONE for f in out)
    assert len(out) == pytest.approx(4.0 / cal.T_s_s, abs=1)  # steps kept running through the gap


def test_timestamps_backwards_and_jumps(cal, layout, clean_frames):
    frames = list(clean_frames)
    frames.insert(300, Frame(frames[300].t_s - 0.5, frames[300].arbitration_id, frames[300].data))
    late = [Frame(f.t_s + 3600.0, f.arbitration_id, f.data) for f in clean_frames[:400]]
    eng, out = run(cal, layout, frames + late)
    assert eng.stats.time_backwards == 1 and eng.stats.time_jumps == 1
    assert len(out) < 2 * 4.0 / cal.T_s_s  # the hour was not stepped through
    ts = [f.t_s for f in out]
    assert all(b > a for a, b in itertools.pairwise(ts))


def test_non_finite_timestamp_is_counted(cal, layout, ids, clean_frames):
    eng = MonitorEngine(cal, layout)
    assert eng.feed(math.nan, ids.actuator, clean_frames[0].data) == []
    assert eng.stats.bad_timestamps == 1


def random_frames(rng: np.random.Generator, ids, n: int, t0: float, t1: float) -> list[tuple]:
    """n random frames between t0 and t1: ids biased to the contract's, any DLC, any data."""
    ours = np.array([ids.actuator, ids.driver, ids.yaw, ids.speed, ids.diag, ids.sup])
    ts = np.sort(rng.uniform(t0, t1, n))
    out = []
    for t in ts:
        ext = bool(rng.random() < 0.1)
        arb = (
            int(rng.choice(ours))
            if rng.random() < 0.5
            else int(rng.integers(0, 0x1FFFFFFF if ext else 0x800))
        )
        data = rng.integers(0, 256, int(rng.integers(0, 9)), dtype=np.uint8).tobytes()
        out.append((float(t), arb, data, ext, bool(rng.random() < 0.05)))
    return out


def merge_and_run(cal, layout, clean, extra):
    eng = MonitorEngine(cal, layout)
    out = []
    i = 0
    for f in clean:
        while i < len(extra) and extra[i][0] < f.t_s:
            ts, arb, data, ext, rtr = extra[i]
            out += eng.feed(ts, arb, data, is_extended=ext, is_remote=rtr)
            i += 1
        out += eng.feed(f.t_s, f.arbitration_id, f.data)
    return eng, out


def check_survived(eng, out, clean):
    assert [f.step for f in out] == list(range(len(out)))  # one status frame per step, none skipped
    assert all(f.status in fm.Status for f in out)
    # No diagnosis, unless a random frame passed E2E: CRC-8 lets about 1 in 256 through,
    # and such a frame carries arbitrary values (the residual risk of Profile 1).
    if eng.rx.counts["OK"] <= len(clean):
        assert all(f.diagnosis is fm.Diagnosis.NONE for f in out)


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.integers(0, 2**32 - 1))
def test_survives_10000_random_frames_among_real_traffic(cal, layout, ids, clean_frames, seed):
    """5 x 2000 random frames merged into a real 4 s stream."""
    extra = random_frames(np.random.default_rng(seed), ids, 2000, 0.5, 3.9)
    eng, out = merge_and_run(cal, layout, clean_frames, extra)
    check_survived(eng, out, clean_frames)
    assert eng.rx.counts["unknown_id"] + eng.rx.counts["other_contract_id"] > 0


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(
        st.tuples(
            st.floats(0.5, 3.9),
            st.integers(0, 0x7FF) | st.sampled_from(INPUT_IDS),
            st.binary(max_size=8),
            st.booleans(),
            st.booleans(),
        ),
        max_size=60,
    )
)
def test_survives_crafted_frames(cal, layout, clean_frames, extra):
    eng, out = merge_and_run(cal, layout, clean_frames, sorted(extra))
    check_survived(eng, out, clean_frames)


def test_bad_frames_through_a_virtual_bus_and_run_monitor(cal, layout, ids):
    """The same bad frames sent on a python-can virtual bus to the running monitor loop."""
    channel = f"bad-{uuid.uuid4().hex[:6]}"
    emu, mon, rogue = (can.Bus(interface="virtual", channel=channel) for _ in range(3))
    engine = MonitorEngine(cal, layout)
    stop = threading.Event()
    th = threading.Thread(target=run_monitor, args=(mon, engine, stop))
    th.start()
    frames = list(frames_from(measurements(Scenario(duration_s=2.5, seed=4), cal.T_s_s), layout, cal.T_s_s))
    # A rogue frame with a good CRC and an in-sequence counter is accepted (that is what
    # E2E Profile 1 can and cannot tell), so the repeated one carries the true speed.
    _, speed = Transmitter(layout).encode("ESC_Speed", {"VehicleSpeed": 6.5})

    def rogue_frames(frame: Frame, sent_at: float) -> None:
        if frame.t_s == 1.5 and frame.arbitration_id == ids.actuator:
            bad = bytearray(frame.data)
            bad[0] ^= 0x5A
            sends = [
                (ids.actuator, bytes(bad)),
                (ids.speed, speed),
                (ids.speed, speed),
                (ids.actuator, frame.data[:3]),
                (0x555, b"\x01"),  # not in the contract
            ]
            for arb, data in sends:
                rogue.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

    send_live(emu, frames, on_sent=rogue_frames)
    time.sleep(0.2)
    stop.set()
    th.join()
    for b in (emu, mon, rogue):
        b.shutdown()
    counts = engine.rx.counts
    assert counts["WRONG_CRC"] == 1 and counts["REPEATED"] >= 1 and counts["WRONG_DLC"] == 1
    assert counts["unknown_id"] == 1
    assert engine.stats.invalid_steps  # the steps after the bad frames were flagged
    assert engine.state.diagnosis is fm.Diagnosis.NONE
    assert engine.stats.steps >= 2.5 / cal.T_s_s - 2


def test_feed_takes_the_fields_of_the_records_in_their_order():
    """The compiled entry takes plain arrays (passing records from Python costs ~2 us a
    call); MonitorEngine flattens its records into that list, so the two orders must agree."""
    from sbw_can.diag.feed import Codec, Core, Grid, Out, Rx, feed
    from sbw_can.diag.sampling import Lattice, Ring

    frames = ("ts_in", "ids", "flags", "dlen", "data", "start", "stop", "t_until")
    want = [
        *Core._fields, *Codec._fields, *Rx._fields, *Lattice._fields, *(f"ring_{f}" for f in Ring._fields),
        *Grid._fields, *frames, *(f"out_{f}" for f in Out._fields),
    ]  # fmt: skip
    assert list(inspect.signature(feed.py_func).parameters) == want

"""The firmware step: allocation-free, deterministic, isolation logic, invalid inputs."""

import math
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

import firmware_model as fm
from firmware_model import Diagnosis, Status
from firmware_model.layout import DELTA, EXC, G_I, G_R, N_ROW, X1
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import run_scenario


def probe_calibration(window=2, warmup=0, thr=0.01, n=2):
    """A calibration whose observers read out the inputs: delta_hat1[k+1] = i[k],
    delta_hat2[k+1] = r[k]; with delta = 0 the residuals are the previous inputs, so the
    isolation logic can be driven residual by residual. The filter is a pass-through."""
    row1 = [0.0] * N_ROW
    row2 = [0.0] * N_ROW
    row1[G_I + DELTA] = 1.0  # Gamma_i -> delta_hat
    row2[G_R + DELTA] = 1.0  # Gamma_r -> delta_hat
    return fm.Calibration(
        T_s_s=0.005,
        v_min_m_s=3.0,
        v_max_m_s=40.0,
        n_grid=n,
        obs1=(tuple(row1),) * n,
        obs2=(tuple(row2),) * n,
        threshold1_rad=(thr,) * n,
        threshold2_rad=(thr,) * n,
        filter_ba=(1.0, 0.0, 0.0, 0.0, 0.0),
        isolation_window_steps=window,
        warmup_steps=warmup,
    )


def drive(cal, seq, state=None):
    """seq of (rho1, rho2) wanted at successive steps -> list of (diagnosis, status)."""
    state = state or fm.State()
    out = []
    fm.step(cal, state, 0.0, 0.0, 0.0, 10.0, 0.0)  # initialise
    for rho1, rho2 in seq:
        # the residual at this step is the input of the previous one
        _, _, dg, st = fm.step(cal, state, rho1, rho2, 0.0, 10.0, 0.0)
        out.append((dg, st))
    return out, state


def test_only_rho1_is_motor_after_the_window():
    out, _ = drive(probe_calibration(window=2), [(0.0, 0.0), (0.1, 0.0), (0.1, 0.0), (0.1, 0.0), (0.0, 0.0)])
    # rho1 crosses at step 2 (input of step 1), decision after 2 more steps
    assert [d for d, _ in out] == [
        Diagnosis.NONE,
        Diagnosis.NONE,
        Diagnosis.NONE,
        Diagnosis.NONE,
        Diagnosis.MOTOR_OR_CURRENT_SENSOR,
    ]


def test_only_rho2_is_yaw_rate_sensor():
    out, _ = drive(probe_calibration(window=2), [(0.0, 0.1)] * 4)
    assert out[-1][0] == Diagnosis.YAW_RATE_SENSOR


def test_both_at_once_is_steer_angle_sensor_immediately():
    out, _ = drive(probe_calibration(window=5), [(0.0, 0.0), (-0.1, -0.1), (0.0, 0.0)])
    assert out[2][0] == Diagnosis.STEER_ANGLE_SENSOR


def test_second_residual_within_window_is_steer_angle():
    out, _ = drive(probe_calibration(window=3), [(0.1, 0.0), (0.0, 0.0), (0.0, 0.1), (0.0, 0.0), (0.0, 0.0)])
    assert out[-1][0] == Diagnosis.STEER_ANGLE_SENSOR


def test_second_residual_after_window_keeps_first_diagnosis():
    seq = [(0.1, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.0), (0.0, 0.1), (0.0, 0.0)]
    out, _ = drive(probe_calibration(window=2), seq)
    assert out[-1][0] == Diagnosis.MOTOR_OR_CURRENT_SENSOR


def test_diagnosis_latched_until_reset():
    cal = probe_calibration(window=1)
    out, state = drive(cal, [(0.0, 0.1), (0.0, 0.0), (0.0, 0.0)] + [(0.0, 0.0)] * 50)
    assert all(d == Diagnosis.YAW_RATE_SENSOR for d, _ in out[3:])
    fm.reset(state)
    assert state.diagnosis == Diagnosis.NONE
    assert fm.step(cal, state, 0.0, 0.0, 0.0, 10.0, 0.0)[2] == Diagnosis.NONE


def test_no_decision_during_warmup():
    cal = probe_calibration(window=1, warmup=5)
    out, _ = drive(cal, [(0.1, 0.1)] * 8)
    assert [s for _, s in out[:4]] == [Status.INIT] * 4
    assert all(d == Diagnosis.NONE for d, _ in out[:4])
    assert out[-1] == (Diagnosis.STEER_ANGLE_SENSOR, Status.ACTIVE)


def test_below_model_validity_is_suspended(cal):
    state = fm.State()
    for v in (0.0, 1.0, 2.99):
        y1, y2, dg, st = fm.step(cal, state, 5.0, 0.1, 0.01, v, 0.0)
        assert st == Status.SUSPENDED and dg == Diagnosis.NONE and y1 == y2 == 0.0
    assert fm.step(cal, state, 5.0, 0.1, 0.01, 45.0, 0.0)[3] == Status.SUSPENDED
    assert fm.step(cal, state, 5.0, 0.1, 0.01, 10.0, 0.0)[3] == Status.INIT


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_is_flagged_and_reinitialises(cal, bad):
    state = fm.State()
    for _ in range(300):
        fm.step(cal, state, 1.0, 0.05, 0.01, 10.0, 0.1)
    for pos in range(4):
        args = [1.0, 0.05, 0.01, 10.0]
        args[pos] = bad
        assert fm.step(cal, state, *args, 0.1)[3] == Status.INPUT_INVALID
    assert np.all(np.isfinite(state.s))
    # recovery starts a fresh warm-up from the measurements, not from stale estimates
    _, _, _, st = fm.step(cal, state, 1.0, 0.05, 0.01, 10.0, 0.1)
    assert st == Status.INIT
    assert state.s[X1 + DELTA] != 0.0


def test_unknown_handwheel_assumes_the_cap(cal):
    state = fm.State()
    fm.step(cal, state, 0.0, 0.0, 0.0, 10.0)  # no handwheel angle
    assert state.s[EXC] == pytest.approx(cal.excitation_cap_rad)


def test_no_allocation_growth_over_100k_steps(cal):
    rng = np.random.default_rng(1)
    rows = [
        tuple(x)
        for x in np.column_stack(
            [
                rng.normal(0, 5, 1000),
                rng.normal(0, 0.1, 1000),
                rng.normal(0, 0.05, 1000),
                rng.uniform(5, 35, 1000),
                rng.normal(0, 0.5, 1000),
            ]
        ).tolist()
    ]
    state = fm.State()
    step = fm.step
    for r in rows:
        step(cal, state, *r)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for n in range(100_000):
        step(cal, state, *rows[n % 1000])
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = [d for d in after.compare_to(before, "filename") if "tracemalloc" not in str(d.traceback)]
    # a few blocks of interpreter free lists at most; a per-step allocation would be 100,000
    assert sum(max(d.count_diff, 0) for d in grown) <= 4


def test_deterministic_bit_for_bit_and_batch_equals_steps(cal):
    meas = run_scenario(Scenario(fault="steer-angle-bias", duration_s=8.0, seed=4), cal).meas
    cols = (meas.current_A, meas.yaw_rate_rad_s, meas.steer_angle_rad, meas.speed_m_s, meas.handwheel_rad)
    a = fm.run(cal, fm.State(), *cols)
    b = fm.run(cal, fm.State(), *cols)
    assert a.rho_f_rad.tobytes() == b.rho_f_rad.tobytes()
    state = fm.State()
    stepped = np.array(
        [fm.step(cal, state, *row)[:2] for row in zip(*(c.tolist() for c in cols), strict=True)]
    )
    assert stepped.tobytes() == a.rho_f_rad.tobytes()
    assert state.diagnosis == Diagnosis(int(a.diagnosis[-1])) == Diagnosis.STEER_ANGLE_SENSOR


def test_firmware_model_source_imports_only_stdlib_numpy_numba():
    """Nothing in firmware_model imports can, cantools, socket, scipy or sbw_can."""
    import ast
    from pathlib import Path

    allowed = {
        "__future__",
        "math",
        "dataclasses",
        "enum",
        "functools",
        "importlib",
        "typing",
        "collections",
        "hashlib",  # kernel_cache: numba's disk cache at import, never in a step
        "pathlib",
        "numpy",
        "numba",
        "firmware_model",
    }
    for path in Path(fm.__file__).parent.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            for name in names:
                assert name.split(".")[0] in allowed, (path.name, name)


def test_core_runs_with_bus_and_design_libraries_blocked():
    """Import and step with can, cantools, scipy and sbw_can made unimportable. (socket
    cannot be blocked: the stdlib's importlib.metadata, which numba uses, imports it;
    nothing here opens one.)"""
    code = """
import sys, math
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('can', 'cantools', 'scipy', 'sbw_can'):
            raise ImportError('blocked ' + name)
sys.meta_path.insert(0, Block())
import firmware_model as fm
row = tuple([0.0] * fm.core.N_ROW)
cal = fm.Calibration(T_s_s=0.005, v_min_m_s=3.0, v_max_m_s=40.0, n_grid=2, obs1=(row, row), obs2=(row, row),
                     threshold1_rad=(0.1, 0.1), threshold2_rad=(0.1, 0.1),
                     filter_ba=(1.0, 0.0, 0.0, 0.0, 0.0),
                     isolation_window_steps=2, warmup_steps=0)
s = fm.State()
print(fm.step(cal, s, 1.0, 0.1, 0.01, 10.0, 0.0)[3].name)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ACTIVE"


def test_calibration_rejects_inconsistent_tables():
    cal = probe_calibration(n=2)
    from dataclasses import replace

    with pytest.raises(ValueError, match="observer tables"):
        replace(cal, obs1=cal.obs1[:1])
    with pytest.raises(ValueError, match="threshold tables"):
        replace(cal, threshold1_rad=(0.1,))
    with pytest.raises(ValueError, match="non-finite"):
        _ = replace(cal, threshold2_rad=(math.nan, 0.1)).buffer

"""Benchmark the firmware step: us per step, against an allocating-numpy baseline.

Both compute the same thing per step (two observers of eq. (5), the filters of
eq. (6), thresholds and isolation) on the same recorded inputs; the baseline is the
straightforward numpy version one would write first (matrix-vector products that
allocate a new array each step). Also measured: allocated blocks per step of the
shipped step (tracemalloc), the batch form `run`, and numba's start-up cost (import
and first call, from the on-disk compile cache, in a fresh interpreter).

`--variant cusum` measures a variant of calibration.toml (default: the shipped default),
e.g. the change detection's cost beside the thresholds.

Last line: {"variant": ..., "step_us": ..., "baseline_step_us": ..., "alloc_blocks_per_step": ...}
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
import tracemalloc

import numpy as np

import firmware_model as fm
from sbw_can.sim.calibration import default_calibration
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.simulate import run_scenario

N = 200_000


def baseline_factory(cal: fm.Calibration):
    """The same step in allocating numpy: what the core would be without the kernel."""
    grid_log0 = math.log(cal.v_min_m_s)
    inv = (cal.n_grid - 1) / math.log(cal.v_max_m_s / cal.v_min_m_s)
    obs = [np.array(cal.obs1), np.array(cal.obs2)]
    Phi = [o[:, :16].reshape(-1, 4, 4) for o in obs]
    Gi = [o[:, 16:20] for o in obs]
    Gr = [o[:, 20:24] for o in obs]
    b0, b1, b2, a1, a2 = cal.filter_ba
    thr = np.array([cal.threshold1_rad, cal.threshold2_rad])
    gain = np.array([cal.threshold_gain1, cal.threshold_gain2])
    st = {
        "x": [np.zeros(4), np.zeros(4)],
        "w": np.zeros((3, 2)),
        "e": 0.0,
        "diag": 0,
        "pend": 0,
        "seen": np.zeros(2, bool),
        "waited": 0,
    }

    def step(i: float, r: float, d: float, v: float, hw: float):
        k = min(max(int((math.log(v) - grid_log0) * inv + 0.5), 0), cal.n_grid - 1)
        rho = np.array([st["x"][0][2] - d, st["x"][1][2] - d])
        for j in (0, 1):
            st["x"][j] = Phi[j][k] @ st["x"][j] + Gi[j][k] * i + Gr[j][k] * r
        u = np.array([rho[0], rho[1], hw / cal.handwheel_ratio])
        w = st["w"]
        y = b0 * u + w[:, 0]
        w[:, 0] = b1 * u - a1 * y + w[:, 1]
        w[:, 1] = b2 * u - a2 * y
        st["e"] = max(cal.excitation_decay * st["e"], abs(y[2]))
        t = thr[:, k] + gain[:, k] * st["e"]
        c = np.abs(y[:2]) > t
        if st["diag"] == 0:
            if st["pend"] == 0 and c.any():
                st["pend"], st["waited"], st["seen"] = 1, 0, c.copy()
            elif st["pend"]:
                st["waited"] += 1
                st["seen"] |= c
            if st["pend"] and st["seen"].all():
                st["diag"] = 1
            elif st["pend"] and st["waited"] >= cal.isolation_window_steps:
                st["diag"] = 3 if st["seen"][0] else 2
        return y[0], y[1], st["diag"]

    return step


def startup_cost_s() -> tuple[float, float]:
    code = (
        "import time; t=time.perf_counter(); import firmware_model.core as fm; t1=time.perf_counter();"
        "from sbw_can.sim.calibration import default_calibration; cal=default_calibration(); s=fm.State();"
        "t2=time.perf_counter(); fm.step(cal, s, 0.0, 0.0, 0.0, 10.0, 0.0); t3=time.perf_counter();"
        "print(t1-t, t3-t2)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    return float(out[0]), float(out[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default=None, help="a variant of calibration.toml (default: its default)")
    cal = default_calibration(ap.parse_args().variant)
    meas = run_scenario(Scenario(duration_s=N * cal.T_s_s, fault="none"), cal).meas
    cols = [meas.current_A, meas.yaw_rate_rad_s, meas.steer_angle_rad, meas.speed_m_s, meas.handwheel_rad]
    rows = list(zip(*(c.tolist() for c in cols), strict=True))

    state = fm.State()
    step = fm.step
    step(cal, state, *rows[0])
    t0 = time.perf_counter()
    for i, r, d, v, hw in rows:
        step(cal, state, i, r, d, v, hw)
    step_us = (time.perf_counter() - t0) / len(rows) * 1e6

    base = baseline_factory(cal)
    m = 50_000
    t0 = time.perf_counter()
    for row in rows[:m]:
        base(*row)
    baseline_us = (time.perf_counter() - t0) / m * 1e6

    state = fm.State()
    t0 = time.perf_counter()
    fm.run(cal, state, *cols)
    run_us = (time.perf_counter() - t0) / len(rows) * 1e6

    state = fm.State()
    for row in rows[:1000]:
        step(cal, state, *row)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for row in rows[1000:101_000]:
        step(cal, state, *row)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.count_diff for s in after.compare_to(before, "filename") if "tracemalloc" not in str(s))
    blocks_per_step = max(grown, 0) / 100_000

    import_s, first_call_s = startup_cost_s()
    saved_us = baseline_us - step_us
    print(f"variant {cal.variant}")
    print(f"step (numba kernel, called from Python): {step_us:.3f} us/step over {len(rows)} steps")
    print(f"baseline (allocating numpy, same arithmetic): {baseline_us:.3f} us/step over {m} steps")
    print(f"batch run() over the same inputs: {run_us:.3f} us/step")
    print(f"allocated blocks that stay allocated, per step: {blocks_per_step:.6f}")
    print(
        f"start-up: import firmware_model.core (numba) {import_s:.2f} s, "
        f"first step from the compile cache {first_call_s:.3f} s; "
        f"pays for itself after {first_call_s / max(saved_us, 1e-9) * 1e6:.0f} steps "
        f"({first_call_s / max(saved_us, 1e-9) * 1e6 * cal.T_s_s:.1f} s of bus time)"
    )
    print(
        json.dumps(
            {
                "variant": cal.variant,
                "step_us": round(step_us, 3),
                "baseline_step_us": round(baseline_us, 3),
                "alloc_blocks_per_step": blocks_per_step,
                "run_us": round(run_us, 4),
                "import_s": round(import_s, 3),
                "first_call_s": round(first_call_s, 4),
            }
        )
    )


if __name__ == "__main__":
    main()

"""Fault-free logs whose timestamps a real receiver could give, replayed: does the monitor
ever draw a diagnosis from timing alone?

Each run is an emulated fault-free log (14 s, 15 m/s, the profile's own rates) whose frame
times are perturbed in one of five ways, as a loaded machine or a stepped clock would:

- stall:   25 sender stalls of 10-80 ms, each sent as a burst after it (the CI guest's emulator);
- jitter:  every frame late by an exponential delay, mean 4 ms (times kept in order);
- late:    2 % of frames late by 10-60 ms;
- forward: the clock stepped forward 3 times by 30-500 ms;
- back:    the clock stepped back 3 times by 10-100 ms (NTP, a GPS time fix).

It prints, per kind, the runs, those with any diagnosis (all false: there is no fault),
those naming a component, and the invalid steps the monitor reported instead.

Usage: python scripts/clock_steps.py [--profile tests/data/foreign.toml] [--seeds 3] [--runs 4]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
KINDS = ("stall", "jitter", "late", "forward", "back")


def perturbed(t: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    """The frame times `t` (in order) as the receiver would stamp them."""
    t = t.copy()
    if kind == "stall":
        for t0 in np.sort(rng.uniform(1.5, 13.5, 25)):
            held = np.flatnonzero((t >= t0) & (t < t0 + rng.uniform(0.01, 0.08)))
            if len(held):
                t[held] = t[held[-1]] + np.arange(len(held)) * 20e-6
        return np.maximum.accumulate(t)
    if kind == "jitter":
        return np.maximum.accumulate(t + rng.exponential(0.004, len(t)))
    if kind == "late":
        late = rng.random(len(t)) < 0.02
        return np.maximum.accumulate(t + np.where(late, rng.uniform(0.01, 0.06, len(t)), 0.0))
    step = (0.03, 0.5) if kind == "forward" else (-0.1, -0.01)
    for t0 in rng.uniform(2.0, 13.0, 3):
        t = np.where(t > t0, t + rng.uniform(*step), t)
    return t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", type=Path, default=None, help="default: today's contract")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--runs", type=int, default=4, help="runs per kind and seed")
    args = ap.parse_args()
    from sbw_can.sim.calibration import SETTINGS_ENV, default_calibration

    if args.profile is not None and args.profile.resolve() == (ROOT / "tests/data/foreign.toml").resolve():
        from tests.vcan_scenarios import foreign_calibration

        os.environ[SETTINGS_ENV] = str(foreign_calibration())  # the test vehicle's own thresholds
    from sbw_can.bus.logs import write_frames
    from sbw_can.bus.profile import load_profile
    from sbw_can.cli.vehicle import spec_of
    from sbw_can.diag.replay import replay
    from sbw_can.sim.emulator import frame_arrays
    from sbw_can.sim.scenario import Scenario
    from sbw_can.sim.simulate import measurements

    prof = load_profile(args.profile)
    cal = default_calibration(None, prof.vehicle_path, prof.step_s)
    lay, spec = prof.layout(), (None if prof.is_default else spec_of(prof))
    runs, diagnosed, named, invalid = Counter(), Counter(), Counter(), Counter()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "run.log"
        for seed in range(args.seeds):
            meas = measurements(Scenario(duration_s=14.0, seed=40 + seed, speed_m_s=15.0), 0.005)
            f = frame_arrays(meas, lay, 0.005, 0.0, prof)
            for kind in KINDS:
                for r in range(args.runs):
                    rng = np.random.default_rng([seed, KINDS.index(kind), r])
                    with open(log, "wb") as out:
                        write_frames(out, perturbed(f.t, kind, rng), f.ids, f.data, "vcan0", f.lens)
                    engine, _, _ = replay(log, cal, lay, spec=spec)
                    d = engine.first_diagnosis
                    runs[kind] += 1
                    invalid[kind] += sum(engine.stats.invalid_steps.values())
                    if d is not None:
                        diagnosed[kind] += 1
                        named[kind] += d.diagnosis.names_component
                        print(
                            f"  {kind} seed {seed} run {r}: {d.diagnosis.name} at {d.t_s:.3f} s", flush=True
                        )
    print(f"profile {prof.name}: {args.seeds} seeds x {args.runs} runs per kind, fault-free")
    print(f"{'kind':>8s} {'runs':>5s} {'diagnosed':>10s} {'named':>6s} {'invalid steps/run':>18s}")
    for kind in KINDS:
        per_run = invalid[kind] / runs[kind]
        print(f"{kind:>8s} {runs[kind]:5d} {diagnosed[kind]:10d} {named[kind]:6d} {per_run:18.0f}")


if __name__ == "__main__":
    main()

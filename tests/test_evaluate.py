"""`sbw-can evaluate`'s calibration per vehicle: each test vehicle's thresholds from its own
fault-free runs, as a user calibrates on the vehicle's logs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sbw_can.sim.campaign import (
    fit_slow,
    fit_thresholds,
    no_fault_stats,
    shipped_choice,
    with_slow,
    with_thresholds,
)
from sbw_can.sim.evaluate import FAULT_SEED, VEHICLE_CAL_SEED, Plan, jobs, vehicle_choices
from sbw_can.sim.scenario import Scenario
from sbw_can.sim.stream import PlantStream


def test_the_vehicle_seed_draws_the_truth_and_the_seed_the_noise():
    """Two runs of one vehicle share every truth parameter and differ in their noise; the
    run's own seed is its vehicle when none is given."""
    T_S_S = shipped_choice("shipped").T_s_s
    a = PlantStream(Scenario(seed=5, vehicle_seed=77, mismatch=0.2), T_S_S)
    b = PlantStream(Scenario(seed=6, vehicle_seed=77, mismatch=0.2), T_S_S)
    c = PlantStream(Scenario(seed=77, mismatch=0.2), T_S_S)
    d = PlantStream(Scenario(seed=5, mismatch=0.2), T_S_S)
    assert a.params == b.params == c.params
    assert a.params.C_af_N_rad != d.params.C_af_N_rad
    ma, mb = next(a.pieces()), next(b.pieces())
    assert not np.array_equal(ma.yaw_rate_rad_s, mb.yaw_rate_rad_s)


def test_each_vehicle_is_calibrated_on_its_own_runs_alone():
    """The batched calibration of two vehicles (one pool, sliced per vehicle) equals each
    vehicle's calibrated alone, and the two differ: a vehicle's thresholds come from its
    own fault-free runs and no other's."""
    vehicles = (FAULT_SEED, FAULT_SEED + 1)
    both = vehicle_choices("shipped", 1.0, 0.2, vehicles, seeds=1)
    base = shipped_choice("shipped")
    for v in vehicles:
        stats = no_fault_stats(base, seeds=range(VEHICLE_CAL_SEED, VEHICLE_CAL_SEED + 1), mismatch=0.2,
                               vehicle_seed=v)  # fmt: skip
        alone = with_slow(with_thresholds(base, fit_thresholds(stats, adaptive=True)), fit_slow(stats))
        assert both[v] == alone
    assert both[vehicles[0]].threshold1_rad != both[vehicles[1]].threshold1_rad


def test_vehicle_calibration_drives_the_fault_runs_vehicles_fault_free():
    """With calibration "vehicle" every fault-free run drives one of the fault runs'
    vehicles, with a seed of its own, and carries that vehicle's calibration."""
    plan = Plan("t", ("steer-angle-bias",), (1.0,), (15.0,), ("slalom",), 2, (0.2,), (1.0,), 10.0, 3,
                variants=("shipped",), vehicle_seeds=1)  # fmt: skip
    js = jobs(plan)
    faulty = [j for j in js if j[2].fault != "none"]
    free = [j for j in js if j[2].fault == "none"]
    by_vehicle = {j[2].seed: j[0] for j in faulty}
    assert sorted(by_vehicle) == [FAULT_SEED, FAULT_SEED + 1] and len(free) == 3
    for choice, _, sc, *_ in free:
        assert sc.vehicle_seed in by_vehicle and sc.seed not in by_vehicle
        assert choice == by_vehicle[sc.vehicle_seed]
    with pytest.raises(ValueError, match="calibration"):
        dataclasses.replace(plan, calibration="fleet")

"""Smallest detectable fault per fault and speed, with the shipped calibration.

For each fault and speed, bisects the magnitude at which the fault is isolated
correctly (right diagnosis, no false alarm) in every one of the validation seeds,
onset phase varied over a slalom period as in the targets. No deadline applies here;
the targets script checks detection times at the paper's magnitudes.

Usage: python scripts/detectability.py [--seeds 10] [--variant shipped] [--json]
"""

from __future__ import annotations

import argparse
import json
import math

from sbw_can.sim.campaign import EXPECTED, VAL_SEEDS, shipped_choice, smallest_detectable
from sbw_can.sim.scenario import DEFAULT_MAGNITUDE, FAULT_UNITS

SPEEDS = (6.5, 15.0, 30.0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--variant", default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    choice = shipped_choice(args.variant)
    seeds = tuple(VAL_SEEDS)[: args.seeds]
    table: dict[str, dict[str, float | None]] = {}
    print(f"smallest magnitude isolated in {len(seeds)}/{len(seeds)} seeds, variant {choice.variant}")
    print(
        f"{'fault':>22s} {'unit':>22s} " + " ".join(f"{v:>8.1f} m/s" for v in SPEEDS) + "   paper/issue value"
    )
    for fault in EXPECTED:
        row = {}
        for v in SPEEDS:
            m = smallest_detectable(choice, fault, v, seeds)
            row[str(v)] = None if math.isinf(m) else round(m, 3)
        table[fault] = row
        cells = " ".join(
            f"{'>max' if row[str(v)] is None else format(row[str(v)], '.3f'):>12s}" for v in SPEEDS
        )
        print(f"{fault:>22s} {FAULT_UNITS[fault]:>22s} {cells}   {DEFAULT_MAGNITUDE[fault]:g}")
    if args.json:
        print(json.dumps({"variant": choice.variant, "seeds": len(seeds), "smallest": table}))


if __name__ == "__main__":
    main()

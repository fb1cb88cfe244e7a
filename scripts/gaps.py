"""The core's ride-through over input gaps, as a campaign: false diagnoses, isolation, blind time.

For each gap length L (steps) and ride-through budget G, fault-free runs (3 speeds x 4
manoeuvres x seeds, 20 s, a gap every 0.5 s on average) and fault runs (4 faults at the
paper's magnitudes x 3 speeds x seeds, one gap covering the onset, starting right after
it, or ending right before it). G = 0 is the core before ride-through: it re-initialises
on every gap (1 s warm-up, blind). Prints a table and a JSON last line.

Usage: python scripts/gaps.py [--seeds 3] [--lengths 1 2 4] [--settle STEPS] [--variant V]
"""

from __future__ import annotations

import argparse
import json

from sbw_can.sim.gaps import fault_campaign, no_fault_campaign


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--lengths", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument(
        "--settle", type=int, default=None, help="steps decisions wait after a gap (default: the variant's)"
    )
    ap.add_argument("--variant", default=None, help="calibration variant (default: the default one)")
    args = ap.parse_args()
    seeds = range(args.seeds)
    ref = fault_campaign(0, 0, 0, seeds, args.variant)
    print(f"no gaps: faults isolated {sum(r.isolated for r in ref)}/{sum(r.runs for r in ref)}, "
          f"wrong {sum(r.wrong for r in ref)}, unisolated {sum(r.unisolated for r in ref)}")  # fmt: skip
    rows = []
    for length in args.lengths:
        for ride in (0, length):
            nf = no_fault_campaign(length, ride, args.settle, seeds, variant=args.variant)
            fr = fault_campaign(length, ride, args.settle, seeds, args.variant)
            row = {
                "gap_steps": length,
                "ride_through_steps": ride,
                "fault_free_runs": nf.runs,
                "gaps": nf.gaps,
                "false_diagnosis_runs": nf.false_diagnoses,
                "blind_fraction": round(nf.blind_fraction, 3),
                "fault_runs": sum(r.runs for r in fr),
                "isolated": sum(r.isolated for r in fr),
                "wrong": sum(r.wrong for r in fr),
                "unisolated": sum(r.unisolated for r in fr),
            }
            rows.append(row)
            print(
                f"gap {length} steps, ride-through {ride}: false diagnoses in {row['false_diagnosis_runs']}"
                f"/{row['fault_free_runs']} fault-free runs ({row['gaps']} gaps), blind "
                f"{100 * row['blind_fraction']:.1f} % of the steps; faults isolated "
                f"{row['isolated']}/{row['fault_runs']}, wrong {row['wrong']}, "
                f"unisolated {row['unisolated']}",
                flush=True,
            )
    print(json.dumps(rows))


if __name__ == "__main__":
    main()

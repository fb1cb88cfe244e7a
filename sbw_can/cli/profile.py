"""`sbw-can profile`: check a vehicle profile against its DBC and show what it maps."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser(
        "profile",
        help="check a vehicle profile and show where each quantity comes from",
        description="Load a vehicle profile (docs/profiles.md), check it against its DBC and print "
        "the resolved map: per quantity the message, ID, signal(s), unit and factor to SI, per "
        "message its cycle and protection. Every problem is listed at once; exit 2 when there is one.",
    )
    p.add_argument(
        "profile", type=Path, nargs="?", default=None, help="profile TOML (default: the bundled sbw profile)"
    )
    p.add_argument("--json", action="store_true", help="print the resolved profile as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from sbw_can.bus.profile import QUANTITIES, load_profile

    prof = load_profile(args.profile)
    s = prof.summary()
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    print(f"{s['name']}  ({prof.path})")
    print(f"  dbc {', '.join(s['dbc'])}; channel {s['channel'] or 'any'}; step {s['step_s'] * 1e3:g} ms")
    for q, m in s["quantities"].items():
        signals = " + ".join(m["signals"])
        via = " / steering ratio" if m["from_handwheel"] else ""
        quality = f", valid when {m['quality']['signal']} in {m['quality']['valid']}" if m["quality"] else ""
        print(
            f"  {q:12s} {m['message']} ({m['id']}).{signals} [{m['unit']}]{via}: x {m['to_si']:.6g} -> SI,"
            f" resolution {m['lsb_si']:.3g}{quality}"
        )
    for q in s["missing"]:
        print(f"  {q:12s} not on this vehicle's bus ({QUANTITIES[q].what})")
    for n, m in s["messages"].items():
        print(f"  message {n} ({m['id']}): every {m['cycle_s'] * 1e3:g} ms, protection {m['protection']}")
    print("  outputs: " + ", ".join(f"{n} on {i}" for n, i in s["outputs"].items()))
    return 0

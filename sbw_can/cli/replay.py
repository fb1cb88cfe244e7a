"""`sbw-can replay`: diagnose a recorded bus log."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

from sbw_can.cli import Outputs, add_variant
from sbw_can.cli.fleet import add_fleet, is_fleet
from sbw_can.cli.keygen import input_guard
from sbw_can.cli.vehicle import add_calibration, add_profile, engine_setup, not_diagnosed_reason, profile_of

if TYPE_CHECKING:
    from sbw_can.bus.logs import LogReport
    from sbw_can.bus.wire import Layout
    from sbw_can.diag.engine import MonitorEngine

SHOWN = (
    "variant",
    "frames",
    "steps",
    "diagnosis",
    "detection_time_s",
    "e2e_errors",
    "timeouts",
    "malformed_lines",
    "other_bus_frames",
    "truncated",
    "time_backwards",
    "time_jumps",
    "seconds",
    "frames_per_s",
)
# Exit codes (docs/replay.md): read through and diagnosed over; cannot be read at all
# (or a bad option); read, but the monitor never ran (no step, or never ACTIVE).
# With --key-dir: recorded frames of a link failed authentication (forged or replayed).
EXIT_OK, EXIT_AUTH_FAILED, EXIT_UNREADABLE, EXIT_NOT_DIAGNOSED = 0, 1, 2, 3
EPILOG = """\
exit codes:
  0  the log was read through and the monitor diagnosed over it (whatever the diagnosis)
  1  --key-dir: recorded frames of an authenticated link or secured input failed
     verification (forged, replayed or under another key); the counts are in the output
  2  the log cannot be read at all (missing, not a log), or an option is wrong (an output
     that is the input, in a missing directory or a directory)
  3  the log was read but the monitor never ran: no step (none of the contract's input
     messages on the channel; the message says what the log held instead), or no step
     ACTIVE (shorter than the warm-up, speed outside the calibrated range, inputs invalid)
  141 standard output was closed early (| head)

INPUT - reads standard input (candump -l, plain or gzip)."""


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    p = sub.add_parser(
        "replay",
        help="diagnose a recorded bus log (candump -l, .gz; .asc/.blf/.trc via python-can)",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "inputs",
        type=str,
        nargs="+",
        metavar="INPUT",
        help="the log: candump -l (.log, .gz), or .asc/.blf/.trc; - for standard input. Several, a "
        "directory or a glob: a fleet run, one row per log (docs/fleet.md)",
    )
    p.add_argument(
        "--output", type=Path, default=None, metavar="OUT.log",
        help="write the DIAG_FaultStatus frames; of a fleet run, the table (FLEET.parquet and FLEET.csv)",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="print one JSON summary")
    p.add_argument(
        "--plot", type=Path, default=None, metavar="FILE.png", help="residuals and thresholds over time"
    )
    p.add_argument(
        "--channel", default=None, help="bus of a multi-bus log to replay (default: the first seen)"
    )
    p.add_argument("--dbc", type=Path, default=None, help="bus contract (default: the bundled dbc/sbw.dbc)")
    add_profile(p, "one the monitor cannot diagnose (no actuator effort) is surveyed: its messages "
                "checked and decoded, and why it is not diagnosed (exit 3)")  # fmt: skip
    add_variant(p)
    add_calibration(p)
    p.add_argument(
        "--key-dir", type=Path, default=None, metavar="DIR",
        help="with the links' keys (DIR/diag.key, DIR/sup.key if there): seal the --output status "
        "frames as the live monitor does, and verify the recorded status and sync frames of each "
        "link in the log, and a --profile's secured inputs with its [auth] key (forged, replayed "
        "frames counted; exit 1 if any)",
    )  # fmt: skip
    add_fleet(p)
    p.set_defaults(func=run)


def auth_of(args: argparse.Namespace, layout, profile):  # -> (Sealer | None, dict[str, Verifier])
    """The sealer of the diag link and a verifier per link with a key in --key-dir. A
    --key-dir with no key for anything this run authenticates is an error."""
    if args.key_dir is None:
        return None, {}
    from sbw_can.bus.keys import LINKS, load_key
    from sbw_can.bus.secoc import LINK_MESSAGES, sealer_for, verifier_for

    there = [link for link in LINKS if (args.key_dir / f"{link}.key").exists()]
    keys = {link: load_key(args.key_dir, link) for link in there}
    if not keys and (profile is None or profile.auth is None):
        raise ValueError(f"--key-dir {args.key_dir}: no diag.key or sup.key there (sbw-can keygen)")
    audit = {LINK_MESSAGES[link][0]: verifier_for(layout, link, k, None) for link, k in keys.items()}
    return (sealer_for(layout, "diag", keys["diag"], None) if "diag" in keys else None), audit


def run(args: argparse.Namespace) -> int:
    from sbw_can.bus.logs import STDIN, LogError
    from sbw_can.diag.replay import replay, summary

    if is_fleet(args):
        from sbw_can.cli.fleet import run_replay

        return run_replay(args)
    args.input = Path(args.inputs[0])

    profile = profile_of(args, diagnosing=False)
    if profile is not None and (why := not_diagnosed_reason(profile)) is not None:
        return survey_only(args, profile, why)
    cal, layout, spec = engine_setup(args, profile)
    stdin = str(args.input) == STDIN
    name = "standard input" if stdin else args.input.name
    with Outputs(inputs=(Path("/dev/stdin") if stdin else args.input, args.dbc)) as outs:
        output = outs.add(args.output, "--output")
        plot = outs.add(args.plot, "--plot", plot=True)
        sealer, audit = auth_of(args, layout, profile)
        guard = input_guard(args, profile, logging.getLogger("sbw_can.replay"), live=False)
        try:
            engine, report, trace = replay(
                args.input, cal, layout, output, args.channel, not args.json, bool(plot), spec,
                sealer, tuple(audit.values()), guard,
            )  # fmt: skip
        except LogError as exc:
            raise ValueError(str(exc)) from exc
        s = summary(engine, report)
        if audit or guard is not None:  # the status links' recorded frames, the secured inputs
            s["authentication"] = {n: {k.value: c for k, c in v.counts.items()} for n, v in audit.items()}
            s["authentication"].update(guard.counts() if guard is not None else {})
        if profile is not None:
            s = {"profile": profile.name, **s}
        if plot:
            from sbw_can.sim.plot import plot_status_frames

            plot_status_frames(trace, plot, f"replay of {name}")
            s["plot"] = str(outs.final(plot))
    if args.json:
        print(json.dumps(s))
    else:
        for key in SHOWN:
            print(f"{key:>18s}: {s[key]}")
        if len(s["sessions"]) > 1:  # the frames' clock jumped: each session on its own
            for k, p in enumerate(s["sessions"]):
                print(
                    f"{'session ' + str(k + 1):>18s}: from step {p['first_step']}, {p['steps']} steps, "
                    f"{p['diagnosis']} at {p['detection_time_s']}"
                )
        for link, counts in s.get("authentication", {}).items():
            print(
                f"{link:>18s}: recorded frames {', '.join(f'{k} {c}' for k, c in counts.items()) or 'none'}"
            )
        for tr in s["transitions"]:
            print(
                f"{'':>18s}  t={tr['time']:.4f} step {tr['step']} {tr['what']} "
                f"{tr['from']} -> {tr['to']} {tr['cause']}"
            )
        for ex in s["malformed_examples"]:
            print(f"{'malformed':>18s}  line {ex['line']}: {ex['text']}")
    failed = {
        n: sum(c for k, c in v.items() if k in ("AUTH_FAILED", "REPLAYED"))
        for n, v in s.get("authentication", {}).items()
    }
    if any(failed.values()):
        sys.stdout.flush()
        bad = ", ".join(f"{n} {c}" for n, c in failed.items() if c)
        print(f"sbw-can replay: {name}: recorded frames failed authentication: {bad}", file=sys.stderr)
        return EXIT_AUTH_FAILED
    why = not_diagnosed(args.input, engine, report, layout)
    if why is None:
        return EXIT_OK
    sys.stdout.flush()
    print(f"sbw-can replay: {name}: {why}", file=sys.stderr)
    return EXIT_NOT_DIAGNOSED


def _id(ident: int) -> str:
    return f"0x{ident:03X}" if ident <= 0x7FF else f"0x{ident:08X}"


def not_diagnosed(path: Path, engine: MonitorEngine, report: LogReport, layout: Layout) -> str | None:
    """Why the monitor diagnosed nothing over the log (None: it ran): no step at all, or
    no step ACTIVE. The identifiers the log held come from a second pass over its first
    frames (`survey`), taken only here."""
    from sbw_can.bus.logs import survey

    steps = engine.stats.steps
    if steps:
        became = [tr for tr in engine.transitions if tr.what == "status"]
        if any(tr.new == "ACTIVE" for tr in became):
            return None
        cal = engine.cal
        warm = cal.warmup_steps
        gloss = {
            "SUSPENDED": f"speed outside the calibrated {cal.v_min_m_s:g}-{cal.v_max_m_s:g} m/s, or in a "
            "speed bin the calibration had no data for"
        }
        seen = list(
            dict.fromkeys(
                f"{tr.new} ({tr.cause or gloss[tr.new]})" if tr.cause or tr.new in gloss else tr.new
                for tr in became
            )
        )
        short = f"; the log covers {steps} steps, the warm-up alone is {warm}" if steps <= warm else ""
        return (
            f"no diagnosis: the monitor took {steps} steps but none ACTIVE{short}; its states: "
            f"{', '.join(seen[:4]) or engine.state.status.name}"
        )
    counts, looked = survey(path)
    chan = report.channel
    where = f"channel {chan}" if chan is not None else "the log"
    streams = engine.inputs.streams
    first = streams[0]
    head = (
        f"no diagnosis: no monitor step, as the steps follow {first} ({_id(layout.frame_id(first))}, "
        f"one per {layout.cycle_s(first) * 1e3:g} ms) and {where} brought none that passed the checks"
    )
    if report.frames == 0 and report.other_bus_frames == 0:
        bad = f" ({report.malformed_lines} lines, none a frame)" if report.malformed_lines else ""
        return f"{head}: the log holds no CAN frame{bad}"
    rx = engine.rx.counts
    on_chan = Counter({i: k for (c, i), k in counts.items() if c == chan})
    lines = [head + "."]
    if looked:
        inputs = []
        for n in streams:
            failing = ", ".join(f"{k.split('.', 1)[1]} {v}" for k, v in rx.items() if k.startswith(f"{n}."))
            got = on_chan[layout.frame_id(n)]
            inputs.append(
                f"{n} {_id(layout.frame_id(n))}: {got}{f' (failing: {failing})' if failing else ''}"
            )
        lines.append(f"  frames of the contract's inputs on {where}: " + ", ".join(inputs))
    named = {layout.frame_id(n): n for n in layout.names}
    top = ", ".join(f"{_id(i)}{f' {named[i]}' if i in named else ''} x{k}" for i, k in on_chan.most_common(6))
    held = f"  the log held instead: {report.frames} frames on {where}"
    if rx.get("unknown_id"):
        held += f", {rx['unknown_id']} of identifiers the DBC does not define"
    if top:
        held += f"; most frequent identifiers {top}"
    if report.other_bus_frames:
        others: Counter[str | None] = Counter()
        for (c, _), k in counts.items():
            if c != chan:
                others[c] += k
        chans = ", ".join(f"{c} x{k}" for c, k in others.most_common(6)) or "not listed"
        held += f"; {report.other_bus_frames} frames on other channels ({chans}): --channel picks one"
    if looked:
        held += f" (identifiers and channels: of the first {looked} frames)"
    elif report.frames:
        held += " (identifiers not listed: the input cannot be read twice)"
    lines.append(held)
    return "\n".join(lines)


def survey_only(args: argparse.Namespace, profile, why: str) -> int:
    """A profile the monitor cannot diagnose: what the log holds of it, and why (exit 3)."""
    from sbw_can.bus.logs import LogError
    from sbw_can.diag.survey import survey

    try:
        result = survey(args.input, profile)
    except LogError as exc:
        raise ValueError(str(exc)) from exc
    s = {"profile": profile.name, "diagnosis": "NONE", "diagnosable": False, "reason": why,
         **result.summary(profile)}  # fmt: skip
    if args.json:
        print(json.dumps(s))
    else:
        print(f"{'profile':>18s}: {profile.name}")
        print(f"{'frames':>18s}: {s['frames']} ({s['other_frames']} of other messages)")
        for n, m in s["messages"].items():
            bad = ", ".join(
                f"{m[k]} {k.replace('_', ' ')}" for k in ("wrong_length", "bad_checksum", "counter_jumps")
            )
            print(f"{n:>18s}: {m['frames']} frames ({m['id']}); {bad}")
        for q, r in s["quantities"].items():
            span = f"{r['min_si']:.4g} .. {r['max_si']:.4g} (SI)" if r["decoded"] else "-"
            print(f"{q:>18s}: {r['decoded']} decoded, {r['quality_not_valid']} flagged not valid; {span}")
        print(f"{'missing':>18s}: {', '.join(s['missing']) or '-'}")
    print(f"sbw-can replay: {args.input}: not diagnosed: {why}", file=sys.stderr)
    return EXIT_NOT_DIAGNOSED

"""`sbw-can inject`: a sensor fault written into a recorded log, at the bus level."""

from __future__ import annotations

import argparse
from pathlib import Path

from sbw_can.cli import finite
from sbw_can.cli.fleet import add_workers


def add_subparser(sub: argparse._SubParsersAction, with_bus: bool) -> None:
    from sbw_can.bus.inject import FAULTS

    p = sub.add_parser(
        "inject",
        help="write a sensor fault into a recorded candump log (bias or drift), checksums recomputed",
        description="Copy a candump -l log with a fault in one mapped signal from --onset on: the "
        "signal re-encoded in the vehicle's own frames, their checksum or E2E CRC recomputed, the "
        "counter and every other byte and line as recorded. The magnitude is in the monitor's "
        "terms (road-wheel deg, deg/s, A or N m; per second for a drift), converted through the "
        "profile's mapping. A report goes to standard error.",
    )
    p.add_argument(
        "inputs", nargs="+", metavar="LOG",
        help="candump -l log (.gz too; - for standard input); several, a directory or a glob: each "
        "log's faulty copy under --output DIR, one log a task (--workers)",
    )  # fmt: skip
    p.add_argument(
        "--profile", type=Path, default=None, help="vehicle profile (default: the bundled sbw profile)"
    )
    p.add_argument("--fault", choices=tuple(FAULTS), required=True, help="the fault to write")
    p.add_argument(
        "--magnitude",
        type=finite,
        required=True,
        help="; ".join(f"{name}: {unit}" for name, (_, unit, _, _) in FAULTS.items()),
    )
    p.add_argument("--onset", type=finite, required=True, help="s after the log's first frame")
    p.add_argument(
        "--output", type=Path, default=None,
        help="the faulty log (default: standard output); for many logs the directory of their copies",
    )  # fmt: skip
    p.add_argument("--json", action="store_true", help="the report as JSON")
    p.add_argument(
        "--key-dir", type=Path, default=None, metavar="DIR",
        help="re-authenticate a message the profile secures ([auth]) with DIR/KEY.key; without it "
        "its changed frames keep a MAC that no longer holds (a forgery, to the monitor)",
    )  # fmt: skip
    add_workers(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sbw_can.cli.fleet import is_fleet

    if is_fleet(args):
        return run_many(args)
    args.log = Path(args.inputs[0])
    return run_one(args)


def run_one(args: argparse.Namespace) -> int:
    import gzip
    import json
    import sys

    from sbw_can.bus.inject import inject
    from sbw_can.bus.profile import load_profile
    from sbw_can.cli import Outputs

    prof = load_profile(args.profile)
    key = None
    if args.key_dir is not None and prof.auth is not None:
        from sbw_can.bus.keys import load_key

        key = load_key(args.key_dir, prof.auth.key)
    stdin = str(args.log) == "-"
    if not stdin and not args.log.is_file():
        raise ValueError(f"cannot read {args.log}: no such file")
    to_stdout = args.output is None or str(args.output) == "-"
    with Outputs(inputs=() if stdin else (args.log,)) as outs:
        out_path = None if to_stdout else outs.add(args.output, "--output")
        src = sys.stdin.buffer if stdin else (gzip.open if args.log.suffix == ".gz" else open)(args.log, "rb")
        try:
            out = sys.stdout.buffer if out_path is None else open(out_path, "wb")
            try:
                report = inject(src, out, prof, args.fault, args.magnitude, args.onset, key)
            except (OSError, EOFError) as exc:
                raise ValueError(f"cannot read {args.log}: {exc}") from exc
            finally:
                if out is not sys.stdout.buffer:
                    out.close()
        finally:
            if src is not sys.stdin.buffer:
                src.close()
    s = report.summary()
    if args.json:
        print(json.dumps(s), file=sys.stderr)
    else:
        print(
            f"{s['fault']} {args.magnitude:g} into {s['message']} ({s['id']}) from {args.onset:g} s: "
            f"{s['frames_changed']} frames changed, {s['frames_before_onset']} before the onset, "
            f"{s['frames_clipped']} clipped at the signal's range, {s['lines_not_frames']} lines not frames",
            file=sys.stderr,
        )
    if report.secured == "MAC broken":
        print(f"sbw-can inject: warning: {s['message']} is secured ([auth]) and no --key-dir: its changed "
              "frames fail authentication at the monitor (AUTH_FAILED)", file=sys.stderr)  # fmt: skip
    elif report.unverified:
        print(f"sbw-can inject: warning: {report.unverified} changed {s['message']} frames did not verify "
              "as recorded (before the first sync, or not authentic): their MAC is not renewed",
              file=sys.stderr)  # fmt: skip
    if report.changed == 0:
        print(
            f"sbw-can inject: no {s['message']} frame after the onset: nothing was injected", file=sys.stderr
        )
        return 3
    return 0


def run_many(args: argparse.Namespace) -> int:
    """Each log's faulty copy under --output DIR, the copies' reports as rows (--json) or
    a line each; 3 when a log got no fault (unreadable, or no frame after the onset)."""
    import json
    import os
    import sys

    from sbw_can.cli.fleet import on_terminal, path_options, where
    from sbw_can.fleet.inject import InjectSettings, check, inject_row
    from sbw_can.fleet.inputs import expand
    from sbw_can.fleet.run import map_logs, session

    if "-" in args.inputs:
        raise ValueError("many logs are read from files, not standard input (-)")
    if args.output is None or args.output.is_file():
        raise ValueError("many logs: --output DIR, the directory their faulty copies go to")
    paths = [str(p) for p in expand(args.inputs)]
    root = os.path.commonpath([os.path.dirname(p) for p in paths])
    out_dir = args.output.resolve()
    if out_dir == Path(root) or Path(root) in out_dir.parents:
        raise ValueError(f"--output {args.output} is in the logs' folder {root}: the copies would be read "
                         "as logs by the next run, or overwrite them")  # fmt: skip
    opt = path_options(args, "profile", "key_dir")
    s = InjectSettings(args.fault, args.magnitude, args.onset, root, str(out_dir), **opt)
    check(s)
    with session(*where(args, len(paths))) as client:
        bar = "inject" if on_terminal(args) else None
        results = map_logs(client, inject_row, paths, s, progress=bar)
    rows = [  # a task that raised on every try, or killed its workers: a row with its error
        {"path": p, "output": "", "error": f"{type(r).__name__}: {r}"} if isinstance(r, BaseException) else r
        for p, r in zip(paths, results, strict=True)
    ]
    missed = [r for r in rows if r["error"] or r["frames_changed"] == 0]
    if args.json:
        print(json.dumps({"logs": len(rows), "injected": len(rows) - len(missed), "rows": rows}))
    else:
        for r in rows:
            what = r["error"] or f"{r['frames_changed']} frames changed, {r['frames_clipped']} clipped"
            print(f"{r['path']}: {what}")
        print(f"{len(rows) - len(missed)} of {len(rows)} logs injected into {out_dir}")
    for r in missed:
        why = r["error"] or f"no {r['message']} frame after the onset"
        print(f"sbw-can inject: {r['path']}: nothing injected: {why}", file=sys.stderr)
    return 3 if missed else 0

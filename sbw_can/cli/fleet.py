"""`sbw-can replay` over many logs: the fleet run's options and its table (docs/fleet.md)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

TABLE_EVERY_S = 30.0  # the table is rewritten this often during a run: a crash keeps the rows done
EXIT_INTERRUPTED = 130


FEW_LOGS = 8  # this many logs or fewer run in this process unless --workers or --scheduler says


def add_workers(p: argparse.ArgumentParser) -> None:
    """--workers and --scheduler: where a command's logs run, one log a task."""
    p.add_argument(
        "--workers", type=int, default=None, metavar="N",
        help=f"the logs on a local Dask cluster of N threads (default: the machine's cores for more "
        f"than {FEW_LOGS} logs, else this process); 0: serially in this process",
    )  # fmt: skip
    p.add_argument(
        "--processes", action="store_true",
        help="the local cluster's workers as processes, not threads: a log that crashes the engine "
        "or exhausts memory takes down its worker only, and its task runs again on another",
    )  # fmt: skip
    p.add_argument(
        "--scheduler", default=None, metavar="tcp://HOST:PORT",
        help="the logs on this Dask cluster (its workers need sbw-can and the profile's files)",
    )  # fmt: skip


def where(args: argparse.Namespace, n_logs: int) -> tuple[int | None, str | None, bool]:
    """(workers, scheduler, processes) for sbw_can.fleet.run.session: a cluster when asked
    for, or for more than FEW_LOGS logs (Dask's import, 0.1 s for threads, and for
    processes their start, 1.5 s, outweigh a few logs); 0 (this process) otherwise, and
    without Dask unless asked for (a note names the extra: a command that ran before the
    fleet extra still runs)."""
    if args.workers is not None and args.workers < 0:
        raise ValueError(f"--workers {args.workers}: a number of workers, or 0 for this process")
    if args.processes and (args.scheduler is not None or args.workers == 0):
        raise ValueError("--processes shapes a local cluster: not with --scheduler or --workers 0")
    if args.workers is not None or args.scheduler is not None or args.processes:
        return args.workers, args.scheduler, args.processes
    if n_logs <= FEW_LOGS:
        return 0, None, False
    try:
        import dask.threaded  # noqa: F401
    except ImportError:
        from sbw_can.fleet.run import FLEET_EXTRA

        print(f"sbw-can {args.command}: {n_logs} logs in this process, one after the other; for a "
              f"local cluster: {FLEET_EXTRA}", file=sys.stderr)  # fmt: skip
        return 0, None, False
    return None, None, False


def on_terminal(args: argparse.Namespace) -> bool:
    """Whether a command's progress bars show: standard error a terminal, and no --json."""
    return not args.json and sys.stderr.isatty()


def path_options(args: argparse.Namespace, *names: str) -> dict[str, str | None]:
    """The named file options as absolute paths in text: they travel to workers, whose
    working directory (on another machine's cluster) need not be this one."""
    return {k: None if getattr(args, k) is None else str(Path(getattr(args, k)).resolve()) for k in names}


def add_fleet(p: argparse.ArgumentParser) -> None:
    add_workers(p)
    p.add_argument("--resume", action="store_true", help="a fleet run: skip the logs already in --output")


def is_fleet(args: argparse.Namespace) -> bool:
    """Whether the inputs or options ask for a fleet run: several inputs, a directory or
    a glob, or a fleet option."""
    many = len(args.inputs) > 1 or any(any(c in t for c in "*?[") or Path(t).is_dir() for t in args.inputs)
    asked = args.workers is not None or args.scheduler is not None or args.processes
    return many or asked or getattr(args, "resume", False)


def _check(args: argparse.Namespace) -> None:
    if "-" in args.inputs:
        raise ValueError("a fleet run reads files, not standard input (-)")
    if args.plot is not None:
        raise ValueError("--plot draws one log: give one")
    if args.output is not None and args.output.suffix.lower() not in (".parquet", ".csv"):
        raise ValueError(f"--output {args.output}: a fleet run writes its table, FLEET.parquet and FLEET.csv")
    if args.resume and args.output is None:
        raise ValueError("--resume needs the --output table whose logs it skips")
    if args.output is not None:
        from sbw_can.fleet.table import check_writable

        check_writable(args.output)
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        from sbw_can.fleet.run import FLEET_EXTRA

        raise ValueError(f"a fleet run writes its table with pyarrow, not installed: {FLEET_EXTRA}") from None


def run_replay(args: argparse.Namespace) -> int:
    from sbw_can.fleet import table
    from sbw_can.fleet.inputs import expand
    from sbw_can.fleet.run import RunInterruptedError, run
    from sbw_can.fleet.task import PATH_FIELDS, ReplaySettings

    _check(args)
    paths = expand(args.inputs)
    done = {r["path"]: r for r in table.read(args.output)} if args.resume else {}
    kept = [done[str(p)] for p in paths if str(p) in done]
    todo = [p for p in paths if str(p) not in done]
    paths_of = path_options(args, *PATH_FIELDS)
    settings = ReplaySettings(variant=args.variant, channel=args.channel, **paths_of)
    rows: list[dict[str, Any]] = list(kept)
    next_write = time.monotonic() + TABLE_EVERY_S

    def on_row(row: dict[str, Any]) -> None:
        nonlocal next_write
        rows.append(row)
        if args.output is not None and time.monotonic() >= next_write:
            next_write = time.monotonic() + TABLE_EVERY_S
            try:
                table.write(rows, args.output)
            except ValueError as exc:  # the rows stay here; the next write, or the last, may succeed
                print(f"sbw-can replay: {exc}; the run goes on", file=sys.stderr)

    status = 0
    bar = on_terminal(args)
    try:
        run(todo, settings, *where(args, len(todo)), on_row=on_row, progress=bar)
    except RunInterruptedError:
        status = EXIT_INTERRUPTED
    rows.sort(key=lambda r: r["path"])
    written = table.write(rows, args.output) if args.output is not None else ()
    s = {**table.summary(rows), "skipped_as_done": len(kept), "table": [str(p) for p in written]}
    if args.json:
        print(json.dumps({"summary": s, "rows": rows}))
    else:
        for key, value in s.items():
            print(f"{key:>16s}: {value}")
    if status:
        print(f"sbw-can replay: interrupted: {len(rows)} of {len(paths)} logs in the table; "
              "--resume goes on from there", file=sys.stderr)  # fmt: skip
    return status

"""A fleet's tasks: serially in this process (`workers=0`), on a local Dask cluster
(`workers=N` threads in this process, or N worker processes), or on an existing cluster
(`scheduler="tcp://HOST:PORT"`, whose workers have sbw-can and the profile).

The local cluster is threads by default: a task spends ~93 % of its time in the engine's
and the log parser's compiled code, which releases the GIL, so two threads replay ~1.8x
as fast as one (docs/fleet.md), without worker processes' start (Dask and the engine
imported and loaded in each, ~1.5 s) and with nothing pickled between them. Processes
(`processes=True`) isolate: a log that crashes the engine or exhausts memory takes down
its worker only, and its task runs again on another.

One log is one task; its result comes back, nothing else. Dask reschedules the tasks of
a worker that dies on another; a task that kills its workers over and over
(`KilledWorker`), or raises on every try, gives its exception as its result. Ctrl-C
cancels what is left and raises RunInterruptedError with the results done. Results come
back in the order of the logs given (path order: `sbw_can.fleet.inputs.expand`).
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sbw_can.fleet.table import row_of_error
from sbw_can.fleet.task import ReplaySettings, replay_row, setup

FLEET_EXTRA = "pip install 'sbw-can[fleet]'"
RETRIES = 2  # a task's exceptions retried on another worker before they are its result


class RunInterruptedError(KeyboardInterrupt):
    """Ctrl-C during a run, with the results done so far (replay: the rows, in path order).
    A KeyboardInterrupt still: a command that does not keep them ends as Ctrl-C ends it."""

    def __init__(self, rows: list[Any]) -> None:
        super().__init__(f"interrupted after {len(rows)} logs")
        self.rows = rows


def dask_client(workers: int | None, scheduler: str | None, processes: bool = False):
    """(client, cluster or None): a local cluster of `workers` threads in this process, or
    of as many worker processes with `processes` (default: the machine's cores), or a
    client of the cluster at `scheduler`. ValueError without Dask."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ValueError(f"many logs at once run on Dask, which is not installed: {FLEET_EXTRA}") from None
    if scheduler is not None:
        try:
            return Client(scheduler, timeout="10s"), None
        except OSError as exc:
            raise ValueError(f"--scheduler {scheduler}: {exc}") from exc
    n = workers or os.cpu_count() or 1
    # one worker of n threads, or n workers of one thread in processes of their own
    workers_threads = (n, 1) if processes else (1, n)
    cluster = LocalCluster(
        n_workers=workers_threads[0], threads_per_worker=workers_threads[1], processes=processes,
        dashboard_address=None, silence_logs=logging.ERROR,
    )  # fmt: skip
    return Client(cluster), cluster


@contextmanager
def session(workers: int | None, scheduler: str | None, processes: bool = False) -> Iterator[Any]:
    """A Dask client for several passes over the logs (closed, with its local cluster, at
    the end), or None for `workers=0` without a scheduler: this process."""
    if workers == 0 and scheduler is None:
        yield None
        return
    client, cluster = dask_client(workers, scheduler, processes)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def map_logs(
    client: Any,
    fn: Callable[..., Any],
    paths: list[str],
    *args: Any,
    take: Callable[[int, Any], None] | None = None,
    progress: str | None = None,
) -> list[Any]:
    """[fn(path, *args) for path in paths], on `client`'s cluster or (None) here; a task
    that raised on every try gives its exception. `take(i, result)` sees each as it
    comes; `progress`: a bar over the logs on standard error with this label. Ctrl-C:
    RunInterruptedError with the results done (in the order of paths)."""
    done: dict[int, Any] = {}
    bar = progress_bar(len(paths), progress is not None, desc=progress)

    def got(i: int, result: Any) -> None:
        done[i] = result
        bar.update(1)
        if take is not None:
            take(i, result)

    try:
        if client is None:
            for i, path in enumerate(paths):
                try:
                    result = fn(path, *args)
                except Exception as exc:  # as a cluster gives it: the log's result
                    result = exc
                got(i, result)
        else:
            _on_cluster(client, fn, paths, args, got)
    except KeyboardInterrupt:
        raise RunInterruptedError([done[i] for i in sorted(done)]) from None
    finally:
        bar.close()
    return [done[i] for i in range(len(paths))]


def _on_cluster(client: Any, fn: Callable[..., Any], paths: list[str], args: tuple, got) -> None:
    from dask.distributed import as_completed

    futures = []
    try:
        # The settings travel with each task (a calibration's kilobytes), not scattered once:
        # scattered data lost with the workers that held it cannot be made again, and every
        # task still needing it is cancelled (seen with a worker killed once per 50 tasks).
        futures = client.map(fn, paths, *[[a] * len(paths) for a in args], pure=False, retries=RETRIES)
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in as_completed(futures):
            try:
                result = fut.result()  # a result lost with its worker is made again: this waits for it
            except Exception as exc:  # raised on every try, or killed its workers (KilledWorker)
                result = exc
            got(index[fut.key], result)
            fut.release()
    finally:
        client.cancel(futures)  # what is left after Ctrl-C


def run(
    paths: Iterable[Path],
    settings: ReplaySettings,
    workers: int | None = None,
    scheduler: str | None = None,
    processes: bool = False,
    on_row: Callable[[dict[str, Any]], None] | None = None,
    progress: bool = False,
    client: Any = None,
) -> list[dict[str, Any]]:
    """The replay rows of `paths` (sorted by path). `on_row` gets each as it comes (in
    completion order); `client`: a Dask client of the caller's to run on (it stays open).
    Raises RunInterruptedError on Ctrl-C, ValueError for settings no log can run with."""
    todo = sorted(str(p) for p in paths)
    setup(settings)  # here first: bad settings are one clear error, not a row per log
    bar = progress_bar(len(todo), progress)
    frames = 0

    def take(i: int, row: Any) -> None:
        nonlocal frames
        if isinstance(row, BaseException):  # raised on every try, or killed its workers
            row = row_of_error(todo[i], setup(settings).profile, row, 0.0)
        rows.append(row)
        frames += row["frames"]
        bar.update(1)
        bar.set_postfix(frames=f"{frames / 1e6:.1f}M", refresh=False)
        if on_row is not None:
            on_row(row)

    rows: list[dict[str, Any]] = []
    try:
        if client is not None:
            map_logs(client, replay_row, todo, settings, take=take)
        else:
            with session(workers, scheduler, processes) as own:
                map_logs(own, replay_row, todo, settings, take=take)
    except RunInterruptedError:
        raise RunInterruptedError(sorted(rows, key=lambda r: r["path"])) from None
    finally:
        bar.close()
    return sorted(rows, key=lambda r: r["path"])


def progress_bar(total: int, enabled: bool, unit: str = "log", desc: str | None = None):
    """A tqdm bar on standard error over `total` logs (a silent one when not enabled)."""
    from tqdm import tqdm

    return tqdm(total=total, unit=unit, desc=desc, disable=not enabled, file=sys.stderr, dynamic_ncols=True)

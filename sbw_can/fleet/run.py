"""A fleet's tasks: serially in this process (`workers=0`), on a local Dask cluster
(`workers=N` threads in this process, or N worker processes), or on an existing cluster
(`scheduler="tcp://HOST:PORT"`, whose workers have sbw-can and the profile).

The local cluster is threads by default, on Dask's threaded scheduler: a task spends
~93 % of its time in the engine's and the log parser's compiled code, which releases the
GIL, so two threads replay ~1.8x as fast as one (docs/fleet.md). The threaded scheduler
costs 0.04 ms of the GIL a task and 0.1 s to import; dask.distributed's, in process,
1.5 ms a task and 0.3 s, which two cores feel. Processes (`processes=True`, a
distributed LocalCluster) isolate: a log that crashes the engine or exhausts memory
takes down its worker only, and its task runs again on another.

One log is one task; its result comes back, nothing else. A task that raises gives its
exception as its result (on a distributed cluster after RETRIES tries elsewhere); Dask
reschedules the tasks of a worker that dies on another, and a task that kills its
workers over and over gives `KilledWorker`. Ctrl-C cancels what is left (threads end the
log they are in) and raises RunInterruptedError with the results done. Results come back
in the order of the logs given (path order: `sbw_can.fleet.inputs.expand`).
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

from sbw_can.fleet.table import row_of_error
from sbw_can.fleet.task import ReplaySettings, replay_row, setup

FLEET_EXTRA = "pip install 'sbw-can[fleet]'"
NO_DASK = f"many logs at once run on Dask, which is not installed: {FLEET_EXTRA}"
RETRIES = 2  # a task's exceptions retried on another worker before they are its result


class RunInterruptedError(KeyboardInterrupt):
    """Ctrl-C during a run, with the results done so far (replay: the rows, in path order).
    A KeyboardInterrupt still: a command that does not keep them ends as Ctrl-C ends it."""

    def __init__(self, rows: list[Any]) -> None:
        super().__init__(f"interrupted after {len(rows)} logs")
        self.rows = rows


def dask_client(workers: int | None, scheduler: str | None, processes: bool = True):
    """(client, cluster or None): a distributed local cluster of `workers` worker
    processes (default: the machine's cores; without `processes`, of as many threads in
    this process), or a client of the cluster at `scheduler`. ValueError without Dask."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise ValueError(NO_DASK) from None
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


class LocalThreads(NamedTuple):
    """Where a session's logs run on Dask's threaded scheduler, `threads` in this process."""

    threads: int


@contextmanager
def session(workers: int | None, scheduler: str | None, processes: bool = False) -> Iterator[Any]:
    """Where several passes over the logs run: None for `workers=0` without a scheduler
    (this process, serially), LocalThreads for a local cluster of threads, else a Dask
    client (closed, with its local cluster, at the end). ValueError without Dask."""
    if workers == 0 and scheduler is None:
        yield None
        return
    if scheduler is None and not processes:
        try:
            import dask.threaded  # noqa: F401
        except ImportError:
            raise ValueError(NO_DASK) from None
        yield LocalThreads(workers or os.cpu_count() or 1)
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
                got(i, _result(fn, path, args))
        elif isinstance(client, LocalThreads):
            _on_threads(client.threads, fn, paths, args, got)
        else:
            _on_cluster(client, fn, paths, args, got)
    except KeyboardInterrupt:
        raise RunInterruptedError([done[i] for i in sorted(done)]) from None
    finally:
        bar.close()
    return [done[i] for i in range(len(paths))]


def _result(fn: Callable[..., Any], path: str, args: tuple) -> Any:
    """fn(path, *args), or the exception it raised: as a cluster gives it, the log's result."""
    try:
        return fn(path, *args)
    except Exception as exc:
        return exc


def _on_threads(threads: int, fn: Callable[..., Any], paths: list[str], args: tuple, got) -> None:
    from concurrent.futures import ThreadPoolExecutor

    from dask.threaded import get

    def posttask(key, result, dsk, state, worker_id) -> None:  # in this thread, as each task ends
        got(key[1], result)

    graph = {("log", i): (partial(_result, fn, path, args),) for i, path in enumerate(paths)}
    # dask.local's callbacks (start, start_state, pretask, posttask, finish), given to this
    # run only: not Callback's global registry, which another thread's run would share
    this_run_only = (None, None, None, posttask, None)
    # dask.local gives the pool no more tasks than it has threads: after Ctrl-C (raised
    # in this thread) only the logs under way run on, and nothing new starts
    pool = ThreadPoolExecutor(threads, thread_name_prefix="sbw-can-fleet")
    try:
        get(graph, list(graph), pool=pool, callbacks=[this_run_only])
    finally:
        pool.shutdown(wait=False, cancel_futures=True)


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

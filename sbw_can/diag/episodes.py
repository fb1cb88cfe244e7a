"""Daemon housekeeping: a failing operation logged once when it starts failing and once
when it recovers; the heap frozen once started, so that collections stay short."""

from __future__ import annotations

import gc
import logging


class Episodes:
    """Rate-limits the log of an operation that fails many times in a row (a bus down, a
    full queue): one warning at the first failure, one with the count at the recovery."""

    def __init__(self, log: logging.Logger, what: str) -> None:
        self.log, self.what, self.failures, self.since = log, what, 0, 0.0

    def failed(self, exc: Exception, now: float) -> None:
        if not self.failures:
            self.since = now
            self.log.warning("%s failed: %s (logged again when it recovers)", self.what, exc)
        self.failures += 1

    def ok(self, now: float) -> None:
        if self.failures:
            elapsed = now - self.since
            self.log.warning("%s recovered after %d failures in %.2f s", self.what, self.failures, elapsed)
            self.failures = 0


def freeze_heap() -> int:
    """Everything loaded so far (modules, numba's dispatchers, the engine) moves to the
    collector's permanent generation: a full collection then skips it, and its pause
    stays short of the 20 ms late-frame allowance (a full pass over the monitor's start-up
    heap takes 17-28 ms; scripts/bench_pauses.py). Collected first, so that the start-up's
    garbage is not frozen with it. Returns the number of objects frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()

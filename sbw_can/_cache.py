"""The disk cache of design-time products (calibrations, measurements, compiled DBC layouts).

Each entry is keyed by a hash of the code and data that produce it, so a stale entry is
never read; `$SBW_CAN_CACHE_DIR`, else `$XDG_CACHE_HOME/sbw-can`, else `~/.cache/sbw-can`.
An unwritable cache is skipped: the product is made again at the next start.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
from collections.abc import Callable
from importlib import resources
from pathlib import Path

log = logging.getLogger("sbw_can.cache")


def cache_dir() -> Path:
    if os.environ.get("SBW_CAN_CACHE_DIR"):
        return Path(os.environ["SBW_CAN_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "sbw-can"


def source_hash(*modules: str, data: tuple[str, ...] = (), extra: bytes = b"") -> str:
    """sha256 of the source of dotted `modules`, of files of sbw_can/data and of `extra`."""
    h = hashlib.sha256()
    for mod in modules:
        pkg, name = mod.rsplit(".", 1)
        h.update(resources.files(pkg).joinpath(f"{name}.py").read_bytes())
    for name in data:
        h.update(resources.files("sbw_can").joinpath("data", name).read_bytes())
    h.update(extra)
    return h.hexdigest()[:20]


def store(path: Path, write: Callable[[Path], None]) -> None:
    """Write a cache entry atomically (a temporary file renamed into place); never raises."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # the writer's own name: processes and a local cluster's threads may write one entry at once
        tmp = path.with_name(f".{os.getpid()}.{threading.get_ident()}.{path.name}")
        write(tmp)
        tmp.replace(path)
    except OSError as exc:
        log.debug("cache entry %s not written: %s", path.name, exc)

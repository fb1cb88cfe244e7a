"""numba's disk cache made safe against what a kernel inlines from other files.

numba keys a cached kernel by its own source file's time and size, not by the constants
and functions it compiles in from other modules: change `layout.py` and the kernels of
`core.py` would load from the cache with the old buffer offsets and compute garbage.
`flush_stale` drops the cached code of a module's kernels when a digest of every file
they depend on differs from the one stored beside that code, and the index of any kernel
that cannot be read (an empty or cut file: a process or a VM ended mid-write), which
numba would otherwise raise on at the first call; call it at the end of the module, after
its kernels are decorated and before any is called.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path
from typing import Any


def digest(files: Iterable[Path]) -> str:
    h = hashlib.sha256()
    for f in sorted(Path(p) for p in files):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:24]


def flush_stale(namespace: dict[str, Any], depends: Iterable[Path]) -> None:
    """Flush the disk cache of the numba kernels defined in `namespace` (a module's
    globals()) when `depends` changed since they were cached. Never raises: a cache that
    cannot be read or written is numba's to handle (it then compiles)."""
    module = namespace["__name__"]
    kernels = [
        v for v in namespace.values() if hasattr(v, "_cache") and getattr(v, "__module__", None) == module
    ]
    if not kernels:
        return
    want = digest(depends)
    try:
        stamp = Path(kernels[0]._cache.cache_path) / f"{module}.depends"
        if stamp.is_file() and stamp.read_text() == want:
            for k in kernels:
                if not _index_readable(k):
                    k._cache.flush()
            return
        for k in kernels:
            k._cache.flush()
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(want)
    except OSError:
        pass


def _index_readable(kernel: Any) -> bool:
    """The kernel's cache index loads (or there is none yet)."""
    try:
        kernel._cache._cache_file._load_index()
    except FileNotFoundError:
        return True
    except Exception:  # any unpickling error: the index is not usable
        return False
    return True

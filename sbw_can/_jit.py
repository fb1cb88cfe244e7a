"""The decorator of the service's compiled kernels (bus codec, candump, monitor engine)."""

from __future__ import annotations

import sys
from pathlib import Path

from numba import njit


def _load_numba_numpy_support() -> None:
    """numba loads its numpy support at the first compile or cache load, and that probes
    scipy for BLAS: importing scipy.linalg is 0.4 s, a third of a replay's start-up, for
    np.dot, which these kernels do not use. Load it now with scipy hidden from the probe;
    numba probes again when something does compile np.dot, so nothing is lost."""
    if "scipy.linalg" in sys.modules or "numba.np.arraymath" in sys.modules:
        return
    sys.modules["scipy.linalg"] = None  # type: ignore[assignment]  # its import -> ImportError
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        del sys.modules["scipy.linalg"]


_load_numba_numpy_support()

# These kernels allocate nothing, so they run without numba's reference counting: with
# it, every call increfs and decrefs each array argument (atomic operations), which cost
# more than the work itself (147 of 181 ns a frame in rx_check). `_nrt` is numba's own
# switch for that; it is not in numba's documentation, so pyproject.toml bounds numba.
kernel = njit(cache=True, nogil=True, _nrt=False)

_ROOT = Path(__file__).resolve().parent
# What the service's kernels compile in: the core, and the modules that define kernels or
# constants they read (a kernel module calls `flush_stale(globals(), KERNEL_SOURCES)` at its end).
KERNEL_SOURCES = (
    *(_ROOT.parent / "firmware_model").glob("*.py"),
    _ROOT / "_jit.py",
    *(_ROOT / "bus" / m for m in ("wire.py", "crc.py", "frames.py", "candump.py", "contract.py")),
    *(_ROOT / "diag" / m for m in ("feed.py", "sampling.py", "inputs.py")),
    *(
        _ROOT / "sim" / m
        for m in ("emulator.py", "plant.py", "eps.py", "scenario.py", "params.py", "bounds.py")
    ),
)

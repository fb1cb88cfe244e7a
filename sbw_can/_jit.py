"""The decorator of the service's compiled kernels (bus codec, candump, monitor engine)."""

from __future__ import annotations

import sys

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

"""The line bound a threshold's fit reads from fault-free samples, compiled.

A threshold of the form thr0 + g E (E: the excitation, sbw_can.sim.campaign) clears
every fault-free sample when thr0 >= max_k(f[k] - g e[k]); the fit takes that maximum for
each candidate gain of a grid. As one array expression it built two temporaries of
samples x candidates per residual (9.5 ms for a 15 s log's 3,000 samples, most of a
fleet calibration's reduction, under the GIL); this kernel keeps a row of maxima and
releases the GIL, with the same products and differences, so the same bits.
"""

from __future__ import annotations

import numpy as np

from firmware_model.kernel_cache import flush_stale
from sbw_can._jit import KERNEL_SOURCES, kernel


@kernel
def _line_bound_into(f, e, gains, out):
    for k in range(f.shape[0]):
        for j in range(f.shape[1]):
            for c in range(gains.shape[1]):
                v = f[k, j] - e[k] * gains[j, c]
                if v > out[j, c] or v != v:  # a NaN sample stays NaN, as numpy's max keeps it
                    out[j, c] = v


def line_bound(f: np.ndarray, e: np.ndarray, gains: np.ndarray) -> np.ndarray:
    """max_k(f[k, j] - g e[k]) per column j of f (samples x residuals) and candidate g of
    gains[j]: the lowest thr0 of each line thr0 + g e above every sample. ValueError
    without a sample, as numpy's max of nothing."""
    if f.shape[0] == 0:
        raise ValueError("a line bound of no sample")
    out = np.full((f.shape[1], gains.shape[1]), -np.inf)
    f, e, gains = (np.ascontiguousarray(a, dtype=np.float64) for a in (f, e, gains))
    _line_bound_into(f, e, gains, out)
    return out


flush_stale(globals(), KERNEL_SOURCES)  # cached kernels are stale when what they compile in changes

"""Quantiles of the int64 rings the loops, the link and the relay keep (array('q'))."""
from __future__ import annotations

import numpy as np


def ring_quantiles(ring, n: int | None = None, qs=(0.50, 0.99)) -> list[float]:
    """Quantiles ``qs`` of the first ``n`` (default: all) entries of an int64 buffer, with
    numpy's linear interpolation (``np.quantile``'s default); NaN each if ``n`` is 0. One
    ``np.partition`` in place of a sort: 34 us against ``np.quantile``'s 96 us on the link's
    4,096 delays, and 10x faster than ``sorted()`` at 2,000."""
    n = len(ring) if n is None else n
    if n == 0:
        return [float("nan")] * len(qs)
    pos = [q * (n - 1) for q in qs]
    ks = sorted({k for p in pos for k in (int(p), min(int(p) + 1, n - 1))})
    a = np.partition(np.frombuffer(ring, dtype=np.int64, count=n), ks)
    out = []
    for p in pos:
        lo = int(p)
        v_lo = float(a[lo])
        out.append(v_lo + (float(a[min(lo + 1, n - 1)]) - v_lo) * (p - lo))
    return out

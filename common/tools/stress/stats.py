"""Statistics of a cell (one controller x condition over its seeds): the stable fraction with its
Wilson interval, the median and p95 of each metric with percentile-bootstrap intervals."""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Any

from common.tools.stress.grid import Grid

# the metrics of a cell (cell_stats by default) and of the report's tables
REPORT_COLUMNS = [  # (metric key, header, format)
    ("sync_error_rms_m", "sync RMS (mm)", "mm"),
    ("sync_error_after_release_max_m", "sync max after release (mm)", "mm"),
    ("delayed_tracking_rms_m", "delayed tracking RMS (mm)", "mm"),
    ("chattering_index", "chattering (N/step)", "{:.3g}"),
    ("peak_force_n", "peak force (N)", "{:.3g}"),
    ("growth_ratio", "growth ratio", "{:.2f}"),
]

CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0  # the report's intervals are reproducible
QUANTILES = (0.5, 0.95)  # median, p95
# a diverged run's metric counts as +inf (worse than any stable run); scipy's bootstrap needs
# finite numbers, so it carries this stand-in, and anything above half of it reads back as inf
_DIVERGED = sys.float_info.max / 4


@dataclass
class CellStats:
    """One controller x condition over its seeds. Intervals are (low, high) at CONFIDENCE; None
    with fewer than 2 runs. Quantiles count a diverged run as +inf; failed runs are left out."""
    runs: int  # runs that finished (stable or diverged)
    stable: int
    failed: int
    stable_ci: tuple[float, float] | None  # Wilson score interval of the stable fraction
    diverged_at_s: list[float]  # when each diverged run diverged
    # metric -> {"median": v, "median_ci": (lo, hi) | None, "p95": v, "p95_ci": ...}
    metrics: dict[str, dict[str, Any]]

    @property
    def stable_frac(self) -> float:
        return self.stable / self.runs if self.runs else math.nan


def _quantiles(x, axis=-1):
    import numpy as np

    return np.quantile(x, QUANTILES, axis=axis)


def _from_sample(v: float) -> float:
    return math.inf if v >= _DIVERGED / 2 else float(v)


def cell_stats(rows: list[dict], metrics: list[str] | None = None) -> CellStats:
    import warnings

    import numpy as np
    from scipy import stats

    metrics = metrics if metrics is not None else [k for k, _, _ in REPORT_COLUMNS]
    done = [r for r in rows if r.get("status") != "error"]
    n, div = len(done), [r for r in done if r.get("status") == "diverged"]
    k = n - len(div)
    ci = None
    if n:
        w = stats.binomtest(k, n).proportion_ci(confidence_level=CONFIDENCE, method="wilson")
        ci = (float(w.low), float(w.high))
    out: dict[str, dict[str, Any]] = {}
    for key in metrics:
        x = []
        for r in done:
            v = r.get(key)
            if r.get("status") == "diverged":
                x.append(_DIVERGED)
            elif isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                x.append(float(v))
        entry: dict[str, Any] = {"n": len(x)}
        if not x:
            out[key] = entry | {"median": None, "median_ci": None, "p95": None, "p95_ci": None}
            continue
        a = np.asarray(x)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # degenerate samples (all equal): the interval is the value
            point = _quantiles(a)
            bounds = None
            if len(a) >= 2:
                res = stats.bootstrap((a,), _quantiles, n_resamples=BOOTSTRAP_RESAMPLES, vectorized=True,
                                      confidence_level=CONFIDENCE, method="percentile",
                                      rng=np.random.default_rng(BOOTSTRAP_SEED))
                bounds = res.confidence_interval
        for qi, name in enumerate(("median", "p95")):
            entry[name] = _from_sample(point[qi])
            entry[f"{name}_ci"] = None if bounds is None else (
                _from_sample(bounds.low[qi]), _from_sample(bounds.high[qi]))
        out[key] = entry
    return CellStats(n, k, len(rows) - n, ci, [r.get("diverged_at_s") for r in div], out)


def grid_cells(grid: Grid, rows: list[dict]) -> dict[tuple[str, str], CellStats]:
    """(controller, condition) -> the cell's statistics, for every cell of the grid."""
    by: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        by.setdefault((r["controller"], r["condition"]), []).append(r)
    return {(c.name, k.name): cell_stats(by.get((c.name, k.name), []))
            for c in grid.controllers for k in grid.conditions}

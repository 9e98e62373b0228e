"""Statistics and targets of the bench: quantiles, latency summaries, ratios, target checks."""
from __future__ import annotations

import math

# (key in the flat results, comparison, bound, description)
TARGETS = (
    ("lockstep_realtime_factor", ">=", 20.0, "lockstep speed, default controller (sim s / wall s)"),
    ("side_step_over_dart_step", "<=", 6.0, "one side step / one DART step (median, same run)"),
    ("realtime_fifo_missed_deadlines", "<=", 0.0, "missed deadlines at 1 kHz with SCHED_FIFO (both sides)"),
    ("realtime_normal_missed_fraction", "<=", 0.001, "missed-deadline fraction at 1 kHz, normal scheduling"),
    ("realtime_fifo_period_error_p99_us", "<=", 100.0, "p99 period error with SCHED_FIFO (worst side, us)"),
    ("realtime_normal_period_error_p99_us", "<=", 100.0, "p99 period error, normal scheduling (worst side, us)"),
    ("relay_release_error_p99_us", "<=", 250.0, "relay release error p99 (us, SCHED_FIFO run)"),
    # the demo with its defaults (real-time priority where permitted: the SCHED_FIFO run here)
    ("realtime_fifo_missed_over_floor", "<=", 2.0, "missed deadlines, demo / the bare floor loops' (same run)"),
    ("realtime_fifo_sim_over_wall_min", ">=", 0.999, "simulated / wall time, worst side (SCHED_FIFO run)"),
    ("realtime_fifo_cpu_total_cores", "<=", 1.2, "CPU of the four demo processes (cores, SCHED_FIFO run)"),
    ("packet_path_latency_over_bare_zenoh", "<=", 1.2, "our packet path p50 / bare zenoh p50"),
    ("executor_cluster_overhead", "<=", 0.10, "sweep runs/s lost on a loopback Dask cluster vs the local pool"),
)


def quantile(values, q: float) -> float:
    """Linear-interpolated quantile (numpy's default method) of any sequence; NaN if empty."""
    v = sorted(values)
    n = len(v)
    if n == 0:
        return float("nan")
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"q must be in [0, 1], got {q}")
    pos = q * (n - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, n - 1)
    return float(v[lo] + (v[hi] - v[lo]) * (pos - lo))


def latency_stats(samples_ns, discard: int = 0) -> dict:
    """p50/p99/max/mean in microseconds of a sequence of durations or latencies in ns,
    after dropping the first ``discard`` samples (warm-up)."""
    v = list(samples_ns)[discard:]
    if not v:
        return {"n": 0, "p50_us": None, "p99_us": None, "max_us": None, "mean_us": None}
    return {"n": len(v), "p50_us": quantile(v, 0.5) / 1e3, "p99_us": quantile(v, 0.99) / 1e3,
            "max_us": max(v) / 1e3, "mean_us": sum(v) / len(v) / 1e3}


def step_stats(samples_ns) -> dict:
    """median/p99 (us) of back-to-back call durations in ns."""
    s = latency_stats(samples_ns)
    return {"median_us": s["p50_us"], "p99_us": s["p99_us"], "n": s["n"]}


def ratio(a, b) -> float | None:
    """a / b, or None when either is missing or b is not > 0."""
    if a is None or b is None or not (isinstance(a, (int, float)) and isinstance(b, (int, float))):
        return None
    if not (math.isfinite(a) and math.isfinite(b)) or b <= 0:
        return None
    return a / b


def missed_fraction(missed: int, steps: int) -> float:
    """Missed deadlines over the deadlines that passed (steps taken + missed)."""
    total = steps + missed
    return missed / total if total > 0 else 0.0


def check_target(value, op: str, bound: float) -> bool | None:
    if value is None or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return value >= bound if op == ">=" else value <= bound

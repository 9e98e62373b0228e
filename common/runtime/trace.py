"""Per-step traces of a real-time side, and both sides' traces on one time grid."""
from __future__ import annotations

import math
from collections import deque
from pathlib import Path

import numpy as np

from common.control.side import ROW_LAYOUT, ROW_WIDTH

TRACE_FIELDS = {"chi": 3, "chi_dot": 3, "chi_hat": 3, "chi_dot_hat": 3, "theta_hat": 3, "theta_true": 3,
                "s": 3, "u": 3, "tau": 3, "force_ext": 3, "x_d": 6,
                # the force channel (common.control.architecture.ForceChannel): the packet's
                # force, the master's rendered F_r, W of the flow the side observes
                "force_sent": 3, "force_rendered": 3, "energy_j": 1}


# the trace fields not in a StepRecord's row (ROW_LAYOUT): the force channel's
_CHANNEL_FIELDS = {k: n for k, n in TRACE_FIELDS.items() if k not in {name for name, _, _ in ROW_LAYOUT}}


class TraceBuffer:
    """Per-step record of one side (the lockstep's trace, one side), in chunks of
    preallocated arrays so appending costs no allocation per step; bounded by
    ``max_steps`` (the oldest chunks are dropped beyond it). A step's record goes in as
    its one 36-float row (``StepRecord.row``), split into fields by ``arrays()``: one copy
    a step instead of one per field (the cost of each: see common/tools/bench/BENCHMARKS.md,
    "Runtime, transport and loops")."""

    CHUNK = 4096

    def __init__(self, max_steps: int = 3_600_000):
        self.max_chunks = max(1, max_steps // self.CHUNK)
        self.chunks: deque[dict] = deque()
        self._i = self.CHUNK

    def _new_chunk(self) -> dict:
        c = {"row": np.full((self.CHUNK, ROW_WIDTH), np.nan)}
        c.update({k: np.full((self.CHUNK, n), np.nan) for k, n in _CHANNEL_FIELDS.items()})
        c["safe"] = np.zeros(self.CHUNK, dtype=bool)
        c["sample_ns"] = np.zeros(self.CHUNK, dtype=np.int64)
        c["j"] = np.zeros(self.CHUNK, dtype=np.int64)
        c["sim_ns"] = np.zeros(self.CHUNK, dtype=np.int64)   # the side's simulated time at the step
        if len(self.chunks) >= self.max_chunks:
            self.chunks.popleft()
        self.chunks.append(c)
        self._i = 0
        return c

    def append(self, rec, j: int, sample_ns: int, safe: bool, channel=None, sim_ns: int | None = None) -> None:
        c = self.chunks[-1] if self._i < self.CHUNK else self._new_chunk()
        i = self._i
        c["row"][i] = rec.row()
        if channel is not None:
            c["force_sent"][i] = channel.sent_force
            c["force_rendered"][i] = channel.record[0]
            c["energy_j"][i] = channel.record[1]
        c["safe"][i] = safe
        c["sample_ns"][i] = sample_ns
        c["j"][i] = j
        c["sim_ns"][i] = sim_ns if sim_ns is not None else -1
        self._i = i + 1

    def arrays(self) -> dict:
        if not self.chunks:
            out = {k: np.zeros((0, n)) for k, n in TRACE_FIELDS.items()}
            out.update(safe=np.zeros(0, bool), sample_ns=np.zeros(0, np.int64), j=np.zeros(0, np.int64),
                       sim_ns=np.zeros(0, np.int64))
            return out
        parts = list(self.chunks)
        last = self._i
        out = {k: np.concatenate([p[k] for p in parts[:-1]] + [parts[-1][k][:last]]) for k in parts[0]}
        row = out.pop("row")
        for name, a, w in ROW_LAYOUT:
            out[name] = row[:, a:a + w].copy()
        return out


def combined_trace(master: dict, slave: dict, h_s: float) -> dict:
    """Both sides' per-step traces on one time grid, in ``common.metrics`` trace keys.

    The two processes start at different moments, so their sample indices do not line
    up; their sample times (one monotonic clock) do. The grid starts at the master's
    first step (t_s = 0 is where its operator script starts, as in the lockstep) and
    covers the time both sides ran, at h; each vector is linearly interpolated,
    ``safe`` taken from the nearest step. Empty when either side recorded no step (a
    process that failed to start)."""
    if len(master["sample_ns"]) == 0 or len(slave["sample_ns"]) == 0:
        t0, tm, ts, n, lo = 0, np.zeros(0), np.zeros(0), 0, 0.0
    else:
        t0 = int(master["sample_ns"][0])
        tm = (master["sample_ns"] - t0) / 1e9
        ts = (slave["sample_ns"] - t0) / 1e9
        lo, hi = max(tm[0], ts[0], 0.0), min(tm[-1], ts[-1])
        n = max(int(math.floor((hi - lo) / h_s)) + 1, 0) if hi > lo else 0
    grid = lo + np.arange(n) * h_s
    out = {"t_s": grid}
    for side, tr, t in (("m", master, tm), ("s", slave, ts)):
        for k, w in TRACE_FIELDS.items():
            a = tr[k] if k in tr else np.full((len(t), w), np.nan)  # a trace from before the field
            out[f"{k}_{side}"] = np.column_stack([np.interp(grid, t, a[:, c]) for c in range(a.shape[1])]) \
                if n else np.zeros((0, a.shape[1]))
        idx = np.clip(np.searchsorted(t, grid), 0, len(t) - 1)
        out[f"safe_{side}"] = tr["safe"][idx] if n else np.zeros(0, bool)
    # the lockstep's names for the force channel (common.tools.sim EXTRA_LAYOUT)
    out["f_h_m"] = out["force_sent_m"]
    out["f_render_m"] = out["force_rendered_m"]
    out["f_e_sent_s"] = out["force_sent_s"]
    out["energy_left_j"] = out["energy_j_m"][:, 0]
    out["energy_right_j"] = out["energy_j_s"][:, 0]
    return out


def load_side_trace(path: str | Path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}

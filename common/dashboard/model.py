"""The dashboard's pure parts: kinematics, ring buffers, derived series, messages.

No Viser and no Zenoh here (only numpy, json, threading), so all of it is unit-tested
without a browser or a network (tests/test_dashboard.py).

Time base. Master and slave stamp telemetry with their own sample time ``t_s`` (each
starts at 0 when its process starts) and their own monotonic clock; neither is shared
with the other side or the dashboard in general (multi-host). The dashboard therefore
puts both sides on ONE axis: the dashboard's monotonic clock at arrival. Telemetry
crosses loopback or the LAN in well under a plot pixel (~1 ms vs 10 s / 400 px), so
comparing the two sides at equal arrival time is what the sync error needs. Plots are
sampled at the render rate (sample-and-hold of the newest message of each side).

Metrics follow common/ALGORITHM.md 'Metrics' (the same definitions as ``common.metrics``):
- sync error ``|chi_m(t) - chi_s(t)|`` over (x, y);
- delayed tracking error ``|chi_s(t) - chi_m(t - T_m)|`` over (x, y), with T_m the
  delay of the slave's reference: its link's playout D, else the m->s delay it measures
  (p50, latest mode), else the relay's configured delay, else 0;
- position estimation error ``|chi - chi_hat|`` over (x, y), per side.
"""
from __future__ import annotations

import collections
import json
import math
import threading
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from common.runtime import telemetry

SIDES = ("master", "slave")
SHORT = {"master": "m", "slave": "s"}
DIRECTIONS = ("m2s", "s2m")
# Which side receives each direction's packets (its link counts them).
RECEIVER = {"m2s": "slave", "s2m": "master"}
AXES = ("x", "y", "phi")
# The relay's impairment fields a dashboard may set, with slider ranges (min, max, step).
IMPAIRMENT_FIELDS: dict[str, tuple[float, float, float]] = {
    "delay_ms": (0.0, 1000.0, 1.0),
    "jitter_ms": (0.0, 200.0, 0.5),
    "loss_pct": (0.0, 50.0, 0.1),
    "reorder_pct": (0.0, 50.0, 0.1),
    "duplicate_pct": (0.0, 20.0, 0.1),
    "corrupt_pct": (0.0, 20.0, 0.1),
}
OPERATOR_MODES = ("script", "pause", "drag")
# A side whose telemetry (50 Hz) is older than this is drawn stale (grey) and shaded in the plots.
STALE_AFTER_S = 0.5
RECENT_S = 5.0  # the link health's recent window
DEFAULT_LINK_LENGTHS_M = (2.05, 2.05, 0.5)


# ---------------------------------------------------------------------------- kinematics


def joint_positions(q: Sequence[float], link_lengths_m: Sequence[float] = DEFAULT_LINK_LENGTHS_M) -> np.ndarray:
    """Planar nR arm, base at the origin: (n+1, 2) positions of base, joints 2..n, tip.

    Joint i rotates about z; absolute link angles are cumulative sums of q.
    """
    q = np.asarray(q, dtype=float)
    lengths = np.asarray(link_lengths_m, dtype=float)
    if q.shape != lengths.shape:
        raise ValueError(f"q has {q.size} joints but link_lengths_m has {lengths.size}")
    a = np.cumsum(q)
    steps = np.stack([lengths * np.cos(a), lengths * np.sin(a)], axis=1)
    return np.vstack([np.zeros((1, 2)), np.cumsum(steps, axis=0)])


def end_effector_pose(q: Sequence[float], link_lengths_m: Sequence[float] = DEFAULT_LINK_LENGTHS_M) -> np.ndarray:
    """(x, y, phi) of the tip: the task coordinates chi of ``common.plant.arm``."""
    p = joint_positions(q, link_lengths_m)
    return np.array([p[-1, 0], p[-1, 1], float(np.sum(q))])


def yaw_quaternion(phi: float) -> np.ndarray:
    """wxyz of a rotation by phi about z."""
    return np.array([math.cos(phi / 2.0), 0.0, 0.0, math.sin(phi / 2.0)])


def yaw_of_quaternion(wxyz: Sequence[float]) -> float:
    """Rotation about z of a quaternion (its yaw; roll and pitch are ignored)."""
    w, x, y, z = (float(v) for v in wxyz)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def target_from_gizmo(position: Sequence[float], wxyz: Sequence[float], base_offset: Sequence[float]) -> list[float]:
    """Operator target [x, y, phi] in the master's frame from a gizmo pose in the scene."""
    return [float(position[0]) - float(base_offset[0]), float(position[1]) - float(base_offset[1]),
            yaw_of_quaternion(wxyz)]


def gizmo_from_target(target: Sequence[float], base_offset: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Scene (position, wxyz) of a gizmo at target [x, y, phi] of the master."""
    pos = np.array([target[0] + base_offset[0], target[1] + base_offset[1], base_offset[2]], dtype=float)
    return pos, yaw_quaternion(float(target[2]))


# ---------------------------------------------------------------------------- buffers


class TimeRing:
    """Fixed-capacity ring of (t, row) samples; the oldest is overwritten when full.

    Not thread-safe: only the render thread touches it.
    """

    def __init__(self, capacity: int, width: int):
        if capacity < 1 or width < 1:
            raise ValueError("capacity and width must be >= 1")
        self._t = np.zeros(capacity)
        self._v = np.zeros((capacity, width))
        self._next = 0
        self._n = 0

    @property
    def capacity(self) -> int:
        return len(self._t)

    def __len__(self) -> int:
        return self._n

    def clear(self) -> None:
        self._next = 0
        self._n = 0

    def append(self, t: float, row: Iterable[float]) -> None:
        self._t[self._next] = t
        self._v[self._next] = row
        self._next = (self._next + 1) % self.capacity
        self._n = min(self._n + 1, self.capacity)

    def last_time(self) -> float | None:
        return float(self._t[self._next - 1]) if self._n else None

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """All stored samples, oldest first (copies)."""
        if self._n < self.capacity:
            return self._t[:self._n].copy(), self._v[:self._n].copy()
        order = np.r_[self._next:self.capacity, 0:self._next]
        return self._t[order], self._v[order]

    def window(self, span_s: float, t_now: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Samples with t_now - span_s <= t <= t_now, oldest first (t_now: the newest); only
        the rows kept are copied."""
        n, cap = self._n, self.capacity
        if n < cap:
            order = None
            t = self._t[:n]
        else:
            order = np.concatenate((np.arange(self._next, cap), np.arange(self._next)))
            t = self._t[order]
        if not n:
            return t.copy(), self._v[:0].copy()
        end = t[-1] if t_now is None else t_now
        sel = np.flatnonzero((t >= end - span_s) & (t <= end))
        return t[sel], self._v[sel if order is None else order[sel]]

    def value_at(self, t_query: float) -> np.ndarray | None:
        """Row linearly interpolated at t_query (held at the ends); None when empty."""
        n, cap = self._n, self.capacity
        if not n:
            return None
        order = np.arange(n) if n < cap else np.concatenate((np.arange(self._next, cap), np.arange(self._next)))
        t = self._t[order]
        i = int(np.searchsorted(t, t_query, side="right"))  # t[i-1] <= t_query < t[i]
        if i <= 0 or n == 1:
            return self._v[order[0]].copy()
        if i >= n:
            return self._v[order[-1]].copy()
        t0, t1 = t[i - 1], t[i]
        a, b = self._v[order[i - 1]], self._v[order[i]]
        w = 0.0 if t1 <= t0 else (t_query - t0) / (t1 - t0)
        return a + (b - a) * w


class Inbox:
    """Thread-safe mailbox from Zenoh callbacks (which only store) to the render thread.

    Bounded: if the render thread stalls, the oldest messages are dropped (and counted),
    never memory.
    """

    def __init__(self, maxlen: int = 4096):
        self._q: collections.deque = collections.deque(maxlen=maxlen)
        self._lock = threading.Lock()
        self.overflowed = 0

    def put(self, topic: str, payload: bytes, t_arrival_s: float) -> None:
        with self._lock:
            if len(self._q) == self._q.maxlen:
                self.overflowed += 1
            self._q.append((topic, payload, t_arrival_s))

    def drain(self) -> list[tuple[str, bytes, float]]:
        with self._lock:
            items = list(self._q)
            self._q.clear()
        return items


# ---------------------------------------------------------------------------- derived rows


def _columns() -> list[str]:
    cols = []
    for side in SIDES:
        k = SHORT[side]
        for name in ("chi", "x_d", "s", "band", "theta_hat", "theta_true", "u"):
            cols += [f"{name}_{k}_{a}" for a in AXES]
        cols += [f"pos_est_err_{k}", f"safe_{k}", f"stale_{k}"]
        cols += [f"f_sent_{k}_{a}" for a in AXES] + [f"energy_{k}"]
    cols += ["f_render_m_" + a for a in AXES]
    cols += ["sync_err", "track_err", "track_delay_s", "shade"]
    for d in DIRECTIONS:  # the delay timeline (ms): configured, measured p50, playout D; shading
        cols += [f"delay_cfg_{d}", f"delay_p50_{d}", f"delay_D_{d}", f"shade_{d}"]
    return cols


COLUMNS: list[str] = _columns()
COL: dict[str, int] = {c: i for i, c in enumerate(COLUMNS)}


def _vec3(msg: Mapping[str, Any] | None, key: str) -> np.ndarray:
    """A 3-vector field (first 3 entries), NaN where missing or null."""
    out = np.full(3, np.nan)
    if msg is None:
        return out
    v = msg.get(key)
    if isinstance(v, (list, tuple)):
        for i, x in enumerate(v[:3]):
            if isinstance(x, (int, float)) and not isinstance(x, bool):
                out[i] = float(x)
    return out


def surface_segment(slave: Mapping[str, Any] | None, half_length_m: float = 1.5) -> np.ndarray | None:
    """The surface the slave touches (its environment kind's, ``common.kinds``) as a (2, 2)
    segment in its task plane along it, centred on the slave's tip ``chi`` projected onto it
    (on the surface's own point without ``chi``), from its telemetry's ``surface``; None in free
    space or for a normal that is not a unit vector."""
    wall = slave.get("surface") if slave is not None else None
    if not isinstance(wall, Mapping):
        return None
    try:
        nx, ny = (float(v) for v in wall["normal"])
        px, py = (float(v) for v in wall["point_m"])
    except (KeyError, TypeError, ValueError):
        return None
    # the slave's environment kind sends its surface's unit normal; anything else is not drawn
    if not all(math.isfinite(v) for v in (nx, ny, px, py)) or abs(math.hypot(nx, ny) - 1.0) > 1e-6:
        return None
    tx, ty = -ny, nx
    chi = slave.get("chi")
    try:  # centred where the slave's tip is along the surface (its own point may be metres away)
        along = (float(chi[0]) - px) * tx + (float(chi[1]) - py) * ty
    except (TypeError, ValueError, IndexError):
        along = 0.0
    if math.isfinite(along):
        px, py = px + along * tx, py + along * ty
    return np.array([[px - half_length_m * tx, py - half_length_m * ty],
                     [px + half_length_m * tx, py + half_length_m * ty]])


def position_error(a: np.ndarray, b: np.ndarray) -> float:
    """|a - b| over (x, y): NaN if either is missing."""
    return float(np.hypot(a[0] - b[0], a[1] - b[1]))


def tracking_delay_s(slave: Mapping[str, Any] | None, netem: Mapping[str, Any] | None) -> float:
    """T_m for the delayed tracking error: the delay the slave's reference has, i.e. its
    link's playout D (playout mode: X_d,s(t) = chi_m(t - D), whatever the jitter), else its
    measured m->s delay p50 (latest mode), else the relay's configured m2s delay, else 0."""
    if slave is not None:
        link = slave.get("link") or {}
        for key in ("playout_delay_ms", "delay_p50_ms"):
            d = link.get(key)
            if isinstance(d, (int, float)) and not isinstance(d, bool) and math.isfinite(d):
                return max(0.0, float(d) / 1e3)
    if netem is not None:
        imp = ((netem.get("m2s") or {}).get("impairment") or {})
        d = imp.get("delay_ms")
        if isinstance(d, (int, float)) and math.isfinite(d):
            return max(0.0, float(d) / 1e3)
    return 0.0


def _num(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


def derive_row(master: Mapping[str, Any] | None, slave: Mapping[str, Any] | None,
               chi_m_delayed: np.ndarray | None, delay_s: float,
               netem: Mapping[str, Any] | None = None, stale: Mapping[str, bool] | None = None) -> np.ndarray:
    """One plot row (COLUMNS) from the newest message of each side.

    ``chi_m_delayed`` is the master's task position T_m ago (from its history); ``stale``:
    which sides' telemetry stopped (``STALE_AFTER_S``). Missing values are NaN. The shade
    columns are 1 where a plot is shaded: ``shade`` when a side is stale or safe,
    ``shade_<direction>`` when either side is stale (a frozen receiver measures nothing) or
    its receiver is safe.
    """
    row = np.full(len(COLUMNS), np.nan)
    chis = {}
    for side, msg in (("master", master), ("slave", slave)):
        k = SHORT[side]
        for name in ("chi", "x_d", "s", "band", "theta_hat", "theta_true", "u"):
            i = COL[f"{name}_{k}_x"]
            row[i:i + 3] = _vec3(msg, name)
        chi = _vec3(msg, "chi")
        chis[side] = chi
        row[COL[f"pos_est_err_{k}"]] = position_error(chi, _vec3(msg, "chi_hat"))
        if msg is not None:
            row[COL[f"safe_{k}"]] = 1.0 if msg.get("safe") else 0.0
            fc = msg.get("force_channel")
            if isinstance(fc, Mapping):
                i = COL[f"f_sent_{k}_x"]
                row[i:i + 3] = _vec3(fc, "force_sent")
                e = fc.get("energy_j")
                if isinstance(e, (int, float)) and not isinstance(e, bool):
                    row[COL[f"energy_{k}"]] = float(e)
                if side == "master":
                    i = COL["f_render_m_x"]
                    row[i:i + 3] = _vec3(fc, "force_rendered")
        row[COL[f"stale_{k}"]] = 1.0 if (stale or {}).get(side) else 0.0
    row[COL["sync_err"]] = position_error(chis["master"], chis["slave"])
    if chi_m_delayed is not None:
        row[COL["track_err"]] = position_error(chis["slave"], np.asarray(chi_m_delayed, dtype=float))
    row[COL["track_delay_s"]] = delay_s
    bad = {side: row[COL[f"stale_{SHORT[side]}"]] == 1.0 or row[COL[f"safe_{SHORT[side]}"]] == 1.0
           for side in SIDES}
    row[COL["shade"]] = 1.0 if any(bad.values()) else 0.0
    for d in DIRECTIONS:
        recv = RECEIVER[d]
        sender = "master" if recv == "slave" else "slave"
        link = ((slave if recv == "slave" else master) or {}).get("link") or {}
        imp = (((netem or {}).get(d) or {}).get("impairment") or {})
        row[COL[f"delay_cfg_{d}"]] = _num(imp.get("delay_ms"))
        row[COL[f"delay_p50_{d}"]] = _num(link.get("delay_p50_ms"))
        row[COL[f"delay_D_{d}"]] = _num(link.get("playout_delay_ms"))
        row[COL[f"shade_{d}"]] = 1.0 if (row[COL[f"stale_{SHORT[sender]}"]] == 1.0
                                         or row[COL[f"stale_{SHORT[recv]}"]] == 1.0
                                         or row[COL[f"safe_{SHORT[recv]}"]] == 1.0) else 0.0
    return row


# ---------------------------------------------------------------------------- plots


@dataclass(frozen=True)
class SeriesSpec:
    label: str
    column: str          # may contain "{a}": the selected task axis
    side: str | None     # "master" | "slave" | None: picks the colour
    dash: bool = False   # ground truth / references / bands are dashed (the legend says so)
    sign: float = 1.0    # -1 draws the negative band; any factor: a unit change (m -> mm)
    scale: str = "y"     # "y": the left axis; "y2": the right one (PlotSpec.y2_label)

    @property
    def legend(self) -> str:
        return f"{self.label} (dashed)" if self.dash else self.label


@dataclass(frozen=True)
class PlotSpec:
    name: str
    title: str
    unit: str            # of the left axis
    series: tuple[SeriesSpec, ...]
    y2_label: str | None = None   # a right axis for the series on scale "y2"
    shade: str | None = None      # a 0/1 column: shaded where 1 (a side stale or safe)


X_LABEL = "seconds before now"
SHADE_NOTE = "grey: a side stale (no telemetry) or in its safe state"

PLOTS: tuple[PlotSpec, ...] = (
    PlotSpec("task", "task coordinates chi: x, y (m, left), phi (rad, right)", "m", (
        SeriesSpec("x_m", "chi_m_x", "master"), SeriesSpec("x_s", "chi_s_x", "slave"),
        SeriesSpec("y_m", "chi_m_y", "master", dash=True), SeriesSpec("y_s", "chi_s_y", "slave", dash=True),
        SeriesSpec("phi_m", "chi_m_phi", "master_alt", scale="y2"),
        SeriesSpec("phi_s", "chi_s_phi", "slave_alt", scale="y2"),
    ), y2_label="rad"),
    PlotSpec("sliding", "sliding variable s ({a}) and switching band", "", (
        SeriesSpec("s_m", "s_m_{a}", "master"), SeriesSpec("s_s", "s_s_{a}", "slave"),
        SeriesSpec("+band_m", "band_m_{a}", "master", dash=True),
        SeriesSpec("-band_m", "band_m_{a}", "master", dash=True, sign=-1.0),
        SeriesSpec("+band_s", "band_s_{a}", "slave", dash=True),
        SeriesSpec("-band_s", "band_s_{a}", "slave", dash=True, sign=-1.0),
    )),
    PlotSpec("disturbance", "lumped disturbance ({a}): estimate vs truth (m/s^2)", "m/s^2", (
        SeriesSpec("theta_hat_m", "theta_hat_m_{a}", "master"),
        SeriesSpec("theta_m", "theta_true_m_{a}", "master", dash=True),
        SeriesSpec("theta_hat_s", "theta_hat_s_{a}", "slave"),
        SeriesSpec("theta_s", "theta_true_s_{a}", "slave", dash=True),
    )),
    PlotSpec("estimation", "position estimation error |chi - chi_hat| (mm)", "mm", (
        SeriesSpec("master", "pos_est_err_m", "master", sign=1e3),
        SeriesSpec("slave", "pos_est_err_s", "slave", sign=1e3),
    )),
    PlotSpec("force", "control force u ({a}; N or N m)", "N", (
        SeriesSpec("u_m", "u_m_{a}", "master"), SeriesSpec("u_s", "u_s_{a}", "slave"),
    )),
    PlotSpec("contact", "contact forces ({a}): operator F_h, wall F_e (slave, as sent), rendered F_r (N)", "N", (
        SeriesSpec("F_h", "f_sent_m_{a}", "master"), SeriesSpec("F_e", "f_sent_s_{a}", "slave"),
        SeriesSpec("F_r", "f_render_m_{a}", "master", dash=True),
    )),
    PlotSpec("energy", "channel energy W (TDPA observer): left flow at the master, right at the slave (J)", "J", (
        SeriesSpec("W_left", "energy_m", "master"), SeriesSpec("W_right", "energy_s", "slave"),
    )),
    PlotSpec("errors", "sync error and delayed tracking error (mm)", "mm", (
        SeriesSpec("sync", "sync_err", "sync", sign=1e3), SeriesSpec("track", "track_err", "track", sign=1e3),
    ), shade="shade"),
) + tuple(
    PlotSpec(f"delay_{d}", f"delay {arrow} (ms): relay's configured, measured p50 at the receiver, playout D",
             "ms", (
                 SeriesSpec("configured", f"delay_cfg_{d}", None, dash=True),
                 SeriesSpec("measured p50", f"delay_p50_{d}", "track"),
                 SeriesSpec("playout D", f"delay_D_{d}", RECEIVER[d]),
             ), shade=f"shade_{d}")
    for d, arrow in (("m2s", "master → slave"), ("s2m", "slave → master")))


def _fill_gaps(y: np.ndarray) -> np.ndarray:
    """NaN -> the previous finite value (the first finite one at the start; 0 if none).

    uPlot takes null as a gap but NaN breaks its auto-ranging; float64 arrays cannot
    carry null, so gaps are held instead.
    """
    y = np.asarray(y, dtype=float)
    ok = np.isfinite(y)
    if ok.all():
        return y
    if not ok.any():
        return np.zeros_like(y)
    idx = np.where(ok, np.arange(len(y)), 0)
    np.maximum.accumulate(idx, out=idx)
    out = y[idx]
    first = int(np.argmax(ok))
    out[:first] = y[first]
    return out


def plot_data(spec: PlotSpec, t: np.ndarray, rows: np.ndarray, t_now: float, axis: str = "x") -> tuple[np.ndarray, ...]:
    """uPlot data (x, y1, y2, ...) of one plot: x = seconds relative to t_now (<= 0); a
    plot with ``shade`` gets its 0/1 column last (drawn on a fixed 0..1 scale)."""
    if axis not in AXES:
        raise ValueError(f"axis must be one of {AXES}, got {axis!r}")
    x = np.asarray(t, dtype=float) - t_now
    out = [x]
    for s in spec.series:
        col = COL[s.column.format(a=axis)]
        y = rows[:, col] * s.sign if len(rows) else np.zeros(0)
        out.append(_fill_gaps(y))
    if spec.shade is not None:
        y = rows[:, COL[spec.shade]] if len(rows) else np.zeros(0)
        out.append(np.where(y == 1.0, 1.0, 0.0))
    return tuple(out)


# ---------------------------------------------------------------------------- the model


class _Rate:
    """Messages per second over the last ``span_s`` (arrival times)."""

    def __init__(self, span_s: float = 2.0):
        self.span_s = span_s
        self._t: collections.deque = collections.deque()

    def add(self, t: float) -> None:
        self._t.append(t)

    def rate_hz(self, t_now: float) -> float:
        while self._t and self._t[0] < t_now - self.span_s:
            self._t.popleft()
        return len(self._t) / self.span_s

    def clear(self) -> None:
        self._t.clear()


class DashboardModel:
    """Everything the dashboard shows, derived from received messages. Render thread only.

    ``ingest`` takes raw payloads (bad ones are counted by topic and ignored);
    ``sample(t_now)`` appends one plot row; the rest are read-outs.
    """

    TOPICS = ("master", "slave", "netem")

    def __init__(self, window_s: float = 10.0, sample_hz: float = 30.0, trail_s: float = 3.0,
                 telemetry_hz: float = 50.0):
        self.window_s = window_s
        self.trail_s = trail_s
        self.latest: dict[str, dict | None] = {"master": None, "slave": None}
        self.latest_t: dict[str, float | None] = {t: None for t in self.TOPICS}
        self.netem: dict | None = None
        self.received = {t: 0 for t in self.TOPICS}
        self.garbage = {t: 0 for t in self.TOPICS}
        self.samples = 0
        self._rates = {t: _Rate() for t in self.TOPICS}
        margin = 1.5  # headroom for bursts faster than nominal
        self.history = TimeRing(int(window_s * sample_hz * margin) + 8, len(COLUMNS))
        # master chi by arrival time, long enough to look back a large delay
        self.master_chi = TimeRing(int(max(window_s, 5.0) * telemetry_hz * margin) + 8, 3)
        self.trails = {s: TimeRing(int(trail_s * telemetry_hz * margin) + 8, 2) for s in SIDES}
        # (arrival, message) every 0.25 s over RECENT_S and a bit: counters' recent deltas
        self._snapshots: dict[str, collections.deque] = {t: collections.deque() for t in self.TOPICS}
        self._arm_cache: dict[str, tuple] = {}   # side -> (message, its arm)

    # -- input

    def ingest(self, topic: str, payload: bytes, t_arrival_s: float) -> bool:
        """Store one message; False (and counted) when it is not a valid one."""
        if topic not in self.TOPICS:
            raise ValueError(f"unknown topic {topic!r}")
        if topic == "netem":
            msg = decode_netem_stats(payload)
        else:
            msg = telemetry.decode(payload)
            if msg is not None and msg.get("side") != topic:
                msg = None
        if msg is None:
            self.garbage[topic] += 1
            return False
        self.received[topic] += 1
        self.latest_t[topic] = t_arrival_s
        self._rates[topic].add(t_arrival_s)
        snaps = self._snapshots[topic]
        if not snaps or t_arrival_s - snaps[-1][0] >= 0.25:
            snaps.append((t_arrival_s, msg))
            while len(snaps) > 2 and snaps[1][0] <= t_arrival_s - RECENT_S:
                snaps.popleft()
        if topic == "netem":
            self.netem = msg
            return True
        self.latest[topic] = msg
        chi = _vec3(msg, "chi")
        if np.all(np.isfinite(chi)):
            self.trails[topic].append(t_arrival_s, chi[:2])
            if topic == "master":
                self.master_chi.append(t_arrival_s, chi)
        return True

    def ingest_all(self, items: Iterable[tuple[str, bytes, float]]) -> int:
        return sum(self.ingest(*item) for item in items)

    def clear(self) -> None:
        """Forget histories (after a reset); counters stay."""
        self.history.clear()
        self.master_chi.clear()
        for q in self._snapshots.values():
            q.clear()
        for r in self.trails.values():
            r.clear()

    # -- derived

    def tracking_delay_s(self) -> float:
        return tracking_delay_s(self.latest["slave"], self.netem)

    def sample(self, t_now: float) -> np.ndarray | None:
        """Append one plot row at t_now (None until some side has spoken)."""
        m, s = self.latest["master"], self.latest["slave"]
        if (m is None and s is None) or self.history.last_time() == t_now:  # one row per instant
            return None
        delay = self.tracking_delay_s()
        chi_m_delayed = self.master_chi.value_at(t_now - delay) if len(self.master_chi) else None
        stale = {side: self.condition(side, t_now) == "stale" for side in SIDES}
        row = derive_row(m, s, chi_m_delayed, delay, self.netem, stale)
        self.history.append(t_now, row)
        self.samples += 1
        return row

    def plot_window(self, t_now: float) -> tuple[np.ndarray, np.ndarray]:
        """(times, rows) of the plot window ending at t_now: one copy shared by every plot
        of a frame."""
        return self.history.window(self.window_s, t_now)

    def plot(self, spec: PlotSpec, t_now: float, axis: str = "x",
             window: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, ...]:
        t, rows = self.plot_window(t_now) if window is None else window
        return plot_data(spec, t, rows, t_now, axis)

    def trail(self, side: str, t_now: float) -> np.ndarray:
        """(N, 2) recent end-effector positions of a side, oldest first."""
        _, v = self.trails[side].window(self.trail_s, t_now)
        return v

    def condition(self, side: str, t_now: float) -> str:
        """"waiting" (nothing yet), "stale" (telemetry older than STALE_AFTER_S: the side is
        frozen or gone), "safe" (it reports its safe state) or "ok"."""
        age = self.age_s(side, t_now)
        if age is None:
            return "waiting"
        if age > STALE_AFTER_S:
            return "stale"
        return "safe" if (self.latest[side] or {}).get("safe") else "ok"

    def recent(self, topic: str, t_now: float) -> tuple[dict | None, dict | None, float]:
        """(message about RECENT_S ago, newest message, seconds between them): counters'
        differences over a recent window, not since the run's start."""
        snaps = self._snapshots[topic]
        new = self.netem if topic == "netem" else self.latest[topic]
        if not snaps or new is None:
            return None, new, 0.0
        old_t, old = snaps[0]
        for t, m in snaps:
            if t <= t_now - RECENT_S:
                old_t, old = t, m
        return old, new, max(0.0, (self.latest_t[topic] or old_t) - old_t)

    def rate_hz(self, topic: str, t_now: float) -> float:
        return self._rates[topic].rate_hz(t_now)

    def age_s(self, topic: str, t_now: float) -> float | None:
        t = self.latest_t[topic]
        return None if t is None else t_now - t

    def arm(self, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
        """(joint positions (4, 2), tip pose (x, y, phi), reference x_d (x, y, phi) or None)."""
        msg = self.latest[side]
        if msg is None:
            return None
        cached = self._arm_cache.get(side)
        if cached is not None and cached[0] is msg:  # the same message: the same arm
            return cached[1]
        out = self._arm_of(msg)
        self._arm_cache[side] = (msg, out)
        return out

    @staticmethod
    def _arm_of(msg: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
        q = msg.get("q")
        lengths = msg.get("link_lengths_m") or DEFAULT_LINK_LENGTHS_M
        try:
            q = np.asarray(q, dtype=float)
            lengths = np.asarray(lengths, dtype=float)
            pts = joint_positions(q, lengths)
        except (TypeError, ValueError):
            return None
        if not np.all(np.isfinite(pts)):
            return None
        pose = np.array([pts[-1, 0], pts[-1, 1], float(np.sum(q))])
        x_d = _vec3(msg, "x_d")
        return pts, pose, (x_d if np.all(np.isfinite(x_d)) else None)


# ---------------------------------------------------------------------------- operator


def operator_of(master: Mapping[str, Any] | None) -> dict | None:
    """The master's operator state from its telemetry (``master.operator``): mode, target
    [x, y, phi] or None, script_time_s, release_s (None if the master does not say); None
    before the master's first message or if it sends none."""
    op = (master or {}).get("operator")
    if not isinstance(op, dict) or op.get("mode") not in OPERATOR_MODES:
        return None
    target = op.get("target")
    ok = isinstance(target, (list, tuple)) and len(target) == 3 and all(math.isfinite(_num(v)) for v in target)
    t, rel = _num(op.get("script_time_s")), _num(op.get("release_s"))
    return {"mode": op["mode"], "target": [float(v) for v in target] if ok else None,
            "script_time_s": t if math.isfinite(t) else None, "release_s": rel if math.isfinite(rel) else None}


def target_prefill(master: Mapping[str, Any] | None) -> list[float] | None:
    """What the drag target inputs show: in drag mode the master's target (the gizmo moves
    it), else where its end effector is now (so switching to drag, or sending, starts from
    the arm's pose, not from 0, 0, 0, which would fold it onto its base)."""
    op = operator_of(master)
    if op is not None and op["mode"] == "drag" and op["target"] is not None:
        return op["target"]
    chi = _vec3(master, "chi")
    return [float(v) for v in chi] if np.all(np.isfinite(chi)) else None


def script_status(master: Mapping[str, Any] | None) -> str:
    """The operator script's timeline in one line."""
    op = operator_of(master)
    if op is None:
        return "script: waiting for the master's telemetry"
    t, rel = op["script_time_s"], op["release_s"]
    at = "" if t is None else f"{t:.1f} s" + ("" if rel is None else f" of {rel:.1f} s")
    if rel is not None and t is not None and t >= rel:
        where = f"script ended at {rel:.1f} s (no operator force since): Reset replays it"
    else:
        where = f"script at {at}" if at else "script"
    if op["mode"] == "script":
        return where
    return f"operator: {op['mode']} ({where}{'' if 'ended' in where else ', paused'})"


# ---------------------------------------------------------------------------- netem text feedback


class NetemTextFeedback:
    """"applied" or "rejected: reason" for the netem text a user sent, per direction.

    ``sent`` notes the relay's counters (``config_applied``, ``config_errors``) at the time
    of sending; the first stats after that in which one of them moved decide. A relay that
    does not count applied messages is taken to have applied the text when its error count
    has not moved for ``settle_s``."""

    def __init__(self, settle_s: float = 1.5):
        self.settle_s = settle_s
        self._pending: dict[str, tuple[str, int, int | None, float]] = {}
        self.status: dict[str, str] = {}

    @staticmethod
    def _counts(netem: Mapping[str, Any] | None) -> tuple[int, int | None]:
        net = netem or {}
        applied = net.get("config_applied")
        return int(net.get("config_errors") or 0), (int(applied) if isinstance(applied, int) else None)

    def sent(self, direction: str, text: str, netem: Mapping[str, Any] | None, t_now: float) -> None:
        errors, applied = self._counts(netem)
        self._pending[direction] = (text, errors, applied, t_now)
        self.status[direction] = f"sent `{text}`, waiting for the relay…"

    def update(self, netem: Mapping[str, Any] | None, t_now: float) -> None:
        if netem is None:
            return
        errors, applied = self._counts(netem)
        for d, (text, e0, a0, t0) in list(self._pending.items()):
            if errors > e0:
                reason = netem.get("last_config_error") or "the relay gave no reason"
                self.status[d] = f"**rejected**: {reason}"
            elif (applied is not None and a0 is not None and applied > a0) or (
                    a0 is None and t_now - t0 >= self.settle_s):
                now = ((netem.get(d) or {}).get("netem")) or text
                self.status[d] = f"**applied**: relay now `{now}`"
            else:
                continue
            del self._pending[d]


# ---------------------------------------------------------------------------- netem stats


def decode_netem_stats(payload: bytes) -> dict | None:
    """The relay's stats dict, or None when the bytes are not one (never raises)."""
    try:
        msg = json.loads(bytes(payload))
    except (ValueError, TypeError, UnicodeDecodeError):
        return None
    if not isinstance(msg, dict) or not any(isinstance(msg.get(d), dict) for d in DIRECTIONS):
        return None
    return msg


def impairment_of(netem: Mapping[str, Any] | None, direction: str) -> dict[str, float]:
    """The relay's current settings of the dashboard's fields for one direction."""
    imp = (((netem or {}).get(direction) or {}).get("impairment") or {})
    out = {}
    for k in IMPAIRMENT_FIELDS:
        v = imp.get(k)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            out[k] = float(v)
    return out


# ---------------------------------------------------------------------------- text


def _fmt(v: Any, unit: str = "", digits: int = 1) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v + 0.0 if round(v, digits) else 0.0:.{digits}f}{unit}"  # no "-0.0"
    return f"{v}{unit}"


# the relay's drop counters (netem.core.Emulator.stats: dropped_<reason>) by a plain name;
# a counter not named here is shown by its own name
RELAY_DROP_NAMES = {"dropped_loss": "loss", "dropped_limit": "queue limit", "dropped_outage": "outage",
                    "dropped_corrupt": "corrupted"}


def relay_drop_reasons(direction_stats: Mapping[str, Any] | None) -> list[str]:
    """The relay's drop counters in one direction's stats: every ``dropped_*`` key (the
    known ones first), so a reason the relay adds is shown too."""
    keys = [k for k in (direction_stats or {}) if k.startswith("dropped_")]
    known = [k for k in RELAY_DROP_NAMES if k in keys]
    return known + sorted(k for k in keys if k not in RELAY_DROP_NAMES)


def _reasons_text(counts: Mapping[str, float]) -> str:
    """"loss 4, corrupted 1": the non-zero counts by reason ("" when all are 0)."""
    return ", ".join(f"{RELAY_DROP_NAMES.get(k, k.removeprefix('dropped_'))} {_fmt(float(v), '', 0)}"
                     for k, v in counts.items() if math.isfinite(v) and v > 0)


def _dropped(link: Mapping[str, Any]) -> str:
    d = link.get("dropped") or {}
    items = [f"{k} {v}" for k, v in sorted(d.items()) if v]
    return ", ".join(items) if items else "0"


def _count(msg: Mapping[str, Any] | None, *path: str) -> float:
    v: Any = msg or {}
    for k in path:
        v = v.get(k) if isinstance(v, dict) else None
    if isinstance(v, dict):  # a dict of counts (dropped by reason): their sum
        v = sum(x for x in v.values() if isinstance(x, (int, float)))
    return _num(v)


def _delta(old, new, *path: str) -> float:
    d = _count(new, *path) - _count(old, *path)
    return d if math.isfinite(d) and d >= 0 else math.nan


def _pct(part: float, whole: float) -> str:
    if not (math.isfinite(part) and math.isfinite(whole)) or whole <= 0:
        return "–"
    return f"{100.0 * part / whole:.1f} % ({part:.0f} of {whole:.0f})"


def link_health_markdown(model: DashboardModel, t_now: float | None = None) -> str:
    """Per-direction link health (configured by the relay, then measured over the last
    RECENT_S, then since the start) and per-side loop timing, as markdown tables."""
    if t_now is None:
        t_now = max([t for t in model.latest_t.values() if t is not None], default=0.0)
    net = model.netem or {}
    net_old, _, net_span = model.recent("netem", t_now)
    recent = f"last {RECENT_S:.0f} s"
    rows = {d: {} for d in DIRECTIONS}
    for d in DIRECTIONS:
        recv_side = RECEIVER[d]
        recv = model.latest[recv_side] or {}
        old, _, span = model.recent(recv_side, t_now)
        link = recv.get("link") or {}
        em = net.get(d) or {}
        r = rows[d]
        r["configured (relay)"] = f"`{em['netem']}`" if em.get("netem") else "–"
        n = link.get("delay_samples")
        r["delay at the receiver, p50 / p99 (over its last packets)"] = (
            f"{_fmt(link.get('delay_p50_ms'))} / {_fmt(link.get('delay_p99_ms'), ' ms')}"
            + (f" ({n} packets)" if isinstance(n, int) and n > 0 else ""))
        d_ms = link.get("playout_delay_ms")
        r["playout delay D (the delay its controller sees)"] = _fmt(d_ms, " ms") if d_ms is not None else (
            f"– ({link['mode']} mode)" if link.get("mode") else "–")
        reasons = relay_drop_reasons(em)
        if net_span > 0:
            by = {k: _delta(net_old, net, d, k) for k in reasons}
            total = sum(v for v in by.values() if math.isfinite(v)) if by else math.nan
            r[f"dropped by the relay, {recent}"] = _pct(total, _delta(net_old, net, d, "sent")) + (
                ": " + _reasons_text({k: v for k, v in by.items() if math.isfinite(v)}) if total > 0 else "")
        else:
            r[f"dropped by the relay, {recent}"] = "–"
        r["since start: dropped by the relay"] = (
            _reasons_text({k: _num(em.get(k)) for k in reasons}) or "0") if em else "–"
        lost, got = _delta(old, recv, "link", "lost"), _delta(old, recv, "link", "received")
        r[f"lost at the receiver, {recent}"] = _pct(lost, lost + got) if span > 0 else "–"
        r[f"out of order / duplicates / rejected, {recent}"] = " / ".join(
            _fmt(_delta(old, recv, "link", k), "", 0) for k in ("reordered", "duplicates", "dropped")
        ) if span > 0 else "–"
        r["since start: lost / out of order / duplicates"] = (
            f"{_fmt(link.get('lost'))} / {_fmt(link.get('reordered'))} / {_fmt(link.get('duplicates'))}")
        r["since start: rejected packets"] = _dropped(link) if link else "–"
        if link.get("delay_unmeasured"):
            r["since start: not in the delay figures"] = (
                f"{link['delay_unmeasured']} (arrived late because the receiver itself had stalled)")
        else:
            r["since start: not in the delay figures"] = "0"
        safe = recv.get("safe") if recv else None
        r["receiver"] = ("**SAFE STATE**" if safe else "ok") + (
            f" (entered the safe state {link.get('safe_state_entries', 0)} times)" if link else "") if recv else "–"
    lines = ["| link | master → slave | slave → master |", "|---|---|---|"]
    for key in rows["m2s"]:
        lines.append(f"| {key} | {rows['m2s'][key]} | {rows['s2m'][key]} |")
    lines += ["", "| loop | master | slave |", "|---|---|---|"]
    loops = {s: ((model.latest[s] or {}).get("loop") or {}) for s in SIDES}
    for key, label, unit in (("period_error_p50_us", "period error p50", " us"),
                             ("period_error_p99_us", "period error p99", " us"),
                             ("missed_deadlines", "missed deadlines", ""), ("steps", "steps", "")):
        lines.append(f"| {label} | {_fmt(loops['master'].get(key), unit)} | {_fmt(loops['slave'].get(key), unit)} |")
    # the plant keeps wall time (common.runtime.side_loop): how late the loop ran, and how long
    # the drives' watchdog held an arm whose loop stalled past arm.drive_timeout_ms
    tk = {s: model.latest[s] or {} for s in SIDES}

    def _time_kept(m: dict) -> str:
        if m.get("sim_time_s") is None:
            return "–"
        return f"{_fmt(m.get('sim_time_s'), '', 3)} / {_fmt(m.get('wall_time_s'), ' s', 3)}"

    def _late(m: dict) -> str:
        if m.get("late_steps") is None:
            return "–"
        return f"{m['late_steps']} (max {_fmt(m.get('max_late_ms'), ' ms')})"

    def _braked(m: dict) -> str:
        n = m.get("braked_steps")
        return "–" if n is None else ("0" if not n else f"**{n} periods** (the loop stalled past the drive timeout)")

    for label, fn in (("simulated / wall time", _time_kept), ("late steps (the arm integrated the periods missed)", _late),
                      ("braked by the drives' watchdog", _braked)):
        lines.append(f"| {label} | {fn(tk['master'])} | {fn(tk['slave'])} |")
    rel = net.get("release_error_us") or {}
    if rel or net:
        lines += ["", f"relay: release error (late release) p50/p90/p99/max {_fmt(rel.get('p50'))} / "
                  f"{_fmt(rel.get('p90'))} / {_fmt(rel.get('p99'))} / {_fmt(rel.get('max'), ' us')}; rejected settings: "
                  f"{net.get('config_errors', 0)}"
                  + (f" (last: {net['last_config_error']})" if net.get("last_config_error") else "")]
    return "\n".join(lines)


def status_markdown(model: DashboardModel, t_now: float, tick_ms: float | None = None) -> str:
    """One line per source: messages, rate, age; bad payloads; dashboard tick cost."""
    parts = []
    for topic in DashboardModel.TOPICS:
        age = model.age_s(topic, t_now)
        if age is None:
            state = "waiting"
        elif age > 1.0:
            state = f"stale {age:.1f} s"
        else:
            state = f"{model.rate_hz(topic, t_now):.0f} Hz"
        bad = f", {model.garbage[topic]} bad" if model.garbage[topic] else ""
        parts.append(f"**{topic}** {model.received[topic]} msgs ({state}{bad})")
    m = model.latest["master"] or {}
    s = model.latest["slave"] or {}
    extra = []
    if m or s:
        extra.append(f"controllers {m.get('controller', '–')}/{s.get('controller', '–')}, "
                     f"t_m {_fmt(m.get('t_s'), ' s')}, t_s {_fmt(s.get('t_s'), ' s')}")
    if tick_ms is not None:
        extra.append(f"tick {tick_ms:.2f} ms")
    return " · ".join(parts) + ("  \n" + " · ".join(extra) if extra else "")


# ---------------------------------------------------------------------------- outgoing


def netem_config_message(direction: str, settings: Mapping[str, float]) -> bytes:
    """Partial impairment for one direction (merged by the relay onto its current one)."""
    if direction not in DIRECTIONS:
        raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
    unknown = set(settings) - set(IMPAIRMENT_FIELDS)
    if unknown:
        raise ValueError(f"unknown impairment fields {sorted(unknown)}")
    return json.dumps({direction: {k: float(v) for k, v in settings.items()}}).encode()


def operator_message(mode: str, target: Sequence[float] | None = None, stiffness_npm: float | None = None,
                     damping_nspm: float | None = None) -> bytes:
    if mode not in OPERATOR_MODES:
        raise ValueError(f"mode must be one of {OPERATOR_MODES}, got {mode!r}")
    msg: dict[str, Any] = {"mode": mode}
    if target is not None:
        t = [float(v) for v in target]
        if len(t) != 3 or not all(math.isfinite(v) for v in t):
            raise ValueError(f"target must be 3 finite numbers [x, y, phi], got {target!r}")
        msg["target"] = t
    if stiffness_npm is not None:
        msg["stiffness_npm"] = float(stiffness_npm)
    if damping_nspm is not None:
        msg["damping_nspm"] = float(damping_nspm)
    return json.dumps(msg).encode()


def reset_message() -> bytes:
    return json.dumps({"command": "reset"}).encode()

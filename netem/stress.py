"""`bilateral stress`: sweep network conditions x controllers in lockstep.

A grid (TOML, ``netem/grids/quick.toml``, ``full.toml`` or any file) names a
base scenario, the run length, the controllers and the network conditions:

* ``[network]``: every key is an :class:`~netem.core.Impairment` field with a
  list of values; the conditions are their cartesian product (both directions
  get the same impairment, each direction its own random stream);
* ``[[condition]]``: extra single conditions outside the product: impairment
  fields as scalars, an optional ``name``, ``directions`` (both | m2s | s2m)
  and ``[[condition.step]]`` tables -- a scripted timeline
  (:mod:`netem.timeline`: ``at_s``, ``set``, ``ramp_s``, ``outage_s``) on top
  of the condition's impairment;
* ``controllers``: names from :data:`CONTROLLERS` (the variants of
  ``bilateral sim --compare``) or ``[variant.NAME]`` tables defined in the grid.

Every (controller, condition, seed) is one lockstep run (:func:`common.tools.sim.simulate`,
the one metrics definition of :mod:`common.metrics`), run in parallel over
``--jobs`` processes. Outputs in ``--out``: ``results.csv`` (one row per run),
``report.md`` (a table per controller), ``heatmap_*.png`` and ``stability.png``.
``--realtime`` also runs a few constant-delay conditions with the real
processes (``bilateral demo``) and compares them with lockstep.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import importlib
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import Any, Literal

from common.errors import ConfigError, UserError
from netem.network import NetworkFlags, add_network_arguments

GRID_DIR = Path(__file__).with_name("grids")

# short name -> label of a variant in common.tools.sim_cli.COMPARE_VARIANTS (one definition)
CONTROLLERS: dict[str, str] = {
    "default": "default (sound)",
    "printed": "as printed (observer, gains, lumped F_h)",
    "printed-observer": "observer form (I+theta)P, printed",
    "symmetric": "observer form symmetric",
    "constant": "observer constant theta = 2.5",
    "kalman": "observer plain Kalman ESO (theta = 0)",
    "sign": "sign() reaching law",
    "pd": "PD baseline",
}

# the condition columns always present in results.csv (more if the grid sweeps other fields)
BASE_AXES = ("delay_ms", "jitter_ms", "loss_pct", "reorder_pct", "reorder_gap", "duplicate_pct", "corrupt_pct")

# results.csv columns that time a run: the only ones two runs of the same sweep may differ in
TIMING_COLUMNS = ("wall_time_s", "realtime_factor", "run_wall_s")

REPORT_COLUMNS = [  # (metric key, header, format)
    ("sync_error_rms_m", "sync RMS (mm)", "mm"),
    ("sync_error_after_release_max_m", "sync max after release (mm)", "mm"),
    ("delayed_tracking_rms_m", "delayed tracking RMS (mm)", "mm"),
    ("chattering_index", "chattering (N/step)", "{:.3g}"),
    ("peak_force_n", "peak force (N)", "{:.3g}"),
    ("growth_ratio", "growth ratio", "{:.2f}"),
]

JITTER_NOTE = (
    "Jitter follows netem: each packet's delay is drawn independently and packets leave in "
    "due-time order, so **jitter reorders packets unless a rate is set** (`rate_bps` makes due "
    "times monotonic; `preserve_order = true` is our non-netem alternative). In the default "
    "`playout` link mode the de-jitter buffer puts them back in order and releases each at its "
    "sample time + D (D tracks the p99 delay), so the controller sees one constant delay; in "
    "`latest` mode the older packets are dropped as reordered (column *used* = accepted / sent, "
    "master -> slave).")


def _impairment_fields() -> dict:
    from netem.core import Impairment

    return {f.name: f for f in dataclasses.fields(Impairment)}


# --------------------------------------------------------------------------- #
# grid files
# --------------------------------------------------------------------------- #
@dataclass
class VariantSpec:
    """A controller defined in a grid: a scenario and overrides on top."""
    label: str = ""
    scenario: str = ""  # "" = the grid's scenario
    set: list[str] = field(default_factory=list)


@dataclass
class RealtimeSpec:
    """What ``--realtime`` runs: constant delays with the default controller."""
    delays_ms: list[float] = field(default_factory=lambda: [300.0])
    controllers: list[str] = field(default_factory=lambda: ["default"])
    duration_s: float = 0.0  # 0 = the grid's duration


@dataclass
class GridSpec:
    description: str = ""
    # base scenario (built-in name or TOML path) of every run
    scenario: str = "paper"
    duration_s: float = 10.0
    # the operator force F_h stops here (metrics "after release" start here)
    release_s: float = 6.0
    seeds: list[int] = field(default_factory=lambda: [0])
    controllers: list[str] = field(default_factory=lambda: ["default"])
    # Impairment field -> list of values (cartesian product)
    network: dict[str, Any] = field(default_factory=dict)
    # extra single conditions (with optional scripted timelines)
    condition: list[dict[str, Any]] = field(default_factory=list)
    variant: dict[str, VariantSpec] = field(default_factory=dict)
    realtime: RealtimeSpec = field(default_factory=RealtimeSpec)

    def __post_init__(self):
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError("duration_s", f"must be > 0, got {self.duration_s}")
        if not (math.isfinite(self.release_s) and self.release_s >= 0):
            raise ConfigError("release_s", f"must be >= 0, got {self.release_s}")
        if not self.seeds:
            raise ConfigError("seeds", "must list at least one seed")
        if not self.controllers:
            raise ConfigError("controllers", "must list at least one controller")


@dataclass
class Condition:
    """One network condition: the impairment of both directions, plus a timeline."""
    name: str
    impairment: dict[str, Any]
    steps: list[dict[str, Any]] = field(default_factory=list)
    directions: Literal["both", "m2s", "s2m"] = "both"
    scripted: bool = False  # from [[condition]] rather than the product

    @property
    def outage_s(self) -> float:
        return float(sum(s.get("outage_s", 0.0) for s in self.steps))


@dataclass
class Controller:
    name: str
    label: str
    scenario: str | None  # None = the grid's scenario
    overrides: list[str]


@dataclass
class Grid:
    name: str
    spec: GridSpec
    conditions: list[Condition]
    controllers: list[Controller]
    axes: dict[str, list]  # the swept fields and their values (product order)

    @property
    def runs(self) -> int:
        return len(self.conditions) * len(self.controllers) * len(self.spec.seeds)


def _fmt_value(v) -> str:
    if isinstance(v, float) and v.is_integer():
        return str(int(v))
    return str(v)


_SHORT = {"delay_ms": ("delay", "ms"), "jitter_ms": ("jitter", "ms"), "loss_pct": ("loss", "%"),
          "reorder_pct": ("reorder", "%"), "reorder_gap": ("gap", ""), "duplicate_pct": ("dup", "%"),
          "corrupt_pct": ("corrupt", "%")}


def condition_name(imp: dict[str, Any]) -> str:
    """e.g. "delay 300 ms, jitter 20 ms, loss 5 %" (zero-valued fields left out, delay always)."""
    parts = []
    for k, v in imp.items():
        if k != "delay_ms" and (v in (0, 0.0, None, False) or (k == "reorder_gap" and v == 1)):
            continue
        word, unit = _SHORT.get(k, (k, ""))
        parts.append(f"{word} {_fmt_value(v)}{' ' + unit if unit else ''}")
    return ", ".join(parts)


def _check_impairment(imp: dict[str, Any], where: str) -> dict[str, Any]:
    from common.dataclass_io import from_dict
    from netem.core import Impairment

    try:
        conv = from_dict(Impairment, imp)
    except ConfigError as exc:
        raise ConfigError(f"{where}.{exc.field}", exc.reason) from None
    return {k: getattr(conv, k) for k in imp}


def resolve_controller(name: str, spec: GridSpec) -> Controller:
    from common.tools.sim_cli import COMPARE_VARIANTS

    if name in spec.variant:
        v = spec.variant[name]
        return Controller(name, v.label or name, v.scenario or None, list(v.set))
    if name not in CONTROLLERS:
        raise ConfigError("controllers", f"unknown controller '{name}' (known: "
                          f"{', '.join([*CONTROLLERS, *spec.variant])}; define others in [variant.NAME])")
    label = CONTROLLERS[name]
    for lab, scen, ov in COMPARE_VARIANTS:
        if lab == label:
            return Controller(name, lab, scen, list(ov))
    raise RuntimeError(f"controller '{name}': no variant labelled '{label}' in common.tools.sim_cli.COMPARE_VARIANTS")


def parse_grid(data: dict, name: str = "grid") -> Grid:
    """Expand a grid table (parsed TOML) into conditions and controllers."""
    from common.dataclass_io import from_dict

    spec = from_dict(GridSpec, data)
    fields = _impairment_fields()
    axes: dict[str, list] = {}
    for key, values in spec.network.items():
        if key not in fields:
            raise ConfigError(f"network.{key}", f"unknown impairment field (known: {', '.join(fields)})")
        values = values if isinstance(values, list) else [values]
        if not values:
            raise ConfigError(f"network.{key}", "must list at least one value")
        axes[key] = values
    conditions: list[Condition] = []
    keys = list(axes)
    for combo in product(*(axes[k] for k in keys)):
        imp = _check_impairment(dict(zip(keys, combo)), "network")
        conditions.append(Condition(condition_name(imp), imp))
    known = {"name", "step", "directions"}
    for i, cond in enumerate(spec.condition):
        where = f"condition[{i}]"
        for key in cond:
            if key not in known and key not in fields:
                raise ConfigError(f"{where}.{key}", f"unknown key (known: {', '.join(sorted(known))}, "
                                  "or an impairment field)")
        imp = _check_impairment({k: v for k, v in cond.items() if k in fields}, where)
        steps = cond.get("step", [])
        if not isinstance(steps, list) or not all(isinstance(s, dict) for s in steps):
            raise ConfigError(f"{where}.step", "must be a list of [[condition.step]] tables")
        directions = cond.get("directions", "both")
        if directions not in ("both", "m2s", "s2m"):
            raise ConfigError(f"{where}.directions", f"must be one of both, m2s, s2m, got {directions!r}")
        if steps:  # validate the timeline now, naming the step
            from netem.core import Impairment
            from netem.timeline import Timeline

            base = Impairment(**{**{"delay_ms": 300.0}, **imp})
            try:
                Timeline.from_dict({"step": steps}, base)
            except ConfigError as exc:
                raise ConfigError(f"{where}.{exc.field}", exc.reason) from None
        label = cond.get("name") or condition_name(imp) + (" + timeline" if steps else "")
        conditions.append(Condition(str(label), imp, [dict(s) for s in steps], directions, scripted=True))
    if not conditions:
        raise ConfigError("network", "the grid has no conditions ([network] axes or [[condition]] tables)")
    names = [c.name for c in conditions]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError("condition", f"two conditions share the name '{dup[0]}' (give each a 'name')")
    controllers = [resolve_controller(c, spec) for c in spec.controllers]
    return Grid(name, spec, conditions, controllers, axes)


def load_grid_data(name_or_path: str) -> tuple[str, dict]:
    """(the grid's name, its parsed TOML table) of a built-in grid or a grid file."""
    from common.dataclass_io import load_toml

    path = Path(name_or_path)
    if not path.suffix and (GRID_DIR / f"{name_or_path}.toml").exists():
        path = GRID_DIR / f"{name_or_path}.toml"
    elif not path.exists():
        builtin = ", ".join(sorted(p.stem for p in GRID_DIR.glob("*.toml")))
        raise UserError(f"--grid: '{name_or_path}' is neither a file nor a built-in grid ({builtin})")
    return path.stem, load_toml(path)


def load_grid(name_or_path: str) -> Grid:
    name, data = load_grid_data(name_or_path)
    try:
        return parse_grid(data, name)
    except ConfigError as exc:
        raise ConfigError(f"{name}.toml: {exc.field}", exc.reason) from None


# --------------------------------------------------------------------------- #
# one run
# --------------------------------------------------------------------------- #
def _scenario_extra(cond: Condition, duration_s: float, release_s: float, seed: int) -> dict:
    net: dict[str, Any] = {"seed": seed}
    dirs = ("m2s", "s2m") if cond.directions == "both" else (cond.directions,)
    for d in ("m2s", "s2m"):
        net[d] = dict(cond.impairment)
    if cond.steps:
        for d in dirs:
            net[f"{d}_timeline"] = {"step": [dict(s) for s in cond.steps]}
    extra = {"network": net, "sim": {"duration_s": duration_s, "seed": seed}}
    if release_s is not None:
        extra["operator"] = {"release_s": release_s}
    return extra


def build_scenario(job: dict):
    from common.scenario import load_scenario

    extra = _scenario_extra(job["condition"], job["duration_s"], job["release_s"], job["seed"])
    sc = load_scenario(job["scenario"], job["overrides"], extra)
    flags = job.get("network_flags")
    return dataclasses.replace(sc, network=flags.apply(sc.network)) if flags else sc


def _flat_stats(result) -> dict:
    out = {}
    links = {"m2s": result.link_stats["slave"], "s2m": result.link_stats["master"]}
    for d, em in result.emulator_stats.items():
        for k in ("sent", "delivered", "dropped_loss", "dropped_outage", "duplicated", "corrupted",
                  "dropped_corrupt", "reordered", "delivered_out_of_order"):
            out[f"{d}_{k}"] = em.get(k)
        link = links[d]
        out[f"{d}_link_accepted"] = link.get("accepted")
        out[f"{d}_link_dropped"] = link.get("dropped_total")
        out[f"{d}_link_dropped_older"] = link.get("reordered")
        sent = em.get("sent") or 0
        out[f"{d}_used_frac"] = (link.get("accepted") or 0) / sent if sent else math.nan
    out["master_safe_entries"] = result.link_stats["master"].get("safe_state_entries")
    out["slave_safe_entries"] = result.link_stats["slave"].get("safe_state_entries")
    return out


def _plain(v):
    """numpy scalars to Python (rows go through JSON and CSV unchanged)."""
    return v.item() if hasattr(v, "item") and not isinstance(v, (str, bytes)) else v


def _row_head(job: dict) -> dict[str, Any]:
    cond: Condition = job["condition"]
    return {"index": job["index"], "controller": job["controller"], "controller_label": job["label"],
            "condition": cond.name, "scripted": cond.scripted, "seed": job["seed"],
            "duration_s": job["duration_s"], "release_s": job["release_s"]}


def error_row(job: dict, error: str) -> dict:
    """The row of a run that raised: its identity, its condition and the error."""
    cond: Condition = job["condition"]
    row = _row_head(job)
    for k in job["axes"]:
        row[k] = cond.impairment.get(k)
    row["timeline"] = json.dumps({"directions": cond.directions, "step": cond.steps}) if cond.steps else ""
    row["outage_s"] = cond.outage_s
    row["status"] = "error"
    row["error"] = error
    return row


def run_one(job: dict) -> dict:
    """Worker: one lockstep run -> one results.csv row (a flat dict). A pure function of the job
    (scenario + condition + seed) except for the TIMING_COLUMNS."""
    from common.tools.sim import simulate

    t0 = time.perf_counter()
    cond: Condition = job["condition"]
    sc = build_scenario(job)
    row = _row_head(job)
    for k in job["axes"]:
        row[k] = getattr(sc.network.m2s, k)
    row["timeline"] = json.dumps({"directions": cond.directions, "step": cond.steps}) if cond.steps else ""
    row["outage_s"] = cond.outage_s
    # --m2s/--s2m/--delay-ms on top of the condition (the impairment columns above include them)
    row["network_flags"] = job["network_flags"].describe() if job.get("network_flags") else ""
    try:
        result = simulate(sc)
    except Exception as exc:  # reported in the table, not fatal to the sweep
        from common.tools.executor import describe

        row["status"], row["error"] = "error", describe(exc)
        row["run_wall_s"] = time.perf_counter() - t0
        return row
    for k, v in result.metrics.items():
        v = _plain(v)
        if isinstance(v, (int, float, str, bool)) or v is None:
            row[k] = v
    row.update({k: _plain(v) for k, v in _flat_stats(result).items()})
    row["run_wall_s"] = time.perf_counter() - t0
    return row


def job_key(job: dict) -> str:
    """What a run is, as a short hash: the same job in another invocation has the same key."""
    cond: Condition = job["condition"]
    ident = {k: job[k] for k in ("controller", "label", "scenario", "overrides", "seed", "duration_s",
                                 "release_s", "axes")}
    ident["condition"] = dataclasses.asdict(cond)
    flags = job.get("network_flags")
    ident["network_flags"] = flags.describe() if flags else ""
    text = json.dumps(ident, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


class RunLog:
    """``runs.jsonl``: one line per finished run, written as it finishes (``--resume`` reads it)."""

    def __init__(self, path: Path):
        self.path = path

    def load(self) -> dict[str, dict]:
        """key -> row of the runs already on disk; a line cut by a kill is dropped (and the file
        rewritten without it, so appends start on a fresh line)."""
        if not self.path.exists():
            return {}
        done: dict[str, dict] = {}
        text = self.path.read_text()
        lines = text.splitlines()
        good = []
        for line in lines:
            try:
                rec = json.loads(line)
                done[rec["key"]] = rec["row"]
                good.append(line)
            except (json.JSONDecodeError, KeyError, TypeError):
                continue
        if len(good) != len(lines) or (lines and not text.endswith("\n")):
            self.path.write_text("".join(g + "\n" for g in good))
        return done

    def start(self, fresh: bool) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("w" if fresh else "a")

    def append(self, key: str, row: dict) -> None:
        self._fh.write(json.dumps({"key": key, "row": row}) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        if getattr(self, "_fh", None):
            self._fh.close()
            self._fh = None


def make_jobs(grid: Grid, duration_s: float | None = None, overrides: list[str] | None = None,
              network_flags: NetworkFlags | None = None) -> list[dict]:
    spec = grid.spec
    dur = duration_s or spec.duration_s
    release = min(spec.release_s, dur)
    axes = list(dict.fromkeys([*BASE_AXES, *grid.axes,
                               *(k for c in grid.conditions for k in c.impairment)]))
    jobs = []
    for ctrl in grid.controllers:
        for cond in grid.conditions:
            for seed in spec.seeds:
                jobs.append({"index": len(jobs), "controller": ctrl.name, "label": ctrl.label,
                             "scenario": ctrl.scenario or spec.scenario,
                             "overrides": list(ctrl.overrides) + list(overrides or []),
                             "condition": cond, "seed": seed, "duration_s": dur,
                             "release_s": release, "axes": axes, "network_flags": network_flags})
    return jobs


# --------------------------------------------------------------------------- #
# progress
# --------------------------------------------------------------------------- #
def _hms(s: float) -> str:
    s = int(round(max(s, 0)))
    return f"{s // 60}:{s % 60:02d}"


class Progress:
    """done/total, elapsed and ETA on stderr: a bar on a tty, plain lines otherwise."""

    def __init__(self, total: int, stream=None, width: int = 28):
        self.total, self.width = total, width
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.t0 = time.perf_counter()
        self.done = 0

    def line(self, note: str = "") -> str:
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done) if self.done else float("nan")
        eta_s = _hms(eta) if math.isfinite(eta) else "?"
        if self.tty:
            fill = int(self.width * self.done / max(self.total, 1))
            return (f"[{'#' * fill}{'.' * (self.width - fill)}] {self.done}/{self.total} "
                    f"elapsed {_hms(el)} ETA {eta_s}  {note}")
        return f"[{self.done}/{self.total}] elapsed {_hms(el)} ETA {eta_s}: {note}"

    def update(self, note: str = "") -> None:
        self.done += 1
        text = self.line(note)
        if self.tty:
            cols = 100
            print("\r" + text[:cols].ljust(cols), end="", file=self.stream, flush=True)
        else:
            print(text, file=self.stream, flush=True)

    def close(self) -> None:
        if self.tty and not getattr(self, "_closed", False):
            print(file=self.stream, flush=True)
        self._closed = True


def run_jobs(jobs: list[dict], executor, progress: Progress | None = None,
             log: RunLog | None = None) -> list[dict]:
    """Every job on ``executor`` (:mod:`common.tools.executor`); rows by job index. Each row is
    appended to ``log`` as it arrives; a run that raised becomes an error row."""
    from common.tools.executor import run_tasks

    rows: list[dict | None] = [None] * len(jobs)
    for o in run_tasks(run_one, jobs, executor):
        job = jobs[o.index]
        row = o.value if o.ok else error_row(job, o.error)
        rows[o.index] = row
        if log:
            log.append(job_key(job), row)
        if progress:
            progress.update(_note(row))
    return rows  # type: ignore[return-value]


def _status(row: dict) -> str:
    if row.get("status") == "error":
        return f"error: {row.get('error', '')}"
    if row.get("status") == "diverged":
        t = row.get("diverged_at_s")
        return f"diverged at {t:.2f} s" if isinstance(t, (int, float)) and math.isfinite(t) else "diverged"
    return "stable"


def _note(row: dict) -> str:
    return f"{row['controller']} | {row['condition']}: {_status(row)}"


# --------------------------------------------------------------------------- #
# outputs
# --------------------------------------------------------------------------- #
def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if not math.isfinite(v) else repr(v)
    return v


def write_csv(rows: list[dict], path: Path) -> list[str]:
    columns: list[str] = []
    for r in rows:
        for k in r:
            if k not in columns:
                columns.append(k)
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow({k: _csv_value(r.get(k)) for k in columns})
    return columns


def _fmt(v, fmt: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if fmt == "mm":
        return f"{v * 1e3:.3g}"
    return fmt.format(v)


# --------------------------------------------------------------------------- #
# statistics over seeds
# --------------------------------------------------------------------------- #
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


def _cells(grid: Grid, rows: list[dict]) -> dict[tuple[str, str], CellStats]:
    by: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        by.setdefault((r["controller"], r["condition"]), []).append(r)
    return {(c.name, k.name): cell_stats(by.get((c.name, k.name), []))
            for c in grid.controllers for k in grid.conditions}


def _fmt_q(v, fmt: str) -> str:
    return "div" if v == math.inf else _fmt(v, fmt)


def _fmt_ci(entry: dict, name: str, fmt: str) -> str:
    v, ci = entry.get(name), entry.get(f"{name}_ci")
    text = _fmt_q(v, fmt)
    if ci is not None and text != "-" and not (v == ci[0] == ci[1] == math.inf):
        text += f" [{_fmt_q(ci[0], fmt)}, {_fmt_q(ci[1], fmt)}]"
    return text


def _fmt_stable(c: CellStats) -> str:
    if not c.runs:
        return "-"
    text = f"{c.stable}/{c.runs}"
    if c.stable_ci:
        text += f" [{c.stable_ci[0]:.2f}, {c.stable_ci[1]:.2f}]"
    return text


def write_cells_csv(grid: Grid, cells: dict[tuple[str, str], CellStats], path: Path) -> None:
    rows = []
    for (ctrl, cond), c in cells.items():
        r: dict[str, Any] = {"controller": ctrl, "condition": cond, "runs": c.runs, "stable": c.stable,
                             "failed": c.failed, "stable_frac": c.stable_frac,
                             "stable_ci_low": c.stable_ci[0] if c.stable_ci else None,
                             "stable_ci_high": c.stable_ci[1] if c.stable_ci else None,
                             "diverged_at_s_median": (float(sorted(c.diverged_at_s)[len(c.diverged_at_s) // 2])
                                                      if c.diverged_at_s else None)}
        for key, e in c.metrics.items():
            for name in ("median", "p95"):
                r[f"{key}_{name}"] = e.get(name)
                ci = e.get(f"{name}_ci")
                r[f"{key}_{name}_ci_low"], r[f"{key}_{name}_ci_high"] = ci if ci else (None, None)
        rows.append({k: ("inf" if v == math.inf else v) for k, v in r.items()})
    write_csv(rows, path)


def report_markdown(grid: Grid, rows: list[dict], meta: dict, realtime: list[dict] | None = None) -> str:
    spec = grid.spec
    out = [f"# Stress grid `{grid.name}`", ""]
    if spec.description:
        out += [spec.description.strip(), ""]
    ctrl_list = ", ".join(f"`{c.name}` ({c.label})" for c in grid.controllers)
    out += [
        f"- base scenario `{spec.scenario}`, {meta['duration_s']:g} s runs, operator force released at "
        f"{meta['release_s']:g} s, seeds {', '.join(map(str, spec.seeds))}",
        f"- {len(grid.conditions)} network conditions x {len(grid.controllers)} controllers: {ctrl_list}",
        f"- {len(rows)} lockstep runs on {meta['executor']} in {meta['wall_s']:.0f} s wall time"
        + (f" ({meta['resumed']} of them from an earlier, interrupted sweep)" if meta.get("resumed") else ""),
        "- both directions get the same impairment (independent random streams) unless a condition "
        "says `directions`; *stable* = no non-finite state and |u| below the divergence bound "
        "(metrics: `common/metrics.py`, ALGORITHM.md 'Metrics'); errors of a diverged run are "
        "scored up to the divergence",
        "",
        "## Jitter", "", JITTER_NOTE, "",
        "## Summary", "",
        "| controller | stable | diverged | failed | worst delayed tracking RMS of stable runs (mm) |",
        "|---|---|---|---|---|",
    ]
    for c in grid.controllers:
        rs = [r for r in rows if r["controller"] == c.name]
        ok = [r for r in rs if r.get("status") not in ("diverged", "error")]
        n_err = sum(r.get("status") == "error" for r in rs)
        worst = max((r["delayed_tracking_rms_m"] for r in ok
                     if isinstance(r.get("delayed_tracking_rms_m"), float)
                     and math.isfinite(r["delayed_tracking_rms_m"])), default=None)
        out.append(f"| {c.name} | {len(ok)}/{len(rs)} | {len(rs) - len(ok) - n_err} | {n_err} | "
                   f"{_fmt(worst, 'mm')} |")
    out.append("")
    failed = [r for r in rows if r.get("status") == "error"]
    if failed:
        out += ["## Failed runs", "", "| controller | network condition | seed | error |", "|---|---|---|---|"]
        out += [f"| {r['controller']} | {r['condition']} | {r['seed']} | {r.get('error', '')} |" for r in failed]
        out.append("")
    multi_seed = len(spec.seeds) > 1
    if multi_seed:
        out += seed_tables(grid, rows)
    for c in ([] if multi_seed else grid.controllers):
        out += [f"## `{c.name}`: {c.label}", ""]
        head = ["network condition", "result"] + \
            [h for _, h, _ in REPORT_COLUMNS] + ["used m2s (%)"]
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "---|" * len(head))
        for r in rows:
            if r["controller"] != c.name:
                continue
            cells = [r["condition"]] + [_status(r)]
            cells += [_fmt(r.get(k), f) for k, _, f in REPORT_COLUMNS]
            used = r.get("m2s_used_frac")
            cells.append(_fmt(used * 100 if isinstance(used, float) else None, "{:.0f}"))
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    if realtime is not None:
        out += realtime_markdown(realtime)
    figs = meta.get("figures", [])
    if figs:
        out += ["## Figures", ""] + [f"![{p}]({p})" for p in figs] + [""]
    return "\n".join(out)


def seed_tables(grid: Grid, rows: list[dict]) -> list[str]:
    """Per controller, one line per condition: the stable fraction and the median and p95 of each
    metric over the seeds, each with its interval (the per-run rows are in results.csv)."""
    cells = _cells(grid, rows)
    pct = f"{CONFIDENCE:.0%}"
    out = [f"Over {len(grid.spec.seeds)} seeds per cell: *stable* with its Wilson {pct} interval; each metric's "
           f"median and p95 with {pct} bootstrap intervals (scipy.stats.bootstrap, percentile, "
           f"{BOOTSTRAP_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}) in brackets. A diverged run counts as worse "
           "than any stable one (*div*: the quantile falls on diverged runs); *diverged at* is the median time "
           "of the diverged runs. Failed runs are left out.", ""]
    for c in grid.controllers:
        out += [f"## `{c.name}`: {c.label}", ""]
        head = ["network condition", "stable", "diverged at (s)"]
        for _, h, _ in REPORT_COLUMNS:
            head += [f"{h} median", f"{h} p95"]
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "---|" * len(head))
        for cond in grid.conditions:
            cs = cells[c.name, cond.name]
            t = sorted(x for x in cs.diverged_at_s if isinstance(x, (int, float)))
            line = [cond.name, _fmt_stable(cs) + (f", {cs.failed} failed" if cs.failed else ""),
                    f"{t[len(t) // 2]:.2f}" if t else "-"]
            for key, _, fmt in REPORT_COLUMNS:
                e = cs.metrics.get(key, {})
                line += [_fmt_ci(e, "median", fmt), _fmt_ci(e, "p95", fmt)]
            out.append("| " + " | ".join(line) + " |")
        out.append("")
    return out


def _heat_axes(grid: Grid) -> tuple[str, str | None]:
    ax = [k for k in grid.axes]
    x = "delay_ms" if "delay_ms" in ax else (ax[0] if ax else None)
    rest = [k for k in ax if k != x]
    y = "loss_pct" if "loss_pct" in rest else (max(rest, key=lambda k: len(grid.axes[k])) if rest else None)
    return x, y


def write_figures(grid: Grid, rows: list[dict], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names: list[str] = []
    ctrls = grid.controllers
    n_seeds = len(grid.spec.seeds)
    x, y = _heat_axes(grid)
    if x is not None:
        xs = grid.axes[x]
        ys = grid.axes[y] if y else [None]
        others = {k: v[0] for k, v in grid.axes.items() if k not in (x, y)}
        fixed = ", ".join(f"{k} = {_fmt_value(v)}" for k, v in others.items())

        def cell(ctrl, xv, yv) -> list[dict]:
            """The cell's runs over every seed (failed runs left out)."""
            return [r for r in rows if r["controller"] == ctrl and not r["scripted"] and r.get("status") != "error"
                    and r[x] == xv and (not y or r[y] == yv) and all(r[k] == v for k, v in others.items())]

        for key, title, fname in (("delayed_tracking_rms_m", "delayed tracking error RMS (mm)", "heatmap_tracking.png"),
                                  ("sync_error_rms_m", "sync error RMS (mm)", "heatmap_sync.png")):
            fig, axs = plt.subplots(1, len(ctrls), figsize=(3.2 * len(ctrls) + 1, 2.8 + 0.25 * len(ys)),
                                    squeeze=False)
            vals = np.full((len(ctrls), len(ys), len(xs)), np.nan)
            div = {}
            for ci, c in enumerate(ctrls):
                for yi, yv in enumerate(ys):
                    for xi, xv in enumerate(xs):
                        rs = cell(c.name, xv, yv)
                        if not rs:
                            continue
                        p95 = cell_stats(rs, [key]).metrics[key]["p95"]  # one seed: its value
                        if p95 == math.inf:  # the p95 falls on diverged runs
                            bad = [r for r in rs if r.get("status") == "diverged"]
                            t = min((r["diverged_at_s"] for r in bad if r.get("diverged_at_s") is not None),
                                    default=None)
                            div[ci, yi, xi] = (t, len(bad), len(rs))
                        elif p95 is not None:
                            vals[ci, yi, xi] = p95 * 1e3
            finite = vals[np.isfinite(vals)]
            vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
            norm = matplotlib.colors.LogNorm(max(vmin, 1e-3), max(vmax, vmin * 1.01, 1e-3 * 1.01)) \
                if finite.size and vmin > 0 and vmax / max(vmin, 1e-12) > 20 else None
            cmap = matplotlib.colormaps["viridis"].with_extremes(bad="#bbbbbb")
            im = None
            for ci, c in enumerate(ctrls):
                a = axs[0, ci]
                im = a.imshow(np.ma.masked_invalid(vals[ci]), origin="lower", aspect="auto", cmap=cmap,
                              norm=norm, vmin=None if norm else vmin, vmax=None if norm else vmax)
                for yi in range(len(ys)):
                    for xi in range(len(xs)):
                        if (ci, yi, xi) in div:
                            t, nb, nr = div[ci, yi, xi]
                            label = f"div\n{t:.1f}s" if t is not None else "div"
                            if nr > 1:  # several seeds: how many diverged, and the first time
                                label = f"div {nb}/{nr}\n{t:.1f}s" if t is not None else f"div {nb}/{nr}"
                            a.text(xi, yi, label, ha="center", va="center", fontsize=7, color="#b00000")
                        elif math.isfinite(vals[ci, yi, xi]):
                            light = float(im.norm(vals[ci, yi, xi])) > 0.6  # dark text on yellow
                            a.text(xi, yi, f"{vals[ci, yi, xi]:.3g}", ha="center", va="center", fontsize=7,
                                   color="black" if light else "white")
                a.set_xticks(range(len(xs)), [_fmt_value(v) for v in xs])
                a.set_yticks(range(len(ys)), [_fmt_value(v) for v in ys] if y else [""])
                a.set_xlabel(x)
                if ci == 0 and y:
                    a.set_ylabel(y)
                a.set_title(c.name, fontsize=9)
            fig.suptitle((f"p95 over {n_seeds} seeds of the {title}" if n_seeds > 1 else title)
                         + (f" ({fixed})" if fixed else ""), fontsize=9)
            if im is not None:
                fig.colorbar(im, ax=axs[0, :].tolist(), shrink=0.8)
            fig.savefig(out / fname, dpi=90, bbox_inches="tight")
            plt.close(fig)
            names.append(fname)

    # stability map: every condition x controller (seed 0)
    conds = grid.conditions
    fig, a = plt.subplots(figsize=(2.0 + 1.3 * len(ctrls), 1.0 + 0.28 * len(conds)))
    m = np.zeros((len(conds), len(ctrls)))
    for ci, c in enumerate(ctrls):
        for ki, cond in enumerate(conds):
            rs = [r for r in rows if r["controller"] == c.name and r["condition"] == cond.name
                  and r.get("status") != "error"]
            bad = [r for r in rs if r.get("status") == "diverged"]
            m[ki, ci] = len(bad) / len(rs) if rs else np.nan
            if bad:
                t = min(r["diverged_at_s"] for r in bad if r.get("diverged_at_s") is not None)
                a.text(ci, ki, f"{t:.1f} s", ha="center", va="center", fontsize=7, color="white")
    a.imshow(m, cmap=matplotlib.colors.ListedColormap(["#2e8b57", "#d9a400", "#c0392b"]) if len(grid.spec.seeds) > 1
             else matplotlib.colors.ListedColormap(["#2e8b57", "#c0392b"]), vmin=0, vmax=1, aspect="auto")
    a.set_xticks(range(len(ctrls)), [c.name for c in ctrls], rotation=30, ha="right", fontsize=8)
    a.set_yticks(range(len(conds)), [c.name for c in conds], fontsize=7)
    a.set_title("stability (green = stable, red = diverged at t)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "stability.png", dpi=90)
    plt.close(fig)
    names.append("stability.png")
    return names


# --------------------------------------------------------------------------- #
# real time (bilateral demo) vs lockstep
# --------------------------------------------------------------------------- #
COMPARE_KEYS = ["status", "sync_error_rms_m", "sync_error_after_release_max_m", "delayed_tracking_rms_m",
                "chattering_index", "peak_force_n", "operator_displacement_max_m", "growth_ratio"]


def _demo_module():
    """``common.tools.demo``, imported when first needed. A build without that module is a
    UserError; a missing import inside the demo is raised as it is."""
    try:
        return importlib.import_module("common.tools.demo")
    except ModuleNotFoundError as exc:
        if exc.name == "common.tools.demo":
            raise UserError("--realtime needs `bilateral demo` (common/tools/demo.py), which this build "
                            "does not have; run the stress grid without --realtime") from None
        raise


def _demo_options(demo) -> set[str]:
    p = argparse.ArgumentParser(add_help=False)
    demo.add_arguments(p)
    return set(p._option_string_actions)


def realtime_compare(grid: Grid, args, out: Path) -> list[dict]:
    """Run the grid's [realtime] subset through `bilateral demo` and lockstep; one dict per run."""
    demo = _demo_module()
    opts = _demo_options(demo)
    for need in ("--duration-s", "--delay-ms", "--out"):
        if need not in opts:
            raise UserError(f"--realtime: `bilateral demo` has no {need} option")
    rt = grid.spec.realtime
    dur = rt.duration_s or args.duration_s or grid.spec.duration_s
    release = min(grid.spec.release_s, dur)
    # the network flags replace the subset's delay sweep: one run per controller with them
    flags = NetworkFlags.from_args(args)
    delays = [None] if flags else rt.delays_ms
    results = []
    for cname in rt.controllers:
        ctrl = resolve_controller(cname, grid.spec)
        for delay in delays:
            run_flags = flags or NetworkFlags(delay_ms=float(delay))
            tag = "network_flags" if delay is None else f"{_fmt_value(float(delay))}ms"
            d = out / "realtime" / f"{cname}_{tag}"
            argv = [sys.executable, "-m", "common.cli", "demo", "--duration-s", str(dur),
                    *run_flags.argv(), "--out", str(d)]
            if "--set" in opts:
                sets = ctrl.overrides + list(args.overrides)
                for s in [f"operator.release_s={release}"] + sets:
                    argv += ["--set", s]
                rel = release
            else:  # the demo runs its scenario's defaults: so does the lockstep reference
                sets, rel = [], None
            if "--scenario" in opts:
                argv += ["--scenario", ctrl.scenario or grid.spec.scenario]
            if "--session" in opts:  # do not meet someone else's demo on the same machine
                argv += ["--session", f"stress{os.getpid()}"]
            for flag in ("--no-dashboard", "--headless"):
                if flag in opts:
                    argv.append(flag)
            print(f"realtime: {' '.join(argv[3:])}", file=sys.stderr, flush=True)
            t0 = time.perf_counter()
            proc = subprocess.run(argv, cwd=os.getcwd(), capture_output=True, text=True,
                                  timeout=dur * 4 + 120)
            wall = time.perf_counter() - t0
            summary_path = d / "summary.json"
            rt_metrics: dict = {}
            error = ""
            if proc.returncode != 0 or not summary_path.exists():
                error = f"demo exited {proc.returncode}: {(proc.stderr or proc.stdout).strip()[-300:]}"
            else:
                data = json.loads(summary_path.read_text())
                rt_metrics = (data.get("metrics") if "metrics" in data else data) if isinstance(data, dict) else None
                if not rt_metrics:
                    rt_metrics, error = {}, f"{summary_path} has no metrics"
            if delay is None:
                cond = Condition(flags.describe(), {})
            else:
                cond = Condition(condition_name({"delay_ms": float(delay)}), {"delay_ms": float(delay)})
            job = {"index": 0, "controller": cname, "label": ctrl.label,
                   "scenario": ctrl.scenario or grid.spec.scenario, "overrides": sets, "condition": cond,
                   "seed": grid.spec.seeds[0], "duration_s": dur, "release_s": rel, "axes": list(BASE_AXES),
                   "network_flags": run_flags}
            lock = run_one(job)
            results.append({"controller": cname, "condition": cond.name, "duration_s": dur,
                            "lockstep": lock, "realtime": rt_metrics, "error": error, "wall_s": wall})
    return results


def realtime_markdown(results: list[dict]) -> list[str]:
    out = ["## Real time (`bilateral demo`) vs lockstep", "",
           "Same scenario, constant delay, same duration; real time adds timing noise "
           "(both modes must give the same trajectories up to it).", ""]
    for r in results:
        out += [f"### `{r['controller']}`, {r['condition']}, {r['duration_s']:g} s", ""]
        if r["error"]:
            out += [f"real-time run failed: `{r['error']}`", ""]
            continue
        out += ["| metric | lockstep | real time | real time / lockstep |", "|---|---|---|---|"]
        for k in COMPARE_KEYS:
            a, b = r["lockstep"].get(k), r["realtime"].get(k)
            if isinstance(a, str) or isinstance(b, str):
                out.append(f"| {k} | {a} | {b if b is not None else '-'} | |")
                continue
            fa = _fmt(a, "{:.4g}")
            fb = _fmt(b, "{:.4g}")
            ratio = "-" if not (isinstance(a, (int, float)) and isinstance(b, (int, float)) and a) \
                else f"{b / a:.2f}"
            out.append(f"| {k} | {fa} | {fb} | {ratio} |")
        out.append("")
    return out


# --------------------------------------------------------------------------- #
# CLI
# --------------------------------------------------------------------------- #
# the options that shape a sweep: --resume takes them from DIR/sweep.json instead
_SWEEP_OPTIONS = {"grid": "--grid", "duration_s": "--duration-s", "controllers": "--controllers",
                  "seed": "--seed", "seeds": "--seeds", "scenario": "--scenario", "overrides": "--set",
                  "out": "--out", "m2s": "--m2s", "s2m": "--s2m", "delay_ms": "--delay-ms"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--grid", help="built-in grid (quick, full) or a grid TOML file (default: quick)")
    p.add_argument("--out", type=Path, help="output directory (default: out/stress)")
    p.add_argument("--duration-s", type=float, help="simulated time per run (default: the grid's)")
    p.add_argument("--controllers", help=f"comma-separated subset of the grid's controllers "
                   f"(known: {', '.join(CONTROLLERS)})")
    p.add_argument("--seed", type=int, help="run every condition with this one seed (default: the grid's seeds)")
    p.add_argument("--seeds", type=int, metavar="N",
                   help="run every condition with seeds 0 .. N-1 (default: the grid's seeds)")
    p.add_argument("--scenario", help="base scenario instead of the grid's (built-in name or TOML); "
                   "`--scenario printed` runs the method as printed")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value in every run (repeatable)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                   help="parallel processes of the local pool (default: all cores)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run on this Dask distributed scheduler instead of the local pool")
    p.add_argument("--retries", type=int, default=2,
                   help="times a run lost with its worker is run again (default: 2)")
    p.add_argument("--resume", type=Path, metavar="DIR",
                   help="finish the sweep in DIR (its sweep.json and runs.jsonl): only the runs not done yet")
    p.add_argument("--realtime", action="store_true",
                   help="also run the grid's [realtime] subset with the real processes (bilateral demo) "
                        "and compare with lockstep in the report")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG heat maps")
    p.add_argument("--list", action="store_true", help="print the grid's runs and exit")
    add_network_arguments(p)  # on top of every run's condition (and the --realtime runs)


def _settings(args) -> dict:
    """What the sweep is (sweep.json): from the options, or from DIR/sweep.json with --resume."""
    if args.resume is not None:
        given = [flag for key, flag in _SWEEP_OPTIONS.items() if getattr(args, key, None) not in (None, [])]
        if given:
            raise UserError(f"--resume takes the sweep from {args.resume}/sweep.json; drop {', '.join(given)}")
        path = args.resume / "sweep.json"
        if not path.exists():
            raise UserError(f"--resume: {path} does not exist (not the output directory of a stress sweep)")
        try:
            settings = json.loads(path.read_text())
            settings["grid"], settings["grid_name"]  # noqa: B018 - the keys a sweep needs
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise UserError(f"--resume: {path} is not a sweep file ({_short(exc)})") from None
        return settings
    if args.seed is not None and args.seeds is not None:
        raise UserError("--seed and --seeds: give one of them")
    if args.seeds is not None and args.seeds < 1:
        raise UserError(f"--seeds must be >= 1, got {args.seeds}")
    if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s > 0):
        raise UserError(f"--duration-s must be > 0, got {args.duration_s}")
    name, data = load_grid_data(args.grid or "quick")
    seeds = [args.seed] if args.seed is not None else (list(range(args.seeds)) if args.seeds else None)
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()] if args.controllers else None
    return {"version": 1, "grid_name": name, "grid": data, "scenario": args.scenario,
            "controllers": controllers, "seeds": seeds, "duration_s": args.duration_s,
            "overrides": list(args.overrides),
            "network_flags": dataclasses.asdict(NetworkFlags.from_args(args))}


def _short(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def sweep_from(settings: dict) -> tuple[Grid, list[dict]]:
    try:
        grid = parse_grid(settings["grid"], settings["grid_name"])
    except ConfigError as exc:
        raise ConfigError(f"{settings['grid_name']}.toml: {exc.field}", exc.reason) from None
    spec = grid.spec
    if settings.get("scenario"):
        spec.scenario = settings["scenario"]
    if settings.get("controllers"):
        grid.controllers = [resolve_controller(c, spec) for c in settings["controllers"]]
    if settings.get("seeds"):
        spec.seeds = list(settings["seeds"])
    flags = NetworkFlags(**(settings.get("network_flags") or {}))
    return grid, make_jobs(grid, settings.get("duration_s"), settings.get("overrides") or [], flags or None)


def run(args) -> int:
    from common.tools.executor import make_executor

    settings = _settings(args)
    grid, jobs = sweep_from(settings)
    spec = grid.spec
    if args.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {args.jobs}")
    if args.retries < 0:
        raise UserError(f"--retries must be >= 0, got {args.retries}")
    if args.resume is not None:  # the rest of the run (realtime, report) sees the stored options
        args.duration_s, args.overrides = settings.get("duration_s"), list(settings.get("overrides") or [])
    if args.realtime:
        _demo_module()  # fail before the sweep, not after it
    for j in {j["controller"]: j for j in jobs}.values():  # a bad scenario or --set fails here, with its field
        build_scenario(j)
    if args.list:
        for j in jobs:
            print(f"{j['controller']:18s} seed {j['seed']}  {j['condition'].name}")
        print(f"{len(jobs)} runs")
        return 0
    out: Path = args.resume if args.resume is not None else (args.out or Path("out/stress"))
    executor = make_executor(args.scheduler, args.jobs, args.retries)  # a bad address fails before any write
    out.mkdir(parents=True, exist_ok=True)
    log = RunLog(out / "runs.jsonl")
    keys = [job_key(j) for j in jobs]
    stored = log.load() if args.resume is not None else {}
    done = {k: stored[k] for k in keys if k in stored and stored[k].get("status") != "error"}
    if args.resume is None:
        (out / "sweep.json").write_text(json.dumps(settings, indent=1) + "\n")
    todo = [j for j, k in zip(jobs, keys) if k not in done]
    dur = jobs[0]["duration_s"]
    if not args.scheduler:
        executor = make_executor(None, min(args.jobs, max(len(todo), 1)), args.retries)
    t0 = time.perf_counter()
    prog = Progress(len(todo))
    log.start(fresh=args.resume is None)
    try:
        with executor:
            print(f"stress grid '{grid.name}': {len(grid.conditions)} conditions x {len(grid.controllers)} "
                  f"controllers x {len(spec.seeds)} seeds = {len(jobs)} runs of {dur:g} s"
                  + (f", {len(done)} done before" if args.resume is not None else "")
                  + f"; {len(todo)} on {executor.description}", file=sys.stderr, flush=True)
            new = run_jobs(todo, executor, prog, log) if todo else []
    except KeyboardInterrupt:
        prog.close()
        print(f"interrupted: the finished runs are in {out}/runs.jsonl; finish with "
              f"`bilateral stress --resume {out}`", file=sys.stderr)
        raise
    finally:
        prog.close()
        log.close()
    wall = time.perf_counter() - t0
    by_key = dict(done) | {job_key(j): r for j, r in zip(todo, new)}
    rows = [by_key[k] for k in keys]
    write_csv(rows, out / "results.csv")
    meta = {"duration_s": dur, "release_s": jobs[0]["release_s"], "executor": executor.description,
            "wall_s": wall, "resumed": len(done)}
    if len(spec.seeds) > 1:
        write_cells_csv(grid, _cells(grid, rows), out / "cells.csv")
    figures = [] if args.no_plots else write_figures(grid, rows, out)
    meta["figures"] = figures
    realtime = realtime_compare(grid, args, out) if args.realtime else None
    (out / "report.md").write_text(report_markdown(grid, rows, meta, realtime))
    n_div = sum(r.get("status") == "diverged" for r in rows)
    n_err = sum(r.get("status") == "error" for r in rows)
    print(f"{len(rows)} runs ({len(new)} now, in {wall:.0f} s): {len(rows) - n_div - n_err} stable, {n_div} "
          f"diverged, {n_err} failed; wrote {out}/results.csv, report.md"
          + (f" and {len(figures)} PNGs" if figures else ""))
    return 0

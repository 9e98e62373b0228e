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
import importlib
import json
import math
import os
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import Any, Literal

from common.errors import ConfigError, UserError
from netem.network import NetworkFlags, add_network_arguments

GRID_DIR = Path(__file__).with_name("grids")
IMPAIRMENT_FIELDS = None  # filled lazily (netem.core import is cheap, but keep module import light)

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


def load_grid(name_or_path: str) -> Grid:
    from common.dataclass_io import load_toml

    path = Path(name_or_path)
    if not path.suffix and (GRID_DIR / f"{name_or_path}.toml").exists():
        path = GRID_DIR / f"{name_or_path}.toml"
    elif not path.exists():
        builtin = ", ".join(sorted(p.stem for p in GRID_DIR.glob("*.toml")))
        raise UserError(f"--grid: '{name_or_path}' is neither a file nor a built-in grid ({builtin})")
    try:
        return parse_grid(load_toml(path), path.stem)
    except ConfigError as exc:
        raise ConfigError(f"{path.name}: {exc.field}", exc.reason) from None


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
                  "reordered", "delivered_out_of_order"):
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


def run_one(job: dict) -> dict:
    """Worker: one lockstep run -> one results.csv row (a flat dict)."""
    from common.tools.sim import simulate

    t0 = time.perf_counter()
    cond: Condition = job["condition"]
    try:
        sc = build_scenario(job)
        result = simulate(sc)
    except UserError as exc:  # ConfigError does not pickle back from a worker: send its text
        raise UserError(f"{job['controller']} | {cond.name}: {exc}") from None
    row: dict[str, Any] = {
        "index": job["index"], "controller": job["controller"], "controller_label": job["label"],
        "condition": cond.name, "scripted": cond.scripted, "seed": job["seed"],
        "duration_s": job["duration_s"], "release_s": job["release_s"],
    }
    for k in job["axes"]:
        row[k] = getattr(sc.network.m2s, k)
    row["timeline"] = json.dumps({"directions": cond.directions, "step": cond.steps}) if cond.steps else ""
    row["outage_s"] = cond.outage_s
    # --m2s/--s2m/--delay-ms on top of the condition (the impairment columns above include them)
    row["network_flags"] = job["network_flags"].describe() if job.get("network_flags") else ""
    for k, v in result.metrics.items():
        if isinstance(v, (int, float, str, bool)) or v is None:
            row[k] = v
    row.update(_flat_stats(result))
    row["run_wall_s"] = time.perf_counter() - t0
    return row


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
        if self.tty:
            print(file=self.stream, flush=True)


def run_jobs(jobs: list[dict], n_jobs: int, progress: Progress | None = None) -> list[dict]:
    rows: list[dict | None] = [None] * len(jobs)
    if n_jobs <= 1:
        for job in jobs:
            rows[job["index"]] = r = run_one(job)
            if progress:
                progress.update(_note(r))
        return rows  # type: ignore[return-value]
    pool = ProcessPoolExecutor(max_workers=n_jobs)
    try:
        futures = {pool.submit(run_one, job): job for job in jobs}
        for fut in as_completed(futures):
            r = fut.result()
            rows[r["index"]] = r
            if progress:
                progress.update(_note(r))
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    return rows  # type: ignore[return-value]


def _status(row: dict) -> str:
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
        f"- {len(rows)} lockstep runs on {meta['jobs']} processes in {meta['wall_s']:.0f} s wall time",
        "- both directions get the same impairment (independent random streams) unless a condition "
        "says `directions`; *stable* = no non-finite state and |u| below the divergence bound "
        "(metrics: `common/metrics.py`, ALGORITHM.md 'Metrics'); errors of a diverged run are "
        "scored up to the divergence",
        "",
        "## Jitter", "", JITTER_NOTE, "",
        "## Summary", "",
        "| controller | stable | diverged | worst delayed tracking RMS of stable runs (mm) |",
        "|---|---|---|---|",
    ]
    for c in grid.controllers:
        rs = [r for r in rows if r["controller"] == c.name]
        ok = [r for r in rs if r.get("status") != "diverged"]
        worst = max((r["delayed_tracking_rms_m"] for r in ok
                     if isinstance(r.get("delayed_tracking_rms_m"), float)
                     and math.isfinite(r["delayed_tracking_rms_m"])), default=None)
        out.append(f"| {c.name} | {len(ok)}/{len(rs)} | {len(rs) - len(ok)} | {_fmt(worst, 'mm')} |")
    out.append("")
    multi_seed = len(spec.seeds) > 1
    for c in grid.controllers:
        out += [f"## `{c.name}`: {c.label}", ""]
        head = ["network condition"] + (["seed"] if multi_seed else []) + ["result"] + \
            [h for _, h, _ in REPORT_COLUMNS] + ["used m2s (%)"]
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "---|" * len(head))
        for r in rows:
            if r["controller"] != c.name:
                continue
            cells = [r["condition"]] + ([str(r["seed"])] if multi_seed else []) + [_status(r)]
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
    seed0 = grid.spec.seeds[0]
    x, y = _heat_axes(grid)
    if x is not None:
        xs = grid.axes[x]
        ys = grid.axes[y] if y else [None]
        others = {k: v[0] for k, v in grid.axes.items() if k not in (x, y)}
        fixed = ", ".join(f"{k} = {_fmt_value(v)}" for k, v in others.items())

        def cell(ctrl, xv, yv):
            for r in rows:
                if r["controller"] != ctrl or r["scripted"] or r["seed"] != seed0:
                    continue
                if r[x] != xv or (y and r[y] != yv) or any(r[k] != v for k, v in others.items()):
                    continue
                return r
            return None

        for key, title, fname in (("delayed_tracking_rms_m", "delayed tracking error RMS (mm)", "heatmap_tracking.png"),
                                  ("sync_error_rms_m", "sync error RMS (mm)", "heatmap_sync.png")):
            fig, axs = plt.subplots(1, len(ctrls), figsize=(3.2 * len(ctrls) + 1, 2.8 + 0.25 * len(ys)),
                                    squeeze=False)
            vals = np.full((len(ctrls), len(ys), len(xs)), np.nan)
            div = {}
            for ci, c in enumerate(ctrls):
                for yi, yv in enumerate(ys):
                    for xi, xv in enumerate(xs):
                        r = cell(c.name, xv, yv)
                        if r is None:
                            continue
                        if r.get("status") == "diverged":
                            div[ci, yi, xi] = r.get("diverged_at_s")
                        elif isinstance(r.get(key), float) and math.isfinite(r[key]):
                            vals[ci, yi, xi] = r[key] * 1e3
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
                            t = div[ci, yi, xi]
                            a.text(xi, yi, f"div\n{t:.1f}s" if t is not None else "div", ha="center",
                                   va="center", fontsize=7, color="#b00000")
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
            fig.suptitle(f"{title}" + (f" ({fixed})" if fixed else ""), fontsize=9)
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
            rs = [r for r in rows if r["controller"] == c.name and r["condition"] == cond.name]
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
    try:
        return importlib.import_module("common.tools.demo")
    except ModuleNotFoundError as exc:
        if exc.name == "common.tools.demo":
            raise UserError("--realtime needs `bilateral demo` (common/demo.py), which is not in this "
                            "build yet; run the stress grid without --realtime") from None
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
           "(DESIGN.md: both modes must give the same trajectories up to it).", ""]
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
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--grid", default="quick",
                   help="built-in grid (quick, full) or a grid TOML file (default: quick)")
    p.add_argument("--out", type=Path, default=Path("out/stress"), help="output directory (default: out/stress)")
    p.add_argument("--duration-s", type=float, help="simulated time per run (default: the grid's)")
    p.add_argument("--controllers", help=f"comma-separated subset of the grid's controllers "
                   f"(known: {', '.join(CONTROLLERS)})")
    p.add_argument("--seed", type=int, help="run every condition with this one seed (default: the grid's seeds)")
    p.add_argument("--scenario", help="base scenario instead of the grid's (built-in name or TOML); "
                   "`--scenario printed` runs the method as printed")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config value in every run (repeatable)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="parallel processes (default: all cores)")
    p.add_argument("--realtime", action="store_true",
                   help="also run the grid's [realtime] subset with the real processes (bilateral demo) "
                        "and compare with lockstep in the report")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG heat maps")
    p.add_argument("--list", action="store_true", help="print the grid's runs and exit")
    add_network_arguments(p)  # on top of every run's condition (and the --realtime runs)


def run(args) -> int:
    grid = load_grid(args.grid)
    spec = grid.spec
    if args.scenario:
        spec.scenario = args.scenario
    if args.controllers:
        wanted = [c.strip() for c in args.controllers.split(",") if c.strip()]
        grid.controllers = [resolve_controller(c, spec) for c in wanted]
    if args.seed is not None:
        spec.seeds = [args.seed]
    if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s > 0):
        raise UserError(f"--duration-s must be > 0, got {args.duration_s}")
    if args.jobs < 1:
        raise UserError(f"--jobs must be >= 1, got {args.jobs}")
    if args.realtime:
        _demo_module()  # fail before the sweep, not after it
    jobs = make_jobs(grid, args.duration_s, args.overrides, NetworkFlags.from_args(args))
    build_scenario(jobs[0])  # a bad scenario or --set fails here, once, with its field
    if args.list:
        for j in jobs:
            print(f"{j['controller']:18s} seed {j['seed']}  {j['condition'].name}")
        print(f"{len(jobs)} runs")
        return 0
    dur = jobs[0]["duration_s"]
    print(f"stress grid '{grid.name}': {len(grid.conditions)} conditions x {len(grid.controllers)} controllers"
          f" x {len(spec.seeds)} seeds = {len(jobs)} runs of {dur:g} s on {args.jobs} processes",
          file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    prog = Progress(len(jobs))
    try:
        rows = run_jobs(jobs, min(args.jobs, len(jobs)), prog)
    finally:
        prog.close()
    wall = time.perf_counter() - t0
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    write_csv(rows, out / "results.csv")
    meta = {"duration_s": dur, "release_s": jobs[0]["release_s"], "jobs": args.jobs, "wall_s": wall}
    figures = [] if args.no_plots else write_figures(grid, rows, out)
    meta["figures"] = figures
    realtime = realtime_compare(grid, args, out) if args.realtime else None
    (out / "report.md").write_text(report_markdown(grid, rows, meta, realtime))
    n_div = sum(r.get("status") == "diverged" for r in rows)
    print(f"{len(rows)} runs in {wall:.0f} s: {len(rows) - n_div} stable, {n_div} diverged; wrote "
          f"{out}/results.csv, report.md" + (f" and {len(figures)} PNGs" if figures else ""))
    return 0

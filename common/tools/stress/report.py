"""A sweep's outputs: ``results.csv`` and ``cells.csv``, ``report.md`` (summary, per-controller or
per-cell tables, the real-time comparison) and the figures (heat maps, stability map)."""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

from common.tools.stress.grid import Grid, fmt_value
from common.tools.stress.runner import status_text
from common.tools.stress.stats import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    CONFIDENCE,
    REPORT_COLUMNS,
    CellStats,
    cell_stats,
    grid_cells,
)

JITTER_NOTE = (
    "Jitter follows netem: each packet's delay is drawn independently and packets leave in "
    "due-time order, so **jitter reorders packets unless a rate is set** (`rate_bps` makes due "
    "times monotonic; `preserve_order = true` is our non-netem alternative). In the default "
    "`playout` link mode the de-jitter buffer puts them back in order and releases each at its "
    "sample time + D (D tracks the p99 delay), so the controller sees one constant delay; in "
    "`latest` mode the older packets are dropped as reordered (column *used* = accepted / sent, "
    "master -> slave).")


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
            cells = [r["condition"]] + [status_text(r)]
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
    cells = grid_cells(grid, rows)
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
        fixed = ", ".join(f"{k} = {fmt_value(v)}" for k, v in others.items())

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
                a.set_xticks(range(len(xs)), [fmt_value(v) for v in xs])
                a.set_yticks(range(len(ys)), [fmt_value(v) for v in ys] if y else [""])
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


# the metrics of the real-time section (realtime.realtime_compare's lockstep and demo runs)
COMPARE_KEYS = ["status", "sync_error_rms_m", "sync_error_after_release_max_m", "delayed_tracking_rms_m",
                "chattering_index", "peak_force_n", "operator_displacement_max_m", "growth_ratio"]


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

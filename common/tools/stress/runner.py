"""Running a sweep: jobs (one per controller x condition x seed), one lockstep run to one
``results.csv`` row, job keys and the run log ``runs.jsonl`` (``--resume``), the jobs on an
executor (:mod:`common.tools.executor`), and the progress line."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from common.tools.stress.grid import Condition, Grid
from netem.network import NetworkFlags

# the condition columns always present in results.csv (more if the grid sweeps other fields)
BASE_AXES = ("delay_ms", "jitter_ms", "loss_pct", "reorder_pct", "reorder_gap", "duplicate_pct", "corrupt_pct")

# results.csv columns that time a run: the only ones two runs of the same sweep may differ in
TIMING_COLUMNS = ("wall_time_s", "realtime_factor", "run_wall_s")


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


def status_text(row: dict) -> str:
    """A row's result as the progress line and the report say it: stable, diverged (at t), error."""
    if row.get("status") == "error":
        return f"error: {row.get('error', '')}"
    if row.get("status") == "diverged":
        t = row.get("diverged_at_s")
        return f"diverged at {t:.2f} s" if isinstance(t, (int, float)) and math.isfinite(t) else "diverged"
    return "stable"


def _note(row: dict) -> str:
    return f"{row['controller']} | {row['condition']}: {status_text(row)}"

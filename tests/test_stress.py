"""`bilateral stress`: grid parsing, an end-to-end tiny grid, and the quick grid itself (CI)."""
from __future__ import annotations

import argparse
import csv
import json
import struct
import tomllib
from pathlib import Path

import pytest

from common.errors import ConfigError, UserError
from common.tools.stress import cli
from common.tools.stress.grid import GridSpec, load_grid, parse_grid, resolve_controller
from common.tools.stress.runner import TIMING_COLUMNS, Progress, build_scenario, make_jobs
from common.tools.stress.stats import cell_stats

TINY = """
description = "tiny"
duration_s = 2.0
release_s = 1.0
controllers = ["default", "pd"]

[network]
delay_ms = [50.0, 100.0]
loss_pct = [0.0, 20.0]

[[condition]]
name = "outage"
delay_ms = 100.0
[[condition.step]]
at_s = 0.5
outage_s = 0.3
"""


def _args(grid, out: Path, **kw) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    argv = ["--grid", str(grid), "--out", str(out)]
    for k, v in kw.items():
        argv += [f"--{k.replace('_', '-')}", str(v)]
    return p.parse_args(argv)


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name} is not a PNG"
    return struct.unpack(">II", data[16:24])


# ---- grid parsing -----------------------------------------------------------
def test_grid_expands_to_the_cartesian_product():
    g = parse_grid(tomllib.loads("""
        controllers = ["default", "pd", "constant"]
        seeds = [0, 1]
        [network]
        delay_ms = [100, 300]
        jitter_ms = [0, 5, 20]
        loss_pct = [0, 1]
        reorder_pct = [0, 10]
        [[condition]]
        delay_ms = 300
        [[condition.step]]
        at_s = 1
        outage_s = 0.5
    """))
    product_conds = [c for c in g.conditions if not c.scripted]
    assert len(product_conds) == 2 * 3 * 2 * 2
    combos = {tuple(c.impairment[k] for k in ("delay_ms", "jitter_ms", "loss_pct", "reorder_pct"))
              for c in product_conds}
    assert len(combos) == 24 and (300.0, 20.0, 1.0, 10.0) in combos and (100.0, 0.0, 0.0, 0.0) in combos
    assert all(isinstance(c.impairment["delay_ms"], float) for c in product_conds)  # converted types
    scripted = [c for c in g.conditions if c.scripted]
    assert len(scripted) == 1 and scripted[0].outage_s == 0.5
    assert g.runs == 25 * 3 * 2
    jobs = make_jobs(g)
    assert len(jobs) == g.runs and sorted(j["index"] for j in jobs) == list(range(g.runs))
    assert {j["controller"] for j in jobs} == {"default", "pd", "constant"}


@pytest.mark.parametrize("text, field", [
    ("[network]\ndely_ms = [1]", "network.dely_ms"),
    ("[network]\nloss_pct = [150]", "network.loss_pct"),
    ("durration_s = 3", "durration_s"),
    ("controllers = ['nope']", "controllers"),
    ("[[condition]]\ndelay_ms = 1\nwibble = 2", "condition[0].wibble"),
    ("[[condition]]\ndelay_ms = 1\n[[condition.step]]\nat_s = 1\nset = {dly = 3}", "condition[0].step[0].set.dly"),
    ("[[condition]]\ndelay_ms = 1\ndirections = 'up'", "condition[0].directions"),
])
def test_bad_grid_keys_name_the_field(text, field):
    with pytest.raises(ConfigError) as exc:
        parse_grid(tomllib.loads(text))
    assert exc.value.field == field, str(exc.value)


def test_every_named_controller_is_a_compare_variant():
    from common.tools.variants import all_variants

    spec = GridSpec()
    variants = all_variants()
    assert len({v.key for v in variants}) == len(variants), "two variants share a key"
    for v in variants:
        c = resolve_controller(v.key, spec)
        assert (c.label, c.scenario, c.overrides) == (v.label, v.scenario, list(v.overrides))
    assert resolve_controller("pd", spec).overrides == ["controller.kind=pd"]
    assert resolve_controller("printed", spec).scenario == "printed"


def test_builtin_grids_parse_and_unknown_grid_is_a_user_error(tmp_path):
    quick, full = load_grid("quick"), load_grid("full")
    assert full.runs > quick.runs
    assert {"default", "pd"} <= {c.name for c in quick.controllers}
    assert any(c.outage_s > 0 for c in quick.conditions)
    with pytest.raises(UserError):
        load_grid(str(tmp_path / "missing.toml"))


def test_condition_reaches_the_scenario_and_timeline():
    g = parse_grid(tomllib.loads(TINY))
    job = [j for j in make_jobs(g, overrides=["sim.noise_std_m=0"]) if j["condition"].scripted][0]
    sc = build_scenario(job)
    assert sc.network.m2s.delay_ms == 100.0 and sc.sim.duration_s == 2.0 and sc.operator.release_s == 1.0
    assert sc.sim.noise_std_m == 0.0
    assert sc.network.timeline("m2s").outage_windows_ns() == [(500_000_000, 800_000_000)]
    assert sc.network.timeline("s2m").outage_windows_ns() == [(500_000_000, 800_000_000)]


# ---- a tiny grid end to end ---------------------------------------------------
def test_tiny_grid_end_to_end(tmp_path):
    grid = tmp_path / "tiny.toml"
    grid.write_text(TINY.replace("delay_ms = [50.0, 100.0]", "delay_ms = [100.0]"))  # 2 + 1 conditions
    out = tmp_path / "out"
    assert cli.run(_args(grid, out, jobs=2)) == 0
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert len(rows) == 3 * 2
    for col in ("controller", "condition", "delay_ms", "jitter_ms", "loss_pct", "reorder_pct",
                "duplicate_pct", "corrupt_pct", "timeline", "seed", "status", "diverged_at_s",
                "sync_error_rms_m", "delayed_tracking_rms_m", "chattering_index", "growth_ratio",
                "wall_time_s", "run_wall_s", "m2s_dropped_loss", "m2s_dropped_outage"):
        assert col in rows[0], col
    assert {(r["controller"], r["loss_pct"]) for r in rows if r["timeline"] == ""} == {
        ("default", "0.0"), ("default", "20.0"), ("pd", "0.0"), ("pd", "20.0")}
    lossy = [r for r in rows if r["loss_pct"] == "20.0"]
    assert all(int(r["m2s_dropped_loss"]) > 0 for r in lossy)
    outage = [r for r in rows if r["timeline"]]
    assert len(outage) == 2 and all(int(r["m2s_dropped_outage"]) > 0 for r in outage)
    assert all(float(r["sim_time_s"]) == pytest.approx(2.0) for r in rows if r["status"] == "ok")
    report = (out / "report.md").read_text()
    assert "## `default`" in report and "## `pd`" in report
    assert "jitter reorders packets unless a rate is set" in report
    for name in ("default", "pd"):
        section = report.split(f"## `{name}`")[1].split("\n## ")[0]
        body = [line for line in section.splitlines() if line.startswith("| ")][1:]  # after the header
        assert len(body) == 3 and sum("| delay 100 ms" in line for line in body) == 2, section
    for png in ("heatmap_tracking.png", "heatmap_sync.png", "stability.png"):
        w, h = _png_size(out / png)
        assert w > 100 and h > 100 and (out / png).stat().st_size > 2000


def test_realtime_without_demo_is_a_clear_user_error(tmp_path, monkeypatch):
    import importlib

    from common.tools.stress import realtime

    real = importlib.import_module

    def fake(name, *a, **k):
        if name == "common.tools.demo":
            raise ModuleNotFoundError("No module named 'common.tools.demo'", name="common.tools.demo")
        return real(name, *a, **k)

    monkeypatch.setattr(realtime.importlib, "import_module", fake)
    args = _args("quick", tmp_path)
    args.realtime = True
    with pytest.raises(UserError, match="bilateral demo"):
        cli.run(args)
    assert not (tmp_path / "results.csv").exists()  # failed before the sweep


def test_progress_lines_when_not_a_tty():
    import io

    buf = io.StringIO()
    p = Progress(4, stream=buf)
    p.update("a")
    p.update("b")
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("[1/4] elapsed 0:00 ETA ") and lines[1].startswith("[2/4]")


# ---- the quick grid (CI) ------------------------------------------------------
@pytest.mark.stress
def test_quick_grid(tmp_path):
    out = tmp_path / "quick"
    assert cli.run(_args("quick", out)) == 0
    grid = load_grid("quick")
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert len(rows) == grid.runs
    for ctrl in ("default", "pd"):
        mine = [r for r in rows if r["controller"] == ctrl and float(r["outage_s"]) == 0]
        assert len(mine) == sum(c.outage_s == 0 for c in grid.conditions)
        bad = [(r["condition"], r["diverged_at_s"]) for r in mine if r["status"] != "ok"]
        assert not bad, f"{ctrl} diverged in {bad}"
        # stable means bounded too: the tracking error stays at the cm level
        assert max(float(r["delayed_tracking_rms_m"]) for r in mine) < 0.05
    printed = [r for r in rows if r["controller"] == "printed"]
    assert printed and all(r["status"] == "diverged" for r in printed)  # the grid can see divergence
    assert (out / "report.md").exists() and (out / "stability.png").exists()


# ---- seeds: the statistics of a cell ----------------------------------------
def _run(status="ok", **metrics):
    return {"status": status, "diverged_at_s": 1.5 if status == "diverged" else None, **metrics}


def test_cell_stats_wilson_interval_and_quantiles_with_a_diverged_run():
    rows = [_run(sync_error_rms_m=v) for v in (1.0, 2.0, 3.0, 4.0)] + [_run("diverged", sync_error_rms_m=0.5)]
    rows.append(_run("error"))
    c = cell_stats(rows, ["sync_error_rms_m"])
    assert (c.runs, c.stable, c.failed, c.diverged_at_s) == (5, 4, 1, [1.5])
    # Wilson score interval of 4/5 at 95 %, by its closed form
    z, n, p = 1.959963984540054, 5, 0.8
    mid, half = (p + z * z / (2 * n)) / (1 + z * z / n), z / (1 + z * z / n) * (p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5
    assert c.stable_ci == pytest.approx((mid - half, mid + half), rel=1e-9)
    e = c.metrics["sync_error_rms_m"]
    assert e["median"] == 3.0  # the diverged run sorts above every stable one (its 0.5 is not used)
    assert e["p95"] == float("inf") and e["p95_ci"][1] == float("inf")
    lo, hi = e["median_ci"]
    assert 1.0 <= lo <= 3.0 <= hi
    again = cell_stats(rows, ["sync_error_rms_m"])
    assert again.metrics == c.metrics  # the bootstrap has a fixed seed


def test_cell_stats_of_one_run_has_no_intervals_and_its_value_as_p95():
    c = cell_stats([_run(sync_error_rms_m=0.25)], ["sync_error_rms_m"])
    e = c.metrics["sync_error_rms_m"]
    assert e["median"] == e["p95"] == 0.25 and e["median_ci"] is None and e["p95_ci"] is None
    assert c.stable == 1 and c.stable_ci[1] == 1.0


# ---- seeds, failed runs and resume end to end ----------------------------------
SMALL = """
duration_s = 0.5
release_s = 0.25
controllers = ["default"]
[network]
delay_ms = [100.0]
loss_pct = [0.0, 20.0]
"""


def test_seeds_report_per_cell_and_a_failed_run_is_a_row(tmp_path, monkeypatch):
    from common.tools import sim

    real = sim.simulate

    def flaky(sc):
        if sc.network.m2s.loss_pct > 0 and sc.sim.seed == 1:
            raise FloatingPointError("boom")
        return real(sc)

    monkeypatch.setattr(sim, "simulate", flaky)  # --jobs 1 runs in this process
    grid = tmp_path / "small.toml"
    grid.write_text(SMALL)
    out = tmp_path / "out"
    assert cli.run(_args(grid, out, jobs=1, seeds=3)) == 0
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert len(rows) == 2 * 3 and [r["seed"] for r in rows] == ["0", "1", "2"] * 2
    bad = [r for r in rows if r["status"] == "error"]
    assert len(bad) == 1 and bad[0]["error"].startswith("FloatingPointError: boom")
    assert bad[0]["loss_pct"] == "20.0" and bad[0]["seed"] == "1"
    report = (out / "report.md").read_text()
    assert "## Failed runs" in report and "FloatingPointError: boom" in report
    assert "| delay 100 ms | 3/3 [0.44, 1.00] |" in report
    assert "| delay 100 ms, loss 20 % | 2/2 [0.34, 1.00], 1 failed |" in report
    cells = list(csv.DictReader((out / "cells.csv").open()))
    assert [(c["runs"], c["failed"]) for c in cells] == [("3", "0"), ("2", "1")]
    assert 0 < float(cells[0]["sync_error_rms_m_median_ci_low"]) <= float(cells[0]["sync_error_rms_m_median"])
    assert (out / "runs.jsonl").read_text().count("\n") == 6
    sweep = json.loads((out / "sweep.json").read_text())
    assert sweep["seeds"] == [0, 1, 2] and sweep["grid_name"] == "small"


@pytest.mark.parametrize("argv, message", [
    (["--resume", "{tmp}"], "sweep.json does not exist"),
    (["--resume", "{tmp}", "--grid", "quick"], "drop --grid"),
    (["--seeds", "0"], "--seeds must be >= 1"),
    (["--seed", "1", "--seeds", "2"], "give one of them"),
    (["--scheduler", "localhost:8786"], "tcp://HOST:PORT"),
    (["--retries", "-1"], "--retries must be >= 0"),
])
def test_bad_sweep_options_are_user_errors(tmp_path, argv, message):
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    with pytest.raises(UserError, match=message):
        cli.run(p.parse_args(argv if "--resume" in argv else [*argv, "--out", str(tmp_path / "o")]))
    assert not (tmp_path / "o").exists()  # nothing written


def _without_timings(path: Path) -> list[dict]:
    rows = list(csv.DictReader(path.open()))
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


@pytest.mark.integration
def test_resume_after_a_kill_mid_sweep_gives_the_uninterrupted_results(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from tests.proc_util import ROOT

    grid = tmp_path / "small.toml"
    grid.write_text(SMALL)
    whole, cut = tmp_path / "whole", tmp_path / "cut"
    assert cli.run(_args(grid, whole, jobs=1, seeds=3)) == 0
    proc = subprocess.Popen([sys.executable, "-m", "common.cli", "stress", "--grid", str(grid), "--seeds", "3",
                             "--jobs", "2", "--no-plots", "--out", str(cut)], cwd=ROOT,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)), start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    runs = cut / "runs.jsonl"
    try:
        deadline = time.monotonic() + 120
        while not (runs.exists() and runs.read_text().count("\n") >= 2):
            assert proc.poll() is None and time.monotonic() < deadline, "the sweep ended before the kill"
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the CLI and its pool's workers
        proc.wait()
    kept = runs.read_text().count("\n")
    assert 2 <= kept < 6 and not (cut / "results.csv").exists()
    with runs.open("a") as fh:
        fh.write('{"key": "cut mid-li')  # a kill can leave half a line
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    assert cli.run(p.parse_args(["--resume", str(cut), "--jobs", "1", "--no-plots"])) == 0
    assert _without_timings(cut / "results.csv") == _without_timings(whole / "results.csv")
    assert runs.read_text().count("\n") == 6  # the cut line dropped, only the missing runs run
    assert "of them from an earlier, interrupted sweep" in (cut / "report.md").read_text()

"""`bilateral stress`: grid parsing, an end-to-end tiny grid, and the quick grid itself (CI)."""
from __future__ import annotations

import argparse
import csv
import struct
import tomllib
from pathlib import Path

import pytest

from common.errors import ConfigError, UserError
from netem import stress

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
    stress.add_arguments(p)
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
    g = stress.parse_grid(tomllib.loads("""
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
    jobs = stress.make_jobs(g)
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
        stress.parse_grid(tomllib.loads(text))
    assert exc.value.field == field, str(exc.value)


def test_every_named_controller_is_a_compare_variant():
    spec = stress.GridSpec()
    for name in stress.CONTROLLERS:
        c = stress.resolve_controller(name, spec)
        assert c.label == stress.CONTROLLERS[name]
    assert stress.resolve_controller("pd", spec).overrides == ["controller.kind=pd"]
    assert stress.resolve_controller("printed", spec).scenario == "printed"


def test_builtin_grids_parse_and_unknown_grid_is_a_user_error(tmp_path):
    quick, full = stress.load_grid("quick"), stress.load_grid("full")
    assert full.runs > quick.runs
    assert {"default", "pd"} <= {c.name for c in quick.controllers}
    assert any(c.outage_s > 0 for c in quick.conditions)
    with pytest.raises(UserError):
        stress.load_grid(str(tmp_path / "missing.toml"))


def test_condition_reaches_the_scenario_and_timeline():
    g = stress.parse_grid(tomllib.loads(TINY))
    job = [j for j in stress.make_jobs(g, overrides=["sim.noise_std_m=0"]) if j["condition"].scripted][0]
    sc = stress.build_scenario(job)
    assert sc.network.m2s.delay_ms == 100.0 and sc.sim.duration_s == 2.0 and sc.operator.release_s == 1.0
    assert sc.sim.noise_std_m == 0.0
    assert sc.network.timeline("m2s").outage_windows_ns() == [(500_000_000, 800_000_000)]
    assert sc.network.timeline("s2m").outage_windows_ns() == [(500_000_000, 800_000_000)]


# ---- a tiny grid end to end ---------------------------------------------------
def test_tiny_grid_end_to_end(tmp_path):
    grid = tmp_path / "tiny.toml"
    grid.write_text(TINY.replace("delay_ms = [50.0, 100.0]", "delay_ms = [100.0]"))  # 2 + 1 conditions
    out = tmp_path / "out"
    assert stress.run(_args(grid, out, jobs=2)) == 0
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

    real = importlib.import_module

    def fake(name, *a, **k):
        if name == "common.tools.demo":
            raise ModuleNotFoundError("No module named 'common.tools.demo'", name="common.tools.demo")
        return real(name, *a, **k)

    monkeypatch.setattr(stress.importlib, "import_module", fake)
    args = _args("quick", tmp_path)
    args.realtime = True
    with pytest.raises(UserError, match="bilateral demo"):
        stress.run(args)
    assert not (tmp_path / "results.csv").exists()  # failed before the sweep


def test_progress_lines_when_not_a_tty():
    import io

    buf = io.StringIO()
    p = stress.Progress(4, stream=buf)
    p.update("a")
    p.update("b")
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("[1/4] elapsed 0:00 ETA ") and lines[1].startswith("[2/4]")


# ---- the quick grid (CI) ------------------------------------------------------
@pytest.mark.stress
def test_quick_grid(tmp_path):
    out = tmp_path / "quick"
    assert stress.run(_args("quick", out)) == 0
    grid = stress.load_grid("quick")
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

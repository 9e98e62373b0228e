"""``bilateral stress``: the options, the sweep's settings (``sweep.json``, or ``--resume``), and
:func:`run`: the grid's jobs on the executor, then the outputs."""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

from common.errors import ConfigError, UserError
from common.tools.stress.grid import GRID_DIR, Grid, load_grid_data, parse_grid, resolve_controller
from common.tools.stress.realtime import demo_module, realtime_compare
from common.tools.stress.report import report_markdown, write_cells_csv, write_csv, write_figures
from common.tools.stress.runner import Progress, RunLog, build_scenario, job_key, make_jobs, run_jobs
from common.tools.stress.stats import grid_cells
from common.tools.variants import all_variants
from netem.network import NetworkFlags, add_network_arguments

# the options that shape a sweep: --resume takes them from DIR/sweep.json instead
_SWEEP_OPTIONS = {"grid": "--grid", "duration_s": "--duration-s", "controllers": "--controllers",
                  "seed": "--seed", "seeds": "--seeds", "scenario": "--scenario", "overrides": "--set",
                  "out": "--out", "m2s": "--m2s", "s2m": "--s2m", "delay_ms": "--delay-ms"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    builtin = ", ".join(sorted(g.stem for g in GRID_DIR.glob("*.toml")))
    p.add_argument("--grid", help=f"built-in grid ({builtin}) or a grid TOML file (default: quick)")
    p.add_argument("--out", type=Path, help="output directory (default: out/stress)")
    p.add_argument("--duration-s", type=float, help="simulated time per run (default: the grid's)")
    p.add_argument("--controllers", help=f"comma-separated subset of the grid's controllers "
                   f"(known: {', '.join(v.key for v in all_variants())}, and the grid's [variant.NAME])")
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
    from common.runtime.auth import refuse_key_overrides
    from common.tools.executor import make_executor

    refuse_key_overrides(args.overrides)  # a key on the command line is readable by every user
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
        demo_module()  # fail before the sweep, not after it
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
        write_cells_csv(grid, grid_cells(grid, rows), out / "cells.csv")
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

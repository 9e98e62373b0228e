"""``--realtime``: the grid's ``[realtime]`` subset run with the real processes (``bilateral demo``,
a subprocess per run) and the same runs in lockstep, for the report's comparison."""
from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from common.errors import UserError
from common.tools.stress.grid import Condition, Grid, condition_name, fmt_value, resolve_controller
from common.tools.stress.runner import BASE_AXES, run_one
from netem.network import NetworkFlags


def demo_module():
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
    demo = demo_module()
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
            tag = "network_flags" if delay is None else f"{fmt_value(float(delay))}ms"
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

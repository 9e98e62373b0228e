"""``bilateral bench``: the command, the stress and fuzz sections, and ``bench.json``."""
from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import importlib.util
import inspect
import json
import math
import subprocess
import sys
import time
from pathlib import Path

from common.tools.bench.machine import ROOT, _child_env, log, machine_info
from common.tools.bench.packet_path import bench_packet_path
from common.tools.bench.realtime import bench_realtime, bench_realtime_floor
from common.tools.bench.report import (
    _STEP_NAMES,
    _fmt,
    flat_results,
    render_markdown,
    summary_screen,
    targets_table,
)
from common.tools.bench.step_cost import (
    bench_lockstep,
    bench_lockstep_profile,
    bench_per_step,
)
from common.tools.bench.sweep_throughput import bench_executor
from common.tools.bench.traffic_floor import bench_traffic_floor
from common.tools.bench.wake_cost import bench_wake_cost


def bench_stress(out_dir: Path) -> dict:
    log("stress: bilateral stress --grid quick (minutes) ...")
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "common.cli", "stress", "--grid", "quick", "--out",
                           str(out_dir), "--no-plots"], cwd=str(ROOT), env=_child_env(),
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wall = time.monotonic() - t0
    (out_dir / "stress.log").write_text(proc.stdout) if out_dir.exists() else None
    log(f"  stress quick grid: {wall:.1f} s (exit {proc.returncode})")
    return {"wall_s": wall, "exit_code": proc.returncode}


_FUZZ_NAMES = ("fuzz_link", "fuzz_decoder", "fuzz_packets", "fuzz", "run_fuzz", "run")


def bench_fuzz(n: int) -> dict | None:
    if importlib.util.find_spec("common.tools.fuzz") is None:
        return None
    mod = importlib.import_module("common.tools.fuzz")
    fn = next((getattr(mod, name) for name in _FUZZ_NAMES if callable(getattr(mod, name, None))), None)
    if fn is None:
        return {"error": "common.tools.fuzz has none of " + ", ".join(_FUZZ_NAMES)}
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        params = {}
    kwargs = {}
    for name in ("n", "count", "iterations", "n_packets"):
        if name in params:
            kwargs[name] = n
            break
    log(f"fuzz: common.tools.fuzz.{fn.__name__}({n}) ...")
    t0 = time.perf_counter()
    result = fn(**kwargs) if kwargs else fn(n)
    wall = time.perf_counter() - t0
    out = {"function": fn.__name__, "n": n, "wall_s": wall, "per_s": n / wall if wall > 0 else None}
    if isinstance(result, dict):
        out["result"] = {k: v for k, v in result.items() if isinstance(v, (int, float, str, bool)) or v is None}
    log(f"  fuzz: {n} in {wall:.2f} s -> {out['per_s']:.0f}/s")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true",
                        help="shorter runs: 2 s lockstep, 10 s real time, 3 s latency pairs, no stress grid")
    parser.add_argument("--out", default="out/bench", metavar="DIR", help="write DIR/bench.json and DIR/bench.md")
    parser.add_argument("--scenario", default="paper", metavar="NAME|FILE", help="scenario (default: paper)")
    parser.add_argument("--skip-stress", action="store_true", help="do not time the stress quick grid")
    parser.add_argument("--skip-executor", action="store_true",
                        help="do not compare the local pool with a loopback Dask cluster (skipped by --quick)")
    parser.add_argument("--skip-realtime", action="store_true", help="do not run the 1 kHz demo runs")
    parser.add_argument("--skip-latency", action="store_true", help="do not measure the packet path latency")
    parser.add_argument("--skip-lockstep", action="store_true", help="do not measure the lockstep speed")
    parser.add_argument("--fuzz-n", type=int, default=None,
                        help="fuzz inputs through common.tools.fuzz (default 10^6, --quick 10^5; 0 skips)")
    parser.add_argument("--realtime-duration-s", type=float, default=None,
                        help="length of each real-time run (default 60, --quick 10)")
    parser.add_argument("--lockstep-duration-s", type=float, default=None,
                        help="simulated time of each lockstep run (default 10, --quick 2)")
    parser.add_argument("--steps", type=int, default=None,
                        help="calls per per-step measurement (default 20000, --quick 3000)")


def run(args: argparse.Namespace) -> int:
    quick = args.quick
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    n_steps = args.steps or (3000 if quick else 20000)
    lock_s = args.lockstep_duration_s or (2.0 if quick else 10.0)
    rt_s = args.realtime_duration_s or (10.0 if quick else 60.0)
    lat_s, lat_rounds = (3.0, 1) if quick else (10.0, 2)
    fuzz_n = args.fuzz_n if args.fuzz_n is not None else (10**5 if quick else 10**6)
    skip_stress = args.skip_stress or quick
    t_start = time.monotonic()
    r: dict = {"mode": "quick" if quick else "full",
               "started": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
               "machine": machine_info(), "scenario": args.scenario, "skipped": []}
    log(f"{r['mode']} run on {r['machine']['cpu']} ({r['machine']['cores']} cores), load average "
        f"{r['machine']['loadavg_start'][0]:.2f}; writing {out}/bench.json and bench.md")

    r["machine"]["wake_cost"] = wc = bench_wake_cost()
    log(f"a wake-up costs {wc['timed_sleep_us']:.1f} us of CPU from a timed sleep, "
        f"{_fmt(wc['pipe_wakeup_us'])} us from a pipe (a Python thread, min of 3 x {wc['wakeups']})")

    log(f"per-step cost: {n_steps} back-to-back calls each ...")
    r["per_step_us"] = bench_per_step(args.scenario, n_steps)
    ps = r["per_step_us"]
    log("  " + ", ".join(f"{k} {ps[k]['median_us']:.1f}" for k, _ in _STEP_NAMES if k in ps) + " us (median)")

    if args.skip_lockstep:
        r["lockstep"] = None
        r["skipped"].append("lockstep")
    else:
        log(f"lockstep: paper scenario, {lock_s:g} s simulated, DSMC and PD ...")
        r["lockstep"] = bench_lockstep(args.scenario, lock_s)
        r["lockstep"]["profile"] = bench_lockstep_profile(args.scenario, 1000 if quick else 3000)

    if args.skip_realtime:
        r["realtime"] = None
        r["skipped"].append("real time")
    else:
        r["realtime"] = {}
        for name, fifo in (("normal", False), ("fifo", True)):
            d = out / f"realtime_{name}"
            d.mkdir(parents=True, exist_ok=True)
            try:
                r["realtime"][f"floor_{name}"] = bench_realtime_floor(rt_s, fifo)
            except Exception as exc:
                log(f"  floor run failed: {type(exc).__name__}: {exc}")
                r["realtime"][f"floor_{name}"] = None
            try:
                r["realtime"][name] = bench_realtime(rt_s, fifo, d, args.scenario)
            except Exception as exc:  # keep the rest of the bench
                log(f"  real-time run failed: {exc}")
                r["realtime"][name] = None
        # the CPU of the demo's traffic with no work, right after the demo it is compared with
        try:
            r["realtime"]["traffic_floor_fifo"] = bench_traffic_floor(min(rt_s, 30.0), fifo=True)
        except Exception as exc:
            log(f"  traffic floor failed: {type(exc).__name__}: {exc}")
            r["realtime"]["traffic_floor_fifo"] = None

    if args.skip_latency:
        r["packet_path"] = None
        r["skipped"].append("packet path latency")
    else:
        r["packet_path"] = bench_packet_path(lat_s, lat_rounds)

    if skip_stress:
        r["stress"] = None
        r["skipped"].append("stress grid")
    else:
        d = out / "stress"
        d.mkdir(parents=True, exist_ok=True)
        r["stress"] = bench_stress(d)

    if args.skip_executor or quick:
        r["executor"] = None
        r["skipped"].append("executor (local pool vs Dask cluster)")
    else:
        try:
            r["executor"] = bench_executor()
        except Exception as exc:  # keep the rest of the bench
            log(f"  executor bench failed: {type(exc).__name__}: {exc}")
            r["executor"] = None

    r["fuzz"] = None
    if fuzz_n > 0:
        try:
            r["fuzz"] = bench_fuzz(fuzz_n)
        except Exception as exc:
            log(f"  fuzz failed: {type(exc).__name__}: {exc}")
            r["fuzz"] = {"error": f"{type(exc).__name__}: {exc}"}
    if r["fuzz"] is None:
        r["skipped"].append("fuzz (no common.tools.fuzz)" if fuzz_n > 0 else "fuzz")

    r["results"] = flat_results(r)
    r["targets"] = targets_table(r["results"])
    r["wall_s"] = time.monotonic() - t_start
    (out / "bench.json").write_text(json.dumps(_json_clean(r), indent=2) + "\n")
    (out / "bench.md").write_text(render_markdown(r))
    print(summary_screen(r), flush=True)
    log(f"wrote {out / 'bench.json'} and {out / 'bench.md'} in {r['wall_s']:.0f} s")
    return 0


def _json_clean(v):
    if isinstance(v, dict):
        return {str(k): _json_clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_clean(x) for x in v]
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if hasattr(v, "item") and callable(v.item):  # numpy scalar
        return _json_clean(v.item())
    return v

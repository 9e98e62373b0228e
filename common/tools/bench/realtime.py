"""The real-time run: ``bilateral demo`` at 1 kHz, with and without SCHED_FIFO, and the bare-loop floor."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from common.runtime.transport import free_port_block
from common.tools.bench.machine import ROOT, _child_env, log
from common.tools.bench.report import _fmt
from common.tools.bench.stats import missed_fraction

# the emulator direction each side receives
INCOMING = {"master": "s2m", "slave": "m2s"}


def _side_loop(summary: dict, side: str) -> dict | None:
    s = summary.get(side)
    if not s:
        return None
    lp = s["loop"]
    steps, missed = int(lp.get("steps") or 0), int(lp.get("missed_deadlines") or 0)
    out = {"period_error_p50_us": lp.get("period_error_p50_us"), "period_error_p99_us": lp.get("period_error_p99_us"),
           "period_error_max_us": lp.get("period_error_max_us"), "missed_deadlines": missed, "steps": steps,
           "missed_fraction": missed_fraction(missed, steps), "late_steps": lp.get("late_steps"),
           "realtime": lp.get("realtime"),
           # the plant keeps wall time: simulated over wall time, and how late steps ran
           "sim_time_s": s.get("sim_time_s"), "wall_time_s": s.get("wall_time_s"),
           "sim_over_wall": (s["sim_time_s"] / s["wall_time_s"]) if s.get("sim_time_s") and s.get("wall_time_s")
           else None, "late_steps_total": s.get("late_steps"), "max_late_ms": s.get("max_late_ms")}
    # the one-way delay this side measured on what it received, beyond the configured delay
    link = s.get("link") or {}
    incoming = summary.get(INCOMING[side])
    out["receiver_delay_excess_p50_ms"] = out["receiver_delay_excess_p99_ms"] = None
    try:
        from netem.core import Impairment

        delay_ms = Impairment.from_netem(incoming).delay_ms if isinstance(incoming, str) else None
    except Exception:
        delay_ms = None
    if delay_ms is not None:
        for q in ("p50", "p99"):
            v = link.get(f"delay_{q}_ms")
            out[f"receiver_delay_excess_{q}_ms"] = None if v is None else v - delay_ms
    return out


def bench_realtime(duration_s: float, fifo: bool, out_dir: Path, scenario_name: str) -> dict:
    base = free_port_block(4)
    dash_port = free_port_block(1)
    cmd = [sys.executable, "-m", "common.cli", "demo", "--scenario", scenario_name, "--duration-s",
           f"{duration_s:g}", "--out", str(out_dir), "--base-port", str(base), "--dashboard-port", str(dash_port),
           "--session", f"bench{os.getpid()}", "--realtime-priority" if fifo else "--no-realtime-priority"]
    log(f"real time {'SCHED_FIFO' if fifo else 'normal scheduling'}: {duration_s:g} s demo "
        f"(ports {base}-{base + 3}, dashboard {dash_port}) ...")
    t0 = time.monotonic()
    proc = subprocess.run(cmd, cwd=str(ROOT), env=_child_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, timeout=duration_s + 120)
    wall = time.monotonic() - t0
    (out_dir / "demo.log").write_text(proc.stdout)
    summary_path = out_dir / "summary.json"
    if not summary_path.exists():
        raise RuntimeError(f"demo wrote no summary.json (exit {proc.returncode}); see {out_dir / 'demo.log'}")
    summary = json.loads(summary_path.read_text())
    res: dict = {"duration_s": duration_s, "wall_s": wall, "exit_code": proc.returncode,
                 "dashboard": "dashboard" in (summary.get("exit_codes") or {})}
    for side in ("master", "slave"):
        res[side] = _side_loop(summary, side)
    netem = summary.get("netem") or {}
    rel = netem.get("release_error_us") or {}
    res["relay_release_error_p50_us"] = rel.get("p50")
    res["relay_release_error_p99_us"] = rel.get("p99")
    res["relay_release_error_max_us"] = rel.get("max")
    # the relay's adaptive spin (netem.relay): its window at the end, wake-ups, time spun
    res["relay_spin"] = netem.get("spin")
    sides = [res[s] for s in ("master", "slave") if res[s]]
    res["missed_deadlines"] = sum(s["missed_deadlines"] for s in sides) if sides else None
    res["missed_fraction"] = max(s["missed_fraction"] for s in sides) if sides else None
    res["period_error_p99_us"] = max(s["period_error_p99_us"] for s in sides) if sides else None
    res["period_error_p50_us"] = max(s["period_error_p50_us"] for s in sides) if sides else None
    res["period_error_max_us"] = max(s["period_error_max_us"] for s in sides) if sides else None
    res["realtime_granted"] = all(bool(s["realtime"]) for s in sides) if sides else False
    ratios = [s["sim_over_wall"] for s in sides if s.get("sim_over_wall") is not None]
    res["sim_over_wall_min"] = min(ratios) if len(ratios) == len(sides) and sides else None
    # each process's CPU share over the run once started (bilateral demo, /proc/PID/stat)
    cpu = summary.get("cpu") or {}
    res["cpu_cores"] = cpu.get("processes")
    res["cpu_total_cores"] = cpu.get("total")
    res["cpu_window_s"] = cpu.get("window_s")
    log(f"  missed {res['missed_deadlines']} ({100 * (res['missed_fraction'] or 0):.3f}%), period error p99 "
        f"{_fmt(res['period_error_p99_us'])} us (max {_fmt(res['period_error_max_us'])}), relay release p99 "
        f"{_fmt(res['relay_release_error_p99_us'])} us; simulated / wall time >= {_fmt(res['sim_over_wall_min'], 5)}; "
        f"CPU {_fmt(res['cpu_total_cores'], 2)} cores ("
        + ", ".join(f"{n} {_fmt(c, 2)}" for n, c in (res["cpu_cores"] or {}).items()) + ")")
    return res


def _child_floor(fifo: bool, duration_s: float, spin_us: float, fair_slice_us: float) -> int:
    """A bare 1 kHz RateLoop, no work, no zenoh: prints its stats as one JSON line."""
    from common.runtime.loop import MonotonicClock, RateLoop

    loop = RateLoop(1_000_000, MonotonicClock(), int(spin_us * 1e3), realtime=fifo,
                    window=int(duration_s * 1000) + 10, fair_slice_us=fair_slice_us)
    loop.start()
    end_ns = loop.clock.now_ns() + int(duration_s * 1e9)   # wall time, as the sides' duration
    while loop.wait().wake_ns < end_ns:
        pass
    print(json.dumps(loop.stats()), flush=True)
    return 0


def bench_realtime_floor(duration_s: float, fifo: bool, n_loops: int = 2) -> dict:
    """What this machine allows a Python 1 kHz loop: ``n_loops`` bare RateLoops (the sides'
    pacing and spin, no work, no zenoh) side by side for ``duration_s``. Misses here are
    the host's (hypervisor, kernel), not ours; a C loop measured the same (README)."""
    from common.runtime.loop import RealtimeConfig

    rt = RealtimeConfig()   # the sides' pacing and scheduling settings
    log(f"real-time floor ({'SCHED_FIFO' if fifo else 'normal scheduling'}): {n_loops} bare 1 kHz loops "
        f"for {duration_s:g} s ...")
    cmd = [sys.executable, "-m", "common.tools.bench", "--child", "floor", "1" if fifo else "0", f"{duration_s:g}",
           f"{rt.spin_us:g}", f"{rt.fair_slice_us:g}"]
    procs = [subprocess.Popen(cmd, cwd=str(ROOT), env=_child_env(), stdout=subprocess.PIPE, text=True)
             for _ in range(n_loops)]
    loops = []
    for p in procs:
        stdout, _ = p.communicate(timeout=duration_s + 60)
        loops.append(json.loads(stdout.strip().splitlines()[-1]))
    res = {"duration_s": duration_s, "loops": loops,
           "missed_deadlines": sum(x["missed_deadlines"] for x in loops),
           "missed_fraction": max(missed_fraction(x["missed_deadlines"], x["steps"]) for x in loops),
           "period_error_p99_us": max(x["period_error_p99_us"] for x in loops),
           "period_error_max_us": max(x["period_error_max_us"] for x in loops),
           "realtime_granted": all(x["realtime"] for x in loops)}
    log(f"  missed {res['missed_deadlines']}, period error p99 {_fmt(res['period_error_p99_us'])} us "
        f"(max {_fmt(res['period_error_max_us'])})")
    return res

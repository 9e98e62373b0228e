"""The bench's report: flat results, the targets table, ``bench.md`` and the summary screen."""
from __future__ import annotations

import math

from common.tools.bench.stats import TARGETS, check_target, ratio


def _fmt(v, nd: int = 1) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return str(v)
    return f"{v:.{nd}f}"


def flat_results(r: dict) -> dict:
    """The headline numbers, by the names the targets use."""
    ps = r.get("per_step_us") or {}
    ls = r.get("lockstep") or {}
    rt = r.get("realtime") or {}
    pp = r.get("packet_path") or {}
    fifo, normal = rt.get("fifo"), rt.get("normal")
    out = {
        "side_step_over_dart_step": ratio((ps.get("side_step") or {}).get("median_us"),
                                          (ps.get("dart_step") or {}).get("median_us")),
        "lockstep_realtime_factor": (ls.get("dsmc") or {}).get("realtime_factor"),
        "lockstep_realtime_factor_pd": (ls.get("pd") or {}).get("realtime_factor"),
        "packet_path_latency_over_bare_zenoh": pp.get("packet_path_latency_over_bare_zenoh"),
    }
    for name, run in (("fifo", fifo), ("normal", normal)):
        run = run or {}
        out[f"realtime_{name}_missed_deadlines"] = run.get("missed_deadlines")
        out[f"realtime_{name}_missed_fraction"] = run.get("missed_fraction")
        out[f"realtime_{name}_period_error_p99_us"] = run.get("period_error_p99_us")
        floor = rt.get(f"floor_{name}") or {}
        out[f"realtime_floor_{name}_missed_deadlines"] = floor.get("missed_deadlines")
        out[f"realtime_floor_{name}_period_error_p99_us"] = floor.get("period_error_p99_us")
        # the floor missing none makes any miss infinitely worse: count it as one
        missed, fl = run.get("missed_deadlines"), floor.get("missed_deadlines")
        out[f"realtime_{name}_missed_over_floor"] = None if missed is None or fl is None else missed / max(fl, 1)
        out[f"realtime_{name}_sim_over_wall_min"] = run.get("sim_over_wall_min")
        out[f"realtime_{name}_cpu_total_cores"] = run.get("cpu_total_cores")
    # the demo's three real-time processes against the same traffic with no work (traffic_floor)
    tf = rt.get("traffic_floor_fifo") or {}
    out["traffic_floor_fifo_cpu_total_cores"] = tf.get("cpu_total_cores")
    three = [((fifo or {}).get("cpu_cores") or {}).get(n) for n in ("master", "slave", "netem")]
    out["realtime_fifo_cpu_over_traffic_floor"] = (ratio(sum(three), tf.get("cpu_total_cores"))
                                                   if None not in three else None)
    src = fifo or normal or {}
    out["relay_release_error_p50_us"] = src.get("relay_release_error_p50_us")
    out["relay_release_error_p99_us"] = src.get("relay_release_error_p99_us")
    out["stress_quick_wall_s"] = (r.get("stress") or {}).get("wall_s")
    out["fuzz_per_s"] = (r.get("fuzz") or {}).get("per_s")
    ex = r.get("executor") or {}
    out["executor_local_runs_per_s"] = ex.get("local_runs_per_s")
    out["executor_cluster_runs_per_s"] = ex.get("cluster_runs_per_s")
    out["executor_cluster_overhead"] = ex.get("cluster_overhead")
    return out


def targets_table(flat: dict) -> list[dict]:
    return [{"key": k, "value": flat.get(k), "op": op, "bound": b, "description": d,
             "met": check_target(flat.get(k), op, b)} for k, op, b, d in TARGETS]


_STEP_NAMES = (("dart_step", "DART step (world step + read q, dq)"), ("observer_step", "observer step (AESO)"),
               ("controller_step", "controller step (DSMC)"), ("packet_encode", "packet encode"),
               ("packet_decode", "packet decode"), ("link", "link (receive + reference)"),
               ("emulator", "emulator (send + poll, constant delay)"), ("side_step", "whole side step (SideCore.step)"))


def render_markdown(r: dict) -> str:
    m = r["machine"]
    flat = r["results"]
    lines = [f"### Benchmark ({r['mode']} run, {r['started']})", "",
             "| machine | |", "|---|---|",
             f"| CPU | {m['cpu']} |", f"| cores | {m['cores']} |", f"| Python | {m['python']} |",
             f"| numpy | {m['numpy']} |", f"| dartpy | {m['dartpy']} |", f"| eclipse-zenoh | {m['zenoh']} |",
             f"| numba | {m.get('numba', 'unknown')} |",
             f"| zenoh threads (ZENOH_RUNTIME) | `{m.get('zenoh_runtime', 'unknown')}` |",
             f"| load average at start | {' / '.join(_fmt(x, 2) for x in m['loadavg_start'])} |"]
    wc = m.get("wake_cost")
    if wc:
        lines.append(f"| CPU per wake-up of a Python thread: timed sleep / woken by a pipe (us) | "
                     f"{_fmt(wc['timed_sleep_us'], 1)} / {_fmt(wc['pipe_wakeup_us'], 1)} |")
    lines.append("")
    ps = r.get("per_step_us")
    if ps:
        lines += ["| per-step cost, back to back | median (us) | p99 (us) |", "|---|---:|---:|"]
        for key, label in _STEP_NAMES:
            s = ps.get(key)
            if s:
                lines.append(f"| {label} | {_fmt(s['median_us'], 2)} | {_fmt(s['p99_us'], 2)} |")
        lines.append(f"| **side step / DART step** | **{_fmt(flat['side_step_over_dart_step'], 2)}** | |")
        lines.append("")
    ls = r.get("lockstep")
    if ls:
        lines += ["| lockstep, paper scenario | sim s / wall s | us per lockstep step (both sides) |",
                  "|---|---:|---:|"]
        for kind, label in (("dsmc", "default controller (DSMC + AESO)"), ("pd", "PD")):
            s = ls.get(kind)
            if s:
                lines.append(f"| {label}, {s['sim_time_s']:g} s | {_fmt(s['realtime_factor'])} | "
                             f"{_fmt(s['us_per_lockstep_step'])} |")
        lines.append("")
        prof = ls.get("profile")
        if prof:
            us = (ls.get("dsmc") or {}).get("us_per_lockstep_step")
            lines += [f"| where a lockstep step goes (cProfile own time, {prof['calls_per_step']:.0f} Python-level "
                      f"calls per step) | share | ~us per step |", "|---|---:|---:|"]
            for k, v in prof["share"].items():
                lines.append(f"| {k} | {100 * v:.0f} % | {_fmt(v * us) if us else '-'} |")
            lines.append("")
    rt = r.get("realtime")
    if rt:
        lines += ["| real time, 1 kHz, master + slave + relay + dashboard | period error p50 / p99 / max (us) | "
                  "missed deadlines | relay release error p50 / p99 (us) | received delay beyond configured, "
                  "p50 / p99 (ms) |", "|---|---|---:|---|---|"]
        for name, label in (("normal", "normal scheduling"), ("fifo", "SCHED_FIFO")):
            s = rt.get(name)
            if not s:
                continue
            for side in ("master", "slave"):
                sd = s.get(side)
                if sd:
                    lines.append(f"| {label}, {s['duration_s']:g} s, {side} | {_fmt(sd['period_error_p50_us'])} / "
                                 f"{_fmt(sd['period_error_p99_us'])} / {_fmt(sd['period_error_max_us'])} | "
                                 f"{sd['missed_deadlines']} of {sd['steps'] + sd['missed_deadlines']} | "
                                 + (f"{_fmt(s['relay_release_error_p50_us'])} / "
                                    f"{_fmt(s['relay_release_error_p99_us'])} |" if side == "master" else " |")
                                 + f" {_fmt(sd.get('receiver_delay_excess_p50_ms'), 2)} / "
                                   f"{_fmt(sd.get('receiver_delay_excess_p99_ms'), 2)} |")
            fl = rt.get(f"floor_{name}")
            if fl:
                for i, x in enumerate(fl["loops"]):
                    lines.append(f"| {label}, {fl['duration_s']:g} s, *floor: bare loop {i + 1} (no work, no "
                                 f"zenoh)* | {_fmt(x['period_error_p50_us'])} / {_fmt(x['period_error_p99_us'])} / "
                                 f"{_fmt(x['period_error_max_us'])} | {x['missed_deadlines']} of "
                                 f"{x['steps'] + x['missed_deadlines']} | | |")
        lines.append("")
        cpu_runs = [(label, rt.get(name)) for name, label in (("normal", "normal scheduling"), ("fifo", "SCHED_FIFO"))
                    if (rt.get(name) or {}).get("cpu_cores")]
        if cpu_runs:
            names = list(cpu_runs[0][1]["cpu_cores"])
            lines += [f"| real time: CPU (cores of {m['cores']}) and simulated / wall time | " + " | ".join(names)
                      + " | total | master sim / wall | slave sim / wall |", "|---" + "|---:" * (len(names) + 3) + "|"]
            for label, s in cpu_runs:
                sw = [(s.get(side) or {}).get("sim_over_wall") for side in ("master", "slave")]
                lines.append(f"| {label}, {s['duration_s']:g} s (CPU over the last {_fmt(s.get('cpu_window_s'), 0)} s) | "
                             + " | ".join(_fmt(s["cpu_cores"].get(n), 2) for n in names)
                             + f" | {_fmt(s['cpu_total_cores'], 2)} | {_fmt(sw[0], 5)} | {_fmt(sw[1], 5)} |")
            tf = rt.get("traffic_floor_fifo")
            if tf:
                by = {"netem": "relay"}   # the floor's name for it
                lines.append(f"| SCHED_FIFO, {tf['duration_s']:g} s, *floor: the same traffic, no work (bare relay "
                             f"and sides, {tf['payload_bytes']} B each way each ms)* | "
                             + " | ".join(_fmt(tf["cpu_cores"].get(by.get(n, n)), 2) for n in names)
                             + f" | {_fmt(tf['cpu_total_cores'], 2)} | | |")
                lines.append("| **master + slave + relay over the floor, SCHED_FIFO** |" + " |" * len(names)
                             + f" **{_fmt(flat.get('realtime_fifo_cpu_over_traffic_floor'), 2)}** | | |")
            lines.append("")
    pp = r.get("packet_path")
    if pp:
        b, p = pp["bare_zenoh_200B"], pp["packet_path"]
        lines += ["| one-way latency, loopback, 1 kHz, two processes | p50 (us) | p99 (us) | max (us) | samples |",
                  "|---|---:|---:|---:|---:|",
                  f"| bare zenoh-python pub/sub, 200 B | {_fmt(b['p50_us'])} | {_fmt(b['p99_us'])} | "
                  f"{_fmt(b['max_us'])} | {b['n']} |",
                  f"| our packet path (encode -> put -> sub -> decode -> link) | {_fmt(p['p50_us'])} | "
                  f"{_fmt(p['p99_us'])} | {_fmt(p['max_us'])} | {p['n']} |",
                  f"| **ratio (p50)** | **{_fmt(pp['packet_path_latency_over_bare_zenoh'], 2)}** | "
                  f"{_fmt(pp['packet_path_latency_p99_over_bare_zenoh'], 2)} | | |", ""]
        if pp.get("bare_sub_cpu_us_per_message") is not None:
            lines += ["| CPU per message at 1 kHz, each end's whole process (us) | publisher (its pacing spin "
                      "excluded) | subscriber |", "|---|---:|---:|",
                      f"| bare zenoh-python | {_fmt(pp.get('bare_pub_cpu_us_per_message'))} | "
                      f"{_fmt(pp.get('bare_sub_cpu_us_per_message'))} |",
                      f"| our packet path | {_fmt(pp.get('path_pub_cpu_us_per_message'))} | "
                      f"{_fmt(pp.get('path_sub_cpu_us_per_message'))} |", ""]
    ex = r.get("executor")
    if ex:
        lines += [f"| sweep throughput, {ex['runs']} lockstep runs of {ex['duration_s']:g} s, best of {ex['rounds']} "
                  f"| runs / s |", "|---|---:|",
                  f"| local pool, {ex['workers']} processes | {_fmt(ex['local_runs_per_s'], 2)} |",
                  f"| Dask cluster on loopback, {ex['workers']} workers x 1 thread | "
                  f"{_fmt(ex['cluster_runs_per_s'], 2)} |",
                  f"| **cluster overhead** (results identical: {ex['identical_results']}) | "
                  f"**{_fmt(100 * ex['cluster_overhead'], 1)} %** |",
                  f"| cluster's cost per run, beyond the pool | {_fmt(ex.get('cluster_cost_per_run_ms'), 0)} ms |", ""]
    extra = []
    if r.get("stress"):
        extra.append(f"| stress quick grid wall time | {_fmt(r['stress']['wall_s'])} s |")
    if r.get("fuzz") and r["fuzz"].get("per_s"):
        extra.append(f"| fuzz throughput (common.tools.fuzz.{r['fuzz']['function']}, n = {r['fuzz']['n']}) | "
                     f"{_fmt(r['fuzz']['per_s'], 0)} /s |")
    if extra:
        lines += ["| other | |", "|---|---:|"] + extra + [""]
    lines += ["| target | value | bound | met |", "|---|---:|---:|:---:|"]
    for t in r["targets"]:
        met = {True: "yes", False: "**no**", None: "not run"}[t["met"]]
        nd = 4 if "fraction" in t["key"] else 2
        lines.append(f"| {t['description']} | {_fmt(t['value'], nd)} | {t['op']} {t['bound']:g} | {met} |")
    if r.get("skipped"):
        lines += ["", "Skipped: " + ", ".join(r["skipped"]) + "."]
    return "\n".join(lines) + "\n"


def summary_screen(r: dict) -> str:
    flat = r["results"]
    rows = [f"bilateral bench ({r['mode']}) on {r['machine']['cpu']}, {r['machine']['cores']} cores, "
            f"load {_fmt(r['machine']['loadavg_start'][0], 2)}"]
    ps = r.get("per_step_us") or {}
    if ps:
        rows.append("  per step (median us): " + ", ".join(
            f"{k} {_fmt(ps[k]['median_us'], 1)}" for k, _ in _STEP_NAMES if k in ps))
    for k, v in flat.items():
        if v is not None:
            rows.append(f"  {k:40s} {_fmt(v, 4 if 'fraction' in k else 2)}")
    for t in r["targets"]:
        met = {True: "met", False: "NOT MET", None: "not run"}[t["met"]]
        rows.append(f"  target {t['key']} {t['op']} {t['bound']:g}: {met}")
    return "\n".join(rows)

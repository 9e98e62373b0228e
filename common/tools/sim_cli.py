"""`bilateral sim`: the closed loop in lockstep on a virtual clock."""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from common.dataclass_io import to_dict
from common.errors import ConfigError
from common.kinds import CONTROLLERS, ENVIRONMENTS
from common.scenario import Scenario, builtin_scenarios, load_scenario
from common.tools.variants import table, variant
from netem.network import NetworkFlags, add_network_arguments


def compare_variants(contact: bool, keys: list[str] | None = None) -> list:
    """The rows of ``--compare`` (``common.tools.variants``): the contact table on a scenario
    whose environment has a surface, else the free-space ablation; ``keys`` picks rows by key."""
    if keys:
        return [variant(k, "--variants") for k in keys]
    return table("contact" if contact else "free")


CONTACT_KEYS = [
    ("status", "status", "{}"),
    ("diverged_at_s", "diverged at (s)", "{:.3f}"),
    ("operator_energy_min_j", "min E_op (J)", "{:.3g}"),
    ("loading_stiffness_npm", "loading stiffness (N/m)", "{:.4g}"),
    ("rate_hardness_npm", "rate-hardness (N/m)", "{:.4g}"),
    ("force_onset_latency_s", "force onset (s)", "{:.3g}"),
    ("overshoot_m", "overshoot (mm)", "mm"),
    ("hold_motion_pp_m", "hold motion p-p (mm)", "mm"),
    ("static_stiffness_npm", "static ratio (N/m)", "{:.4g}"),
    ("force_tracking_error", "force error", "{:.1%}"),
    ("contact_losses", "contact losses", "{}"),
    ("slave_penetration_max_m", "slave penetration (mm)", "mm"),
    ("drift_after_release_m", "drift after release (mm)", "mm"),
    ("energy_left_j_min", "min W left (J)", "{:.3g}"),
    ("energy_right_j_min", "min W right (J)", "{:.3g}"),
]

SUMMARY_KEYS = [
    ("status", "status", "{}"),
    ("diverged_at_s", "diverged at (s)", "{:.3f}"),
    ("sync_error_rms_m", "sync RMS (mm)", "mm"),
    ("sync_error_after_release_max_m", "sync after release max (mm)", "mm"),
    ("delayed_tracking_rms_m", "delayed tracking RMS (mm)", "mm"),
    ("operator_displacement_max_m", "operator displacement (mm)", "mm"),
    ("chattering_index", "chattering (N/step)", "{:.3g}"),
    ("peak_force_n", "peak force (N)", "{:.4g}"),
    ("position_estimation_error_max_m", "position estimation max (mm)", "mm"),
    ("disturbance_estimation_error_rms", "disturbance estimation RMS", "{:.3g}"),
    ("growth_ratio", "growth ratio", "{:.3g}"),
]


def _fmt(value, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if fmt.startswith("{:.") and fmt.endswith("%}") and value == math.inf:
        return "inf"
    if fmt == "mm":
        return f"{value * 1e3:.3g}"
    return fmt.format(value)


# exit status of a single run whose closed loop diverged (2 is a bad configuration)
EXIT_DIVERGED = 3


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = (f"exit status: 0 the run stayed stable, 2 bad configuration, {EXIT_DIVERGED} the run "
                "diverged (--compare exits 0: its table has diverging rows on purpose)")
    p.add_argument("--scenario", default="paper",
                   help=f"built-in ({', '.join(builtin_scenarios())}) or a TOML file (default: paper)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override any config value (repeatable), e.g. --set observer.form=kalman")
    p.add_argument("--duration-s", type=float, help="simulated time (s)")
    p.add_argument("--controller", choices=CONTROLLERS.names(), help="controller kind (common.kinds)")
    p.add_argument("--observer", choices=("printed", "symmetric", "right", "constant", "kalman"),
                   help="form of T_j in (15)-(16); printed and symmetric need --set observer.allow_unstable=true")
    p.add_argument("--noise-std-m", type=float, help="position measurement noise std (m)")
    p.add_argument("--seed", type=int)
    p.add_argument("--out", type=Path, help="write metrics.json, trace.npz and plots here")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--compare", action="store_true",
                   help="run the ablation table at 300 and 500 ms and write DIR/compare.md")
    p.add_argument("--compare-delays-ms", default="300,500")
    p.add_argument("--variants", metavar="KEY,KEY", help="--compare: only these variants, by key "
                   "(the keys of bilateral stress's controllers; default: the whole table)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="--compare: local processes")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="--compare: run on this Dask distributed scheduler instead of local processes")
    add_network_arguments(p)


def _flag_overrides(args) -> list[str]:
    o = []
    if args.duration_s is not None:
        o.append(f"sim.duration_s={args.duration_s}")
    if args.controller:
        o.append(f"controller.kind={args.controller}")
    if args.observer:
        o.append(f"observer.form={args.observer}")
    if args.noise_std_m is not None:
        o.append(f"sim.noise_std_m={args.noise_std_m}")
    if args.seed is not None:
        o.append(f"sim.seed={args.seed}")
    return o


def _resolve(scenario: str, overrides: list[str], flags: NetworkFlags | None = None) -> Scenario:
    # network.m2s may be netem text in the file; --compare's delays then replace it whole
    extra = {}
    rest = []
    for o in overrides:
        key, _, value = o.partition("=")
        if key in ("network.m2s.delay_ms", "network.s2m.delay_ms"):
            extra.setdefault("network", {})[key.split(".")[1]] = {"delay_ms": float(value)}
        else:
            rest.append(o)
    sc = load_scenario(scenario, rest, extra)
    return dataclasses.replace(sc, network=flags.apply(sc.network)) if flags else sc


def print_summary(m: dict, sc: Scenario, file=None) -> None:
    file = file or sys.stdout  # the stream of the call, not of the import
    print(f"scenario {sc.name}: {sc.controller.kind} + AESO[{sc.observer.form}], "
          f"delay {sc.network.m2s.delay_ms:g}/{sc.network.s2m.delay_ms:g} ms, noise "
          f"{sc.sim.noise_std_m * 1e3:g} mm, {sc.sim.duration_s:g} s, seed {sc.sim.seed}", file=file)
    for key, label, fmt in SUMMARY_KEYS + (CONTACT_KEYS[2:] if "static_stiffness_npm" in m else []):
        print(f"  {label:34s} {_fmt(m.get(key), fmt)}", file=file)
    print(f"  {'simulated / wall':34s} {m['sim_time_s']:.1f} s / {m['wall_time_s']:.1f} s "
          f"({m['realtime_factor']:.1f}x real time)", file=file)


def _progress(j: int, n: int) -> None:
    if sys.stderr.isatty():
        print(f"\r  {100 * j / n:5.1f} %", end="", file=sys.stderr, flush=True)


def write_outputs(result, out: Path, plots: bool = True) -> None:
    from common.tools.plots import write_all

    out.mkdir(parents=True, exist_ok=True)
    metrics = dict(result.metrics)
    config = to_dict(result.scenario)
    config.get("zenoh", {}).pop("password", None)
    for secret in ("key", "key_file"):  # never written: a key (or where it is) stays with its owner
        if config.get("realtime", {}).get(secret):
            config["realtime"][secret] = ""
    metrics["config"] = config
    metrics["link"] = result.link_stats
    metrics["emulator"] = result.emulator_stats
    (out / "metrics.json").write_text(json.dumps(json_safe(metrics), indent=2))
    np.savez_compressed(out / "trace.npz", **result.trace)
    if plots:
        write_all(result.trace, out, result.scenario.name)
        env = result.scenario.environment
        surface = ENVIRONMENTS.get(env.kind).surface(env)
        if surface is not None:
            from common.tools.plots import contact_plot

            contact_plot(result.trace, out / "contact.png", surface[:2], surface[2:],
                         f"{result.scenario.name}: {result.scenario.architecture.kind}, "
                         f"passivity {result.scenario.architecture.passivity}")


def json_safe(v):
    """Plain JSON: numpy to Python, non-finite floats to null."""
    if isinstance(v, dict):
        return {str(k): json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [json_safe(x) for x in (v.tolist() if isinstance(v, np.ndarray) else v)]
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def _run_variant(job):
    from common.tools.sim import simulate

    label, scenario, overrides = job
    sc = _resolve(scenario, overrides)
    m = simulate(sc).metrics
    return label, sc.network.m2s.delay_ms, m


def _job_delay(overrides: list[str]) -> float:
    return next(float(o.partition("=")[2]) for o in overrides if o.startswith("network.m2s.delay_ms="))


def compare(args) -> int:
    flags = NetworkFlags.from_args(args)
    if flags:
        raise ConfigError("--compare", f"{flags.describe()}: --compare runs every variant at --compare-delays-ms "
                                                        "(both directions): leave out the network flags")
    base_overrides = _flag_overrides(args) + list(args.overrides)
    delays = [float(d) for d in args.compare_delays_ms.split(",") if d.strip()]
    jobs = []
    env = _resolve(args.scenario, base_overrides).environment
    contact = ENVIRONMENTS.get(env.kind).surface(env) is not None
    keys = [k.strip() for k in (getattr(args, "variants", None) or "").split(",") if k.strip()]
    variants = compare_variants(contact, keys)
    for delay in delays:
        for v in variants:
            ov = [o for o in base_overrides if not o.startswith("network.")]
            ov += [f"network.m2s.delay_ms={delay}", f"network.s2m.delay_ms={delay}", *v.overrides]
            jobs.append((v.label, v.scenario or args.scenario, ov))
    _resolve(jobs[0][1], jobs[0][2])  # fail fast on a bad config
    from common.tools.executor import make_executor

    t0 = time.perf_counter()
    results: list = [None] * len(jobs)
    with make_executor(getattr(args, "scheduler", None), min(max(1, args.jobs), len(jobs))) as ex:
        print(f"running {len(jobs)} lockstep runs on {ex.description} ...", file=sys.stderr)
        for i, o in enumerate(ex.map(_run_variant, jobs), 1):
            label, _, ov = jobs[o.index]
            # a run that raised is a row of the table, not the end of it
            r = o.value if o.ok else (label, _job_delay(ov), {"status": f"error: {o.error}"})
            results[o.index] = r
            print(f"  [{i}/{len(jobs)}] {r[0]} @ {r[1]:g} ms: {r[2]['status']}", file=sys.stderr)
    md = compare_markdown(results, CONTACT_KEYS if contact else None)
    print(md)
    print(f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "compare.md").write_text(md)
        (args.out / "compare.json").write_text(json.dumps(json_safe(
            [{"variant": l, "delay_ms": d, "metrics": m} for l, d, m in results]), indent=2))
    return 0


def compare_markdown(results, keys=None) -> str:
    cols = keys or [k for k in SUMMARY_KEYS if k[0] not in ("peak_force_n",)]
    head = "| variant | delay (ms) | " + " | ".join(c[1] for c in cols) + " |"
    sep = "|" + "---|" * (len(cols) + 2)
    rows = [head, sep]
    for label, delay, m in results:
        rows.append(f"| {label} | {delay:g} | " + " | ".join(_fmt(m.get(k), f) for k, _, f in cols) + " |")
    return "\n".join(rows) + "\n"


def run(args) -> int:
    from common.runtime.auth import refuse_key_overrides

    refuse_key_overrides(args.overrides)  # a key on the command line is readable by every user
    if args.compare:
        return compare(args)
    from common.tools.sim import simulate

    sc = _resolve(args.scenario, _flag_overrides(args) + list(args.overrides), NetworkFlags.from_args(args))
    if sc.observer.form in ("printed", "symmetric") and sc.observer.allow_unstable:
        print(f"warning: observer form '{sc.observer.form}' is unstable (common/ALGORITHM.md); "
              "expect divergence", file=sys.stderr)
    result = simulate(sc, _progress)
    if sys.stderr.isatty():
        print("\r", end="", file=sys.stderr)
    print_summary(result.metrics, sc)
    if args.out:
        write_outputs(result, args.out, plots=not args.no_plots)
        print(f"wrote {args.out}/metrics.json, trace.npz" + ("" if args.no_plots else " and plots"))
    return EXIT_DIVERGED if result.metrics["status"] == "diverged" else 0

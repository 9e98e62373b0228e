"""`bilateral demo`: master, slave, netem and (if installed) the dashboard as subprocesses.

One consistent configuration: the resolved scenario (``--scenario``, ``--set``,
``--m2s``/``--s2m``/``--delay-ms``) is written to ``<out or temp dir>/scenario.toml`` and every child gets
that file, so they cannot disagree. Children run ``sys.executable -m <module>`` on the
default loopback ports (``--base-port``, see ``common.runtime.endpoints``), die with the demo (Linux
PR_SET_PDEATHSIG), and are stopped on Ctrl-C/SIGTERM or after ``--duration-s``:
SIGINT, wait, SIGTERM, wait, SIGKILL. The Zenoh password is passed to the children
through the environment (``BILATERAL_ZENOH_PASSWORD``), never written to the file.
Authenticated by default: unless a key is configured (``realtime.key_file``,
``realtime.key``, ``BILATERAL_KEY``; not the user's default key file, which is for processes
started by hand) or ``--insecure`` is given, the demo makes a fresh random key for the run.
Either key goes to the children in their environment (``BILATERAL_KEY``; readable only by
the same user), never on a command line or on disk: the ``scenario.toml`` it writes (also
under ``--out``) has ``realtime.key`` and ``realtime.key_file`` empty and
``realtime.default_key = false``, so a child reads that key and no other. ``--set
realtime.key=...`` is refused (``common.runtime.auth.refuse_key_overrides``); a relative
``realtime.key_file`` is read here, from the directory the demo was started in.

``--out DIR``: each child writes its part (``master.json/.npz``, ``slave.json/.npz``,
``netem.json``) and the demo writes ``summary.json``: per side the loop stats and link
counters, the relay's stats, and the run's metrics (``common.metrics.compute``) on the
two sides' per-step traces put on one time grid by sample time (``common.runtime.trace.combined_trace``;
the full-rate traces, not the 50 Hz telemetry, so chattering and tracking errors mean what
they mean in the lockstep).
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common.dataclass_io import json_safe
from common.errors import ConfigError, UserError
from common.runtime.endpoints import add_endpoint_defaults_argument, default_endpoints
from common.runtime.shell import StopFlag
from common.runtime.trace import combined_trace, load_side_trace
from netem.network import NetworkFlags, add_network_arguments

# ---------------------------------------------------------------------------- TOML out

_BARE = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # JSON strings are TOML basic strings
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _key(k: str) -> str:
    return k if _BARE.match(k) else json.dumps(k)


def to_toml(data: dict, prefix: str = "") -> str:
    """A TOML document for a plain dict tree (None values are left out: their default)."""
    lines, tables = [], []
    for k, v in data.items():
        if v is None:
            continue
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{_key(k)} = {_toml_value(v)}")
    out = "\n".join(lines)
    for k, v in tables:
        name = f"{prefix}{_key(k)}"
        out += f"\n\n[{name}]\n" + to_toml(v, name + ".")
    return out.strip("\n") + "\n"


def write_scenario(sc, path: Path) -> None:
    from common.dataclass_io import to_dict

    data = to_dict(sc)
    data["zenoh"].pop("password", None)  # through the environment only
    data["realtime"]["key"] = ""  # so is the key (the children's BILATERAL_KEY)
    path.write_text("# resolved by `bilateral demo`; every child process reads this file\n" + to_toml(data))


# ---------------------------------------------------------------------------- summary


def summarize(out_dir: Path, sc) -> dict:
    """summary.json's content from the children's parts in ``out_dir``."""
    from common.metrics import compute, surface_metrics

    summary: dict = {"scenario": sc.name, "h_s": sc.h_s,
                     "m2s": sc.network.m2s.to_netem(), "s2m": sc.network.s2m.to_netem()}
    for side in ("master", "slave"):
        p = out_dir / f"{side}.json"
        summary[side] = json.loads(p.read_text()) if p.exists() else None
    p = out_dir / "netem.json"
    summary["netem"] = json.loads(p.read_text()) if p.exists() else None
    pm, ps = out_dir / "master.npz", out_dir / "slave.npz"
    if pm.exists() and ps.exists():
        trace = combined_trace(load_side_trace(pm), load_side_trace(ps), sc.h_s)
        if len(trace["t_s"]) > 10:
            release = sc.operator.release_s if sc.operator.profile != "none" else 0.0
            delay = sc.network.m2s.delay_ms / 1e3 if sc.realtime.use_netem else 0.0
            summary["metrics"] = compute(trace, sc.h_s, delay, release, sc.sim.divergence_force_n)
            summary["metrics"].update(surface_metrics(trace, sc.h_s, sc.environment, release))  # as the lockstep
            summary["metrics"]["trace_grid"] = "master sample time - master start, h steps"
        else:
            summary["metrics"] = None
    return json_safe(summary)


# ---------------------------------------------------------------------------- CPU

_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of process ``pid`` so far, all its threads (/proc/PID/stat);
    None when it is gone or there is no /proc."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            fields = fh.read().rsplit(b")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / _CLK_TCK   # utime, stime (fields 14 and 15)


class CpuShare:
    """Each process's CPU share (cores) over a window that starts ``warmup_s`` after the
    processes started (imports and kernels are not the run) and ends at the last sample."""

    def __init__(self, pids: dict[str, int], warmup_s: float):
        self.pids = pids
        self.t_start = time.monotonic() + warmup_s
        self.first: tuple[float, dict] | None = None
        self.last: tuple[float, dict] | None = None

    def sample(self) -> None:
        now = time.monotonic()
        if now < self.t_start:
            return
        snap = (now, {n: cpu_seconds(p) for n, p in self.pids.items()})
        if self.first is None:
            self.first = snap
        else:
            self.last = snap

    def result(self) -> dict | None:
        if self.first is None or self.last is None or self.last[0] - self.first[0] < 0.5:
            return None
        window = self.last[0] - self.first[0]
        procs = {n: (self.last[1][n] - self.first[1][n]) / window
                 for n in self.pids if self.first[1][n] is not None and self.last[1][n] is not None}
        return {"window_s": window, "cores": os.cpu_count(), "processes": procs,
                "total": sum(procs.values())}


# ---------------------------------------------------------------------------- children


def _pdeathsig():
    """preexec_fn: the child gets SIGTERM if the demo dies (Linux)."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:
        pass


def stop_children(procs: dict, timeout_s: float = 5.0) -> None:
    """SIGINT all, wait; SIGTERM the rest, wait; SIGKILL what is left."""
    for sig, wait_s in ((signal.SIGINT, timeout_s), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
        alive = [p for p in procs.values() if p.poll() is None]
        if not alive:
            return
        for p in alive:
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                pass
        t_end = time.monotonic() + wait_s
        for p in alive:
            try:
                p.wait(max(0.0, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="paper", metavar="NAME|FILE")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE")
    parser.add_argument("--duration-s", type=float, default=None, help="stop after this long (default: Ctrl-C)")
    parser.add_argument("--out", default=None, metavar="DIR", help="each process's part and summary.json")
    parser.add_argument("--no-dashboard", action="store_true", help="do not start the dashboard")
    parser.add_argument("--dashboard-port", type=int, default=8080, help="the dashboard's HTTP port (8080)")
    parser.add_argument("--realtime-priority", action=argparse.BooleanOptionalAction, default=None,
                        help="SCHED_FIFO and locked memory for the arms and the relay where permitted (root, "
                             "CAP_SYS_NICE or an rtprio limit; not the dashboard), else normal scheduling; "
                             "default on (realtime.realtime_priority)")
    parser.add_argument("--record", default=None, metavar="DIR", help="each process records DIR/<process>.mcap")
    add_endpoint_defaults_argument(parser)
    parser.add_argument("--session", default=None, help="zenoh key prefix bilateral/NAME/ (default: default)")
    parser.add_argument("--insecure", action="store_true",
                        help="no key: state packets untagged (default: a fresh random key per run)")
    add_network_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from common.scenario import load_scenario

    from common.runtime.auth import KEY_ENV, generate_key, pin_key_file, refuse_key_overrides, resolve_key

    refuse_key_overrides(args.overrides)
    flags = NetworkFlags.from_args(args)
    sc = load_scenario(args.scenario, args.overrides)
    sc = dataclasses.replace(sc, network=flags.apply(sc.network))
    if args.realtime_priority is not None:
        sc = dataclasses.replace(sc, realtime=dataclasses.replace(sc.realtime,
                                                                  realtime_priority=args.realtime_priority))
    if args.session is not None:
        sc = dataclasses.replace(sc, zenoh=dataclasses.replace(sc.zenoh, session=args.session))
    if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s > 0):
        raise ConfigError("--duration-s", f"must be > 0, got {args.duration_s}")
    # the key is read here, once (a relative key file from this directory), and handed on
    user_key = resolve_key(pin_key_file(sc.realtime), default_file=False)  # fail here (ConfigError)
    if args.insecure and user_key is not None:
        raise UserError("--insecure with a key configured (realtime.key_file, realtime.key or "
                        f"${KEY_ENV}): leave one out")
    sc = dataclasses.replace(sc, realtime=dataclasses.replace(sc.realtime, key="", key_file="",
                                                              default_key=False))
    if sc.zenoh.mode != "peer":
        raise UserError("bilateral demo runs everything in peer mode on loopback; for a router setup start "
                        "the processes yourself (bilateral router/master/slave/netem)")
    out = Path(args.out) if args.out else None
    tmp = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        cfg_dir = out
    else:
        tmp = tempfile.TemporaryDirectory(prefix="bilateral-demo-")
        cfg_dir = Path(tmp.name)
    scenario_file = cfg_dir / "scenario.toml"
    write_scenario(sc, scenario_file)

    children = {"slave": [sys.executable, "-m", "slave"], "netem": [sys.executable, "-m", "netem"],
                "master": [sys.executable, "-m", "master"]}
    want_dashboard = not args.no_dashboard and importlib.util.find_spec("common.dashboard.app") is not None \
        if importlib.util.find_spec("common.dashboard") is not None else False
    if want_dashboard:
        children["dashboard"] = [sys.executable, "-m", "common.cli", "dashboard"]
    env = dict(os.environ)
    env.pop(KEY_ENV, None)
    if user_key is not None:
        env[KEY_ENV] = "hex:" + user_key.hex()
    elif not args.insecure:
        env[KEY_ENV] = generate_key()  # this run's key, for the children only
    if sc.zenoh.password:
        env["BILATERAL_ZENOH_PASSWORD"] = sc.zenoh.password
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    # the dashboard's control token, chosen here so the URL printed below is the one click that
    # controls; handed to the dashboard alone, in its environment (argv is world-readable)
    import secrets

    dash_token = secrets.token_urlsafe(16)
    procs: dict[str, subprocess.Popen] = {}
    cpu: CpuShare | None = None
    cpu_share = None
    stop = StopFlag().install()
    try:
        for name, cmd in children.items():
            listen, connect = default_endpoints(name, args.base_port)
            cmd = cmd + ["--listen", listen[0], "--session", sc.zenoh.session]
            for ep in connect:
                cmd += ["--connect", ep]
            if name == "dashboard":  # a viewer: takes no scenario
                cmd += ["--port", str(args.dashboard_port)]
                if args.insecure:  # its commands untagged, as the keyless sides take them
                    cmd += ["--insecure"]
            else:
                cmd += ["--scenario", str(scenario_file)]
                if args.insecure:
                    cmd += ["--insecure"]
                if out is not None:
                    cmd += ["--out", str(out)]
                if args.record:
                    Path(args.record).mkdir(parents=True, exist_ok=True)
                    cmd += ["--record", str(Path(args.record) / f"{name}.mcap")]
            child_env = dict(env, BILATERAL_DASHBOARD_TOKEN=dash_token) if name == "dashboard" else env
            procs[name] = subprocess.Popen(cmd, env=child_env, cwd=root, preexec_fn=_pdeathsig)
            print(f"bilateral demo: {name:9s} pid {procs[name].pid:7d}  listens {listen[0]}", flush=True)
        print("bilateral demo: state packets " + (
            "NOT authenticated (--insecure)" if args.insecure else
            "authenticated with the configured key" if user_key is not None else
            "authenticated with a fresh key for this run (in the processes' environment)"), flush=True)
        print(f"bilateral demo: scenario {sc.name} ({scenario_file}); m2s [{sc.network.m2s.to_netem()}], "
              f"s2m [{sc.network.s2m.to_netem()}]; session {sc.zenoh.session!r}", flush=True)
        if want_dashboard:
            port = args.dashboard_port
            print(f"bilateral demo: dashboard at http://127.0.0.1:{port}/?websocket=ws://127.0.0.1:{port}/{dash_token}"
                  " (the token in it lets this browser control; without it a browser only views)", flush=True)
        else:
            print("bilateral demo: no dashboard (" + ("--no-dashboard" if args.no_dashboard else
                  "common.dashboard.app is not installed") + ")", flush=True)
        print("bilateral demo: Ctrl-C stops everything", flush=True)
        t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
        # the CPU each process uses once running: from 5 s on (a third of a shorter run)
        cpu = CpuShare({n: p.pid for n, p in procs.items()},
                       5.0 if args.duration_s is None else min(5.0, args.duration_s / 3))
        next_cpu = time.monotonic()
        while not stop.is_set():
            if time.monotonic() >= next_cpu:
                cpu.sample()
                next_cpu += 1.0
            if t_end is not None and time.monotonic() >= t_end:
                break
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead:
                for n in dead:
                    print(f"bilateral demo: {n} exited with code {procs[n].returncode}; stopping the rest",
                          file=sys.stderr, flush=True)
                break
            stop.event.wait(0.1)
    finally:
        if cpu is not None:
            cpu.sample()
            cpu_share = cpu.result()
            if cpu_share is not None:
                print(f"bilateral demo: CPU over {cpu_share['window_s']:.0f} s: " + ", ".join(
                    f"{n} {c:.2f}" for n, c in cpu_share["processes"].items())
                    + f" cores; {cpu_share['total']:.2f} of {cpu_share['cores']}", flush=True)
        stop_children(procs)
        stop.restore()
        codes = {n: p.returncode for n, p in procs.items()}
        if out is not None:
            summary = summarize(out, sc)
            summary["exit_codes"] = codes
            summary["cpu"] = cpu_share
            (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
            print(f"bilateral demo: wrote {out / 'summary.json'}", flush=True)
            for side in ("master", "slave"):
                s = summary.get(side)
                if s:
                    lp, lk = s["loop"], s["link"]
                    print(f"bilateral demo: {side}: period error p50 {lp['period_error_p50_us']:.1f} us, p99 "
                          f"{lp['period_error_p99_us']:.1f} us, {lp['missed_deadlines']} missed; received "
                          f"{lk['received']}, lost {lk['lost']}, delay p50 {lk['delay_p50_ms']} ms, p99 "
                          f"{lk['delay_p99_ms']} ms; simulated {s.get('sim_time_s', 0):.3f} s in "
                          f"{s.get('wall_time_s', 0):.3f} s, {s.get('late_steps')} steps late (max "
                          f"{s.get('max_late_ms', 0):.1f} ms)"
                          + (f", braked {s['braked_steps']} periods (stalled past the drive timeout)"
                             if s.get("braked_steps") else ""), flush=True)
        if tmp is not None:
            tmp.cleanup()
    bad = {n: c for n, c in codes.items() if c not in (0, -signal.SIGINT, 130)}
    return 1 if bad else 0

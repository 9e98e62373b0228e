"""`bilateral bench`: per-step cost, lockstep speed and real-time behaviour, in one run.

Writes ``DIR/bench.json`` (every number) and ``DIR/bench.md`` (a markdown table for the
README, with the machine it ran on). The machine is shared and noisy, so targets are
checked on ratios measured in the same run where a ratio makes sense
(``side_step_over_dart_step``, ``packet_path_latency_over_bare_zenoh``); absolute
numbers are reported for reference.

Sections (each can be skipped; skipped sections are ``null`` in bench.json):

- ``per_step_us``: median and p99 of back-to-back calls (one ``perf_counter_ns`` pair
  per call) of the DART step alone (world step plus reading q and dq), the observer
  step, the controller step (both with the arguments ``SideCore.step`` passes them,
  captured from a real step), packet encode and decode, the link (receive +
  reference), the emulator (send + poll, constant 300 ms delay, 200-byte payloads)
  and one whole ``SideCore.step``;
- ``lockstep``: simulated seconds per wall second of the paper scenario in lockstep
  (``common.sim.simulate``), default controller and PD;
- ``realtime``: ``bilateral demo`` (master, slave, relay, dashboard) at 1 kHz, with and
  without SCHED_FIFO: period error p50/p99/max, missed deadlines, relay release error;
- ``packet_path``: one-way latency, two processes on loopback at 1 kHz, of our packet
  path (encode -> put -> subscriber -> decode -> ``Link.receive``) against a bare
  zenoh-python pair with 200-byte payloads (no emulator); clocks: ``time.monotonic_ns``;
- ``stress``: wall time of ``bilateral stress --grid quick``;
- ``fuzz``: packets per second through ``common.fuzz`` (if that module exists).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import importlib.util
import inspect
import json
import math
import os
import platform
import random
import socket
import struct
import subprocess
import sys
import tempfile
import time
from array import array
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# --------------------------------------------------------------------------- targets

# (key in the flat results, comparison, bound, description)
TARGETS = (
    ("lockstep_realtime_factor", ">=", 20.0, "lockstep speed, default controller (sim s / wall s)"),
    ("side_step_over_dart_step", "<=", 6.0, "one side step / one DART step (median, same run)"),
    ("realtime_fifo_missed_deadlines", "<=", 0.0, "missed deadlines at 1 kHz with SCHED_FIFO (both sides)"),
    ("realtime_normal_missed_fraction", "<=", 0.001, "missed-deadline fraction at 1 kHz, normal scheduling"),
    ("realtime_fifo_period_error_p99_us", "<=", 100.0, "p99 period error with SCHED_FIFO (worst side, us)"),
    ("realtime_normal_period_error_p99_us", "<=", 100.0, "p99 period error, normal scheduling (worst side, us)"),
    ("relay_release_error_p99_us", "<=", 250.0, "relay release error p99 (us, SCHED_FIFO run)"),
    ("packet_path_latency_over_bare_zenoh", "<=", 1.2, "our packet path p50 / bare zenoh p50"),
)


# --------------------------------------------------------------------------- statistics helpers


def quantile(values, q: float) -> float:
    """Linear-interpolated quantile (numpy's default method) of any sequence; NaN if empty."""
    v = sorted(values)
    n = len(v)
    if n == 0:
        return float("nan")
    if not 0.0 <= q <= 1.0:
        raise ValueError(f"q must be in [0, 1], got {q}")
    pos = q * (n - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, n - 1)
    return float(v[lo] + (v[hi] - v[lo]) * (pos - lo))


def latency_stats(samples_ns, discard: int = 0) -> dict:
    """p50/p99/max/mean in microseconds of a sequence of durations or latencies in ns,
    after dropping the first ``discard`` samples (warm-up)."""
    v = list(samples_ns)[discard:]
    if not v:
        return {"n": 0, "p50_us": None, "p99_us": None, "max_us": None, "mean_us": None}
    return {"n": len(v), "p50_us": quantile(v, 0.5) / 1e3, "p99_us": quantile(v, 0.99) / 1e3,
            "max_us": max(v) / 1e3, "mean_us": sum(v) / len(v) / 1e3}


def step_stats(samples_ns) -> dict:
    """median/p99 (us) of back-to-back call durations in ns."""
    s = latency_stats(samples_ns)
    return {"median_us": s["p50_us"], "p99_us": s["p99_us"], "n": s["n"]}


def ratio(a, b) -> float | None:
    """a / b, or None when either is missing or b is not > 0."""
    if a is None or b is None or not (isinstance(a, (int, float)) and isinstance(b, (int, float))):
        return None
    if not (math.isfinite(a) and math.isfinite(b)) or b <= 0:
        return None
    return a / b


def missed_fraction(missed: int, steps: int) -> float:
    """Missed deadlines over the deadlines that passed (steps taken + missed)."""
    total = steps + missed
    return missed / total if total > 0 else 0.0


def check_target(value, op: str, bound: float) -> bool | None:
    if value is None or not isinstance(value, (int, float)) or not math.isfinite(value):
        return None
    return value >= bound if op == ">=" else value <= bound


# --------------------------------------------------------------------------- machine


def machine_info() -> dict:
    import numpy as np

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import dartpy
        dart_version = getattr(dartpy, "__version__", None)
        if dart_version is None:
            from importlib.metadata import version
            dart_version = version("dartpy")
    except Exception:
        dart_version = "unknown"
    try:
        from importlib.metadata import version
        zenoh_version = version("eclipse-zenoh")
    except Exception:
        zenoh_version = "unknown"
    try:
        import numba
        numba_version = f"{numba.__version__}" + ("" if not numba.config.DISABLE_JIT else " (JIT disabled)")
    except Exception:
        numba_version = "unknown"
    try:
        load = list(os.getloadavg())
    except OSError:
        load = [float("nan")] * 3
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "dartpy": dart_version,
        "zenoh": zenoh_version,
        "numba": numba_version,
        "kernel": platform.release(),
        "loadavg_start": load,
        "root": hasattr(os, "geteuid") and os.geteuid() == 0,
    }


def log(text: str) -> None:
    print(f"bilateral bench: {text}", flush=True)


# --------------------------------------------------------------------------- per-step cost


def _time_calls(fn, n: int, warmup: int = 200) -> array:
    """Durations (ns) of n back-to-back calls of fn() (after warmup calls)."""
    clock = time.perf_counter_ns
    for _ in range(warmup):
        fn()
    out = array("q", bytes(8 * n))
    for i in range(n):
        t0 = clock()
        fn()
        out[i] = clock() - t0
    return out


def bench_per_step(scenario_name: str, n: int) -> dict:
    import numpy as np

    from common.arm import Arm
    from common.config import load_scenario
    from common.link import Link
    from common.node import StateSender
    from common.packet import Codec, Side
    from common.arm import inv3_scalar
    from common.side import S_V, SideCore

    sc = load_scenario(scenario_name)
    out: dict = {}

    # DART alone: world step plus reading q and dq (what any side step must do)
    arm = Arm(sc.arm, sc.h_s, "bench")
    world, skel = arm.world, arm.skel

    def dart_step():
        world.step()
        skel.getPositions()
        skel.getVelocities()

    out["dart_step"] = step_stats(_time_calls(dart_step, n))

    # a side stepped by its real step, the observer/controller arguments captured from it
    core = SideCore(sc, "master", np.random.default_rng(0))
    x0 = core.own_state_estimate()
    f_h = np.asarray(sc.operator.force(0.5), dtype=float)
    for _ in range(500):  # past the observer's start and the gain schedule's first steps
        core.step(x0, x0, f_h, False)
    # the observer and the controller, called from Python with the side's current values
    # (inside a side step the same compiled code runs without the call's boxing)
    rec = core.step(x0, x0, f_h, False)
    y0, y1, y2 = rec.y.tolist()
    v0, v1, v2 = core.state[S_V:S_V + 3].tolist()
    obs = core.observer
    out["observer_step"] = step_stats(_time_calls(lambda: obs.step_scalar(y0, y1, y2, v0, v1, v2), n))
    x_hat, theta_hat = obs.estimate()
    ctl = core.controller
    if core.kind == "dsmc":
        J = core.arm.kinematics()[4]
        M = core.arm.nominal_dynamics_scalar(gravity=False)[0]
        Ji = inv3_scalar(J)
        f = (0.0, 0.0, 0.0)
        out["controller_step"] = step_stats(_time_calls(
            lambda: ctl.step_scalar(x_hat, x_hat, x_hat, Ji, M, f, theta_hat), n))
    else:
        out["controller_step"] = step_stats(_time_calls(lambda: ctl.step_scalar(x_hat, x_hat, theta_hat), n))

    # packet encode / decode
    codec = Codec(None)
    sender = StateSender(Side.MASTER, codec, 12345)
    x_hat = core.own_state_estimate()
    counter = [0]

    def encode():
        counter[0] += 1
        sender.encode(counter[0], counter[0] * 1_000_000, x_hat, False)

    out["packet_encode"] = step_stats(_time_calls(encode, n))
    data = sender.encode(1, 1_000_000, x_hat, False)
    out["packet_decode"] = step_stats(_time_calls(lambda: codec.decode(data), n))

    # link: receive one packet and take the reference, as a side does every step
    total = n + 400
    h_ns = sc.h_ns
    delay_ns = int(sc.network.m2s.delay_ms * 1e6)
    sender2 = StateSender(Side.MASTER, codec, 777)
    packets = [sender2.encode(j, j * h_ns, x_hat, False) for j in range(total)]
    link = Link(sc.link, sc.h_s, Side.MASTER, None)
    k = [0]

    def link_step():
        j = k[0]
        now = j * h_ns + delay_ns
        link.receive(packets[j], now)
        link.reference(now)
        k[0] = j + 1

    out["link"] = step_stats(_time_calls(link_step, n, warmup=400))
    out["link_accepted"] = link.accepted

    # the emulator: one send and one poll per step on a constant-delay link (a relay's work)
    from netem.core import Emulator, Impairment
    emu = Emulator(Impairment(delay_ms=300), seed=1)
    payload = b"x" * 200
    e = [0]

    def emulator_step():
        now = e[0] * h_ns
        emu.send(payload, now)
        emu.poll(now)
        e[0] += 1

    out["emulator"] = step_stats(_time_calls(emulator_step, n))

    # one whole side step (fresh side, so the arm starts where the scenario starts)
    core2 = SideCore(sc, "master", np.random.default_rng(1))
    x0 = core2.own_state_estimate()
    out["side_step"] = step_stats(_time_calls(lambda: core2.step(x0, x0, f_h, False), n))
    return out


# --------------------------------------------------------------------------- lockstep


def bench_lockstep(scenario_name: str, duration_s: float) -> dict:
    from common.config import load_scenario
    from common.sim import simulate

    out = {}
    for kind in ("dsmc", "pd"):
        sc = load_scenario(scenario_name, [f"sim.duration_s={duration_s:g}", f"controller.kind={kind}"])
        t0 = time.perf_counter()
        res = simulate(sc)
        wall_total = time.perf_counter() - t0
        m = res.metrics
        out[kind] = {"realtime_factor": float(m["realtime_factor"]), "sim_time_s": float(m["sim_time_s"]),
                     "loop_wall_s": float(m["wall_time_s"]), "total_wall_s": wall_total,
                     "us_per_lockstep_step": float(m["wall_time_s"]) / max(1, round(m["sim_time_s"] / sc.h_s)) * 1e6}
        log(f"lockstep {kind}: {m['sim_time_s']:.1f} s simulated in {m['wall_time_s']:.2f} s "
            f"-> {m['realtime_factor']:.1f}x real time")
    return out


# where a lockstep step's time goes: cProfile's own time per function, by part
def _is_kernel(f: str, fn: str) -> bool:
    from common.jit import KERNELS

    return (f, fn) in KERNELS


_PROFILE_PARTS = (
    ("DART calls (dartpy)", lambda f, fn: "dartpy" in fn or "dartpy" in f),
    ("compiled step kernels (numba: kinematics, model, controller, observer)", _is_kernel),
    ("arm: DART state and step calls (common/arm.py)", lambda f, fn: f.endswith("common/arm.py")),
    ("observer, controller: Python side (common/observer.py, sliding_mode.py, pd.py)",
     lambda f, fn: f.endswith(("common/observer.py", "common/sliding_mode.py", "common/pd.py"))),
    ("side step glue (common/side.py)", lambda f, fn: f.endswith("common/side.py")),
    ("link (common/link.py)", lambda f, fn: f.endswith("common/link.py")),
    ("packets (common/packet.py)", lambda f, fn: f.endswith("common/packet.py")),
    ("emulator (netem/)", lambda f, fn: "/netem/" in f),
    ("lockstep loop, operator, environment (common/sim.py, config.py, node.py)",
     lambda f, fn: f.endswith(("common/sim.py", "common/config.py", "common/node.py"))),
)


def bench_lockstep_profile(scenario_name: str, steps: int = 3000) -> dict:
    """Shares of a lockstep step's time by part (cProfile own time; the profiler's
    per-call cost inflates many small calls, so read them as proportions)."""
    import cProfile
    import pstats

    from common.config import load_scenario
    from common.sim import Lockstep

    sc = load_scenario(scenario_name, [f"sim.duration_s={(steps + 1000) * 1e-3:g}"])
    ls = Lockstep(sc)
    for _ in range(1000):  # past the start-up transient
        ls.step()
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        ls.step()
    prof.disable()
    st = pstats.Stats(prof).stats  # {(file, line, name): (cc, nc, tottime, cumtime, callers)}
    parts = {name: 0.0 for name, _ in _PROFILE_PARTS}
    parts["other"] = 0.0
    calls = 0
    for (f, _, fn), (_, nc, tt, _, _) in st.items():
        calls += nc
        for name, match in _PROFILE_PARTS:
            if match(f.replace("\\", "/"), fn):
                parts[name] += tt
                break
        else:
            parts["other"] += tt
    total = sum(parts.values()) or 1.0
    out = {"steps": steps, "calls_per_step": calls / steps,
           "share": {k: v / total for k, v in parts.items()}}
    log("  lockstep profile: " + ", ".join(f"{k.split(' (')[0]} {100 * v:.0f}%" for k, v in out["share"].items())
        + f"; {out['calls_per_step']:.0f} calls per step")
    return out


# --------------------------------------------------------------------------- ports


def _port_free(port: int, host: str = "127.0.0.1") -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port_block(n: int, lo: int = 20000, hi: int = 40000, tries: int = 200) -> int:
    """A base port P with P .. P+n-1 free a moment ago (other runs share this machine)."""
    rng = random.Random()
    for _ in range(tries):
        p = rng.randrange(lo, hi - n)
        if all(_port_free(p + i) for i in range(n)):
            return p
    raise RuntimeError("no free block of TCP ports found")


def _child_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


# --------------------------------------------------------------------------- real time


def _side_loop(summary: dict, side: str) -> dict | None:
    s = summary.get(side)
    if not s:
        return None
    lp = s["loop"]
    steps, missed = int(lp.get("steps") or 0), int(lp.get("missed_deadlines") or 0)
    out = {"period_error_p50_us": lp.get("period_error_p50_us"), "period_error_p99_us": lp.get("period_error_p99_us"),
           "period_error_max_us": lp.get("period_error_max_us"), "missed_deadlines": missed, "steps": steps,
           "missed_fraction": missed_fraction(missed, steps), "late_steps": lp.get("late_steps"),
           "realtime": lp.get("realtime")}
    # the one-way delay this side measured on what it received, beyond the configured delay
    link = s.get("link") or {}
    incoming = summary.get("s2m" if side == "master" else "m2s")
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
    dash_port = free_port_block(1, 40000, 50000)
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
    sides = [res[s] for s in ("master", "slave") if res[s]]
    res["missed_deadlines"] = sum(s["missed_deadlines"] for s in sides) if sides else None
    res["missed_fraction"] = max(s["missed_fraction"] for s in sides) if sides else None
    res["period_error_p99_us"] = max(s["period_error_p99_us"] for s in sides) if sides else None
    res["period_error_p50_us"] = max(s["period_error_p50_us"] for s in sides) if sides else None
    res["period_error_max_us"] = max(s["period_error_max_us"] for s in sides) if sides else None
    res["realtime_granted"] = all(bool(s["realtime"]) for s in sides) if sides else False
    log(f"  missed {res['missed_deadlines']} ({100 * (res['missed_fraction'] or 0):.3f}%), period error p99 "
        f"{_fmt(res['period_error_p99_us'])} us (max {_fmt(res['period_error_max_us'])}), relay release p99 "
        f"{_fmt(res['relay_release_error_p99_us'])} us")
    return res


def _child_floor(fifo: bool, duration_s: float, spin_us: float, fair_slice_us: float) -> int:
    """A bare 1 kHz RateLoop, no work, no zenoh: prints its stats as one JSON line."""
    from common.loop import MonotonicClock, RateLoop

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
    from common.config import RealtimeConfig

    rt = RealtimeConfig()   # the sides' pacing and scheduling settings
    log(f"real-time floor ({'SCHED_FIFO' if fifo else 'normal scheduling'}): {n_loops} bare 1 kHz loops "
        f"for {duration_s:g} s ...")
    cmd = [sys.executable, "-m", "common.bench", "--child", "floor", "1" if fifo else "0", f"{duration_s:g}",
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


# --------------------------------------------------------------------------- packet path latency

_PAYLOAD = 200
_END = b"END!"


def _zenoh_session(listen: str | None, connect: str | None):
    from common.transport import ZenohConfig, open_session

    return open_session(ZenohConfig(mode="peer", listen=(listen,) if listen else (),
                                    connect=(connect,) if connect else ()))


def _child_pub(mode: str, connect: str, key: str, duration_s: float) -> int:
    """Publisher: 1 kHz for duration_s. bare: 200 B with the send time in the first 8 bytes;
    path: the side's state packet (sample time = step start, then encode, then put)."""
    from common.loop import MonotonicClock, RateLoop
    from common.node import StateSender
    from common.packet import Codec, Side

    session = _zenoh_session(None, connect)
    pub = session.declare_publisher(key)
    time.sleep(1.0)  # connection up, subscriber declared
    mono = time.monotonic_ns
    loop = RateLoop(1_000_000, MonotonicClock(), 200_000)
    n = int(duration_s * 1000)
    put = pub.put
    if mode == "bare":
        buf = bytearray(_PAYLOAD)
        pack = struct.Struct("<q").pack_into
        for _ in range(n):
            loop.wait()
            pack(buf, 0, mono())
            put(bytes(buf))
    else:
        sender = StateSender(Side.MASTER, Codec(None), 4242)
        x = (0.1, 0.2, 0.3, 0.01, 0.02, 0.03)
        for j in range(n):
            loop.wait()
            put(sender.encode(j, mono(), x, False))
    for _ in range(20):
        put(_END)
        time.sleep(0.01)
    session.close()
    return 0


def _child_sub(mode: str, listen: str, key: str, duration_s: float, out_file: str) -> int:
    import threading

    from common.config import load_scenario
    from common.link import Link
    from common.packet import Side

    session = _zenoh_session(listen, None)
    mono = time.monotonic_ns
    lat = array("q")
    done = threading.Event()
    t_of = struct.Struct("<q").unpack_from
    if mode == "bare":
        def on_sample(sample):
            data = sample.payload.to_bytes()
            t = mono()
            if data == _END:
                done.set()
                return
            lat.append(t - t_of(data, 0)[0])
    else:
        sc = load_scenario("paper")
        link = Link(sc.link, sc.h_s, Side.MASTER, None)

        def on_sample(sample):
            arrival = mono()
            data = sample.payload.to_bytes()
            if data == _END:
                done.set()
                return
            link.receive(data, arrival)
            lat.append(mono() - t_of(data, 24)[0])  # sample time, bytes 24..31
    sub = session.declare_subscriber(key, on_sample)  # noqa: F841
    print("ready", flush=True)
    done.wait(duration_s + 15.0)
    time.sleep(0.05)
    Path(out_file).write_bytes(lat.tobytes())
    if mode != "bare":
        sys.stderr.write(f"accepted {link.accepted} of {link.received}\n")
    session.close()
    return 0


def _latency_pair(mode: str, duration_s: float, tmp: Path, idx: int) -> array:
    port = free_port_block(1, 40000, 50000)
    ep = f"tcp/127.0.0.1:{port}"
    key = f"bench/{os.getpid()}/{idx}"
    out_file = tmp / f"lat_{mode}_{idx}.bin"
    env = _child_env()
    sub = subprocess.Popen([sys.executable, "-m", "common.bench", "--child", "sub", mode, ep, key, f"{duration_s}",
                            str(out_file)], cwd=str(ROOT), env=env, stdout=subprocess.PIPE, text=True)
    try:
        sub.stdout.readline()  # "ready"
        pub = subprocess.run([sys.executable, "-m", "common.bench", "--child", "pub", mode, ep, key, f"{duration_s}"],
                             cwd=str(ROOT), env=env, timeout=duration_s + 60)
        sub.wait(timeout=30)
    finally:
        if sub.poll() is None:
            sub.kill()
            sub.wait()
    if pub.returncode != 0 or not out_file.exists():
        raise RuntimeError(f"latency pair {mode} failed (pub {pub.returncode}, sub {sub.returncode})")
    a = array("q")
    a.frombytes(out_file.read_bytes())
    return a


def bench_packet_path(duration_s: float, rounds: int) -> dict:
    """ABBA rounds (bare, path, path, bare, ...) so slow drift of the machine's load
    hits both alike; warm-up samples (the first 200 of each pair) dropped."""
    order = []
    for r in range(rounds):
        order += ["bare", "path"] if r % 2 == 0 else ["path", "bare"]
    samples: dict[str, list] = {"bare": [], "path": []}
    with tempfile.TemporaryDirectory(prefix="bilateral-bench-") as tmp:
        for i, mode in enumerate(order):
            log(f"packet path: {mode} zenoh pair, {duration_s:g} s at 1 kHz ...")
            a = _latency_pair(mode, duration_s, Path(tmp), i)
            samples[mode].extend(a[200:])
    bare = latency_stats(samples["bare"])
    path = latency_stats(samples["path"])
    res = {"bare_zenoh_200B": bare, "packet_path": path,
           "expected_samples": int(duration_s * 1000 * rounds) - 200 * rounds,
           "packet_path_latency_over_bare_zenoh": ratio(path["p50_us"], bare["p50_us"]),
           "packet_path_latency_p99_over_bare_zenoh": ratio(path["p99_us"], bare["p99_us"])}
    log(f"  bare p50 {_fmt(bare['p50_us'])} us p99 {_fmt(bare['p99_us'])} us; ours p50 {_fmt(path['p50_us'])} us "
        f"p99 {_fmt(path['p99_us'])} us -> ratio {_fmt(res['packet_path_latency_over_bare_zenoh'], 2)}")
    return res


# --------------------------------------------------------------------------- stress, fuzz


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
    if importlib.util.find_spec("common.fuzz") is None:
        return None
    mod = importlib.import_module("common.fuzz")
    fn = next((getattr(mod, name) for name in _FUZZ_NAMES if callable(getattr(mod, name, None))), None)
    if fn is None:
        return {"error": "common.fuzz has none of " + ", ".join(_FUZZ_NAMES)}
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        params = {}
    kwargs = {}
    for name in ("n", "count", "iterations", "n_packets"):
        if name in params:
            kwargs[name] = n
            break
    log(f"fuzz: common.fuzz.{fn.__name__}({n}) ...")
    t0 = time.perf_counter()
    result = fn(**kwargs) if kwargs else fn(n)
    wall = time.perf_counter() - t0
    out = {"function": fn.__name__, "n": n, "wall_s": wall, "per_s": n / wall if wall > 0 else None}
    if isinstance(result, dict):
        out["result"] = {k: v for k, v in result.items() if isinstance(v, (int, float, str, bool)) or v is None}
    log(f"  fuzz: {n} in {wall:.2f} s -> {out['per_s']:.0f}/s")
    return out


# --------------------------------------------------------------------------- report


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
    src = fifo or normal or {}
    out["relay_release_error_p50_us"] = src.get("relay_release_error_p50_us")
    out["relay_release_error_p99_us"] = src.get("relay_release_error_p99_us")
    out["stress_quick_wall_s"] = (r.get("stress") or {}).get("wall_s")
    out["fuzz_per_s"] = (r.get("fuzz") or {}).get("per_s")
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
             f"| load average at start | {' / '.join(_fmt(x, 2) for x in m['loadavg_start'])} |", ""]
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
    extra = []
    if r.get("stress"):
        extra.append(f"| stress quick grid wall time | {_fmt(r['stress']['wall_s'])} s |")
    if r.get("fuzz") and r["fuzz"].get("per_s"):
        extra.append(f"| fuzz throughput (common.fuzz.{r['fuzz']['function']}, n = {r['fuzz']['n']}) | "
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


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true",
                        help="shorter runs: 2 s lockstep, 10 s real time, 3 s latency pairs, no stress grid")
    parser.add_argument("--out", default="out/bench", metavar="DIR", help="write DIR/bench.json and DIR/bench.md")
    parser.add_argument("--scenario", default="paper", metavar="NAME|FILE", help="scenario (default: paper)")
    parser.add_argument("--skip-stress", action="store_true", help="do not time the stress quick grid")
    parser.add_argument("--skip-realtime", action="store_true", help="do not run the 1 kHz demo runs")
    parser.add_argument("--skip-latency", action="store_true", help="do not measure the packet path latency")
    parser.add_argument("--skip-lockstep", action="store_true", help="do not measure the lockstep speed")
    parser.add_argument("--fuzz-n", type=int, default=None,
                        help="fuzz inputs through common.fuzz (default 10^6, --quick 10^5; 0 skips)")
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

    r["fuzz"] = None
    if fuzz_n > 0:
        try:
            r["fuzz"] = bench_fuzz(fuzz_n)
        except Exception as exc:
            log(f"  fuzz failed: {type(exc).__name__}: {exc}")
            r["fuzz"] = {"error": f"{type(exc).__name__}: {exc}"}
    if r["fuzz"] is None:
        r["skipped"].append("fuzz (no common.fuzz)" if fuzz_n > 0 else "fuzz")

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


def _child_main(argv: list[str]) -> int:
    if argv[0] == "floor":
        return _child_floor(argv[1] == "1", float(argv[2]), float(argv[3]), float(argv[4]))
    role, mode, ep, key, dur = argv[:5]
    if role == "pub":
        return _child_pub(mode, ep, key, float(dur))
    return _child_sub(mode, ep, key, float(dur), argv[5])


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        sys.exit(_child_main(sys.argv[2:]))
    p = argparse.ArgumentParser(prog="python -m common.bench")
    add_arguments(p)
    sys.exit(run(p.parse_args()))

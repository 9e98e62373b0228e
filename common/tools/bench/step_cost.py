"""Per-step cost of the parts of a side step, and the lockstep's speed and profile."""
from __future__ import annotations

import time
from array import array

from common.tools.bench.machine import log
from common.tools.bench.stats import step_stats
from common.wire.packet import GENERATED_FILENAME as GENERATED_PACKET_FILE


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

    from common.control.side import S_V, SideCore
    from common.plant.arm import Arm
    from common.scenario import load_scenario
    from common.wire.link import Link
    from common.wire.packet import Codec, Side
    from common.wire.sender import StateSender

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
    f_h = np.array([1.24, 0.45, 0.0])  # about the paper profile's F_h at 0.5 s (N, N, N m)
    for _ in range(500):  # past the observer's start and the gain schedule's first steps
        core.step(x0, x0, f_h, False)
    # the observer and the controller's kernel, called from Python with the side's current values
    # (inside a side step the observer's update runs in side_actuate without the call's boxing)
    rec = core.step(x0, x0, f_h, False)
    y0, y1, y2 = rec.y.tolist()
    v0, v1, v2 = core.state[S_V:S_V + 3].tolist()
    obs = core.observer
    out["observer_step"] = step_stats(_time_calls(lambda: obs.step_scalar(y0, y1, y2, v0, v1, v2), n))
    ctl = core.controller  # its kernel on the context the side's last step left (common.control.law)
    law, params, state, ctx = ctl.kernel, ctl.params, ctl.state, core._ctx
    out["controller_step"] = step_stats(_time_calls(lambda: law(params, state, ctx), n))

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


def bench_lockstep(scenario_name: str, duration_s: float) -> dict:
    from common.scenario import load_scenario
    from common.tools.sim import simulate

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
    ("arm: DART state and step calls (common/plant/arm.py)", lambda f, fn: f.endswith("common/plant/arm.py")),
    ("observer, controller: Python side (common/control/observer.py, sliding_mode.py, pd.py)",
     lambda f, fn: f.endswith(("common/control/observer.py", "common/control/sliding_mode.py",
                               "common/control/pd.py"))),
    ("side step glue (common/control/side.py)", lambda f, fn: f.endswith("common/control/side.py")),
    ("link (common/wire/link.py, sender.py)", lambda f, fn: f.endswith(("common/wire/link.py",
                                                                        "common/wire/sender.py"))),
    # the codec's hot path is generated from packet.FIELDS at import, under its own file name
    ("packets (common/wire/packet.py)", lambda f, fn: f.endswith("common/wire/packet.py")
     or f == GENERATED_PACKET_FILE),
    ("emulator (netem/)", lambda f, fn: "/netem/" in f),
    ("lockstep loop, operator, environment (common/tools/sim.py, master/operator.py, slave/)",
     lambda f, fn: f.endswith(("common/tools/sim.py", "master/operator.py", "slave/wall.py",
                               "slave/free_space.py"))),
)


def bench_lockstep_profile(scenario_name: str, steps: int = 3000) -> dict:
    """Shares of a lockstep step's time by part (cProfile own time; the profiler's
    per-call cost inflates many small calls, so read them as proportions)."""
    import cProfile
    import pstats

    from common.scenario import load_scenario
    from common.tools.sim import Lockstep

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

"""The CPU floor of the demo's traffic: the same processes and messages, no work.

Three bare zenoh-python processes on loopback, wired as the demo is: two 1 kHz sides,
each publishing a keyed state packet's size of payload (``TAGGED_PACKET_SIZE``) every period and taking
what arrived from a subscriber callback, and a relay that holds each payload for the
configured delay and publishes it on to the other side. The sides pace with the sides'
``RateLoop`` and settings; the relay sleeps to each due time (no spin). No physics, no
controller, no codec, no emulator: what is left is pacing, 4,000 messages a second and
Zenoh's threads, which on a VM is most of the demo's CPU. Measured in the same bench
run as the demo, it tells the host's share of the CPU from ours.
"""
from __future__ import annotations

import collections
import json
import os
import subprocess
import sys
import threading
import time

from common.runtime.transport import free_port_block
from common.tools.bench.machine import ROOT, _child_env, log
from common.tools.bench.packet_path import _cpu_s
from common.tools.bench.report import _fmt
from common.wire.packet import TAGGED_PACKET_SIZE

PAYLOAD_B = TAGGED_PACKET_SIZE
_ROLES = ("relay", "master", "slave")


def _child_traffic(role: str, ports: list[int], prefix: str, fifo: bool, delay_ms: float,
                   warmup_s: float, duration_s: float) -> int:
    """One process of the floor; prints {"cpu_s", "window_s", "messages"} as one JSON line:
    its CPU over ``duration_s`` from ``warmup_s`` after its first message (a side: received;
    the relay: released in each direction)."""
    from common.runtime.loop import MonotonicClock, RateLoop, RealtimeConfig, lock_memory, set_realtime_priority
    from common.runtime.transport import ZenohConfig, open_session

    linger_s = warmup_s + 2.0   # the processes' windows start up to a start-up's time apart

    if fifo:   # before zenoh starts its threads, as the shells do
        set_realtime_priority()
        lock_memory()
        sys.setswitchinterval(2e-4)
    eps = {r: f"tcp/127.0.0.1:{p}" for r, p in zip(_ROLES, ports)}
    session = open_session(ZenohConfig(mode="peer", listen=(eps[role],),
                                       connect=tuple(e for r, e in eps.items() if r != role)))
    counted = [0]
    if role == "relay":
        pubs = {d: session.declare_publisher(f"{prefix}/net/{d}") for d in ("master", "slave")}
        queues = {d: collections.deque() for d in pubs}
        cond = threading.Condition()
        delay_ns = int(delay_ms * 1e6)

        def arrive(d):
            def on(sample):
                data = sample.payload.to_bytes()
                with cond:
                    queues[d].append((time.monotonic_ns() + delay_ns, data))
                    cond.notify()
            return on
        subs = [session.declare_subscriber(f"{prefix}/{d}", arrive(d)) for d in pubs]  # noqa: F841
        stop = threading.Event()

        def release():
            while not stop.is_set():
                with cond:
                    dues = [q[0][0] for q in queues.values() if q]
                    now = time.monotonic_ns()
                    if not dues or min(dues) > now:
                        cond.wait(0.05 if not dues else (min(dues) - now) / 1e9)
                        continue
                    out = []
                    for d, q in queues.items():
                        while q and q[0][0] <= now:
                            out.append((d, q.popleft()[1]))
                for d, data in out:
                    pubs[d].put(data)
                    counted[0] += 1
                    released[d] = True
        released = {d: False for d in pubs}
        t = threading.Thread(target=release, daemon=True)
        t.start()
        while not all(released.values()):   # the window starts warmup_s after both streams flow
            time.sleep(0.01)
        time.sleep(warmup_s)
        c0, t0 = _cpu_s(), time.monotonic()
        n0 = counted[0]
        time.sleep(duration_s)
        cpu, window, n = _cpu_s() - c0, time.monotonic() - t0, counted[0] - n0
        print(json.dumps({"role": role, "cpu_s": cpu, "window_s": window, "messages": n}), flush=True)
        time.sleep(linger_s)   # the sides' windows may end later than ours
        stop.set()
    else:
        pub = session.declare_publisher(f"{prefix}/{role}")
        inbox = collections.deque()
        sub = session.declare_subscriber(f"{prefix}/net/{role}",  # noqa: F841
                                         lambda s: inbox.append((time.monotonic_ns(), s.payload.to_bytes())))
        rt = RealtimeConfig()
        loop = RateLoop(1_000_000, MonotonicClock(), int(rt.spin_us * 1e3), realtime=False)
        payload = bytearray(PAYLOAD_B)
        put = pub.put
        t_first = None   # the first reception: the window starts warmup_s after it
        c0 = t0 = t_end = None
        received = 0
        while True:
            loop.wait()
            while inbox:
                inbox.popleft()
                received += 1
            payload[0] = loop.steps & 0xFF
            put(bytes(payload))
            now = time.monotonic()
            if t_first is None:
                if received:
                    t_first = now
            elif c0 is None and now - t_first >= warmup_s:
                c0, t0, r0 = _cpu_s(), now, received
            elif c0 is not None and t_end is None and now - t0 >= duration_s:
                cpu, window, n = _cpu_s() - c0, now - t0, received - r0
                print(json.dumps({"role": role, "cpu_s": cpu, "window_s": window, "messages": n}), flush=True)
                t_end = now + linger_s   # the peer's window may end later than ours: keep its stream up
            elif t_end is not None and now >= t_end:
                break
    session.close()
    return 0


def bench_traffic_floor(duration_s: float, fifo: bool = True, delay_ms: float = 300.0,
                        warmup_s: float = 3.0) -> dict:
    """Run the three floor processes for ``duration_s`` after ``warmup_s`` (connections up,
    the relay's queues filled to the delay); returns each one's CPU in cores, their total,
    and the messages each side received (the relay: released) in its window."""
    base = free_port_block(3)
    ports = [base, base + 1, base + 2]
    prefix = f"benchfloor{os.getpid()}"
    log(f"traffic floor ({'SCHED_FIFO' if fifo else 'normal scheduling'}): bare relay + two 1 kHz sides, "
        f"{PAYLOAD_B} B every period each way through a {delay_ms:g} ms relay, {duration_s:g} s ...")
    procs = {}
    for role in _ROLES:   # the relay first: the sides' first packets find it listening
        cmd = [sys.executable, "-m", "common.tools.bench", "--child", "traffic", role, ",".join(map(str, ports)),
               prefix, "1" if fifo else "0", f"{delay_ms:g}", f"{warmup_s:g}",
               f"{duration_s:g}"]
        procs[role] = subprocess.Popen(cmd, cwd=str(ROOT), env=_child_env(), stdout=subprocess.PIPE, text=True)
        if role == "relay":
            time.sleep(1.0)
    res: dict = {"duration_s": duration_s, "fifo": fifo, "delay_ms": delay_ms, "payload_bytes": PAYLOAD_B,
                 "cpu_cores": {}, "messages": {}}
    for role, p in procs.items():
        stdout, _ = p.communicate(timeout=2 * warmup_s + duration_s + 60)
        if p.returncode != 0 or not stdout.strip():
            raise RuntimeError(f"traffic floor's {role} exited {p.returncode}")
        x = json.loads(stdout.strip().splitlines()[-1])
        res["cpu_cores"][role] = x["cpu_s"] / x["window_s"]
        res["messages"][role] = x["messages"]
    res["cpu_total_cores"] = sum(res["cpu_cores"].values())
    log(f"  CPU {_fmt(res['cpu_total_cores'], 2)} cores ("
        + ", ".join(f"{n} {_fmt(c, 2)}" for n, c in res["cpu_cores"].items()) + ")")
    return res

"""One-way latency of our packet path against a bare zenoh-python pair, two processes on loopback."""
from __future__ import annotations

import os
import struct
import subprocess
import sys
import tempfile
import time
from array import array
from pathlib import Path

from common.runtime.transport import free_port_block
from common.tools.bench.machine import ROOT, _child_env, log
from common.tools.bench.report import _fmt
from common.tools.bench.stats import latency_stats, ratio

_PAYLOAD = 200


_END = b"END!"


def _cpu_s() -> float:
    """This process's CPU time so far (all threads: Zenoh's included)."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def _zenoh_session(listen: str | None, connect: str | None):
    from common.runtime.transport import ZenohConfig, open_session

    return open_session(ZenohConfig(mode="peer", listen=(listen,) if listen else (),
                                    connect=(connect,) if connect else ()))


def _child_pub(mode: str, connect: str, key: str, duration_s: float) -> int:
    """Publisher: 1 kHz for duration_s. bare: 200 B with the send time in the first 8 bytes;
    path: the side's state packet (sample time = step start, then encode, then put)."""
    from common.runtime.loop import MonotonicClock, RateLoop
    from common.wire.packet import Codec, Side
    from common.wire.sender import StateSender

    session = _zenoh_session(None, connect)
    pub = session.declare_publisher(key)
    time.sleep(1.0)  # connection up, subscriber declared
    mono = time.monotonic_ns
    loop = RateLoop(1_000_000, MonotonicClock(), 200_000)
    n = int(duration_s * 1000)
    put = pub.put
    cpu0 = _cpu_s()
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
    # the loop's CPU (puts, Zenoh's threads, the sleeps) without its pacing spin
    spin_s = (loop.stats().get("spin_share") or 0.0) * n * 1e-3
    print(f"cpu_s {max(0.0, _cpu_s() - cpu0 - spin_s)} {n}", flush=True)
    for _ in range(20):
        put(_END)
        time.sleep(0.01)
    session.close()
    return 0


def _child_sub(mode: str, listen: str, key: str, duration_s: float, out_file: str) -> int:
    import threading

    from common.scenario import load_scenario
    from common.wire.link import Link
    from common.wire.packet import Side

    session = _zenoh_session(listen, None)
    mono = time.monotonic_ns
    lat = array("q")
    done = threading.Event()
    t_of = struct.Struct("<q").unpack_from
    cpu = [None, None]   # at the first sample, at the end marker

    def end() -> None:
        if cpu[1] is None:
            cpu[1] = _cpu_s()
        done.set()

    if mode == "bare":
        def on_sample(sample):
            data = sample.payload.to_bytes()
            t = mono()
            if data == _END:
                end()
                return
            if cpu[0] is None:
                cpu[0] = _cpu_s()
            lat.append(t - t_of(data, 0)[0])
    else:
        sc = load_scenario("paper")
        link = Link(sc.link, sc.h_s, Side.MASTER, None)

        def on_sample(sample):
            arrival = mono()
            data = sample.payload.to_bytes()
            if data == _END:
                end()
                return
            if cpu[0] is None:
                cpu[0] = _cpu_s()
            link.receive(data, arrival)
            lat.append(mono() - t_of(data, 24)[0])  # sample time, bytes 24..31
    sub = session.declare_subscriber(key, on_sample)  # noqa: F841
    print("ready", flush=True)
    done.wait(duration_s + 15.0)
    time.sleep(0.05)
    Path(out_file).write_bytes(lat.tobytes())
    if cpu[0] is not None and cpu[1] is not None:
        print(f"cpu_s {cpu[1] - cpu[0]} {len(lat)}", flush=True)
    if mode != "bare":
        sys.stderr.write(f"accepted {link.accepted} of {link.received}\n")
    session.close()
    return 0


def _cpu_line(text: str | None) -> tuple[float, int] | None:
    """(CPU seconds, messages) from a child's "cpu_s S N" line."""
    for line in (text or "").splitlines():
        if line.startswith("cpu_s "):
            _, sec, n = line.split()
            return float(sec), int(n)
    return None


def _latency_pair(mode: str, duration_s: float, tmp: Path, idx: int, cpu: dict | None = None) -> array:
    """One pair's latencies (ns); with ``cpu``, each end's (CPU seconds, messages) appended
    to ``cpu["pub"]`` and ``cpu["sub"]``."""
    port = free_port_block(1)
    ep = f"tcp/127.0.0.1:{port}"
    key = f"bench/{os.getpid()}/{idx}"
    out_file = tmp / f"lat_{mode}_{idx}.bin"
    env = _child_env()
    sub = subprocess.Popen([sys.executable, "-m", "common.tools.bench", "--child", "sub", mode, ep, key, f"{duration_s}",
                            str(out_file)], cwd=str(ROOT), env=env, stdout=subprocess.PIPE, text=True)
    try:
        sub.stdout.readline()  # "ready"
        pub = subprocess.run([sys.executable, "-m", "common.tools.bench", "--child", "pub", mode, ep, key, f"{duration_s}"],
                             cwd=str(ROOT), env=env, timeout=duration_s + 60, stdout=subprocess.PIPE, text=True)
        sub_out, _ = sub.communicate(timeout=30)
    finally:
        if sub.poll() is None:
            sub.kill()
            sub.wait()
    if pub.returncode != 0 or not out_file.exists():
        raise RuntimeError(f"latency pair {mode} failed (pub {pub.returncode}, sub {sub.returncode})")
    a = array("q")
    a.frombytes(out_file.read_bytes())
    if cpu is not None:
        for end, text in (("pub", pub.stdout), ("sub", sub_out)):
            c = _cpu_line(text)
            if c is not None:
                cpu.setdefault(end, []).append(c)
    return a


def bench_packet_path(duration_s: float, rounds: int) -> dict:
    """ABBA rounds (bare, path, path, bare, ...) so slow drift of the machine's load
    hits both alike; warm-up samples (the first 200 of each pair) dropped."""
    order = []
    for r in range(rounds):
        order += ["bare", "path"] if r % 2 == 0 else ["path", "bare"]
    samples: dict[str, list] = {"bare": [], "path": []}
    cpu: dict[str, dict] = {"bare": {}, "path": {}}
    with tempfile.TemporaryDirectory(prefix="bilateral-bench-") as tmp:
        for i, mode in enumerate(order):
            log(f"packet path: {mode} zenoh pair, {duration_s:g} s at 1 kHz ...")
            a = _latency_pair(mode, duration_s, Path(tmp), i, cpu[mode])
            samples[mode].extend(a[200:])
    bare = latency_stats(samples["bare"])
    path = latency_stats(samples["path"])
    res = {"bare_zenoh_200B": bare, "packet_path": path,
           "expected_samples": int(duration_s * 1000 * rounds) - 200 * rounds,
           "packet_path_latency_over_bare_zenoh": ratio(path["p50_us"], bare["p50_us"]),
           "packet_path_latency_p99_over_bare_zenoh": ratio(path["p99_us"], bare["p99_us"])}
    # what one message paced at 1 kHz costs each end's process (its Zenoh threads' wake-ups
    # included): the demo's four processes carry 4,000 of them a second
    for mode, ends in cpu.items():
        for end, rows in ends.items():
            sec, n = sum(r[0] for r in rows), sum(r[1] for r in rows)
            res[f"{mode}_{end}_cpu_us_per_message"] = sec / n * 1e6 if n else None
    log(f"  bare p50 {_fmt(bare['p50_us'])} us p99 {_fmt(bare['p99_us'])} us; ours p50 {_fmt(path['p50_us'])} us "
        f"p99 {_fmt(path['p99_us'])} us -> ratio {_fmt(res['packet_path_latency_over_bare_zenoh'], 2)}")
    log(f"  CPU per message at 1 kHz, publisher / subscriber process: bare "
        f"{_fmt(res.get('bare_pub_cpu_us_per_message'))} / {_fmt(res.get('bare_sub_cpu_us_per_message'))} us, "
        f"ours {_fmt(res.get('path_pub_cpu_us_per_message'))} / {_fmt(res.get('path_sub_cpu_us_per_message'))} us")
    return res

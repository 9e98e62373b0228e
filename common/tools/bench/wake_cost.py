"""What one wake-up of a sleeping thread costs this machine in CPU.

The demo's CPU is mostly wake-ups: each 1 kHz loop sleeps every period, and every message
wakes Zenoh's threads and a subscriber's callback thread (tens of thousands of context
switches a second in all). On a VM a wake-up is not free: arming a timer, halting an idle
vCPU and waking it take exits to the hypervisor. Two numbers, both from Python as the loops
are: a thread that sleeps to 1 kHz deadlines (the loops' pacing), and a thread woken through
a pipe by another one (a message handed to a waiting thread). Multiply by the context
switches a process makes (``/proc/PID/status``) for the share of its CPU that is the host's.
"""
from __future__ import annotations

import os
import threading
import time


def _paced(n: int, period_ns: int, body) -> None:
    t0 = time.monotonic_ns()
    for i in range(n):
        left = t0 + (i + 1) * period_ns - time.monotonic_ns()
        if left > 0:
            time.sleep(left / 1e9)
        body()


def bench_wake_cost(n: int = 2000, period_ns: int = 1_000_000) -> dict:
    """CPU (us) per timed-sleep wake-up and per pipe wake-up of another thread, ``n`` each at
    ``period_ns`` (min of three rounds: the host's noise only adds)."""
    sleep_us, handoff_us = [], []
    for _ in range(3):
        c0 = time.thread_time()
        _paced(n, period_ns, lambda: None)
        sleep_us.append((time.thread_time() - c0) / n * 1e6)

        r, w = os.pipe()
        cpu = []

        def waiter():
            c = time.thread_time()
            while os.read(r, 1) != b"x":
                pass
            cpu.append(time.thread_time() - c)

        t = threading.Thread(target=waiter, daemon=True)
        t.start()
        _paced(n, period_ns, lambda: os.write(w, b"."))
        os.write(w, b"x")
        t.join(10.0)
        os.close(r)
        os.close(w)
        if cpu:
            handoff_us.append(cpu[0] / (n + 1) * 1e6)
    return {"timed_sleep_us": min(sleep_us), "pipe_wakeup_us": min(handoff_us) if handoff_us else None,
            "wakeups": n}

"""Real-time pacing with an injected clock (LeRobot's CycleTimer idea).

``RateLoop.wait()`` returns once per period on a fixed grid of deadlines t0 + n*P.
With ``MonotonicClock`` it sleeps until ``spin_ns`` before the deadline, then spins:
a plain sleep wakes late, by an amount that varies from wake to wake (see
common/tools/bench/BENCHMARKS.md, "Runtime, transport and loops"), and the spin makes the
p50 period exact. On the real clock the spin adapts (``AdaptiveSpin``):
at most ``spin_ns``, only as long as the recent wake-up lateness needs for a 50 us p99
residue. With ``FakeClock`` time moves only when the loop sleeps
or the test says so, so the same loop runs in lockstep, exactly and as fast as the CPU
allows -- lockstep and real time differ only in the clock.

Deadline rules, per call of ``wait()`` with D the next deadline:
- early (now < D): sleep/spin until D;
- late by less than a period (D <= now < D + P): return at once, keep the grid
  (a ``late_step``; the next period is short, which catches the grid up);
- late by a period or more: the k = (now - D) // P deadlines that passed with no
  step are ``missed_deadlines``; return at once and continue on the grid after now.
  Never run the missed steps back to back (no burst catch-up).
"""
from __future__ import annotations

import errno
import os
import sys
import time
from array import array
from dataclasses import dataclass
from typing import Protocol

from common.errors import ConfigError, positive
from common.quantiles import ring_quantiles


@dataclass
class RealtimeConfig:
    """Pacing and publication of the real-time processes."""
    telemetry_rate_hz: float = 50.0
    # the sides and the relay ask for SCHED_FIFO and lock their memory (mlockall); where that
    # is not permitted (not root, no CAP_SYS_NICE / CAP_IPC_LOCK, no rtprio limit) they run
    # with normal scheduling and say so in their one scheduling line
    realtime_priority: bool = True
    spin_us: float = 200.0
    # without SCHED_FIFO, ask the fair scheduler for this time slice (us; 0 = the kernel's
    # default, which can be longer than the 1 ms period): a waking loop then waits less
    # behind other tasks
    fair_slice_us: float = 100.0
    # telemetry is built on the loop thread only when this much time is left before the
    # loop starts to spin for the next deadline (else a later step sends it)
    telemetry_slack_us: float = 500.0
    # wait this long for the peer's liveliness token before saying it is unreachable
    peer_timeout_s: float = 5.0
    # run for this long and exit (0 = until Ctrl-C)
    duration_s: float = 0.0
    # emulator on: the sides read net/<peer>/state; off: <peer>/state directly
    use_netem: bool = True
    # shared HMAC key for state packets (or env BILATERAL_KEY); empty = no tag
    key: str = ""
    # a file holding the key (`bilateral keygen`, mode 0600); takes precedence over key. A
    # relative path is made absolute by the process the user started (common.runtime.auth)
    key_file: str = ""
    # with no other key, read the user's default key file ($XDG_CONFIG_HOME/bilateral/key or
    # ~/.config/bilateral/key, `bilateral keygen` with no argument); --insecure sets it false
    default_key: bool = True

    def __post_init__(self):
        positive("telemetry_rate_hz", self.telemetry_rate_hz)
        positive("spin_us", self.spin_us, allow_zero=True)
        positive("telemetry_slack_us", self.telemetry_slack_us, allow_zero=True)
        if not (self.fair_slice_us == 0 or 100.0 <= self.fair_slice_us <= 100_000.0):
            raise ConfigError("fair_slice_us", f"must be 0 (kernel default) or in [100, 100000] us, "
                                               f"got {self.fair_slice_us}")
        positive("peer_timeout_s", self.peer_timeout_s)
        positive("duration_s", self.duration_s, allow_zero=True)


class Clock(Protocol):
    def now_ns(self) -> int: ...

    def sleep_ns(self, ns: int) -> None: ...

    def spin_until_ns(self, deadline_ns: int) -> None: ...


class MonotonicClock:
    """The process's monotonic clock (time.monotonic_ns)."""

    __slots__ = ()

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_ns(self, ns: int) -> None:
        if ns > 0:
            time.sleep(ns * 1e-9)

    def spin_until_ns(self, deadline_ns: int) -> None:
        now = time.monotonic_ns
        while now() < deadline_ns:
            pass


class FakeClock:
    """Virtual time: advances only by ``sleep_ns``, ``spin_until_ns`` and ``advance``.

    ``inject_stall(ns)`` makes the next sleep (or spin) wake ``ns`` late, like a
    preempted process; ``advance(ns)`` models the cost of the work between waits.
    """

    __slots__ = ("_now_ns", "_stall_ns", "sleeps", "slept_ns")

    def __init__(self, start_ns: int = 0):
        self._now_ns = int(start_ns)
        self._stall_ns = 0
        self.sleeps = 0  # number of sleep/spin calls (tests check "no sleep happened")
        self.slept_ns = 0

    def now_ns(self) -> int:
        return self._now_ns

    def _wake(self, target_ns: int) -> None:
        target_ns = max(target_ns, self._now_ns) + self._stall_ns
        self._stall_ns = 0
        self.sleeps += 1
        self.slept_ns += target_ns - self._now_ns
        self._now_ns = target_ns

    def sleep_ns(self, ns: int) -> None:
        self._wake(self._now_ns + max(0, int(ns)))

    def spin_until_ns(self, deadline_ns: int) -> None:
        self._wake(int(deadline_ns))

    def advance(self, ns: int) -> None:
        if ns < 0:
            raise ValueError("time does not go backwards")
        self._now_ns += int(ns)

    def inject_stall(self, ns: int) -> None:
        if ns < 0:
            raise ValueError("a stall is >= 0 ns")
        self._stall_ns += int(ns)


class AdaptiveSpin:
    """How long to spin before a deadline, from how late the sleeps before it woke. Pure.

    A sleep that ends ``spin_ns`` before a deadline and wakes ``late`` ns after its target
    lands on the deadline exactly when ``late <= spin_ns``, and spins ``spin_ns - late``.
    ``add(late)`` takes each wake-up's lateness. Once ``window`` are in, and again every
    ``every`` wakes, ``update()`` sets ``spin_ns`` to the larger of

    - the ``quantile`` (p99) of the last ``window`` latenesses minus ``allowance_ns``: the
      lateness the caller accepts at that quantile (a side: half its 100 us p99 target), and
    - their median: a sleep shorter than the median lateness is late more often than not,
      and the median wake-up stays exact,

    within ``[0, max_ns]``. Until then, and always with ``allowance_ns=None``, ``spin_ns``
    is ``max_ns`` (a fixed spin). On a quiet host a side so spins less than ``max_ns`` (the
    latenesses and spins measured: see common/tools/bench/BENCHMARKS.md, "Runtime, transport
    and loops"). On a loaded one the p99 is out of reach (beyond
    ``max_ns`` plus the allowance): spinning ``max_ns`` would not meet it, and would cost
    ``max_ns`` minus the lateness on every wake that was nearly on time (most of them, and a
    core's fifth per loop), so it spins the median (``out_of_reach="median"``, the sides: no
    target rides on their wake-up, their plant keeps the grid's time). The relay, whose release
    error is what a user measures a delay with, spins ``max_ns`` there (``"max"``): as close to
    the p99 as the cap lets it. Spinning costs nothing on a wake that is later than the spin:
    a median beyond ``max_ns`` gives ``max_ns``.
    """

    __slots__ = ("max_ns", "allowance_ns", "quantile", "out_of_reach", "spin_ns", "late_p50_ns", "late_p99_ns", "_ring", "_n",
                 "_w", "_every", "_due")

    def __init__(self, max_ns: int, allowance_ns: int | None, *, window: int = 1000, every: int = 250,
                 quantile: float = 0.99, out_of_reach: str = "median"):
        if max_ns < 0:
            raise ValueError(f"max_ns must be >= 0, got {max_ns}")
        if allowance_ns is not None and allowance_ns < 0:
            raise ValueError(f"allowance_ns must be >= 0 or None, got {allowance_ns}")
        if window < 1 or every < 1 or not 0.0 <= quantile <= 1.0:
            raise ValueError("window and every must be >= 1, quantile in [0, 1]")
        if out_of_reach not in ("median", "max"):
            raise ValueError(f"out_of_reach must be 'median' or 'max', got {out_of_reach!r}")
        self.out_of_reach = out_of_reach
        self.max_ns = int(max_ns)
        self.allowance_ns = None if allowance_ns is None else int(allowance_ns)
        self.quantile = quantile
        self.spin_ns = self.max_ns
        self.late_p50_ns = self.late_p99_ns = None   # of the last window, at the last update
        self._ring = array("q", bytes(8 * window))
        self._n = 0
        self._w = window
        self._every = every
        self._due = False

    def add(self, late_ns: int) -> None:
        """One wake-up's lateness (ns after the sleep's target; < 0 counts as 0)."""
        self._ring[self._n % self._w] = late_ns if late_ns > 0 else 0
        self._n += 1
        if self._n >= self._w and (self._n - self._w) % self._every == 0:
            self._due = True

    def update(self) -> int:
        """Recompute ``spin_ns`` (and the lateness quantiles) if due (a partition of the whole
        window: call it where there is slack, before a sleep, not after a wake)."""
        if self._due:
            self._due = False
            p50, p99, q = ring_quantiles(self._ring, self._w, (0.5, 0.99, self.quantile))
            self.late_p50_ns, self.late_p99_ns = int(p50), int(p99)
            if self.allowance_ns is not None:
                need = int(q) - self.allowance_ns
                # out of reach (need > max_ns): the full spin would not meet the allowance at the
                # quantile, and it costs max_ns - late on every wake that was on time; the median
                if need > self.max_ns and self.out_of_reach == "median":
                    need = 0
                self.spin_ns = min(self.max_ns, max(self.late_p50_ns, need))
        return self.spin_ns

    def samples(self) -> int:
        return self._n


class StepTiming:
    """Timing of the step ``wait()`` just released. One instance per loop, overwritten by
    every ``wait()`` (no allocation per step): copy the fields you want to keep."""

    __slots__ = ("step", "deadline_ns", "wake_ns", "lateness_ns", "period_ns", "missed")

    def __init__(self) -> None:
        self.step = -1  # index of this step, from 0
        self.deadline_ns = 0  # the grid deadline this step belongs to
        self.wake_ns = 0  # clock time when wait() returned
        self.lateness_ns = 0  # wake_ns - deadline_ns (>= 0)
        self.period_ns = 0  # wake_ns - previous wake_ns (0 for step 0)
        self.missed = 0  # deadlines skipped just before this step

    def __repr__(self) -> str:
        return (f"StepTiming(step={self.step}, lateness_us={self.lateness_ns / 1e3:.1f}, "
                f"period_us={self.period_ns / 1e3:.1f}, missed={self.missed})")


class RateLoop:
    """Pace a loop at ``period_ns`` on ``clock``; keep statistics of its timing.

    ``window`` bounds how many recent period errors the percentiles use.
    ``realtime=True`` asks for SCHED_FIFO (see ``set_realtime_priority``); the outcome
    is in ``realtime_ok`` / ``realtime_message`` and never raises.
    """

    def __init__(
        self,
        period_ns: int,
        clock: Clock | None = None,
        spin_ns: int = 200_000,
        realtime: bool = False,
        *,
        window: int = 10_000,
        realtime_priority: int = 50,
        fair_slice_us: float = 0.0,
        spin_allowance_ns: int | None | str = "auto",
    ):
        if int(period_ns) <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        if spin_ns < 0:
            raise ValueError(f"spin_ns must be >= 0, got {spin_ns}")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.period_ns = int(period_ns)
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.spin_ns = int(spin_ns)
        if spin_allowance_ns == "auto":   # adaptive on the real clock only (lockstep: no lateness)
            spin_allowance_ns = SPIN_ALLOWANCE_NS if isinstance(self.clock, MonotonicClock) else None
        self.spin = AdaptiveSpin(self.spin_ns, spin_allowance_ns)
        self.spin_total_ns = 0   # time spent spinning (sleep's end to the deadline)
        self.timing = StepTiming()
        self._errors_ns = array("q", bytes(8 * window))  # ring buffer of period errors
        self._window = window
        self.realtime_ok, self.realtime_message = (
            set_realtime_priority(realtime_priority) if realtime else (False, "not requested")
        )
        # without SCHED_FIFO: a short fair-scheduler slice, so a waking loop waits less
        # for a task in the middle of its slice (``set_fair_slice``)
        self.slice_ok, self.slice_message = False, "not requested"
        if fair_slice_us > 0 and not self.realtime_ok:
            self.slice_ok, self.slice_message = set_fair_slice(fair_slice_us)
        self.reset()

    def reset(self) -> None:
        """Forget the grid and the statistics; the next ``wait()`` starts a new grid."""
        self._next_deadline_ns: int | None = None
        self._last_wake_ns = 0
        self._t0_ns = 0
        self.spin_total_ns = 0
        self._n_errors = 0
        self._max_error_ns = 0
        self.steps = 0
        self.missed_deadlines = 0
        self.late_steps = 0
        self.timing.step = -1

    def start(self, t0_ns: int | None = None) -> None:
        """Start the grid at ``t0_ns`` (default: now); the first ``wait()`` returns then."""
        self._next_deadline_ns = self.clock.now_ns() if t0_ns is None else int(t0_ns)

    def wait(self) -> StepTiming:
        """Block until the next deadline (see the module docstring); return its timing."""
        clock = self.clock
        period = self.period_ns
        if self._next_deadline_ns is None:
            self.start()
        deadline = self._next_deadline_ns
        now = clock.now_ns()
        if now < deadline:
            spin = self.spin
            coarse_ns = deadline - spin.update() - now
            if coarse_ns > 0:
                clock.sleep_ns(coarse_ns)
                woke = clock.now_ns()
                spin.add(woke - (now + coarse_ns))
                if woke < deadline:
                    self.spin_total_ns += deadline - woke
            else:
                self.spin_total_ns += deadline - now
            clock.spin_until_ns(deadline)
            now = clock.now_ns()
        elif 0 < now - deadline < period:
            self.late_steps += 1
        # Late by a period or more (an overrun, or a stall inside the sleep): skip ahead.
        missed = 0
        if now - deadline >= period:
            missed = (now - deadline) // period
            deadline += missed * period
            self.missed_deadlines += missed
        t = self.timing
        if self.steps == 0:
            self._t0_ns = now
        t.step = self.steps
        t.deadline_ns = deadline
        t.wake_ns = now
        t.lateness_ns = now - deadline
        t.missed = missed
        if self.steps > 0:
            t.period_ns = now - self._last_wake_ns
            err = t.period_ns - period
            self._errors_ns[self._n_errors % self._window] = err
            self._n_errors += 1
            if self._n_errors == 1 or err > self._max_error_ns:
                self._max_error_ns = err
        else:
            t.period_ns = 0
        self._last_wake_ns = now
        self._next_deadline_ns = deadline + period
        self.steps += 1
        return t

    def slack_ns(self) -> int:
        """Time left now before ``wait()`` starts to spin for the next deadline (< 0: late)."""
        if self._next_deadline_ns is None:
            return 0
        return self._next_deadline_ns - self.spin.spin_ns - self.clock.now_ns()

    def stats(self) -> dict:
        """Period error (actual - nominal period) p50/p99 over the window, max over the run."""
        n = min(self._n_errors, self._window)
        if n:
            # a partition, not a sort: the sides call this for every telemetry message (50 Hz),
            # and partitioning their 2000-entry window costs a fraction of sorting it (see
            # common/tools/bench/BENCHMARKS.md, "Runtime, transport and loops")
            p50, p99 = (v / 1e3 for v in ring_quantiles(self._errors_ns, n))
            mx = self._max_error_ns / 1e3
        else:
            p50 = p99 = mx = 0.0
        return {
            "period_error_p50_us": p50,
            "period_error_p99_us": p99,
            "period_error_max_us": mx,
            "missed_deadlines": self.missed_deadlines,
            "late_steps": self.late_steps,
            "steps": self.steps,
            "period_us": self.period_ns / 1e3,
            "realtime": self.realtime_ok,
            "fair_slice": self.slice_ok,
            # the spin before each deadline (AdaptiveSpin): now, its share of the wall time, and
            # how late the sleeps before it woke (p50/p99 of the last 1000, us)
            "spin_us": self.spin.spin_ns / 1e3,
            "spin_share": self.spin_total_ns / max(1, self._last_wake_ns - self._t0_ns) if self.steps > 1 else 0.0,
            "sleep_late_p50_us": None if self.spin.late_p50_ns is None else self.spin.late_p50_ns / 1e3,
            "sleep_late_p99_us": None if self.spin.late_p99_ns is None else self.spin.late_p99_ns / 1e3,
        }


# The lateness a side's wake-up may keep at its p99 (AdaptiveSpin): half the 100 us p99
# period-error target. See the README (Benchmarks, "Where the CPU goes").
SPIN_ALLOWANCE_NS = 50_000


def set_realtime_priority(priority: int = 50) -> tuple[bool, str]:
    """Ask for SCHED_FIFO at ``priority`` for this thread; (ok, message), never raises.

    A FIFO thread preempts every normally scheduled one, so a 1 kHz loop does not wait out
    other tasks' time slices (the missed deadlines measured with and without it: see
    common/tools/bench/BENCHMARKS.md, "Runtime, transport and loops").
    Linux's RT throttling (95% by default) keeps a spinning FIFO loop from freezing it.
    """
    if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_FIFO"):
        return False, "SCHED_FIFO is not available on this platform; normal scheduling"
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not lo <= priority <= hi:
        return False, f"SCHED_FIFO priority must be in [{lo}, {hi}], got {priority}; normal scheduling"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return False, ("SCHED_FIFO not permitted (EPERM): run as root, or grant CAP_SYS_NICE or an "
                       "rtprio limit (ulimit -r); continuing with normal scheduling")
    except OSError as exc:
        name = errno.errorcode.get(exc.errno or 0, str(exc.errno))
        return False, f"SCHED_FIFO failed ({name}: {exc.strerror}); continuing with normal scheduling"
    return True, f"SCHED_FIFO priority {priority}"


def lock_memory() -> tuple[bool, str]:
    """mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT): no page of this process is paged
    out, and none is committed before it is used (ONFAULT: the threads' stacks stay small).
    Needs CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK. (ok, message); never raises."""
    import ctypes

    if not sys.platform.startswith("linux"):
        return False, "memory not locked (mlockall needs Linux)"
    MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0:
            return True, "memory locked"
        err = ctypes.get_errno()
    except (OSError, AttributeError) as exc:
        return False, f"memory not locked ({exc})"
    hint = ": needs CAP_IPC_LOCK or ulimit -l" if err in (errno.EPERM, errno.ENOMEM) else ""
    return False, f"memory not locked ({errno.errorcode.get(err, err)}{hint})"


def scheduling_line(requested: bool, fifo: tuple[bool, str], fair_slice: tuple[bool, str],
                    memory: tuple[bool, str]) -> str:
    """The one line a real-time process prints about what it got: SCHED_FIFO or normal
    scheduling (with its fair slice, and why not FIFO), and whether its memory is locked."""
    if fifo[0]:
        sched = fifo[1]
    else:
        sched = fair_slice[1] if fair_slice[0] else "normal scheduling"
        why = fifo[1].split(";")[0] if requested else "real-time priority off (--no-realtime-priority)"
        sched += f" ({why})"
    return f"{sched}; {memory[1] if requested else 'memory not locked'}"


# struct sched_attr of sched_setattr(2): size, policy, flags, nice, priority, runtime,
# deadline, period, util_min, util_max
_SCHED_ATTR = "IIQiIQQQII"
_SYS_SCHED_SETATTR = {"x86_64": (314, 315), "aarch64": (274, 275)}  # (setattr, getattr)


def set_fair_slice(slice_us: float) -> tuple[bool, str]:
    """Ask the fair scheduler (EEVDF, Linux >= 6.12) for a ``slice_us`` time slice for
    this thread (sched_setattr with sched_runtime under SCHED_OTHER: no privilege needed;
    the kernel takes 100 us to 100 ms). (ok, message); never raises.

    The kernel's default slice can be longer than a 1 kHz period: a loop that wakes while
    another task has just started its slice may wait that long, which is a missed deadline.
    A 100 us slice shortens that wait (measured: see common/tools/bench/BENCHMARKS.md,
    "Runtime, transport and loops")."""
    import ctypes
    import platform
    import struct

    nrs = _SYS_SCHED_SETATTR.get(platform.machine())
    if not sys.platform.startswith("linux") or nrs is None:
        return False, "a fair-scheduler slice needs Linux on x86_64 or aarch64; kernel default slice"
    slice_ns = int(slice_us * 1e3)
    if not 100_000 <= slice_ns <= 100_000_000:
        return False, f"fair slice must be in [100, 100000] us, got {slice_us:g}; kernel default slice"
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        size = struct.calcsize(_SCHED_ATTR)
        attr = ctypes.create_string_buffer(struct.pack(_SCHED_ATTR, size, os.SCHED_OTHER, 0,
                                                       os.getpriority(os.PRIO_PROCESS, 0), 0, slice_ns,
                                                       0, 0, 0, 0))
        if libc.syscall(nrs[0], 0, attr, 0) != 0:
            err = ctypes.get_errno()
            return False, (f"fair slice not set ({errno.errorcode.get(err, err)}: {os.strerror(err)}); "
                           f"kernel default slice")
        got = ctypes.create_string_buffer(size)
        if libc.syscall(nrs[1], 0, got, size, 0) != 0 or struct.unpack(_SCHED_ATTR, got.raw)[5] != slice_ns:
            return False, "fair slice not taken (a kernel before 6.12 has none); kernel default slice"
    except (OSError, AttributeError) as exc:
        return False, f"fair slice not set ({exc}); kernel default slice"
    return True, f"normal scheduling, {slice_us:g} us fair slice"

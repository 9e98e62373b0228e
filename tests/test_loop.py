"""RateLoop pacing on a fake clock (exact) and, briefly, on the real one (loose)."""
from __future__ import annotations

import math
import os

import pytest

from common.runtime.loop import (
    FakeClock,
    MonotonicClock,
    RateLoop,
    StepTiming,
    set_realtime_priority,
)

P = 1_000_000  # 1 kHz period in ns


def make(period_ns=P, spin_ns=200_000, **kw):
    clock = FakeClock(start_ns=5_000_000_000)
    return clock, RateLoop(period_ns, clock, spin_ns=spin_ns, **kw)


def test_exact_period_on_fake_clock():
    clock, loop = make()
    t0 = clock.now_ns()
    wakes = []
    for _ in range(100):
        t = loop.wait()
        wakes.append(t.wake_ns)
        clock.advance(300_000)  # the step's work
    assert wakes == [t0 + i * P for i in range(100)]
    s = loop.stats()
    assert s["steps"] == 100
    assert s["missed_deadlines"] == 0 and s["late_steps"] == 0
    assert s["period_error_p50_us"] == 0.0
    assert s["period_error_p99_us"] == 0.0
    assert s["period_error_max_us"] == 0.0


def test_sleeps_then_spins_to_the_deadline():
    class Recording(FakeClock):
        def __init__(self):
            super().__init__()
            self.calls = []

        def sleep_ns(self, ns):
            self.calls.append(("sleep", ns))
            super().sleep_ns(ns)

        def spin_until_ns(self, deadline_ns):
            self.calls.append(("spin", deadline_ns))
            super().spin_until_ns(deadline_ns)

    clock = Recording()
    loop = RateLoop(P, clock, spin_ns=200_000)
    loop.wait()  # step 0 at t0 = 0, no sleep
    clock.advance(100_000)
    clock.calls.clear()
    loop.wait()
    # coarse sleep ends spin_ns before the deadline, then spin to the deadline
    assert clock.calls == [("sleep", P - 200_000 - 100_000), ("spin", P)]


def test_step_timing_fields_and_reuse():
    clock, loop = make()
    first = loop.wait()
    assert isinstance(first, StepTiming)
    assert (first.step, first.period_ns, first.lateness_ns, first.missed) == (0, 0, 0, 0)
    clock.advance(1_200_000)  # overrun by 0.2 ms: late, but less than a period
    second = loop.wait()
    assert second is first  # one object, overwritten (no allocation per step)
    assert second.step == 1
    assert second.lateness_ns == 200_000
    assert second.period_ns == 1_200_000


def test_late_step_keeps_grid_without_skipping():
    clock, loop = make()
    t0 = clock.now_ns()
    loop.wait()
    clock.advance(1_500_000)  # late by 0.5 P: run at once, then back on the grid
    t = loop.wait()
    assert t.wake_ns == t0 + 1_500_000 and t.deadline_ns == t0 + P and t.missed == 0
    t = loop.wait()
    assert t.wake_ns == t0 + 2 * P  # caught up: short period of 0.5 ms
    s = loop.stats()
    assert s["late_steps"] == 1 and s["missed_deadlines"] == 0
    assert s["period_error_max_us"] == pytest.approx(500.0)


def test_missed_deadlines_counted_and_skipped_without_burst():
    clock, loop = make()
    t0 = clock.now_ns()
    loop.wait()
    clock.advance(int(4.3 * P))  # a 4.3 ms overrun: deadlines 1, 2, 3 get no step
    t = loop.wait()
    assert t.missed == 3
    assert t.deadline_ns == t0 + 4 * P and t.wake_ns == t0 + int(4.3 * P)
    # No burst: the following steps are a full grid step apart again.
    wakes = [loop.wait().wake_ns for _ in range(3)]
    assert wakes == [t0 + 5 * P, t0 + 6 * P, t0 + 7 * P]
    s = loop.stats()
    assert s["missed_deadlines"] == 3
    assert s["steps"] == 5
    assert s["late_steps"] == 0


def test_stall_inside_sleep_is_detected():
    clock, loop = make(spin_ns=0)
    t0 = clock.now_ns()
    loop.wait()
    clock.inject_stall(2_500_000)  # the OS wakes us 2.5 ms late
    t = loop.wait()
    assert t.wake_ns == t0 + P + 2_500_000
    assert t.missed == 2 and t.deadline_ns == t0 + 3 * P
    assert loop.wait().wake_ns == t0 + 4 * P
    s = loop.stats()
    assert s["missed_deadlines"] == 2
    assert s["period_error_max_us"] == pytest.approx(2500.0)


def test_spin_margin_absorbs_a_late_wakeup():
    clock, loop = make(spin_ns=200_000)
    t0 = clock.now_ns()
    loop.wait()
    clock.inject_stall(150_000)  # coarse sleep wakes 150 us late, still before the deadline
    assert loop.wait().wake_ns == t0 + P
    clock.inject_stall(250_000)  # 50 us past the deadline
    assert loop.wait().wake_ns == t0 + 2 * P + 50_000
    assert loop.stats()["period_error_max_us"] == pytest.approx(50.0)


def test_small_stall_shows_in_period_error_not_misses():
    clock, loop = make(spin_ns=0)
    for i in range(1000):
        if i == 500:
            clock.inject_stall(300_000)
        loop.wait()
        clock.advance(50_000)
    s = loop.stats()
    assert s["missed_deadlines"] == 0
    assert s["period_error_max_us"] == pytest.approx(300.0)
    assert s["period_error_p50_us"] == 0.0
    # one +300 us and one -300 us (the catch-up) among 999 periods: p99 stays 0
    assert s["period_error_p99_us"] == 0.0


def test_percentiles_over_bounded_window():
    clock, loop = make(spin_ns=0, window=100)
    loop.wait()
    for i in range(300):
        # first 200 periods alternate +100/-100 us, then 100 exact ones (all the window keeps)
        if i < 200 and i % 2 == 0:
            clock.inject_stall(100_000)
        loop.wait()
    s = loop.stats()
    assert s["steps"] == 301
    assert s["period_error_p50_us"] == 0.0 and s["period_error_p99_us"] == 0.0
    assert s["period_error_max_us"] == pytest.approx(100.0)  # max is over the whole run


def test_p99_reflects_tail():
    clock, loop = make(spin_ns=0)
    loop.wait()
    for i in range(1000):
        if i % 50 == 0:  # 2% of periods 200 us long
            clock.inject_stall(200_000)
        loop.wait()
    s = loop.stats()
    assert s["period_error_p50_us"] == 0.0
    assert s["period_error_p99_us"] == pytest.approx(200.0)


def test_explicit_start_and_reset():
    clock, loop = make()
    t0 = clock.now_ns() + 3 * P
    loop.start(t0)
    assert loop.wait().wake_ns == t0
    assert loop.wait().wake_ns == t0 + P
    loop.reset()
    assert loop.stats()["steps"] == 0
    clock.advance(123)
    assert loop.wait().wake_ns == t0 + P + 123  # new grid starts now


def test_invalid_arguments():
    with pytest.raises(ValueError):
        RateLoop(0, FakeClock())
    with pytest.raises(ValueError):
        RateLoop(P, FakeClock(), spin_ns=-1)
    with pytest.raises(ValueError):
        FakeClock().advance(-1)


def test_realtime_priority_reports_outcome():
    ok, msg = set_realtime_priority(50)
    assert isinstance(ok, bool) and msg
    if not ok:
        assert "SCHED_FIFO" in msg
    ok_bad, msg_bad = set_realtime_priority(10_000)
    assert not ok_bad and "priority must be in" in msg_bad
    if ok:  # we changed this test process's policy: put it back
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    loop = RateLoop(P, FakeClock(), realtime=False)
    assert loop.realtime_ok is False and loop.realtime_message == "not requested"


def test_real_clock_runs_about_300_steps_at_1khz():
    clock = MonotonicClock()
    loop = RateLoop(P, clock)
    t_start = clock.now_ns()
    lateness = []
    while clock.now_ns() - t_start < 300_000_000:
        lateness.append(loop.wait().lateness_ns)
    s = loop.stats()
    # A loaded machine misses deadlines (129 steps of 300 once, with two cores busy beside
    # it); steps + misses still cover the 0.3 s grid, whatever the load.
    assert s["steps"] <= 302
    assert 295 <= s["steps"] + s["missed_deadlines"] <= 302
    # The spin never wakes before the deadline; half the wakes are within 20 us of it and
    # the median period is exact (measured, also with both cores busy: lateness median
    # 0.15-0.55 us, period error p50 0.0 us). Tails are the bench's (realtime section).
    assert min(lateness) >= 0
    assert sorted(lateness)[len(lateness) // 2] < 20_000
    assert abs(s["period_error_p50_us"]) < 20.0


def test_fair_slice_request_is_reported_and_never_raises():
    import platform
    import sys

    from common.runtime.loop import set_fair_slice

    ok, msg = set_fair_slice(50.0)   # below the kernel's 100 us floor
    assert not ok and "[100, 100000]" in msg
    ok, msg = set_fair_slice(100.0)
    assert isinstance(ok, bool) and msg
    if sys.platform.startswith("linux") and tuple(map(int, platform.release().split(".")[:2])) >= (6, 12):
        assert ok, msg   # sched_setattr with sched_runtime: no privilege needed
    loop = RateLoop(1_000_000, FakeClock(), fair_slice_us=100.0)
    assert loop.slice_ok == ok and loop.stats()["fair_slice"] == ok
    assert RateLoop(1_000_000, FakeClock()).slice_message == "not requested"


# -- the adaptive spin (AdaptiveSpin): spin only as long as the measured lateness needs --------

def test_adaptive_spin_is_the_p99_lateness_minus_the_allowance_at_least_the_median():
    from common.runtime.loop import AdaptiveSpin

    def fed(lates, allowance=50_000, max_ns=200_000):
        sp = AdaptiveSpin(max_ns, allowance, window=100, every=10)
        for v in lates:
            sp.add(v)
        return sp, sp.update()

    sp = AdaptiveSpin(200_000, 50_000, window=100, every=10)
    for _ in range(99):
        sp.add(40_000)
    assert sp.update() == 200_000          # fewer than a window: the full spin
    # p99 150 us -> spin 100 us: a 150 us late wake-up lands 50 us (the allowance) late
    assert fed([40_000] * 98 + [150_000] * 2)[1] == 100_000
    assert fed([30_000] * 100)[1] == 30_000        # quiet host: the median, not 0
    assert fed([400_000] * 100)[1] == 200_000      # every wake late: never beyond max_ns
    # a loaded host: p99 900 us is out of reach of a 200 us spin; most wakes are 40 us late,
    # and a 200 us spin would burn 160 us on each: the median
    assert fed([40_000] * 95 + [900_000] * 5)[1] == 40_000
    assert fed([40_000] * 95 + [250_000] * 5)[1] == 200_000     # p99 250: 200 us reaches it
    relay = AdaptiveSpin(200_000, 150_000, window=100, every=10, out_of_reach="max")
    for v in [40_000] * 95 + [900_000] * 5:
        relay.add(v)
    assert relay.update() == 200_000       # the relay: as close to the p99 as the cap allows
    assert fed([-5] * 100)[1] == 0                 # a wake-up before its target counts as on time
    assert fed([400_000] * 100, allowance=None)[1] == 200_000   # fixed spin
    assert fed([30_000] * 100, allowance=None)[1] == 200_000
    sp, spin = fed([30_000] * 100)
    assert (sp.late_p50_ns, sp.late_p99_ns) == (30_000, 30_000)
    for _ in range(9):   # recomputed every 10 wakes, not before
        sp.add(240_000)
    assert sp.update() == 30_000
    sp.add(240_000)
    assert sp.update() == 190_000 and sp.late_p99_ns == 240_000
    with pytest.raises(ValueError):
        AdaptiveSpin(100, -1)


def test_adaptive_spin_cuts_the_spin_on_a_quiet_clock_and_keeps_the_grid():
    """Every coarse sleep wakes 30 us late. A fixed 200 us spin then spins 170 us a period;
    the adaptive one (after its 1000-wake window) 0, and both wake exactly on the grid."""
    def run(allowance):
        clock, loop = make(spin_ns=200_000, spin_allowance_ns=allowance)
        t0 = clock.now_ns()
        wakes = []
        for i in range(2000):
            clock.inject_stall(30_000)
            wakes.append(loop.wait().wake_ns)
            clock.advance(100_000)
        assert wakes == [t0 + i * P for i in range(2000)]
        return loop

    fixed, adaptive = run(None), run(50_000)
    assert fixed.spin.spin_ns == 200_000 and adaptive.spin.spin_ns == 30_000
    s_fixed, s_adaptive = fixed.stats(), adaptive.stats()
    assert s_fixed["spin_share"] == pytest.approx(0.170, abs=1e-3)
    assert s_adaptive["spin_share"] < 0.09            # 170 us for the first 1000, 0 after
    assert s_adaptive["spin_us"] == 30.0 and s_adaptive["sleep_late_p99_us"] == 30.0
    assert s_fixed["period_error_p99_us"] == s_adaptive["period_error_p99_us"] == 0.0


def test_adaptive_spin_only_on_the_real_clock_by_default():
    from common.runtime.loop import SPIN_ALLOWANCE_NS

    assert RateLoop(P, FakeClock()).spin.allowance_ns is None   # lockstep: nothing to adapt to
    assert RateLoop(P, MonotonicClock()).spin.allowance_ns == SPIN_ALLOWANCE_NS
    assert RateLoop(P, MonotonicClock(), spin_allowance_ns=None).spin.allowance_ns is None


def test_ring_quantiles_match_numpy():
    from array import array

    import numpy as np

    from common.quantiles import ring_quantiles

    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 2000):
        a = array("q", rng.integers(-10**6, 10**6, size=n + 5).tolist())
        want = np.percentile(np.array(a[:n]), [50, 99])
        assert ring_quantiles(a, n) == pytest.approx(want.tolist(), abs=1e-6)
        qs = (0.0, 0.1, 0.5, 0.9, 0.99, 1.0)  # the relay's and the link's, and the ends
        assert ring_quantiles(a, None, qs) == pytest.approx(np.quantile(np.array(a), qs).tolist(), abs=1e-6)
    assert all(math.isnan(v) for v in ring_quantiles(array("q"), None, (0.5, 0.99, 0.9)))

"""The relay's release thread, one wake-up at a time, on an injected clock (no threads)."""
from __future__ import annotations

from common.scenario import load_scenario
from netem.relay import Relay

DELAY_NS = 5_000_000


class StepClock:
    """Monotonic ns that moves 1 us at every read (a spin loop ends), or when set."""

    def __init__(self):
        self.now = 0

    def __call__(self) -> int:
        self.now += 1_000
        return self.now


def relay_with_clock(**kw):
    sc = load_scenario("paper", ['network.m2s="delay 5ms"', 'network.s2m="delay 5ms"'])
    clock = StepClock()
    out = []
    relay = Relay(sc.network, lambda d, b: out.append((d, b, clock.now)), clock_ns=clock, **kw)
    return relay, clock, out


def test_both_directions_due_within_the_window_go_out_on_one_wake_and_none_early():
    relay, clock, out = relay_with_clock(spin_us=200.0)
    sent = {}
    for t, d, p in ((0, "m2s", b"a"), (60_000, "s2m", b"b"), (120_000, "m2s", b"c"), (400_000, "s2m", b"d")):
        clock.now = t
        relay.arrive(d, p)
        sent[p] = clock.now + DELAY_NS   # its due time (arrival stamped at that clock read)
    clock.now = DELAY_NS - 150_000        # the release thread wakes inside the 200 us window
    assert relay.release_burst() == 3     # a, b, c (due within 120 us): one wake, both directions
    assert [(d, p) for d, p, _ in out] == [("m2s", b"a"), ("s2m", b"b"), ("m2s", b"c")]
    assert all(t >= sent[p] for _, p, t in out)       # none early
    assert all(t - sent[p] < 20_000 for _, p, t in out)
    assert relay.wakes == 1
    # d is due 280 us after c: beyond the window, so the thread sleeps before it
    assert relay.release_burst() == 0 and len(out) == 3
    clock.now = sent[b"d"] - 100_000
    assert relay.release_burst() == 1 and out[-1][:2] == ("s2m", b"d") and out[-1][2] >= sent[b"d"]
    st = relay.stats()
    assert st["m2s"]["published"] == 2 and st["s2m"]["published"] == 2
    assert st["release_error_us"]["n"] == 4 and st["release_error_us"]["max"] < 20.0
    assert st["spin"]["wakes"] == 3


def test_a_narrower_window_releases_the_same_packets_on_more_wakes():
    relay, clock, out = relay_with_clock(spin_us=30.0)
    for t, d, p in ((0, "m2s", b"a"), (60_000, "s2m", b"b")):
        clock.now = t
        relay.arrive(d, p)
    clock.now = DELAY_NS - 20_000
    assert relay.release_burst() == 1 and out[0][1] == b"a"   # b is 60 us later: past a 30 us window
    clock.now = DELAY_NS + 60_000 - 20_000
    assert relay.release_burst() == 1 and out[1][1] == b"b"
    assert all(t >= due for (_, _, t), due in zip(out, (DELAY_NS + 1_000, DELAY_NS + 61_000)))


def test_the_release_spin_follows_the_measured_wake_up_lateness():
    relay, _, _ = relay_with_clock(spin_us=200.0)
    assert relay.spin.allowance_ns == 150_000 and relay.spin.spin_ns == 200_000
    for _ in range(1000):   # what run_release feeds it: each timed wake-up's lateness
        relay.spin.add(60_000)
    assert relay.spin.update() == 60_000      # the median: a quiet host spins 60 us, not 200
    fixed, _, _ = relay_with_clock(spin_us=200.0, spin_allowance_us=None)
    for _ in range(1000):
        fixed.spin.add(60_000)
    assert fixed.spin.update() == 200_000


def test_stats_without_percentiles_repeat_the_last_ones_and_keep_the_counters_current():
    """The relay publishes its stats at 10 Hz and computes the percentiles once a second
    (4-6 ms of a core each time): in between, the counters and the release error's max
    and count move on, the percentiles are those of the last full call."""
    relay, clock, out = relay_with_clock(spin_us=0.0)
    assert relay.stats(percentiles=False)["release_error_us"]["p99"] is None   # none computed yet
    assert relay.stats(percentiles=False)["m2s"]["delay_ms_p50"] is None
    for k in range(3):
        clock.now = k * 100_000
        relay.arrive("m2s", b"x")
    clock.now = DELAY_NS + 200_000
    relay.release_burst()
    full = relay.stats()
    assert full["release_error_us"]["n"] == 3 and full["m2s"]["delivered"] == 3
    assert abs(full["m2s"]["delay_ms_p50"] - DELAY_NS / 1e6) < 0.5
    clock.now = 10 * DELAY_NS
    relay.arrive("m2s", b"y")
    clock.now = 11 * DELAY_NS + 3_000_000   # released 3 ms late: a new max
    relay.release_burst()
    cheap = relay.stats(percentiles=False)
    assert cheap["m2s"]["delivered"] == 4 and cheap["release_error_us"]["n"] == 4
    assert cheap["release_error_us"]["max"] > 2_900 > full["release_error_us"]["max"]
    for q in ("p50", "p90", "p99"):
        assert cheap["release_error_us"][q] == full["release_error_us"][q]
    assert cheap["m2s"]["delay_ms_p99"] == full["m2s"]["delay_ms_p99"]
    again = relay.stats()
    assert again["release_error_us"]["p99"] > full["release_error_us"]["p99"]   # recomputed

"""Receiving link layer: ordering, loss, duplicates, watchdog, restarts, playout."""
from __future__ import annotations

import math
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.dataclass_io import from_dict
from common.errors import ConfigError
from common.wire.link import Link, LinkConfig
from common.wire.packet import FLAG_SAFE_STATE, REASONS, Side, StatePacket, encode

H_S = 0.001
H_NS = 1_000_000
MS = 1_000_000
KEY = b"0123456789abcdef0123456789abcdef"


def x_of(j: int) -> tuple[float, ...]:
    """A distinct, smooth state per sample index, moving within the limiter's sustained
    speeds (link.max_mean_speed_mps, max_mean_rate_radps)."""
    return (0.0004 * j, 1.0, -0.3 * j * 1e-3, 0.4, 0.0, -0.3)


def raw(j: int, seq: int | None = None, t_ns: int | None = None, x=None, side=Side.MASTER,
        session: int = 0, flags: int = 0, key=None) -> bytes:
    return encode(StatePacket(side, j if seq is None else seq, j, j * H_NS if t_ns is None else t_ns,
                              x_of(j) if x is None else x, flags, session), key)


def link(mode="latest", key=None, **kw) -> Link:
    return Link(LinkConfig(mode=mode, **{"playout_auto": False, **kw}), H_S, Side.MASTER, key=key)


def total_dropped(lk: Link) -> int:
    return sum(lk.dropped.values())


def check_counts(lk: Link) -> None:
    assert lk.received == lk.accepted + total_dropped(lk)
    assert lk.dropped["internal_error"] == 0
    assert lk.lost >= 0


DELAY = 20 * MS  # constant network delay in the simple tests


def feed(lk: Link, js, delay_ns: int = DELAY, **kw) -> list[bool]:
    return [lk.receive(raw(j, **kw), j * H_NS + delay_ns) for j in js]


# ------------------------------------------------------------------ latest mode
def test_newest_wins_and_older_dropped_as_reordered():
    lk = link()
    assert feed(lk, [1, 2, 5]) == [True, True, True]
    now = 5 * H_NS + DELAY
    assert lk.receive(raw(3), now) is False  # older than the newest
    ref = lk.reference(now)
    assert ref.sample_index == 5 and np.array_equal(ref.x_d, x_of(5))
    assert ref.age_ns == DELAY and ref.valid and not ref.stale
    assert lk.dropped["stale"] == 1 and lk.reordered == 1
    assert lk.lost == 1  # 3 and 4 were gaps, 3 came late: 4 is still missing
    check_counts(lk)


def test_duplicates_counted_and_dropped():
    lk = link()
    data = raw(10)
    assert lk.receive(data, 10 * H_NS + DELAY)
    assert not lk.receive(data, 10 * H_NS + DELAY + 1)
    assert not lk.receive(data, 10 * H_NS + DELAY + 2)
    assert lk.duplicates == 2 == lk.dropped["duplicate"] and lk.accepted == 1
    assert lk.reordered == 0 and lk.lost == 0
    check_counts(lk)


def test_loss_counted_and_last_value_held():
    lk = link()
    feed(lk, [0, 1, 2])
    for k in range(3, 8):  # 3..7 lost: the reference holds sample 2
        ref = lk.reference(k * H_NS + DELAY)
        assert ref.sample_index == 2 and np.array_equal(ref.x_d, x_of(2))
        assert ref.age_ns == (k - 2) * H_NS + DELAY
    feed(lk, [8])
    assert lk.lost == 5
    feed(lk, [4])  # a late one reduces the net loss, is counted as reordered, is dropped
    assert lk.lost == 4 and lk.reordered == 1 and lk.reference(9 * H_NS + DELAY).sample_index == 8
    check_counts(lk)


def test_extrapolated_next_in_latest_mode():
    lk = link()
    feed(lk, [3])
    ref = lk.reference(3 * H_NS + DELAY)
    x = np.array(x_of(3))
    assert ref.next_source == "extrapolated"
    np.testing.assert_allclose(ref.x_d_next, np.r_[x[:3] + H_S * x[3:], x[3:]], rtol=0, atol=1e-15)
    with pytest.raises(ValueError):
        ref.x_d[0] = 1.0  # read-only: callers cannot corrupt a shared array


@pytest.mark.parametrize("start", [2**32 - 3, 2**32 - 1])
def test_sequence_wrap_is_not_loss_or_reorder(start):
    lk = link()
    for i in range(8):
        j = 100 + i
        assert lk.receive(raw(j, seq=(start + i) % 2**32), j * H_NS + DELAY)
    assert lk.lost == 0 and lk.reordered == 0 and lk.accepted == 8
    check_counts(lk)


def test_sequence_wrap_with_loss_and_reorder():
    lk = link(mode="playout")  # playout keeps reordered packets: both counters are visible
    seqs = [2**32 - 2, 2**32 - 1, 1, 0, 3]  # 0 arrives after 1; 2 is lost
    for i, s in enumerate(seqs):
        j = 10 + [0, 1, 3, 2, 5][i]
        assert lk.receive(raw(j, seq=s), j * H_NS + DELAY)
    assert lk.reordered == 1 and lk.lost == 1
    check_counts(lk)


def test_reorder_below_first_across_wrap_is_not_a_duplicate():
    # regression: unwrapped numbers below the first one are negative; no sentinel may match them
    lk = link(mode="playout")
    for j, s in [(12, 0), (10, 2**32 - 2), (11, 2**32 - 1)]:
        assert lk.receive(raw(j, seq=s), j * H_NS + DELAY)
    assert lk.reordered == 2 and lk.lost == 0 and lk.duplicates == 0


def test_reorder_after_restart_is_not_a_duplicate_of_the_old_session():
    lk = link(mode="playout", key=KEY)  # keyed: a restart is taken at once
    feed(lk, range(10), key=KEY)
    t1 = 100 * MS  # restart; 0 and 1 of the new run arrive swapped
    assert lk.receive(raw(1, t_ns=t1 + H_NS, key=KEY), t1 + DELAY)
    assert lk.receive(raw(0, t_ns=t1, key=KEY), t1 + DELAY)
    assert lk.peer_restarts == 1 and lk.duplicates == 0 and lk.reordered == 1


def test_from_the_future_rejected_within_skew_accepted():
    lk = link(max_clock_skew_ms=50.0)
    now = 1_000 * MS
    assert not lk.receive(raw(1, t_ns=now + 51 * MS), now)
    assert lk.dropped["from_future"] == 1
    assert lk.receive(raw(2, t_ns=now + 49 * MS), now)
    check_counts(lk)


def test_far_past_rejected():
    lk = link(max_age_ms=2000.0)
    now = 10_000 * MS
    assert not lk.receive(raw(1, t_ns=now - 2001 * MS), now)
    assert lk.dropped["too_old"] == 1
    assert lk.receive(raw(2, t_ns=now - 1999 * MS), now)
    check_counts(lk)


def test_replay_of_old_packets_rejected():
    lk = link(seq_window=64)
    history = [raw(j) for j in range(200)]
    for j, data in enumerate(history):
        assert lk.receive(data, j * H_NS + DELAY)
    now = 200 * H_NS + DELAY
    before = lk.reference(now)
    for data in history:  # replay everything, recent (duplicate) and old (beyond the window)
        assert not lk.receive(data, now)
    assert lk.dropped["duplicate"] == 64 and lk.dropped["stale"] == 136
    ref = lk.reference(now)
    assert ref.sample_index == before.sample_index == 199 and lk.accepted == 200
    assert lk.lost == 0 and lk.peer_restarts == 0
    # much later, the same bytes are too old whatever the window
    assert not lk.receive(history[-1], now + 3000 * MS)
    assert lk.dropped["too_old"] == 1
    check_counts(lk)


def test_wrong_side_non_finite_out_of_range_and_key():
    lk = link(key=KEY)
    now = DELAY
    assert not lk.receive(raw(0, side=Side.SLAVE, key=KEY), now)
    assert not lk.receive(raw(0), now)  # no tag
    assert not lk.receive(raw(0, x=(math.nan, 0, 0, 0, 0, 0), key=KEY), now)
    assert not lk.receive(raw(0, x=(0, 0, 0, 1e300, 0, 0), key=KEY), now)
    assert not lk.receive(b"garbage", now)
    assert {r: n for r, n in lk.dropped.items() if n} == {
        "wrong_side": 1, "missing_tag": 1, "non_finite": 1, "out_of_range": 1, "short": 1}
    ref = lk.reference(now)
    assert not ref.valid and ref.next_source == "none" and np.all(np.isfinite(ref.x_d))
    assert lk.receive(raw(0, key=KEY), now)
    check_counts(lk)


def test_peer_safe_state_flag_reported():
    lk = link()
    lk.receive(raw(1, flags=FLAG_SAFE_STATE), H_NS + DELAY)
    assert lk.reference(H_NS + DELAY).peer_safe_state
    lk.receive(raw(2), 2 * H_NS + DELAY)
    assert not lk.reference(2 * H_NS + DELAY).peer_safe_state


# ------------------------------------------------------------------ watchdog
def test_watchdog_stale_after_timeout_and_fresh_again():
    lk = link(watchdog_timeout_ms=500.0)
    ref = lk.reference(0)
    assert ref.stale and not ref.valid and lk.safe_state_entries == 0  # nothing yet
    t0 = 1000 * MS
    lk.receive(raw(1, t_ns=t0 - DELAY), t0)
    assert not lk.reference(t0).stale
    assert not lk.reference(t0 + 500 * MS).stale  # exactly the timeout: still fresh
    ref = lk.reference(t0 + 500 * MS + 1)
    assert ref.stale and ref.valid and ref.sample_index == 1 and lk.safe_state_entries == 1
    assert lk.reference(t0 + 700 * MS).stale and lk.safe_state_entries == 1  # one entry per episode
    t1 = t0 + 800 * MS
    assert lk.receive(raw(2, t_ns=t1 - DELAY), t1)
    assert not lk.reference(t1).stale and lk.safe_state_entries == 1
    assert lk.reference(t1 + 501 * MS).stale and lk.safe_state_entries == 2
    assert lk.stats()["safe_state_entries"] == 2


def test_watchdog_episode_counted_without_reference_calls():
    lk = link(watchdog_timeout_ms=100.0)
    lk.receive(raw(1, t_ns=0), DELAY)
    lk.receive(raw(2, t_ns=200 * MS), 200 * MS + DELAY)  # 200 ms silence, nobody asked
    assert lk.safe_state_entries == 1 and not lk.reference(200 * MS + DELAY).stale


def test_rejected_packets_do_not_feed_the_watchdog():
    lk = link(watchdog_timeout_ms=100.0)
    lk.receive(raw(5), 5 * H_NS + DELAY)
    for k in range(1, 300):  # duplicates only
        lk.receive(raw(5), 5 * H_NS + DELAY + k * MS)
    assert lk.reference(5 * H_NS + DELAY + 300 * MS).stale


# ------------------------------------------------------------------ restarts
def test_restarted_peer_is_picked_up_without_nonce():
    lk = link()
    feed(lk, range(1000))
    t_restart = 1500 * MS  # the peer came back, counting from 0 again
    for k in range(5):
        assert lk.receive(raw(k, t_ns=t_restart + k * H_NS), t_restart + k * H_NS + DELAY)
    ref = lk.reference(t_restart + 4 * H_NS + DELAY)
    assert ref.sample_index == 4 and lk.peer_restarts == 1 == ref.peer_restarts
    assert lk.lost == 0 and lk.reordered == 0
    # a leftover of the old run (higher index, older time) is not taken
    assert not lk.receive(raw(999), t_restart + 5 * H_NS + DELAY)
    assert lk.reference(t_restart + 5 * H_NS + DELAY).sample_index == 4
    check_counts(lk)


def test_restart_with_session_nonce_and_replay_of_old_session():
    lk = link(key=KEY)
    old = [raw(j, session=111, key=KEY) for j in range(50)]
    for j, data in enumerate(old):
        lk.receive(data, j * H_NS + DELAY)
    t1 = 60 * MS
    # new session, index and seq jump forward: a restart, not 9950 lost packets
    assert lk.receive(raw(10_000, seq=0, t_ns=t1, session=222, key=KEY), t1 + DELAY)
    assert lk.peer_restarts == 1 and lk.lost == 0
    assert lk.receive(raw(10_001, seq=1, t_ns=t1 + H_NS, session=222, key=KEY), t1 + H_NS + DELAY)
    for data in old:  # replayed old-session packets: older, other nonce
        assert not lk.receive(data, t1 + 2 * H_NS + DELAY)
    assert lk.peer_restarts == 1 and lk.reference(t1 + 2 * H_NS + DELAY).sample_index == 10_001
    check_counts(lk)


def test_new_session_with_older_clock_taken_only_after_watchdog():
    lk = link(watchdog_timeout_ms=100.0)
    t0 = 5000 * MS
    lk.receive(raw(10, t_ns=t0, session=1), t0 + DELAY)
    behind = t0 - 50 * MS  # the new process's clock is behind the newest sample seen
    assert not lk.receive(raw(0, t_ns=behind, session=2), t0 + DELAY + 50 * MS)
    assert lk.dropped["stale"] == 1
    now = t0 + DELAY + 150 * MS  # watchdog expired: take the new session
    assert lk.receive(raw(1, t_ns=t0 - 10 * MS, session=2), now)  # still older than t0
    assert lk.peer_restarts == 1 and lk.reference(now).sample_index == 1
    assert lk.receive(raw(2, t_ns=t0 - 9 * MS, session=2), now + H_NS)  # and its successors
    assert lk.peer_restarts == 1 and lk.reference(now + H_NS).sample_index == 2


@pytest.mark.parametrize("keyed", [False, True])
def test_new_session_without_key_only_after_the_old_one_is_silent(keyed):
    """Without a key anyone can send a new nonce: it is taken only once the current session
    has been silent for the watchdog period. With a key (every packet tagged) at once."""
    key = KEY if keyed else None
    lk = link(watchdog_timeout_ms=100.0, key=key)
    for j in range(50):
        assert lk.receive(raw(j, session=1, key=key), j * H_NS + DELAY)
    t = 50 * H_NS
    intruder = [raw(1000 + k, seq=k, t_ns=t + k * H_NS, session=2, key=key) for k in range(5)]
    taken = [lk.receive(d, t + k * H_NS + DELAY) for k, d in enumerate(intruder)]
    if keyed:
        assert taken == [True] * 5 and lk.peer_restarts == 1
        return
    assert taken == [False] * 5 and lk.dropped["session_busy"] == 5 and lk.peer_restarts == 0
    # the old session still talks: still refused
    assert lk.receive(raw(50, session=1), 50 * H_NS + DELAY)
    assert not lk.receive(raw(1005, seq=5, t_ns=t + 10 * H_NS, session=2), t + 10 * H_NS + DELAY)
    assert lk.dropped["session_busy"] == 6
    # silent for longer than the watchdog: the new session is taken
    now = 50 * H_NS + DELAY + 101 * MS
    assert lk.receive(raw(2000, seq=0, t_ns=now - DELAY, session=2), now)
    assert lk.peer_restarts == 1
    check_counts(lk)


@pytest.mark.parametrize("mode", ["latest", "playout"])
def test_restart_in_both_modes_releases_new_samples(mode):
    lk = link(mode=mode, playout_delay_ms=30.0, key=KEY)  # D = DELAY + 10 ms
    for j in range(100):
        lk.receive(raw(j, key=KEY), j * H_NS + DELAY)
        lk.reference(j * H_NS + DELAY)
    t1 = 200 * MS
    for k in range(50):
        now = t1 + k * H_NS + DELAY
        lk.receive(raw(k, t_ns=t1 + k * H_NS, key=KEY), now)
        ref = lk.reference(now)
    assert lk.peer_restarts == 1 and ref.valid and not ref.stale
    assert ref.sample_index == (49 if mode == "latest" else 49 - 10)
    check_counts(lk)


# ------------------------------------------------------------------ playout
def test_playout_gives_constant_delay_under_jitter_with_next_from_buffer():
    d_ms = 300
    lk = link(mode="playout", playout_delay_ms=d_ms)
    rng = random.Random(1)
    n = 3000
    arrivals = sorted((j * H_NS + rng.randrange(0, 150 * MS), j) for j in range(n))  # reorders too
    assert any(b[1] < a[1] for a, b in zip(arrivals, arrivals[1:]))
    i = 0
    for k in range(n):
        now = k * H_NS
        while i < len(arrivals) and arrivals[i][0] <= now:
            assert lk.receive(raw(arrivals[i][1]), now)
            i += 1
        ref = lk.reference(now)
        if k < d_ms:
            assert not ref.valid
            continue
        assert ref.valid and ref.age_ns == d_ms * MS
        assert ref.sample_index == k - d_ms and np.array_equal(ref.x_d, x_of(k - d_ms))
        assert ref.next_source == "buffer" and np.array_equal(ref.x_d_next, x_of(k - d_ms + 1))
    assert lk.lost > 0  # still in flight: gaps below the highest sequence number
    for t_arrival, j in arrivals[i:]:
        assert lk.receive(raw(j), t_arrival)
    assert lk.reordered > 0 and lk.lost == 0 and total_dropped(lk) == 0
    st_ = lk.stats()
    assert 0 < st_["delay_p50_ms"] < st_["delay_p99_ms"] < 150
    check_counts(lk)


def test_playout_late_packet_dropped_and_gap_interpolated():
    lk = link(mode="playout", playout_delay_ms=10.0)
    for j in (0, 1, 2, 5):  # 3 and 4 delayed past their release
        lk.receive(raw(j), j * H_NS + 1 * MS)
    ref = lk.reference(12 * MS)
    assert ref.sample_index == 2 and ref.next_source == "interpolated"
    np.testing.assert_allclose(ref.x_d_next, np.array(x_of(2)) + (np.array(x_of(5)) - x_of(2)) / 3)
    ref = lk.reference(15 * MS)
    assert ref.sample_index == 5 and ref.next_source == "extrapolated"  # buffer empty
    assert not lk.receive(raw(3), 16 * MS)
    assert lk.dropped["late"] == 1 and lk.reordered == 1
    check_counts(lk)


def test_playout_packet_later_than_d_used_when_nothing_newer():
    lk = link(mode="playout", playout_delay_ms=10.0)
    assert lk.receive(raw(0), 25 * MS)
    ref = lk.reference(25 * MS)
    assert ref.valid and ref.sample_index == 0 and ref.age_ns == 25 * MS


def test_playout_buffer_bounded():
    lk = link(mode="playout", playout_delay_ms=1000.0, playout_buffer_size=10)
    res = feed(lk, range(20), delay_ns=MS)
    assert res == [True] * 10 + [False] * 10 and lk.dropped["buffer_full"] == 10
    assert lk.stats()["buffered"] == 10


# ------------------------------------------------------------------ config
def test_config_validation_and_toml_loading():
    cfg = from_dict(LinkConfig, {"mode": "playout", "playout_delay_ms": 100})
    assert cfg.mode == "playout" and cfg.playout_delay_ms == 100.0
    for kw, field in [({"mode": "newest"}, "mode"), ({"watchdog_timeout_ms": 0.0}, "watchdog_timeout_ms"),
                      ({"playout_delay_ms": -1.0}, "playout_delay_ms"),
                      ({"max_clock_skew_ms": math.inf}, "max_clock_skew_ms"),
                      ({"playout_buffer_size": 0}, "playout_buffer_size"), ({"seq_window": 1}, "seq_window"),
                      ({"stall_guard_ms": -1.0}, "stall_guard_ms")]:
        with pytest.raises(ConfigError) as info:
            LinkConfig(**kw)
        assert info.value.field == field
    with pytest.raises(ConfigError):
        Link(LinkConfig(), 0.0, Side.MASTER)


# ------------------------------------------------------------------ property
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
anyfloat = st.one_of(finite, st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308]))
good_x = st.tuples(*[st.floats(-10, 10)] * 6)
bad_x = st.tuples(*[st.one_of(st.floats(-10, 10), anyfloat)] * 6)
op_packet = st.tuples(
    st.just("pkt"),
    st.sampled_from([Side.MASTER] * 7 + [Side.SLAVE]),
    st.one_of(st.integers(0, 3), st.integers(-5, 40)),   # index this many steps behind (<0: ahead)
    st.one_of(st.none(), st.none(), st.integers(0, 2**32 - 1)),  # seq (None: = index)
    st.sampled_from([0, 0, 0, 1, 2]),                     # session nonce
    st.one_of(good_x, good_x, good_x, bad_x),
    st.one_of(st.integers(0, 60), st.integers(-100, 2500)),  # extra delay of the stamp (ms)
    st.booleans(),                                        # send twice (duplicate)
)
op_bytes = st.tuples(st.just("bytes"), st.binary(max_size=120))
op_wait = st.tuples(st.just("wait"), st.integers(0, 800))
ops = st.lists(st.one_of(op_packet, op_packet, op_packet, op_bytes, op_wait), max_size=80)


@given(st.sampled_from(["latest", "playout"]), ops)
@settings(max_examples=300, deadline=None)
def test_property_receive_never_raises_counts_add_up_references_finite(mode, program):
    lk = link(mode=mode, playout_delay_ms=30.0, watchdog_timeout_ms=200.0, seq_window=16,
              playout_buffer_size=8)
    now = 10_000 * MS
    step = 0
    for op in program:
        if op[0] == "wait":
            now += op[1] * MS
        elif op[0] == "bytes":
            assert lk.receive(op[1], now) in (True, False)
        else:
            _, side, back, seq, session, x, extra_ms, twice = op
            j = max(0, step - back)
            data = encode(StatePacket(side, j if seq is None else seq, j,
                                      now - back * H_NS - extra_ms * MS, x, 0, session))
            for _ in range(1 + twice):
                assert lk.receive(data, now) in (True, False)
            step += 1
        now += H_NS
        ref = lk.reference(now)
        assert ref.x_d.shape == ref.x_d_next.shape == (6,)
        assert np.all(np.isfinite(ref.x_d)) and np.all(np.isfinite(ref.x_d_next))
        assert ref.valid or ref.next_source == "none"
        check_counts(lk)
    stats = lk.stats()
    assert stats["received"] == stats["accepted"] + stats["dropped_total"]
    assert set(stats["dropped"]) == set(REASONS)


@given(st.integers(0, 2**32 - 1), st.lists(st.booleans(), min_size=1, max_size=200), st.randoms(use_true_random=False),
       st.sampled_from(["latest", "playout"]))
@settings(max_examples=200, deadline=None)
def test_property_loss_is_gaps_net_of_late_arrivals_across_wrap(start, keep, rnd, mode):
    """Deliver a subset of packets, locally shuffled: lost == missing sequence numbers between
    the first delivered and the highest; every out-of-order arrival counts as reordered."""
    js = [j for j, k in enumerate(keep) if k] or [0]
    order = sorted(js, key=lambda j: j + rnd.uniform(0, 10))  # displacement < 10 < seq_window
    lk = link(mode=mode, playout_delay_ms=1000.0)
    now = 2000 * MS
    for j in order:
        lk.receive(raw(j, seq=(start + j) % 2**32, t_ns=now - 500 * MS + j * H_NS), now)
    first, high = order[0], max(order)
    assert lk.lost == sum(1 for j in range(first + 1, high) if j not in set(js))
    highest = -1
    expect_reordered = 0
    for j in order:
        expect_reordered += j < highest
        highest = max(highest, j)
    assert lk.reordered == expect_reordered
    check_counts(lk)


def _stream(lk: Link, n: int, delay_of, h_ns: int = H_NS):
    """Deliver samples 0..n-1 with per-sample delays, calling reference() every step."""
    arrivals = sorted((j * h_ns + delay_of(j), j) for j in range(n))
    out, k = [], 0
    for step in range(n + 2000):
        now = step * h_ns
        while k < len(arrivals) and arrivals[k][0] <= now:
            lk.receive(raw(arrivals[k][1]), arrivals[k][0])
            k += 1
        out.append(lk.reference(now))
    return out


def test_auto_playout_delay_tracks_measured_delay():
    """Auto D starts at the first measured delay + margin and settles at p99 + margin."""
    lk = Link(LinkConfig(mode="playout", playout_delay_ms=300.0, playout_margin_ms=2.0), H_S, Side.MASTER)
    _stream(lk, 3000, lambda j: 80_000_000)
    assert lk.playout_delay_ns == 82_000_000
    refs = _stream(Link(LinkConfig(mode="playout"), H_S, Side.MASTER), 3000, lambda j: 80_000_000)
    assert refs[2500].age_ns == 82_000_000


def test_auto_playout_delay_absorbs_jitter_and_reordering():
    """Jitter up to 20 ms and netem-style immediate (reordered) packets: the controller
    still sees one constant delay, nothing is dropped as late once D has settled."""
    rng = random.Random(3)
    delays = [0 if j % 5 == 0 else 300_000_000 + rng.randrange(0, 20_000_000) for j in range(6000)]
    lk = Link(LinkConfig(mode="playout"), H_S, Side.MASTER)
    refs = _stream(lk, 6000, lambda j: delays[j])
    ages = {r.age_ns for r in refs[2500:5500]}
    assert len(ages) == 1 and 300_000_000 < ages.pop() <= 322_000_000
    assert lk.dropped["stale"] == 0


def test_auto_playout_delay_falls_slowly():
    """500 samples at 400 ms, then 100 ms: p99 remembers the 400 ms samples until they leave
    the 4,096-arrival window (step 5,400), then D falls 20 ms per second of calls, no faster,
    from 402 ms to the new p99 + margin, 102 ms."""
    lk = Link(LinkConfig(mode="playout", playout_slew_ms_per_s=20.0), H_S, Side.MASTER)
    n = 21_000
    arrivals = sorted((j * H_NS + (400 * MS if j < 500 else 100 * MS), j) for j in range(n))
    d, k = [], 0
    for step in range(n):
        now = step * H_NS
        while k < n and arrivals[k][0] <= now:
            lk.receive(raw(arrivals[k][1]), arrivals[k][0])
            k += 1
        lk.reference(now)
        d.append(lk.playout_delay_ns)
    changes = [(s, d[s] // MS) for s in range(1, n) if d[s] != d[s - 1]]
    assert changes == [(400, 402)] + [(5400 + 1000 * i, 382 - 20 * i) for i in range(15)]


def _stalled_stream(lk: Link, n: int, stall: tuple[int, int], tell: bool, delay_ns: int = 80 * MS,
                    drain_per_step: int | None = None):
    """Samples 0..n-1 at a constant delay to a receiver that does not run in steps
    [stall[0], stall[1]): what arrives meanwhile is stamped when it runs again (the backlog
    a few us apart, as a whole-process stall on loopback gives; ``drain_per_step``: at most
    that many packets stamped per step, the rest queue, as a loaded host drains a long
    stall's backlog). ``tell``: the receiver reports the stall to the link, as the side
    does when its loop missed deadlines."""
    a, b = stall
    out, j = {}, 0
    for step in range(n):
        if a <= step < b:
            continue
        now = step * H_NS
        if step == b and tell:
            lk.receiver_stalled((a - 1) * H_NS, now)
        backlog = 0
        while j < n and j * H_NS + delay_ns <= now and (drain_per_step is None or backlog < drain_per_step):
            spacing = 10_000 if drain_per_step is None else H_NS // drain_per_step
            lk.receive(raw(j), max(now + backlog * spacing, j * H_NS + delay_ns))
            backlog += 1
            j += 1
        out[step] = lk.reference(now)
    return out


def test_receiver_stall_backlog_does_not_raise_playout_delay():
    """A 300 ms stall of the receiver itself stamps its backlog up to 380 ms late. Untold, the
    link takes that for network delay and D jumps past 300 ms, for the delay window and the
    slew after it; told, D stays at the network's 80 ms + margin, every packet is still used
    and the reference is back at age D at once."""
    untold = Link(LinkConfig(mode="playout"), H_S, Side.MASTER)
    _stalled_stream(untold, 5000, (2000, 2300), tell=False)
    assert untold.playout_delay_ns > 300 * MS

    lk = Link(LinkConfig(mode="playout"), H_S, Side.MASTER)
    refs = _stalled_stream(lk, 5000, (2000, 2300), tell=True)
    assert lk.playout_delay_ns == 82 * MS
    assert lk.received == 5000 - 80 and lk.accepted == lk.received  # the last 80 ms are in flight
    # the backlog (stamped over 3 ms) and the guard's 20 ms past its last stamp
    assert 220 <= lk.delay_unmeasured <= 300 + 3 + 20 + 1
    assert lk.stats()["delay_p99_ms"] == pytest.approx(80.0)
    assert refs[2300].age_ns == 82 * MS and refs[2300].sample_index == 2300 - 82
    check_counts(lk)


def test_long_receiver_stall_backlog_drained_slowly_does_not_raise_playout_delay():
    """A 3 s stall (issue 20: a SIGSTOP of the slave left D at ~2 s for a minute): the backlog,
    stamped 20 per ms, takes 150 ms to reach the link, far past the 20 ms guard. Samples sent
    before the stall ended with a delay beyond the one before it are backlog whenever they
    are stamped: D stays at 80 ms + margin, and is at it again once the queue is drained."""
    untold = Link(LinkConfig(mode="playout"), H_S, Side.MASTER)
    _stalled_stream(untold, 8000, (2000, 5000), tell=False, drain_per_step=20)
    assert untold.playout_delay_ns > 1000 * MS
    lk = Link(LinkConfig(mode="playout"), H_S, Side.MASTER)
    refs = _stalled_stream(lk, 8000, (2000, 5000), tell=True, drain_per_step=20)
    assert lk.playout_delay_ns == 82 * MS
    assert lk.stats()["delay_p99_ms"] == pytest.approx(80.0)
    assert lk.dropped["too_old"] > 0 and lk.delay_unmeasured > 1000  # older than max_age_ms
    assert refs[5400].age_ns == 82 * MS and refs[7999].age_ns == 82 * MS
    check_counts(lk)


def test_stall_guard_keeps_measuring_an_unchanged_delay_in_flight():
    """After a stall, samples in flight over the network's unchanged delay (sent before the
    stall ended, stamped after the window) still measure it; one delayed beyond the delay
    before the stall plus the guard does not."""
    lk = link("playout", stall_guard_ms=5.0)
    lk.receive(raw(0), 80 * MS)                  # measured: 80 ms
    lk.receiver_stalled(100 * MS, 108 * MS)      # an 8 ms stall, window to 113 ms
    lk.receive(raw(40), 120 * MS)                # sent at 40 ms, before the stall ended: 80 ms
    lk.receive(raw(41), 41 * MS + 80 * MS + 5 * MS)  # 85 ms: within the guard
    lk.receive(raw(42), 42 * MS + 80 * MS + 5 * MS + 1)  # just beyond: backlog
    lk.receive(raw(109), 109 * MS + 200 * MS)    # sent after the stall: measured, 200 ms
    assert lk.delay_unmeasured == 1 and lk.stats()["delay_samples"] == 4
    check_counts(lk)


def test_receiver_stall_window_ends_after_the_guard():
    lk = link("playout", stall_guard_ms=5.0)
    lk.receive(raw(0), 20 * MS)
    lk.receiver_stalled(10 * MS, 30 * MS)
    # at the delay before the stall (20 ms), so only the window (not a late sample) counts
    lk.receive(raw(1, t_ns=15 * MS), 35 * MS)      # in the window (stamped within the guard): unmeasured
    lk.receive(raw(2, t_ns=20 * MS), 35 * MS + 1)  # just after it: measured
    assert lk.delay_unmeasured == 1 and lk.accepted == 3
    assert lk.stats()["delay_samples"] == 2
    lk.receiver_stalled(32 * MS, 40 * MS)  # overlapping stalls merge
    assert (lk._stall_from_ns, lk._stall_to_ns) == (10 * MS, 45 * MS)
    lk.receiver_stalled(100 * MS, 105 * MS)  # no longer than the guard: no window (measured)
    assert (lk._stall_from_ns, lk._stall_to_ns) == (10 * MS, 45 * MS)
    lk.receiver_stalled(100 * MS, 106 * MS)
    assert (lk._stall_from_ns, lk._stall_to_ns) == (100 * MS, 111 * MS)


@pytest.mark.parametrize("keyed", [False, True])
def test_conflicting_copy_of_a_sequence_number_distrusts_the_stream_without_key(keyed):
    """A second packet with a sequence number already seen and other values is a forgery
    (a sender numbers each sample once). Without a key nothing tells which one is real: the
    reference is stale for the watchdog period. With a key the tag already decided."""
    key = KEY if keyed else None
    lk = link(watchdog_timeout_ms=100.0, key=key)
    for j in range(20):
        assert lk.receive(raw(j, key=key), j * H_NS + DELAY)
    now = 19 * H_NS + DELAY
    assert not lk.receive(raw(19, key=key), now) and lk.dropped["duplicate"] == 1  # a copy: harmless
    forged = raw(19, x=(9.0,) * 6, key=key)
    assert not lk.receive(forged, now) and lk.dropped["conflict"] == 1 and lk.conflicts == 1
    assert lk.reference(now).stale is (not keyed)
    for j in range(20, 140):  # the stream goes on; trusted again after 100 ms
        assert lk.receive(raw(j, key=key), j * H_NS + DELAY)
        assert lk.reference(j * H_NS + DELAY).stale is (not keyed and j * H_NS + DELAY < now + 100 * MS)
    check_counts(lk)


# ------------------------------------------------------------------ resets (issue 20)
def _stream_of(lk: Link, session: int, js, t0_ns: int, key=None, seq0: int = 0, delay_ns: int = DELAY):
    """Packets of one sender session: index js, stamped t0 + k h, seq from seq0."""
    out = []
    for k, j in enumerate(js):
        t = t0_ns + k * H_NS
        out.append(lk.receive(raw(j, seq=seq0 + k, t_ns=t, session=session, key=key), t + delay_ns))
    return out


@pytest.mark.parametrize("keyed", [False, True])
@pytest.mark.parametrize("mode", ["latest", "playout"])
def test_reset_drops_the_packets_sent_before_it_and_takes_the_new_nonce(keyed, mode):
    """Both sides reset at R; the peer's packets sent before R are still in flight (300 ms):
    dropped as pre_reset by their nonce, and the peer's new nonce (seq and index from 0)
    opens the new session: the reference never shows a pre-reset sample."""
    key = KEY if keyed else None
    d = 300 * MS
    lk = link(mode=mode, key=key, playout_delay_ms=310.0)
    r = 1000 * MS  # the reset, on both sides
    assert all(_stream_of(lk, 111, range(1000), 0, key=key, delay_ns=d))
    lk.reference(r)
    lk.reset(r)
    assert lk.resets == 1 and lk.accepted == 0 and lk.received == 0
    # in flight: what the peer sent in its last 300 ms before the reset, then its new session
    flight = [raw(1000 + k, seq=1000 + k, t_ns=r - d + k * H_NS, session=111, key=key) for k in range(300)]
    new = [raw(k, seq=k, t_ns=r + k * H_NS, session=222, key=key) for k in range(400)]
    far = []
    for k, data in enumerate(flight + new):
        now = r + k * H_NS
        lk.receive(data, now)
        ref = lk.reference(now)
        if ref.valid:
            far.append(abs(ref.x_d[0] - x_of(ref.sample_index)[0]))
            assert ref.sample_index < 400  # never a pre-reset sample (index 1000+)
    assert lk.dropped["pre_reset"] == 300 and lk.accepted == 400
    assert lk.peer_restarts == 0 and lk.stats()["dropped"]["pre_reset"] == 300
    assert far and max(far) == 0.0
    # replays of the old session later on: still pre_reset (or too_old past max_age_ms)
    assert not lk.receive(flight[-1], r + 700 * MS) and lk.dropped["pre_reset"] == 301
    check_counts(lk)


@pytest.mark.parametrize("keyed", [False, True])
def test_one_sided_reset_takes_the_unchanged_peer_again_after_the_bound(keyed):
    """Only this side got the reset: the peer's nonce does not change. Its packets stamped
    after R + reset_grace_ms + max_clock_skew_ms are taken: no blacklist for ever."""
    key = KEY if keyed else None
    lk = link(key=key, reset_grace_ms=100.0, max_clock_skew_ms=50.0)
    r = 1000 * MS
    _stream_of(lk, 111, range(1000), 0, key=key)
    lk.reset(r)
    bound = r + 150 * MS
    res = _stream_of(lk, 111, range(1000, 1400), r - DELAY + H_NS, key=key, seq0=1000)
    ts = [r - DELAY + (k + 1) * H_NS for k in range(400)]
    assert res == [t > bound for t in ts]
    assert lk.dropped["pre_reset"] == sum(t <= bound for t in ts) and lk.accepted > 0
    ref = lk.reference(ts[-1] + DELAY)
    assert ref.usable and ref.sample_index == 1399
    check_counts(lk)


def test_peer_that_reset_first_is_not_dropped():
    """The peer got the command earlier and its new nonce was already taken: a stream that
    began within the margin before R is post-reset, kept; the older nonce is remembered."""
    lk = link(key=KEY)
    r = 1000 * MS
    _stream_of(lk, 111, range(900), 0, key=KEY)
    _stream_of(lk, 222, range(60), r - 60 * MS, key=KEY)  # the peer reset 60 ms before us
    assert lk.peer_restarts == 1
    lk.reset(r)
    assert lk.receive(raw(60, seq=60, t_ns=r, session=222, key=KEY), r + DELAY)
    assert not lk.receive(raw(900, seq=900, t_ns=r - 100 * MS, session=111, key=KEY), r + DELAY + 1)
    assert lk.dropped["pre_reset"] == 1
    check_counts(lk)


def test_peer_process_restart_in_the_reset_window_is_taken():
    lk = link(key=KEY)
    r = 1000 * MS
    _stream_of(lk, 111, range(1000), 0, key=KEY)
    lk.reset(r)
    # the peer process restarted meanwhile: a nonce the link never had
    assert all(_stream_of(lk, 333, range(50), r + 20 * MS, key=KEY))
    assert lk.dropped["pre_reset"] == 0 and lk.reference(r + 70 * MS + DELAY).sample_index == 49


def test_remembered_nonces_are_bounded_and_given_up_past_max_age():
    lk = link(key=KEY, max_age_ms=2000.0)
    t = 0
    for n in range(1, 30):  # a reset every 100 ms, a new peer nonce each time
        _stream_of(lk, n, range(5), t, key=KEY)
        t += 100 * MS
        lk.reset(t)
        assert len(lk._pre_reset) <= 16
    _stream_of(lk, 1000, range(5), t, key=KEY)
    t += 3000 * MS  # past max_age_ms after the last bound: all but the latest given up
    lk.reset(t)
    assert set(lk._pre_reset) == {1000}


@pytest.mark.parametrize("keyed", [False, True])
def test_stranger_cannot_use_the_reset_rule(keyed):
    """Keyless: a stranger's packets with a remembered nonce are dropped (they cannot move
    the reference) and do not keep the real peer's new nonce out; keyed: a stranger's
    packets never pass the tag, whatever nonce they carry."""
    key = KEY if keyed else None
    lk = link(key=key)
    r = 1000 * MS
    _stream_of(lk, 111, range(1000), 0, key=key)
    lk.reset(r)
    forged = raw(5000, seq=5000, t_ns=r + 10 * MS, session=111, x=(0.3,) * 6)  # untagged
    assert not lk.receive(forged, r + 10 * MS)
    assert lk.dropped["missing_tag" if keyed else "pre_reset"] == 1
    assert all(_stream_of(lk, 222, range(100), r + 5 * MS, key=key))  # the real peer's new nonce
    ref = lk.reference(r + 104 * MS + DELAY)
    assert ref.usable and ref.sample_index == 99
    check_counts(lk)


def test_reset_grace_validated():
    with pytest.raises(ConfigError, match="reset_grace_ms"):
        LinkConfig(reset_grace_ms=-1.0)


def test_a_fresh_link_with_short_receiver_stalls_still_takes_its_delay():
    """A link with no delay measured yet (a side just reset after a divergence) whose receiver
    keeps missing a deadline now and then: the stall rule compared each sample's delay with "the
    delay before the stall", 0 then, so every packet in flight was backlog, every miss re-armed
    it, and D stayed at its 300 ms start value (seen in CI after a 3 s stall and a divergence
    reset). Before any measurement the reference is D's start value: a 100 ms stream measures."""
    lk = link("playout", playout_auto=True, playout_delay_ms=300.0, playout_margin_ms=5.0, stall_guard_ms=5.0)
    delay = 100 * MS
    for j in range(400):
        now = j * H_NS + delay
        if j % 2 == 0:   # a missed deadline every other step, the first before any packet (a reset is slow)
            lk.receiver_stalled(now - 2 * H_NS, now)
        lk.receive(raw(j), now)
        lk.reference(now)
    # 2 ms misses open no window (no longer than the guard): every sample measures, and D
    # follows the stream instead of staying at 300 ms
    assert lk.stats()["delay_samples"] == 400 and lk.delay_unmeasured == 0, lk.stats()
    assert lk.playout_delay_ns == pytest.approx(delay + 5 * MS, abs=1 * MS)


def test_playout_delay_follows_a_rising_delay_while_the_receiver_misses_every_other_deadline():
    """A receiver on a loaded host that misses a deadline every other step, while the network's
    delay rises from 100 to 200 ms. Each 1 ms miss opened a stall window (to + 1 ms) that the next
    one merged into: every arrival was in a window, nothing measured, and D stayed at 102 ms with
    the stream 200 ms late. Misses no longer than the stall guard delay a few packets by at most
    their own length, too few for the p99 the window keeps: D follows the stream to 202 ms."""
    lk = Link(LinkConfig(mode="playout", playout_margin_ms=2.0), H_S, Side.MASTER)
    for j in range(12_000):
        delay = 100 * MS if j < 4000 else 200 * MS
        now = j * H_NS + delay
        if j % 2 == 0:
            lk.receiver_stalled(now - 2 * H_NS, now)
        lk.receive(raw(j), now)
        lk.reference(now)
    assert lk.playout_delay_ns == 202 * MS
    assert lk.delay_unmeasured == 0 and lk.stats()["delay_samples"] == 4096
    check_counts(lk)


def test_a_link_reset_after_a_long_stall_keeps_the_stall_backlog_out_of_d():
    """A side whose 3 s stall made it diverge resets its link while the stall's backlog is
    still arriving, and on a noisy host its receiver then misses a deadline every other step
    (misses that open no window of their own). The fresh link took a backlog
    packet delayed 297 ms for its first measurement and D stayed at 301 ms (CI). With the old
    link's stall window (``inherit_stall``) the backlog is backlog and D follows the 100 ms."""
    cfg = dict(playout_auto=True, playout_delay_ms=300.0, playout_margin_ms=5.0, stall_guard_ms=5.0)
    delay = 100 * MS
    old = link("playout", **cfg)
    for j in range(1000):
        old.receive(raw(j), j * H_NS + delay)
        old.reference(j * H_NS + delay)
    stall_from = 999 * H_NS + delay
    stall_to = stall_from + 3000 * MS
    old.receiver_stalled(stall_from, stall_to)

    def after_reset(inherit: bool) -> float:
        lk = link("playout", **cfg)
        if inherit:
            lk.inherit_stall(old)
        # the backlog's newest packets, stamped at the stall's end: delayed 297 down to 100 ms
        # (those sent in the stall's last 100 ms are still in flight)
        j0 = (stall_to - 297 * MS) // H_NS
        for k, j in enumerate(range(j0, (stall_to - delay) // H_NS)):
            lk.receive(raw(j), stall_to + k * 1000)
        for j in range(stall_to // H_NS, stall_to // H_NS + 2000):   # fresh packets, 100 ms late
            now = j * H_NS + delay
            if j % 2 == 0:
                lk.receiver_stalled(now - 2 * H_NS, now)
            lk.receive(raw(j), now)
            lk.reference(now)
        return lk.playout_delay_ns / MS

    assert after_reset(False) > 290.0                     # the failure: D stays at the backlog's delay
    # D follows the stream: its first measurement within the stall guard (5 ms) of the delay
    assert 104.0 < after_reset(True) < 100.0 + 5.0 + 5.0 + 1.0


def test_a_surface_model_outside_its_ranges_is_out_of_range_and_a_valid_one_is_kept():
    """Packet version 3's model field: a normal beyond a unit vector's components, a stiffness
    above MAX_MODEL_STIFFNESS_NPM or a negative damping is dropped (``out_of_range``, never the
    peer's model); a valid one becomes ``peer_model``."""
    from common.wire.link import MAX_MODEL_STIFFNESS_NPM

    lk = link()
    now = DELAY
    for j, model in enumerate([(1.5, 0.0, 2.8, 1e4, 0.0), (1.0, 0.0, 2.8, 2 * MAX_MODEL_STIFFNESS_NPM, 0.0),
                               (1.0, 0.0, 2.8, 1e4, -1.0)]):
        p = StatePacket(Side.MASTER, j, j, j * H_NS, x_of(j), 0, 0, model=model)
        assert not lk.receive(encode(p), now)
    assert lk.dropped["out_of_range"] == 3 and lk.peer_model == (0.0,) * 5
    good = (0.6, 0.8, 2.8, 1e4, 50.0)
    assert lk.receive(encode(StatePacket(Side.MASTER, 3, 3, 3 * H_NS, x_of(3), 0, 0, model=good)), now)
    assert lk.peer_model == good
    check_counts(lk)

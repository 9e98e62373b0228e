"""Emulator core against closed forms, with fixed seeds and enough samples.

Every statistical check uses a fixed seed, so it is deterministic; tolerances
are several standard errors wide and narrow enough that the obvious mistakes
(a wrong transition, a swapped parameter, a missing correlation) fail.
"""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from scipy.signal import lfilter

from netem.core import Emulator, Event, Impairment, quantile, table

MS = 1_000_000
S = 1_000_000_000


def payload(i: int, size: int = 200) -> bytes:
    return struct.pack("<Q", i) + bytes((i * 7 + k) & 0xFF for k in range(size - 8))


def pid(p: bytes) -> int:
    return struct.unpack_from("<Q", p)[0]


def run(emu, n: int, period_ns: int = MS, size: int = 200, drain: bool = True, poll_every: int = 1):
    """Send n packets every period_ns (send then poll each step); returns
    (send_times, list of (release_ns, payload))."""
    sends = [i * period_ns for i in range(n)]
    got: list[tuple[int, bytes]] = []
    for i, t in enumerate(sends):
        emu.send(payload(i, size), t)
        if i % poll_every == 0:
            got.extend(emu.poll_timed(t))
    if drain:
        got.extend(emu.poll_timed(sends[-1] + 1000 * S))
    return sends, got


def delays_in_send_order(sends, got):
    d = {pid(p): t - sends[pid(p)] for t, p in got}
    idx = sorted(d)
    return np.array(idx), np.array([d[i] for i in idx], dtype=float)


# --------------------------------------------------------------------------- #
# delay basics
# --------------------------------------------------------------------------- #
def test_zero_impairment_is_a_passthrough():
    emu = Emulator(Impairment(), seed=1)
    for i in range(1000):
        t = i * 997_123  # arbitrary, not on a ms grid
        p = payload(i, 50 + i % 150)
        emu.send(p, t)
        assert emu.poll(t) == [p]
        assert emu.next_due_ns() is None
    s = emu.stats()
    assert s["sent"] == s["delivered"] == 1000
    assert s["delay_ms_max"] == 0.0 and s["in_flight"] == 0


def test_constant_delay_is_exact_in_ns():
    emu = Emulator(Impairment(delay_ms=300, limit_packets=10_000), seed=1)
    rng = np.random.default_rng(0)
    times = np.cumsum(rng.integers(1, 3 * MS, size=2000)).tolist()
    for i, t in enumerate(times):
        emu.send(payload(i), t)
    assert emu.next_due_ns() == times[0] + 300 * MS
    assert emu.poll(times[0] + 300 * MS - 1) == []
    got = []
    while emu.next_due_ns() is not None:
        t = emu.next_due_ns()
        got.extend(emu.poll_timed(t))
    assert [pid(p) for _, p in got] == list(range(len(times)))
    assert [r for r, _ in got] == [t + 300 * MS for t in times]
    assert emu.stats()["delay_ms_std"] == 0.0


def test_poll_returns_everything_due_in_release_order():
    emu = Emulator(Impairment(delay_ms=10), seed=1)
    for i in range(5):
        emu.send(payload(i), i * MS)
    assert [pid(p) for p in emu.poll(12 * MS)] == [0, 1, 2]
    assert emu.next_due_ns() == 13 * MS
    assert [pid(p) for p in emu.poll(100 * MS)] == [3, 4]
    assert emu.poll(200 * MS) == []


def test_reconfigure_keeps_due_times_of_queued_packets():
    emu = Emulator(Impairment(delay_ms=300), seed=1)
    emu.send(payload(0), 0)
    emu.reconfigure(Impairment(delay_ms=100))
    emu.send(payload(1), 1 * MS)
    got = emu.poll_timed(1 * S)
    assert [(t, pid(p)) for t, p in got] == [(101 * MS, 1), (300 * MS, 0)]


# --------------------------------------------------------------------------- #
# loss models
# --------------------------------------------------------------------------- #
def loss_run(imp: Impairment, n: int, seed: int = 7):
    emu = Emulator(dataclass_replace(imp, limit_packets=10_000), seed=seed)
    send, poll = emu.send, emu.poll
    p = b"x" * 100
    for i in range(n):
        send(p, i)
        if i % 1000 == 0:
            poll(i)
    return emu.stats()


def dataclass_replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)


def test_gilbert_loss_rate_and_burst_length():
    # simple Gilbert (1-h = 100 %, 1-k = 0): loss = p/(p+r), bursts geometric with mean 1/r
    p, r = 0.05, 0.40
    s = loss_run(Impairment(loss_model="gemodel", loss_ge_p_pct=100 * p, loss_ge_r_pct=100 * r), 400_000)
    assert s["loss_rate"] == pytest.approx(p / (p + r), rel=0.04)
    assert s["loss_burst_mean"] == pytest.approx(1 / r, rel=0.04)


def test_gilbert_elliott_general_loss_rate():
    p, r, lb, lg = 0.05, 0.20, 0.70, 0.02
    imp = Impairment(loss_model="gemodel", loss_ge_p_pct=100 * p, loss_ge_r_pct=100 * r,
                     loss_ge_1_h_pct=100 * lb, loss_ge_1_k_pct=100 * lg)
    expected = (r * lg + p * lb) / (p + r)  # stationary: pi_B = p/(p+r)
    assert imp.loss_rate() == pytest.approx(expected)
    s = loss_run(imp, 400_000)
    assert s["loss_rate"] == pytest.approx(expected, rel=0.04)


def test_gemodel_defaults_are_bernoulli():
    # tc: "gemodel p" alone -> r = 1 - p, 1-h = 1, 1-k = 0: Bernoulli(p), mean burst 1/(1-p)
    imp = Impairment.from_netem("loss gemodel 10%")
    s = loss_run(imp, 200_000)
    assert s["loss_rate"] == pytest.approx(0.10, rel=0.04)
    assert s["loss_burst_mean"] == pytest.approx(1 / 0.9, rel=0.02)


def four_state_closed_form(p13, p31, p32, p23, p14):
    # states 1 TX-gap, 2 TX-burst, 3 lost-burst, 4 lost-isolated (written out independently of netem.core)
    P = np.array([
        [1 - p13 - p14, 0, p13, p14],
        [0, 1 - p23, p23, 0],
        [p31, p32, 1 - p31 - p32, 0],
        [1, 0, 0, 0],
    ], dtype=float)
    w, v = np.linalg.eig(P.T)
    pi = np.real(v[:, np.argmin(abs(w - 1))])
    pi = pi / pi.sum()
    loss = pi[2] + pi[3]
    # a burst starts when entering 4 (from 1) or entering 3 from 1 or 2
    starts = pi[0] * (p13 + p14) + pi[1] * p23
    return loss, loss / starts


def test_four_state_loss_rate_and_burst_length():
    params = dict(p13=0.03, p31=0.25, p32=0.10, p23=0.20, p14=0.02)
    imp = Impairment(loss_model="state", loss_p13_pct=3, loss_p31_pct=25, loss_p32_pct=10,
                     loss_p23_pct=20, loss_p14_pct=2)
    loss, burst = four_state_closed_form(**params)
    assert imp.loss_rate() == pytest.approx(loss)
    s = loss_run(imp, 400_000)
    assert s["loss_rate"] == pytest.approx(loss, rel=0.04)
    assert s["loss_burst_mean"] == pytest.approx(burst, rel=0.04)


def test_four_state_p13_alone_is_bernoulli():
    imp = Impairment.from_netem("loss state 5%")
    assert imp.p31_pct == 95.0
    s = loss_run(imp, 200_000)
    assert s["loss_rate"] == pytest.approx(0.05, rel=0.05)
    assert s["loss_burst_mean"] == pytest.approx(1 / 0.95, rel=0.02)


def test_random_loss_uncorrelated():
    s = loss_run(Impairment(loss_pct=10), 200_000)
    assert s["loss_rate"] == pytest.approx(0.10, rel=0.03)
    assert s["loss_burst_mean"] == pytest.approx(1 / 0.9, rel=0.02)


def test_random_loss_correlation_keeps_50pct_and_lengthens_bursts():
    # u_n = (1-rho) v_n + rho u_{n-1} is symmetric about 1/2, so p = 50 % stays 50 %
    plain = loss_run(Impairment(loss_pct=50), 200_000)
    corr = loss_run(Impairment(loss_pct=50, loss_correlation_pct=60), 200_000)
    assert plain["loss_rate"] == pytest.approx(0.5, abs=0.01)
    assert corr["loss_rate"] == pytest.approx(0.5, abs=0.01)
    assert plain["loss_burst_mean"] == pytest.approx(2.0, rel=0.03)
    assert corr["loss_burst_mean"] > 1.5 * plain["loss_burst_mean"]


def test_random_loss_correlation_matches_netem_recursion():
    # netem's definition, simulated independently: u_n = (1-rho) v_n + rho u_{n-1}; lost iff p >= u_n.
    # Known netem property reproduced: correlation lowers the loss rate for p < 50 %.
    p, rho = 0.30, 0.30
    v = np.random.default_rng(123).random(4_000_000)
    u = lfilter([1 - rho], [1, -rho], v, zi=[rho * 0.5])[0]
    expected = (u <= p).mean()
    assert expected < 0.27  # the effect is real
    s = loss_run(Impairment(loss_pct=100 * p, loss_correlation_pct=100 * rho), 300_000)
    assert s["loss_rate"] == pytest.approx(expected, rel=0.03)


def test_duplicate_of_a_lost_packet_is_sent_once():
    # netem: count = 1 + dup - loss; a packet both duplicated and lost is sent once, uncloned
    emu = Emulator(Impairment(loss_pct=100, duplicate_pct=100), seed=1)
    for i in range(100):
        emu.send(payload(i), i)
        assert [pid(p) for p in emu.poll(i)] == [i]
    s = emu.stats()
    assert (s["duplicated"], s["dropped_loss"], s["delivered"]) == (0, 0, 100)
    # with duplication only, the clone is delivered too (clone first, as netem enqueues it first)
    emu = Emulator(Impairment(duplicate_pct=100), seed=1)
    emu.send(payload(0), 0)
    assert emu.poll(0) == [payload(0), payload(0)]
    assert emu.stats()["duplicated"] == 1


# --------------------------------------------------------------------------- #
# delay distributions and correlation
# --------------------------------------------------------------------------- #
MU, SIGMA = 100.0, 10.0  # ms
C_MAX = 32767 / 8192  # the s16 table range, in sigma


def tables_ref(dist):
    """iproute2's netem/normal.c, pareto.c and paretonormal.c written out again, independently
    of netem.distributions: 4096 s16 entries, the inverse CDF in units of sigma / 8192."""
    cell = {}
    x = -10.0
    while x < 10.05:  # normal.c: the last x of each rint(16384 Phi(x))
        cell[round(16384 * (0.5 + 0.5 * math.erf(x / math.sqrt(2.0))))] = x
        x += 0.00005
    normal = [round(cell[i] * 8192) for i in range(0, 16384, 4)]
    pareto = [round(min((4 / 3) * 8192 * ((i / 65536) ** (-1 / 3) - 1.5), 32767.0)) for i in range(65536, 0, -16)]
    clip = lambda v: max(-32768, min(32767, v))  # noqa: E731
    if dist == "normal":
        return [clip(v) for v in normal]
    if dist == "pareto":
        return pareto
    return [clip(int((n + 3 * p) / 4)) for n, p in zip(normal, pareto)]  # C integer division


def pareto_cdf(x):
    x = np.asarray(x, float)
    return np.where(x < -2 / 3, 0.0, 1 - np.power(np.maximum(1.5 + 0.75 * x, 1.0), -3.0))


def test_tables_are_iproute2s_and_quantile_reads_them():
    for dist in ("normal", "pareto", "paretonormal"):
        ref = tables_ref(dist)
        assert list(table(dist)) == ref and len(ref) == 4096
        assert all(a <= b for a, b in zip(ref, ref[1:]))  # an inverse CDF
        u = (np.arange(4096) + 0.5) / 4096
        assert np.array_equal(quantile(dist, u), np.array(ref) / 8192)
    # pareto.c: entry k = (4/3)((1 - k/4096)^(-1/3) - 1.5), capped at 32767/8192
    u = np.array([0.0, 0.25, 0.5, 0.875])  # cell starts: k/4096
    assert np.allclose(quantile("pareto", u), (4 / 3) * ((1 - u) ** (-1 / 3) - 1.5), atol=1e-4)
    assert quantile("pareto", 0.999) == pytest.approx(C_MAX)
    assert sum(v == 32767 for v in table("pareto")) == 44  # 1.07 % of the mass at the cap
    # the normal table: -4 (entry 0, clipped) to +3.52 sigma; the others about Phi^-1((k + 1/8)/4096)
    normal = np.array(table("normal")) / 8192
    assert normal[0] == -4.0 and normal[-1] == pytest.approx(3.5227, abs=1e-4)
    k = np.arange(1, 4096)
    assert np.allclose(normal[1:], stats.norm.ppf((k + 0.125) / 4096), atol=2e-4)
    assert quantile("uniform", 0.25) == -0.5


@pytest.mark.parametrize("dist", ["uniform", "normal", "pareto", "paretonormal"])
def test_delay_distribution_moments_and_goodness_of_fit(dist):
    emu = Emulator(Impairment(delay_ms=MU, jitter_ms=SIGMA, distribution=dist, limit_packets=100_000), seed=11)
    sends, got = run(emu, 40_000, period_ns=MS // 4, poll_every=50)
    _, d = delays_in_send_order(sends, got)
    t = (d / MS - MU) / SIGMA
    if dist == "uniform":
        m, s = 0.0, 1 / math.sqrt(3)
        assert stats.kstest(t, stats.uniform(loc=-1, scale=2).cdf).pvalue > 1e-3
        other = stats.norm(loc=m, scale=s).cdf
    else:
        ref = np.array(tables_ref(dist)) / 8192  # each entry equally likely (table[rnd % 4096])
        m, s = ref.mean(), ref.std()
        # every delay is one of the table's values; their frequencies are the table's
        values = np.unique(ref)
        i = np.clip(np.searchsorted(values, t), 1, len(values) - 1)
        assert np.minimum(abs(t - values[i - 1]), abs(t - values[i])).max() < 1e-6  # ns rounding only
        edges = np.unique(ref[::128])
        expected = np.diff(np.searchsorted(ref, edges, side="left"), append=len(ref)) / len(ref)
        observed = np.diff(np.searchsorted(np.sort(t), edges - 1e-6, side="left"), append=len(t))
        assert stats.chisquare(observed, expected * len(t)).pvalue > 1e-3
        other = stats.norm(loc=m, scale=s).cdf if dist != "normal" else \
            stats.uniform(loc=-math.sqrt(3), scale=2 * math.sqrt(3)).cdf
    assert t.mean() == pytest.approx(m, abs=4 * s / math.sqrt(len(t)))
    assert t.std() == pytest.approx(s, rel=0.03)
    if dist == "pareto":  # 1.07 % of the mass sits exactly at the cap; the rest is Pareto
        atom = t >= C_MAX - 1e-6
        assert atom.mean() == pytest.approx(44 / 4096, rel=0.15)
        assert atom.mean() == pytest.approx(1 - pareto_cdf(C_MAX - 1e-9), rel=0.15)
    # and the test has power: the same samples are rejected against another shape
    assert stats.kstest(t, other).pvalue < 1e-6


@pytest.mark.parametrize("rho", [0.0, 0.25, 0.75])
def test_uniform_jitter_correlation_is_netems_modulo(rho):
    # tabledist: rnd % (2 sigma) of the correlated number keeps only its low digits, so the
    # delays are independent and keep the full width sigma/sqrt 3 whatever the correlation
    emu = Emulator(Impairment(delay_ms=MU, jitter_ms=SIGMA, delay_correlation_pct=100 * rho,
                              limit_packets=100_000), seed=5)
    sends, got = run(emu, 60_000, period_ns=MS // 4, poll_every=50)
    _, d = delays_in_send_order(sends, got)
    assert np.corrcoef(d[:-1], d[1:])[0, 1] == pytest.approx(0.0, abs=0.015)
    assert d.std() / MS == pytest.approx(SIGMA / math.sqrt(3), rel=0.02)


@pytest.mark.parametrize("rho", [0.25, 0.75])
def test_correlated_jitter_extension_is_ar1_at_full_width(rho):
    emu = Emulator(Impairment(delay_ms=MU, jitter_ms=SIGMA, delay_correlation_pct=100 * rho,
                              correlated_jitter=True, limit_packets=100_000), seed=5)
    sends, got = run(emu, 60_000, period_ns=MS // 4, poll_every=50)
    _, d = delays_in_send_order(sends, got)
    assert np.corrcoef(d[:-1], d[1:])[0, 1] == pytest.approx(rho, abs=0.02)
    assert np.corrcoef(d[:-2], d[2:])[0, 1] < rho  # decays with the lag
    assert d.std() / MS == pytest.approx(SIGMA / math.sqrt(3), rel=0.03)
    t = (d / MS - MU) / SIGMA
    assert stats.kstest(t[::20], stats.uniform(loc=-1, scale=2).cdf).pvalue > 1e-3  # still uniform


@pytest.mark.parametrize("dist", ["normal", "pareto", "paretonormal"])
def test_table_jitter_correlation_close_to_configured(dist):
    # correlated_jitter: the uniform behind the table has lag-1 autocorrelation rho, so the delays'
    # rank autocorrelation is rho; through a non-linear table the linear one is somewhat less
    emu = Emulator(Impairment(delay_ms=MU, jitter_ms=SIGMA, delay_correlation_pct=50, distribution=dist,
                              correlated_jitter=True, limit_packets=100_000), seed=5)
    sends, got = run(emu, 40_000, period_ns=MS // 4, poll_every=50)
    _, d = delays_in_send_order(sends, got)
    assert stats.spearmanr(d[:-1], d[1:])[0] == pytest.approx(0.5, abs=0.03)
    assert np.corrcoef(d[:-1], d[1:])[0, 1] == pytest.approx(0.5, abs=0.1)
    # without it, netem's: no correlation
    emu = Emulator(Impairment(delay_ms=MU, jitter_ms=SIGMA, delay_correlation_pct=50, distribution=dist,
                              limit_packets=100_000), seed=5)
    sends, got = run(emu, 40_000, period_ns=MS // 4, poll_every=50)
    _, d = delays_in_send_order(sends, got)
    assert abs(np.corrcoef(d[:-1], d[1:])[0, 1]) < 0.02


# --------------------------------------------------------------------------- #
# ordering: jitter, rate, preserve_order, reorder
# --------------------------------------------------------------------------- #
def out_of_order(got):
    ids = [pid(p) for _, p in got]
    return sum(1 for a, b in zip(ids, ids[1:]) if b < a)


def test_jitter_reorders_without_rate_like_netem():
    emu = Emulator(Impairment(delay_ms=100, jitter_ms=20), seed=3)
    _, got = run(emu, 5000)
    assert out_of_order(got) > 500
    assert emu.stats()["delivered_out_of_order"] > 500
    assert [t for t, _ in got] == sorted(t for t, _ in got)  # released in time order


def test_rate_makes_jitter_order_preserving():
    emu = Emulator(Impairment(delay_ms=100, jitter_ms=20, rate_bps=100e6), seed=3)
    _, got = run(emu, 5000)
    assert out_of_order(got) == 0 and len(got) == 5000


def test_preserve_order_keeps_order_and_only_adds_delay():
    imp = Impairment(delay_ms=100, jitter_ms=20, preserve_order=True)
    emu = Emulator(imp, seed=3)
    sends, got = run(emu, 5000)
    assert out_of_order(got) == 0 and len(got) == 5000
    _, d = delays_in_send_order(sends, got)
    assert d.min() >= 80 * MS and d.max() < 120 * MS
    # same draws as without preserve_order: each delay is max(own sample, previous due - send)
    plain_s, plain = run(Emulator(dataclass_replace(imp, preserve_order=False), seed=3), 5000)
    _, dp = delays_in_send_order(plain_s, plain)
    assert np.all(d >= dp)
    due = np.maximum.accumulate(dp + np.array(plain_s, float))
    assert np.array_equal(d, due - np.array(sends, float))


def test_reorder_100pct_gap_5_sends_every_5th_packet_immediately():
    emu = Emulator(Impairment.from_netem("delay 10ms reorder 100% gap 5"), seed=1)
    sends, got = run(emu, 50)
    idx, d = delays_in_send_order(sends, got)
    immediate = [int(i) for i, x in zip(idx, d) if x == 0]
    assert immediate == list(range(4, 50, 5))  # the 5th, 10th, ... packet (1-based)
    assert all(x == 10 * MS for i, x in zip(idx, d) if i not in immediate)
    assert emu.stats()["reordered"] == 10


@pytest.mark.parametrize("pct,gap,expected", [(25, 1, 0.25), (50, 5, 1 / (4 + 1 / 0.5)), (10, 3, 1 / (2 + 1 / 0.1))])
def test_reorder_fraction_with_gap(pct, gap, expected):
    # with gap N: N-1 delayed packets, then each is immediate w.p. p -> fraction 1/(N-1+1/p)
    emu = Emulator(Impairment(delay_ms=10, reorder_pct=pct, reorder_gap=gap), seed=2)
    run(emu, 60_000)
    s = emu.stats()
    assert s["reordered"] / s["sent"] == pytest.approx(expected, rel=0.05)


def test_reordered_packet_overtakes_queued_ones():
    emu = Emulator(Impairment.from_netem("delay 10ms reorder 100% gap 3"), seed=1)
    for i in range(3):
        emu.send(payload(i), i * MS)
    assert [pid(p) for p in emu.poll(2 * MS)] == [2]  # the 3rd is sent at once, ahead of 0 and 1
    assert [pid(p) for p in emu.poll(20 * MS)] == [0, 1]


# --------------------------------------------------------------------------- #
# rate, cells, limit, slot
# --------------------------------------------------------------------------- #
def test_rate_serialisation_time_with_overhead_and_queueing():
    # (200 + 42 + 20) bytes * 8 / 1 Mbit/s = 2.096 ms per packet, queued back to back: the
    # payload, the UDP/IPv4/Ethernet headers netem counts, and tc's PACKETOVERHEAD
    emu = Emulator(Impairment(rate_bps=1e6, packet_overhead_bytes=20), seed=1)
    for i in range(10):
        emu.send(payload(i, 200), 0)
    got = emu.poll_timed(1 * S)
    assert [t for t, _ in got] == [(k + 1) * 2_096_000 for k in range(10)]
    # an idle link: a packet sent later only pays its own serialisation time
    emu.send(payload(99, 100), 2 * S)
    assert emu.poll_timed(3 * S)[0][0] == 2 * S + 162 * 8 * 1000


def test_rate_with_delay_queues_behind_the_last_packet():
    emu = Emulator(Impairment(delay_ms=50, rate_bps=1e6, packet_overhead_bytes=20, frame_overhead_bytes=0),
                   seed=1)
    emu.send(payload(0, 200), 0)
    emu.send(payload(1, 200), 1 * MS)
    got = emu.poll_timed(1 * S)
    # netem: due = max(last_due, now + delay) + t_ser: 51 ms < 51.76 ms, so it queues
    assert [t for t, _ in got] == [50 * MS + 1_760_000, 50 * MS + 2 * 1_760_000]
    emu.send(payload(2, 200), 2 * S)
    emu.send(payload(3, 200), 2 * S)
    got = emu.poll_timed(3 * S)
    assert [t for t, _ in got] == [2 * S + 50 * MS + 1_760_000, 2 * S + 50 * MS + 2 * 1_760_000]


def test_rate_cells():
    # ATM-like: a 200 B payload is a 242 B frame -> ceil(242/53) = 5 cells of 53 + 5 bytes = 290 bytes
    emu = Emulator(Impairment.from_netem("rate 1mbit 0 53 5"), seed=1)
    emu.send(payload(0, 200), 0)
    assert emu.poll_timed(S)[0][0] == 290 * 8 * 1000
    emu = Emulator(Impairment.from_netem("rate 1mbit 0 53 5 frame_overhead 0"), seed=1)
    emu.send(payload(0, 200), 0)
    assert emu.poll_timed(S)[0][0] == 232 * 8 * 1000  # ceil(200/53) = 4 cells


def test_queue_limit_drops_when_full():
    emu = Emulator(Impairment(delay_ms=1000, limit_packets=10), seed=1)
    for i in range(15):
        emu.send(payload(i), 0)
    s = emu.stats()
    assert (s["in_flight"], s["dropped_limit"]) == (10, 5)
    assert [pid(p) for p in emu.poll(S)] == list(range(10))


def test_overloaded_rate_fills_the_queue_then_drops():
    # 1 packet/ms of 200 B (242 B frames) into 1 Mbit/s (1.936 ms each): the queue grows to the limit
    emu = Emulator(Impairment(rate_bps=1e6, limit_packets=50), seed=1)
    run(emu, 2000, drain=False)
    s = emu.stats()
    assert s["in_flight"] >= 49 and s["dropped_limit"] > 0
    assert s["delivered"] == pytest.approx(2000 / 1.936, abs=2)


def test_slot_releases_in_bursts():
    emu = Emulator(Impairment.from_netem("slot 10ms 10ms packets 3"), seed=1)
    _, got = run(emu, 300, drain=False)
    times = [t for t, _ in got]
    per_time: dict[int, int] = {}
    for t in times:
        per_time[t] = per_time.get(t, 0) + 1
    assert max(per_time.values()) == 3
    starts = sorted(per_time)
    assert starts[0] == 10 * MS  # the first slot opens 10 ms after the first packet is due
    assert all(b - a == 10 * MS for a, b in zip(starts, starts[1:]))
    assert [pid(p) for _, p in got] == list(range(len(got)))


# --------------------------------------------------------------------------- #
# duplicate, corrupt
# --------------------------------------------------------------------------- #
def test_duplicate_rate_and_identical_copies():
    emu = Emulator(Impairment(duplicate_pct=10), seed=4)
    sends, got = run(emu, 100_000)
    s = emu.stats()
    assert s["duplicated"] / s["sent"] == pytest.approx(0.10, rel=0.03)
    assert s["delivered"] == s["sent"] + s["duplicated"]
    for _, p in got[:5000]:
        assert p == payload(pid(p))


def test_corrupt_rate_and_exactly_one_bit():
    # corrupt_mode = "payload" (ours): delivered with one payload bit flipped
    emu = Emulator(Impairment(corrupt_pct=10, corrupt_mode="payload"), seed=4)
    _, got = run(emu, 50_000, size=64)
    assert len(got) == 50_000  # no loss, no jitter: the k-th delivery is the k-th send
    flipped = 0
    positions = set()
    for k, (_, p) in enumerate(got):
        orig = np.frombuffer(payload(k, 64), np.uint8)
        diff = np.unpackbits(np.frombuffer(p, np.uint8) ^ orig)
        bits = int(diff.sum())
        assert bits in (0, 1)
        if bits:
            flipped += 1
            positions.add(int(np.flatnonzero(diff)[0]) // 8)
    s = emu.stats()
    assert flipped == s["corrupted"]
    assert s["corrupted"] / s["sent"] == pytest.approx(0.10, rel=0.04)
    assert len(positions) == 64  # any byte can be hit


# --------------------------------------------------------------------------- #
# determinism, invariants, events, speed
# --------------------------------------------------------------------------- #
EVERYTHING = ("delay 300ms 50ms 25% distribution normal loss gemodel 1% 30% reorder 5% gap 3 "
              "duplicate 1% corrupt 0.1% rate 2mbit limit 1000")


def test_same_seed_same_outputs_different_seed_different():
    imp = Impairment.from_netem(EVERYTHING)
    a = run(Emulator(imp, seed=42), 20_000)[1]
    b = run(Emulator(imp, seed=42), 20_000)[1]
    c = run(Emulator(imp, seed=43), 20_000)[1]
    assert a == b
    assert a != c


def test_event_log_replays_the_run():
    text = EVERYTHING.replace("corrupt 0.1%", "corrupt 1%")  # dropped on arrival: the ids stay readable
    emu = Emulator(Impairment.from_netem(text), seed=9, record_events=True)
    _, got = run(emu, 3000)
    ev = emu.events
    assert all(isinstance(e, Event) for e in ev)
    delivered = [(e.t_ns, e.packet_id) for e in ev if e.kind == "deliver"]
    assert delivered == [(t, pid(p) + 1) for t, p in got]
    kinds = {e.kind for e in ev}
    assert {"send", "enqueue", "deliver", "drop_loss", "duplicate", "reorder", "corrupt", "drop_corrupt"} <= kinds
    assert sum(e.kind == "drop_corrupt" for e in ev) == emu.stats()["dropped_corrupt"] > 0
    assert sum(e.kind == "send" for e in ev) == 3000
    # the same run without the log gives the same packets
    assert run(Emulator(Impairment.from_netem(text), seed=9), 3000)[1] == got


@pytest.mark.parametrize("text", [
    EVERYTHING,
    "delay 20ms 15ms distribution paretonormal reorder 20% gap 2 slot 1ms 7ms packets 2 bytes 3000",
    "delay 5ms 5ms 50% rate 1mbit 20 loss state 2% 30% 5% 10% 1%",
])
def test_lockstep_and_event_driven_polling_give_the_same_packets(text):
    """The simulator polls every 1 ms; the relay polls only at next_due_ns.  Same
    packets, same release times (only the order among equal release times may
    differ, since a relay polls before a send at the same instant)."""
    imp = Impairment.from_netem(text)
    sends = [i * MS + (i * 7919) % 500_000 for i in range(3000)]
    lock = Emulator(imp, seed=8)
    a = []
    for i, t in enumerate(sends):
        lock.send(payload(i), t)
        a.extend(lock.poll_timed(t))
    a.extend(lock.poll_timed(sends[-1] + 100 * S))
    ev = Emulator(imp, seed=8)
    b = []
    for i, t in enumerate(sends):
        while (nd := ev.next_due_ns()) is not None and nd < t:
            b.extend(ev.poll_timed(nd))
        ev.send(payload(i), t)
        while (nd := ev.next_due_ns()) is not None and nd <= t:
            b.extend(ev.poll_timed(t))
    while (nd := ev.next_due_ns()) is not None:
        b.extend(ev.poll_timed(nd))
    assert len(a) > 2000
    assert sorted(a) == sorted(b)
    sa, sb = lock.stats(), ev.stats()
    assert sa.keys() == sb.keys()
    for k in sa:  # float sums may differ in the last bit (accumulation order)
        assert sa[k] == pytest.approx(sb[k], rel=1e-12), k


imp_strategy = st.builds(
    Impairment,
    delay_ms=st.sampled_from([1.0, 5.0, 20.0]),
    jitter_ms=st.sampled_from([0.0, 3.0, 30.0]),
    delay_correlation_pct=st.sampled_from([0.0, 50.0]),
    distribution=st.sampled_from(["uniform", "normal", "pareto", "paretonormal"]),
    loss_pct=st.sampled_from([0.0, 5.0, 50.0]),
    duplicate_pct=st.sampled_from([0.0, 10.0]),
    corrupt_pct=st.sampled_from([0.0, 10.0]),
    corrupt_mode=st.sampled_from(["drop", "payload"]),
    correlated_jitter=st.booleans(),
    reorder_pct=st.sampled_from([0.0, 30.0]),
    reorder_gap=st.integers(1, 4),
    rate_bps=st.sampled_from([0.0, 1e6, 1e8]),
    slot_min_delay_ms=st.sampled_from([0.0, 2.0]),
    limit_packets=st.sampled_from([5, 1000]),
    preserve_order=st.booleans(),
)


@settings(max_examples=60, deadline=None)
@given(imp=imp_strategy, imp2=imp_strategy, seed=st.integers(0, 2**32),
       gaps=st.lists(st.integers(0, 3 * MS), min_size=1, max_size=300))
def test_conservation_and_release_order(imp, imp2, seed, gaps):
    emu = Emulator(imp, seed=seed)
    t = 0
    released = []
    for i, g in enumerate(gaps):
        if i == len(gaps) // 2:
            emu.reconfigure(imp2)  # live change half-way
        t += g
        emu.send(payload(i, 40), t)
        batch = emu.poll_timed(t)
        assert all(r <= t for r, _ in batch)
        released.extend(batch)
        nd = emu.next_due_ns()
        assert nd is None or emu.stats()["in_flight"] > 0
    released.extend(emu.poll_timed(t + 100 * S))
    assert [r for r, _ in released] == sorted(r for r, _ in released)
    s = emu.stats()
    assert s["in_flight"] == 0 and emu.next_due_ns() is None
    assert s["sent"] + s["duplicated"] == (s["delivered"] + s["dropped_loss"] + s["dropped_limit"]
                                           + s["dropped_outage"] + s["dropped_corrupt"])
    assert s["delivered"] == len(released)


def test_delay_percentiles_match_numpy_and_stats_without_them():
    from array import array

    from netem.core import delay_percentiles_ms

    rng = np.random.default_rng(3)
    for n in (1, 2, 7, 1000):
        ring = array("q", rng.integers(0, 10**9, n).tolist())
        p50, p99 = delay_percentiles_ms(ring)
        np.testing.assert_allclose((p50, p99), np.percentile(np.asarray(ring, dtype=float), [50, 99]) / 1e6,
                                   rtol=1e-12)
    assert all(np.isnan(delay_percentiles_ms(array("q"))))
    em = Emulator(Impairment(delay_ms=10.0, jitter_ms=2.0), seed=1)
    for k in range(500):
        em.send(b"x", k * 1_000_000)
        em.poll(k * 1_000_000)
    full, lean = em.stats(), em.stats(percentiles=False)
    assert np.isnan(lean["delay_ms_p99"]) and lean["delivered"] == full["delivered"] > 0
    assert (full["delay_ms_p50"], full["delay_ms_p99"]) == delay_percentiles_ms(em.delay_samples())
    assert 5.0 < full["delay_ms_p50"] < 15.0


def test_release_errors_cover_a_minute_and_match_numpy():
    from netem.relay import ReleaseErrors

    r = ReleaseErrors()
    rng = np.random.default_rng(5)
    v = rng.integers(0, 400_000, 120_000)    # 60 s of both directions at 1 kHz
    for x in v.tolist():
        r.add(x)
    s = r.snapshot().stats()
    assert s["n"] == 120_000 and s["max"] == v.max() / 1e3
    np.testing.assert_allclose((s["p50"], s["p90"], s["p99"]), np.percentile(v, [50, 90, 99]) / 1e3, rtol=1e-12)
    small = ReleaseErrors(window=4)
    for x in (10, 20, 30, 40, 1000):         # the ring keeps the last 4; max is over the run
        small.add(x)
    assert small.stats()["p50"] == pytest.approx(np.percentile([1000, 20, 30, 40], 50) / 1e3)
    assert small.stats()["max"] == 1.0 and ReleaseErrors().stats()["p99"] is None


@pytest.mark.parametrize("texts", [
    ("delay 20ms 15ms slot 2ms 9ms packets 2", "delay 20ms 15ms", "delay 5ms slot 4ms bytes 500 corrupt 5%"),
    ("delay 5ms 5ms rate 1mbit", "delay 5ms 5ms rate 1mbit slot 3ms", "delay 30ms reorder 20% duplicate 10%"),
])
def test_polling_independence_across_reconfigures(texts):
    """Slots switched on, off and changed while packets wait: the kernel's dequeue times
    depend on the send and configuration times only, not on when the caller polls."""
    imps = [Impairment.from_netem(t) for t in texts]
    sends = [i * MS + (i * 7919) % 700_000 for i in range(3000)]
    changes = {1000: 1, 2000: 2}
    lock = Emulator(imps[0], seed=4)
    a = []
    for i, t in enumerate(sends):
        if i in changes:
            lock.reconfigure(imps[changes[i]], t)
        lock.send(payload(i), t)
        a.extend(lock.poll_timed(t))
    a.extend(lock.poll_timed(sends[-1] + 100 * S))
    ev = Emulator(imps[0], seed=4)
    b = []
    for i, t in enumerate(sends):
        while (nd := ev.next_due_ns()) is not None and nd < t:
            b.extend(ev.poll_timed(nd))
        if i in changes:
            ev.reconfigure(imps[changes[i]], t)
        ev.send(payload(i), t)
    while (nd := ev.next_due_ns()) is not None:
        b.extend(ev.poll_timed(nd))
    assert len(a) > 2500 and sorted(a) == sorted(b)
    assert [r for r, _ in a] == sorted(r for r, _ in a)

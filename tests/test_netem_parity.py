"""netem.core against the kernel: one test per place where it used to differ (issue 18).

Each test holds a small, exact re-implementation of the kernel or iproute2 code it
checks (read from Linux 6.18 ``net/sched/sch_netem.c`` and iproute2 ``tc/q_netem.c``,
``lib/utils.c``, ``lib/utils_math.c``, ``netem/normal.c``), or the closed form that
code gives, and runs netem.core against it with fixed seeds.  The two use different
random streams, so the comparisons are statistical where randomness is involved,
exact where it is not.
"""
from __future__ import annotations

import heapq
import math
import struct
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from common.errors import ConfigError
from netem.core import Emulator, Impairment

MS = 1_000_000
S = 1_000_000_000
U32 = 1 << 32


def payload(i: int, size: int = 200) -> bytes:
    return struct.pack("<Q", i) + bytes((i * 7 + k) & 0xFF for k in range(size - 8))


def pid(p: bytes) -> int:
    return struct.unpack_from("<Q", p)[0]


def lockstep(emu, sends, sizes=None):
    """Send (and poll) at the given times; returns [(release_ns, payload)] after a drain."""
    got = []
    for i, t in enumerate(sends):
        emu.send(payload(i, 200 if sizes is None else sizes[i]), t)
        got.extend(emu.poll_timed(t))
    got.extend(emu.poll_timed(sends[-1] + 1000 * S))
    return got


def delays(sends, got):
    d = {pid(p): t - sends[pid(p)] for t, p in got}
    return np.array([d[i] for i in sorted(d)], dtype=float)


# --------------------------------------------------------------------------- #
# kernel reference: get_crandom, tabledist, the tables, enqueue/dequeue
# --------------------------------------------------------------------------- #
def tc_percent(pct: float) -> int:
    """tc set_percent: rint(p * UINT32_MAX)."""
    return round(pct / 100.0 * 0xFFFFFFFF)


class KCrandom:
    """get_crandom: answer = (value * (2^32 - rho) + last * rho) >> 32, rho = corr + 1."""

    def __init__(self, corr_pct: float, first: int):
        self.rho = tc_percent(corr_pct)
        self.last = first

    def __call__(self, value: int) -> int:
        if self.rho == 0:
            return value
        rho = self.rho + 1
        answer = (value * (U32 - rho) + self.last * rho) >> 32
        self.last = answer
        return answer


def c_div(a: int, b: int) -> int:
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b > 0) else -q


def k_tabledist(mu: int, sigma: int, rnd: int, table=None) -> int:
    if sigma == 0:
        return mu
    if table is None:
        return (rnd % (2 * sigma)) + mu - sigma
    t = table[rnd % len(table)]
    x = (sigma % 8192) * t
    x = x + 4096 if x >= 0 else x - 4096
    return c_div(x, 8192) + (sigma // 8192) * t + mu


def kernel_delays(n: int, mu: int, sigma: int, corr_pct: float, seed: int, table=None) -> np.ndarray:
    values = np.random.default_rng(seed).integers(0, U32, size=n + 1, dtype=np.uint64).tolist()
    crandom = KCrandom(corr_pct, values[0])
    return np.array([k_tabledist(mu, sigma, crandom(v), table) for v in values[1:]], dtype=float)


def normal_dist_table() -> list[int]:
    """iproute2 netem/normal.c, line by line."""
    table = {}
    x = -10.0
    while x < 10.05:
        table[round(16384 * (0.5 + 0.5 * math.erf(x / math.sqrt(2.0))))] = x
        x += 0.00005
    return [max(-32768, min(32767, round(table[i] * 8192))) for i in range(0, 16384, 4)]


class KernelNetem:
    """netem_enqueue / netem_dequeue (uniform jitter, rate, limit, duplicate, slot), driven
    like the kernel drives it: a dequeue after every enqueue and at every watchdog expiry."""

    def __init__(self, seed, latency=0, jitter=0, rate_Bps=0, limit=1000, duplicate_pct=0.0,
                 slot=None, header=42):
        self.rng = np.random.default_rng(seed)
        self.latency, self.jitter, self.rate, self.limit = latency, jitter, rate_Bps, limit
        self.dup = tc_percent(duplicate_pct)
        self.header = header
        self.q: list = []  # (time_to_send, seq, pid, length, enqueued_at)
        self.seq = 0
        self.wd = None
        self.slot = slot  # (min_ns, max_ns, packets, bytes)
        self.slot_next = -1  # configured before the first packet
        self.out: list = []

    def u32(self) -> int:
        return int(self.rng.integers(0, U32))

    def get_slot_next(self, now):
        lo, hi, packets, nbytes = self.slot
        self.slot_next = now + lo + (((hi - lo) * self.u32()) >> 32)
        self.packets_left = packets or (2**31 - 1)
        self.bytes_left = nbytes or (2**31 - 1)

    def enqueue(self, now, pid, length, clone=False):
        count = 2 if not clone and self.dup and self.dup >= self.u32() else 1
        if len(self.q) >= self.limit:  # the original is checked first; its clone goes with it
            return
        if count == 2:
            self.enqueue(now, pid, length, clone=True)
        delay = k_tabledist(self.latency, self.jitter, self.u32()) if self.jitter else self.latency
        base = now
        if self.rate:
            if self.q:
                last = max(e[0] for e in self.q)
                delay = max(0, delay - (last - now))
                base = last
            delay += (length + self.header) * S // self.rate
        heapq.heappush(self.q, (base + delay, self.seq, pid, length, now))
        self.seq += 1

    def dequeue(self, now):
        while self.q:
            t = self.q[0][0]
            if self.slot and self.slot_next < t:
                self.get_slot_next(now)
            if t <= now and (not self.slot or self.slot_next <= now):
                e = heapq.heappop(self.q)
                self.out.append((now, e[2], e[4]))
                if self.slot:
                    self.packets_left -= 1
                    self.bytes_left -= e[3] + self.header
                    if self.packets_left <= 0 or self.bytes_left <= 0:
                        self.get_slot_next(now)
                continue
            self.wd = max(t, self.slot_next) if self.slot else t
            return
        self.wd = None

    def run(self, sends, sizes):
        for i, (t, n) in enumerate(zip(sends, sizes)):
            while self.wd is not None and self.wd <= t:
                w, self.wd = self.wd, None
                self.dequeue(w)
            self.enqueue(t, i, n)
            self.dequeue(t)
        while self.wd is not None:
            w, self.wd = self.wd, None
            self.dequeue(w)
        return self.out


# --------------------------------------------------------------------------- #
# 1. a time with no unit
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("text", ["delay 100", "delay 10ms 100", "slot 100", "delay 10ms slot 1ms 100"])
def test_a_time_without_a_unit_is_refused_naming_both_tc_readings(text):
    # iproute2 <= 6.8: get_ticks, a bare number is microseconds; >= 6.9: get_time64, nanoseconds
    with pytest.raises(ConfigError) as exc:
        Impairment.from_netem(text)
    assert "6.8" in exc.value.reason and "microseconds" in exc.value.reason
    assert "6.9" in exc.value.reason and "nanoseconds" in exc.value.reason


# --------------------------------------------------------------------------- #
# 2. correlated jitter: the kernel's tabledist discards the correlation, not the width
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("text,dist", [("delay 100ms 10ms 50%", None), ("delay 100ms 10ms 90%", None),
                                       ("delay 100ms 10ms 50% distribution normal", "normal")])
def test_correlated_jitter_has_the_kernels_width_and_no_correlation(text, dist):
    n = 100_000
    table = normal_dist_table() if dist else None
    corr = float(text.split()[3].rstrip("%"))
    ref = kernel_delays(n, 100 * MS, 10 * MS, corr, seed=1, table=table)
    sends = [i * MS // 4 for i in range(n)]
    got = lockstep(Emulator(Impairment.from_netem(text + " limit 100000"), seed=2), sends)
    d = delays(sends, got)
    r1, r1_ref = np.corrcoef(d[:-1], d[1:])[0, 1], np.corrcoef(ref[:-1], ref[1:])[0, 1]
    print(f"{text}: std {d.std() / MS:.3f} ms (kernel {ref.std() / MS:.3f}), lag-1 {r1:.4f} (kernel {r1_ref:.4f})")
    assert d.std() == pytest.approx(ref.std(), rel=0.015)
    assert abs(r1_ref) < 0.01 and abs(r1 - r1_ref) < 0.015
    assert stats.ks_2samp(d, ref).pvalue > 1e-3


@pytest.mark.parametrize("rho", [0.25, 0.5, 0.9])
def test_correlated_jitter_extension_correlates_at_the_configured_width(rho):
    # ours: the correlated uniform keeps a uniform marginal (so the configured distribution)
    # and has lag-1 autocorrelation rho
    n = 80_000
    imp = Impairment(delay_ms=100, jitter_ms=10, delay_correlation_pct=100 * rho, correlated_jitter=True,
                     limit_packets=100_000)
    sends = [i * MS // 4 for i in range(n)]
    d = delays(sends, lockstep(Emulator(imp, seed=3), sends))
    assert np.corrcoef(d[:-1], d[1:])[0, 1] == pytest.approx(rho, abs=0.02)
    assert d.std() / MS == pytest.approx(10 / math.sqrt(3), rel=0.03)
    assert d.min() >= 90 * MS and d.max() < 110 * MS


# --------------------------------------------------------------------------- #
# 3. corrupt: the kernel flips a frame bit after the checksums; a UDP receiver drops it
# --------------------------------------------------------------------------- #
def ones_complement(data: bytes) -> int:
    if len(data) % 2:
        data += b"\0"
    s = int(np.frombuffer(data, ">u2").astype(np.int64).sum())
    while s >> 16:
        s = (s & 0xFFFF) + (s >> 16)
    return s


def udp_frame(data: bytes, dst=b"\x02\0\0\0\0\x02", src=b"\x02\0\0\0\0\x01") -> bytes:
    sip, dip = bytes([10, 0, 0, 1]), bytes([10, 0, 0, 2])
    ulen = 8 + len(data)
    ip = bytearray(struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + ulen, 1, 0, 64, 17, 0, sip, dip))
    ip[10:12] = struct.pack(">H", 0xFFFF - ones_complement(bytes(ip)))
    udp = bytearray(struct.pack(">HHHH", 7447, 7447, ulen, 0)) + data
    csum = 0xFFFF - ones_complement(sip + dip + struct.pack(">BBH", 0, 17, ulen) + bytes(udp))
    udp[6:8] = struct.pack(">H", csum or 0xFFFF)
    return dst + src + b"\x08\x00" + bytes(ip) + bytes(udp)


def udp_receive(frame: bytes, own=b"\x02\0\0\0\0\x02") -> bytes | None:
    """The receiving host: not for us, not IPv4, bad IP header or UDP checksum -> dropped."""
    if frame[:6] != own or frame[12:14] != b"\x08\x00":
        return None
    ip, udp = frame[14:34], frame[34:]
    if ones_complement(ip) != 0xFFFF:
        return None
    ulen = struct.unpack(">H", udp[4:6])[0]
    if ulen != len(udp) or struct.unpack(">H", ip[2:4])[0] != 20 + ulen:
        return None
    if ones_complement(ip[12:20] + struct.pack(">BBH", 0, 17, ulen) + udp) != 0xFFFF:
        return None
    return udp[8:]


def test_corrupt_is_what_netem_does_to_a_udp_application():
    # kernel: skb->data[rand % headlen] ^= 1 << rand % 8, after the checksums were filled in
    rng = np.random.default_rng(5)
    changed = unchanged = 0
    n_ref = 3000
    for i in range(n_ref):
        frame = bytearray(udp_frame(payload(i)))
        frame[int(rng.integers(len(frame)))] ^= 1 << int(rng.integers(8))
        got = udp_receive(bytes(frame))
        if got is not None:
            changed += got != payload(i)
            unchanged += got == payload(i)
    assert changed == 0  # every flip the application could see is caught by a checksum
    assert unchanged / n_ref < 0.04  # only a flip in the (unchecked) source MAC gets through
    # ours, by default: a corrupted packet never reaches the application
    n = 50_000
    emu = Emulator(Impairment(corrupt_pct=10), seed=4)
    got = lockstep(emu, list(range(0, n * MS, MS)))
    bad = sum(p != payload(pid(p)) for _, p in got)
    s = emu.stats()
    print(f"delivered {len(got)} of {n}, {bad} with a corrupted payload; kernel reference: {changed} changed, "
          f"{unchanged} of {n_ref} corrupted frames delivered intact")
    assert bad == 0
    assert s["corrupted"] / n == pytest.approx(0.10, rel=0.04)
    assert s["dropped_corrupt"] == s["corrupted"] == n - len(got)
    assert s["sent"] == s["delivered"] + s["dropped_corrupt"]
    # and the old behaviour on request: the packet arrives with one payload bit flipped
    emu = Emulator(Impairment(corrupt_pct=10, corrupt_mode="payload"), seed=4)
    got = lockstep(emu, list(range(0, n * MS, MS)))
    assert len(got) == n and sum(p != payload(k) for k, (_, p) in enumerate(got)) == emu.stats()["corrupted"]


# --------------------------------------------------------------------------- #
# 4. rate and slot bytes count the frame (qdisc_pkt_len), not the payload
# --------------------------------------------------------------------------- #
def test_rate_and_slot_bytes_count_the_udp_ipv4_ethernet_frame():
    # packet_time_ns: (len + packet_overhead) * NSEC_PER_SEC / rate, rate in bytes/s, len = 200 + 42
    emu = Emulator(Impairment.from_netem("rate 1mbit"), seed=1)
    for i in range(5):
        emu.send(payload(i, 200), 0)
    got = [t for t, _ in emu.poll_timed(S)]
    print("serialisation of a 200-byte payload at 1 Mbit/s:", got[0] / MS, "ms (kernel 1.936 ms)")
    assert got == [(k + 1) * 242 * S // 125_000 for k in range(5)]
    emu = Emulator(Impairment.from_netem("rate 1mbit 20"), seed=1)  # tc's PACKETOVERHEAD comes on top
    emu.send(payload(0, 200), 0)
    assert emu.poll_timed(S)[0][0] == 262 * S // 125_000
    emu = Emulator(Impairment(rate_bps=1e6, frame_overhead_bytes=0), seed=1)  # payload only, on request
    emu.send(payload(0, 200), 0)
    assert emu.poll_timed(S)[0][0] == 200 * S // 125_000
    # slot bytes: 450 bytes a slot is two 242-byte frames (the second takes it below 0)
    sends = [i * MS // 10 for i in range(60)]
    k = KernelNetem(0, slot=(10 * MS, 10 * MS, 0, 450)).run(sends, [200] * 60)
    got = lockstep(Emulator(Impairment.from_netem("slot 10ms bytes 450"), seed=1), sends)
    per_slot = np.unique([t for t, _ in got], return_counts=True)[1]
    assert set(per_slot[:-1]) == set(np.unique([t for t, *_ in k], return_counts=True)[1][:-1]) == {2}


# --------------------------------------------------------------------------- #
# 5. rate with a negative sampled delay on an empty queue
# --------------------------------------------------------------------------- #
def test_rate_keeps_a_negative_delay_on_an_empty_queue():
    # kernel: no packet in the queue -> time_to_send = now + delay + t_ser, delay in [-9, 11) ms,
    # t_ser = 1250 bytes at 1 Mbit/s = 10 ms: uniform on [1, 21) ms
    n = 20_000
    sends = [i * 50 * MS for i in range(n)]  # 50 ms apart: the queue is always empty
    emu = Emulator(Impairment.from_netem("delay 1ms 10ms rate 1mbit limit 100000"), seed=6)
    d = delays(sends, lockstep(emu, sends, [1208] * n)) / MS
    at_min = float(np.mean(d == d.min()))
    print(f"min {d.min():.3f} ms, mean {d.mean():.3f} ms, {100 * at_min:.1f} % at exactly the minimum")
    assert at_min < 0.005
    assert 1.0 <= d.min() < 1.1 and d.max() < 21.0
    assert stats.kstest(d, stats.uniform(loc=1, scale=20).cdf).pvalue > 1e-3
    k = KernelNetem(7, latency=1 * MS, jitter=10 * MS, rate_Bps=125_000).run(sends, [1208] * n)
    ref = np.array([t - s for t, _, s in k]) / MS
    assert stats.ks_2samp(d, ref).pvalue > 1e-3


# --------------------------------------------------------------------------- #
# 6. duplicate at a full queue: the original is checked first, the clone goes with it
# --------------------------------------------------------------------------- #
def test_duplicate_at_a_full_queue_matches_the_kernel():
    sends = [0, 0, 0]
    k = KernelNetem(0, latency=S, limit=3, duplicate_pct=100).run(sends, [200] * 3)
    emu = Emulator(Impairment.from_netem("delay 1s duplicate 100% limit 3"), seed=1)
    for i, t in enumerate(sends):
        emu.send(payload(i), t)
    peak = emu.stats()["in_flight"]
    got = [pid(p) for p in emu.poll(2 * S)]
    s = emu.stats()
    print("delivered", got, "kernel", [p for _, p, _ in k], "peak queue", peak)
    assert got == [p for _, p, _ in k] == [0, 0, 1, 1]
    assert peak == 4  # one over the limit, as in the kernel
    assert (s["duplicated"], s["dropped_limit"]) == (3, 2)
    assert s["sent"] + s["duplicated"] == s["delivered"] + s["dropped_limit"]
    # randomly: an overloaded rate-limited link with 30 % duplicates drops the same share as the kernel
    n = 20_000
    sends = [i * MS for i in range(n)]
    k = KernelNetem(1, rate_Bps=125_000, limit=20, duplicate_pct=30).run(sends, [200] * n)
    emu = Emulator(Impairment.from_netem("rate 1mbit duplicate 30% limit 20"), seed=2)
    got = lockstep(emu, sends)
    assert len(got) == pytest.approx(len(k), rel=0.01)


# --------------------------------------------------------------------------- #
# 7. duplicate correlation: tc only sends it along with another correlation
# --------------------------------------------------------------------------- #
def tc_sends_correlations(text: str) -> bool:
    """q_netem.c: ++present[TCA_NETEM_CORR] for a delay, random loss, reorder or corrupt
    correlation; the duplicate branch never marks it."""
    toks = text.split()
    i = 0
    present = False
    while i < len(toks):
        key = toks[i]
        nums = 0
        j = i + 1
        if key == "loss" and j < len(toks) and toks[j] == "random":
            j += 1
        while j < len(toks) and toks[j][:1].isdigit():
            nums, j = nums + 1, j + 1
        if (key == "delay" and nums >= 3) or (key in ("loss", "reorder", "corrupt") and nums >= 2):
            present = True
        i = j
    return present


@pytest.mark.parametrize("imp", [
    Impairment(duplicate_pct=50, duplicate_correlation_pct=80),
    Impairment(delay_ms=10, duplicate_pct=50, duplicate_correlation_pct=80),
    Impairment(delay_ms=10, jitter_ms=1, duplicate_pct=50, duplicate_correlation_pct=80),
    Impairment(loss_pct=1, duplicate_pct=50, duplicate_correlation_pct=80),
])
def test_duplicate_correlation_reaches_the_kernel_through_our_text(imp):
    text = imp.to_netem()
    kernel_dup_corr = imp.duplicate_correlation_pct if tc_sends_correlations(text) else 0.0
    print(repr(text), "-> kernel duplicate correlation", kernel_dup_corr)
    assert kernel_dup_corr == 80
    assert Impairment.from_netem(text) == imp
    assert Impairment.from_netem(text, tc_quirks=True) == imp


def test_tc_quirks_parse_a_lone_duplicate_correlation_as_the_kernel_gets_it():
    for text in ("duplicate 50% 80%", "delay 10ms 1ms duplicate 50% 80%", "loss 1% duplicate 50% 80%"):
        assert not tc_sends_correlations(text)
        assert Impairment.from_netem(text, tc_quirks=True).duplicate_correlation_pct == 0
        assert Impairment.from_netem(text).duplicate_correlation_pct == 80  # ours: as written
    for text in ("delay 10ms 1ms 0% duplicate 50% 80%", "corrupt 1% 5% duplicate 50% 80%",
                 "loss random 1% 0% duplicate 50% 80%"):
        assert tc_sends_correlations(text)
        assert Impairment.from_netem(text, tc_quirks=True).duplicate_correlation_pct == 80
    # and the emulator then duplicates without correlation: runs of duplicates are geometric
    emu = Emulator(Impairment.from_netem("duplicate 50% 80%", tc_quirks=True), seed=3)
    n = 40_000
    got = lockstep(emu, list(range(0, n * MS, MS)))
    ids = np.array([pid(p) for _, p in got])
    dup = np.bincount(ids, minlength=n) == 2
    runs = np.diff(np.flatnonzero(np.diff(np.r_[0, dup.astype(int), 0]) != 0))[::2]
    assert runs.mean() == pytest.approx(2.0, rel=0.04)


# --------------------------------------------------------------------------- #
# 8. the parser: tc's rules
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("text,field,value", [
    ("limit 1k", "limit_packets", 1024),  # get_size: k = 1024
    ("limit 0", "limit_packets", 0),  # accepted; the kernel then drops every packet
    ("limit 010", "limit_packets", 10),  # get_size is strtod: decimal
    ("limit 1.9", "limit_packets", 1),  # ... truncated
    ("limit 2kbit", "limit_packets", 256),
    ("delay 10ms delay 20ms", "delay_ms", 20.0),  # a repeated option: the last one wins
    ("delay 10ms 5ms delay 20ms", "jitter_ms", 5.0),  # ... field by field
    ("loss 0% loss 5%", "loss_pct", 5.0),  # a second loss is fine after a zero random loss
    ("loss 0% loss gemodel 1%", "loss_ge_p_pct", 1.0),
    ("rate 1mbit 20 -5", "cell_overhead_bytes", -5),  # overhead, cellsize and celloverhead are each optional
    ("rate 1mbit 20 -5", "packet_overhead_bytes", 20),
    ("rate 1mbit 010", "packet_overhead_bytes", 8),  # get_s32 base 0: octal
    ("rate 1mbit 0x10 53", "cell_size_bytes", 53),
    ("slot 1ms p 3 b 100", "slot_packets", 3),  # matches(): keyword prefixes
    ("slot 1ms p 3 b 100", "slot_bytes", 100),
    ("slot 1ms pack 3 bytes 1k", "slot_bytes", 1024),
    ("slot 1ms 5ms slot 2ms", "slot_max_ms", 2.0),  # a new slot resets max to min
    ("gap 0", "reorder_gap", 1),  # gap 0 alone is no gap
    ("delay 10ms reorder 5% gap 010", "reorder_gap", 8),  # get_u32 base 0
    ("d 10ms", "delay_ms", 10.0),
    ("lat 10ms", "delay_ms", 10.0),
    ("di pareto d 10ms 2ms", "distribution", "pareto"),
    ("du 5%", "duplicate_pct", 5.0),
    ("dr 5%", "loss_pct", 5.0),
    ("r 5% d 1ms", "reorder_pct", 5.0),
    ("ra 1kbit", "rate_bps", 1000.0),
    ("sl 1ms", "slot_min_delay_ms", 1.0),
    ("delay 0x10ms", "delay_ms", 16.0),  # get_time64 is strtod: hexadecimal too
    ("delay 1e1ms", "delay_ms", 10.0),
])
def test_parser_accepts_what_tc_accepts(text, field, value):
    assert getattr(Impairment.from_netem(text), field) == value


@pytest.mark.parametrize("text,needle", [
    ("seed 5", "seeds the kernel"),
    ("s 5", "seeds the kernel"),  # 's' is seed in tc, not slot
    ("delay 10ms 1ms distribution experimental", "experimental.dist"),
    ("delay 10ms 1ms distribution mine", "mine.dist"),
    ("delay 10ms 1ms distribution uniform", "no uniform.dist"),
    ("slot 1ms bytes 100 packets 3", "packets before bytes"),
    ("slot 1ms packets -5", "negative slot limit"),
    ("slot 1ms bytes 3g", "negative slot limit"),
    ("loss 1% loss 2%", "duplicate loss argument"),
    ("loss gemodel 1% loss 0%", "duplicate loss argument"),
    ("limit -1", "'limit'"),
    ("limit 5g", "'limit'"),
    ("gap 5", "gap specified without reorder"),
    ("delay 10ms reorder 5% gap -1", "'gap'"),
    ("rate 10%", "link speed"),
    ("ecn", "mark"),
    ("delay 10ms 1ms 2% 3%", "unknown option '3%'"),
])
def test_parser_refuses_naming_what_tc_does(text, needle):
    with pytest.raises(ConfigError) as exc:
        Impairment.from_netem(text)
    assert needle in exc.value.reason, exc.value.reason


# --------------------------------------------------------------------------- #
# slot anchoring: the kernel re-draws a stale slot at the next dequeue
# --------------------------------------------------------------------------- #
@pytest.mark.parametrize("period_ms,n", [(50, 20_000), (1, 40_000)])
def test_slot_opens_where_the_kernels_dequeue_opens_it(period_ms, n):
    # netem_dequeue: slot_next < head's time_to_send -> slot_next = now + U(min, max), where now is
    # the dequeue's time: right after each enqueue, and at each watchdog expiry.  A lone packet:
    # U < 10 ms -> re-drawn at its due time (10 + U'), else sent at U: mean 17.5 ms
    sends = [i * period_ms * MS for i in range(n)]
    k = KernelNetem(8, latency=10 * MS, slot=(5 * MS, 20 * MS, 0, 0)).run(sends, [200] * n)
    ref = np.array([t - s for t, _, s in k]) / MS
    emu = Emulator(Impairment.from_netem("delay 10ms slot 5ms 20ms limit 100000"), seed=9)
    d = delays(sends, lockstep(emu, sends)) / MS
    print(f"mean delay {d.mean():.2f} ms, kernel {ref.mean():.2f} ms")
    if period_ms == 50:
        assert ref.mean() == pytest.approx(17.5, abs=0.15)
    assert d.mean() == pytest.approx(ref.mean(), abs=0.15)
    assert stats.ks_2samp(d, ref).pvalue > 1e-3


# --------------------------------------------------------------------------- #
# the normal table's tail, and the jitter cap
# --------------------------------------------------------------------------- #
def test_normal_jitter_takes_the_kernels_table_values():
    table = normal_dist_table()
    installed = Path("/usr/lib/x86_64-linux-gnu/tc/normal.dist")
    for p in (Path("/usr/lib/tc/normal.dist"), Path("/usr/lib64/tc/normal.dist"), installed):
        if p.exists():  # iproute2's own file, where there is one
            data = [int(v) for line in p.read_text().splitlines() if line and line[0] != "#" for v in line.split()]
            assert data == table
    assert max(table) / 8192 == pytest.approx(3.5227, abs=1e-4) and min(table) == -32768
    mu, sigma = 100 * MS, 10 * MS
    values = {k_tabledist(mu, sigma, i, table) for i in range(4096)}
    sends = [i * MS // 4 for i in range(40_000)]
    emu = Emulator(Impairment.from_netem("delay 100ms 10ms distribution normal limit 100000"), seed=10)
    d = delays(sends, lockstep(emu, sends))
    print(f"largest normal jitter {(d.max() - mu) / sigma:.4f} sigma (kernel {max(table) / 8192:.4f})")
    assert d.max() <= max(values) and d.min() >= min(values)
    assert set(d.astype(np.int64).tolist()) <= values


def test_jitter_is_capped_at_int_max_nanoseconds():
    # netem_change: q->jitter = min_t(s64, abs(q->jitter), INT_MAX)
    sends = [i * MS for i in range(20_000)]
    emu = Emulator(Impairment.from_netem("delay 5s 3s limit 100000"), seed=11)
    d = delays(sends, lockstep(emu, sends))
    assert d.min() >= 5 * S - (2**31 - 1) and d.max() < 5 * S + (2**31 - 1)
    assert d.min() < 5 * S - 2.1 * S and d.max() > 5 * S + 2.1 * S

"""Hostile input on the receive path: common.tools.fuzz, link resynchronisation properties, and
the closed loop (lockstep) with hostile packets interleaved with the valid stream.

tests/test_packet.py and tests/test_link.py already hold the per-reason and the
"receive never raises / counts add up" properties; this file adds what they miss:
forged sequence numbers that used to wedge a link for ever, and the controller's u
under attack."""
from __future__ import annotations

import dataclasses
import random

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.tools import fuzz
from common.wire.link import Link, LinkConfig
from common.wire.packet import DECODE_REASONS, Codec, Side, StatePacket

H = 1_000_000


def test_fuzz_run_10k_counts_every_input_and_never_raises():
    r = fuzz.run(10_000, seed=1)
    assert r["exceptions"] == {} and r["non_finite_reference"] == 0 and r["internal_error"] == 0
    assert r["counts_consistent"] and r["counted"] == r["received"] == 10_000
    assert all(v > 0 for k, v in r["kinds"].items() if k != "restart"), r["kinds"]
    expected = {"accepted", "short", "long", "bad_magic", "bad_version", "bad_crc", "missing_tag",
                "unexpected_tag", "bad_tag", "non_finite", "wrong_side", "from_future", "too_old",
                "out_of_range", "duplicate", "stale", "not_bytes"}
    assert expected <= set(r["outcomes"]), set(r["outcomes"])
    # the valid stream gets through: most valid packets are accepted on every link
    for name, lane in r["lanes"].items():
        assert lane["accepted"] > 0.8 * r["kinds"]["valid"] / 3, (name, lane)
        # counters stay meaningful under attack (lost used to jump by ~2^31 on one forged seq)
        assert 0 <= lane["lost"] < 100, (name, lane)
        # only the legitimate restarts' silence (600 ms without a key) enters the safe state
        assert lane["safe_state_entries"] <= (r["kinds"]["restart"] if name != "playout_key" else 0), (name, lane)
    assert r["inputs_per_s"] > 1000


def test_fuzz_is_deterministic_for_a_seed():
    a, b = fuzz.run(3000, seed=7), fuzz.run(3000, seed=7)
    assert a["outcomes"] == b["outcomes"] and a["kinds"] == b["kinds"]


def test_fuzz_main(capsys):
    assert fuzz.main(["--n", "600", "--seed", "3"]) == 0
    assert "inputs/s" in capsys.readouterr().out


# ---------------------------------------------------------------------------- resync properties


def _stream(link: Link, start_seq: int, j0: int, t0: int, n: int, session: int, x=(0.1,) * 6):
    """Feed n valid packets; (accepted flags, next seq, next j, next t)."""
    codec = Codec(None)
    acc = []
    seq, j, t = start_seq, j0, t0
    for _ in range(n):
        acc.append(link.receive(codec.encode(StatePacket(Side.MASTER, seq, j, t, x, 0, session)), t + 3 * H))
        link.reference(t + 3 * H)
        seq, j, t = (seq + 1) & 0xFFFFFFFF, j + 1, t + H
    return acc, seq, j, t


@settings(max_examples=300, deadline=None)
@given(mode=st.sampled_from(["latest", "playout"]),
       start_seq=st.integers(0, 2**32 - 1),
       f_seq=st.integers(0, 2**32 - 1),
       f_j=st.one_of(st.integers(0, 3000), st.integers(0, 2**64 - 1)),
       f_dt_ms=st.integers(-3000, 49),
       same_session=st.booleans(), f_session=st.integers(0, 2**32 - 1),
       count=st.integers(1, 5))
def test_property_forged_packets_never_wedge_the_link(mode, start_seq, f_seq, f_j, f_dt_ms, same_session,
                                                      f_session, count):
    """A well-formed packet with any sequence number, index, time (within the skew) and
    nonce, sent a few times into a live stream: the stream is accepted again within the
    clock skew (50 ms) plus a few steps (trusted again once a detected conflict's watchdog
    period is over), and the loss counter stays sane."""
    link = Link(LinkConfig(mode=mode), 1e-3, Side.MASTER)
    session = 1234
    acc, seq, j, t = _stream(link, start_seq, 1000, 10**10, 1000, session)
    assert all(acc)
    now = t + 3 * H
    codec = Codec(None)
    for i in range(count):
        forged = StatePacket(Side.MASTER, (f_seq + i) & 0xFFFFFFFF, f_j, now + f_dt_ms * H, (0.2,) * 6, 0,
                             session if same_session else f_session)
        link.receive(codec.encode(forged), now)
    acc, *_ = _stream(link, seq, j, t, 300, session)
    assert all(acc[60:]), acc.index(False, 60)
    # stale only while a detected forgery (a conflicting copy of a sequence number) keeps the
    # stream distrusted, for the watchdog period (no key)
    now = t + 303 * H
    assert link.reference(now).stale == (now < link._distrust_until_ns)
    assert 0 <= link.lost <= 4096 + count, link.lost  # at most the sequence window
    assert link.dropped["internal_error"] == 0


def test_one_forged_far_sequence_number_used_to_drop_the_stream_for_ever():
    """Regression: same nonce, next index, sequence number 2^31 ahead: before the fix every
    later packet was 'stale' (the side stayed in its safe state until restarted)."""
    link = Link(LinkConfig(mode="latest"), 1e-3, Side.MASTER)
    acc, seq, j, t = _stream(link, 5, 0, 10**10, 100, 99)
    link.receive(Codec().encode(StatePacket(Side.MASTER, seq + 2**31 - 1, j, t, (0.0,) * 6, 0, 99)), t)
    acc, *_ = _stream(link, seq, j + 1, t + H, 2000, 99)
    assert sum(acc) >= 1990 and link.lost < 10
    assert link.safe_state_entries == 0


# ---------------------------------------------------------------------------- closed loop under attack


def _lockstep_under_attack(key: str | None, attack: bool, seed: int = 0, duration_s: float = 3.0,
                           per_step: int = 3):
    """Lockstep run (paper scenario, 20 ms delay) where each step also delivers ``per_step``
    hostile inputs to each side's link, built from the real stream; max |u| per side."""
    from common.scenario import load_scenario
    from common.tools.sim import Lockstep

    over = [f"sim.duration_s={duration_s}", 'network.m2s="delay 20ms"', 'network.s2m="delay 20ms"']
    if key:
        over.append(f'realtime.key="{key}"')
    sc = load_scenario("paper", over)
    ls = Lockstep(sc)
    rnd = random.Random(seed)
    kb = key.encode() if key else None
    peers = {Side.MASTER: fuzz.Peer(random.Random(rnd.getrandbits(64)), kb, Side.MASTER),
             Side.SLAVE: fuzz.Peer(random.Random(rnd.getrandbits(64)), kb, Side.SLAVE)}
    last = {}
    orig_send = ls._send

    def send(side, em, x_hat, safe, now_ns):
        orig_send(side, em, x_hat, safe, now_ns)
        last[side] = ls._senders[side].codec.encode(
            StatePacket(side, (ls._senders[side].seq - 1) & 0xFFFFFFFF, ls.j, now_ns, tuple(x_hat),
                        2 if safe else 0, ls._senders[side].nonce))

    ls._send = send
    # without a key, a packet with plausible forged fields (random_fields) is a forgery the
    # link cannot tell from the peer (that is the HMAC key's job): it can shift playout D;
    # with a key it is dropped as missing_tag/bad_tag like the rest
    # (fuzz.Peer signs its hostile packets with the real key, i.e. it plays a corrupted but
    # authentic sender; a stranger's packets are the untagged / wrong_key kinds)
    kinds = tuple(k for k in fuzz.HOSTILE_KINDS if k != "random_fields")
    umax = {"m": 0.0, "s": 0.0}
    safe_steps = {"m": 0, "s": 0}
    for _ in range(sc.steps):
        now = ls.j * ls.h_ns
        if attack and last:
            for side, link in ((Side.MASTER, ls.link_s), (Side.SLAVE, ls.link_m)):
                if side not in last:
                    continue
                p = peers[side]
                p.sync(last[side], now)
                for _ in range(per_step):
                    link.receive(p.make(rnd.choice(kinds)), now)
        rec_m, rec_s, safe_m, safe_s = ls.step()
        for s, rec, safe in (("m", rec_m, safe_m), ("s", rec_s, safe_s)):
            assert np.isfinite(rec.u).all() and np.isfinite(rec.chi).all()
            umax[s] = max(umax[s], float(np.abs(rec.u).max()))
            safe_steps[s] += bool(safe)
    return umax, safe_steps, ls


@pytest.mark.parametrize("key", [None, "a-shared-key-of-32-bytes-length!"])
def test_closed_loop_hostile_interleaved_u_finite_and_bounded(key):
    clean, _, ls0 = _lockstep_under_attack(key, attack=False)
    hostile, safe_steps, ls = _lockstep_under_attack(key, attack=True)
    for s in ("m", "s"):
        # hostile inputs never move the arms harder than the clean run does (+20 %)
        assert hostile[s] <= 1.2 * clean[s] + 1.0, (s, hostile, clean)
    for link in (ls.link_m, ls.link_s):
        assert link.dropped["internal_error"] == 0
        assert link.received == link.accepted + sum(link.dropped.values())
        if key:
            assert link.dropped["missing_tag"] > 0 and link.dropped["bad_tag"] > 0
    # the trajectories stay close to the clean run's
    err = max(np.abs(ls.master.arm.state().chi - ls0.master.arm.state().chi).max(),
              np.abs(ls.slave.arm.state().chi - ls0.slave.arm.state().chi).max())
    assert err < 0.01, err
    assert safe_steps["m"] == safe_steps["s"] == 0, safe_steps


def test_with_a_key_forged_plausible_packets_are_all_dropped():
    """A stranger without the key sends well-formed packets with values inside the arm's
    range (what a CRC alone would let through): every one is counted, none accepted."""
    key = b"a-shared-key-of-32-bytes-length!"
    link = Link(LinkConfig(mode="latest"), 1e-3, Side.MASTER, key)
    good = Codec(key)
    t = 10**10
    link.receive(good.encode(StatePacket(Side.MASTER, 0, 0, t, (0.1,) * 6, 0, 5)), t)
    ref0 = link.reference(t).x_d.copy()
    rnd = random.Random(0)
    for i in range(2000):
        x = tuple(rnd.uniform(-2, 2) for _ in range(6))
        pkt = StatePacket(Side.MASTER, i + 1, i + 1, t + (i + 1) * H, x, 0, 5)
        data = rnd.choice((Codec(None).encode(pkt), Codec(b"x" * 32).encode(pkt),
                           Codec(None).encode(pkt) + rnd.randbytes(16)))
        assert not link.receive(data, t + (i + 1) * H)
    assert np.array_equal(link.reference(t + 2001 * H).x_d, ref0)
    assert link.dropped["missing_tag"] + link.dropped["bad_tag"] + link.dropped["long"] == 2000
    assert link.accepted == 1
    assert set(DECODE_REASONS) >= {"missing_tag", "bad_tag"}


def test_forged_restart_with_an_ahead_sequence_number_does_not_wedge_the_stream():
    """Regression (found by the property above): same nonce, index 0, newer time and a
    sequence number 60 ahead looks like a restart; the genuine stream that follows has a
    newer index but older sequence numbers and used to be dropped as 'duplicate' when it
    reached the forged number. A newer index with an older sequence number now resyncs."""
    link = Link(LinkConfig(mode="latest"), 1e-3, Side.MASTER)
    acc, seq, j, t = _stream(link, 0, 1000, 10**10, 1000, 1234)
    now = t + 3 * H
    link.receive(Codec(None).encode(StatePacket(Side.MASTER, 1060, 0, now, (0.2,) * 6, 0, 1234)), now)
    acc, *_ = _stream(link, seq, j, t, 300, 1234)
    # the first 4 (times t .. t + 3h) are not newer than the forged one: stale; then all taken
    assert all(acc[4:]), acc.index(False, 4)

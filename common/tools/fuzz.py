"""Fuzzing the receive path: ``common.wire.packet`` decoding and ``common.wire.link.Link``.

``run(n, seed)`` feeds ``n`` inputs to three links (``latest`` without a key,
``playout`` without a key, ``playout`` with an HMAC key), round robin. Each link has
its own well-behaved peer (a 1 kHz stream of valid packets, sequence numbers starting
just below the u32 wrap) and every input is either that stream's next packet or a
hostile one built from it:

- byte-level: random bytes of any length, truncations, extensions, bit flips, random
  byte overwrites, wrong magic, wrong version;
- well-formed (CRC and tag right) but wrong: NaN/inf values, values beyond
  ``max_abs_state``, the other side, timestamps from the future and the far past,
  replays of old packets, duplicates, reordering (a held-back packet sent late),
  random sequence numbers / indices / session nonces;
- authentication: untagged packets to the keyed link, packets tagged with the wrong
  key, tagged packets to a link without a key;
- now and then a peer restart (new nonce, index from 0): legitimate (after 50 ms of
  silence with a key, 600 ms without: a new nonce waits for the watchdog then).

After every input the link's reference is taken and checked finite. The result counts
inputs by kind and outcomes by reason (``accepted`` or a drop reason, summed over the
links; every input ends in exactly one), plus ``exceptions`` (anything raised out of
``Link.receive`` or ``Link.reference``: a bug) and ``non_finite_reference`` (a NaN or
inf in X_d or X_d(j+1): a bug). Pure and deterministic for a seed, apart from the rate.

    python -m common.tools.fuzz --n 1000000 [--seed 0] [--json]
"""
from __future__ import annotations

import argparse
import json
import math
import random
import struct
import sys
import time
import zlib

from common.wire.link import Link, LinkConfig
from common.wire.packet import (
    CRC_OFFSET,
    PACKET_SIZE,
    REASONS,
    TAGGED_PACKET_SIZE,
    VERSION,
    Codec,
    Side,
    StatePacket,
)

H_NS = 1_000_000
KEY = b"fuzz-shared-key-0123456789abcdef"
WRONG_KEY = b"not-the-key-0123456789abcdef----"

# (kind, weight)
KINDS = (
    ("valid", 30), ("random_bytes", 6), ("truncate", 5), ("extend", 3), ("bit_flip", 6),
    ("byte_set", 4), ("bad_magic", 2), ("bad_version", 3), ("non_finite", 4), ("huge", 4),
    ("wrong_side", 3), ("future", 4), ("far_past", 4), ("replay", 5), ("duplicate", 4),
    ("reorder", 4), ("random_fields", 3), ("untagged", 2), ("wrong_key", 2), ("tagged", 2),
    ("restart", 0.05),
)
_NAMES = [k for k, _ in KINDS]
_CUM = []
_acc = 0.0
for _, _w in KINDS:
    _acc += _w
    _CUM.append(_acc)
del _acc, _w

# kinds that only derive from the observed stream (for Peer.sync users)
HOSTILE_KINDS = tuple(k for k in _NAMES if k not in ("valid", "restart", "reorder"))

_NONFINITE = (math.nan, math.inf, -math.inf)
# random_bytes lengths at the edges of the packet's sizes
_EDGE_SIZES = (0, 1, 4, PACKET_SIZE - 1, PACKET_SIZE, PACKET_SIZE + 1,
               TAGGED_PACKET_SIZE - 1, TAGGED_PACKET_SIZE, TAGGED_PACKET_SIZE + 1)


def _recrc(body: bytes | bytearray) -> bytes:
    body = bytes(body[:CRC_OFFSET])
    return body + struct.pack("<I", zlib.crc32(body))


class Peer:
    """A well-behaved sender plus the hostile inputs derived from it, for one link."""

    def __init__(self, rnd: random.Random, key: bytes | None, side: Side = Side.MASTER):
        self.rnd = rnd
        self.key = key
        self.codec = Codec(key)
        self.wrong = Codec(WRONG_KEY)
        self.plain = Codec(None)
        self.tagger = Codec(KEY)
        self.side = side
        self.other = side.peer
        self.session = rnd.getrandbits(32) or 1
        self.seq = (1 << 32) - rnd.randint(1, 3000)  # wraps during the run
        self.j = 0
        self.t_ns = 10_000_000_000 + rnd.randint(0, 10**9)
        self.history: list[bytes] = []   # valid packets sent, ring
        self.hist_i = 0
        self.held: bytes | None = None   # reorder: one packet held back
        self.now_ns = self.t_ns
        self.x_cur: tuple | None = None  # set by sync(): the observed stream's values

    def sync(self, data: bytes, now_ns: int) -> None:
        """Follow a real stream instead of the built-in one: ``data`` is its newest valid
        packet (hostile inputs are then built from it; use kinds in HOSTILE_KINDS)."""
        pkt = self.codec.decode(data)
        self.seq, self.j, self.t_ns, self.session = pkt.seq, pkt.sample_index, pkt.sample_time_ns, pkt.session
        self.x_cur = pkt.x
        self.now_ns = now_ns
        hist = self.history
        if len(hist) < 4096:
            hist.append(bytes(data))
        else:
            hist[self.hist_i] = bytes(data)
            self.hist_i = (self.hist_i + 1) % 4096

    def _pkt(self, **kw) -> StatePacket:
        s = self.j * 1e-3
        x = self.x_cur or (0.5 + 0.1 * math.sin(s), 0.3 + 0.1 * math.cos(s), 0.2 * math.sin(0.5 * s),
             0.1 * math.cos(s), -0.1 * math.sin(s), 0.1 * math.cos(0.5 * s))
        f = dict(side=self.side, seq=self.seq, sample_index=self.j, sample_time_ns=self.t_ns, x=x,
                 flags=0, session=self.session)
        f.update(kw)
        return StatePacket(**f)

    def _advance(self) -> bytes:
        """The stream's next valid packet (time moves on by h)."""
        data = self.codec.encode(self._pkt())
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        self.j += 1
        self.t_ns += H_NS
        self.now_ns = self.t_ns + 2 * H_NS + self.rnd.randint(0, H_NS)  # 2-3 ms on the wire
        hist = self.history
        if len(hist) < 4096:
            hist.append(data)
        else:
            hist[self.hist_i] = data
            self.hist_i = (self.hist_i + 1) % 4096
        return data

    def _encode_tweaked(self, **kw) -> bytes:
        return self.codec.encode(self._pkt(**kw))

    def make(self, kind: str) -> bytes | object:
        rnd = self.rnd
        if kind == "valid":
            if self.held is not None and rnd.random() < 0.02:
                data, self.held = self.held, None
                return data
            return self._advance()
        if kind == "restart":
            self.session = rnd.getrandbits(32) or 1
            self.j = 0
            # without a key a new nonce is taken only after the watchdog period of silence
            self.t_ns += (50 if self.key is not None else 600) * H_NS
            return self._advance()
        if kind == "reorder":
            if self.held is None:
                self.held = self._advance()
                return self._advance()
            data, self.held = self.held, None
            return data
        if kind == "random_bytes":
            r = rnd.random()
            if r < 0.02:  # not even bytes
                return rnd.choice((None, 0, 1.5, "BLT1" + "x" * 80, [1, 2, 3], object()))
            n = rnd.choice(_EDGE_SIZES) if r < 0.3 else rnd.randint(0, 200)
            return rnd.randbytes(n)
        base = self.history[-1] if self.history else self._advance()
        if kind == "truncate":
            return base[:rnd.randint(0, len(base) - 1)]
        if kind == "extend":
            return base + rnd.randbytes(rnd.randint(1, 40))
        if kind == "bit_flip":
            b = bytearray(base)
            for _ in range(rnd.choice((1, 1, 1, 2, 3, 8))):
                i = rnd.randrange(len(b) * 8)
                b[i >> 3] ^= 1 << (i & 7)
            return bytes(b)
        if kind == "byte_set":
            b = bytearray(base)
            for _ in range(rnd.randint(1, 6)):
                b[rnd.randrange(len(b))] = rnd.randrange(256)
            return bytes(b)
        if kind == "bad_magic":
            return _recrc(rnd.randbytes(4) + base[4:PACKET_SIZE])
        if kind == "bad_version":
            v = rnd.choice([x for x in range(256) if x != VERSION])
            return _recrc(base[:4] + bytes([v]) + base[5:PACKET_SIZE]) + base[PACKET_SIZE:]
        if kind == "non_finite":
            x = list(self._pkt().x)
            x[rnd.randrange(6)] = rnd.choice(_NONFINITE)
            return self._encode_tweaked(x=tuple(x))
        if kind == "huge":
            x = list(self._pkt().x)
            x[rnd.randrange(6)] = rnd.choice((1, -1)) * 10.0 ** rnd.uniform(6.1, 308)
            return self._encode_tweaked(x=tuple(x))
        if kind == "wrong_side":
            return self._encode_tweaked(side=self.other)
        if kind == "future":
            dt = rnd.choice((51 * H_NS, 10**9, 10**12, 2**62))
            return self._encode_tweaked(sample_time_ns=min(self.now_ns + dt, 2**63 - 1),
                                        sample_index=self.j + rnd.randint(0, 2**40))
        if kind == "far_past":
            t = rnd.choice((self.now_ns - 2001 * H_NS, self.now_ns - 10**12, -2**63, 0))
            return self._encode_tweaked(sample_time_ns=t, sample_index=rnd.randint(0, max(0, self.j)))
        if kind == "replay":
            return rnd.choice(self.history)
        if kind == "duplicate":
            return base
        if kind == "random_fields":
            return self._encode_tweaked(
                seq=rnd.getrandbits(32), sample_index=rnd.getrandbits(rnd.choice((8, 32, 64))),
                sample_time_ns=self.now_ns + rnd.randint(-3000 * H_NS, 60 * H_NS),
                session=rnd.choice((self.session, rnd.getrandbits(32))), flags=rnd.getrandbits(16))
        if kind == "untagged":
            return self.plain.encode(self._pkt())
        if kind == "wrong_key":
            return self.wrong.encode(self._pkt())
        if kind == "tagged":
            return self.tagger.encode(self._pkt())
        raise ValueError(kind)


def _lanes(seed: int) -> list[tuple[str, Link, Peer]]:
    rnd = random.Random(seed)
    out = []
    for name, mode, key in (("latest", "latest", None), ("playout", "playout", None),
                            ("playout_key", "playout", KEY)):
        link = Link(LinkConfig(mode=mode), H_NS / 1e9, Side.MASTER, key)
        out.append((name, link, Peer(random.Random(rnd.getrandbits(64)), key)))
    return out


def run(n: int, seed: int = 0) -> dict:
    """Fuzz ``n`` inputs; counts by kind and by outcome, and the rate (inputs/s)."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 0:
        raise ValueError(f"n must be an integer >= 0, got {n!r}")
    rnd = random.Random(seed)
    lanes = _lanes(seed)
    kinds = {k: 0 for k in _NAMES}
    exceptions: dict[str, int] = {}
    non_finite_ref = 0
    choose = rnd.choices
    names, cum = _NAMES, _CUM
    isfinite = math.isfinite
    nl = len(lanes)
    t0 = time.perf_counter()
    for i in range(n):
        _, link, peer = lanes[i % nl]
        kind = choose(names, cum_weights=cum)[0]
        kinds[kind] += 1
        data = peer.make(kind)
        now = peer.now_ns
        try:
            link.receive(data, now)
            ref = link.reference(now)
        except Exception as exc:  # a bug: receive/reference must never raise
            name = type(exc).__name__
            exceptions[name] = exceptions.get(name, 0) + 1
            continue
        xd, xn = ref.x_d, ref.x_d_next
        if not (isfinite(xd[0]) and isfinite(xd[1]) and isfinite(xd[2]) and isfinite(xd[3])
                and isfinite(xd[4]) and isfinite(xd[5]) and isfinite(xn[0]) and isfinite(xn[1])
                and isfinite(xn[2]) and isfinite(xn[3]) and isfinite(xn[4]) and isfinite(xn[5])):
            non_finite_ref += 1
    dt = time.perf_counter() - t0
    outcomes = {"accepted": 0, **{r: 0 for r in REASONS}}
    per_lane = {}
    consistent = True
    received = 0
    for name, link, _ in lanes:
        outcomes["accepted"] += link.accepted
        for r, c in link.dropped.items():
            outcomes[r] += c
        consistent &= link.received == link.accepted + sum(link.dropped.values())
        received += link.received
        st = link.stats()
        per_lane[name] = {"received": st["received"], "accepted": st["accepted"], "lost": st["lost"],
                          "reordered": st["reordered"], "peer_restarts": st["peer_restarts"],
                          "safe_state_entries": st["safe_state_entries"],
                          "dropped": {r: c for r, c in st["dropped"].items() if c}}
    return {
        "n": n, "seed": seed, "seconds": dt, "inputs_per_s": n / dt if dt > 0 else float("inf"),
        "kinds": kinds,
        "outcomes": {k: v for k, v in outcomes.items() if v},
        "received": received,
        "counted": sum(outcomes.values()),
        "counts_consistent": bool(consistent and received + sum(exceptions.values()) == n),
        "exceptions": exceptions,
        "non_finite_reference": non_finite_ref,
        "internal_error": outcomes["internal_error"],
        "lanes": per_lane,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m common.tools.fuzz", description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=100_000, help="inputs (default 100000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    args = p.parse_args(argv)
    if args.n < 0:
        p.error("--n must be >= 0")
    r = run(args.n, args.seed)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        print(f"fuzz: {r['n']} inputs in {r['seconds']:.2f} s = {r['inputs_per_s']:.0f} inputs/s (seed {r['seed']})")
        print("  outcomes: " + ", ".join(f"{k} {v}" for k, v in sorted(r["outcomes"].items(), key=lambda kv: -kv[1])))
        print(f"  exceptions {sum(r['exceptions'].values())} {r['exceptions'] or ''}, non-finite references "
              f"{r['non_finite_reference']}, internal errors {r['internal_error']}, counts consistent "
              f"{r['counts_consistent']}")
    bad = r["exceptions"] or r["non_finite_reference"] or r["internal_error"] or not r["counts_consistent"]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

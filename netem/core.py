"""Pure, seeded network-emulator core: Linux ``sch_netem`` semantics, no I/O.

Nothing here reads a clock, opens a socket or starts a thread.  Time is an
integer number of nanoseconds passed in by the caller (``now_ns``), so the same
:class:`Emulator` object runs under the offline lockstep simulator (virtual
clock, ``send`` + ``poll`` every 1 ms step) and under the real-time Zenoh relay
(``send`` on arrival, ``poll`` at :meth:`Emulator.next_due_ns`).  All randomness
comes from one ``numpy.random.Generator`` seeded explicitly: the same seed and
the same sequence of calls give identical outputs.

What a packet goes through (order as in ``netem_enqueue``)
---------------------------------------------------------
1. **duplicate** -- with ``duplicate_pct`` (correlated draw) one extra copy is
   made.  As in netem the copy is enqueued *first*, through the whole pipeline
   again with duplication disabled (its own loss draw, corruption draw, limit
   check, reorder/gap counting and delay); it is cloned before the original
   is corrupted.
2. **loss** -- one of netem's three generators:

   * ``random``: lost iff ``p >= get_crandom()`` (correlated uniform, below);
   * ``state`` (GI 4-state Markov, ``loss state p13 p31 p32 p23 p14``):
     states 1 = TX in gap, 2 = TX in burst, 3 = lost in burst, 4 = isolated
     loss.  1->4 w.p. p14, 1->3 w.p. p13, 3->2 p32, 3->1 p31, 2->3 p23, 4->1
     always; the packet is lost iff the *new* state is 3 or 4 (``loss_4state``).
     tc defaults: p31 = 100 - p13, p32 = 0, p23 = 100, p14 = 0 (``state p13``
     alone is Bernoulli).
   * ``gemodel`` (Gilbert-Elliott, ``loss gemodel p r 1-h 1-k``): in the
     state the chain is in, first a transition draw (good->bad w.p. p,
     bad->good w.p. r), then a loss draw with the loss probability of the
     state the packet *found* (1-k in good, 1-h in bad) (``loss_gilb_ell``).
     tc defaults: r = 100 - p, 1-h = 100, 1-k = 0 (``gemodel p`` alone is
     Bernoulli).  Stationary loss = (r(1-k) + p(1-h)) / (p + r).

   A packet that is both duplicated and lost is sent once (netem's count).
3. **corrupt** -- with ``corrupt_pct`` (correlated draw) one random bit of one
   random byte is flipped (``skb->data[rand % len] ^= 1 << rand % 8``).
4. **limit** -- if ``limit_packets`` packets are already queued, dropped.
5. **reorder** -- with ``reorder_pct`` > 0 and gap N (tc sets N = 1 when only
   a percentage is given): once N-1 packets have been delayed since the last
   reordered one, each further packet is, with probability ``reorder_pct``
   (correlated), sent *immediately* (put at the head of the queue, ahead of
   everything delayed); the others get the normal delay.  So ``reorder 100%
   gap 5`` sends every 5th packet at once.  Reordering therefore needs a delay
   (tc refuses it without one; so does :class:`Impairment`).
6. **delay** -- ``delay_ms`` +- ``jitter_ms`` drawn by ``tabledist``:

   * correlation (``get_crandom``): ``u_n = (1-rho) v_n + rho u_{n-1}`` with
     fresh uniform ``v_n`` and rho = correlation/100.  This is an AR(1) of the
     uniform: lag-1 autocorrelation rho, mean 1/2, but the variance shrinks by
     (1-rho)/(1+rho) -- a correlated netem jitter is *narrower* than the
     configured one, and a correlated ``random`` loss drops *less* than its
     percentage unless p = 50 %.  We reproduce that on purpose.
   * ``uniform`` (netem without ``distribution``): ``mu - sigma + u*2sigma``,
     i.e. uniform on [delay - jitter, delay + jitter); std = jitter/sqrt(3).
   * ``normal``/``pareto``/``paretonormal``: ``mu + sigma * Q(u)`` where Q is
     the inverse CDF that iproute2's ``.dist`` tables discretise (see
     :func:`quantile`): normal = Phi^-1; pareto = (4/3)((1-u)^(-1/3) - 1.5)
     (Pareto with a = 3, x_m = 1, centred and scaled by 4/3); paretonormal =
     0.25 Phi^-1(u) + 0.75 pareto(u) -- both at the *same* u, as the table is
     built, not an independent sum.  All clipped to the s16 table range
     [-4, 32767/8192] sigma, as the tables are.  Pareto's clip at ~4 sigma
     leaves 1.1 % of samples exactly at mu + 3.99988 sigma.
   * Negative delays (jitter > delay) mean "send now": we clamp the due time
     to the send time (netem puts them in the past, dequeued at once).
7. **rate** (``rate_bps`` > 0): serialisation time
   ``(len + packet_overhead_bytes) * 8e9 / rate_bps`` ns (with ``cell_size`` the
   length is first rounded up to whole cells of ``cell_size +
   cell_overhead``), and each packet queues behind the last queued one:
   ``due = max(last_due, now + delay) + t_ser`` -- exactly netem's "last packet
   in queue is reference point".
8. **tfifo** -- packets leave in ``time_to_send`` order (ties FIFO).  This is
   netem's best-known surprise: **jitter reorders packets** (a packet with a
   small sample overtakes one with a large sample) **unless rate is set**
   (rate makes due times monotonic).  ``preserve_order=True`` (ours, not
   netem) gives order-preserving jitter: ``due = max(sampled, last due)``.
9. **slot** (``slot_min_delay_ms`` > 0): releases happen in slots: a slot
   opens ``uniform(min, max)`` after the head packet becomes due (or after the
   previous slot ran out of its ``slot_packets``/``slot_bytes`` budget), and
   everything due is released at the slot time until the budget is used up.

Deviations from netem, on purpose (all documented in the report too)
-------------------------------------------------------------------
* Correlated delay: the kernel maps the correlated 32-bit value with
  ``rnd % (2*sigma)`` (uniform) or ``table[rnd % 4096]``, which keeps only the
  low bits and so all but destroys the correlation it just built (a known
  netem defect).  We map the correlated uniform through the inverse CDF
  (``mu - sigma + 2 sigma u`` / ``Q(u)``), which is what netem's definition
  intends: the configured correlation is the lag-1 autocorrelation of the
  uniform driving the delay.
* Distributions are sampled from the continuous inverse CDF (linear
  interpolation in a 65536-cell table) rather than netem's 4096-entry s16
  tables, same definitions and clipping.
* The PRNG is numpy's PCG64, not the kernel's prandom; the order of draws
  follows netem, so the statistics match, not the individual numbers.
* Slot: netem re-anchors the next slot whenever its dequeue runs (which
  depends on when the kernel happens to call it); we anchor at the head
  packet's due time, as the kernel watchdog does, so results do not depend on
  how often the caller polls.  The first packet after (re)configuration waits
  for a slot too.  Slot distributions (``slot distribution ...``) are not
  supported.
* ``reconfigure`` keeps the loss-model state (when the model kind is the
  same), the correlation memories and the reorder counter, so a timeline ramp
  evaluated every millisecond does not reset the Markov chains (``tc qdisc
  change`` would reset them).
* ``ecn`` and ``loss trace`` are not supported (no IP header here).
* Measured delays in :meth:`Emulator.stats` are release time minus send
  time in the emulator's own (virtual) time, i.e. independent of how late the
  caller polls.

Polling independence
--------------------
The lockstep simulator polls every millisecond, the relay only at
:meth:`Emulator.next_due_ns`; both get the same packets at the same release
times (tested).  For that: packets already past their release time do not
count against ``limit_packets`` even if not yet polled (the kernel would have
dequeued them), slot delays come from their own random stream, and a slot is
anchored at the head packet's due time, not at the poll time.  Only the order
among packets released at the very same nanosecond may differ.  A reordered
("immediate") packet leaves at its send time, ahead of every queued packet
not yet due at that time (netem's head-of-queue insert).
"""
from __future__ import annotations

import dataclasses
import heapq
import math
import re
from array import array
from collections import deque
from dataclasses import dataclass
from itertools import count as _count
from typing import Any, Literal, NamedTuple

import numpy as np

from common.errors import ConfigError

Distribution = Literal["uniform", "normal", "pareto", "paretonormal"]
LossModel = Literal["random", "state", "gemodel"]

NETEM_DIST_SCALE = 8192
_TABLE_MIN = -32768 / NETEM_DIST_SCALE  # s16 table clipping, in units of sigma
_TABLE_MAX = 32767 / NETEM_DIST_SCALE

_PCT_FIELDS = (
    "delay_correlation_pct", "loss_pct", "loss_correlation_pct",
    "loss_p13_pct", "loss_p31_pct", "loss_p32_pct", "loss_p23_pct", "loss_p14_pct",
    "loss_ge_p_pct", "loss_ge_r_pct", "loss_ge_1_h_pct", "loss_ge_1_k_pct",
    "duplicate_pct", "duplicate_correlation_pct", "corrupt_pct", "corrupt_correlation_pct",
    "reorder_pct", "reorder_correlation_pct",
)


# --------------------------------------------------------------------------- #
# Impairment (configuration of one direction)
# --------------------------------------------------------------------------- #
@dataclass
class Impairment:
    """One direction's impairment; the defaults are a perfect link.

    Field names carry their units.  Percentages are 0..100.  ``None`` in the
    optional loss parameters means "tc's default" (see the module docstring).
    Build from TOML with ``common.dataclass_io.from_dict(Impairment, table)``,
    from tc syntax with :meth:`from_netem`, or from either with
    :func:`impairment_from_toml`.
    """

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    delay_correlation_pct: float = 0.0
    distribution: Distribution = "uniform"
    loss_model: LossModel = "random"
    # loss random PCT [CORR]
    loss_pct: float = 0.0
    loss_correlation_pct: float = 0.0
    # loss state p13 [p31 [p32 [p23 [p14]]]]
    loss_p13_pct: float = 0.0
    loss_p31_pct: float | None = None  # default 100 - p13
    loss_p32_pct: float = 0.0
    loss_p23_pct: float = 100.0
    loss_p14_pct: float = 0.0
    # loss gemodel p [r [1-h [1-k]]]
    loss_ge_p_pct: float = 0.0
    loss_ge_r_pct: float | None = None  # default 100 - p
    loss_ge_1_h_pct: float = 100.0  # loss probability in the bad state
    loss_ge_1_k_pct: float = 0.0  # loss probability in the good state
    duplicate_pct: float = 0.0
    duplicate_correlation_pct: float = 0.0
    corrupt_pct: float = 0.0
    corrupt_correlation_pct: float = 0.0
    reorder_pct: float = 0.0
    reorder_correlation_pct: float = 0.0
    reorder_gap: int = 1
    rate_bps: float = 0.0  # 0 = unlimited
    packet_overhead_bytes: int = 0
    cell_size_bytes: int = 0
    cell_overhead_bytes: int = 0
    slot_min_delay_ms: float = 0.0  # 0 = no slotting
    slot_max_delay_ms: float | None = None  # default = min
    slot_packets: int = 0  # 0 = unlimited
    slot_bytes: int = 0  # 0 = unlimited
    limit_packets: int = 1000
    preserve_order: bool = False  # ours, beyond netem: jitter never reorders

    # ---- validation ------------------------------------------------------
    def __post_init__(self) -> None:
        def num(name: str) -> float:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(name, f"must be a number, got {v!r}")
            if not math.isfinite(v):
                raise ConfigError(name, f"must be finite, got {v!r}")
            return float(v)

        def integer(name: str, lo: int | None = None) -> int:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(name, f"must be an integer, got {v!r}")
            if lo is not None and v < lo:
                raise ConfigError(name, f"must be >= {lo}, got {v}")
            return v

        for name in ("delay_ms", "jitter_ms", "rate_bps", "slot_min_delay_ms"):
            if num(name) < 0:
                raise ConfigError(name, f"must be >= 0, got {getattr(self, name)!r}")
        for name in _PCT_FIELDS:
            if getattr(self, name) is None:
                continue
            v = num(name)
            if not 0.0 <= v <= 100.0:
                raise ConfigError(name, f"must be a percentage in [0, 100], got {v!r}")
        if self.slot_max_delay_ms is not None:
            if num("slot_max_delay_ms") < self.slot_min_delay_ms:
                raise ConfigError("slot_max_delay_ms", "must be >= slot_min_delay_ms")
        if self.distribution not in ("uniform", "normal", "pareto", "paretonormal"):
            raise ConfigError(
                "distribution",
                f"must be one of 'uniform', 'normal', 'pareto', 'paretonormal', got {self.distribution!r}",
            )
        if self.loss_model not in ("random", "state", "gemodel"):
            raise ConfigError("loss_model", f"must be one of 'random', 'state', 'gemodel', got {self.loss_model!r}")
        if not isinstance(self.preserve_order, bool):
            raise ConfigError("preserve_order", f"must be true or false, got {self.preserve_order!r}")
        integer("reorder_gap", 1)
        integer("packet_overhead_bytes")
        integer("cell_size_bytes", 0)
        integer("cell_overhead_bytes")
        integer("slot_packets", 0)
        integer("slot_bytes", 0)
        integer("limit_packets", 1)
        if self.cell_size_bytes and self.cell_size_bytes + self.cell_overhead_bytes <= 0:
            raise ConfigError("cell_overhead_bytes", "cell_size_bytes + cell_overhead_bytes must be > 0")
        if self.reorder_pct > 0 and self.delay_ms == 0:
            raise ConfigError("reorder_pct", "reordering needs a delay: set delay_ms > 0 (as tc-netem requires)")
        # parameters of a loss model that is not selected are a mistake, not a no-op
        defaults = _DEFAULTS
        groups = {
            "random": ("loss_pct", "loss_correlation_pct"),
            "state": ("loss_p13_pct", "loss_p31_pct", "loss_p32_pct", "loss_p23_pct", "loss_p14_pct"),
            "gemodel": ("loss_ge_p_pct", "loss_ge_r_pct", "loss_ge_1_h_pct", "loss_ge_1_k_pct"),
        }
        for model, names in groups.items():
            if model == self.loss_model:
                continue
            for name in names:
                if getattr(self, name) != defaults[name]:
                    raise ConfigError(name, f"only applies to loss_model = '{model}' (loss_model is '{self.loss_model}')")
        if self.loss_model == "state":
            if self.loss_p13_pct + self.loss_p14_pct > 100.0:
                raise ConfigError("loss_p14_pct", "loss_p13_pct + loss_p14_pct must be <= 100")
            if self.p31_pct + self.loss_p32_pct > 100.0:
                raise ConfigError("loss_p32_pct", "loss_p31_pct + loss_p32_pct must be <= 100")

    # ---- resolved defaults ----------------------------------------------
    @property
    def p31_pct(self) -> float:
        return 100.0 - self.loss_p13_pct if self.loss_p31_pct is None else self.loss_p31_pct

    @property
    def ge_r_pct(self) -> float:
        return 100.0 - self.loss_ge_p_pct if self.loss_ge_r_pct is None else self.loss_ge_r_pct

    @property
    def slot_max_ms(self) -> float:
        return self.slot_min_delay_ms if self.slot_max_delay_ms is None else self.slot_max_delay_ms

    def resolved(self) -> "Impairment":
        """Same impairment with every ``None`` default filled in (for comparisons)."""
        return dataclasses.replace(
            self,
            loss_p31_pct=self.p31_pct if self.loss_model == "state" else None,
            loss_ge_r_pct=self.ge_r_pct if self.loss_model == "gemodel" else None,
            slot_max_delay_ms=self.slot_max_ms if self.slot_min_delay_ms > 0 else None,
        )

    def loss_rate(self) -> float:
        """Stationary loss probability (0..1) of the configured loss model
        (exact for ``state``/``gemodel``/uncorrelated ``random``)."""
        if self.loss_model == "random":
            return self.loss_pct / 100.0
        if self.loss_model == "gemodel":
            p, r = self.loss_ge_p_pct / 100.0, self.ge_r_pct / 100.0
            lb, lg = self.loss_ge_1_h_pct / 100.0, self.loss_ge_1_k_pct / 100.0
            if p + r == 0:
                return lg
            return (r * lg + p * lb) / (p + r)
        pi = _four_state_stationary(self)
        return float(pi[2] + pi[3])

    # ---- tc syntax ---------------------------------------------------------
    @classmethod
    def from_netem(cls, text: str) -> "Impairment":
        """Parse Linux ``tc qdisc ... netem`` option text (see module docstring)."""
        return _parse_netem(text)

    def to_netem(self) -> str:
        """tc-netem option text for this impairment (``from_netem`` round-trips it).

        ``preserve_order`` is our extension and is emitted as a trailing
        ``preserve_order`` keyword, which tc itself would not accept.
        """
        return _format_netem(self)


_DEFAULTS = {f.name: f.default for f in dataclasses.fields(Impairment)}


def _four_state_stationary(imp: Impairment) -> np.ndarray:
    p13, p31, p32 = imp.loss_p13_pct / 100, imp.p31_pct / 100, imp.loss_p32_pct / 100
    p23, p14 = imp.loss_p23_pct / 100, imp.loss_p14_pct / 100
    P = np.array([
        [1 - p13 - p14, 0.0, p13, p14],
        [0.0, 1 - p23, p23, 0.0],
        [p31, p32, 1 - p31 - p32, 0.0],
        [1.0, 0.0, 0.0, 0.0],
    ])
    A = np.vstack([P.T - np.eye(4), np.ones(4)])
    b = np.zeros(5)
    b[-1] = 1.0
    pi, *_ = np.linalg.lstsq(A, b, rcond=None)
    return pi


def impairment_from_toml(value: "str | dict | Impairment") -> Impairment:
    """Impairment from a TOML value: a tc-netem string, or a table of fields,
    or a table ``{netem = "delay ...", <field> = ...}`` (text, then overrides)."""
    from common.dataclass_io import from_dict

    if isinstance(value, Impairment):
        return value
    if isinstance(value, str):
        return Impairment.from_netem(value)
    if isinstance(value, dict):
        if "netem" in value:
            text = value["netem"]
            if not isinstance(text, str):
                raise ConfigError("netem", f"must be a string of tc-netem options, got {text!r}")
            base = Impairment.from_netem(text)
            rest = {k: v for k, v in value.items() if k != "netem"}
            if not rest:
                return base
            unknown = [k for k in rest if k not in _DEFAULTS]
            if unknown:
                raise ConfigError(unknown[0], f"unknown key (known: netem, {', '.join(sorted(_DEFAULTS))})")
            merged = {f.name: getattr(base, f.name) for f in dataclasses.fields(Impairment)}
            merged.update(rest)
            return from_dict(Impairment, merged)
        return from_dict(Impairment, value)
    raise ConfigError("netem", f"must be a tc-netem string or a table, got {type(value).__name__}")


# --------------------------------------------------------------------------- #
# tc-netem text
# --------------------------------------------------------------------------- #
_TIME_UNITS = {  # -> milliseconds
    "s": 1e3, "sec": 1e3, "secs": 1e3,
    "ms": 1.0, "msec": 1.0, "msecs": 1.0,
    "us": 1e-3, "usec": 1e-3, "usecs": 1e-3, "": 1e-3,  # tc: a bare number is microseconds
    "ns": 1e-6, "nsec": 1e-6, "nsecs": 1e-6,
}
_RATE_UNITS = {  # -> bits per second (tc get_rate64; matched case-insensitively)
    "bit": 1, "kibit": 1024, "kbit": 1000, "mibit": 1024**2, "mbit": 1000**2,
    "gibit": 1024**3, "gbit": 1000**3, "tibit": 1024**4, "tbit": 1000**4,
    "bps": 8, "kibps": 8 * 1024, "kbps": 8000, "mibps": 8 * 1024**2, "mbps": 8 * 1000**2,
    "gibps": 8 * 1024**3, "gbps": 8 * 1000**3, "tibps": 8 * 1024**4, "tbps": 8 * 1000**4,
    "": 1,  # tc: a bare number is bits per second
}
_SIZE_UNITS = {"": 1, "b": 1, "k": 1024, "kb": 1024, "m": 1024**2, "mb": 1024**2, "g": 1024**3, "gb": 1024**3}
_NUM_RE = re.compile(r"^([+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?)(.*)$")


class _Tokens:
    def __init__(self, text: str):
        self.toks = text.split()
        self.i = 0

    def more(self) -> bool:
        return self.i < len(self.toks)

    def next_is_number(self) -> bool:  # tc NEXT_IS_NUMBER: next token starts with a digit
        return self.more() and self.toks[self.i][:1].isdigit()

    def next_is_signed_number(self) -> bool:
        return self.more() and (self.toks[self.i][:1].isdigit() or self.toks[self.i][:1] == "-")

    def take(self, what: str) -> str:
        if not self.more():
            raise ConfigError("netem", f"'{what}' needs a value, got end of text")
        tok = self.toks[self.i]
        self.i += 1
        return tok


def _split_num(tok: str, what: str, kind: str) -> tuple[float, str]:
    m = _NUM_RE.match(tok)
    if not m:
        raise ConfigError("netem", f"'{what}': expected {kind}, got {tok!r}")
    return float(m.group(1)), m.group(2)


def _time_ms(tok: str, what: str) -> float:
    v, unit = _split_num(tok, what, "a time like 300ms, 500us or 1s")
    if unit.lower() not in _TIME_UNITS:
        raise ConfigError("netem", f"'{what}': unknown time unit {unit!r} in {tok!r} (use s, ms, us, ns)")
    if v < 0:
        raise ConfigError("netem", f"'{what}': time must be >= 0, got {tok!r}")
    return v * _TIME_UNITS[unit.lower()]


def _pct(tok: str, what: str) -> float:
    v, unit = _split_num(tok, what, "a percentage like 5%")
    if unit not in ("", "%"):
        raise ConfigError("netem", f"'{what}': expected a percentage like 5%, got {tok!r}")
    if not 0.0 <= v <= 100.0:
        raise ConfigError("netem", f"'{what}': percentage must be in [0, 100], got {tok!r}")
    return v


def _rate_bps(tok: str, what: str) -> float:
    if tok.endswith("%"):
        raise ConfigError("netem", f"'{what}': a rate in percent of the device speed is not supported, got {tok!r}")
    v, unit = _split_num(tok, what, "a rate like 2mbit, 500kbit or 1MBps")
    if unit.lower() not in _RATE_UNITS:
        raise ConfigError("netem", f"'{what}': unknown rate unit {unit!r} in {tok!r} (use bit, kbit, mbit, gbit, bps, kbps, ...)")
    if v < 0:
        raise ConfigError("netem", f"'{what}': rate must be >= 0, got {tok!r}")
    return v * _RATE_UNITS[unit.lower()]


def _int(tok: str, what: str, signed: bool = False) -> int:
    try:
        v = int(tok, 0)
    except ValueError:
        raise ConfigError("netem", f"'{what}': expected an integer, got {tok!r}") from None
    if v < 0 and not signed:
        raise ConfigError("netem", f"'{what}': must be >= 0, got {tok!r}")
    return v


def _size(tok: str, what: str) -> int:
    v, unit = _split_num(tok, what, "a size like 1500 or 64kb")
    if unit.lower() not in _SIZE_UNITS or v < 0:
        raise ConfigError("netem", f"'{what}': expected a size like 1500 or 64kb, got {tok!r}")
    return int(round(v * _SIZE_UNITS[unit.lower()]))


_KEYWORDS = ("limit", "delay", "latency", "distribution", "loss", "drop", "duplicate", "corrupt",
             "reorder", "gap", "rate", "slot", "preserve_order", "ecn")


def _keyword(tok: str) -> str | None:
    """tc's ``matches()``: a keyword may be abbreviated to any non-empty prefix."""
    if tok == "preserve_order":
        return tok
    for kw in _KEYWORDS:
        if kw != "preserve_order" and kw.startswith(tok) and tok:
            return kw
    return None


def _parse_netem(text: str) -> Impairment:
    if not isinstance(text, str):
        raise ConfigError("netem", f"must be a string of tc-netem options, got {type(text).__name__}")
    t = _Tokens(text)
    kw: dict[str, Any] = {}
    seen: set[str] = set()
    dist_given = False
    while t.more():
        raw = t.take("option")
        key = _keyword(raw)
        if key is None:
            raise ConfigError("netem", f"unknown option {raw!r} (expected one of: limit, delay, distribution, loss, duplicate, corrupt, reorder, gap, rate, slot)")
        if key == "latency":
            key = "delay"
        if key == "drop":
            key = "loss"
        if key in seen:
            raise ConfigError("netem", f"option '{key}' given twice")
        seen.add(key)
        if key == "limit":
            kw["limit_packets"] = _int(t.take("limit"), "limit")
            if kw["limit_packets"] < 1:
                raise ConfigError("netem", "'limit': must be >= 1")
        elif key == "delay":
            kw["delay_ms"] = _time_ms(t.take("delay"), "delay")
            if t.next_is_number():
                kw["jitter_ms"] = _time_ms(t.take("delay jitter"), "delay jitter")
                if t.next_is_number():
                    kw["delay_correlation_pct"] = _pct(t.take("delay correlation"), "delay correlation")
        elif key == "distribution":
            name = t.take("distribution")
            if name not in ("uniform", "normal", "pareto", "paretonormal"):
                raise ConfigError("netem", f"'distribution': unknown table {name!r} (normal, pareto, paretonormal)")
            kw["distribution"] = name
            dist_given = name != "uniform"
        elif key == "loss":
            model = t.take("loss")
            if model[:1].isdigit():
                model, t.i = "random", t.i - 1
            if model == "random":
                kw["loss_model"] = "random"
                kw["loss_pct"] = _pct(t.take("loss random"), "loss random")
                if t.next_is_number():
                    kw["loss_correlation_pct"] = _pct(t.take("loss correlation"), "loss correlation")
            elif model == "state":
                kw["loss_model"] = "state"
                names = ("loss_p13_pct", "loss_p31_pct", "loss_p32_pct", "loss_p23_pct", "loss_p14_pct")
                labels = ("p13", "p31", "p32", "p23", "p14")
                kw[names[0]] = _pct(t.take("loss state p13"), "loss state p13")
                for name, label in zip(names[1:], labels[1:]):
                    if not t.next_is_number():
                        break
                    kw[name] = _pct(t.take(f"loss state {label}"), f"loss state {label}")
            elif model == "gemodel":
                kw["loss_model"] = "gemodel"
                names = ("loss_ge_p_pct", "loss_ge_r_pct", "loss_ge_1_h_pct", "loss_ge_1_k_pct")
                labels = ("p", "r", "1-h", "1-k")
                kw[names[0]] = _pct(t.take("loss gemodel p"), "loss gemodel p")
                for name, label in zip(names[1:], labels[1:]):
                    if not t.next_is_number():
                        break
                    kw[name] = _pct(t.take(f"loss gemodel {label}"), f"loss gemodel {label}")
            else:
                raise ConfigError("netem", f"'loss': unknown loss model {model!r} (random, state, gemodel; trace is not supported)")
        elif key in ("duplicate", "corrupt", "reorder"):
            kw[f"{key}_pct"] = _pct(t.take(key), key)
            if t.next_is_number():
                kw[f"{key}_correlation_pct"] = _pct(t.take(f"{key} correlation"), f"{key} correlation")
        elif key == "gap":
            kw["reorder_gap"] = _int(t.take("gap"), "gap")
        elif key == "rate":
            kw["rate_bps"] = _rate_bps(t.take("rate"), "rate")
            if t.next_is_signed_number():
                kw["packet_overhead_bytes"] = _int(t.take("rate packetoverhead"), "rate packetoverhead", signed=True)
                if t.next_is_number():
                    kw["cell_size_bytes"] = _int(t.take("rate cellsize"), "rate cellsize")
                    if t.next_is_signed_number():
                        kw["cell_overhead_bytes"] = _int(t.take("rate celloverhead"), "rate celloverhead", signed=True)
        elif key == "slot":
            if not t.next_is_number():
                nxt = t.toks[t.i] if t.more() else "end of text"
                raise ConfigError("netem", f"'slot': expected MIN_DELAY [MAX_DELAY] (slot distribution is not supported), got {nxt!r}")
            kw["slot_min_delay_ms"] = _time_ms(t.take("slot min_delay"), "slot min_delay")
            if t.next_is_number():
                kw["slot_max_delay_ms"] = _time_ms(t.take("slot max_delay"), "slot max_delay")
                if kw["slot_max_delay_ms"] < kw["slot_min_delay_ms"]:
                    raise ConfigError("netem", "'slot max_delay': must be >= min_delay")
            for _ in range(2):
                if t.more() and t.toks[t.i] in ("packets", "bytes"):
                    which = t.take("slot")
                    if which == "packets":
                        kw["slot_packets"] = _int(t.take("slot packets"), "slot packets")
                    else:
                        kw["slot_bytes"] = _size(t.take("slot bytes"), "slot bytes")
        elif key == "preserve_order":
            kw["preserve_order"] = True
        elif key == "ecn":
            raise ConfigError("netem", "'ecn' is not supported (there is no IP header to mark)")
    # tc's cross-checks
    if kw.get("reorder_pct", 0.0) > 0:
        if kw.get("delay_ms", 0.0) == 0:
            raise ConfigError("netem", "'reorder': reordering not possible without specifying some delay")
        if kw.get("reorder_gap", 1) == 0:
            kw["reorder_gap"] = 1
    elif "reorder_gap" in kw:
        raise ConfigError("netem", "'gap': gap specified without reorder probability")
    if dist_given and (kw.get("delay_ms", 0.0) == 0 or kw.get("jitter_ms", 0.0) == 0):
        raise ConfigError("netem", "'distribution': distribution specified but no latency and jitter values")
    try:
        return Impairment(**kw)
    except ConfigError as exc:
        raise ConfigError("netem", f"{exc.field}: {exc.reason}") from None


def _fmt(x: float) -> str:
    """Shortest exact text for a float (repr), without a useless '.0'."""
    s = repr(float(x))
    if s.endswith(".0"):
        s = s[:-2]
    return s


def _fmt_rate(bps: float) -> str:
    for unit, scale in (("gbit", 1e9), ("mbit", 1e6), ("kbit", 1e3)):
        v = bps / scale
        if v >= 1 and v == int(v) and int(v) * scale == bps:
            return f"{int(v)}{unit}"
    return f"{_fmt(bps)}bit"


def _format_netem(imp: Impairment) -> str:
    out: list[str] = []
    if imp.delay_ms or imp.jitter_ms or imp.delay_correlation_pct:
        out += ["delay", f"{_fmt(imp.delay_ms)}ms"]
        if imp.jitter_ms or imp.delay_correlation_pct:
            out.append(f"{_fmt(imp.jitter_ms)}ms")
            if imp.delay_correlation_pct:
                out.append(f"{_fmt(imp.delay_correlation_pct)}%")
    if imp.distribution != "uniform":
        out += ["distribution", imp.distribution]
    if imp.loss_model == "random":
        if imp.loss_pct or imp.loss_correlation_pct:
            out += ["loss", "random", f"{_fmt(imp.loss_pct)}%"]
            if imp.loss_correlation_pct:
                out.append(f"{_fmt(imp.loss_correlation_pct)}%")
    elif imp.loss_model == "state":
        vals = [imp.loss_p13_pct, imp.loss_p31_pct, imp.loss_p32_pct, imp.loss_p23_pct, imp.loss_p14_pct]
        dflt = [None, None, 0.0, 100.0, 0.0]
        n = len(vals)
        while n > 1 and vals[n - 1] == dflt[n - 1]:
            n -= 1
        vals[1] = imp.p31_pct if vals[1] is None else vals[1]
        out += ["loss", "state"] + [f"{_fmt(v)}%" for v in vals[:n]]
    else:
        vals = [imp.loss_ge_p_pct, imp.loss_ge_r_pct, imp.loss_ge_1_h_pct, imp.loss_ge_1_k_pct]
        dflt = [None, None, 100.0, 0.0]
        n = len(vals)
        while n > 1 and vals[n - 1] == dflt[n - 1]:
            n -= 1
        vals[1] = imp.ge_r_pct if vals[1] is None else vals[1]
        out += ["loss", "gemodel"] + [f"{_fmt(v)}%" for v in vals[:n]]
    for key in ("duplicate", "corrupt", "reorder"):
        p, c = getattr(imp, f"{key}_pct"), getattr(imp, f"{key}_correlation_pct")
        if p or c:
            out += [key, f"{_fmt(p)}%"]
            if c:
                out.append(f"{_fmt(c)}%")
    if imp.reorder_gap != 1:
        out += ["gap", str(imp.reorder_gap)]
    if imp.rate_bps:
        out += ["rate", _fmt_rate(imp.rate_bps)]
        if imp.packet_overhead_bytes or imp.cell_size_bytes or imp.cell_overhead_bytes:
            out.append(str(imp.packet_overhead_bytes))
            if imp.cell_size_bytes or imp.cell_overhead_bytes:
                out.append(str(imp.cell_size_bytes))
                if imp.cell_overhead_bytes:
                    out.append(str(imp.cell_overhead_bytes))
    if imp.slot_min_delay_ms or imp.slot_max_delay_ms:
        out += ["slot", f"{_fmt(imp.slot_min_delay_ms)}ms"]
        if imp.slot_max_delay_ms is not None:
            out.append(f"{_fmt(imp.slot_max_delay_ms)}ms")
        if imp.slot_packets:
            out += ["packets", str(imp.slot_packets)]
        if imp.slot_bytes:
            out += ["bytes", str(imp.slot_bytes)]
    out += ["limit", str(imp.limit_packets)]
    if imp.preserve_order:
        out.append("preserve_order")
    return " ".join(out)


# --------------------------------------------------------------------------- #
# Delay distributions (inverse CDFs of iproute2's tables)
# --------------------------------------------------------------------------- #
def _pareto_q(u: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        q = (4.0 / 3.0) * (np.power(1.0 - u, -1.0 / 3.0) - 1.5)
    return np.minimum(q, _TABLE_MAX)


def quantile(distribution: str, u: "np.ndarray | float") -> np.ndarray:
    """Inverse CDF Q(u) in units of sigma, as netem's tables define it.

    normal: Phi^-1(u); pareto: (4/3)((1-u)^(-1/3) - 1.5) (a = 3); paretonormal:
    0.25 Phi^-1(u) + 0.75 pareto(u) at the same u; uniform: 2u - 1.  The table
    distributions are clipped to the s16 table range [-4, 32767/8192].
    """
    from scipy.special import ndtri

    u = np.asarray(u, dtype=float)
    if distribution == "uniform":
        return 2.0 * u - 1.0
    if distribution == "normal":
        q = ndtri(u)
    elif distribution == "pareto":
        q = _pareto_q(u)
    elif distribution == "paretonormal":
        q = 0.25 * np.clip(ndtri(u), _TABLE_MIN, _TABLE_MAX) + 0.75 * _pareto_q(u)
    else:
        raise ValueError(distribution)
    return np.clip(q, _TABLE_MIN, _TABLE_MAX)


_TABLE_N = 65536
_TABLES: dict[str, list[float]] = {}


def _table(distribution: str) -> list[float]:
    tab = _TABLES.get(distribution)
    if tab is None:
        tab = quantile(distribution, np.arange(_TABLE_N + 1) / _TABLE_N).tolist()
        _TABLES[distribution] = tab
    return tab


# --------------------------------------------------------------------------- #
# Emulator
# --------------------------------------------------------------------------- #
class Event(NamedTuple):
    """One entry of the optional event log.

    kind: send, duplicate, corrupt, reorder (sent immediately), enqueue,
    drop_loss, drop_limit, drop_outage, deliver.  ``packet_id`` is the number
    of the ``send`` call (1-based); a duplicate's two copies share it.
    ``due_ns`` is the scheduled release time (enqueue, deliver) or -1.
    """

    t_ns: int
    kind: str
    packet_id: int
    due_ns: int
    size: int


_U_BLOCK = 4096
_DELAY_RING = 65536


def ring_quantiles(ring, qs=(0.50, 0.99), n: int | None = None) -> list[float]:
    """Quantiles of the first ``n`` (default: all) entries of an int64 buffer (array('q'))
    with numpy's linear interpolation; NaN each if none. One sort, which numpy runs
    without the GIL."""
    n = len(ring) if n is None else n
    if n == 0:
        return [float("nan")] * len(qs)
    a = np.sort(np.frombuffer(ring, dtype=np.int64, count=n))
    out = []
    for q in qs:
        pos = q * (n - 1)
        lo = int(pos)
        hi = min(lo + 1, n - 1)
        v_lo = float(a[lo])
        out.append(v_lo + (float(a[hi]) - v_lo) * (pos - lo))
    return out


def delay_percentiles_ms(ring_ns) -> tuple[float, float]:
    """(p50, p99) in ms of an int64 buffer of delays in ns (NaN if empty)."""
    p50, p99 = ring_quantiles(ring_ns)
    return p50 / 1e6, p99 / 1e6
_COR_DELAY, _COR_LOSS, _COR_DUP, _COR_CORRUPT, _COR_REORDER = range(5)


class Emulator:
    """One direction of the link: ``send`` packets in, ``poll`` them out.

    Pure and deterministic: no clock, no I/O; ``now_ns`` must not decrease
    between calls.  See the module docstring for the semantics.
    """

    def __init__(self, impairment: Impairment, seed: int, record_events: bool = False):
        if not isinstance(impairment, Impairment):
            raise TypeError("impairment must be an Impairment")
        # two independent streams: the send path (netem's draws, in netem's order)
        # and the release path (slot delays), so that how often the caller polls
        # never changes which random numbers the packets get
        send_ss, slot_ss = np.random.SeedSequence(seed).spawn(2)
        self._rng = np.random.Generator(np.random.PCG64(send_ss))
        self._slot_rng = np.random.Generator(np.random.PCG64(slot_ss))
        self._ubuf: list[float] = []
        self._ui = 0
        self._seq = _count()
        self._fifo: deque = deque()  # entries in due order (the common case)
        self._heap: list = []  # entries inserted out of order (jitter)
        self._immediate: deque = deque()  # reordered packets: released first (netem's head queue)
        self._ready: list[tuple[int, bytes]] = []  # released early (see _make_room), not yet polled
        self._last_rel = -(1 << 62)  # release times never go backwards
        self._last_due = -1  # largest due time ever put in the tfifo
        self._cor_last = [self._u() for _ in range(5)]  # netem init_crandom: random start
        self._counter = 0  # reorder gap counter
        self._clg_state = 1
        self._slot_next: int | None = None
        self._slot_packets_left = 0
        self._slot_bytes_left = 0
        self.outages: list[tuple[int, int]] = []  # [start_ns, end_ns): link down
        self._record_events = bool(record_events)
        self.events: list[Event] = []
        # counters
        self._sent = 0
        self._delivered = 0
        self._dropped_loss = 0
        self._dropped_limit = 0
        self._dropped_outage = 0
        self._duplicated = 0
        self._corrupted = 0
        self._reordered = 0
        self._out_of_order = 0
        self._max_pid_delivered = 0
        self._d_n = 0
        self._d_mean = 0.0
        self._d_m2 = 0.0
        self._d_min: int | None = None
        self._d_max: int | None = None
        self._ring = array("q")  # int64: numpy reads it in place (a list costs 3x)
        self._ring_i = 0
        self._burst = 0
        self._bursts_n = 0
        self._bursts_sum = 0
        self._bursts_max = 0
        self.impairment = impairment
        self._apply(impairment, first=True)

    # ---- configuration ----------------------------------------------------
    def reconfigure(self, impairment: Impairment) -> None:
        """Live change.  Queued packets keep their due times; loss-model state,
        correlation memories and the reorder counter carry over."""
        if not isinstance(impairment, Impairment):
            raise TypeError("impairment must be an Impairment")
        old = self.impairment
        self.impairment = impairment
        self._apply(impairment, first=False, old=old)

    def _apply(self, imp: Impairment, first: bool, old: Impairment | None = None) -> None:
        self._mu = int(round(imp.delay_ms * 1e6))
        self._sigma = int(round(imp.jitter_ms * 1e6))
        self._rho_delay = imp.delay_correlation_pct / 100.0
        self._dist = imp.distribution
        self._tab = _table(imp.distribution) if imp.distribution != "uniform" and self._sigma else None
        self._loss_model = imp.loss_model
        self._loss_p = imp.loss_pct / 100.0
        self._rho_loss = imp.loss_correlation_pct / 100.0
        if imp.loss_model == "state":
            self._a1, self._a2, self._a3 = imp.loss_p13_pct / 100, imp.p31_pct / 100, imp.loss_p32_pct / 100
            self._a4, self._a5 = imp.loss_p14_pct / 100, imp.loss_p23_pct / 100
            self._has_loss = self._a1 > 0 or self._a4 > 0
        elif imp.loss_model == "gemodel":
            self._a1, self._a2 = imp.loss_ge_p_pct / 100, imp.ge_r_pct / 100
            self._a3, self._a4 = imp.loss_ge_1_h_pct / 100, imp.loss_ge_1_k_pct / 100
            self._has_loss = self._a4 > 0 or (self._a1 > 0 and self._a3 > 0)
        else:
            self._has_loss = self._loss_p > 0
        if old is None or old.loss_model != imp.loss_model:
            self._clg_state = 1
        self._dup_p = imp.duplicate_pct / 100.0
        self._rho_dup = imp.duplicate_correlation_pct / 100.0
        self._corrupt_p = imp.corrupt_pct / 100.0
        self._rho_corrupt = imp.corrupt_correlation_pct / 100.0
        self._reorder_p = imp.reorder_pct / 100.0
        self._rho_reorder = imp.reorder_correlation_pct / 100.0
        self._gap = imp.reorder_gap if imp.reorder_pct > 0 else 0
        self._rate = imp.rate_bps
        self._overhead = imp.packet_overhead_bytes
        self._cell = imp.cell_size_bytes
        self._cell_oh = imp.cell_overhead_bytes
        self._limit = imp.limit_packets
        self._preserve = imp.preserve_order
        self._slot = imp.slot_min_delay_ms > 0 or (imp.slot_max_delay_ms or 0) > 0
        self._slot_min = int(round(imp.slot_min_delay_ms * 1e6))
        self._slot_max = int(round(imp.slot_max_ms * 1e6))
        self._slot_max_packets = imp.slot_packets or (1 << 62)
        self._slot_max_bytes = imp.slot_bytes or (1 << 62)
        if old is None or (old.slot_min_delay_ms, old.slot_max_ms, old.slot_packets, old.slot_bytes) != (
            imp.slot_min_delay_ms, imp.slot_max_ms, imp.slot_packets, imp.slot_bytes
        ):
            self._slot_next = None
            self._slot_packets_left = self._slot_max_packets
            self._slot_bytes_left = self._slot_max_bytes
        self._refresh_fast()

    @property
    def record_events(self) -> bool:
        """Append an :class:`Event` to ``events`` for every step of every packet."""
        return self._record_events

    @record_events.setter
    def record_events(self, on: bool) -> None:
        self._record_events = bool(on)
        self._refresh_fast()

    def _refresh_fast(self) -> None:
        self._simple = not (
            self._sigma or self._has_loss or self._dup_p or self._corrupt_p or self._gap
            or self._rate or self._slot or self.outages or self.record_events
        )
        self._simple_poll = not (self._slot or self.outages or self.record_events)

    def set_outages(self, windows: list[tuple[int, int]]) -> None:
        """Link-down windows [start_ns, end_ns): packets sent in a window and
        packets whose release time falls in one are dropped (``dropped_outage``)."""
        self.outages = sorted((int(a), int(b)) for a, b in windows)
        self._refresh_fast()

    # ---- randomness ------------------------------------------------------
    def _u(self) -> float:
        i = self._ui
        buf = self._ubuf
        if i >= len(buf):
            buf = self._ubuf = self._rng.random(_U_BLOCK).tolist()
            i = 0
        self._ui = i + 1
        return buf[i]

    def _crandom(self, rho: float, key: int) -> float:
        """netem get_crandom: u_n = (1 - rho) v_n + rho u_{n-1}."""
        v = self._u()
        if rho == 0.0:
            return v
        a = (1.0 - rho) * v + rho * self._cor_last[key]
        self._cor_last[key] = a
        return a

    def _loss_event(self) -> bool:
        model = self._loss_model
        if model == "random":
            p = self._loss_p
            return p > 0.0 and p >= self._crandom(self._rho_loss, _COR_LOSS)
        if model == "gemodel":  # loss_gilb_ell
            if self._clg_state == 1:
                if self._u() < self._a1:
                    self._clg_state = 2
                return self._u() < self._a4  # 1-k: loss in the good state
            if self._u() < self._a2:
                self._clg_state = 1
            return self._u() < self._a3  # 1-h: loss in the bad state
        # loss_4state
        rnd = self._u()
        st = self._clg_state
        if st == 1:
            if rnd < self._a4:
                self._clg_state = 4
                return True
            if rnd < self._a1 + self._a4:
                self._clg_state = 3
                return True
            return False
        if st == 2:
            if rnd < self._a5:
                self._clg_state = 3
                return True
            return False
        if st == 3:
            if rnd < self._a3:
                self._clg_state = 2
                return False
            if rnd < self._a2 + self._a3:
                self._clg_state = 1
                return False
            return True
        self._clg_state = 1  # state 4
        return False

    def _delay_sample(self) -> int:
        sigma = self._sigma
        if sigma == 0:
            return self._mu
        u = self._crandom(self._rho_delay, _COR_DELAY)
        tab = self._tab
        if tab is None:  # uniform on [mu - sigma, mu + sigma)
            return self._mu - sigma + int(u * 2 * sigma)
        x = u * _TABLE_N
        k = int(x)
        if k >= _TABLE_N:
            k = _TABLE_N - 1
        t0 = tab[k]
        q = t0 + (tab[k + 1] - t0) * (x - k)
        return self._mu + int(round(sigma * q))

    def _packet_time_ns(self, size: int) -> int:
        length = size + self._overhead
        if self._cell:
            cells = -(-length // self._cell)
            length = cells * (self._cell + self._cell_oh)
        if length <= 0:
            return 0
        return int(length * 8_000_000_000 // self._rate)

    # ---- the data path -----------------------------------------------------
    def _queued(self) -> int:
        return len(self._fifo) + len(self._heap) + len(self._immediate)

    def send(self, payload: bytes, now_ns: int) -> None:
        """Offer one packet at ``now_ns``; it may be dropped, duplicated, corrupted."""
        self._sent += 1
        pid = self._sent
        if self._simple:
            if self._burst:
                self._end_burst()
            fifo = self._fifo
            if len(fifo) + len(self._heap) + len(self._immediate) >= self._limit and not self._make_room(now_ns):
                self._dropped_limit += 1
                return
            due = now_ns + self._mu
            entry = (due, next(self._seq), payload, pid, now_ns)
            if not fifo or due >= fifo[-1][0]:
                fifo.append(entry)
            else:
                heapq.heappush(self._heap, entry)
            if due > self._last_due:
                self._last_due = due
            return
        rec = self.record_events
        if rec:
            self.events.append(Event(now_ns, "send", pid, -1, len(payload)))
        if self.outages and self._in_outage(now_ns):
            self._dropped_outage += 1
            if rec:
                self.events.append(Event(now_ns, "drop_outage", pid, -1, len(payload)))
            return
        lost = self._enqueue(payload, now_ns, pid, True)
        if lost:
            self._burst += 1
        elif self._burst:
            self._end_burst()

    def _end_burst(self) -> None:
        b = self._burst
        self._bursts_n += 1
        self._bursts_sum += b
        if b > self._bursts_max:
            self._bursts_max = b
        self._burst = 0

    def _in_outage(self, t: int) -> bool:
        for a, b in self.outages:
            if a <= t < b:
                return True
            if a > t:
                break
        return False

    def _enqueue(self, payload: bytes, now: int, pid: int, allow_dup: bool) -> bool:
        """netem_enqueue for one copy; returns True if the copy was lost (loss model)."""
        rec = self.record_events
        count = 1
        if allow_dup and self._dup_p > 0.0 and self._dup_p >= self._crandom(self._rho_dup, _COR_DUP):
            count += 1
        if self._has_loss and self._loss_event():
            count -= 1
        if count == 0:
            self._dropped_loss += 1
            if rec:
                self.events.append(Event(now, "drop_loss", pid, -1, len(payload)))
            return True
        if count > 1:
            self._duplicated += 1
            if rec:
                self.events.append(Event(now, "duplicate", pid, -1, len(payload)))
            self._enqueue(payload, now, pid, False)  # the clone goes first, as in netem
        if self._corrupt_p > 0.0 and self._corrupt_p >= self._crandom(self._rho_corrupt, _COR_CORRUPT):
            if payload:
                buf = bytearray(payload)
                buf[int(self._u() * len(buf))] ^= 1 << int(self._u() * 8)
                payload = bytes(buf)
                self._corrupted += 1
                if rec:
                    self.events.append(Event(now, "corrupt", pid, -1, len(payload)))
        if self._queued() >= self._limit and not self._make_room(now):
            self._dropped_limit += 1
            if rec:
                self.events.append(Event(now, "drop_limit", pid, -1, len(payload)))
            return False
        gap = self._gap
        if gap == 0 or self._counter < gap - 1 or self._reorder_p < self._crandom(self._rho_reorder, _COR_REORDER):
            delay = self._delay_sample()
            if self._rate:
                if (self._fifo or self._heap) and self._last_due > now:
                    last = self._last_due
                    delay -= last - now
                    if delay < 0:
                        delay = 0
                    base = last
                else:
                    base = now
                    if delay < 0:
                        delay = 0
                due = base + delay + self._packet_time_ns(len(payload))
            else:
                due = now + delay if delay > 0 else now
            if self._preserve and due < self._last_due and (self._fifo or self._heap):
                due = self._last_due
            self._counter += 1
            entry = (due, next(self._seq), payload, pid, now)
            fifo = self._fifo
            if not fifo or due >= fifo[-1][0]:
                fifo.append(entry)
            else:
                heapq.heappush(self._heap, entry)
            if due > self._last_due:
                self._last_due = due
            if rec:
                self.events.append(Event(now, "enqueue", pid, due, len(payload)))
        else:
            self._counter = 0
            self._reordered += 1
            self._immediate.appendleft((now, next(self._seq), payload, pid, now))
            if rec:
                self.events.append(Event(now, "reorder", pid, now, len(payload)))
        return False

    def _make_room(self, now: int) -> bool:
        """The queue is full at ``now``: packets whose release time is already
        past have left the link even if the caller has not polled them yet
        (the kernel dequeues them at their due time), so release them into
        ``_ready`` and check again.  This keeps the limit independent of how
        often the caller polls."""
        self._ready.extend(self._release(now - 1))
        return self._queued() < self._limit

    def _peek(self):
        fifo, heap = self._fifo, self._heap
        if heap:
            if fifo and fifo[0] < heap[0]:
                return fifo
            return heap
        return fifo if fifo else None

    def _slot_delay(self) -> int:
        lo, hi = self._slot_min, self._slot_max
        if hi <= lo:
            return lo
        return lo + int(self._slot_rng.random() * (hi - lo))

    def poll(self, now_ns: int) -> list[bytes]:
        """Every packet due at or before ``now_ns``, in release order."""
        fifo = self._fifo
        if self._ready:
            return [p for _, p in self._take_ready(now_ns)]
        if self._simple_poll and not self._heap and not self._immediate:
            # fast path: one ordered queue, no slots/outages/events
            if not fifo or fifo[0][0] > now_ns:
                return []
            e = fifo.popleft()
            t_rel = e[0] if e[0] > self._last_rel else self._last_rel
            self._last_rel = t_rel
            self._account(e, t_rel)
            if not fifo or fifo[0][0] > now_ns:
                return [e[2]]  # one packet per poll: the common lockstep case
            out = [e[2]]
            pop = fifo.popleft
            while fifo and fifo[0][0] <= now_ns:
                e = pop()
                out.append(e[2])
                t_rel = e[0] if e[0] > self._last_rel else self._last_rel
                self._last_rel = t_rel
                self._account(e, t_rel)
            return out
        return [p for _, p in self._release(now_ns)]

    def poll_timed(self, now_ns: int) -> list[tuple[int, bytes]]:
        """Like :meth:`poll` but each packet with its emulated release time (ns)."""
        if self._ready:
            return self._take_ready(now_ns)
        return self._release(now_ns)

    def _take_ready(self, now: int) -> list[tuple[int, bytes]]:
        out = self._ready
        self._ready = []
        out.extend(self._release(now))
        return out

    def _account(self, e, t_rel: int) -> None:
        self._delivered += 1
        d = t_rel - e[4]
        n = self._d_n = self._d_n + 1
        delta = d - self._d_mean
        self._d_mean += delta / n
        self._d_m2 += delta * (d - self._d_mean)
        if self._d_min is None or d < self._d_min:
            self._d_min = d
        if self._d_max is None or d > self._d_max:
            self._d_max = d
        ring = self._ring
        if len(ring) < _DELAY_RING:
            ring.append(d)
        else:
            ring[self._ring_i] = d
            self._ring_i = (self._ring_i + 1) % _DELAY_RING
        pid = e[3]
        if pid < self._max_pid_delivered:
            self._out_of_order += 1
        else:
            self._max_pid_delivered = pid

    def _release(self, now: int) -> list[tuple[int, bytes]]:
        out: list[tuple[int, bytes]] = []
        rec = self.record_events
        outages = self.outages
        imm = self._immediate
        while True:
            # the tfifo head and its release time (anchoring a slot if one is due)
            q = self._peek()
            t_rel = None
            if q is not None:
                due = q[0][0]
                if self._slot:
                    if self._slot_next is None or self._slot_next < due:
                        if due <= now:
                            self._slot_next = due + self._slot_delay()  # slot opens after the head is due
                            self._slot_packets_left = self._slot_max_packets
                            self._slot_bytes_left = self._slot_max_bytes
                    if self._slot_next is not None and self._slot_next >= due:
                        t_rel = self._slot_next
                elif due <= now:
                    t_rel = due
                if t_rel is not None and t_rel > now:
                    t_rel = None
            if imm and (t_rel is None or imm[0][0] <= t_rel):
                # a reordered packet: out at its send time, ahead of anything not yet due then
                e = imm.popleft()
                t_rel = e[0]
            elif t_rel is None:
                break
            else:
                e = q.popleft() if q is self._fifo else heapq.heappop(q)
                if self._slot:
                    self._slot_packets_left -= 1
                    self._slot_bytes_left -= len(e[2])
                    if self._slot_packets_left <= 0 or self._slot_bytes_left <= 0:
                        self._slot_next = t_rel + self._slot_delay()
                        self._slot_packets_left = self._slot_max_packets
                        self._slot_bytes_left = self._slot_max_bytes
            if t_rel < self._last_rel:
                # only after a reconfigure (e.g. slots switched off while a
                # packet waited for one): release no earlier than what went before
                t_rel = self._last_rel
            self._last_rel = t_rel
            if outages and self._in_outage(t_rel):
                self._dropped_outage += 1
                if rec:
                    self.events.append(Event(t_rel, "drop_outage", e[3], t_rel, len(e[2])))
                continue
            self._account(e, t_rel)
            if rec:
                self.events.append(Event(t_rel, "deliver", e[3], t_rel, len(e[2])))
            out.append((t_rel, e[2]))
        return out

    def next_due_ns(self) -> int | None:
        """Earliest time at which :meth:`poll` may release something (None: empty).

        With slots, polling at this time may release nothing and move the
        answer to the slot time (the kernel's watchdog behaves the same way)."""
        if self._ready:
            return self._ready[0][0]
        if self._immediate:
            return self._immediate[0][0]
        q = self._peek()
        if q is None:
            return None
        due = q[0][0]
        if self._slot and self._slot_next is not None and self._slot_next > due:
            return self._slot_next
        return due

    @property
    def in_flight(self) -> int:
        return self._queued()

    # ---- statistics ----------------------------------------------------------
    def delay_samples(self) -> array:
        """A copy of the ring of the last delivered packets' delays (ns), for
        ``delay_percentiles_ms`` away from a lock (``stats(percentiles=False)``)."""
        return array("q", self._ring)

    def stats(self, percentiles: bool = True) -> dict:
        """Counters and measured delays (``percentiles=False``: p50/p99 left NaN).

        ``sent`` counts ``send`` calls; duplicates add to ``duplicated``, so
        ``sent + duplicated == delivered + dropped_loss + dropped_limit +
        dropped_outage + in_flight``.  ``reordered`` counts netem reorder
        events (sent immediately); ``delivered_out_of_order`` counts
        deliveries of a packet older than one already delivered (jitter,
        reorder).  Delay percentiles use the last 65536 delivered packets; the
        mean/std/min/max use all of them.  Loss bursts are runs of consecutive
        ``send`` calls dropped by the loss model (the running one included).
        """
        p50, p99 = delay_percentiles_ms(self._ring) if percentiles else (float("nan"), float("nan"))
        n = self._d_n
        bursts_n, bursts_sum, bursts_max = self._bursts_n, self._bursts_sum, self._bursts_max
        if self._burst:
            bursts_n += 1
            bursts_sum += self._burst
            bursts_max = max(bursts_max, self._burst)
        return {
            "sent": self._sent,
            "delivered": self._delivered,
            "dropped_loss": self._dropped_loss,
            "dropped_limit": self._dropped_limit,
            "dropped_outage": self._dropped_outage,
            "duplicated": self._duplicated,
            "corrupted": self._corrupted,
            "reordered": self._reordered,
            "delivered_out_of_order": self._out_of_order,
            "in_flight": self._queued(),
            "loss_rate": self._dropped_loss / self._sent if self._sent else 0.0,
            "delay_ms_mean": self._d_mean / 1e6 if n else float("nan"),
            "delay_ms_std": math.sqrt(self._d_m2 / (n - 1)) / 1e6 if n > 1 else float("nan"),
            "delay_ms_min": self._d_min / 1e6 if n else float("nan"),
            "delay_ms_max": self._d_max / 1e6 if n else float("nan"),
            "delay_ms_p50": float(p50),
            "delay_ms_p99": float(p99),
            "loss_bursts": bursts_n,
            "loss_burst_mean": bursts_sum / bursts_n if bursts_n else 0.0,
            "loss_burst_max": bursts_max,
        }

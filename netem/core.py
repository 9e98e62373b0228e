"""Pure, seeded network-emulator core: Linux ``sch_netem`` semantics, no I/O.

Nothing here reads a clock, opens a socket or starts a thread.  Time is an
integer number of nanoseconds passed in by the caller (``now_ns``), so the same
:class:`Emulator` object runs under the offline lockstep simulator (virtual
clock, ``send`` + ``poll`` every 1 ms step) and under the real-time Zenoh relay
(``send`` on arrival, ``poll`` at :meth:`Emulator.next_due_ns`).  All randomness
comes from numpy generators seeded explicitly: the same seed and the same
sequence of calls give identical outputs.

The configuration is :class:`~netem.impairment.Impairment` (fields, TOML and the
tc text, in ``netem.impairment``); the delay tables are in
``netem.distributions``.  Both are re-exported here.  The reference is Linux
6.18 ``net/sched/sch_netem.c``.

What a packet goes through (``netem_enqueue``)
----------------------------------------------
Probabilities and correlations are the kernel's 32-bit integers (tc's
``rint(p * UINT32_MAX)``), and every random decision draws a 32-bit number
through ``get_crandom``: with correlation rho, ``answer = (value * (2^32 - rho')
+ last * rho') >> 32``, rho' = rho + 1, an AR(1) of the uniform.  A correlated
``random`` loss therefore drops *less* than its percentage unless p = 50 %.

1. **duplicate** -- with ``duplicate_pct`` one clone is made (not of a clone).
2. **loss** -- one of netem's three generators; a packet both duplicated and
   lost is sent once, uncloned (netem's ``count``):

   * ``random``: lost iff ``p >= get_crandom()``;
   * ``state`` (GI 4-state Markov, ``loss state p13 p31 p32 p23 p14``):
     states 1 = TX in gap, 2 = TX in burst, 3 = lost in burst, 4 = isolated
     loss; 1->4 w.p. p14, 1->3 w.p. p13, 3->2 p32, 3->1 p31, 2->3 p23, 4->1
     always; the packet is lost iff the *new* state is 3 or 4 (``loss_4state``;
     the thresholds ``p13 + p14`` and ``p31 + p32`` are summed in 32 bits, as
     there).  tc defaults: p31 = 100 - p13, p32 = 0, p23 = 100, p14 = 0.
   * ``gemodel`` (Gilbert-Elliott, ``loss gemodel p r 1-h 1-k``): a transition
     draw (good->bad w.p. p, bad->good w.p. r), then a loss draw with the loss
     probability of the state the packet *found* (1-k in good, 1-h in bad).
     tc defaults: r = 100 - p, 1-h = 100, 1-k = 0.  Stationary loss =
     (r(1-k) + p(1-h)) / (p + r).
3. **corrupt** -- with ``corrupt_pct`` the packet is corrupted.  The kernel
   flips one bit anywhere in the frame, after the checksums were computed, so
   the receiving kernel discards the packet: ``corrupt_mode = "drop"`` (the
   default) keeps the packet on the link (it occupies the queue, the rate and
   the slots) and drops it where it would arrive (``dropped_corrupt``).
   ``"payload"`` (ours) delivers it with one payload bit flipped instead.  The
   clone is made before, so it is never corrupted with the original.
4. **limit** -- if ``limit_packets`` packets are queued the packet is dropped,
   and its clone with it; otherwise the clone now goes through the whole
   pipeline (loss, corrupt, limit, reorder, delay) ahead of the original, so the
   queue can exceed the limit by one.  ``limit 0`` drops everything.
5. **reorder** -- with ``reorder_pct`` > 0 and gap N (tc sets N = 1 when only a
   percentage is given): once N-1 packets have been delayed since the last
   reordered one, each further packet is, with probability ``reorder_pct``,
   sent *immediately* (put at the head of the queue, ahead of everything
   delayed).  ``reorder 100% gap 5`` sends every 5th packet at once.
6. **delay** -- ``tabledist(delay, jitter)``, with the jitter capped at
   2^31 - 1 ns (2.147 s) as ``netem_change`` caps it:

   * no ``distribution``: ``delay - jitter + rnd % (2 jitter)``, uniform on
     [delay - jitter, delay + jitter) (std jitter/sqrt 3);
   * ``normal``/``pareto``/``paretonormal``: ``delay + jitter * t / 8192`` with
     ``t = table[rnd % 4096]``, rounded as the kernel rounds, from iproute2's
     tables (``netem.distributions``; the normal one spans -4 to +3.52 sigma).
   * ``rnd`` is the correlated number, but the modulo keeps only its low
     digits: **the delay correlation has no effect** -- successive delays stay
     independent and keep the configured width.  ``correlated_jitter = true``
     (ours) makes it work: the uniform that picks the delay comes from a
     Gaussian AR(1) (coefficient 2 sin(pi rho / 6)) through Phi, so it is
     exactly uniform (the configured distribution and width) with lag-1
     autocorrelation rho, and it indexes the same table (``u * 4096``) or range.
7. **rate** (``rate_bps`` > 0): serialisation time ``len * 8e9 / rate`` in
   whole ns, the rate in whole bytes/s as the kernel has it, ``len`` = payload
   + ``frame_overhead_bytes`` (42: what ``qdisc_pkt_len`` counts of a
   UDP/IPv4/Ethernet frame) + ``packet_overhead_bytes`` (tc's), then rounded
   up to whole cells of ``cell_size + cell_overhead``.  With a packet in the
   queue the last one is the reference: ``due = max(last, now + delay) +
   t_ser``; on an empty queue ``due = now + delay + t_ser``, a negative delay
   included (the packet leaves at once if that is in the past).
8. **tfifo** -- packets leave in ``time_to_send`` order (ties FIFO).  **Jitter
   reorders packets unless a rate is set** (rate makes due times monotonic).
   ``preserve_order=True`` (ours) gives order-preserving jitter: ``due =
   max(sampled, last due)``.

When packets leave (``netem_dequeue``)
--------------------------------------
The kernel dequeues right after every enqueue and whenever its watchdog fires;
the watchdog is set, by the dequeue that could not send the head packet, to the
head's ``time_to_send`` or, with slots, to the later of that and the slot time.
Both are functions of the send times alone, so the emulator reproduces them
exactly in emulated time, whatever the caller's polling: a packet leaves at the
first of those dequeue times at which it is due.  Without slots that is its
``time_to_send`` (or its send time if that is later).  With **slot** MIN
[MAX] [packets N] [bytes B]: a dequeue that finds the slot older than the head
packet's ``time_to_send`` opens the next one at *its own time* + U(MIN, MAX),
so a slot is re-drawn at each dequeue (each send) until it lies past the head's
due time; a slot sends what is due until N packets or B bytes (frames, as for
the rate) are used up, the packet that crosses the limit included, and the next
slot is drawn at that moment.  The slot clock starts at (re)configuration.
Reordered packets bypass slots.  ``next_due_ns`` is the next dequeue time,
which with slots may release nothing and move on.

Polling independence
--------------------
The lockstep simulator polls every millisecond, the relay only at
:meth:`Emulator.next_due_ns`; both get the same packets at the same release
times (tested).  Every ``send``, ``poll`` and ``reconfigure`` first runs the
dequeues due by its time, so a packet past its release time has left the
queue (for the limit and the rate's last packet) even if nobody polled.  Slot
delays come from their own random stream, payload bit flips from a third.

Deviations from the kernel, on purpose
--------------------------------------
* The random numbers are numpy's PCG64, not the kernel's prandom; the draws
  are made in netem's order, so the statistics match, not the individual
  numbers.
* ``corrupt_mode = "drop"`` drops every corrupted packet; in the kernel a flip
  in the Ethernet source address (6 of the frame's payload + 42 bytes, 2.5 %
  at 200 bytes) is covered by no checksum and arrives unharmed.
* ``reconfigure`` replaces the whole impairment but keeps the loss-model state
  (same model), the correlation memories, the reorder counter and the slot
  clock (same slot parameters), so that a timeline ramp re-evaluated every
  millisecond does not restart them; ``tc qdisc change`` resets the first and
  the third each time, and keeps rate, slot, corrupt, reorder and the table
  from before when the new text does not name them.
* The duplicate correlation is applied as configured; tc only sends it along
  with another correlation (``Impairment.from_netem(text, tc_quirks=True)``
  reads text the way the kernel ends up seeing it).
* A negative ``packet_overhead_bytes`` larger than the frame gives a zero
  serialisation time; the kernel's unsigned length wraps around.
* Times are rounded to whole ns (tc truncates): at most 1 ns apart.
* ``ecn``, ``seed``, custom distribution tables, slot distributions and a rate
  in percent of the device speed are refused by the parser.  netem is modelled
  alone, as the root qdisc: no child qdisc, nothing above it.
* Outages (``set_outages``) and timelines are ours.  Measured delays in
  :meth:`Emulator.stats` are release time minus send time in emulated time.
"""
from __future__ import annotations

import heapq
import math
from array import array
from collections import deque
from itertools import count as _count
from statistics import NormalDist
from typing import NamedTuple

import numpy as np

from common.quantiles import ring_quantiles
from netem.distributions import NETEM_DIST_SCALE, TABLE_SIZE, quantile, table  # noqa: F401  (re-exported)
from netem.impairment import (  # noqa: F401  (re-exported: import these from netem.core)
    UDP_IPV4_ETHERNET_BYTES,
    CorruptMode,
    Distribution,
    Impairment,
    LossModel,
    format_netem,
    impairment_from_toml,
    parse_netem,
)

_U32 = 1 << 32
_U32_MAX = _U32 - 1
_INT_MAX = (1 << 31) - 1
_NEVER = -(1 << 62)


def _u32_pct(pct: float) -> int:
    """tc set_percent: a percentage as the kernel's 32-bit fraction."""
    return int(round(pct / 100.0 * _U32_MAX))


# --------------------------------------------------------------------------- #
# Emulator
# --------------------------------------------------------------------------- #
class Event(NamedTuple):
    """One entry of the optional event log.

    Attributes
    ----------
    t_ns : int
        Emulated time of the event (ns).
    kind : str
        send, duplicate, corrupt, reorder (sent immediately), enqueue,
        drop_loss, drop_limit, drop_outage, drop_corrupt (arrived corrupted),
        deliver.
    packet_id : int
        The number of the ``send`` call (1-based); a duplicate's two copies share it.
    due_ns : int
        The scheduled release time (enqueue, deliver; ns) or -1.
    size : int
        Payload length (bytes).
    """

    t_ns: int
    kind: str
    packet_id: int
    due_ns: int
    size: int


_U_BLOCK = 4096
_DELAY_RING = 65536


def delay_percentiles_ms(ring_ns) -> tuple[float, float]:
    """(p50, p99) in ms of an int64 buffer of delays in ns (NaN if empty).

    Parameters
    ----------
    ring_ns : array-like of int64
        Delays (ns), e.g. :meth:`Emulator.delay_samples`; any buffer numpy reads.

    Returns
    -------
    p50, p99 : float
        Median and 99th percentile of the delays (ms).
    """
    p50, p99 = ring_quantiles(ring_ns)
    return p50 / 1e6, p99 / 1e6


_COR_DELAY, _COR_LOSS, _COR_DUP, _COR_CORRUPT, _COR_REORDER = range(5)
_ndtri = NormalDist().inv_cdf
_SQRT1_2 = math.sqrt(0.5)
_TINY = 2.0**-53

# queue entries: (time_to_send, seq, payload, packet id, enqueue time, corrupted: drop on arrival)
_DUE, _SEQ, _DATA, _PID, _SENT, _BAD = range(6)


class Emulator:
    """One direction of the link: ``send`` packets in, ``poll`` them out.

    Pure and deterministic: no clock, no I/O; ``now_ns`` must not decrease
    between calls.  See the module docstring for the semantics.

    Parameters
    ----------
    impairment : Impairment
        The direction's impairment.
    seed : int
        Seed of the emulator's random streams (send path, slot delays, bit flips).
    record_events : bool, optional
        Start with the event log on (see :attr:`record_events`).

    Raises
    ------
    TypeError
        When ``impairment`` is not an :class:`Impairment`.
    """

    def __init__(self, impairment: Impairment, seed: int, record_events: bool = False):
        if not isinstance(impairment, Impairment):
            raise TypeError("impairment must be an Impairment")
        # independent streams: the send path (netem's draws, in netem's order), the
        # release path (slot delays) and payload bit flips, so that neither how often
        # the caller polls nor the corrupt mode changes which numbers the packets get
        send_ss, slot_ss, bit_ss = np.random.SeedSequence(seed).spawn(3)
        self._rng = np.random.Generator(np.random.PCG64(send_ss))
        self._slot_rng = np.random.Generator(np.random.PCG64(slot_ss))
        self._bit_rng = np.random.Generator(np.random.PCG64(bit_ss))
        self._ubuf: list[float] = []
        self._ui = 0
        self._seq = _count()
        self._fifo: deque = deque()  # netem's linear queue (t_head .. t_tail), due order
        self._heap: list = []  # netem's rb-tree: entries due before the linear queue's tail
        self._immediate: deque = deque()  # reordered packets (sch->q): sent at the next dequeue
        self._ready: list[tuple[int, bytes]] = []  # released, not yet polled
        self._last_due: int | None = None  # largest time_to_send in the tfifo (None: empty)
        self._now = _NEVER  # the latest time seen
        self._wd: int | None = None  # the watchdog (when _wd_mode)
        self._wd_mode = False  # slots (or draining after them): run netem_dequeue explicitly
        self._cor_last = [int(self._u() * _U32) for _ in range(5)]  # init_crandom: random start
        self._z: float | None = None  # correlated_jitter's Gaussian state
        self._counter = 0  # reorder gap counter
        self._clg_state = 1
        self._slot = False
        self._slot_next = _NEVER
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
        self._dropped_corrupt = 0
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
        self._ring = array("q")  # int64: numpy reads it in place, with no list to convert
        self._ring_i = 0
        self._burst = 0
        self._bursts_n = 0
        self._bursts_sum = 0
        self._bursts_max = 0
        self.impairment = impairment
        self._apply(impairment, None, _NEVER)

    # ---- configuration ----------------------------------------------------
    def reconfigure(self, impairment: Impairment, now_ns: int | None = None) -> None:
        """Live change at ``now_ns`` (default: the latest time seen).  Queued packets
        keep their due times; loss-model state, correlation memories, the reorder
        counter and the slot clock (same slot parameters) carry over.

        Parameters
        ----------
        impairment : Impairment
            The new impairment, replacing the whole old one.
        now_ns : int, optional
            Emulated time of the change (ns); default: the latest time seen.
        """
        if not isinstance(impairment, Impairment):
            raise TypeError("impairment must be an Impairment")
        now = self._now if now_ns is None else int(now_ns)
        if now > self._now:
            self._now = now
        self._advance(now)  # what the old configuration released by now has left
        old = self.impairment
        self.impairment = impairment
        self._apply(impairment, old, now)

    def _apply(self, imp: Impairment, old: Impairment | None, now: int) -> None:
        self._mu = int(round(imp.delay_ms * 1e6))
        self._sigma = min(int(round(imp.jitter_ms * 1e6)), _INT_MAX)  # netem_change caps it
        rho = imp.delay_correlation_pct / 100.0
        self._rho_delay = _u32_pct(imp.delay_correlation_pct) + 1 if rho else 0
        self._copula = imp.correlated_jitter
        self._r_delay = 2.0 * math.sin(math.pi * rho / 6.0)  # Gaussian AR(1): uniform lag-1 corr rho
        self._s_delay = math.sqrt(max(0.0, 1.0 - self._r_delay**2))
        self._tab = table(imp.distribution) if imp.distribution != "uniform" else None
        self._loss_model = imp.loss_model
        self._loss = _u32_pct(imp.loss_pct)
        self._rho_loss = _u32_pct(imp.loss_correlation_pct) + 1 if imp.loss_correlation_pct else 0
        if imp.loss_model == "state":
            self._a1, self._a2, self._a3 = (_u32_pct(imp.loss_p13_pct), _u32_pct(imp.p31_pct),
                                            _u32_pct(imp.loss_p32_pct))
            self._a4, self._a5 = _u32_pct(imp.loss_p14_pct), _u32_pct(imp.loss_p23_pct)
            self._has_loss = self._a1 > 0 or self._a4 > 0
        elif imp.loss_model == "gemodel":
            self._a1, self._a2 = _u32_pct(imp.loss_ge_p_pct), _u32_pct(imp.ge_r_pct)
            self._a3 = _U32_MAX - _u32_pct(imp.loss_ge_1_h_pct)  # the kernel's h: lost iff rnd > h
            self._a4 = _u32_pct(imp.loss_ge_1_k_pct)
            self._has_loss = self._a4 > 0 or (self._a1 > 0 and self._a3 < _U32_MAX)
        else:
            self._has_loss = self._loss > 0
        if old is None or old.loss_model != imp.loss_model:
            self._clg_state = 1
        self._dup = _u32_pct(imp.duplicate_pct)
        self._rho_dup = _u32_pct(imp.duplicate_correlation_pct) + 1 if imp.duplicate_correlation_pct else 0
        self._corrupt = _u32_pct(imp.corrupt_pct)
        self._rho_corrupt = _u32_pct(imp.corrupt_correlation_pct) + 1 if imp.corrupt_correlation_pct else 0
        self._corrupt_payload = imp.corrupt_mode == "payload"
        self._reorder = _u32_pct(imp.reorder_pct)
        self._rho_reorder = _u32_pct(imp.reorder_correlation_pct) + 1 if imp.reorder_correlation_pct else 0
        self._gap = imp.reorder_gap if imp.reorder_pct > 0 else 0
        self._rate = int(imp.rate_bps / 8)  # bytes per second, as tc hands it over
        self._frame = imp.frame_overhead_bytes
        self._overhead = imp.packet_overhead_bytes
        self._cell = imp.cell_size_bytes
        self._cell_oh = imp.cell_overhead_bytes
        self._limit = imp.limit_packets
        self._preserve = imp.preserve_order
        slot = imp.slot_min_delay_ms > 0 or (imp.slot_max_delay_ms or 0) > 0
        self._slot_min = int(round(imp.slot_min_delay_ms * 1e6))
        self._slot_max = int(round(imp.slot_max_ms * 1e6))
        self._slot_max_packets = imp.slot_packets or _INT_MAX
        self._slot_max_bytes = imp.slot_bytes or _INT_MAX
        same_slot = old is not None and (old.slot_min_delay_ms, old.slot_max_ms, old.slot_packets,
                                         old.slot_bytes) == (imp.slot_min_delay_ms, imp.slot_max_ms,
                                                             imp.slot_packets, imp.slot_bytes)
        if not same_slot:
            # get_slot: the slot clock starts now; the watchdog keeps what it was set to
            if slot and not self._wd_mode:
                q = self._peek()
                self._wd = None if q is None else max(q[0][_DUE], q[0][_SENT])
            self._slot_next = now
            self._slot_packets_left = self._slot_max_packets
            self._slot_bytes_left = self._slot_max_bytes
            # slots off with packets still waiting for one: the watchdog as it was set
            # decides until the next dequeue has run
            self._wd_mode = slot or (self._wd_mode and self._queued() > 0)
        self._slot = slot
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
            self._sigma or self._has_loss or self._dup or self._corrupt or self._gap
            or self._rate or self._slot or self.outages or self.record_events
        )
        self._simple_poll = not (self._slot or self.outages or self.record_events)

    def set_outages(self, windows: list[tuple[int, int]]) -> None:
        """Link-down windows [start_ns, end_ns): packets sent in a window and
        packets whose release time falls in one are dropped (``dropped_outage``).

        Parameters
        ----------
        windows : list of (int, int)
            (start_ns, end_ns) pairs in emulated time (ns); they replace any set before.
        """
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

    def _crandom(self, rho1: int, key: int) -> int:
        """netem get_crandom, a 32-bit number; ``rho1`` = rho + 1, or 0 for none."""
        v = int(self._u() * 4294967296.0)
        if not rho1:
            return v
        a = (v * (_U32 - rho1) + self._cor_last[key] * rho1) >> 32
        self._cor_last[key] = a
        return a

    def _loss_event(self) -> bool:
        model = self._loss_model
        if model == "random":
            return self._loss >= self._crandom(self._rho_loss, _COR_LOSS)
        if model == "gemodel":  # loss_gilb_ell
            if self._clg_state == 1:
                if int(self._u() * 4294967296.0) < self._a1:
                    self._clg_state = 2
                return int(self._u() * 4294967296.0) < self._a4  # 1-k: loss in the good state
            if int(self._u() * 4294967296.0) < self._a2:
                self._clg_state = 1
            return int(self._u() * 4294967296.0) > self._a3  # h: no loss in the bad state
        # loss_4state
        rnd = int(self._u() * 4294967296.0)
        st = self._clg_state
        if st == 1:
            if rnd < self._a4:
                self._clg_state = 4
                return True
            if rnd < (self._a1 + self._a4) & _U32_MAX:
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
            if rnd < (self._a2 + self._a3) & _U32_MAX:
                self._clg_state = 1
                return False
            return True
        self._clg_state = 1  # state 4
        return False

    def _jitter_u(self) -> float:
        """correlated_jitter: a uniform with lag-1 autocorrelation rho (a Gaussian copula)."""
        v = self._u()
        r = self._r_delay
        if r == 0.0:
            return v
        z = self._z
        if z is None:
            z = _ndtri(min(max(self._cor_last[_COR_DELAY] / _U32, _TINY), 1.0 - _TINY))
        z = r * z + self._s_delay * _ndtri(v if v > 0.0 else _TINY)
        self._z = z
        u = 0.5 * math.erfc(-z * _SQRT1_2)
        return u if u < 1.0 else 1.0 - _TINY

    def _delay_sample(self) -> int:
        """tabledist(delay, jitter)."""
        sigma = self._sigma
        if sigma == 0:
            return self._mu
        tab = self._tab
        if self._copula:
            u = self._jitter_u()
            if tab is None:
                return self._mu - sigma + int(u * 2 * sigma)
            t = tab[int(u * TABLE_SIZE)]
        else:
            rnd = self._crandom(self._rho_delay, _COR_DELAY)
            if tab is None:
                return self._mu - sigma + rnd % (2 * sigma)
            t = tab[rnd % TABLE_SIZE]
        x = (sigma % NETEM_DIST_SCALE) * t
        x = (x + NETEM_DIST_SCALE // 2) // NETEM_DIST_SCALE if x >= 0 \
            else -((NETEM_DIST_SCALE // 2 - x) // NETEM_DIST_SCALE)  # C: truncated toward zero
        return self._mu + x + (sigma // NETEM_DIST_SCALE) * t

    def _packet_time_ns(self, length: int) -> int:
        """packet_time_ns: ``length`` is the frame (qdisc_pkt_len)."""
        length += self._overhead
        if length <= 0:
            return 0
        if self._cell:
            length = -(-length // self._cell) * (self._cell + self._cell_oh)
        return length * 1_000_000_000 // self._rate

    # ---- the data path -----------------------------------------------------
    def _queued(self) -> int:
        return len(self._fifo) + len(self._heap) + len(self._immediate)

    def send(self, payload: bytes, now_ns: int) -> None:
        """Offer one packet at ``now_ns``; it may be dropped, duplicated, corrupted.

        Parameters
        ----------
        payload : bytes
            The packet (its length counts for the rate and slot bytes, plus the frame
            overhead).
        now_ns : int
            Emulated send time (ns), not before the previous call's.
        """
        self._sent += 1
        pid = self._sent
        if now_ns > self._now:
            self._now = now_ns
        if self._simple and not self._wd_mode and not self._heap and not self._immediate:
            # fast path: constant delay, nothing else; the queue is one ordered list
            if self._burst:
                self._end_burst()
            fifo = self._fifo
            if len(fifo) >= self._limit:
                self._advance(now_ns)
                if len(fifo) >= self._limit:
                    self._dropped_limit += 1
                    return
            due = now_ns + self._mu
            entry = (due, next(self._seq), payload, pid, now_ns, False)
            if not fifo or due >= fifo[-1][0]:
                fifo.append(entry)
            else:
                heapq.heappush(self._heap, entry)
            if self._last_due is None or due > self._last_due:
                self._last_due = due
            return
        self._advance(now_ns)
        rec = self.record_events
        if rec:
            self.events.append(Event(now_ns, "send", pid, -1, len(payload)))
        if self.outages and self._in_outage(now_ns):
            self._dropped_outage += 1
            if rec:
                self.events.append(Event(now_ns, "drop_outage", pid, -1, len(payload)))
            return
        lost = self._enqueue(payload, now_ns, pid, False)
        if lost:
            self._burst += 1
        elif self._burst:
            self._end_burst()
        if self._wd_mode:
            self._dequeue(now_ns)  # the qdisc runs after every enqueue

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

    def _enqueue(self, payload: bytes, now: int, pid: int, clone: bool) -> bool:
        """netem_enqueue for one skb; returns True if it was lost (loss model)."""
        rec = self.record_events
        count = 1
        if not clone and self._dup and self._dup >= self._crandom(self._rho_dup, _COR_DUP):
            count = 2
        if self._has_loss and self._loss_event():
            count -= 1
        if count == 0:
            self._dropped_loss += 1
            if rec:
                self.events.append(Event(now, "drop_loss", pid, -1, len(payload)))
            return True
        original = payload  # the clone is taken before the original is corrupted
        bad = False
        if self._corrupt and self._corrupt >= self._crandom(self._rho_corrupt, _COR_CORRUPT):
            if self._corrupt_payload:
                if payload:
                    buf = bytearray(payload)
                    r = self._bit_rng.random(2)
                    buf[int(r[0] * len(buf))] ^= 1 << int(r[1] * 8)
                    payload = bytes(buf)
                    self._corrupted += 1
                    if rec:
                        self.events.append(Event(now, "corrupt", pid, -1, len(payload)))
            else:
                bad = True  # the receiving kernel will discard it (bad checksum)
                self._corrupted += 1
                if rec:
                    self.events.append(Event(now, "corrupt", pid, -1, len(payload)))
        if self._queued() >= self._limit:
            self._dropped_limit += count  # the clone is dropped with its original
            self._duplicated += count - 1
            if rec:
                if count == 2:
                    self.events.append(Event(now, "duplicate", pid, -1, len(payload)))
                    self.events.append(Event(now, "drop_limit", pid, -1, len(payload)))
                self.events.append(Event(now, "drop_limit", pid, -1, len(payload)))
            return False
        if count == 2:
            self._duplicated += 1
            if rec:
                self.events.append(Event(now, "duplicate", pid, -1, len(payload)))
            self._enqueue(original, now, pid, True)  # through the root qdisc, ahead of the original
        gap = self._gap
        if gap == 0 or self._counter < gap - 1 or self._reorder < self._crandom(self._rho_reorder, _COR_REORDER):
            delay = self._delay_sample()
            if self._rate:
                last = self._last_time()
                if last is not None:  # the last packet in the queue is the reference point
                    delay -= last - now
                    if delay < 0:
                        delay = 0
                    due = last + delay
                else:
                    due = now + delay
                due += self._packet_time_ns(len(payload) + self._frame)
            else:
                due = now + delay
            last_due = self._last_due
            if self._preserve and last_due is not None and due < last_due:
                due = last_due
            self._counter += 1
            entry = (due, next(self._seq), payload, pid, now, bad)
            fifo = self._fifo
            if not fifo or due >= fifo[-1][0]:
                fifo.append(entry)
            else:
                heapq.heappush(self._heap, entry)
            if last_due is None or due > last_due:
                self._last_due = due
            if rec:
                self.events.append(Event(now, "enqueue", pid, due, len(payload)))
        else:
            self._counter = 0
            self._reordered += 1
            self._immediate.appendleft((now, next(self._seq), payload, pid, now, bad))
            if rec:
                self.events.append(Event(now, "reorder", pid, now, len(payload)))
        return False

    def _last_time(self) -> int | None:
        """The latest time_to_send in the queue (sch->q.tail, the rb-tree's last, t_tail)."""
        last = self._last_due if (self._fifo or self._heap) else None
        if self._immediate:
            t = self._immediate[-1][_DUE]
            if last is None or t > last:
                last = t
        return last

    def _peek(self):
        """netem_peek: the rb-tree's first if strictly earlier, else the linear queue's head."""
        fifo, heap = self._fifo, self._heap
        if heap:
            if fifo and fifo[0][0] <= heap[0][0]:
                return fifo
            return heap
        return fifo if fifo else None

    def _pop(self, q):
        e = q.popleft() if q is self._fifo else heapq.heappop(q)
        if not self._fifo and not self._heap:
            self._last_due = None
        return e

    def _slot_delay(self) -> int:
        lo, hi = self._slot_min, self._slot_max
        if hi <= lo:
            return lo
        return lo + int(self._slot_rng.random() * (hi - lo))

    def _next_slot(self, now: int) -> None:
        """get_slot_next."""
        self._slot_next = now + self._slot_delay()
        self._slot_packets_left = self._slot_max_packets
        self._slot_bytes_left = self._slot_max_bytes

    def _advance(self, now: int) -> None:
        """Every dequeue the kernel would have run up to ``now``."""
        if self._wd_mode:
            wd = self._wd
            while wd is not None and wd <= now:
                self._wd = None
                self._dequeue(wd)
                wd = self._wd
            return
        # no slots: the watchdog follows the head, so each packet leaves at its due
        # time (or at its enqueue, if that was later); reordered packets at their enqueue
        fifo, heap, imm = self._fifo, self._heap, self._immediate
        while True:
            if heap:
                q = fifo if fifo and fifo[0][0] <= heap[0][0] else heap
            elif fifo:
                q = fifo
            else:
                while imm:
                    e = imm.popleft()
                    self._deliver(e, e[_DUE])
                return
            e = q[0]
            t = e[_DUE]
            if t < e[_SENT]:
                t = e[_SENT]
            if imm and imm[0][_DUE] <= t:
                e = imm.popleft()
                self._deliver(e, e[_DUE])
                continue
            if t > now:
                return
            if q is fifo:
                fifo.popleft()
            else:
                heapq.heappop(heap)
            if not fifo and not heap:
                self._last_due = None
            self._deliver(e, t)

    def _dequeue(self, now: int) -> None:
        """netem_dequeue at ``now``, called until it returns nothing; sets the watchdog."""
        imm = self._immediate
        slot = self._slot
        while True:
            if imm:
                self._deliver(imm.popleft(), now)
                continue
            q = self._peek()
            if q is None:
                self._wd = None
                break
            due = q[0][_DUE]
            if slot and self._slot_next < due:
                self._next_slot(now)
            if due <= now and (not slot or self._slot_next <= now):
                e = self._pop(q)
                if slot:
                    self._slot_packets_left -= 1
                    self._slot_bytes_left -= len(e[_DATA]) + self._frame
                    if self._slot_packets_left <= 0 or self._slot_bytes_left <= 0:
                        self._next_slot(now)
                self._deliver(e, now)
                continue
            self._wd = max(due, self._slot_next) if slot else due
            break
        if not slot:
            self._wd_mode = False  # from here the watchdog follows the head again

    def _deliver(self, e, t_rel: int) -> None:
        rec = self.record_events
        if self.outages and self._in_outage(t_rel):
            self._dropped_outage += 1
            if rec:
                self.events.append(Event(t_rel, "drop_outage", e[_PID], t_rel, len(e[_DATA])))
            return
        if e[_BAD]:
            self._dropped_corrupt += 1
            if rec:
                self.events.append(Event(t_rel, "drop_corrupt", e[_PID], t_rel, len(e[_DATA])))
            return
        self._account(e, t_rel)
        if rec:
            self.events.append(Event(t_rel, "deliver", e[_PID], t_rel, len(e[_DATA])))
        self._ready.append((t_rel, e[_DATA]))

    def poll(self, now_ns: int) -> list[bytes]:
        """Every packet due at or before ``now_ns``, in release order.

        Parameters
        ----------
        now_ns : int
            Emulated time (ns), not before the previous call's.

        Returns
        -------
        list of bytes
            The released payloads (corrupted ones in ``"payload"`` mode have a bit flipped).
        """
        if now_ns > self._now:
            self._now = now_ns
        fifo = self._fifo
        if (self._simple_poll and not self._ready and not self._wd_mode and not self._heap
                and not self._immediate):
            # fast path: one ordered queue, no slots/outages/events
            if not fifo or fifo[0][0] > now_ns:
                return []
            out = []
            pop = fifo.popleft
            while fifo and fifo[0][0] <= now_ns:
                e = pop()
                if e[_BAD]:
                    self._dropped_corrupt += 1
                    continue
                self._account(e, e[_DUE] if e[_DUE] > e[_SENT] else e[_SENT])
                out.append(e[_DATA])
            if not fifo:
                self._last_due = None
            return out
        self._advance(now_ns)
        out = [p for _, p in self._ready]
        self._ready = []
        return out

    def poll_timed(self, now_ns: int) -> list[tuple[int, bytes]]:
        """Like :meth:`poll` but each packet with its emulated release time (ns).

        Parameters
        ----------
        now_ns : int
            Emulated time (ns), not before the previous call's.

        Returns
        -------
        list of (int, bytes)
            (release time in ns, payload) per released packet, in release order.
        """
        if now_ns > self._now:
            self._now = now_ns
        self._advance(now_ns)
        out = self._ready
        self._ready = []
        return out

    def _account(self, e, t_rel: int) -> None:
        self._delivered += 1
        d = t_rel - e[_SENT]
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
        pid = e[_PID]
        if pid < self._max_pid_delivered:
            self._out_of_order += 1
        else:
            self._max_pid_delivered = pid

    def next_due_ns(self) -> int | None:
        """Earliest time at which :meth:`poll` may release something (None: empty).

        With slots this is the next dequeue the kernel runs (its watchdog):
        polling then may release nothing and move the answer on.

        Returns
        -------
        int or None
            Emulated time (ns), None when nothing is queued.
        """
        if self._ready:
            return self._ready[0][0]
        if self._wd_mode:
            return self._wd
        if self._immediate:
            return self._immediate[0][_DUE]
        q = self._peek()
        if q is None:
            return None
        e = q[0]
        return e[_DUE] if e[_DUE] > e[_SENT] else e[_SENT]

    @property
    def in_flight(self) -> int:
        """Packets queued, not yet released."""
        return self._queued()

    # ---- statistics ----------------------------------------------------------
    def delay_samples(self) -> array:
        """A copy of the ring of the last delivered packets' delays (ns), for
        ``delay_percentiles_ms`` away from a lock (``stats(percentiles=False)``).

        Returns
        -------
        array.array of int64
            Up to the last 65536 delays (ns), in ring order, not time order.
        """
        return array("q", self._ring)

    def stats(self, percentiles: bool = True) -> dict:
        """Counters and measured delays (``percentiles=False``: p50/p99 left NaN).

        ``sent`` counts ``send`` calls; duplicates add to ``duplicated``, so
        ``sent + duplicated == delivered + dropped_loss + dropped_limit +
        dropped_outage + dropped_corrupt + in_flight`` (a clone dropped at the
        limit with its original counts in ``duplicated`` and ``dropped_limit``).
        ``corrupted`` counts corruption events; with ``corrupt_mode = "drop"``
        each ends in ``dropped_corrupt`` when the packet arrives.
        ``reordered`` counts netem reorder events (sent immediately);
        ``delivered_out_of_order`` counts deliveries of a packet older than one
        already delivered (jitter, reorder).  Delay percentiles use the last
        65536 delivered packets; the mean/std/min/max use all of them.  Loss
        bursts are runs of consecutive ``send`` calls dropped by the loss model
        (the running one included).

        Parameters
        ----------
        percentiles : bool, optional
            Compute the delay p50/p99 (a partition of up to 65536 delays); False
            leaves them NaN.

        Returns
        -------
        dict
            Counters (``sent``, ``delivered``, ``dropped_loss``, ``dropped_limit``,
            ``dropped_outage``, ``dropped_corrupt``, ``duplicated``, ``corrupted``,
            ``reordered``, ``delivered_out_of_order``, ``in_flight``, ``loss_bursts``,
            ``loss_burst_max``), ``loss_rate`` and ``loss_burst_mean``, and the measured
            delays ``delay_ms_mean``, ``_std``, ``_min``, ``_max``, ``_p50``, ``_p99`` (ms;
            NaN before a delivery).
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
            "dropped_corrupt": self._dropped_corrupt,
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

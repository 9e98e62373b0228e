"""Receiving side of the state link: where a controller gets X_d (README: "Where a receiver gets X_d").

``Link.receive(data, now_ns)`` decodes and validates one packet from the peer
and stores it; ``Link.reference(now_ns)`` gives what the controller tracks now.
Pure: no I/O, no clock reads (time is passed in as integer ns on the shared clock
the peer stamps its samples with).

Modes
- ``latest``: the newest sample (by sample index) wins; older ones and duplicates
  are counted and dropped; on loss the last value is held.
- ``playout``: de-jitter buffer; the sample stamped t is released at t + D, so the
  controller sees the constant delay D the paper assumes. A packet arriving after
  a newer sample was released is dropped as ``late``; one that arrives after its
  release time while nothing newer was released is used at once (delay > D).

X_d(j+1): the next buffered sample if its index is j+1 (``buffer``), a linear
interpolation towards the next buffered sample over a gap of lost indices
(``interpolated``), else the one-step extrapolation [chi + h chi_dot, chi_dot]
(``extrapolated``).

Force channel (packet version 3): ``peer_force``, ``peer_wave``, ``peer_energy_j`` and
``peer_model`` are those of the newest accepted sample (by index), without playout: the
lowest delay, and for the cumulative energy the largest total (a lost packet loses nothing).
|force|, |wave| > max_abs_state, an energy outside [0, max_abs_state], or a model whose normal,
stiffness or damping is outside [-1, 1], [0, MAX_MODEL_STIFFNESS_NPM], [0,
MAX_MODEL_DAMPING_NSPM] is ``out_of_range``.

Each received packet ends up in exactly one of ``accepted`` or ``dropped[reason]``
(so ``received == accepted + sum(dropped.values())``). Event counters on top:
``lost`` (sequence gaps net of later reordered arrivals), ``reordered`` (arrived
after a higher sequence number), ``peer_restarts``, ``safe_state_entries``.

Ordering and restarts. Within a peer session, sample index and sample time grow
together. A packet whose time is newer than the newest seen but whose index is
not (or whose session nonce differs) is a restarted peer: tracking restarts from
it. A packet that is older in time than the newest and of another session, or
newer in index but not in time, is a leftover or a replay: dropped as ``stale``.
A packet newer in index whose sequence number is more than ``seq_window`` behind the
highest seen, or further ahead than its index gap (or its time gap in steps) plus
``seq_window``, resynchronises
the tracking on it (counted as a restart: a sender sends one packet per index, so a
real peer never does this, and without it one such packet would get every later one
dropped as ``stale``); an older sample with a newer sequence number is ``stale``.
Exact copies within the last ``seq_window`` sequence numbers are ``duplicate``;
copies older than that are ``stale`` or, past ``max_age_ms``, ``too_old``. If the
watchdog has expired, a new session nonce is taken even with an older clock. Without a
key (no tags), a new session nonce is taken only after the current session
has been silent for ``watchdog_timeout_ms``; before that it is ``session_busy``. With a
key every accepted packet carries a valid tag, so a restart is taken at once. (Within a
session, index and sequence resynchronisation stay as above: without a key, a forger who
reads the stream can use its nonce anyway. What it sends then reuses sequence numbers the
peer sends too: a ``conflict``, after which the stream is distrusted; and the limiter
bounds what gets through before that.)

Resets (``reset(now_ns)``, the run-level reset both sides get on the control key). Each
side starts over and takes a new session nonce (``StateSender.new_session``: sequence numbers
from 0, as after a process restart). Without more, the peer's packets sent before its reset,
still in flight (for as long as the network delays them: 300 ms through a delaying relay), would
open the reset link's new session and the arm would jump back to where the peer was before the
reset. So a reset link
remembers the nonces it had (the last ``_NONCES_KEPT`` it took) and drops their packets stamped
up to R + ``reset_grace_ms`` + ``max_clock_skew_ms`` (R: the reset, on the receiver's clock) as
``pre_reset``; the first packet of another nonce opens the session, as at start.
- Why a bound in sample time, not in arrival time or "until the peer shows a new nonce": a
  packet the peer sent before its own reset R' is stamped before R'; the command reaches the
  two sides within the grace (both read the control key directly, not through the relay), so
  R' <= R + grace and every such packet is caught, however long it was delayed (no bound on the
  network delay is needed; beyond ``max_age_ms`` it is ``too_old`` anyway, which is also when an
  entry is given up at the next reset). And the bound ends the blacklist by itself:
- A reset seen by only one side (the peer missed the command): its nonce does not change; its
  packets stamped after the bound are taken again, as at a start (the reference goes to where
  the peer is: it did not reset). Until then the side holds its start pose, for grace + skew +
  the delay (450 ms at 300 ms). A remembered nonce is never blacklisted for ever.
- The peer reset first (the command reached it earlier): if the link already took its new
  nonce, that stream began within the margin before R: it is post-reset and not remembered.
- The peer reset later than the grace (its loop stalled, the command was slow): what it sent
  between the bound and its own reset is taken, as after a one-sided reset, and its new nonce
  then replaces it as a restart (with a key at once; without, once the old nonce has been silent
  for the watchdog period). The grace is the bound on this skew that the rule relies on.
- A peer process restart in the window: a new random nonce, never remembered, taken as at start
  (2^-32 that it equals a remembered one: it would wait for the bound).
- Ordering: the side drains the packets that arrived before the command into the old link,
  then resets; anything after goes to the new link. Packets sent before the reset arrive after
  it (that is the problem) and are dropped by nonce, not by arrival order.
- Keyed: only the real peer can send a remembered nonce, so ``pre_reset`` drops only its
  pre-reset packets and replays of them; a stranger cannot add a nonce to the list (only the
  nonces this link took, at a reset) nor get its stream taken (no tag). Keyless: anyone can
  send a remembered nonce, which is dropped (it cannot move the arm), and the peer's new nonce
  is random and never on the list, so this does not make the link drop the real peer. As at a
  process start, a stranger without a key that sends a fresh nonce right after a reset can
  open the session first; the real peer is then ``session_busy`` until the stranger has been
  silent for the watchdog period, and the limiter bounds what the stranger gets through (the
  keyless rules above; a key closes this).
- A side's own divergence reset (``SideLoop``) is one-sided by nature: it gets a new link
  without this (the peer's stream is still the stream) and keeps its nonce.

Drop reasons (``dropped``): every decode reason of ``common.wire.packet``, and
``wrong_side`` (not from ``peer``), ``from_future`` (sample time > now +
max_clock_skew_ms), ``too_old`` (now - sample time > max_age_ms),
``out_of_range`` (|value| > max_abs_state), ``duplicate``, ``stale`` (older than
the newest, or inconsistent with it), ``session_busy`` (no key: a restart while the
current session talks), ``conflict`` (a copy of a sequence number with other values:
a forgery; without a key the stream is then not trusted, its reference stale, for
``watchdog_timeout_ms``), ``pre_reset`` (a nonce the link had before its reset, stamped
before the bound: sent before the reset, see Resets), ``late`` (playout: a newer sample was
already released), ``buffer_full`` (playout), ``internal_error`` (a bug; 0).

Receiver stalls: ``receiver_stalled(from_ns, to_ns)`` (the side calls it when its loop
missed deadlines) keeps the backlog stamped at the end of a stall longer than
``stall_guard_ms`` (and a long stall's backlog, however long it takes to drain) out of the
delay estimate: it is the receiver's stall, not the network's delay (``delay_unmeasured``).
Shorter misses are measured: their few late stamps cannot move D's p99.

Limits: the reference returned is limited in speed and acceleration
(``common.wire.limiter``, ``max_speed_mps`` ...): the identity inside the limits;
``implausible`` counts input steps the peer could not have made, ``limited`` the
references changed.

Watchdog: stale when ``now - last accepted arrival > watchdog_timeout_ms`` (and
before the first packet); fresh again on the next accepted packet. The side, not
the link, applies the safe state.
"""
from __future__ import annotations

import math
from array import array
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numpy as np

from common.errors import ConfigError
from common.quantiles import ring_quantiles
from common.wire.limiter import ReferenceLimiter
from common.wire.packet import FIELD_NAMES, FLAG_SAFE_STATE, REASONS, Codec, PacketError, Side

NextSource = Literal["buffer", "interpolated", "extrapolated", "none"]


def _check_ms(name: str, value: float, allow_zero: bool) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value < 0 or (value == 0 and not allow_zero):
        raise ConfigError(name, f"must be a finite number {'>= 0' if allow_zero else '> 0'}, got {value!r}")


def _check_count(name: str, value: int, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(name, f"must be an integer >= {minimum}, got {value!r}")


@dataclass
class LinkConfig:
    """How a side turns received state packets into its reference X_d.

    Parameters
    ----------
    mode : {"playout", "latest"}
        ``playout``: the controller sees a constant delay D (the paper's assumption);
        ``latest``: the newest sample, the lowest delay but a varying one. Playout is the
        default: under reordering, latest-mode references jump between the short and the
        long delay (stress grid: 13.5 mm against 3.4 mm tracking RMS).
    playout_delay_ms : float
        D, ms (the start value when ``playout_auto``).
    playout_auto : bool
        D follows the measured delay: its p99 over the delay window plus
        ``playout_margin_ms``, raised at once, lowered by at most ``playout_slew_ms_per_s``
        (a falling D replays the reference faster).
    playout_margin_ms : float
        What D keeps above the delay's p99, ms.
    playout_slew_ms_per_s : float
        The fastest decrease of D, ms per s.
    stall_guard_ms : float
        After a stall of the receiver itself longer than this, arrivals up to this long
        (ms) after it are its backlog: used, but their delay does not feed D or the delay
        statistics (``Link.receiver_stalled``).
    watchdog_timeout_ms : float
        No accepted packet for this long (ms): stale, the side enters its safe state.
    max_clock_skew_ms : float
        A sample time beyond now + this (ms) is ``from_future`` (clock offset between the
        hosts).
    reset_grace_ms : float
        After ``Link.reset`` at R, the packets of a nonce the link had and stamped up to
        R + this + ``max_clock_skew_ms`` (ms) are ``pre_reset``: the command reaches the two
        sides at different times, so the peer's own reset may come this much later. Later
        ones are taken again (a reset the peer did not see). See "Resets" in the module
        docstring.
    max_age_ms : float
        A measured delay (now - sample time) beyond this (ms) is ``too_old``; bounds
        replays in time.
    max_abs_state : float
        A state value beyond this (m, rad, m/s, rad/s), a force or a wave value beyond it,
        or an energy outside [0, this] (J) is ``out_of_range`` (keeps extrapolation finite).
    playout_buffer_size : int
        Playout buffer capacity, packets (D/h are pending in steady state).
    seq_window : int
        Sequence numbers remembered for duplicate and reorder detection.
    delay_window : int
        Arrivals kept for the delay quantiles.
    max_speed_mps, max_accel_mps2 : float
        The reference the controller gets is limited to what the peer's arm could do
        (``common.wire.limiter``): on x and y, its speed (m/s) and the acceleration of its
        velocity estimate (m/s^2). In the paper scenario the received position moves at most
        0.96 m/s per step (its 0.2 mm sensor noise through the peer's observer; the arm
        itself at 0.2 m/s) and the velocity estimate changes at 68 m/s^2 at most. A step
        beyond the speed in the time since the previous sample is counted as
        ``implausible``.
    max_rate_radps, max_angular_accel_radps2 : float
        The same on phi, rad/s and rad/s^2.
    max_mean_speed_mps, max_mean_rate_radps : float
        The reference's sustained speed on x and y (m/s) and on phi (rad/s): its position
        stays within the jitter band of an anchor that follows it at most this fast, and its
        velocity is saturated to it (``common.wire.limiter``). What the arm can follow: with
        only the per-step limits, a key holder's stream at their edge made the slave diverge.
        The paper and contact scenarios' arms move at up to 0.2 m/s and 0.31 rad/s.
    jitter_m, jitter_rad : float
        How far the reference's position may be from its anchor (m on x and y, rad on phi):
        the peer's sensor noise through its observer (the paper scenario's stays within
        1.3 mm).

    Raises
    ------
    ConfigError
        A value out of its range.
    """

    mode: Literal["latest", "playout"] = "playout"
    playout_delay_ms: float = 300.0
    playout_auto: bool = True
    playout_margin_ms: float = 2.0
    playout_slew_ms_per_s: float = 20.0
    stall_guard_ms: float = 20.0
    watchdog_timeout_ms: float = 500.0
    max_clock_skew_ms: float = 50.0
    reset_grace_ms: float = 100.0
    max_age_ms: float = 2000.0
    max_abs_state: float = 1.0e6
    playout_buffer_size: int = 4096
    seq_window: int = 4096
    delay_window: int = 4096
    max_speed_mps: float = 3.0
    max_accel_mps2: float = 300.0
    max_rate_radps: float = 3.0
    max_angular_accel_radps2: float = 300.0
    max_mean_speed_mps: float = 0.5
    max_mean_rate_radps: float = 0.4
    jitter_m: float = 0.005
    jitter_rad: float = 0.01

    def __post_init__(self):
        if self.mode not in ("latest", "playout"):
            raise ConfigError("mode", f"must be 'latest' or 'playout', got {self.mode!r}")
        _check_ms("playout_delay_ms", self.playout_delay_ms, allow_zero=True)
        _check_ms("playout_margin_ms", self.playout_margin_ms, allow_zero=True)
        _check_ms("playout_slew_ms_per_s", self.playout_slew_ms_per_s, allow_zero=True)
        _check_ms("stall_guard_ms", self.stall_guard_ms, allow_zero=True)
        _check_ms("watchdog_timeout_ms", self.watchdog_timeout_ms, allow_zero=False)
        _check_ms("max_clock_skew_ms", self.max_clock_skew_ms, allow_zero=True)
        _check_ms("reset_grace_ms", self.reset_grace_ms, allow_zero=True)
        _check_ms("max_age_ms", self.max_age_ms, allow_zero=False)
        _check_ms("max_abs_state", self.max_abs_state, allow_zero=False)
        _check_count("playout_buffer_size", self.playout_buffer_size, 1)
        _check_count("seq_window", self.seq_window, 2)
        _check_count("delay_window", self.delay_window, 1)
        for name in ("max_speed_mps", "max_accel_mps2", "max_rate_radps", "max_angular_accel_radps2",
                     "max_mean_speed_mps", "max_mean_rate_radps", "jitter_m", "jitter_rad"):
            _check_ms(name, getattr(self, name), allow_zero=False)


class Reference:
    """What the controller tracks at one step (``Link.reference``).

    The arrays ``x_d`` and ``x_d_next`` are read-only, built on first access, and may be
    shared between calls while the sample does not change; ``x_d_tuple`` and
    ``x_d_next_tuple`` hold the same 6 floats.

    Parameters
    ----------
    x_d, x_d_next : tuple of 6 float or ndarray
        X_d(j) and X_d(j+1) = (chi, chi_dot): m, m, rad, m/s, m/s, rad/s.
    next_source : {"buffer", "interpolated", "extrapolated", "none"}
        Where X_d(j+1) comes from (module docstring).
    sample_index : int
        The peer's index j of the sample.
    sample_time_ns : int
        Its time on the sender's clock, ns.
    age_ns : int
        now - sample_time_ns, ns (D in steady playout).
    valid : bool
        False until a first sample is available (playout: released).
    stale : bool
        The watchdog expired (or nothing was received yet): the side should enter its
        safe state.
    peer_safe_state : bool
        The peer reports it is in its safe state.
    peer_restarts : int
        The peer restarts the link has seen.
    """

    __slots__ = ("x_d_tuple", "x_d_next_tuple", "_a", "_an", "next_source", "sample_index",
                 "sample_time_ns", "age_ns", "valid", "stale", "peer_safe_state", "peer_restarts")

    def __init__(self, x_d, x_d_next, next_source: NextSource, sample_index: int, sample_time_ns: int,
                 age_ns: int, valid: bool, stale: bool, peer_safe_state: bool, peer_restarts: int):
        if isinstance(x_d, np.ndarray):
            self._a = x_d
            x_d = tuple(x_d.tolist())
        else:
            self._a = None
        if isinstance(x_d_next, np.ndarray):
            self._an = x_d_next
            x_d_next = tuple(x_d_next.tolist())
        else:
            self._an = None
        self.x_d_tuple = x_d
        self.x_d_next_tuple = x_d_next
        self.next_source = next_source
        self.sample_index = sample_index
        self.sample_time_ns = sample_time_ns
        self.age_ns = age_ns
        self.valid = valid
        self.stale = stale
        self.peer_safe_state = peer_safe_state
        self.peer_restarts = peer_restarts

    @property
    def x_d(self) -> np.ndarray:
        """X_d(j), 6 floats (read-only)."""
        a = self._a
        if a is None:
            a = self._a = _frozen(self.x_d_tuple)
        return a

    @property
    def x_d_next(self) -> np.ndarray:
        """X_d(j+1), 6 floats (read-only)."""
        a = self._an
        if a is None:
            a = self._an = _frozen(self.x_d_next_tuple)
        return a

    @property
    def usable(self) -> bool:
        """Valid and not stale: the reference can be tracked."""
        return self.valid and not self.stale

    def __repr__(self) -> str:
        return ("Reference(" + ", ".join(f"{k}={getattr(self, k)!r}" for k in (
            "x_d", "x_d_next", "next_source", "sample_index", "sample_time_ns", "age_ns", "valid",
            "stale", "peer_safe_state", "peer_restarts")) + ")")


def _frozen(values) -> np.ndarray:
    a = np.array(values, dtype=float)
    a.flags.writeable = False
    return a


_ZEROS = _frozen([0.0] * 6)
_ZEROS_T = (0.0,) * 6
_U32 = 1 << 32
_HALF = 1 << 31
_NONCES_KEPT = 8  # session nonces a link remembers for a reset (Link.reset)

# entries stored per sample: (sample_time_ns, sample_index, x tuple, flags, epoch);
# epoch counts the peer sessions seen by this link (not the wire nonce)
_T, _J, _X, _F, _S = range(5)

# where receive() finds the fields in Codec.decode_fields' tuple (StatePacket's order)
_ADMIT = slice(0, FIELD_NAMES.index("session") + 1)  # _admit_fields' arguments
_CHANNEL = slice(FIELD_NAMES.index("force"), FIELD_NAMES.index("model") + 1)
_J_FIELD = FIELD_NAMES.index("sample_index")
assert FIELD_NAMES[_ADMIT] == ("side", "seq", "sample_index", "sample_time_ns", "x", "flags", "session")
assert FIELD_NAMES[_CHANNEL] == ("force", "wave", "energy_j", "model")
# the largest surface stiffness (N/m) and damping (N s/m) a model may carry
MAX_MODEL_STIFFNESS_NPM = 1e6
MAX_MODEL_DAMPING_NSPM = 1e4


class Link:
    """Receiver of the peer's state packets (see the module docstring).

    Parameters
    ----------
    config : LinkConfig
        Mode, delays, limits and windows.
    h_s : float
        The control period, s (extrapolation, the limiter, sequence plausibility).
    peer : Side
        The side whose packets are taken; the other one's are ``wrong_side``.
    key : bytes or None
        The shared HMAC key: only packets with a valid tag are taken. None: tags refused.

    Attributes
    ----------
    received, accepted : int
        Packets received; packets taken.
    dropped : dict of str to int
        Packets dropped, by reason (every reason of ``common.wire.packet.REASONS``).
    lost, reordered, peer_restarts, safe_state_entries, conflicts, resets : int
        Event counters (module docstring).
    peer_force : tuple of 3 float
        The newest sample's force channel: interaction force, N, N, N m.
    peer_wave : tuple of 2 float
        Its wave variable.
    peer_energy_j : float
        Its cumulative energy input at the peer's port, J.
    peer_model : tuple of 5 float
        Its surface model (``StatePacket.model``): n_x, n_y, offset (m), N/m, N s/m.
    limiter : ReferenceLimiter
        The speed and acceleration limits on the reference.

    Raises
    ------
    ConfigError
        ``h_s`` is not a finite number > 0.
    """

    def __init__(self, config: LinkConfig, h_s: float, peer: Side, key: bytes | None = None):
        if isinstance(h_s, bool) or not isinstance(h_s, (int, float)) or not math.isfinite(h_s) or h_s <= 0:
            raise ConfigError("h_s", f"must be a finite number > 0, got {h_s!r}")
        self.config = config
        self.h_s = float(h_s)
        self.peer = Side(peer)
        self._h_ns = max(1, round(self.h_s * 1e9))
        self._key = key
        self._codec = Codec(key)
        self._keyed = key is not None
        self._decode = self._codec.decode_fields
        self._playout = config.mode == "playout"
        self._d_ns = round(config.playout_delay_ms * 1e6)
        self._d_auto = config.playout_auto
        self._d_set = False  # auto: D not yet taken from a measurement
        self._d_margin_ns = round(config.playout_margin_ms * 1e6)
        self._d_slew_ns = round(config.playout_slew_ms_per_s * 1e6)
        self._d_every = max(1, round(1.0 / h_s))  # adapt once per second of reference() calls
        self._d_calls = 0
        self._timeout_ns = round(config.watchdog_timeout_ms * 1e6)
        self._skew_ns = round(config.max_clock_skew_ms * 1e6)
        self._max_age_ns = round(config.max_age_ms * 1e6)
        self._max_abs = float(config.max_abs_state)

        self.received = 0
        self.accepted = 0
        self.dropped: dict[str, int] = {r: 0 for r in REASONS}
        self.lost = 0
        self.reordered = 0
        self.peer_restarts = 0
        self.safe_state_entries = 0
        self.next_sources: dict[str, int] = {"buffer": 0, "interpolated": 0, "extrapolated": 0, "none": 0}
        # the force channel of the newest sample (packet version 2): no playout, newest wins
        self.peer_force: tuple = (0.0, 0.0, 0.0)
        self.peer_wave: tuple = (0.0, 0.0)
        self.peer_energy_j = 0.0
        self.peer_model: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)

        # Resets: nonce -> sample time up to which its packets are "pre_reset" (Link.reset),
        # and the nonces this link took since its start or reset, with their first sample time
        self._pre_reset: dict[int, int] = {}
        self._nonces: dict[int, int] = {}
        self.resets = 0
        self._prior: dict = {}  # the counters of the sessions before the last reset (totals)

        # peer session: newest (time, index) seen, sequence tracking
        self._have_peer = False
        self._session = 0
        self._epoch = 0
        self._newest_t = 0
        self._newest_j = 0
        self._seq_w = config.seq_window
        self._seq_ring: list[int | None] = [None] * config.seq_window  # ring[ext % W] == ext: seen
        self._seq_x: list = [None] * config.seq_window  # the values that came with it
        # no key: a copy of a sequence number with other values is a forgery (conflict); the
        # stream is not trusted (the reference is stale) until this time
        self._distrust_until_ns = -1
        self.conflicts = 0
        self._seq_high = 0  # highest unwrapped sequence number of the session
        self._seq_first = 0  # first one of the session (reorders below it were never "lost")

        # current sample (x_d) and the playout buffer, sorted by sample time
        self._cur: tuple | None = None
        self._pending: deque[tuple] = deque()
        self._late_floor_t: int | None = None  # time of the newest released sample (this session)
        self._buf_cap = config.playout_buffer_size

        # watchdog
        self._stale = True
        self._last_fresh_ns = 0

        # delay window (ns), ring: an int64 array that numpy reads in place for the quantiles,
        # where a list would be converted at each call (timings: common/tools/bench/
        # BENCHMARKS.md, "Wire: link, packets, sender, limiter")
        self._delays = array("q", bytes(8 * config.delay_window))
        self._delay_i = 0
        self._delay_n = 0
        # arrivals stamped in [from, to] are the receiver's stall backlog (receiver_stalled)
        self._stall_from_ns = 0
        self._stall_to_ns = -1
        self._stall_guard_ns = round(config.stall_guard_ms * 1e6)
        # and so are samples sent before the stall ended whose delay is beyond the one
        # measured before it by more than the guard, whenever they are stamped
        self._stall_sent_before_ns = -(1 << 62)
        self._stall_delay_ns = 0
        self.delay_unmeasured = 0

        c = config
        self.limiter = ReferenceLimiter((c.max_speed_mps, c.max_speed_mps, c.max_rate_radps),
                                        (c.max_accel_mps2, c.max_accel_mps2, c.max_angular_accel_radps2),
                                        self.h_s, ("link.max_speed_mps", "link.max_accel_mps2"),
                                        (c.max_mean_speed_mps, c.max_mean_speed_mps, c.max_mean_rate_radps),
                                        (c.jitter_m, c.jitter_m, c.jitter_rad),
                                        ("link.max_mean_speed_mps", "link.jitter_m"))

        # reference() cache: arrays rebuilt only when (cur, next) change
        self._cache_cur: tuple | None = None
        self._cache_next: tuple | None = None
        self._cache = (_ZEROS_T, _ZEROS_T, "none")

    @property
    def bad(self) -> dict[str, int]:
        """Alias of ``dropped``."""
        return self.dropped

    @property
    def duplicates(self) -> int:
        """Packets dropped as ``duplicate``."""
        return self.dropped["duplicate"]

    # ------------------------------------------------------------------ receive
    def receive(self, data: bytes, now_ns: int) -> bool:
        """Decode, validate and store one packet. Never raises.

        Parameters
        ----------
        data : bytes-like
            The payload as received (anything: not bytes is ``not_bytes``).
        now_ns : int
            Arrival time, ns on the clock the peer stamps its samples with.

        Returns
        -------
        bool
            True if accepted; else it is counted in ``dropped`` under its reason.
        """
        self.received += 1
        try:
            fields = self._decode(data)
        except PacketError as exc:
            self.dropped[exc.reason] += 1
            return False
        try:
            force, wave, energy, model = fields[_CHANNEL]
            m = self._max_abs
            if not (-m <= force[0] <= m and -m <= force[1] <= m and -m <= force[2] <= m
                    and -m <= wave[0] <= m and -m <= wave[1] <= m and 0.0 <= energy <= m
                    and -1.0 <= model[0] <= 1.0 and -1.0 <= model[1] <= 1.0 and -m <= model[2] <= m
                    and 0.0 <= model[3] <= MAX_MODEL_STIFFNESS_NPM and 0.0 <= model[4] <= MAX_MODEL_DAMPING_NSPM):
                reason = "out_of_range"
            else:
                reason = self._admit_fields(now_ns, *fields[_ADMIT])
        except Exception:  # a bug must not stop a control loop; tests assert this stays 0
            reason = "internal_error"
        if reason is None:
            self.accepted += 1
            if fields[_J_FIELD] == self._newest_j:  # the newest sample: its force channel wins
                self.peer_force, self.peer_wave, self.peer_energy_j, self.peer_model = force, wave, energy, model
            return True
        self.dropped[reason] += 1
        return False

    def _admit_fields(self, now_ns: int, side: Side, seq: int, j: int, t: int, x: tuple, flags: int,
                      session: int) -> str | None:
        """None if the packet with these fields (in StatePacket order after ``now_ns``) is
        taken, else the drop reason."""
        if side != self.peer:
            return "wrong_side"
        delay = now_ns - t
        if delay < -self._skew_ns:
            return "from_future"
        if delay > self._max_age_ns:
            return "too_old"
        m = self._max_abs
        if not (-m <= x[0] <= m and -m <= x[1] <= m and -m <= x[2] <= m
                and -m <= x[3] <= m and -m <= x[4] <= m and -m <= x[5] <= m):
            return "out_of_range"
        pre = self._pre_reset
        if pre:
            until = pre.get(session)
            if until is not None and t <= until:
                return "pre_reset"  # sent before the reset (Link.reset)

        if not self._have_peer:
            self._new_session(now_ns, False, seq, j, t, x, flags, session)
        else:
            dt = t - self._newest_t
            same = session == self._session
            if same and dt > 0 and j == self._newest_j + 1 and seq == (self._seq_high + 1) & 0xFFFFFFFF:
                # fast path, the next packet of the stream in order (the common case): the
                # general branch below would find it plausible, not ahead, not a duplicate
                # (_track_seq: ext == high + 1, nothing lost) and newer than the newest
                ext = self._seq_high = self._seq_high + 1
                self._seq_ring[ext % self._seq_w] = ext
                self._seq_x[ext % self._seq_w] = x
                if (now_ns <= self._stall_to_ns or t < self._stall_sent_before_ns) \
                        and self._backlog(now_ns, t, delay):  # as in _note_delay
                    self.delay_unmeasured += 1
                else:
                    delays = self._delays
                    i = self._delay_i
                    delays[i] = delay
                    i += 1
                    self._delay_i = i if i < len(delays) else 0
                    if self._delay_n < len(delays):
                        self._delay_n += 1
                entry = (t, j, x, flags, self._epoch)
                if self._playout:
                    floor = self._late_floor_t
                    if floor is not None and t <= floor:
                        return "late"
                    pending = self._pending
                    if len(pending) >= self._buf_cap:
                        return "buffer_full"
                    if not pending or t >= pending[-1][_T]:
                        pending.append(entry)
                    else:
                        i = len(pending) - 1
                        while i >= 0 and pending[i][_T] > t:
                            i -= 1
                        pending.insert(i + 1, entry)
                else:
                    self._cur = entry
                self._newest_j = j
                self._newest_t = t
            elif not same and dt > 0 and not self._keyed and now_ns - self._last_fresh_ns <= self._timeout_ns:
                # without a key anyone can send a new nonce: it is taken only once the current
                # session has been silent for the watchdog period, never while it still talks
                return "session_busy"
            elif dt > 0 and (not same or j <= self._newest_j):
                self._new_session(now_ns, True, seq, j, t, x, flags, session)
            elif not same:
                if now_ns - self._last_fresh_ns > self._timeout_ns:
                    self._new_session(now_ns, True, seq, j, t, x, flags, session)  # peer back, its clock behind
                else:
                    return "stale"  # an old session's leftover or replay
            elif j > self._newest_j and dt <= 0:
                return "stale"  # inconsistent with the newest (a replay across a restart)
            elif j > self._newest_j and not self._seq_plausible(seq, j - self._newest_j, dt):
                # newer in index and time but the sequence number jumped out of the window
                # (a sender sends one packet per index): resynchronise on it rather than
                # drop every later packet of the stream as stale for ever
                self._new_session(now_ns, True, seq, j, t, x, flags, session)
            else:
                if j <= self._newest_j and self._seq_ahead(seq):
                    return "stale"  # an older sample with a newer sequence number: inconsistent
                reason = self._track_seq(seq, x)
                if reason is not None:
                    if reason == "conflict":
                        self._distrust(now_ns)
                    return reason
                self._note_delay(delay, now_ns, t)
                if self._playout:
                    floor = self._late_floor_t
                    if floor is not None and t <= floor:
                        return "late"
                    pending = self._pending
                    if len(pending) >= self._buf_cap:
                        return "buffer_full"
                    entry = (t, j, x, flags, self._epoch)
                    if not pending or t >= pending[-1][_T]:
                        pending.append(entry)
                    else:
                        i = len(pending) - 1
                        while i >= 0 and pending[i][_T] > t:
                            i -= 1
                        pending.insert(i + 1, entry)
                elif j > self._newest_j:
                    self._cur = (t, j, x, flags, self._epoch)
                else:
                    return "stale"  # older than the newest: reordered
                if j > self._newest_j:
                    self._newest_j = j
                    self._newest_t = t
        self._fresh(now_ns)
        return None

    def _note_delay(self, delay: int, now_ns: int, t: int) -> None:
        """Only packets of the stream (taken, or dropped as late / buffer_full) measure the
        delay that playout D follows: replays, duplicates and stale packets must not drag D
        towards max_age_ms. Arrivals stamped in the receiver's own stall do not measure it
        either (``receiver_stalled``)."""
        if self._backlog(now_ns, t, delay):
            self.delay_unmeasured += 1
            return
        self._delays[self._delay_i] = delay
        self._delay_i = (self._delay_i + 1) % len(self._delays)
        if self._delay_n < len(self._delays):
            self._delay_n += 1

    def _backlog(self, now_ns: int, t: int, delay: int) -> bool:
        """Stamped in the receiver's stall window, or sent before the stall ended and delayed
        beyond the delay before it (then the window extends a guard past this stamp: fresh
        samples queued behind a long backlog are backlog too). See ``receiver_stalled``."""
        if now_ns < self._stall_from_ns:
            return False
        if t < self._stall_sent_before_ns and delay > self._stall_delay_ns:
            self._stall_to_ns = max(self._stall_to_ns, now_ns + self._stall_guard_ns)
            return True
        if not self._delay_n:   # nothing measured yet: only a delay beyond D's start value is backlog
            return False
        return now_ns <= self._stall_to_ns

    def _new_session(self, now_ns: int, restart: bool, seq: int, j: int, t: int, x: tuple, flags: int,
                     session: int) -> None:
        self._note_delay(now_ns - t, now_ns, t)
        if restart:
            self.peer_restarts += 1
        self._have_peer = True
        self._session = session
        nonces = self._nonces
        if session not in nonces:  # its first sample time: kept over resynchronisations
            if len(nonces) >= _NONCES_KEPT:
                del nonces[next(iter(nonces))]
            nonces[session] = t
        self._newest_t = t
        self._newest_j = j
        self._seq_high = self._seq_first = seq
        self._seq_ring = [None] * self._seq_w  # the old session's numbers mean nothing now
        self._seq_ring[seq % self._seq_w] = seq
        self._seq_x = [None] * self._seq_w
        self._seq_x[seq % self._seq_w] = x
        self._epoch += 1
        entry = (t, j, x, flags, self._epoch)
        if self._playout:
            self._pending.clear()  # the old session's pending samples are superseded
            self._late_floor_t = None
            self._pending.append(entry)
        else:
            self._cur = entry

    def reset(self, now_ns: int) -> None:
        """A run-level reset (both sides get the command).

        The link starts over as a new one (its per-session counters included; ``totals``
        keeps the counts since it was made) but drops the peer's packets
        sent before the reset, by nonce: the nonces it had take the drop reason
        ``pre_reset`` for packets stamped up to ``now_ns + reset_grace_ms +
        max_clock_skew_ms``. Not for the current nonce if its first packet is stamped within
        that margin before ``now_ns``: the peer's own post-reset stream (its reset came
        first) or a new process. Entries whose bound is older than ``max_age_ms`` are given
        up: their packets are ``too_old`` anyway. See "Resets" in the module docstring.

        Parameters
        ----------
        now_ns : int
            Time of the reset, ns on the receiver's clock.
        """
        c = self.config
        margin = round((c.reset_grace_ms + c.max_clock_skew_ms) * 1e6)
        until = now_ns + margin
        keep = {n: u for n, u in self._pre_reset.items() if u >= now_ns - self._max_age_ns}
        for nonce, first_t in self._nonces.items():
            if nonce == self._session and self._have_peer and first_t >= now_ns - margin:
                continue  # the peer's stream began around the reset: already post-reset
            keep[nonce] = until
        while len(keep) > 2 * _NONCES_KEPT:  # bounded: the oldest bounds go first
            del keep[min(keep, key=keep.__getitem__)]
        resets = self.resets + 1
        prior = self.totals()
        self.__init__(c, self.h_s, self.peer, self._key)
        self._pre_reset = keep
        self.resets = resets
        self._prior = prior

    def totals(self) -> dict:
        """The counters since the link was made, across its resets (``reset`` starts the
        per-session ones over; these keep the evidence of what came before).

        Returns
        -------
        dict
            ``received``, ``accepted``, ``lost``, ``reordered``, ``peer_restarts``,
            ``safe_state_entries``, ``conflicts``, ``delay_unmeasured``, ``implausible``,
            ``limited`` (int) and ``dropped`` (reason -> int).
        """
        prior = self._prior
        out = {k: prior.get(k, 0) + getattr(self, k) for k in _TOTALED}
        out["implausible"] = prior.get("implausible", 0) + self.limiter.implausible
        out["limited"] = prior.get("limited", 0) + self.limiter.limited
        before = prior.get("dropped", {})
        out["dropped"] = {r: before.get(r, 0) + n for r, n in self.dropped.items()}
        return out

    def carry_totals(self, old: "Link") -> None:
        """Count ``old``'s totals in this link's (a side that replaces its link after a
        divergence keeps the evidence).

        Parameters
        ----------
        old : Link
            The link being replaced.
        """
        self._prior = old.totals()

    def _unwrap(self, seq: int) -> int:
        high = self._seq_high
        return high + ((seq - high + _HALF) % _U32) - _HALF  # nearest to high modulo 2^32

    def _seq_plausible(self, seq: int, dj: int, dt_ns: int) -> bool:
        """A packet ``dj`` indices and ``dt_ns`` newer than the newest: its sequence number
        is ahead of the highest seen (a sender numbers its packets in index order), by at
        most the index gap (and the time gap in steps) plus the window. A newer index with
        an older sequence number means the newest was forged or left over: resynchronise."""
        d = self._unwrap(seq) - self._seq_high
        return 0 < d <= min(dj, dt_ns // self._h_ns + 1) + self._seq_w

    def _seq_ahead(self, seq: int) -> bool:
        return self._unwrap(seq) > self._seq_high

    def _distrust(self, now_ns: int) -> None:
        """Two packets with one sequence number and different values: one of them is forged
        (a sender numbers each sample once). Without a key nothing tells which: the stream is
        not trusted, the reference stale (the side's safe state), for the watchdog period."""
        self.conflicts += 1
        if not self._keyed:
            self._distrust_until_ns = now_ns + self._timeout_ns

    def _track_seq(self, seq: int, x: tuple) -> str | None:
        """Sequence bookkeeping (u32 wrap-aware); a drop reason for duplicates and for
        conflicting copies (same number, other values)."""
        high = self._seq_high
        ext = high + ((seq - high + _HALF) % _U32) - _HALF  # nearest to high modulo 2^32
        ring = self._seq_ring
        w = self._seq_w
        if ext > high:
            self.lost += ext - high - 1
            self._seq_high = ext
            ring[ext % w] = ext
            self._seq_x[ext % w] = x
            return None
        if ext <= high - w:
            return "stale"  # too old to tell a duplicate from a reorder
        if ring[ext % w] == ext:
            seen = self._seq_x[ext % w]
            return "duplicate" if seen is None or seen is x or seen == x else "conflict"
        ring[ext % w] = ext
        self._seq_x[ext % w] = x
        self.reordered += 1
        if ext > self._seq_first:
            self.lost -= 1  # counted as a gap when the higher one came
        return None  # below the session's first: never counted as lost

    def _fresh(self, now_ns: int) -> None:
        if not self._stale and now_ns - self._last_fresh_ns > self._timeout_ns:
            self.safe_state_entries += 1  # expired between two reference() calls
        self._stale = False
        self._last_fresh_ns = now_ns

    # ---------------------------------------------------------------- reference
    def _watchdog(self, now_ns: int) -> bool:
        if not self._stale and now_ns - self._last_fresh_ns > self._timeout_ns:
            self._stale = True
            self.safe_state_entries += 1
        return self._stale

    def _advance(self, now_ns: int):
        """Watchdog, playout release and the next-source count at ``now_ns``: (stale, cur);
        ``self._cache`` holds (x_d, x_d_next, source) of ``cur`` (tuples)."""
        stale = self._stale
        if not stale and now_ns - self._last_fresh_ns > self._timeout_ns:
            stale = self._stale = True
            self.safe_state_entries += 1
        if now_ns < self._distrust_until_ns:
            stale = True  # a forgery was seen (no key): not trusted for now
        nxt = None
        if self._playout:
            if self._d_auto:
                if self._d_set:
                    c = self._d_calls + 1
                    if c < self._d_every:
                        self._d_calls = c
                    else:
                        self._adapt_playout_delay()
                else:
                    self._adapt_playout_delay()
            pending = self._pending
            release_t = now_ns - self._d_ns
            cur = self._cur
            while pending and pending[0][0] <= release_t:
                cur = pending.popleft()
            if cur is not self._cur:
                self._cur = cur
                self._late_floor_t = cur[0]
            if pending:
                nxt = pending[0]
        cur = self._cur
        if cur is None:
            self.next_sources["none"] += 1
            return stale, None
        if cur is not self._cache_cur or nxt is not self._cache_next:
            self._cache = self._values(cur, nxt)
            self._cache_cur = cur
            self._cache_next = nxt
        self.next_sources[self._cache[2]] += 1
        return stale, cur

    def receiver_stalled(self, from_ns: int, to_ns: int) -> None:
        """Tell the link that its receiver did not run from ``from_ns`` to ``to_ns``.

        The receiver's loop missed deadlines. The packets that reached it meanwhile are
        stamped when it runs again, the backlog within a few ms of ``to_ns``, so their
        measured delay is the stall, not the network's: packets stamped up to
        ``stall_guard_ms`` after ``to_ns`` are used but do not move playout D (one stall
        would otherwise raise D for the whole delay window and the slew after it).

        A stall no longer than ``stall_guard_ms`` opens no window: it delays at most as many
        packets as it lasted periods (20 at 1 kHz), by at most its own length, fewer than the
        1 % tail of the delay window (4,096) that D's p99 reads. A window per short miss
        would not do: for a receiver that misses every other deadline the windows would
        merge into one that never closes, nothing would be measured, and D would stay put
        while the network's delay rose.

        A long stall's backlog takes longer than the guard to reach the link, so a sample sent
        before ``to_ns`` whose delay exceeds the last one measured before the stall by more
        than ``stall_guard_ms`` is backlog too, whenever it is stamped, and extends the window
        to a guard past its stamp (this covers the samples sent after the stall that queued
        behind the backlog). Samples in flight over a network delay that did not change keep
        measuring it. Before any delay is measured (a link just started or reset) the
        reference is D's start value (``playout_delay_ms``) and the window alone makes no
        sample backlog; otherwise, after a stall, every packet in flight would be backlog.
        Measured backlogs: common/tools/bench/BENCHMARKS.md, "Wire: link, packets, sender,
        limiter".

        Parameters
        ----------
        from_ns, to_ns : int
            Start and end of the stall, ns on the receiver's clock.
        """
        if to_ns - from_ns <= self._stall_guard_ns:
            return
        merged = self._stall_to_ns >= from_ns
        self._stall_from_ns = min(from_ns, self._stall_from_ns) if merged else from_ns
        end = to_ns + self._stall_guard_ns
        self._stall_to_ns = max(self._stall_to_ns, end) if merged else end  # keep an extension
        if not merged:  # the delay before the stall (before any: D's start value)
            last = self._delays[self._delay_i - 1] if self._delay_n else self._d_ns
            self._stall_delay_ns = max(0, last) + self._stall_guard_ns
        self._stall_sent_before_ns = to_ns

    def inherit_stall(self, old: "Link") -> None:
        """Take ``old``'s receiver-stall window (``receiver_stalled``).

        For a side that replaces its link after a divergence, typically right after the
        long stall that made it diverge: the stall's backlog still arriving is then backlog
        here too. Otherwise the fresh link would take a backlog packet's delay for its first
        measurement and, while the receiver kept missing deadlines (every later sample in a
        stall window), keep D there (common/tools/bench/BENCHMARKS.md, "Wire: link, packets,
        sender, limiter").

        Parameters
        ----------
        old : Link
            The link being replaced.
        """
        self._stall_from_ns = old._stall_from_ns
        self._stall_to_ns = old._stall_to_ns
        self._stall_sent_before_ns = old._stall_sent_before_ns
        self._stall_delay_ns = old._stall_delay_ns

    def reference(self, now_ns: int, origin=None) -> Reference:
        """X_d(j), X_d(j+1) and link health now.

        Parameters
        ----------
        now_ns : int
            The controller's step time, ns on the shared clock.
        origin : sequence of 6 float or None
            What the receiver tracked before the first sample (its start pose): the
            limiter approaches the first sample from it (``ReferenceLimiter.step``).

        Returns
        -------
        Reference
            The limited reference (``limiter``) and the link's health.
        """
        stale, cur = self._advance(now_ns)
        if cur is None:
            return Reference(_ZEROS, _ZEROS, "none", 0, 0, 0, False, stale, False, self.peer_restarts)
        x_d, x_next, source = self._cache
        x_d, x_next = self.limiter.step(x_d, x_next, now_ns, origin)
        t = cur[_T]
        return Reference(x_d, x_next, source, cur[_J], t, now_ns - t, True, stale,
                         bool(cur[_F] & FLAG_SAFE_STATE), self.peer_restarts)

    def hold(self, x0: tuple, now_ns: int) -> tuple:
        """``hold_reference`` on tuples, without a ``Reference``; the same counters and
        state changes as ``reference``.

        Parameters
        ----------
        x0 : tuple of 6 float
            The start pose (chi, chi_dot), returned until the first sample; the limiter
            approaches the first sample from it.
        now_ns : int
            The controller's step time, ns on the shared clock.

        Returns
        -------
        x_d, x_d_next : tuple of 6 float
            X_d(j) and X_d(j+1): m, m, rad, m/s, m/s, rad/s.
        safe : bool
            The link is stale: the side should enter its safe state.
        """
        stale, cur = self._advance(now_ns)
        if cur is None:
            return x0, x0, False
        c = self._cache
        x_d, x_next = self.limiter.step(c[0], c[1], now_ns, x0)
        return x_d, x_next, stale

    def _values(self, cur: tuple, nxt: tuple | None) -> tuple[tuple, tuple, str]:
        x = cur[_X]
        if nxt is not None and nxt[_S] == cur[_S] and nxt[_J] > cur[_J]:
            gap = nxt[_J] - cur[_J]
            if gap == 1:
                return x, nxt[_X], "buffer"
            xn = nxt[_X]
            return x, tuple([a + (b - a) / gap for a, b in zip(x, xn)]), "interpolated"
        h = self.h_s
        nx = (x[0] + h * x[3], x[1] + h * x[4], x[2] + h * x[5], x[3], x[4], x[5])
        if (nx[0] * 0.0 + nx[1] * 0.0 + nx[2] * 0.0) != 0.0:  # overflow (absurd h_s): hold
            nx = x
        return x, nx, "extrapolated"

    def _adapt_playout_delay(self) -> None:
        if self._delay_n == 0:
            return
        if not self._d_set:  # first measurement: start from it
            self._d_ns = max(0, self._delays[(self._delay_i - 1) % len(self._delays)]) + self._d_margin_ns
            self._d_set = True
            return
        self._d_calls += 1
        if self._d_calls < self._d_every:
            return
        self._d_calls = 0
        target = max(0, self.delay_quantile_ns(0.99)) + self._d_margin_ns
        if target > self._d_ns:
            self._d_ns = target
        else:
            self._d_ns = max(target, self._d_ns - self._d_slew_ns)

    @property
    def playout_delay_ns(self) -> int:
        """D in force now, ns (playout mode)."""
        return self._d_ns

    # -------------------------------------------------------------------- stats
    def delay_quantile_ns(self, q: float) -> int | None:
        """A quantile of the measured one-way delay over the delay window.

        Parameters
        ----------
        q : float
            The quantile, in [0, 1].

        Returns
        -------
        int or None
            The delay, ns; None before the first measurement.
        """
        n = self._delay_n
        if n == 0:
            return None
        return int(ring_quantiles(self._delays, n, (q,))[0])

    def _delay_p50_p99_ns(self) -> tuple[int | None, int | None]:
        n = self._delay_n
        if n == 0:
            return None, None
        p50, p99 = ring_quantiles(self._delays, n)
        return int(p50), int(p99)

    def stats(self) -> dict:
        """Counters and health for telemetry.

        Returns
        -------
        dict
            Plain data: the counters, ``dropped`` by reason, the delay's p50 and p99
            (``delay_p50_ms``, ``delay_p99_ms``, ms), playout D (``playout_delay_ms``, ms, or
            None in latest mode), the buffer's fill, the limiter's counts; all of these since
            the last reset, and ``total``: the counters since the link was made (``totals``).
        """
        p50, p99 = self._delay_p50_p99_ns()
        return {
            "received": self.received,
            "accepted": self.accepted,
            "dropped": dict(self.dropped),
            "dropped_total": sum(self.dropped.values()),
            "lost": self.lost,
            "reordered": self.reordered,
            "duplicates": self.duplicates,
            "peer_restarts": self.peer_restarts,
            "safe_state_entries": self.safe_state_entries,
            "stale": self._stale,
            "delay_p50_ms": None if p50 is None else p50 / 1e6,
            "delay_p99_ms": None if p99 is None else p99 / 1e6,
            "delay_samples": self._delay_n,
            "delay_unmeasured": self.delay_unmeasured,
            "buffered": len(self._pending),
            "next_sources": dict(self.next_sources),
            "mode": self.config.mode,
            "playout_delay_ms": self._d_ns / 1e6 if self._playout else None,
            "conflicts": self.conflicts,
            "resets": self.resets,
            "pre_reset_nonces": len(self._pre_reset),
            "implausible": self.limiter.implausible,
            "limited": self.limiter.limited,
            "total": self.totals(),
        }


_TOTALED = ("received", "accepted", "lost", "reordered", "peer_restarts", "safe_state_entries", "conflicts",
            "delay_unmeasured")


def hold_reference(link: Link, x0: np.ndarray, now_ns: int):
    """What a side tracks: the start pose until the first sample, then the link's reference.

    Parameters
    ----------
    link : Link
        The side's link.
    x0 : ndarray of 6 float
        The start pose (chi, chi_dot): m, m, rad, m/s, m/s, rad/s.
    now_ns : int
        The controller's step time, ns on the shared clock.

    Returns
    -------
    x_d, x_d_next : ndarray of 6 float
        X_d(j) and X_d(j+1); ``x0`` twice before the first sample.
    safe : bool
        The link is stale (never before the first sample: nothing was lost yet).
    """
    ref = link.reference(now_ns, x0)
    if not ref.valid:
        return x0, x0, False
    return ref.x_d, ref.x_d_next, ref.stale

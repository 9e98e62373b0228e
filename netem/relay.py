"""`bilateral netem`: the Zenoh relay that puts an emulated network between the sides.

``master/state`` -> Emulator(m2s) -> ``net/master/state`` and ``slave/state`` ->
Emulator(s2m) -> ``net/slave/state``. Each direction has its own ``netem.core.Emulator``
seeded from ``scenario.network.seed`` (the same seeds as the lockstep simulator).

Threads: zenoh's callback threads only ``send`` arrivals into the emulators (under one
lock, stamped with the monotonic clock read inside the lock so the emulators' time never
goes backwards) and wake the release thread when the new packet is due sooner than what
it waits for. The release thread sleeps until the spin window before the earliest due time,
spins, polls both emulators and publishes what is due, and goes on without sleeping while the
next due time of either direction is within the window (``Relay.release_burst``); the release
error (actual publish time - due time) is kept for p50/p99/max. The window follows how late
the thread's timed sleeps wake (``common.runtime.loop.AdaptiveSpin``: the p99 lateness minus
``--spin-allowance-us``, at least the median, at most ``--spin-us``). A stats thread publishes ``netem/stats`` at 10 Hz.

Live reconfiguration on ``netem/config``: JSON ``{"m2s": "delay 100ms 10ms" | {"delay_ms":
120, ...}, "s2m": ...}``; text replaces a direction's impairment, a table is merged onto the
current one. A config message is tagged with the shared key as every command is
(``common.runtime.commands``): an untagged, forged or replayed one changes nothing and is
counted by reason (``commands.dropped``). An invalid one, or one beyond ``RelayBounds``,
changes nothing, is counted (``config_errors``) and reported (``last_config_error``) in the
stats; it never stops the relay.

Arrivals are checked before they are queued (``Relay.arrive`` with a ``codec``): at most
``RelayBounds.max_payload_bytes`` long (``long``), a valid state packet for the relay's key
(``Codec.decode_fields``: CRC, tag ...), of the direction's side (``wrong_side``), and, with a
key, newer than the last packet of its sender session (``replayed``: a replay of a captured
packet). What fails is dropped and counted by reason (``refused`` per direction) and never takes
a place in the emulator's queue, so a flood of forged or replayed packets cannot push the real
ones out.
"""
from __future__ import annotations

import argparse
import gc
import json
import threading
import time
from array import array

from dataclasses import dataclass

from common.dataclass_io import from_dict, json_safe, merge, to_dict
from common.errors import ConfigError, UserError
from common.quantiles import ring_quantiles
from common.runtime.endpoints import zenoh_config_for
from common.runtime.shell import add_common_arguments, close_quietly, load_from_args
from common.seeds import derive_seeds
from common.wire.packet import FIELD_NAMES, TAGGED_PACKET_SIZE, PacketError, Side
from netem.core import Emulator, Impairment, delay_percentiles_ms
from netem.network import NetworkFlags, add_network_arguments

DIRECTIONS = ("m2s", "s2m")
STATS_RATE_HZ = 10.0
PERCENTILE_RATE_HZ = 1.0   # the stats' delay and release-error percentiles (Relay.stats)
# the release error a wake-up may keep at its p99 (AdaptiveSpin), of the 250 us target
SPIN_ALLOWANCE_US = 150.0
_SIDE, _SEQ, _SESSION = (FIELD_NAMES.index(n) for n in ("side", "seq", "session"))
SIDE_OF = {"m2s": Side.MASTER, "s2m": Side.SLAVE}
SESSIONS_KEPT = 64   # sender sessions (nonces) per direction whose last seq the relay remembers


@dataclass(frozen=True)
class RelayBounds:
    """What the relay accepts of an emulator setting and of an arrival, so that its memory
    stays bounded whatever a command asks for: a direction queues at most
    ``max_limit_packets`` payloads of at most ``max_payload_bytes``.

    Parameters
    ----------
    max_delay_ms : float
        The most ``delay_ms + jitter_ms`` and ``slot_max_delay_ms`` may be, ms. 10 s: twenty
        times the sides' 500 ms watchdog, far beyond any delay a bilateral controller is run
        through; at 1 kHz it keeps 10,000 packets in flight per direction.
    max_limit_packets : int
        The most ``limit_packets`` may be, packets: 10x the packets in flight at
        ``max_delay_ms`` and 1 kHz (room for duplication and a rate's queue).
    max_payload_bytes : int
        The longest arrival queued, bytes: twice a tagged state packet
        (``TAGGED_PACKET_SIZE``), room for one more packet version; a valid packet is
        ``PACKET_SIZE`` or ``TAGGED_PACKET_SIZE`` long.
    """

    max_delay_ms: float = 10_000.0
    max_limit_packets: int = 100_000
    max_payload_bytes: int = 2 * TAGGED_PACKET_SIZE

    def check(self, imp: Impairment, where: str = "netem") -> None:
        """Raise ConfigError naming the field of ``imp`` beyond these bounds, and why."""
        if imp.delay_ms + imp.jitter_ms > self.max_delay_ms:
            field = "delay_ms" if imp.jitter_ms == 0 else "delay_ms + jitter_ms"
            raise ConfigError(f"{where}.{field}", f"{imp.delay_ms + imp.jitter_ms:g} ms is beyond the relay's "
                              f"max_delay_ms {self.max_delay_ms:g} ms (a delay that long only holds the "
                              f"slave in its safe state, and fills the relay's memory)")
        slot = max(imp.slot_min_delay_ms or 0.0, imp.slot_max_delay_ms or 0.0)
        if slot > self.max_delay_ms:
            raise ConfigError(f"{where}.slot_max_delay_ms", f"{slot:g} ms is beyond the relay's max_delay_ms "
                              f"{self.max_delay_ms:g} ms")
        if imp.limit_packets > self.max_limit_packets:
            raise ConfigError(f"{where}.limit_packets", f"{imp.limit_packets} packets is beyond the relay's "
                              f"max_limit_packets {self.max_limit_packets} (each queued packet holds memory; "
                              f"{self.max_delay_ms:g} ms at 1 kHz queues {int(self.max_delay_ms)})")


def _seq_newer(seq: int, last: int) -> bool:
    """``seq`` after ``last`` in u32 serial arithmetic (wraps at 2^32)."""
    return 0 < (seq - last) & 0xFFFFFFFF < 0x80000000


def apply_config(current: Impairment, value) -> Impairment:
    """The impairment ``value`` (tc-netem text, or a table merged onto ``current``) asks for.
    Raises ConfigError naming the field."""
    if isinstance(value, str):
        return Impairment.from_netem(value)
    if isinstance(value, dict):
        return from_dict(Impairment, merge({k: v for k, v in to_dict(current).items() if v is not None}, value))
    raise ConfigError("netem", f"must be tc-netem text or a table of Impairment fields, got {type(value).__name__}")


def parse_config_message(data: bytes, current: dict[str, Impairment],
                         bounds: RelayBounds | None = None) -> dict[str, Impairment]:
    """New impairments per direction from one ``netem/config`` message (all or nothing);
    beyond ``bounds`` (default ``RelayBounds()``) is a ConfigError that says which bound."""
    bounds = bounds or RelayBounds()
    try:
        msg = json.loads(bytes(data))
    except (ValueError, TypeError, UnicodeDecodeError) as exc:
        raise ConfigError("netem/config", f"not JSON: {exc}") from None
    if not isinstance(msg, dict) or not msg:
        raise ConfigError("netem/config", 'must be a JSON object like {"m2s": "delay 100ms"}')
    unknown = set(msg) - set(DIRECTIONS)
    if unknown:
        raise ConfigError("netem/config", f"unknown keys {sorted(unknown)} (known: m2s, s2m)")
    out = {}
    for d, value in msg.items():
        try:
            out[d] = apply_config(current[d], value)
        except ConfigError as exc:
            raise ConfigError(f"{d}.{exc.field}", exc.reason) from None
        except (ValueError, TypeError) as exc:
            raise ConfigError(d, str(exc)) from None
        bounds.check(out[d], d)
    return out


class ReleaseErrors:
    """Release error samples (ns) in a ring; p50/p90/p99 over the ring, max over the run. The
    default ring holds 65 s of both directions at 1 kHz: a bench run's whole 60 s, not its
    last 10 s, where one host stall could set the p99."""

    def __init__(self, window: int = 1 << 17):
        self._a = array("q", bytes(8 * window))
        self._n = 0
        self._w = window
        self.max_ns = 0

    def add(self, err_ns: int) -> None:
        self._a[self._n % self._w] = err_ns
        self._n += 1
        if err_ns > self.max_ns:
            self.max_ns = err_ns

    @property
    def count(self) -> int:
        return self._n

    def snapshot(self) -> "ReleaseErrors":
        """A copy, for ``stats`` away from the release thread's lock."""
        c = ReleaseErrors.__new__(ReleaseErrors)
        c._a, c._n, c._w, c.max_ns = array("q", self._a), self._n, self._w, self.max_ns
        return c

    def stats(self) -> dict:
        n = min(self._n, self._w)
        if not n:
            return {"p50": None, "p90": None, "p99": None, "max": None, "n": 0}
        p50, p90, p99 = ring_quantiles(self._a, n=n, qs=(0.5, 0.9, 0.99))
        return {"p50": p50 / 1e3, "p90": p90 / 1e3, "p99": p99 / 1e3, "max": self.max_ns / 1e3, "n": self._n}


class Relay:
    """The two emulated directions and their release thread; transport injected
    (``publish(direction, bytes)``), so it runs without Zenoh in tests."""

    def __init__(self, network, publish, spin_us: float = 200.0, clock_ns=time.monotonic_ns,
                 on_release=None, realtime: bool = False,
                 spin_allowance_us: float | None = SPIN_ALLOWANCE_US, *, codec=None,
                 commands=None, config_key: str = "bilateral/default/netem/config",
                 bounds: RelayBounds | None = None):
        """``codec``: a ``common.wire.packet.Codec`` with the sides' key: arrivals are checked
        before they are queued (module docstring); None queues any payload up to
        ``bounds.max_payload_bytes`` (unit tests). ``commands``: the ``CommandVerifier`` of
        ``netem/config`` messages (``config_key``); None accepts untagged ones only (no key)."""
        from common.runtime.commands import CommandVerifier

        self.bounds = bounds = bounds or RelayBounds()
        for d in DIRECTIONS:   # the scenario's own settings are held to the same bounds
            bounds.check(getattr(network, d), f"network.{d}")
        self.codec = codec
        self.commands = commands if commands is not None else CommandVerifier(None)
        self.config_key = config_key
        self.refused = {d: {} for d in DIRECTIONS}   # arrivals dropped before the queue, by reason
        self._sessions = {d: {} for d in DIRECTIONS}   # sender nonce -> its last seq queued
        seed_m2s, seed_s2m = derive_seeds(network.seed, 2)   # as the lockstep
        self.emulators = {"m2s": Emulator(network.m2s, seed_m2s), "s2m": Emulator(network.s2m, seed_s2m)}
        self.publish = publish
        self.on_release = on_release
        self.spin_ns = int(spin_us * 1e3)
        from common.runtime.loop import AdaptiveSpin
        self.spin = AdaptiveSpin(self.spin_ns, None if spin_allowance_us is None else int(spin_allowance_us * 1e3),
                                 out_of_reach="max")   # its release error is the emulator's accuracy
        self.spin_total_ns = 0
        self._percentiles: dict = {}   # the last computed (stats)
        self.wakes = 0
        self.clock_ns = clock_ns
        self.cond = threading.Condition()
        self._waiting_until: int | None = None
        self.errors = ReleaseErrors()
        self.config_errors = 0
        self.config_applied = 0  # valid config messages (the dashboard tells a user "applied")
        self.last_config_error: str | None = None
        self.received = {d: 0 for d in DIRECTIONS}
        self.published = {d: 0 for d in DIRECTIONS}
        self.publish_errors = 0
        self._stop = False
        self._thread: threading.Thread | None = None
        self.realtime = realtime
        self.realtime_message = "not requested"

    # -- arrivals (zenoh threads) ----------------------------------------------------
    def _refuse(self, direction: str, reason: str) -> None:
        r = self.refused[direction]
        r[reason] = r.get(reason, 0) + 1

    def arrive(self, direction: str, payload: bytes) -> bool:
        """Queue one arrival in ``direction``'s emulator; False if refused (counted by reason)."""
        if len(payload) > self.bounds.max_payload_bytes:
            with self.cond:
                self._refuse(direction, "long")
            return False
        codec = self.codec
        if codec is not None:
            try:   # outside the lock: the tag's HMAC holds up neither arrivals nor releases
                fields = codec.decode_fields(payload)
            except PacketError as exc:
                with self.cond:
                    self._refuse(direction, exc.reason)
                return False
            side, seq, nonce = fields[_SIDE], fields[_SEQ], fields[_SESSION]
        with self.cond:
            if codec is not None and side is not SIDE_OF[direction]:
                self._refuse(direction, "wrong_side")
                return False
            if codec is not None and codec.key is not None:
                # a replayed packet (one already queued, or older than the last of its session)
                # is refused here: a flood of the sender's own captured packets would otherwise
                # pass the tag check and fill the queue. Only with a key: without one anybody
                # can make a packet with the sender's nonce and a far-ahead seq, and the filter
                # would then refuse the sender's own next packets (the side's link, which
                # looks at more than the seq, judges keyless streams)
                sessions = self._sessions[direction]
                last = sessions.get(nonce)
                if last is not None and not _seq_newer(seq, last):
                    self._refuse(direction, "replayed")
                    return False
                if last is None and len(sessions) >= SESSIONS_KEPT:
                    del sessions[next(iter(sessions))]   # the oldest session
                sessions[nonce] = seq
            em = self.emulators[direction]
            em.send(payload, self.clock_ns())
            self.received[direction] += 1
            due = em.next_due_ns()
            w = self._waiting_until
            if due is not None and (w is None or due < w):
                self.cond.notify()
        return True

    def configure(self, data: bytes, attachment: bytes | None = None) -> bool:
        """Apply one ``netem/config`` message; False if its tag (``commands``, counted there)
        or its settings (``config_errors``) refuse it."""
        if self.commands.check(self.config_key, data, attachment) is not None:
            return False
        with self.cond:
            current = {d: em.impairment for d, em in self.emulators.items()}
        try:
            new = parse_config_message(data, current, self.bounds)
        except ConfigError as exc:
            with self.cond:
                self.config_errors += 1
                self.last_config_error = str(exc)[:300]
            return False
        with self.cond:
            now = self.clock_ns()
            for d, imp in new.items():
                self.emulators[d].reconfigure(imp, now)
            self.config_applied += 1
            self.cond.notify()
        return True

    # -- release thread -----------------------------------------------------------------
    def _next_due(self) -> int | None:
        dues = [d for d in (em.next_due_ns() for em in self.emulators.values()) if d is not None]
        return min(dues) if dues else None

    def run_release(self) -> None:
        if self.realtime:
            from common.runtime.loop import set_realtime_priority
            _, self.realtime_message = set_realtime_priority()
        clock = self.clock_ns
        spin = self.spin
        while not self._stop:
            with self.cond:
                due = self._next_due()
                now = clock()
                spin_ns = spin.update()
                if due is None or due - now > spin_ns:
                    self._waiting_until = due
                    timeout = 0.05 if due is None else min(0.05, (due - spin_ns - now) / 1e9)
                    if not self.cond.wait(timeout) and due is not None and timeout < 0.05:
                        spin.add(clock() - (due - spin_ns))   # a timed wake-up: how late it was
                    self._waiting_until = None
                    continue
            self.release_burst()

    def release_burst(self) -> int:
        """One wake-up's releases, both directions: spin to the earliest due time, publish
        what is due, and go on so (spinning, with no sleep in between) while the next due
        time in either direction is within the spin window (``spin.spin_ns``) of now. Never
        before a packet's due time. Returns how many packets were published."""
        clock = self.clock_ns
        n = 0
        self.wakes += 1
        while not self._stop:
            with self.cond:
                due = self._next_due()
            if due is None:
                return n
            t = clock()
            if due - t > self.spin.spin_ns:
                return n
            if t < due:
                self.spin_total_ns += due - t
            while clock() < due:   # spin the last stretch, outside the lock
                pass
            with self.cond:
                now = clock()
                out = [(d, em.poll_timed(now)) for d, em in self.emulators.items()]
            for d, items in out:
                for due_ns, payload in items:
                    t = clock()
                    try:
                        self.publish(d, payload)
                        self.published[d] += 1
                    except Exception:
                        self.publish_errors += 1
                    n += 1
                    self.errors.add(t - due_ns)
                    if self.on_release is not None:
                        self.on_release(d, payload)
        return n

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run_release, name="netem-release", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop = True
        with self.cond:
            self.cond.notify()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def stats(self, percentiles: bool = True) -> dict:
        """Counters, delays and release errors. The percentiles (p50/p99 of each direction's
        last 65536 delays, p50/p90/p99 of 2^17 release errors) are the costly part (their cost:
        see common/tools/bench/BENCHMARKS.md, "Network emulator and relay");
        ``percentiles=False`` repeats the last computed ones (None before the first), for a
        caller that publishes more often than they can change."""
        # Under the lock only what is cheap: the counters and a copy of each delay ring.
        # The percentiles would hold up arrivals and releases. Outside it numpy still holds
        # the GIL while it partitions, so the release thread waits for the whole partition:
        # the reason they are computed once a second.
        with self.cond:
            out = {}
            rings = {}
            for d, em in self.emulators.items():
                imp = em.impairment
                out[d] = {**em.stats(percentiles=False), "netem": imp.to_netem(), "impairment": to_dict(imp),
                          "received": self.received[d], "published": self.published[d],
                          "refused": dict(self.refused[d])}
                if percentiles:
                    rings[d] = em.delay_samples()
            out["config_errors"] = self.config_errors
            out["config_applied"] = self.config_applied
            out["last_config_error"] = self.last_config_error
            out["publish_errors"] = self.publish_errors
            out["commands"] = self.commands.stats()
            errors = self.errors.snapshot() if percentiles else None
            max_ns, n_errors = self.errors.max_ns, self.errors.count
        if percentiles:
            pct = {d: delay_percentiles_ms(ring) for d, ring in rings.items()}
            pct["release_error_us"] = errors.stats()
            self._percentiles = pct
        pct = self._percentiles
        for d in self.emulators:
            out[d]["delay_ms_p50"], out[d]["delay_ms_p99"] = pct.get(d, (None, None))
        re = dict(pct.get("release_error_us") or {"p50": None, "p90": None, "p99": None})
        re["max"], re["n"] = (max_ns / 1e3 if n_errors else None), n_errors   # always current
        out["release_error_us"] = re
        sp = self.spin
        out["spin"] = {"spin_us": sp.spin_ns / 1e3, "wakes": self.wakes, "spin_s": self.spin_total_ns / 1e9,
                       "sleep_late_p50_us": None if sp.late_p50_ns is None else sp.late_p50_ns / 1e3,
                       "sleep_late_p99_us": None if sp.late_p99_ns is None else sp.late_p99_ns / 1e3}
        return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    add_network_arguments(parser)
    parser.add_argument("--realtime-priority", action=argparse.BooleanOptionalAction, default=None,
                        help="SCHED_FIFO and locked memory where permitted, else normal scheduling "
                             "(default: realtime.realtime_priority, on)")
    parser.add_argument("--spin-us", type=float, default=200.0,
                        help="spin this long before each release instead of sleeping (default 200, as the sides: "
                        "a sleeping thread here wakes 40 us late at p50 and 140-190 us at p99; each direction "
                        "releases 1000 packets/s, so this is up to 40%% of a core); the most it spins, see "
                        "--spin-allowance-us")
    parser.add_argument("--spin-allowance-us", type=_allowance, default=SPIN_ALLOWANCE_US, metavar="US|off",
                        help="spin only as long as the p99 of the recent wake-up lateness minus this, at least "
                             "its median and at most --spin-us (common.runtime.loop.AdaptiveSpin; default 150 of "
                             "the 250 us release-error p99 target); 'off': always --spin-us")


def _allowance(text: str) -> float | None:
    return None if text == "off" else float(text)


def run(args: argparse.Namespace) -> int:
    from common.runtime.recording import STATE_JSON_SCHEMA
    from common.runtime.shell import StopFlag, log
    from common.runtime.transport import Keys, declare_alive, open_session
    from common.runtime.auth import key_policy, resolve_key
    from common.wire.packet import Codec, PacketError

    sc = load_from_args(args)
    network = NetworkFlags.from_args(args).apply(sc.network)
    for d in DIRECTIONS:   # before anything opens (Relay checks them again)
        RelayBounds().check(getattr(network, d), f"network.{d}")
    if not args.spin_us >= 0:
        raise UserError("--spin-us must be >= 0")
    if args.spin_allowance_us is not None and not args.spin_allowance_us >= 0:
        raise UserError("--spin-allowance-us must be >= 0 or 'off'")
    zcfg = zenoh_config_for("netem", args, sc.zenoh)
    keys = Keys.for_config(zcfg)
    # as master and slave (common.runtime.shell): keyless beyond loopback only with --insecure,
    # refused here, before any session or socket is opened
    key = resolve_key(sc.realtime)
    no_key = key_policy("netem", key, zcfg, bool(getattr(args, "insecure", False)))
    if no_key:
        log("netem", no_key, err=True)
    from common.runtime.commands import CommandVerifier, attachment_of
    verifier = CommandVerifier(key)
    arrival_codec = Codec(key)
    out_keys = {"m2s": keys.net_master_state, "s2m": keys.net_slave_state}
    recorder = None
    if args.record:
        from common.runtime.recording import Recorder
        recorder = Recorder(args.record)
    stop = StopFlag().install()
    session = relay = None
    requested = sc.realtime.realtime_priority
    fifo, memory = (False, "not requested"), (False, "")
    if requested:
        # before zenoh starts its threads, so they inherit SCHED_FIFO (see common.runtime.shell)
        import sys

        from common.runtime.loop import lock_memory, set_realtime_priority
        fifo = set_realtime_priority()
        memory = lock_memory()
        if fifo[0]:
            sys.setswitchinterval(2e-4)  # arrivals and releases wait < 0.2 ms for the GIL
    try:
        session = open_session(zcfg)
        token = declare_alive(session, keys, "netem")  # noqa: F841
        pubs = {d: session.declare_publisher(k) for d, k in out_keys.items()}
        pub_stats = session.declare_publisher(keys.netem_stats)
        on_release = None
        ch_stats = None
        if recorder is not None:
            codec = Codec(key)
            chans = {d: recorder.channel(k, "bilateral.StatePacket", STATE_JSON_SCHEMA) for d, k in out_keys.items()}
            ch_stats = recorder.channel(keys.netem_stats, "bilateral.NetemStats", {"type": "object"})

            def on_release(d, payload):
                try:
                    recorder.write(chans[d], codec.decode(payload), kind="packet")
                except PacketError as exc:  # corrupted on purpose by the emulator
                    recorder.write(chans[d], {"error": exc.reason})

        relay = Relay(network, lambda d, b: pubs[d].put(b), spin_us=args.spin_us, on_release=on_release,
                      spin_allowance_us=args.spin_allowance_us, codec=arrival_codec, commands=verifier,
                      config_key=keys.netem_config)
        subs = [session.declare_subscriber(keys.master_state, lambda s: relay.arrive("m2s", s.payload.to_bytes())),
                session.declare_subscriber(keys.slave_state, lambda s: relay.arrive("s2m", s.payload.to_bytes())),
                session.declare_subscriber(keys.netem_config,
                                           lambda s: relay.configure(s.payload.to_bytes(), attachment_of(s)))]
        gc.collect()   # start-up's objects out of the collector's sight (see common.runtime.shell)
        gc.freeze()
        relay.start()
        log("netem", f"zenoh {zcfg.describe()}")
        log("netem", f"{keys.master_state} -> [{network.m2s.to_netem() or 'no impairment'}] -> "
                     f"{keys.net_master_state}")
        log("netem", f"{keys.slave_state} -> [{network.s2m.to_netem() or 'no impairment'}] -> "
                     f"{keys.net_slave_state}")
        from common.runtime.loop import scheduling_line
        log("netem", f"scheduling: {scheduling_line(requested, fifo, (False, ''), memory)}")
        log("netem", f"stats on {keys.netem_stats} at {STATS_RATE_HZ:g} Hz (percentiles at {PERCENTILE_RATE_HZ:g} Hz); live config on {keys.netem_config}")
        duration = sc.realtime.duration_s
        t_end = time.monotonic() + duration if duration else None
        period = 1.0 / STATS_RATE_HZ
        next_t = time.monotonic()
        published = 0
        # the percentiles once a second (PERCENTILE_RATE_HZ), not at every 10 Hz publish: a
        # tenth of a second hardly moves them, and they cost the main thread far more than the
        # counters (see common/tools/bench/BENCHMARKS.md, "Network emulator and relay")
        every = max(1, round(STATS_RATE_HZ / PERCENTILE_RATE_HZ))
        while not stop.is_set():
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                break
            if now >= next_t:
                next_t += period
                st = relay.stats(percentiles=published % every == 0)
                published += 1
                data = json.dumps(json_safe(st), separators=(",", ":")).encode()
                try:
                    pub_stats.put(data)
                except Exception:
                    pass
                if recorder is not None:
                    recorder.write(ch_stats, data)
            stop.event.wait(min(0.02, max(0.0, next_t - time.monotonic())))
        st = relay.stats()
        re = st["release_error_us"]
        fmt = lambda v: "n/a" if v is None else f"{v:.1f}"  # noqa: E731
        log("netem", f"stopped: m2s {st['m2s']['delivered']}/{st['m2s']['received']} delivered, s2m "
                     f"{st['s2m']['delivered']}/{st['s2m']['received']}; release error p50 {fmt(re['p50'])} us, "
                     f"p90 {fmt(re['p90'])} us, p99 {fmt(re['p99'])} us, max {fmt(re['max'])} us; config errors {st['config_errors']}")
        return 0
    finally:
        stop.restore()
        if relay is not None:
            relay.stop()
            if args.out:
                from pathlib import Path
                out = Path(args.out)
                out.mkdir(parents=True, exist_ok=True)
                (out / "netem.json").write_text(json.dumps(json_safe(relay.stats()), indent=2) + "\n")
        close_quietly(session, recorder)

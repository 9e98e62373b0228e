"""The real-time side process: one arm paced at h, talking to its peer over Zenoh.

Three layers, so the per-step logic is shared with the lockstep simulator and
testable without Zenoh:

- pure helpers used by ``common.sim.Lockstep`` and by the real-time loop:
  ``derive_seeds``, ``hold_reference`` (X_d from the link, holding the start pose
  until the first packet; safe = valid and stale) and ``StateSender`` (sequence
  numbers, session nonce, SAFE flag -> encoded state packet);
- ``SideLoop``: one side's real-time step with an injected clock and injected
  outputs (``publish_state``, ``publish_telemetry`` callables). Per step, exactly
  as ``Lockstep.step``: drain what arrived into the Link, take the reference,
  compute the external force, ``SideCore.step``, encode and publish X^(j). Telemetry
  every ``telemetry_every`` steps. Unit tests drive it with ``FakeClock``;
- ``run_side``: the process shell (scenario, Zenoh session, liveliness, signals,
  ``--out``, ``--record``) behind ``bilateral master`` and ``bilateral slave``.

Time: the sample time of step j is the monotonic clock when the step starts
(CLOCK_MONOTONIC is shared by all processes of a host, also across network
namespaces, so the receiver's ``now - sample_time`` is the one-way delay); the
physics still advances exactly h per step. A slow step is counted as missed
deadlines by ``RateLoop``; the loop never bursts to catch up, so a run with missed
deadlines simulates less time than it took.

Default endpoints (peer mode, loopback, multicast scouting off): each process
listens on its own port and connects to the others', so `bilateral master` and
`bilateral slave` (and `bilateral netem`, `bilateral dashboard`) in separate
terminals find each other with no flags:

    master tcp/127.0.0.1:7451   slave 7452   netem 7453   dashboard 7454

``--listen``/``--connect`` replace these; ``--base-port`` shifts all four.
"""
from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import os
import secrets
import signal
import sys
import threading
import time
from array import array
from collections import deque
from pathlib import Path
from typing import Callable

import numpy as np

from common.errors import ConfigError, UserError
from common.link import Link
from common.loop import MonotonicClock, RateLoop
from common.packet import FLAG_SAFE_STATE, Codec, Side, StatePacket, key_from_env_or_config

# ---------------------------------------------------------------------------- ports

DEFAULT_BASE_PORT = 7451
PROCESS_ORDER = ("master", "slave", "netem", "dashboard")


def default_port(name: str, base_port: int = DEFAULT_BASE_PORT) -> int:
    return base_port + PROCESS_ORDER.index(name)


def default_endpoints(name: str, base_port: int = DEFAULT_BASE_PORT,
                      host: str = "127.0.0.1") -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(listen, connect) of process ``name`` in the default loopback scheme."""
    listen = (f"tcp/{host}:{default_port(name, base_port)}",)
    connect = tuple(f"tcp/{host}:{default_port(o, base_port)}" for o in PROCESS_ORDER if o != name)
    return listen, connect


def add_endpoint_defaults_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--base-port", type=int, default=DEFAULT_BASE_PORT, metavar="PORT",
                        help=f"default endpoints: master PORT, slave PORT+1, netem PORT+2, dashboard "
                             f"PORT+3 on 127.0.0.1 (default {DEFAULT_BASE_PORT}); --listen/--connect "
                             f"replace them")


def zenoh_config_for(name: str, args: argparse.Namespace, base):
    """ZenohConfig for process ``name``: scenario's [zenoh], then flags, then the default
    loopback endpoints where neither gave any (peer mode only)."""
    from common.transport import zenoh_config_from_args

    cfg = zenoh_config_from_args(args, base)
    base_port = getattr(args, "base_port", DEFAULT_BASE_PORT)
    if not (1 <= base_port <= 65535 - len(PROCESS_ORDER)):
        raise ConfigError("--base-port", f"must be a TCP port, got {base_port}")
    if cfg.mode == "peer" and not cfg.zenoh_config_file:
        listen, connect = default_endpoints(name, base_port)
        changes = {}
        if not cfg.listen:
            changes["listen"] = listen
        if not cfg.connect:
            changes["connect"] = connect
        cfg = dataclasses.replace(cfg, **changes)
    return cfg


# ---------------------------------------------------------------------------- shared per-step helpers


def derive_seeds(seed: int, n: int) -> list[int]:
    """``n`` independent seeds from one (the lockstep and the processes use the same)."""
    return [int(s.generate_state(1)[0]) for s in np.random.SeedSequence(seed).spawn(n)]


def hold_reference(link: Link, x0: np.ndarray, now_ns: int):
    """(x_d, x_d_next, safe) at ``now_ns``: the start pose ``x0`` until the first sample
    (not safe: nothing was lost yet); then the link's reference, safe when it is stale."""
    ref = link.reference(now_ns)
    if not ref.valid:
        return x0, x0, False
    return ref.x_d, ref.x_d_next, ref.stale


class StateSender:
    """Encodes one side's state packets: sequence numbers, session nonce, SAFE flag."""

    __slots__ = ("side", "codec", "nonce", "seq")

    def __init__(self, side: Side, codec: Codec, nonce: int):
        self.side = Side(side)
        self.codec = codec
        self.nonce = nonce & 0xFFFFFFFF
        self.seq = 0

    def packet(self, j: int, sample_time_ns: int, x_hat, safe: bool) -> StatePacket:
        pkt = StatePacket(self.side, self.seq, j, sample_time_ns, tuple(x_hat),
                          FLAG_SAFE_STATE if safe else 0, self.nonce)
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        return pkt

    def encode(self, j: int, sample_time_ns: int, x_hat, safe: bool) -> bytes:
        """``codec.encode(self.packet(...))`` without the packet object (same bytes)."""
        seq = self.seq
        self.seq = (seq + 1) & 0xFFFFFFFF
        return self.codec.encode_fields(self.side, seq, self.nonce, j, sample_time_ns, tuple(x_hat),
                                        FLAG_SAFE_STATE if safe else 0)


def packet_json(pkt: StatePacket) -> dict:
    """A state packet as the JSON that recordings carry."""
    return {"seq": pkt.seq, "j": pkt.sample_index, "sample_time_ns": pkt.sample_time_ns,
            "x": list(pkt.x), "flags": pkt.flags, "side": pkt.side.name.lower(), "session": pkt.session}


STATE_JSON_SCHEMA = {
    "type": "object",
    "properties": {"seq": {"type": "integer"}, "j": {"type": "integer"},
                   "sample_time_ns": {"type": "integer"},
                   "x": {"type": "array", "items": {"type": "number"}},
                   "flags": {"type": "integer"}, "side": {"type": "string"},
                   "session": {"type": "integer"}, "error": {"type": "string"}},
}


# ---------------------------------------------------------------------------- trace


TRACE_FIELDS = {"chi": 3, "chi_dot": 3, "chi_hat": 3, "chi_dot_hat": 3, "theta_hat": 3, "theta_true": 3,
                "s": 3, "u": 3, "tau": 3, "force_ext": 3, "x_d": 6}


class TraceBuffer:
    """Per-step record of one side (the lockstep's trace, one side), in chunks of
    preallocated arrays so appending costs no allocation per step; bounded by
    ``max_steps`` (the oldest chunks are dropped beyond it)."""

    CHUNK = 4096

    def __init__(self, max_steps: int = 3_600_000):
        self.max_chunks = max(1, max_steps // self.CHUNK)
        self.chunks: deque[dict] = deque()
        self._i = self.CHUNK

    def _new_chunk(self) -> dict:
        c = {k: np.full((self.CHUNK, n), np.nan) for k, n in TRACE_FIELDS.items()}
        c["safe"] = np.zeros(self.CHUNK, dtype=bool)
        c["sample_ns"] = np.zeros(self.CHUNK, dtype=np.int64)
        c["j"] = np.zeros(self.CHUNK, dtype=np.int64)
        if len(self.chunks) >= self.max_chunks:
            self.chunks.popleft()
        self.chunks.append(c)
        self._i = 0
        return c

    def append(self, rec, j: int, sample_ns: int, safe: bool) -> None:
        c = self.chunks[-1] if self._i < self.CHUNK else self._new_chunk()
        i = self._i
        c["chi"][i] = rec.chi
        c["chi_dot"][i] = rec.chi_dot
        c["chi_hat"][i] = rec.x_hat[:3]
        c["chi_dot_hat"][i] = rec.x_hat[3:]
        c["theta_hat"][i] = rec.theta_hat
        c["theta_true"][i] = rec.theta_true
        c["s"][i] = rec.s
        c["u"][i] = rec.u
        c["tau"][i] = rec.tau
        c["force_ext"][i] = rec.force_ext
        c["x_d"][i] = rec.x_d
        c["safe"][i] = safe
        c["sample_ns"][i] = sample_ns
        c["j"][i] = j
        self._i = i + 1

    def arrays(self) -> dict:
        if not self.chunks:
            out = {k: np.zeros((0, n)) for k, n in TRACE_FIELDS.items()}
            out.update(safe=np.zeros(0, bool), sample_ns=np.zeros(0, np.int64), j=np.zeros(0, np.int64))
            return out
        parts = list(self.chunks)
        last = self._i
        return {k: np.concatenate([p[k] for p in parts[:-1]] + [parts[-1][k][:last]]) for k in parts[0]}


def combined_trace(master: dict, slave: dict, h_s: float) -> dict:
    """Both sides' per-step traces on one time grid, in ``common.metrics`` trace keys.

    The two processes start at different moments, so their sample indices do not line
    up; their sample times (one monotonic clock) do. The grid starts at the master's
    first step (t_s = 0 is where its operator script starts, as in the lockstep) and
    covers the time both sides ran, at h; each vector is linearly interpolated,
    ``safe`` taken from the nearest step. Empty when either side recorded no step (a
    process that failed to start)."""
    if len(master["sample_ns"]) == 0 or len(slave["sample_ns"]) == 0:
        t0, tm, ts, n, lo = 0, np.zeros(0), np.zeros(0), 0, 0.0
    else:
        t0 = int(master["sample_ns"][0])
        tm = (master["sample_ns"] - t0) / 1e9
        ts = (slave["sample_ns"] - t0) / 1e9
        lo, hi = max(tm[0], ts[0], 0.0), min(tm[-1], ts[-1])
        n = max(int(math.floor((hi - lo) / h_s)) + 1, 0) if hi > lo else 0
    grid = lo + np.arange(n) * h_s
    out = {"t_s": grid}
    for side, tr, t in (("m", master, tm), ("s", slave, ts)):
        for k in TRACE_FIELDS:
            a = tr[k]
            out[f"{k}_{side}"] = np.column_stack([np.interp(grid, t, a[:, c]) for c in range(a.shape[1])]) \
                if n else np.zeros((0, a.shape[1]))
        idx = np.clip(np.searchsorted(t, grid), 0, len(t) - 1)
        out[f"safe_{side}"] = tr["safe"][idx] if n else np.zeros(0, bool)
    return out


def load_side_trace(path: str | Path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


# ---------------------------------------------------------------------------- force sources


class EnvironmentSource:
    """The slave's environment force F_e(chi, chi_dot) (``scenario.environment``)."""

    def __init__(self, env):
        self.env = env

    def force(self, arm) -> np.ndarray:
        st = arm.state()
        return self.env.force(st.chi, st.chi_dot)

    def reset(self) -> None:
        pass

    def telemetry(self) -> dict:
        return {"environment": self.env.kind}


# ---------------------------------------------------------------------------- the loop


class SideLoop:
    """One side's real-time step (see the module docstring). No Zenoh: transport threads
    append ``(arrival_ns, bytes)`` to ``inbox`` and raw command messages to ``commands``;
    only the thread that calls ``step`` touches the Link, the core and the buffers."""

    def __init__(self, scenario, side: str, *, clock=None,
                 publish_state: Callable[[bytes], None] = lambda b: None,
                 publish_telemetry: Callable[[bytes], None] = lambda b: None,
                 force_source=None, nonce: int | None = None, realtime: bool = False,
                 record_trace: bool = False, on_state_packet: Callable | None = None,
                 on_telemetry: Callable | None = None):
        from common.side import SideCore, compile_kernels
        from common.sliding_mode import switching_band

        if side not in ("master", "slave"):
            raise ValueError(f"side must be 'master' or 'slave', got {side!r}")
        self.scenario = sc = scenario
        self.side_name = side
        self.side = Side.MASTER if side == "master" else Side.SLAVE
        self.peer = Side.SLAVE if side == "master" else Side.MASTER
        self.h_s = sc.h_s
        self.h_ns = sc.h_ns
        noise_m, noise_s, _, _ = derive_seeds(sc.sim.seed, 4)   # the lockstep's noise streams
        self.core = SideCore(sc, side, np.random.default_rng(noise_m if side == "master" else noise_s))
        self.kernel_load_s = compile_kernels(sc)  # before the loop, not in its first step
        self.key = key_from_env_or_config(sc.realtime.key or None)
        self.link = Link(sc.link, sc.h_s, self.peer, self.key)
        # a random nonce per process start: the peer's Link tells our restart from a replay
        self.sender = StateSender(self.side, Codec(self.key), nonce if nonce is not None
                                  else (secrets.randbits(32) or 1))
        self.x0 = self.core.own_state_estimate()
        if force_source is None:
            if side == "master":
                from master.operator import OperatorSource
                force_source = OperatorSource(sc.operator, sc.h_s)
            else:
                force_source = EnvironmentSource(sc.environment)
        self.force_source = force_source
        self.clock = clock if clock is not None else MonotonicClock()
        # a short window keeps the live loop.stats() cheap (it sorts the window); the whole
        # run's period errors are kept in period_errors_ns for summary()
        self.loop = RateLoop(self.h_ns, self.clock, int(sc.realtime.spin_us * 1e3), realtime, window=2000,
                             fair_slice_us=sc.realtime.fair_slice_us if clock is None else 0.0)
        self.period_errors_ns = array("q")
        self.telemetry_every = max(1, int(round(1.0 / (sc.h_s * sc.realtime.telemetry_rate_hz))))
        self.publish_state = publish_state
        self.publish_telemetry = publish_telemetry
        self.on_state_packet = on_state_packet   # recording hook: (StatePacket) -> None
        self.on_telemetry = on_telemetry         # recording hook: (encoded JSON bytes) -> None
        self.inbox: deque = deque()
        self.commands: deque = deque()
        self.trace = TraceBuffer() if record_trace else None
        self.steps = 0
        self.telemetry_sent = 0
        self.state_sent = 0
        self.publish_errors = 0
        self.invalid_control = 0
        self.last_control_error: str | None = None
        self.resets = 0
        self.divergences = 0
        self._u_bound = sc.sim.divergence_force_n
        self._first_step = True
        self.safe = False
        self.peer_alive = False
        self.t0_ns: int | None = None
        self.last_record = None
        self._controller = sc.controller.kind
        self._observer = sc.observer.form
        dsmc = sc.controller.master if side == "master" else sc.controller.slave
        self._band = (switching_band(dsmc, 0.0) * np.ones(3)).tolist() if self._controller == "dsmc" \
            else [float("nan")] * 3
        self._lengths = list(sc.arm.link_lengths_m)
        # Telemetry (~0.1 ms of Python back to back, several times that cold) runs on the
        # loop thread in the slack after a step: only when at least telemetry_slack_ns
        # remain before the loop starts to spin for the next deadline, else it waits for a
        # later step (newest wins). A telemetry thread instead held the GIL while the loop
        # woke: p99 period error 300 us with SCHED_FIFO, 6 us without telemetry.
        self._tel_pending = None
        self.telemetry_slack_ns = int(sc.realtime.telemetry_slack_us * 1e3)
        self.telemetry_deferred = 0   # steps a due message waited for slack
        self._tel_waited = 0

    # -- control ---------------------------------------------------------------
    def handle_control(self, data: bytes) -> bool:
        """Apply one run-level control message; False (counted) if it is not valid."""
        try:
            msg = json.loads(bytes(data))
            if not isinstance(msg, dict):
                raise ValueError("must be a JSON object")
            cmd = msg.get("command")
            if cmd != "reset":
                raise ValueError(f"unknown command {cmd!r} (known: 'reset')")
        except (ValueError, TypeError, UnicodeDecodeError) as exc:
            self.invalid_control += 1
            self.last_control_error = str(exc)[:200]
            return False
        self.reset()
        return True

    def reset(self) -> None:
        """Arm, observer, controller, link and force source back to the start."""
        sc = self.scenario
        self.core.reset()
        self.link = Link(sc.link, sc.h_s, self.peer, self.key)
        self.inbox.clear()
        self.x0 = self.core.own_state_estimate()
        self.force_source.reset()
        self._first_step = True
        self.resets += 1

    def _drain(self) -> None:
        inbox = self.inbox
        receive = self.link.receive
        while inbox:
            arrival_ns, data = inbox.popleft()
            receive(data, arrival_ns)
        cmds = self.commands
        while cmds:
            kind, data = cmds.popleft()
            if kind == "control":
                self.handle_control(data)
            else:
                self.force_source.handle(data)

    # -- one step ----------------------------------------------------------------
    def step(self):
        timing = self.loop.wait()
        now = timing.wake_ns
        if self.t0_ns is None:
            self.t0_ns = now
        else:
            self.period_errors_ns.append(timing.period_ns - self.h_ns)
            if timing.missed:  # this side stalled since its last wake (Link.receiver_stalled)
                self.link.receiver_stalled(now - timing.period_ns, now)
        self._drain()
        core = self.core
        j = core.j
        x_d, x_d_next, safe = hold_reference(self.link, self.x0, now)
        f = self.force_source.force(core.arm)
        q = core.arm.skel.getPositions() if self.steps % self.telemetry_every == 0 else None
        # X^(j) is the observer's estimate before this step's update, so once the observer
        # runs it is known before the physics step: publish it first (the peer gets it a
        # step's compute time sooner; the lockstep sends at the same virtual instant).
        # The first step after a (re)start initialises the observer: publish after it.
        early = not self._first_step
        if early:
            self._publish(j, now, core.own_state_estimate_tuple(), safe)
        rec = core.step(x_d, x_d_next, f, safe)
        if not early:
            self._publish(j, now, rec.x_hat_tuple, safe)
            self._first_step = False
        if not rec.within(self._u_bound):  # the lockstep's rule
            self._diverged(rec)
        self.safe = safe
        self.last_record = rec
        if self.trace is not None:
            self.trace.append(rec, j, now, safe)
        if q is not None:
            self._tel_pending = (j, now, rec, q, safe)   # newest wins
        if self._tel_pending is not None:
            # an overloaded loop (never that much slack) still sends at half the rate
            if self.loop.slack_ns() >= self.telemetry_slack_ns or self._tel_waited >= self.telemetry_every:
                item, self._tel_pending = self._tel_pending, None
                self._tel_waited = 0
                try:
                    self._telemetry(*item)
                except Exception:  # telemetry must never take the arm down
                    self.publish_errors += 1
            else:
                self._tel_waited += 1
                self.telemetry_deferred += 1
        self.steps += 1
        return rec

    def _publish(self, j: int, now: int, x_hat, safe: bool) -> None:
        sender = self.sender
        pkt = None
        if self.on_state_packet is None:
            data = sender.encode(j, now, x_hat, safe)
        else:
            pkt = sender.packet(j, now, x_hat, safe)
            data = sender.codec.encode(pkt)
        try:
            self.publish_state(data)
            self.state_sent += 1
        except Exception:  # a transport hiccup must not stop the arm
            self.publish_errors += 1
        if pkt is not None:
            self.on_state_packet(pkt)

    def _diverged(self, rec) -> None:
        """|u| beyond sim.divergence_force_n or a non-finite state (the lockstep's rule):
        say so and start the side over instead of stepping a blown-up arm."""
        self.divergences += 1
        u = float(np.nan_to_num(np.abs(rec.u), nan=np.inf).max())
        log(self.side_name, f"diverged at t = {self.core.j * self.h_s:.3f} s (|u| = {u:.3g} N, bound "
                            f"{self._u_bound:g} N): resetting this side", err=True)
        self.reset()

    def telemetry_message(self, j: int, now_ns: int, rec, q, safe: bool) -> dict:
        from common import telemetry

        msg = telemetry.build(self.side_name, j, j * self.h_s, self.clock.now_ns(), rec, q, self._lengths,
                              self._band, safe, self._controller, self._observer,
                              self.link.stats(), self.loop.stats())
        # beyond telemetry.build (documented in common.telemetry)
        msg["sample_time_ns"] = int(now_ns)
        msg["peer_alive"] = bool(self.peer_alive)
        msg["resets"] = self.resets
        msg["divergences"] = self.divergences
        msg["invalid_control"] = self.invalid_control
        msg.update(self.force_source.telemetry())
        return msg

    def _telemetry(self, j, now, rec, q, safe) -> None:
        from common import telemetry

        data = telemetry.encode(self.telemetry_message(j, now, rec, q, safe))
        try:
            self.publish_telemetry(data)
            self.telemetry_sent += 1
        except Exception:
            self.publish_errors += 1
        if self.on_telemetry is not None:
            self.on_telemetry(data)

    # -- summaries -----------------------------------------------------------------
    def loop_stats(self) -> dict:
        """RateLoop's stats with the period-error percentiles over the whole run."""
        loop = self.loop.stats()
        out = {k: loop[k] for k in ("period_error_p50_us", "period_error_p99_us", "period_error_max_us",
                                    "missed_deadlines", "late_steps", "steps", "realtime")}
        if len(self.period_errors_ns):
            e = np.frombuffer(self.period_errors_ns, dtype=np.int64)
            p50, p99 = np.percentile(e, [50, 99])
            out.update(period_error_p50_us=float(p50) / 1e3, period_error_p99_us=float(p99) / 1e3,
                       period_error_max_us=float(e.max()) / 1e3)
        return out

    def summary(self) -> dict:
        ls = self.link.stats()
        return {
            "side": self.side_name,
            "loop": self.loop_stats(),
            "loop_realtime_message": self.loop.realtime_message,
            "link": {"received": ls["received"], "accepted": ls["accepted"], "lost": ls["lost"],
                     "reordered": ls["reordered"], "duplicates": ls["duplicates"],
                     "dropped": dict(ls["dropped"]),
                     "safe_state_entries": ls["safe_state_entries"], "peer_restarts": ls["peer_restarts"],
                     "delay_p50_ms": ls["delay_p50_ms"], "delay_p99_ms": ls["delay_p99_ms"],
                     "delay_samples": ls["delay_samples"], "delay_unmeasured": ls["delay_unmeasured"],
                     "playout_delay_ms": ls["playout_delay_ms"], "stale": ls["stale"]},
            "state_sent": self.state_sent, "telemetry_sent": self.telemetry_sent,
            "telemetry_deferred_steps": self.telemetry_deferred,
            "publish_errors": self.publish_errors, "resets": self.resets, "divergences": self.divergences,
            "invalid_control": self.invalid_control, "last_control_error": self.last_control_error,
            "safe_at_exit": bool(self.safe),
            "sim_time_s": self.core.j * self.h_s,
            **self.force_source.telemetry(),
        }

    def write_out(self, out_dir: str | Path, extra: dict | None = None) -> None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        data = self.summary()
        if extra:
            data.update(extra)
        (out / f"{self.side_name}.json").write_text(json.dumps(_json_safe(data), indent=2) + "\n")
        if self.trace is not None:
            np.savez(out / f"{self.side_name}.npz", **self.trace.arrays())


def _json_safe(v):
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


# ---------------------------------------------------------------------------- CLI shell


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags every real-time process takes (scenario, run length, outputs, zenoh)."""
    from common.transport import add_zenoh_arguments

    parser.add_argument("--scenario", default="paper", metavar="NAME|FILE",
                        help="built-in scenario name or a TOML file (default: paper)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override one setting, e.g. --set link.watchdog_timeout_ms=300 (repeatable)")
    parser.add_argument("--duration-s", type=float, default=None,
                        help="run this long and exit (default: realtime.duration_s; 0 = until Ctrl-C)")
    parser.add_argument("--out", default=None, metavar="DIR", help="write DIR/<process>.json (and .npz) at exit")
    parser.add_argument("--record", default=None, metavar="FILE.mcap", help="record published streams to MCAP")
    add_endpoint_defaults_argument(parser)
    add_zenoh_arguments(parser)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--realtime-priority", action=argparse.BooleanOptionalAction, default=None,
                        help="ask for SCHED_FIFO (needs root or CAP_SYS_NICE; default: realtime.realtime_priority)")


def load_from_args(args: argparse.Namespace):
    """The scenario with the flags applied; checks the flags' values."""
    from common.config import load_scenario

    sc = load_scenario(args.scenario, args.overrides)
    rt = sc.realtime
    if args.duration_s is not None:
        if not math.isfinite(args.duration_s) or args.duration_s < 0:
            raise ConfigError("--duration-s", f"must be >= 0, got {args.duration_s}")
        rt = dataclasses.replace(rt, duration_s=args.duration_s)
    if getattr(args, "realtime_priority", None) is not None:
        rt = dataclasses.replace(rt, realtime_priority=args.realtime_priority)
    key_from_env_or_config(rt.key or None)  # a bad key fails at start in every process (ConfigError)
    return dataclasses.replace(sc, realtime=rt)


class StopFlag:
    """SIGINT/SIGTERM set the flag; the loop checks it every step."""

    def __init__(self):
        self.event = threading.Event()
        self._previous = {}

    def install(self) -> "StopFlag":
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, lambda *_: self.event.set())
        return self

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def is_set(self) -> bool:
        return self.event.is_set()


def _payload(sample) -> bytes:
    return sample.payload.to_bytes()


def close_quietly(session, recorder=None) -> None:
    """End of a process shell: close the Zenoh session (a failure there changes nothing
    any more) and then the MCAP recorder, either of them None."""
    if session is not None:
        try:
            session.close()
        except Exception:
            pass
    if recorder is not None:
        recorder.close()


def exit_process(code: int) -> None:
    """End a process shell (``python -m master|slave|netem``) once it has closed its session
    and written its outputs: flush stdout and stderr, then leave without interpreter
    finalization. Zenoh's native threads may still be finishing a callback; at finalization
    one that asks for the GIL is ended by CPython with pthread_exit, which can abort the
    process after a clean stop (CPython issue 87135)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:
            pass
    os._exit(int(code or 0))


def log(name: str, text: str, err: bool = False) -> None:
    print(f"bilateral {name}: {text}", file=sys.stderr if err else sys.stdout, flush=True)


def _poll_alive(session, keys, alive: set, node, peer: str, stop: "StopFlag", period_s: float = 1.0) -> None:
    while not stop.event.wait(period_s):
        try:
            names = {str(r.ok.key_expr).rsplit("/", 1)[-1]
                     for r in session.liveliness().get(keys.alive_all, timeout=0.5) if r.ok is not None}
        except Exception:  # session closing
            return
        alive.clear()
        alive.update(names)
        node.peer_alive = peer in alive


def run_side(args: argparse.Namespace, side: str) -> int:
    """`bilateral master|slave`: see the module docstring."""
    import zenoh

    from common.transport import Keys, declare_alive, open_session

    sc = load_from_args(args)
    zcfg = zenoh_config_for(side, args, sc.zenoh)
    keys = Keys.for_config(zcfg)
    peer = "slave" if side == "master" else "master"
    rt = sc.realtime
    state_key = keys.master_state if side == "master" else keys.slave_state
    telem_key = keys.master_telemetry if side == "master" else keys.slave_telemetry
    peer_key = ((keys.net_slave_state if side == "master" else keys.net_master_state) if rt.use_netem
                else (keys.slave_state if side == "master" else keys.master_state))

    recorder = None
    if args.record:
        from common.recording import Recorder
        recorder = Recorder(args.record)

    stop = StopFlag().install()
    session = poller = None
    # The loop object first: with --realtime-priority it puts this thread in SCHED_FIFO
    # before zenoh starts its threads, so they inherit it (otherwise a normal-priority zenoh
    # thread holding the GIL is preempted by the other side's FIFO loop: priority inversion).
    node = SideLoop(sc, side, realtime=rt.realtime_priority, record_trace=bool(args.out))
    if node.kernel_load_s > 0.5:
        log(side, f"compiled the step kernels in {node.kernel_load_s:.1f} s (cached for later runs)")
    if node.loop.realtime_ok:
        # a thread waiting for the GIL gets it within 0.2 ms (default 5 ms): zenoh callbacks
        # and the liveliness poller never hold up the loop for long, nor it them. Only under
        # SCHED_FIFO: with normal scheduling the extra GIL hand-offs cost far more misses.
        sys.setswitchinterval(2e-4)
    try:
        session = open_session(zcfg)
        token = declare_alive(session, keys, side)  # noqa: F841  (kept alive by the reference)
        pub_state = session.declare_publisher(state_key)
        pub_telem = session.declare_publisher(telem_key)
        on_pkt = on_tel = None
        if recorder is not None:
            ch_state = recorder.channel(state_key, "bilateral.StatePacket", STATE_JSON_SCHEMA)
            from common.telemetry import JSON_SCHEMA
            ch_tel = recorder.channel(telem_key, "bilateral.Telemetry", JSON_SCHEMA)
            on_pkt = lambda pkt: recorder.write(ch_state, pkt, kind="packet")  # noqa: E731
            on_tel = lambda msg: recorder.write(ch_tel, msg)  # noqa: E731
        node.publish_state = pub_state.put
        node.publish_telemetry = pub_telem.put
        node.on_state_packet = on_pkt
        node.on_telemetry = on_tel
        inbox = node.inbox
        mono = time.monotonic_ns

        def on_state(sample) -> None:  # zenoh thread: append only
            inbox.append((mono(), _payload(sample)))

        commands = node.commands
        subs = [session.declare_subscriber(peer_key, on_state),
                session.declare_subscriber(keys.control,
                                           lambda s: commands.append(("control", _payload(s))))]
        if side == "master":
            subs.append(session.declare_subscriber(keys.master_operator,
                                                   lambda s: commands.append(("operator", _payload(s)))))
        alive: set[str] = set()

        def on_alive(sample) -> None:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            if sample.kind == zenoh.SampleKind.PUT:
                alive.add(name)
            else:
                alive.discard(name)
            node.peer_alive = peer in alive
            if os.environ.get("BILATERAL_DEBUG"):
                log(side, f"alive {sample.kind} {name}: {sorted(alive)}")

        subs.append(session.liveliness().declare_subscriber(keys.alive_all, on_alive, history=True))
        # The subscriber alone misses a token now and then when both peers start at once
        # (declared before the connection was up): also ask for the tokens once a second.
        poller = threading.Thread(target=_poll_alive, args=(session, keys, alive, node, peer, stop),
                                  name="liveliness", daemon=True)
        poller.start()

        log(side, f"zenoh {zcfg.describe()}")
        log(side, f"publishing {state_key} every {sc.h_s * 1e3:g} ms and {telem_key} at "
                  f"{1 / (node.telemetry_every * sc.h_s):g} Hz; reading {peer_key}"
                  + (" (through bilateral netem)" if rt.use_netem else " (direct, no emulator)"))
        if rt.realtime_priority:
            log(side, f"scheduling: {node.loop.realtime_message}", err=not node.loop.realtime_ok)
        if not node.loop.realtime_ok:
            log(side, f"scheduling: {node.loop.slice_message if rt.fair_slice_us > 0 else 'normal scheduling'}")
        if recorder is not None:
            log(side, f"recording to {args.record}")

        where = ", ".join(zcfg.connect) or "(no --connect endpoints)"
        warned_peer = warned_netem = False
        duration_ns = int(rt.duration_s * 1e9)
        t_start = time.monotonic_ns()
        timeout_ns = int(rt.peer_timeout_s * 1e9)
        step = node.step
        # what start-up built lives as long as the process: out of the collector's sight,
        # so a collection in the loop walks only what the loop made (a 1-gen collection
        # took 0.3-0.9 ms in the loop; the one full collection here takes ~8 ms, once)
        gc.collect()
        gc.freeze()
        while not stop.is_set():
            step()
            now = node.loop.timing.wake_ns
            if duration_ns and now - t_start >= duration_ns:
                break
            if node.steps % 100 == 0 and now - t_start >= timeout_ns:
                if not node.peer_alive and not warned_peer:
                    warned_peer = True
                    msg = (f"no {peer} reachable at {where} within {rt.peer_timeout_s:g} s: check "
                           f"--connect/--listen, the router and the password (session "
                           f"{zcfg.session!r})")
                    if zcfg.user is not None:
                        raise UserError(msg + "; with user/password a peer that is refused fails silently")
                    # before any packet the side holds its start pose, which is not the safe state
                    # (its packets say not-safe); the safe state follows a peer that went quiet
                    hold = "in the safe state" if node.safe else "holding the start pose"
                    log(side, f"{msg}; {hold} until it appears", err=True)
                elif node.peer_alive and warned_peer:
                    warned_peer = False
                    log(side, f"{peer} is up")
                if (node.peer_alive and rt.use_netem and node.link.received == 0 and not warned_netem
                        and "netem" not in alive):
                    warned_netem = True
                    log(side, f"the {peer} is up but nothing arrives on {peer_key}: is `bilateral netem` "
                              f"running? (or --set realtime.use_netem=false)", err=True)
        s = node.summary()
        log(side, f"stopped after {s['loop']['steps']} steps: period error p50 "
                  f"{s['loop']['period_error_p50_us']:.1f} us, p99 {s['loop']['period_error_p99_us']:.1f} us, "
                  f"{s['loop']['missed_deadlines']} missed deadlines; link received {s['link']['received']}, "
                  f"lost {s['link']['lost']}, safe-state entries {s['link']['safe_state_entries']}")
        return 0
    finally:
        stop.restore()
        # The liveliness poller ends before the session closes and the interpreter exits: a
        # daemon thread still inside a zenoh call at exit tries to take the GIL back during
        # finalization, and CPython's pthread_exit then unwinds through native frames (seen
        # once: "FATAL: exception not rethrown", SIGABRT after a clean stop).
        stop.event.set()
        if poller is not None:
            poller.join(timeout=2.0)
        if args.out:
            node.write_out(args.out)
        close_quietly(session, recorder)

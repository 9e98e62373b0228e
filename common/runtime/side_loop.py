"""One side's real-time step, shared by the master and the slave process.

``SideLoop`` runs one side with an injected clock, injected outputs (``publish_state``,
``publish_telemetry`` callables) and the side's own pieces (``common.parts.SideParts``:
the force source and its command key). Per step, exactly as ``common.tools.sim.Lockstep``:
drain what arrived into the Link, take the reference, compute the external force, apply the
force channel and the architecture (``common.control.architecture.ForceChannel``),
``SideCore.step``, encode and publish X^(j) with its force channel. Telemetry every
``telemetry_every`` steps.
No Zenoh: unit tests drive it with ``FakeClock``; ``common.runtime.shell`` is the process.

Time: the sample time of step j is the monotonic clock when the step starts
(CLOCK_MONOTONIC is shared by all processes of a host, also across network
namespaces, so the receiver's ``now - sample_time`` is the one-way delay). The plant
keeps wall time: a step that starts k periods late (``RateLoop``'s missed deadlines;
the loop never bursts control steps to catch up) first integrates the k periods that
went by, with the torque held, and the observer predicts over them
(``SideCore.catch_up``). So the side's simulated time (``sim_time_s``) equals its wall
time (``wall_time_s``) to within one step, however late it ran; ``late_steps`` and
``max_late_ms`` say how late. In lockstep no step is late and nothing changes.
"""
from __future__ import annotations

import json
import math
import secrets
from array import array
from collections import deque
from pathlib import Path
from typing import Callable

import numpy as np

from common.dataclass_io import json_safe
from common.kinds import CONTROLLERS
from common.parts import SideParts
from common.runtime.loop import MonotonicClock, RateLoop
from common.runtime.trace import TraceBuffer
from common.seeds import noise_seed
from common.wire.link import Link
from common.runtime.auth import resolve_key
from common.wire.packet import Codec
from common.wire.sender import StateSender


def log(name: str, text: str, err: bool = False) -> None:
    import sys

    print(f"bilateral {name}: {text}", file=sys.stderr if err else sys.stdout, flush=True)


class SideLoop:
    """One side's real-time step (see the module docstring). No Zenoh: transport threads
    append ``(arrival_ns, bytes)`` to ``inbox`` and raw command messages to ``commands``;
    only the thread that calls ``step`` touches the Link, the core and the buffers."""

    def __init__(self, scenario, parts: SideParts, *, clock=None,
                 publish_state: Callable[[bytes], None] = lambda b: None,
                 publish_telemetry: Callable[[bytes], None] = lambda b: None,
                 force_source=None, nonce: int | None = None, realtime: bool = False,
                 record_trace: bool = False, on_state_packet: Callable | None = None,
                 on_telemetry: Callable | None = None):
        from common.control.side import SideCore, compile_kernels

        self.scenario = sc = scenario
        self.parts = parts
        self.side_name = side = parts.name
        self.side = parts.side
        self.peer = parts.peer
        self.h_s = sc.h_s
        self.h_ns = sc.h_ns
        self.core = SideCore(sc, side, np.random.default_rng(noise_seed(sc.sim.seed, side)))
        from common.wire.limiter import compile_limiter

        # before the loop, not in its first step (or at its first packet)
        self.kernel_load_s = compile_kernels(sc) + compile_limiter(sc.h_s)
        # not the user's default key file: the process shell found the key and pinned it as
        # key_file (common.runtime.auth.require_key); a SideLoop built directly (the tests)
        # stays independent of the files of whoever runs it
        self.key = resolve_key(sc.realtime, default_file=False)
        self.link = Link(sc.link, sc.h_s, self.peer, self.key)
        # a random nonce per process start: the peer's Link tells our restart from a replay
        self.sender = StateSender(self.side, Codec(self.key), nonce if nonce is not None
                                  else (secrets.randbits(32) or 1))
        self.x0 = self.core.own_state_estimate()
        self._x0_t = tuple(self.x0.tolist())
        self.force_source = force_source if force_source is not None else parts.force_source(sc)
        self.channel = self._new_channel()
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
        # (kind, payload[, attachment]) from the transport: kind "control" or "force" (the
        # side's own command key); the tag in the attachment is checked here, on the loop thread
        self.commands: deque = deque()
        from common.runtime.commands import CommandVerifier
        from common.runtime.transport import Keys

        self.command_auth = CommandVerifier(self.key)
        keys = Keys(sc.zenoh.session)
        # the key expression each kind arrives on (in the tag's MAC); the shell sets its own
        self.command_key_exprs = {"control": keys.control,
                                  "force": getattr(keys, parts.command_key) if parts.command_key else ""}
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
        band = CONTROLLERS.get(self._controller).switching_band(sc.controller, side)
        self._band = [float(b) for b in band] if band is not None else [float("nan")] * 3
        self._lengths = list(sc.arm.link_lengths_m)
        # Telemetry runs on the loop thread in the slack after a step: only when at least
        # telemetry_slack_ns remain before the loop starts to spin for the next deadline, else
        # it waits for a later step (newest wins). A telemetry thread would hold the GIL while
        # the loop wakes (BENCHMARKS.md, "Runtime, transport and loops").
        self._tel_pending = None
        self.telemetry_slack_ns = int(sc.realtime.telemetry_slack_us * 1e3)
        self.telemetry_deferred = 0   # steps a due message waited for slack
        self._tel_waited = 0
        # wall-time keeping (module docstring): held-torque substeps integrated for late
        # steps, steps that started a period or more late, the largest lateness
        self.caught_up_steps = 0
        self.stalled_steps = 0
        self.braked_steps = 0   # of caught_up_steps: with the drives' brakes engaged (ArmConfig.drive_timeout_ms)
        self.max_late_ns = 0
        self._wall_end_ns = 0
        self._now_ns: int | None = None  # the current step's wake time (a reset command's time)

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
        self.reset(self._now_ns)
        return True

    def reset(self, now_ns: int | None = None) -> None:
        """The run-level reset (both sides get it): arm, observer, controller, link and force
        source back to the start, and a new session: a new nonce, sequence numbers from 0,
        and the link drops what the peer sent before its reset (``Link.reset``, at
        ``now_ns``: the step's wake time, default the clock now)."""
        self.link.reset(self.clock.now_ns() if now_ns is None else now_ns)
        old = self.sender.nonce
        nonce = old
        while nonce == old or nonce == 0:
            nonce = secrets.randbits(32)
        self.sender.new_session(nonce)
        self._restart()

    def _restart(self) -> None:
        """This side back to the start; the link and the sender are the caller's."""
        self.core.reset()
        self.inbox.clear()
        self.x0 = self.core.own_state_estimate()
        self._x0_t = tuple(self.x0.tolist())
        self.force_source.reset()
        self.channel = self._new_channel()
        self._first_step = True
        self.resets += 1

    def _new_channel(self):
        """The side's force channel and architecture coupling (as the lockstep's)."""
        from common.control.architecture import ForceChannel
        from common.seeds import derive_seeds

        sc = self.scenario
        return ForceChannel(sc, self.side_name, tuple(self.x0.tolist()),
                            np.random.default_rng(derive_seeds(sc.sim.seed, 5)[4]))

    def _drain(self) -> None:
        inbox = self.inbox
        receive = self.link.receive
        while inbox:
            arrival_ns, data = inbox.popleft()
            receive(data, arrival_ns)
        cmds = self.commands
        while cmds:
            item = cmds.popleft()
            kind, data = item[0], item[1]
            if self.command_auth.check(self.command_key_exprs.get(kind, kind), data,
                                       item[2] if len(item) > 2 else None) is not None:
                continue   # untagged, forged or replayed: counted in command_auth, never applied
            if kind == "control":
                self.handle_control(data)
            else:  # the side's own command key (SideParts.command_key)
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
                # the periods that went by without a step: the arm moved on meanwhile
                self.caught_up_steps += self.core.catch_up(timing.missed)
                self.stalled_steps += 1
                braked = self.core.arm.braked_periods
                if braked:
                    self.braked_steps += braked
                    log(self.side_name, f"stalled {timing.missed * self.h_s * 1e3:.0f} ms: no command for "
                                        f"{self.scenario.arm.drive_timeout_ms:g} ms, the drives braked the arm "
                                        f"for {braked * self.h_s * 1e3:.0f} ms", err=True)
            late = timing.lateness_ns + timing.missed * self.h_ns  # after the step's own deadline
            if late > self.max_late_ns:
                self.max_late_ns = late
        self._now_ns = now
        self._drain()
        core = self.core
        j = core.j
        # hold_reference on tuples (the lockstep's Link.hold): no Reference arrays to convert back
        x_d, x_d_next, safe = self.link.hold(self._x0_t, now)
        f = self.force_source.force(core.arm)
        ch = self.channel
        if self.last_record is not None:
            ch.observe(core, self.last_record.tau)
        x_d, x_d_next, f = ch.step(core.own_state_estimate_tuple() if ch.coupled else None, x_d, x_d_next,
                                   self.link, f, safe)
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
            self.trace.append(rec, j, now, safe, self.channel, self.sim_time_ns())
        if q is not None:
            self._tel_pending = (j, now, rec, q, safe, self.sim_time_ns())   # newest wins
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
        self._wall_end_ns = now + self.h_ns
        return rec

    def _publish(self, j: int, now: int, x_hat, safe: bool) -> None:
        sender = self.sender
        pkt = None
        extra = self.channel.extra  # force, wave, energy_j, model of this step
        if self.on_state_packet is None:
            data = sender.encode(j, now, x_hat, safe, *extra)
        else:
            pkt = sender.packet(j, now, x_hat, safe, *extra)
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
        # one-sided: the peer's stream is still the stream (no pre-reset drops), same nonce
        fresh = Link(self.scenario.link, self.scenario.h_s, self.peer, self.key)
        fresh.inherit_stall(self.link)   # the stall that made it diverge: its backlog is still arriving
        fresh.carry_totals(self.link)    # and what it received so far stays counted
        self.link = fresh
        self._restart()

    def telemetry_message(self, j: int, now_ns: int, rec, q, safe: bool, t_ns: int | None = None) -> dict:
        """t_ns: the side's simulated time at step j (default j h: no step was late)."""
        from common.runtime import telemetry

        msg = telemetry.build(self.side_name, j, j * self.h_s if t_ns is None else t_ns / 1e9, self.clock.now_ns(),
                              rec, q, self._lengths, self._band, safe, self._controller, self._observer,
                              self.link.stats(), self.loop.stats())
        msg.update(self.time_keeping())
        # beyond telemetry.build (documented in common.runtime.telemetry)
        msg["sample_time_ns"] = int(now_ns)
        msg["peer_alive"] = bool(self.peer_alive)
        msg["resets"] = self.resets
        msg["divergences"] = self.divergences
        msg["invalid_control"] = self.invalid_control
        msg["commands_dropped"] = dict(self.command_auth.dropped)   # by reason (common.runtime.commands)
        msg.update(self.force_source.telemetry())
        ch = self.channel
        arch = self.scenario.architecture
        energy = float(ch.record[1])
        # plain finite floats (NaN energy without a passivity layer: null), so that
        # telemetry.encode takes its fast path: cleaning the whole message cost 5x building it
        msg["force_channel"] = {"architecture": arch.kind, "passivity": arch.passivity,
                                "force_sent": [float(v) for v in ch.sent_force],
                                "force_rendered": [float(v) for v in ch.record[0]],
                                "energy_j": energy if math.isfinite(energy) else None}
        return msg

    def _telemetry(self, j, now, rec, q, safe, t_ns=None) -> None:
        from common.runtime import telemetry

        data = telemetry.encode(self.telemetry_message(j, now, rec, q, safe, t_ns))
        try:
            self.publish_telemetry(data)
            self.telemetry_sent += 1
        except Exception:
            self.publish_errors += 1
        if self.on_telemetry is not None:
            self.on_telemetry(data)

    # -- summaries -----------------------------------------------------------------
    def sim_time_ns(self) -> int:
        """Simulated time integrated by the steps done (during a step: up to its start), one
        h per step and per held-torque substep, across resets."""
        return (self.steps + self.caught_up_steps) * self.h_ns

    def time_keeping(self) -> dict:
        """At the end of the last step done: sim_time_s (integrated), wall_time_s (first
        step's start to the end of the last step's period), late_steps (steps that started after their deadline: late by less
        than a period, the loop's own count, or by more, each integrating the missed
        periods), caught_up_steps (those periods), braked_steps (of those, the ones past the
        drives' watchdog, with the brakes holding the arm) and max_late_ms."""
        wall_ns = self._wall_end_ns - self.t0_ns if self.steps else 0
        return {"sim_time_s": self.sim_time_ns() / 1e9, "wall_time_s": wall_ns / 1e9,
                "late_steps": self.loop.late_steps + self.stalled_steps, "caught_up_steps": self.caught_up_steps,
                "braked_steps": self.braked_steps,
                "max_late_ms": self.max_late_ns / 1e6}

    def loop_stats(self) -> dict:
        """RateLoop's stats with the period-error percentiles over the whole run."""
        loop = self.loop.stats()
        out = {k: loop[k] for k in ("period_error_p50_us", "period_error_p99_us", "period_error_max_us",
                                    "missed_deadlines", "late_steps", "steps", "realtime")}
        # the adaptive spin (common.runtime.loop.AdaptiveSpin): its length now, its share of the
        # wall time and how late the sleeps before it woke
        out.update({k: loop[k] for k in ("spin_us", "spin_share", "sleep_late_p50_us", "sleep_late_p99_us")
                    if k in loop})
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
                     "playout_delay_ms": ls["playout_delay_ms"], "stale": ls["stale"],
                     "implausible": ls["implausible"], "limited": ls["limited"], "conflicts": ls["conflicts"],
                     "total": ls["total"]},
            "state_sent": self.state_sent, "telemetry_sent": self.telemetry_sent,
            "telemetry_deferred_steps": self.telemetry_deferred,
            "publish_errors": self.publish_errors, "resets": self.resets, "divergences": self.divergences,
            "invalid_control": self.invalid_control, "last_control_error": self.last_control_error,
            "commands": self.command_auth.stats(),
            "safe_at_exit": bool(self.safe),
            **self.time_keeping(),
            **self.force_source.telemetry(),
        }

    def write_out(self, out_dir: str | Path, extra: dict | None = None) -> None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        data = self.summary()
        if extra:
            data.update(extra)
        (out / f"{self.side_name}.json").write_text(json.dumps(json_safe(data), indent=2) + "\n")
        if self.trace is not None:
            np.savez(out / f"{self.side_name}.npz", **self.trace.arrays())

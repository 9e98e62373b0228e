"""The process shell behind ``bilateral master`` and ``bilateral slave`` (and shared by the relay).

Flags, scenario loading, signals, the Zenoh session and liveliness, ``--out`` and
``--record`` around a ``SideLoop``; the side's own pieces come in as ``SideParts``
(``master.parts``, ``slave.parts``).
"""
from __future__ import annotations

import argparse
import dataclasses
import faulthandler
import gc
import math
import os
import signal
import sys
import threading
import time

from common.errors import ConfigError, UserError
from common.parts import SideParts
from common.runtime.auth import add_key_arguments, find_key, key_policy, refuse_key_overrides, require_key
from common.runtime.endpoints import add_endpoint_defaults_argument, zenoh_config_for
from common.runtime.loop import lock_memory, scheduling_line
from common.runtime.recording import STATE_JSON_SCHEMA
from common.runtime.side_loop import SideLoop, log


def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags every real-time process takes (scenario, run length, outputs, zenoh)."""
    from common.runtime.transport import add_zenoh_arguments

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
    add_key_arguments(parser)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--realtime-priority", action=argparse.BooleanOptionalAction, default=None,
                        help="SCHED_FIFO and locked memory where permitted (root, CAP_SYS_NICE or an rtprio "
                             "limit), else normal scheduling (default: realtime.realtime_priority, on)")


def load_from_args(args: argparse.Namespace):
    """The scenario with the flags applied; checks the flags' values. The key is found here,
    once (``common.runtime.auth.require_key``): refused on the command line, a relative key
    file made absolute, the default key file pinned as ``key_file``, and no key at all
    refused unless ``--insecure``."""
    from common.scenario import load_scenario

    refuse_key_overrides(args.overrides)
    sc = load_scenario(args.scenario, args.overrides)
    rt = sc.realtime
    if args.duration_s is not None:
        if not math.isfinite(args.duration_s) or args.duration_s < 0:
            raise ConfigError("--duration-s", f"must be >= 0, got {args.duration_s}")
        rt = dataclasses.replace(rt, duration_s=args.duration_s)
    if getattr(args, "realtime_priority", None) is not None:
        rt = dataclasses.replace(rt, realtime_priority=args.realtime_priority)
    if getattr(args, "key_file", None):
        rt = dataclasses.replace(rt, key_file=args.key_file)
    # a bad key, or none, fails at start in every process (ConfigError, UserError)
    rt, _, _ = require_key("", rt, bool(getattr(args, "insecure", False)))
    return dataclasses.replace(sc, realtime=rt)


class StopFlag:
    """SIGINT/SIGTERM set the flag; the loop checks it every step."""

    def __init__(self):
        self.event = threading.Event()
        self._previous = {}

    def install(self) -> "StopFlag":
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, lambda *_: self.event.set())
        # `kill -USR1 PID` prints every Python thread's stack to stderr: what a process that
        # does not stop is waiting for (the tests send it before they SIGKILL one)
        faulthandler.register(signal.SIGUSR1, all_threads=True)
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


def side_command(parts: SideParts):
    """``(add_arguments, run)`` of the ``bilateral`` subcommand that runs side ``parts``."""
    return add_arguments, lambda args: run_side(args, parts)


def run_side(args: argparse.Namespace, parts: SideParts) -> int:
    """`bilateral master|slave`: one side's process (see the module docstring)."""
    import zenoh

    from common.runtime.transport import Keys, declare_alive, open_session

    side, peer = parts.name, parts.peer_name
    sc = load_from_args(args)
    zcfg = zenoh_config_for(side, args, sc.zenoh)
    keys = Keys.for_config(zcfg)
    rt = sc.realtime
    key, where = find_key(rt)
    no_key = key_policy(side, key, zcfg, bool(getattr(args, "insecure", False)))
    if no_key:
        log(side, no_key, err=True)
    else:
        log(side, f"state packets authenticated with the key from {where}")
    state_key = keys.state(side)
    telem_key = keys.telemetry(side)
    peer_key = keys.net_state(peer) if rt.use_netem else keys.state(peer)

    recorder = None
    if args.record:
        from common.runtime.recording import Recorder
        recorder = Recorder(args.record)

    stop = StopFlag().install()
    session = poller = None
    # The loop object first: with --realtime-priority it puts this thread in SCHED_FIFO
    # before zenoh starts its threads, so they inherit it (otherwise a normal-priority zenoh
    # thread holding the GIL is preempted by the other side's FIFO loop: priority inversion).
    node = SideLoop(sc, parts, realtime=rt.realtime_priority, record_trace=bool(args.out))
    memory = lock_memory() if rt.realtime_priority else (False, "")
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
            from common.runtime.telemetry import JSON_SCHEMA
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

        from common.runtime.commands import attachment_of

        commands = node.commands
        node.command_key_exprs = {"control": keys.control, "force": getattr(keys, parts.command_key)
                                  if parts.command_key is not None else ""}
        subs = [session.declare_subscriber(peer_key, on_state),
                session.declare_subscriber(keys.control,
                                           lambda s: commands.append(("control", _payload(s), attachment_of(s))))]
        if parts.command_key is not None:  # the side's own commands, for its force source
            subs.append(session.declare_subscriber(getattr(keys, parts.command_key),
                                                   lambda s: commands.append(("force", _payload(s), attachment_of(s)))))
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
        loop = node.loop
        log(side, "scheduling: " + scheduling_line(rt.realtime_priority, (loop.realtime_ok, loop.realtime_message),
                                                   (loop.slice_ok, loop.slice_message), memory))
        if recorder is not None:
            log(side, f"recording to {args.record}")

        where = ", ".join(zcfg.connect) or "(no --connect endpoints)"
        warned_peer = warned_netem = False
        duration_ns = int(rt.duration_s * 1e9)
        t_start = time.monotonic_ns()
        timeout_ns = int(rt.peer_timeout_s * 1e9)
        step = node.step
        # what start-up built lives as long as the process: out of the collector's sight,
        # so a collection in the loop walks only what the loop made; the one full collection
        # runs here, before the first deadline (the costs: see common/tools/bench/BENCHMARKS.md,
        # "Runtime, transport and loops")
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
        # finalization, and CPython's pthread_exit then unwinds through native frames, which
        # aborts the process after a clean stop ("FATAL: exception not rethrown", SIGABRT).
        stop.event.set()
        if poller is not None:
            poller.join(timeout=2.0)
        if args.out:
            node.write_out(args.out)
        close_quietly(session, recorder)

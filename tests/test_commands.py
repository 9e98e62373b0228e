"""Authenticated commands and the relay's checks (issue 28 item 4): ``netem/config``,
``control`` and ``master/operator`` are tagged with the state packets' key
(``common.runtime.commands``); the relay checks the state packets before it queues them and
holds emulator settings to ``RelayBounds``; ``bilateral netem`` beyond loopback needs a key or
``--insecure``. No Zenoh here except the one subprocess; everything is checked by counters."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from common.errors import ConfigError, UserError
from common.parts import side_parts
from common.runtime.commands import (ATTACHMENT_SIZE, COMMAND_REASONS, CommandSigner, CommandVerifier,
                                     put_command)
from common.runtime.loop import FakeClock
from common.runtime.side_loop import SideLoop
from common.runtime.transport import Keys
from common.scenario import load_scenario
from common.wire.packet import Codec, Side
from common.wire.sender import StateSender
import netem.relay as nr

KEY = b"command-key-for-the-tests-0123456789"
OTHER = b"not-the-key-of-this-run-9876543210"
KEYS = Keys()
ROOT = Path(__file__).resolve().parent.parent


class Wall:
    """A settable wall clock (ns) for signers and verifiers."""

    def __init__(self, t_ns: int = 1_800_000_000 * 10**9):
        self.t = t_ns

    def __call__(self) -> int:
        return self.t


# ------------------------------------------------------------------ signer and verifier

def test_verifier_drops_untagged_forged_misdirected_and_replayed_commands_by_reason():
    wall = Wall()
    signer = CommandSigner(KEY, clock_ns=wall)
    ver = CommandVerifier(KEY, clock_ns=wall)
    k, msg = KEYS.control, b'{"command": "reset"}'
    att = signer.attachment(k, msg)
    assert len(att) == ATTACHMENT_SIZE
    assert ver.check(k, msg, att) is None                                            # genuine
    assert ver.check(k, msg, att) == "replayed"                                      # the same again
    assert ver.check(k, msg, None) == "missing_tag"                                  # no tag
    assert ver.check(k, msg, CommandSigner(OTHER).attachment(k, msg)) == "bad_tag"   # another key
    assert ver.check(k, b'{"command": "resex"}', signer.attachment(k, msg)) == "bad_tag"  # payload changed
    assert ver.check(k, msg, signer.attachment(KEYS.netem_config, msg)) == "bad_tag"  # for another key expr
    assert ver.check(k, msg, signer.attachment(Keys("other").control, msg)) == "bad_tag"  # another session
    assert ver.check(k, msg, b"\x00" * ATTACHMENT_SIZE) == "bad_tag"
    assert ver.check(k, msg, b"short") == "bad_tag"
    assert ver.dropped == {"missing_tag": 1, "unexpected_tag": 0, "bad_tag": 6, "replayed": 1}
    assert ver.accepted == 1 and ver.last_error.startswith("bad_tag")
    assert ver.check(k, msg, signer.attachment(k, msg)) is None                      # the next one passes


def test_a_receiver_started_after_a_capture_refuses_it_as_replayed():
    """A fresh receiver has no last counter for the sender: the counter's wall time refuses an
    old capture (older than MAX_AGE_S by the receiver's clock)."""
    wall = Wall()
    k, msg = KEYS.netem_config, b'{"m2s": "delay 1ms"}'
    captured = CommandSigner(KEY, clock_ns=wall).attachment(k, msg)
    wall.t += 301 * 10**9
    fresh = CommandVerifier(KEY, clock_ns=wall)
    assert fresh.check(k, msg, captured) == "replayed" and "old" in fresh.last_error
    assert fresh.accepted == 0


def test_keyless_commands_go_untagged_and_a_tagged_one_is_unexpected():
    ver = CommandVerifier(None)
    assert CommandSigner(None).attachment(KEYS.control, b"{}") is None
    assert ver.check(KEYS.control, b"{}", None) is None
    assert ver.check(KEYS.control, b"{}", CommandSigner(KEY).attachment(KEYS.control, b"{}")) == "unexpected_tag"


def test_put_command_tags_the_put():
    puts = []

    class Session:
        def put(self, key, payload, **kw):
            puts.append((key, payload, kw.get("attachment")))

    put_command(Session(), KEYS.control, b"x", CommandSigner(KEY))
    put_command(Session(), KEYS.control, b"y", CommandSigner(None))
    assert len(puts[0][2]) == ATTACHMENT_SIZE and puts[1][2] is None
    assert CommandVerifier(KEY).check(*puts[0]) is None


# ------------------------------------------------------------------ the relay's netem/config

def _relay(key=KEY, overrides=(), **kw):
    sc = load_scenario("paper", ['network.m2s="delay 100ms"', 'network.s2m="delay 100ms"', *overrides])
    return nr.Relay(sc.network, lambda d, b: None, codec=Codec(key), commands=CommandVerifier(key),
                 config_key=KEYS.netem_config, **kw)


def test_relay_config_untagged_forged_or_replayed_has_no_effect_and_is_counted():
    relay = _relay()
    evil = b'{"m2s": "delay 9000ms limit 100000"}'
    signer = CommandSigner(KEY)
    good_att = signer.attachment(KEYS.netem_config, b'{"m2s": "delay 20ms"}')
    assert not relay.configure(evil)                                                   # untagged
    assert not relay.configure(evil, CommandSigner(OTHER).attachment(KEYS.netem_config, evil))  # forged
    assert not relay.configure(evil, good_att)                                         # tag of another payload
    assert relay.emulators["m2s"].impairment.delay_ms == 100                           # nothing changed
    assert relay.configure(b'{"m2s": "delay 20ms"}', good_att)                          # genuine
    assert relay.emulators["m2s"].impairment.delay_ms == 20
    relay.configure(b'{"m2s": "delay 50ms"}', signer.attachment(KEYS.netem_config, b'{"m2s": "delay 50ms"}'))
    assert not relay.configure(b'{"m2s": "delay 20ms"}', good_att)                     # replayed
    assert relay.emulators["m2s"].impairment.delay_ms == 50
    st = relay.stats(percentiles=False)
    assert st["commands"]["dropped"] == {"missing_tag": 1, "unexpected_tag": 0, "bad_tag": 2, "replayed": 1}
    assert st["config_applied"] == 2 and st["config_errors"] == 0   # refused tags are not config errors


# ------------------------------------------------------------------ the sides' control and operator

def _side(side="master", key=KEY):
    sc = load_scenario("paper", [f'realtime.key="{key.decode()}"'] if key else [])
    node = SideLoop(sc, side_parts(side), clock=FakeClock())
    return node


def test_side_control_untagged_forged_or_replayed_has_no_effect_and_is_counted():
    node = _side("slave")
    for _ in range(20):
        node.step()
    msg = json.dumps({"command": "reset"}).encode()
    signer = CommandSigner(KEY)
    att = signer.attachment(KEYS.control, msg)
    node.commands.append(("control", msg))                                              # untagged
    node.step()
    assert node.resets == 0 and node.core.j == 21
    node.commands.append(("control", msg, CommandSigner(OTHER).attachment(KEYS.control, msg)))  # forged
    node.commands.append(("control", msg, signer.attachment(KEYS.master_operator, msg)))  # another key's tag
    node.step()
    assert node.resets == 0 and node.core.j == 22
    node.commands.append(("control", msg, att))                                         # genuine
    node.step()
    assert node.resets == 1
    node.commands.append(("control", msg, att))                                         # replayed
    node.step()
    assert node.resets == 1 and node.core.j == 2
    s = node.summary()
    assert s["commands"]["dropped"] == {"missing_tag": 1, "unexpected_tag": 0, "bad_tag": 2, "replayed": 1}
    assert s["invalid_control"] == 0   # dropped before parsing: not an invalid command


def test_master_operator_untagged_or_replayed_drag_has_no_effect_and_is_counted():
    node = _side("master")
    drag = json.dumps({"mode": "drag", "target": [0.5, 0.4, 0.0], "stiffness_npm": 5000}).encode()
    pause = json.dumps({"mode": "pause"}).encode()
    signer = CommandSigner(KEY)
    att = signer.attachment(KEYS.master_operator, drag)
    op = node.force_source
    node.commands.append(("force", drag))                                                # untagged
    node.step()
    assert op.mode == "script" and op.target is None and op.accepted == 0
    node.commands.append(("force", drag, CommandSigner(OTHER).attachment(KEYS.master_operator, drag)))
    node.step()
    assert op.mode == "script" and op.target is None and op.stiffness_npm == 200 and op.accepted == 0
    node.commands.append(("force", drag, att))
    node.commands.append(("force", pause, signer.attachment(KEYS.master_operator, pause)))
    node.step()
    assert op.mode == "pause" and op.accepted == 2
    node.commands.append(("force", drag, att))   # the captured drag again
    node.step()
    assert op.mode == "pause" and op.accepted == 2
    tel = node.telemetry_message(0, 0, node.last_record, [0.0, 0.0, 0.0], False)
    assert tel["commands_dropped"] == {"missing_tag": 1, "unexpected_tag": 0, "bad_tag": 1, "replayed": 1}


def test_keyless_side_still_takes_untagged_commands():
    node = _side("slave", key=None)
    node.step()
    node.commands.append(("control", json.dumps({"command": "reset"}).encode(), None))
    node.step()
    assert node.resets == 1 and sum(node.command_auth.dropped.values()) == 0


# ------------------------------------------------------------------ the relay's arrivals

def _master_packets(key, nonce, n, start=0):
    sender = StateSender(Side.MASTER, Codec(key), nonce)
    x = (0.3, 0.4, 0.0, 0.0, 0.0, 0.0)
    return [sender.encode(j, j * 1_000_000, x, False) for j in range(start, start + n)]


def _flood(relay, real, per_real):
    """Interleave per_real junk arrivals (one of each kind in turn) after every real packet."""
    untagged = _master_packets(None, 77, len(real) * per_real)
    forged = _master_packets(OTHER, 78, len(real) * per_real)
    slave = StateSender(Side.SLAVE, Codec(KEY), 5).encode(0, 0, (0.0,) * 6, False)
    kinds = [lambda n, i: untagged[n], lambda n, i: forged[n], lambda n, i: b"\xff" * 148,
             lambda n, i: b"\x00" * 65536, lambda n, i: real[n % (i + 1)],   # a real packet sent before
             lambda n, i: slave]
    queued = 0
    for i, pkt in enumerate(real):
        queued += relay.arrive("m2s", pkt)
        for k in range(per_real):
            relay.arrive("m2s", kinds[k % len(kinds)](i * per_real + k, i))
    return queued


def test_an_untagged_or_forged_flood_never_pushes_a_real_packet_out_of_the_queue():
    """50 real packets, each followed by 60 junk arrivals (untagged, another key's, foreign bytes,
    64 KiB, a replay of a real packet already queued, the slave's packet on m2s), into a queue of
    limit 60 with a 100 ms delay: nothing is released meanwhile (the clock stands still). The
    check: by counters, every real packet queued, none dropped by the limit, each junk arrival
    refused under its reason. The same flood into a relay that does not check fills the queue
    (the reference: without the check, the limit drops real packets)."""
    clock = [0]
    lim = ['network.m2s="delay 100ms limit 60"']
    real = _master_packets(KEY, 1234, 50)
    relay = _relay(overrides=lim, clock_ns=lambda: clock[0])
    assert _flood(relay, real, 60) == 50
    st = relay.stats(percentiles=False)["m2s"]
    assert st["received"] == 50 and st["in_flight"] == 50 and st["dropped_limit"] == 0, st
    assert st["refused"] == {"missing_tag": 500, "bad_tag": 500, "bad_magic": 500, "long": 500,
                             "replayed": 500, "wrong_side": 500}, st["refused"]

    sc = load_scenario("paper", lim)
    blind = nr.Relay(sc.network, lambda d, b: None, clock_ns=lambda: clock[0])   # codec=None: no check
    _flood(blind, _master_packets(KEY, 1234, 50), 60)
    bst = blind.stats(percentiles=False)["m2s"]
    assert bst["dropped_limit"] > 0 and bst["refused"] == {"long": 500}


def test_a_restarted_sender_is_queued_and_the_sequence_wraps():
    _seq_newer = nr._seq_newer

    relay = _relay()
    assert all(relay.arrive("m2s", p) for p in _master_packets(KEY, 1, 3))
    assert all(relay.arrive("m2s", p) for p in _master_packets(KEY, 2, 3))       # a new nonce: restart
    assert not relay.arrive("m2s", _master_packets(KEY, 1, 3)[2])                 # the old session's again
    st = relay.stats(percentiles=False)["m2s"]
    assert st["received"] == 6 and st["refused"] == {"replayed": 1}
    assert _seq_newer(0, 0xFFFFFFFF) and _seq_newer(5, 4) and not _seq_newer(4, 4) and not _seq_newer(3, 4)


# ------------------------------------------------------------------ bounds

@pytest.mark.parametrize("msg,field,bound", [
    ({"m2s": "delay 100000ms limit 4000000000"}, "m2s.delay_ms", "max_delay_ms"),
    ({"m2s": "delay 100ms limit 4000000000"}, "m2s.limit_packets", "max_limit_packets"),
    ({"s2m": {"delay_ms": 9000, "jitter_ms": 2000}}, "s2m.delay_ms + jitter_ms", "max_delay_ms"),
    ({"m2s": "delay 1ms slot 20s"}, "m2s.slot_max_delay_ms", "max_delay_ms"),
])
def test_netem_settings_beyond_the_bounds_are_refused_with_the_reason(msg, field, bound):
    from netem.core import Impairment

    cur = {"m2s": Impairment(delay_ms=100.0), "s2m": Impairment(delay_ms=100.0)}
    with pytest.raises(ConfigError) as exc:
        nr.parse_config_message(json.dumps(msg).encode(), cur)
    assert exc.value.field == field and bound in exc.value.reason
    relay = _relay()
    att = CommandSigner(KEY).attachment(KEYS.netem_config, json.dumps(msg).encode())
    assert not relay.configure(json.dumps(msg).encode(), att)
    st = relay.stats(percentiles=False)
    assert st["config_errors"] == 1 and bound in st["last_config_error"]
    assert st["m2s"]["impairment"]["delay_ms"] == 100 and st["m2s"]["impairment"]["limit_packets"] == 1000


def test_the_bounds_themselves_are_accepted_and_a_scenario_beyond_them_is_refused():
    b = nr.RelayBounds()
    from common.wire.packet import TAGGED_PACKET_SIZE
    assert (b.max_delay_ms, b.max_limit_packets, b.max_payload_bytes) == (10_000.0, 100_000, 2 * TAGGED_PACKET_SIZE)
    relay = _relay()
    ok = b'{"m2s": "delay 9s 1s limit 100000"}'
    assert relay.configure(ok, CommandSigner(KEY).attachment(KEYS.netem_config, ok))
    with pytest.raises(ConfigError, match="max_delay_ms"):
        _relay(overrides=['network.s2m="delay 11s"'])


# ------------------------------------------------------------------ bilateral netem without a key

def _netem_args(*extra):
    import argparse

    from netem.relay import add_arguments
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(["--duration-s", "0.1", *extra])


def test_netem_beyond_loopback_without_a_key_refuses_before_opening_a_session(monkeypatch, tmp_path):
    import common.runtime.transport as transport

    monkeypatch.delenv("BILATERAL_KEY", raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))  # no default key file either
    opened = []

    class Opened(Exception):
        pass

    def fake_open(cfg, **kw):
        opened.append(cfg)
        raise Opened

    monkeypatch.setattr(transport, "open_session", fake_open)
    from netem.relay import run
    with pytest.raises(UserError, match="no key.*--insecure"):
        run(_netem_args("--listen", "tcp/0.0.0.0:7599"))
    assert opened == []                                  # refused before any socket
    with pytest.raises(Opened):                          # --insecure: it goes on to open
        run(_netem_args("--listen", "tcp/0.0.0.0:7599", "--insecure"))
    with pytest.raises(UserError, match="no key.*--insecure"):  # loopback too, since the default key file
        run(_netem_args("--listen", "tcp/127.0.0.1:7599"))
    assert len(opened) == 1
    monkeypatch.setenv("BILATERAL_KEY", KEY.decode())
    with pytest.raises(Opened):                          # a key: it goes on to open
        run(_netem_args("--listen", "tcp/0.0.0.0:7599"))
    assert len(opened) == 2


def test_bilateral_netem_process_refuses_a_non_loopback_listen_without_a_key():
    from common.runtime.transport import free_tcp_port

    env = {k: v for k, v in os.environ.items() if k != "BILATERAL_KEY"}
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    p = subprocess.run([sys.executable, "-m", "netem", "--listen", f"tcp/0.0.0.0:{free_tcp_port()}",
                        "--duration-s", "2"], env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and "no key" in p.stderr and "--insecure" in p.stderr, (p.returncode, p.stderr)
    assert set(COMMAND_REASONS) == {"missing_tag", "unexpected_tag", "bad_tag", "replayed"}


# ------------------------------------------------------------------ real processes

def _zenoh_peer(port_self, *ports):
    from common.runtime.transport import ZenohConfig, open_session
    return open_session(ZenohConfig(listen=(f"tcp/127.0.0.1:{port_self}",),
                                    connect=tuple(f"tcp/127.0.0.1:{p}" for p in ports)))


def _latest(lock, box, pred, timeout_s):
    import time
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        with lock:
            m = box[-1] if box else None
        if m is not None and pred(m):
            return m
        time.sleep(0.05)
    with lock:
        return box[-1] if box else None


@pytest.mark.integration
def test_relay_process_untagged_flood_drops_no_real_packet_and_config_needs_the_tag(tmp_path):
    """A keyed ``bilateral netem`` (delay 300 ms, the default queue limit of 1000 packets) gets
    600 genuine master packets (200 a second, BLOCK: none lost on the way) while a stranger
    floods ``master/state`` with untagged packets as fast as it can. Counters only: every
    genuine packet queued, none dropped by the limit (600 < 1000 whatever the scheduling),
    the flood refused as ``missing_tag``. Then an untagged and a forged ``netem/config`` change
    nothing and are counted; the tagged one applies."""
    import threading
    import time

    import zenoh

    from common.runtime.transport import free_tcp_port, wait_for_peer
    from tests.proc_util import Procs, endpoints

    ports = {n: free_tcp_port() for n in ("netem", "test")}
    procs = Procs(tmp_path)
    key_text = KEY.decode()
    session = None
    try:
        procs.start("netem", ["-m", "netem", *endpoints(ports, "netem"), "--duration-s", "60",
                              "--set", 'network.m2s="delay 300ms"', "--spin-us", "0"],
                    env={"BILATERAL_KEY": key_text})
        session = _zenoh_peer(ports["test"], ports["netem"])
        assert wait_for_peer(session, KEYS, "netem", 20), procs.log("netem")
        lock, stats = threading.Lock(), []

        def on_stats(s):
            with lock:
                stats.append(json.loads(s.payload.to_bytes()))

        sub = session.declare_subscriber(KEYS.netem_stats, on_stats)  # noqa: F841
        assert _latest(lock, stats, lambda m: True, 10) is not None
        real = session.declare_publisher(KEYS.master_state, congestion_control=zenoh.CongestionControl.BLOCK)
        flood = session.declare_publisher(KEYS.master_state)
        genuine = _master_packets(KEY, 4242, 600)
        junk = _master_packets(None, 99, 64)
        stop = threading.Event()
        flooded = [0]

        def flooder():
            while not stop.is_set():
                for p in junk:
                    flood.put(p)
                flooded[0] += len(junk)

        t = threading.Thread(target=flooder, daemon=True)
        t.start()
        t_next = time.monotonic()
        for p in genuine:
            real.put(p)
            t_next += 0.005
            time.sleep(max(0.0, t_next - time.monotonic()))
        stop.set()
        t.join(5)
        m = _latest(lock, stats, lambda m: m["m2s"]["received"] >= 600
                    and m["m2s"].get("refused", {}).get("missing_tag", 0) > 0, 20)
        m2s = m["m2s"]
        m2s.setdefault("refused", {})   # (a relay without the check has no such counter)
        print("FLOOD", json.dumps({"flooded_puts": flooded[0], "refused": m2s["refused"],
                                   "received": m2s["received"], "dropped_limit": m2s["dropped_limit"]}))
        assert m2s["received"] == 600 and m2s["dropped_limit"] == 0, m2s
        assert m2s["refused"].get("missing_tag", 0) > 1000 and set(m2s["refused"]) == {"missing_tag"}, m2s

        evil = b'{"m2s": "delay 9000ms"}'
        session.put(KEYS.netem_config, evil)
        session.put(KEYS.netem_config, evil, attachment=CommandSigner(OTHER).attachment(KEYS.netem_config, evil))
        m = _latest(lock, stats, lambda m: sum(m["commands"]["dropped"].values()) >= 2, 10)
        assert m["commands"]["dropped"] == {"missing_tag": 1, "unexpected_tag": 0, "bad_tag": 1, "replayed": 0}, m
        assert m["m2s"]["impairment"]["delay_ms"] == 300 and m["config_applied"] == 0
        put_command(session, KEYS.netem_config, b'{"m2s": "delay 50ms"}', CommandSigner(KEY))
        m = _latest(lock, stats, lambda m: m["config_applied"] == 1, 10)
        assert m["m2s"]["impairment"]["delay_ms"] == 50, m
    finally:
        if session is not None:
            session.close()
        procs.stop_all()


@pytest.mark.integration
def test_side_process_drops_an_untagged_reset_and_takes_the_tagged_one(tmp_path):
    """A keyed slave alone (no master: it steps in its safe state and sends telemetry). An
    untagged and a forged reset on ``control`` are counted in its telemetry and reset nothing;
    the tagged one resets it once."""
    import threading

    from common.runtime.transport import free_tcp_port, wait_for_peer
    from tests.proc_util import Procs, endpoints

    ports = {n: free_tcp_port() for n in ("slave", "test")}
    procs = Procs(tmp_path)
    session = None
    try:
        procs.start("slave", ["-m", "slave", *endpoints(ports, "slave"), "--duration-s", "60",
                              "--set", "realtime.use_netem=false"], env={"BILATERAL_KEY": KEY.decode()})
        session = _zenoh_peer(ports["test"], ports["slave"])
        assert wait_for_peer(session, KEYS, "slave", 30), procs.log("slave")
        lock, tel = threading.Lock(), []

        def on_tel(s):
            with lock:
                tel.append(json.loads(s.payload.to_bytes()))

        sub = session.declare_subscriber(KEYS.slave_telemetry, on_tel)  # noqa: F841
        assert _latest(lock, tel, lambda m: True, 30) is not None, procs.log("slave")
        reset = json.dumps({"command": "reset"}).encode()
        session.put(KEYS.control, reset)
        session.put(KEYS.control, reset, attachment=CommandSigner(OTHER).attachment(KEYS.control, reset))
        m = _latest(lock, tel, lambda m: sum(m["commands_dropped"].values()) >= 2, 10)
        assert m["commands_dropped"] == {"missing_tag": 1, "unexpected_tag": 0, "bad_tag": 1, "replayed": 0}, m
        assert m["resets"] == 0
        put_command(session, KEYS.control, reset, CommandSigner(KEY))
        m = _latest(lock, tel, lambda m: m["resets"] >= 1, 10)
        assert m["resets"] == 1, m
    finally:
        if session is not None:
            session.close()
        procs.stop_all()


def test_keyless_relay_checks_the_format_but_keeps_no_sequence_filter():
    """Without a key anybody can make a packet with the master's nonce and a far-ahead seq: a
    keyless relay must not let one refuse the master's own next packets (the link judges)."""
    relay = _relay(key=None)
    real = _master_packets(None, 9, 5)
    forged_ahead = StateSender(Side.MASTER, Codec(None), 9)
    forged_ahead.seq = 10**6
    assert relay.arrive("m2s", forged_ahead.encode(0, 0, (0.0,) * 6, False))
    assert all(relay.arrive("m2s", p) for p in real)
    assert not relay.arrive("m2s", _master_packets(KEY, 9, 1)[0])       # tagged, and no key: refused
    assert not relay.arrive("m2s", b"\xff" * 132)
    assert relay.stats(percentiles=False)["m2s"]["refused"] == {"unexpected_tag": 1, "bad_magic": 1}

"""Integration: a forger on the Zenoh network against the default `bilateral demo`.

The forger is a zenoh-python script that knows only the README's wire format: it listens to
the master's state and publishes well-formed packets (valid CRC, fresh timestamps) on the
relay's output that the slave reads, in six variants one after the other: a nonce of its own
with the master's position + 0.3 m (the attack of issue 13), the master's own nonce with
seq + 1, a made-up tag, replays of the master's packets, a new nonce every 100 ms, and values
at the edge of the valid range. With the demo's key (the default) none of it reaches the
slave; without a key (--insecure, loopback) the limits bound what does."""
from __future__ import annotations

import json
import os
import random
import struct
import subprocess
import sys
import time
import zlib

import numpy as np
import pytest

from common.runtime.trace import combined_trace, load_side_trace
from common.runtime.transport import free_port_block
from common.scenario import load_scenario
from tests.proc_util import ROOT

pytestmark = pytest.mark.integration

DELAY_MS = 100.0
RUN_S = 17.0
FORGE_FROM_S, VARIANT_S = 4.0, 1.5
VARIANTS = ("new_nonce", "own_nonce_next_seq", "fake_tag", "replay", "nonce_every_100ms", "edge_of_range")
# README, version 3: magic, version, side, flags, seq, nonce, j, t_ns, X, force, wave, energy, model
BODY = struct.Struct("<4sBBHIIQq6d3d2dd5d")
HEAD = struct.Struct("<4sBBHIIQq6d")  # the first 80 bytes: up to X


def _packet(seq, nonce, j, t_ns, x, flags=0, tag=b""):
    body = BODY.pack(b"BLT1", 3, 1, flags, seq & 0xFFFFFFFF, nonce & 0xFFFFFFFF, j, t_ns, *x, 0.0, 0.0, 0.0,
                     0.0, 0.0, 0.0, *(0.0,) * 5)
    return body + struct.pack("<I", zlib.crc32(body)) + tag


def _fields(data):
    _, _, _, flags, seq, nonce, j, t_ns, *x = HEAD.unpack(bytes(data[:80]))
    return seq, nonce, j, t_ns, tuple(x), flags


class Forger:
    """Listens to bilateral/<session>/master/state, publishes on .../net/master/state."""

    def __init__(self, session: str, connect: list[str]):
        import zenoh

        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"peer"')
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        self.z = zenoh.open(cfg)
        self.pub = self.z.declare_publisher(f"bilateral/{session}/net/master/state")
        self.latest = None
        self.history: list[bytes] = []
        self.sub = self.z.declare_subscriber(f"bilateral/{session}/master/state", self._on)
        self.sent = {v: 0 for v in VARIANTS}
        self.rnd = random.Random(13)

    def _on(self, sample):
        data = sample.payload.to_bytes()
        self.latest = data
        if len(self.history) < 20000:
            self.history.append(data)

    def forge(self, variant: str, until: float) -> None:
        rnd = self.rnd
        my_seq, nonce, nonce_t = 0, rnd.getrandbits(32), time.monotonic()
        while time.monotonic() < until:
            if self.latest is None:
                time.sleep(0.001)
                continue
            seq, real_nonce, j, t_ns, x, _ = _fields(self.latest)
            off = (x[0] + 0.3,) + x[1:]
            if variant == "new_nonce":
                out = [_packet(my_seq, nonce, j, t_ns, off)]
            elif variant == "own_nonce_next_seq":
                out = [_packet(seq + 1, real_nonce, j + 1, t_ns + 1_000_000, off)]
            elif variant == "fake_tag":
                out = [_packet(seq + 1, real_nonce, j + 1, t_ns + 1_000_000, off, flags=1, tag=rnd.randbytes(16))]
            elif variant == "replay":
                old = self.history[rnd.randrange(len(self.history))]
                out = [self.latest, old]
            elif variant == "nonce_every_100ms":
                if time.monotonic() - nonce_t > 0.1:
                    nonce, nonce_t, my_seq = rnd.getrandbits(32), time.monotonic(), 0
                out = [_packet(my_seq, nonce, j + 1, t_ns + 1_000_000, off)]
            else:  # edge_of_range: just inside the receiver's max_abs_state (1e6)
                edge = tuple(rnd.choice((-1, 1)) * (1e6 - 1.0) for _ in range(6))
                out = [_packet(seq + 1, real_nonce, j + 1, t_ns + 1_000_000, edge)]
            for data in out:
                self.pub.put(data)
                self.sent[variant] += 1
            my_seq += 1
            time.sleep(0.001)

    def close(self):
        self.z.close()


def _demo(tmp_path, insecure: bool):
    base = free_port_block(4)
    session = f"forge{os.getpid()}{int(insecure)}"
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "common.cli", "demo", "--no-dashboard", "--duration-s", str(RUN_S), "--out",
           str(out), "--delay-ms", str(DELAY_MS), "--base-port", str(base), "--session", session]
    if insecure:
        cmd.append("--insecure")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("BILATERAL_KEY", None)
    log = open(tmp_path / "demo.log", "wb")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    forger = None
    try:
        time.sleep(1.0)
        # the forger joins as one more peer on loopback, as anyone on the host could
        forger = Forger(session, [f"tcp/127.0.0.1:{base + k}" for k in range(3)])
        time.sleep(FORGE_FROM_S - 1.0)
        t = time.monotonic()
        windows = {}
        for v in VARIANTS:
            windows[v] = time.time()
            forger.forge(v, t + VARIANT_S)
            t += VARIANT_S
        assert proc.wait(RUN_S + 60) == 0, (tmp_path / "demo.log").read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        log.close()
        if forger is not None:
            forger.close()
    parts = {s: json.loads((out / f"{s}.json").read_text()) for s in ("master", "slave", "netem")}
    sc = load_scenario("paper")
    tr = combined_trace(load_side_trace(out / "master.npz"), load_side_trace(out / "slave.npz"), sc.h_s)
    return sc, parts, tr, forger.sent, (tmp_path / "demo.log").read_text()


def _delayed_error(tr, delay_s):
    """|chi_s(t) - chi_m(t - D)| (x, y) on the grid, from when both ran D."""
    t = tr["t_s"]
    i = t >= t[0] + delay_s + 0.5
    past = np.column_stack([np.interp(t[i] - delay_s, t, tr["chi_m"][:, c]) for c in range(2)])
    return np.linalg.norm(tr["chi_s"][i, :2] - past, axis=1)


def test_forger_against_the_default_demo_changes_nothing(tmp_path):
    sc, parts, tr, sent, log = _demo(tmp_path, insecure=False)
    assert "fresh key for this run" in log
    # ~1,000 per variant on a quiet host; the forger's 1 ms sleeps stretch under the demo's FIFO
    # sides (196 of one variant once in CI): 100 each is still every forgery kind, many times
    assert all(n > 100 for n in sent.values()), sent
    slave, master = parts["slave"], parts["master"]
    bad = slave["link"]["dropped"]
    # untagged forgeries: missing_tag; a made-up tag: bad_tag; replays: duplicate/stale/too_old
    assert bad.get("missing_tag", 0) >= sent["new_nonce"] + sent["own_nonce_next_seq"] + sent["edge_of_range"]
    assert bad.get("bad_tag", 0) >= sent["fake_tag"]
    # the real master's stream is plausible; one clamped step was seen once in a clean-clone CI
    # run (a host stall: the late master catches up and its velocity estimate corrects at once)
    assert slave["link"]["peer_restarts"] == 0 and slave["link"]["implausible"] <= 2
    for p in (slave, master):
        assert p["divergences"] == 0 and p["resets"] == 0, p
    # the slave follows the delayed master a few tens of ms behind its playout delay (its own
    # tracking lag: 7.2 mm max at D, 4.9 mm at D + 30 ms in one run); a forged stream would put
    # it off the master's path at every lag. Its closest lag within D + 50 ms; it was 7-11 mm at D
    d_s = slave["link"]["playout_delay_ms"] / 1e3
    lag_s, err = min(((d_s + k * 0.005, _delayed_error(tr, d_s + k * 0.005)) for k in range(11)),
                     key=lambda x: x[1].max())
    # 10 mm, and what a stall of this host measured in the run explains (as test_processes)
    stall_s = max(parts["netem"]["release_error_us"]["max"], master["loop"]["period_error_max_us"],
                  slave["loop"]["period_error_max_us"]) / 1e6
    allow = np.linalg.norm(tr["chi_dot_m"][:, :2], axis=1).max() * stall_s
    print(f"keyed: sent {sent}; slave dropped {bad}; off the master delayed {lag_s * 1e3:.0f} ms: max "
          f"{err.max() * 1e3:.2f} mm "
          f"(stall allowance {allow * 1e3:.2f} mm)")
    assert err.max() < 0.010 + allow, f"slave {err.max() * 1e3:.1f} mm off the master's delayed path"


def test_forger_without_a_key_is_bounded(tmp_path):
    """No key (--insecure, loopback): new nonces are refused while the master talks
    (session_busy); a packet with the master's own nonce and a sequence number the master
    then sends too is a conflicting copy: a forgery, and the slave distrusts the stream (its
    safe state) until the forger has been quiet for the watchdog period. Nothing diverges and
    the slave never moves faster than the limit."""
    sc, parts, tr, sent, log = _demo(tmp_path, insecure=True)
    assert "NOT authenticated" in log
    slave, master = parts["slave"], parts["master"]
    speed = np.abs(tr["chi_dot_s"][:, :2]).max()
    print(f"no key: sent {sent}; slave link {slave['link']}; divergences {slave['divergences']}/"
          f"{master['divergences']}, resets {slave['resets']}/{master['resets']}; slave speed max "
          f"{speed:.3f} m/s; x_d speed max {np.abs(tr['x_d_s'][:, 3:5]).max():.3f}; "
          f"slave |u| max {np.abs(tr['u_s']).max(axis=0)}")
    assert slave["link"]["dropped"].get("session_busy", 0) > 0  # new nonces while the master talks
    assert slave["link"]["conflicts"] > 0 and tr["safe_s"].any()  # the master's own nonce: caught
    for p in (slave, master):
        assert p["divergences"] == 0 and p["resets"] == 0, p
    assert speed <= sc.link.max_speed_mps
    assert np.abs(tr["x_d_s"][:, 3:5]).max() <= sc.link.max_speed_mps

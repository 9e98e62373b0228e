"""Unit tests of the real-time side loop, the operator sources and the relay's config
handling, with FakeClock and no Zenoh."""
import json

import numpy as np
import pytest

from common.errors import ConfigError
from common.parts import side_parts
from common.runtime.loop import FakeClock
from common.runtime.side_loop import SideLoop
from common.runtime.trace import combined_trace
from common.scenario import load_scenario
from common.wire.link import hold_reference
from common.wire.packet import Codec, Side, decode
from common.wire.sender import StateSender
from master.operator import OperatorSource, scripted_force
from netem.core import Impairment
from netem.relay import Relay, parse_config_message


def _loop(side="master", overrides=(), **kw):
    sc = load_scenario("paper", list(overrides))
    states, tels = [], []
    node = SideLoop(sc, side_parts(side), clock=FakeClock(), publish_state=states.append, publish_telemetry=tels.append, **kw)
    return sc, node, states, tels


def test_state_every_step_telemetry_decimated_to_rate():
    sc, node, states, tels = _loop(overrides=["realtime.telemetry_rate_hz=50"])
    for _ in range(200):
        node.step()
    assert len(states) == 200
    assert node.telemetry_every == 20 and len(tels) == 10
    msg = json.loads(tels[1])
    assert msg["side"] == "master" and msg["j"] == 20 and msg["t_s"] == pytest.approx(0.02)
    assert {"chi_hat", "s", "u", "theta_true", "loop", "link", "safe", "operator"} <= set(msg)
    # FakeClock: exact 1 ms periods, no misses
    assert node.loop.stats()["missed_deadlines"] == 0
    pkts = [decode(b) for b in states]
    assert [p.sample_index for p in pkts] == list(range(200))
    assert [p.seq for p in pkts] == list(range(200))
    assert np.diff([p.sample_time_ns for p in pkts]).tolist() == [1_000_000] * 199


def test_telemetry_waits_for_slack_before_the_next_deadline():
    # telemetry runs on the loop thread only when >= telemetry_slack_us remain before the
    # spin for the next deadline; a loop that never has that slack still sends at half rate
    sc, node, states, tels = _loop(overrides=["realtime.telemetry_rate_hz=100", "realtime.spin_us=200",
                                              "realtime.telemetry_slack_us=500"])
    slow = {"ns": 0}
    node.publish_state = lambda b: (states.append(b), node.clock.advance(slow["ns"]))
    node.step()                          # step 0: 800 us of slack -> sent at once
    assert len(tels) == 1 and json.loads(tels[0])["j"] == 0
    slow["ns"] = 400_000                 # 1000 - 400 - 200 = 400 us < 500 us of slack
    for _ in range(10):
        node.step()
    assert len(tels) == 1 and node.telemetry_deferred == 1    # step 10's message waits
    slow["ns"] = 0
    node.step()                          # step 11 has the slack: step 10's message goes out
    assert len(tels) == 2 and json.loads(tels[1])["j"] == 10
    slow["ns"] = 400_000
    for _ in range(60):                  # never any slack: sent after 10 steps of waiting (newest)
        node.step()
    assert [json.loads(t)["j"] for t in tels[2:]] == [30, 50, 70]
    assert node.summary()["telemetry_deferred_steps"] == node.telemetry_deferred > 0
    # the loop's spin reaches the summary (lockstep clock: a fixed spin, the configured one)
    loop = node.summary()["loop"]
    assert loop["spin_us"] == sc.realtime.spin_us and loop["sleep_late_p99_us"] is None, loop


def test_packet_published_before_the_step_is_the_steps_estimate():
    sc, node, states, _ = _loop()
    recs = [node.step() for _ in range(50)]
    for b, rec in zip(states, recs):
        assert np.array_equal(np.array(decode(b).x), rec.x_hat)


def test_slow_step_counts_missed_deadlines_and_physics_keeps_wall_time():
    sc, node, states, _ = _loop()
    node.step()
    node.clock.inject_stall(5_500_000)
    node.step()
    node.step()
    assert node.loop.stats()["missed_deadlines"] == 5
    assert node.core.j == 3  # 3 control steps (3 packets) ...
    assert node.core.arm.t_s == pytest.approx(8e-3)  # ... and 3 + 5 periods of physics (tests/test_wall_time.py)


def test_own_stall_does_not_raise_the_playout_delay():
    """A side that stalls 300 ms (missed deadlines) gets the peer's backlog stamped when it
    runs again. It tells its link, so D stays at the network's 50 ms + margin (without, the
    link would take the backlog's up-to-350 ms for network delay: tests/test_link.py)."""
    sc, node, states, _ = _loop(side="slave")
    peer = StateSender(Side.MASTER, Codec(None), 7)
    x = (3.0, 3.2, 1.0, 0.0, 0.0, 0.0)
    h, delay = 1_000_000, 50_000_000
    sent = 0

    def deliver(until_ns: int, stamp=None):
        nonlocal sent
        while sent * h + delay <= until_ns:
            t = sent * h
            node.inbox.append((stamp if stamp is not None else t + delay, peer.encode(sent, t, x, False)))
            sent += 1

    for _ in range(1500):
        deliver(node.clock.now_ns())
        node.step()
    assert node.link.playout_delay_ns == 52_000_000
    node.clock.inject_stall(300_000_000)
    wake = node.loop.timing.deadline_ns + h + 300_000_000
    deliver(wake, stamp=wake)  # the backlog, stamped as the side runs again
    node.step()
    assert node.loop.timing.missed >= 299 and abs(node.clock.now_ns() - wake) < h
    for _ in range(100):
        deliver(node.clock.now_ns())
        node.step()
    assert node.link.playout_delay_ns == 52_000_000 and node.link.delay_unmeasured >= 300
    assert node.summary()["link"]["playout_delay_ms"] == pytest.approx(52.0)


def test_summary_counts_drops_under_the_lockstep_name():
    """`--out` JSON (and so summary.json) has link.dropped with every reason, as `sim --out` has."""
    from common.tools.sim import simulate

    sc, node, _, _ = _loop(side="slave")
    node.inbox.append((node.clock.now_ns(), b"BLT1"))  # 4 bytes: short
    node.step()
    link = node.summary()["link"]
    assert "bad" not in link and link["dropped"]["short"] == 1 and sum(link["dropped"].values()) == 1
    lockstep = simulate(load_scenario("paper", ["sim.duration_s=0.01"])).link_stats
    assert set(link["dropped"]) == set(lockstep["slave"]["dropped"]) == set(lockstep["master"]["dropped"])


def test_hold_start_pose_then_follow_then_safe_when_stale():
    sc, node, states, _ = _loop(side="slave", overrides=["link.mode=latest"])
    peer = StateSender(Side.MASTER, Codec(None), 7)
    node.step()
    assert not node.safe
    # near the start pose: a first sample further away is approached from it (test_limits)
    x = tuple(float(v) for v in node.x0[:3] + np.array([0.001, -0.001, 0.002])) + (0.0, 0.0, 0.0)
    t = node.clock.now_ns()
    node.inbox.append((t, peer.encode(0, t, x, False)))
    node.step()
    # (SideCore may filter the reference it records, so check what the link handed over)
    assert node.link.accepted == 1 and not node.safe
    assert np.allclose(hold_reference(node.link, node.x0, node.clock.now_ns())[0], x)
    node.clock.advance(600_000_000)  # > watchdog 500 ms
    node.step()
    assert node.safe and node.link.safe_state_entries == 1


def test_control_reset_and_bad_control_counted():
    sc, node, states, _ = _loop()
    for _ in range(30):
        node.step()
    node.commands.append(("control", b"{not json"))
    node.commands.append(("control", json.dumps({"command": "explode"}).encode()))
    node.step()
    assert node.invalid_control == 2 and node.core.j == 31
    node.commands.append(("control", json.dumps({"command": "reset"}).encode()))
    node.step()
    # the step after the reset ran the script from its start (t = 0)
    assert node.resets == 1 and node.core.j == 1 and node.force_source.script_steps == 0


def test_reset_command_new_session_and_pre_reset_packets_dropped():
    """A reset takes a new nonce (seq and j from 0, as a restart) and the side's link drops
    the peer's packets sent before the reset still in flight (300 ms), by their nonce: the
    reference stays at the start pose until the peer's post-reset stream arrives."""
    sc, node, states, _ = _loop(side="slave", overrides=["link.mode=latest"])
    peer = StateSender(Side.MASTER, Codec(None), 7)
    delay = 300_000_000
    flight = []  # (arrival_ns, bytes)
    far = (0.5, 0.4, 0.1, 0.0, 0.0, 0.0)  # where the peer was before the reset

    def run(n, x):
        for _ in range(n):
            t = node.clock.now_ns()
            flight.append((t + delay, peer.encode(node.core.j, t, x, False)))
            while flight and flight[0][0] <= t:
                node.inbox.append(flight.pop(0))
            node.step()

    run(600, far)
    assert node.link.accepted > 200
    nonce = node.sender.nonce
    node.commands.append(("control", json.dumps({"command": "reset"}).encode()))
    peer.new_session(8)  # the peer's reset at the same time
    n_before = len(states)
    start = tuple(node.x0.tolist())
    refs = []
    for _ in range(400):
        run(1, start)
        refs.append(hold_reference(node.link, node.x0, node.clock.now_ns())[0])
    first = decode(states[n_before])
    assert node.resets == 1 and node.sender.nonce != nonce
    assert (first.session, first.seq, first.sample_index) == (node.sender.nonce, 0, 0)
    assert node.link.dropped["pre_reset"] >= 290 and node.link.accepted > 0
    assert node.link.stats()["dropped"]["pre_reset"] == node.summary()["link"]["dropped"]["pre_reset"]
    assert max(np.abs(np.asarray(r) - start).max() for r in refs) < 1e-9  # never `far`


def test_operator_script_pause_drag():
    sc = load_scenario("paper")
    op = OperatorSource(sc.operator, sc.h_s)

    class Arm:
        periods = 0  # one period per force() call below, as a side steps its arm

        def state(self):
            class S:
                chi = np.array([1.0, 2.0, 0.5])
                chi_dot = np.array([0.1, 0.0, 0.2])
            return S()

    arm = Arm()

    def force():
        f = op.force(arm)
        arm.periods += 1
        return f

    f = [force() for _ in range(3)]
    assert np.allclose(f[2], scripted_force(sc.operator, 2 * sc.h_s))
    assert op.telemetry()["operator"]["release_s"] == sc.operator.release_s  # the dashboard's script timeline
    assert op.handle(b'{"mode": "pause"}')
    assert np.all(force() == 0) and op.script_steps == 2   # script clock frozen
    assert op.handle(json.dumps({"mode": "drag", "target": [1.5, 2.0, 0.5], "stiffness_npm": 100,
                                 "damping_nspm": 10}).encode())
    assert np.allclose(force(), [100 * 0.5 - 10 * 0.1, 0.0, -0.01 * 10 * 0.2])
    assert op.handle(b'{"mode": "script"}')
    assert np.allclose(force(), scripted_force(sc.operator, 3 * sc.h_s))
    for bad in (b"", b"[]", b'{"mode": "fly"}', b'{"mode": "drag"}', b'{"mode": "drag", "target": [1, 2]}',
                b'{"mode": "drag", "target": [1, 2, NaN]}', b'{"mode": "pause", "stiffness_npm": -1}',
                b'{"mode": "pause", "extra": 1}', b"\xff\xfe"):
        assert not op.handle(bad)
    assert op.invalid == 9 and op.mode == "script"


def test_relay_config_messages():
    cur = {"m2s": Impairment(delay_ms=100.0), "s2m": Impairment(delay_ms=100.0)}
    new = parse_config_message(b'{"m2s": "delay 50ms 5ms", "s2m": {"loss_pct": 10}}', cur)
    assert new["m2s"].delay_ms == 50 and new["m2s"].jitter_ms == 5
    assert new["s2m"].delay_ms == 100 and new["s2m"].loss_pct == 10
    for bad in (b"nope", b"{}", b'{"x2y": "delay 1ms"}', b'{"m2s": "delay banana"}',
                b'{"m2s": {"delay_ms": -5}}', b'{"m2s": 5}'):
        with pytest.raises(ConfigError):
            parse_config_message(bad, cur)


def test_relay_releases_at_due_time_and_counts_bad_config():
    """Packets reach the subscriber (the publish callback) 5 ms after they arrived, stamped
    on both ends here, not by the emulator's own due time: never early, the median within
    1 ms (measured: min 5.005 ms, median 5.007-5.020 ms, also with both cores busy; the
    slowest of 20 up to 11.6 ms then, so no bound on it)."""
    import time

    sc = load_scenario("paper", ['network.m2s="delay 5ms"', 'network.s2m="delay 5ms"'])
    sent, got = {}, {}
    relay = Relay(sc.network, lambda d, b: got.setdefault(b, (d, time.monotonic_ns())))
    relay.start()
    try:
        for i in range(20):
            payload = i.to_bytes(4, "big") + b"x" * 80
            sent[payload] = time.monotonic_ns()
            relay.arrive("m2s", payload)
            time.sleep(0.001)
        assert not relay.configure(b'{"m2s": "delay -1ms"}')
        assert relay.configure(b'{"s2m": {"delay_ms": 1}}')
        time.sleep(0.1)
    finally:
        relay.stop()
    st = relay.stats()
    assert sorted(got) == sorted(sent) and {d for d, _ in got.values()} == {"m2s"}
    assert st["config_errors"] == 1 and "delay" in st["last_config_error"]
    assert st["config_applied"] == 1  # the dashboard's "applied" (issue 20)
    assert st["s2m"]["impairment"]["delay_ms"] == 1
    delays_ms = sorted((got[p][1] - t) / 1e6 for p, t in sent.items())
    assert delays_ms[0] >= 5.0 and delays_ms[len(delays_ms) // 2] < 6.0, delays_ms


def test_combined_trace_aligns_by_sample_time():
    h = 0.001
    n = 100

    def side(t0_ns):
        tr = {k: np.zeros((n, w)) for k, w in (("chi", 3), ("chi_dot", 3), ("chi_hat", 3), ("chi_dot_hat", 3),
                                               ("theta_hat", 3), ("theta_true", 3), ("s", 3), ("u", 3),
                                               ("tau", 3), ("force_ext", 3), ("x_d", 6))}
        tr["sample_ns"] = t0_ns + np.arange(n) * 1_000_000
        tr["chi"][:, 0] = tr["sample_ns"] / 1e9
        tr["safe"] = np.zeros(n, bool)
        return tr

    c = combined_trace(side(1_000_000_000), side(1_010_000_000), h)
    assert c["t_s"][0] == pytest.approx(0.010) and len(c["t_s"]) == 90
    assert np.allclose(c["chi_m"][:, 0], c["chi_s"][:, 0])
    # a side that recorded nothing (its process failed to start): an empty trace, not an IndexError
    empty = {k: v[:0] for k, v in side(0).items()}
    for a, b in ((empty, side(0)), (side(0), empty), (empty, empty)):
        c = combined_trace(a, b, h)
        assert len(c["t_s"]) == 0 and c["chi_m"].shape == (0, 3) and c["safe_s"].shape == (0,)


def test_hold_reference_before_first_packet():
    from common.wire.link import Link, LinkConfig
    link = Link(LinkConfig(), 0.001, Side.SLAVE)
    x0 = np.arange(6.0)
    xd, xdn, safe = hold_reference(link, x0, 0)
    assert xd is x0 and xdn is x0 and safe is False


def test_telemetry_encode_nonfinite_to_null_numpy_to_lists():
    from common.runtime import telemetry

    plain = {"v": 1, "u": [1.5, -2.0, 0.25], "link": {"delay_p50_ms": 300.5, "mode": "playout"}}
    assert json.loads(telemetry.encode(plain)) == plain
    odd = {"v": 1, "u": np.array([1.0, np.nan, np.inf]), "n": np.int64(3), "x": (float("-inf"), 2.0),
           "loop": {"p99": float("nan"), "text": "no NaN here"}}
    data = telemetry.encode(odd)
    assert b"NaN" not in data.replace(b"no NaN here", b"") and b"Infinity" not in data
    assert json.loads(data) == {"v": 1, "u": [1.0, None, None], "n": 3, "x": [None, 2.0],
                                "loop": {"p99": None, "text": "no NaN here"}}


def test_state_sender_encode_is_the_packets_bytes():
    # the fast path (no packet object) and encode(packet) give the same bytes and sequence
    for key in (None, b"k" * 16):
        fast, slow = StateSender(Side.SLAVE, Codec(key), 77), StateSender(Side.SLAVE, Codec(key), 77)
        for j, safe in ((0, False), (1, True), (2, False)):
            x = np.array([0.1, -0.2, 0.3, 1e-3, 0.0, -4.5]) * (j + 1)
            assert fast.encode(j, 10**9 + j, x, safe) == slow.codec.encode(slow.packet(j, 10**9 + j, x, safe))
        assert fast.seq == slow.seq == 3


def test_telemetry_takes_the_fast_json_path():
    """Every value of a side's telemetry is a finite plain number or null, so
    ``telemetry.encode`` sends it as it is: a NaN energy without a passivity layer sent each
    message through the whole-message cleaning (443 us against 202 per message)."""
    from common.runtime import telemetry

    for side in ("master", "slave"):
        sc = load_scenario("paper")
        node = SideLoop(sc, side_parts(side), clock=FakeClock())
        for _ in range(60):
            node.step()
        msg = node.telemetry_message(node.core.j, 0, node.last_record, node.core.arm.skel.getPositions(), False)
        text = telemetry._dumps(msg)     # raises TypeError on a value json cannot take
        assert "NaN" not in text and "Infinity" not in text, side
        assert msg["force_channel"]["energy_j"] is None or np.isfinite(msg["force_channel"]["energy_j"])

"""Scripted timelines: steps, outages, ramps, applied to a live emulator."""
from __future__ import annotations

import struct
import tomllib

import pytest

from common.errors import ConfigError
from netem.core import Impairment
from netem.timeline import ScheduledEmulator, Step, Timeline

MS = 1_000_000
S = 1_000_000_000

SCRIPT = """
base = "delay 100ms"

[[step]]
at_s = 10
set = { delay_ms = 500 }

[[step]]
at_s = 20
outage_s = 2

[[step]]
at_s = 5
ramp_s = 5
set = { delay_ms = 800 }
"""


def run(sched, seconds: float):
    """1 kHz lockstep: send then poll every ms; returns {packet index: (send_ns, release_ns)}."""
    n = int(seconds * 1000)
    sent = {}
    out = {}
    for i in range(n):
        t = i * MS
        sched.send(struct.pack("<Q", i), t)
        sent[i] = t
        for r, p in sched.poll_timed(t):
            j = struct.unpack("<Q", p)[0]
            out[j] = (sent[j], r)
    for r, p in sched.poll_timed(n * MS + 10 * S):
        j = struct.unpack("<Q", p)[0]
        out[j] = (sent[j], r)
    return out


@pytest.fixture(scope="module")
def scripted():
    tl = Timeline.from_dict(tomllib.loads(SCRIPT))
    sched = ScheduledEmulator(tl, seed=1)
    return tl, sched, run(sched, 25.0)


def test_values_in_force(scripted):
    tl, _, _ = scripted
    assert tl.impairment_at(0).delay_ms == 100.0
    assert tl.impairment_at(5 * S).delay_ms == 100.0
    assert tl.impairment_at(7 * S + S // 2).delay_ms == pytest.approx(450.0)
    assert tl.impairment_at(10 * S).delay_ms == 500.0
    assert tl.impairment_at(30 * S).delay_ms == 500.0
    assert tl.outage_windows_ns() == [(20 * S, 22 * S)]


def test_delay_step_at_10s(scripted):
    _, _, out = scripted
    after = [r - s for j, (s, r) in out.items() if 10 * S <= s < 19 * S]
    assert len(after) == 9000 and set(after) == {500 * MS}
    before = [r - s for j, (s, r) in out.items() if s < 5 * S]
    assert set(before) == {100 * MS}


def test_ramp_is_linear(scripted):
    _, _, out = scripted
    for j, (s, r) in out.items():
        if 5 * S <= s < 10 * S:
            expected = 100 * MS + (800 - 100) * MS * (s - 5 * S) / (5 * S)
            assert abs((r - s) - expected) <= 1, (s, r - s)


def test_outage_drops_everything_in_its_window(scripted):
    _, sched, out = scripted
    assert not [j for j, (s, r) in out.items() if 20 * S <= r < 22 * S]  # nothing delivered
    assert not [j for j, (s, r) in out.items() if 20 * S <= s < 22 * S]  # everything sent is lost
    # in flight when the link went down (due inside the window) is lost too
    assert not [j for j, (s, r) in out.items() if 19_500 * MS <= s < 20 * S]
    assert (19_499 in out) and (22_000 in out)  # delivery resumes
    st = sched.stats()
    assert st["dropped_outage"] == 2000 + 500
    assert st["sent"] == st["delivered"] + st["dropped_outage"] + st["in_flight"]


def test_ramp_resolution_staircase():
    tl = Timeline(Impairment(delay_ms=0.0), [Step(at_s=0, ramp_s=1, set={"delay_ms": 100})])
    sched = ScheduledEmulator(tl, seed=1, ramp_resolution_ns=10 * MS)
    delays = []
    for i in range(0, 1000, 1):
        t = i * MS
        sched.send(b"x", t)
        delays.append((t, sched.impairment.delay_ms))
    # re-evaluated every 10 ms: constant within each 10 ms, linear across
    for t, d in delays:
        assert d == pytest.approx(100 * ((t // (10 * MS)) * 10 * MS) / S)


def test_ramp_of_ints_rounds_and_non_numeric_switch_at_start():
    tl = Timeline(Impairment(limit_packets=100),
                  [Step(at_s=1, ramp_s=2, set={"limit_packets": 200, "distribution": "normal", "jitter_ms": 4})])
    mid = tl.impairment_at(2 * S)
    assert mid.limit_packets == 150 and mid.distribution == "normal" and mid.jitter_ms == 2.0
    assert tl.impairment_at(1 * S).distribution == "normal"
    assert tl.impairment_at(S - 1).distribution == "uniform"


def test_later_step_overrides_a_running_ramp():
    tl = Timeline(Impairment(delay_ms=0.0), [Step(at_s=0, ramp_s=10, set={"delay_ms": 1000}),
                                             Step(at_s=5, set={"delay_ms": 50})])
    assert tl.impairment_at(4 * S).delay_ms == pytest.approx(400)
    assert tl.impairment_at(6 * S).delay_ms == 50


def test_timeline_errors_name_the_step_and_field():
    with pytest.raises(ConfigError) as exc:
        Timeline.from_dict({"step": [{"at_s": 1, "set": {"delay_mss": 3}}]})
    assert "delay_mss" in exc.value.field
    with pytest.raises(ConfigError) as exc:
        Timeline.from_dict({"step": [{"at_s": 1, "set": {"loss_pct": 300}}]})
    assert exc.value.field == "step[0].set.loss_pct"
    with pytest.raises(ConfigError) as exc:
        Timeline.from_dict({"step": [{"at_s": -1, "outage_s": 1}]})
    assert "at_s" in exc.value.field
    with pytest.raises(ConfigError) as exc:
        Timeline.from_dict({"step": [{"at_s": 1, "ramp_s": 1}]})
    assert "ramp_s" in exc.value.field
    with pytest.raises(ConfigError):
        Timeline.from_dict({"base": "delay fast"})


def test_scheduled_emulator_is_deterministic():
    tl = Timeline(Impairment.from_netem("delay 50ms 10ms loss 5%"),
                  [Step(at_s=1, ramp_s=1, set={"jitter_ms": 30, "loss_pct": 20})])
    a = run(ScheduledEmulator(tl, seed=3), 3.0)
    b = run(ScheduledEmulator(tl, seed=3), 3.0)
    assert a == b and len(a) < 3000

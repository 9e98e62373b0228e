"""Integration: master, slave and netem as real processes on loopback (unique free ports).

Runs are short (8 s) and use SCHED_FIFO when permitted (root here), a 100 us loop spin and a
50 us relay spin: three 1 kHz Python processes share 2 cores, and without FIFO the measured
delay's p99 picks up multi-ms scheduling stalls (README: measured numbers)."""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from common.runtime.trace import combined_trace, load_side_trace
from common.runtime.transport import Keys, ZenohConfig, free_port_block, free_tcp_port, open_session
from common.scenario import load_scenario
from tests.proc_util import Procs, endpoints

pytestmark = pytest.mark.integration

DELAY_MS = 100.0
RUN_S = 8.0
RT = ["--realtime-priority", "--set", "realtime.spin_us=100"]


def _ports():
    return {n: free_tcp_port() for n in ("master", "slave", "netem")}


def _run_trio(out, stall: tuple[str, float, float] | None = None, run_s: float = RUN_S,
              telemetry_of: str | None = None):
    """Slave, relay and master for ``run_s`` at DELAY_MS; ``stall``: (process, at_s, for_ms)
    SIGSTOPs that process for ``for_ms`` at ``at_s`` after the master's first telemetry
    message (its loop running), as a host that does not schedule it would. Returns
    (scenario, side summaries, combined trace, relay summary, the stall's start on the
    trace's time axis or None); with ``telemetry_of`` (a side) also that side's telemetry
    messages and the stall's end (SIGCONT, monotonic ns)."""
    ports = _ports()
    stop_ns = cont_ns = None
    procs = Procs(out / "logs")
    common = ["--duration-s", str(run_s), "--out", str(out)]
    tel = None
    try:
        procs.start("slave", ["-m", "slave", *endpoints(ports, "slave"), *common, *RT])
        # the relay runs until both sides have stopped: with --duration-s it started its 8 s
        # before the sides had loaded their kernels and stopped up to 2 s before them, so
        # their last samples were held references and safe state (the end of the trace)
        procs.start("netem", ["-m", "netem", *endpoints(ports, "netem"), "--out", str(out), "--delay-ms",
                              str(DELAY_MS), "--spin-us", "50", "--realtime-priority"])
        procs.start("master", ["-m", "master", *endpoints(ports, "master"), *common, *RT])
        if telemetry_of is not None:
            tel = Telemetry(ports[telemetry_of], telemetry_of)
        if stall is not None:
            who, at_s, for_ms = stall
            # timed from the master's loop, not its process: under load its imports and kernel
            # loading took 3 s once (CI), and the stall landed before the window the test reads
            started = Telemetry(ports["master"], "master")
            try:
                assert started.wait_for(lambda m: True, 60.0) is not None, procs.log("master")
            finally:
                started.close()
            time.sleep(at_s)
            pid = procs.procs[who].pid
            stop_ns = time.monotonic_ns()  # the clock the sides stamp their samples with
            os.kill(pid, signal.SIGSTOP)
            time.sleep(for_ms / 1e3)
            os.kill(pid, signal.SIGCONT)
            cont_ns = time.monotonic_ns()
        for name in ("master", "slave"):
            assert procs.wait(name, run_s + 30) == 0, procs.log(name)
        # the relay's exit (summary, session close) took over 5 s once on a loaded CI host
        exit_s = procs.kill("netem", signal.SIGINT, timeout_s=30.0)
        assert procs.procs["netem"].returncode == 0, (exit_s, procs.log("netem"))
    finally:
        if tel is not None:
            tel.close()
        procs.stop_all()
    sc = load_scenario("paper", [f'network.m2s="delay {DELAY_MS}ms"', f'network.s2m="delay {DELAY_MS}ms"'])
    parts = {s: json.loads((out / f"{s}.json").read_text()) for s in ("master", "slave")}
    master = load_side_trace(out / "master.npz")
    trace = combined_trace(master, load_side_trace(out / "slave.npz"), sc.h_s)
    stall_t_s = None if stop_ns is None else (stop_ns - int(master["sample_ns"][0])) / 1e9
    out_ = (sc, parts, trace, json.loads((out / "netem.json").read_text()), stall_t_s)
    return out_ if tel is None else out_ + ([m for _, m in tel.msgs], cont_ns)


@pytest.fixture(scope="module")
def trio(tmp_path_factory):
    return _run_trio(tmp_path_factory.mktemp("trio"))[:4]


# A stall the processes measured excuses at most this much: here they measure 6-8 ms in
# every run (27 ms once at load average 9); a loop blocked for longer is a failure to see.
STALL_CAP_S = 0.020


def _stall_s(parts, netem) -> float:
    """The longest stall any of the three processes measured in its own loop (s), capped."""
    return min(STALL_CAP_S, max(netem["release_error_us"]["max"], parts["master"]["loop"]["period_error_max_us"],
                                parts["slave"]["loop"]["period_error_max_us"]) / 1e6)


def _relay_stall_s(netem) -> float:
    """The relay's longest release stall (s), capped: the only stall that delays packets
    (a side's own stall does not move its measured delay: Link.receiver_stalled)."""
    return min(STALL_CAP_S, netem["release_error_us"]["max"] / 1e6)


def _stall_allowance_m(tr, parts, netem) -> float:
    """How far a stall S can put the slave off the delayed master: the master moves up to
    v_max S meanwhile (the slave's own stall freezes it; a relay stall is network delay that
    playout D then covers, so the slave tracks S later until D comes down again). At most
    v_max STALL_CAP_S (3 mm at the master's 0.15 m/s)."""
    v_max = np.linalg.norm(tr["chi_dot_m"][:, :2], axis=1).max()
    return v_max * _stall_s(parts, netem)


def test_slave_follows_master_through_relay(trio):
    sc, parts, tr, netem = trio
    d = int(DELAY_MS / 1e3 / sc.h_s)
    pm, ps = tr["chi_m"][:, :2], tr["chi_s"][:, :2]
    moved = np.linalg.norm(pm - pm[0], axis=1).max()
    # without the last delay's worth: whichever side stops last has no peer for it
    lag_err = np.linalg.norm(ps[d:] - pm[:-d], axis=1)[:-d]
    assert moved > 0.1, "the operator script should move the master"
    # measured RMS 3.7-4.5 mm, max 7.3-9.3 mm (load average 7-9), and what a stall the
    # processes measured in this run explains (test_own_stall_does_not_raise_playout_delay)
    allow = _stall_allowance_m(tr, parts, netem)
    rms = np.sqrt(np.mean(lag_err ** 2))
    assert rms < 0.009 + allow and lag_err.max() < 0.020 + allow, (rms, lag_err.max(), allow)
    assert not tr["safe_m"][1000:].any() and not tr["safe_s"][1000:].any()
    # the relay released everything that came in but the last delay's worth, and the master
    # sent for most of its 8 s (it starts last, after importing and loading its kernels)
    m2s = netem["m2s"]
    assert m2s["delivered"] + m2s["in_flight"] == m2s["sent"] and m2s["in_flight"] <= DELAY_MS + 20, m2s
    assert m2s["sent"] > 0.8 * RUN_S * 1000 and netem["config_errors"] == 0, m2s


def test_receiver_measured_delay_matches_configured(trio):
    sc, parts, tr, netem = trio
    for side in ("master", "slave"):
        link = parts[side]["link"]
        assert abs(link["delay_p50_ms"] - DELAY_MS) < 2.0, link
        # The p99 (goal: within 2 ms) is a timing figure of the host as much as of the code:
        # `bilateral bench` reports it (received delay beyond configured; 1.5-3.9 ms in 60 s
        # runs here), and 8 s runs give 1.3-1.8 ms. Here it only has to catch gross errors (a
        # release a period late, a queue that grows): within 10 ms, or no more than the relay's
        # stall in the same run explains (capped). A relay stall of S ms delays the packets in
        # flight by up to S ms. (A side's own stall does not count: Link.receiver_stalled.)
        excess_ms = link["delay_p99_ms"] - DELAY_MS
        stall_ms = _relay_stall_s(netem) * 1e3
        assert excess_ms > -2.0 and (excess_ms < 10.0 or excess_ms < stall_ms + 2.0), (link, stall_ms)
        assert link["lost"] == 0 and not any(link["dropped"].values())


def test_lockstep_and_realtime_agree(trio):
    """Same scenario and seeds, constant delay. The real-time run differs by timing only:
    sample times jitter by the period error, a missed deadline is integrated with the torque
    held instead of controlled (the sim clock keeps wall time), and the slave starts a
    fraction of a second away from the master. At the master's ~0.1 m/s that is a few mm;
    we allow 1.5 cm (< 5 % of the 0.3 m the hand moves) and 45 % on the sync-error RMS, each
    plus what a stall measured in the run explains (``_stall_allowance_m``)."""
    sc, parts, tr, netem = trio
    from common.metrics import compute
    from common.tools.sim import simulate

    T = float(np.floor(tr["t_s"][-1]))
    ls = simulate(dataclasses.replace(sc, sim=dataclasses.replace(sc.sim, duration_s=T)))
    for k in ("chi_m", "chi_s"):
        rt = np.column_stack([np.interp(ls.trace["t_s"], tr["t_s"], tr[k][:, c]) for c in range(3)])
        err = np.linalg.norm(rt[:, :2] - ls.trace[k][:, :2], axis=1)
        assert err.max() < 0.015 + _stall_allowance_m(tr, parts, netem), (k, err.max())
    m_rt = compute(tr, sc.h_s, DELAY_MS / 1e3, sc.operator.release_s)
    assert m_rt["status"] == ls.metrics["status"] == "ok"
    # 300 ms stalls took it to 1.36x (slave), 1.65x (relay: D covers the stall) and 0.96x (master);
    # with no stall, 0.0114-0.0119 against the lockstep's 0.0087 (1.37x) in 5 of 12 runs on 12-20,
    # on the code before that day's changes too: the slave's start offset varies from run to run
    assert m_rt["sync_error_rms_m"] == pytest.approx(ls.metrics["sync_error_rms_m"], rel=0.45,
                                                     abs=_stall_allowance_m(tr, parts, netem))


STALL_AT_S, STALL_MS = 3.5, 300.0  # at_s: after the master's loop started


def test_own_stall_does_not_raise_playout_delay(tmp_path):
    """The slave's whole process stopped for 300 ms (SIGSTOP), as an unscheduled host does.
    Its backlog arrives stamped up to 400 ms after it was sent; that is the slave's stall, not
    the network's delay, so playout D stays at 100 ms + margin and the slave goes on tracking
    the master at the lag it had before. (Before the fix D rose to about 360 ms, and the slave
    followed 170 ms later for the rest of the run: 2 cm off at the master's speed.)"""
    sc, parts, tr, netem, stall_t_s = _run_trio(tmp_path, stall=("slave", STALL_AT_S, STALL_MS))
    link = parts["slave"]["link"]
    assert parts["slave"]["loop"]["missed_deadlines"] >= 0.9 * STALL_MS, parts["slave"]["loop"]
    assert link["delay_unmeasured"] >= 0.5 * STALL_MS, link
    # the relay must not have stalled much itself (that is network delay, and raises D rightly);
    # a 23 ms relay stall was seen once on a quiet 2-core host with three FIFO processes: it
    # delays some 20 of the window's 4,096 packets, below the p99 that D follows
    assert netem["release_error_us"]["max"] < 50_000, netem["release_error_us"]
    assert link["playout_delay_ms"] < DELAY_MS + 10.0 and link["delay_p99_ms"] < DELAY_MS + 10.0, link
    assert 1.5 < stall_t_s < RUN_S - 3.0, stall_t_s
    # a second after the stall the slave is back on the master delayed by 100 ms: here 2.2 mm
    # RMS, 5.3 mm max, as before the stall (3.8 / 6 mm); it was 9.5 / 20 mm with D at ~360 ms
    d = int(DELAY_MS / 1e3 / sc.h_s)
    lag_err = np.linalg.norm(tr["chi_s"][d:, :2] - tr["chi_m"][:-d, :2], axis=1)
    after = lag_err[tr["t_s"][d:] >= stall_t_s + 1.0]
    assert np.sqrt(np.mean(after ** 2)) < 0.006 and after.max() < 0.012, (np.sqrt(np.mean(after ** 2)), after.max())
    assert not link["lost"] and not any(link["dropped"].values())


LONG_STALL_AT_S, LONG_STALL_MS, LONG_RUN_S = 3.0, 3000.0, 12.0


def test_long_own_stall_does_not_raise_playout_delay(tmp_path):
    """A 3 s SIGSTOP of the slave (issue 20): its backlog is 3 s of the master's packets, the
    older ones too_old, the rest arriving with delays up to ~2 s while the slave's receiver
    drains them. Before the fix D jumped to ~1,960 ms and came down at the 20 ms/s slew (a
    minute and a half 2 s behind the master). Now a second after SIGCONT D is back within
    5 ms of the configured delay + margin."""
    sc, parts, tr, netem, stall_t_s, msgs, cont_ns = _run_trio(
        tmp_path, stall=("slave", LONG_STALL_AT_S, LONG_STALL_MS), run_s=LONG_RUN_S, telemetry_of="slave")
    want_ms = DELAY_MS + sc.link.playout_margin_ms
    assert parts["slave"]["loop"]["missed_deadlines"] >= 0.9 * LONG_STALL_MS, parts["slave"]["loop"]
    # the relay must not have stalled much itself (that is network delay, and raises D rightly);
    # a 23 ms relay stall was seen once on a quiet 2-core host with three FIFO processes: it
    # delays some 20 of the window's 4,096 packets, below the p99 that D follows
    assert netem["release_error_us"]["max"] < 50_000, netem["release_error_us"]
    d = [(m["sample_time_ns"], m["link"]["playout_delay_ms"]) for m in msgs]
    stop_ns = cont_ns - LONG_STALL_MS * 1e6
    before = [v for t, v in d if stop_ns - 1e9 <= t < stop_ns]  # D tracks the delay by then
    after = [v for t, v in d if t >= cont_ns + 1e9]
    assert len(before) > 20 and len(after) > 50, (len(before), len(after))
    # past the drive timeout the brakes held the slave: it resumes without diverging (3 s of
    # held torque diverged it, and its reset's fresh link took this host's hiccups into its
    # first second's p99: D 115.7 ms against 104.2 before, in CI)
    slave = parts["slave"]
    assert slave["divergences"] == 0 and slave["braked_steps"] > 0.9 * LONG_STALL_MS - 250, slave
    # D is p99 + margin: a scheduling hiccup of this loaded host before the stall may have
    # raised it already (112 ms in one run); the stall must not raise it further (the bug this
    # pins raised D to ~2,000 ms)
    high_ms = max(want_ms, before[-1]) + 8.0
    assert all(want_ms - 5.0 < v < high_ms for v in after), (before[-1], max(after), after[:20])
    assert want_ms - 5.0 < parts["slave"]["link"]["playout_delay_ms"] < high_ms, parts["slave"]["link"]


class Telemetry:
    """Subscribes to one side's telemetry from the test process."""

    def __init__(self, port: int, side: str):
        self.session = open_session(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)))
        self.msgs: list = []
        self.lock = threading.Lock()
        self.sub = self.session.declare_subscriber(getattr(Keys(), f"{side}_telemetry"), self._on)

    def _on(self, sample):
        msg = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.msgs.append((time.monotonic(), msg))

    def wait_for(self, pred, timeout_s: float):
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            with self.lock:
                for t, m in self.msgs:
                    if pred(m):
                        return t, m
                self.msgs.clear()
            time.sleep(0.01)
        return None

    def close(self):
        self.session.close()


def test_killing_slave_puts_master_in_safe_state_restart_resumes(tmp_path):
    ports = _ports()
    procs = Procs(tmp_path)
    delay = ["--set", 'network.m2s="delay 20ms"', "--set", 'network.s2m="delay 20ms"']
    slave_args = ["-m", "slave", *endpoints(ports, "slave"), "--duration-s", "25", *delay]
    tel = None
    try:
        procs.start("netem", ["-m", "netem", *endpoints(ports, "netem"), "--duration-s", "25", *delay])
        procs.start("master", ["-m", "master", *endpoints(ports, "master"), "--duration-s", "25", *delay])
        procs.start("slave", slave_args)
        tel = Telemetry(ports["master"], "master")
        assert tel.wait_for(lambda m: m["link"].get("accepted", 0) > 500 and not m["safe"], 15), procs.log("master")
        t_kill = time.monotonic()
        procs.kill("slave")
        hit = tel.wait_for(lambda m: m["safe"], 5)
        assert hit is not None, procs.log("master")
        # watchdog 500 ms + telemetry period 20 ms + transport/scheduling slack
        assert hit[0] - t_kill < 0.5 + 0.3, hit[0] - t_kill
        procs.start("slave", slave_args)
        back = tel.wait_for(lambda m: not m["safe"] and m["link"]["peer_restarts"] >= 1, 15)
        assert back is not None, procs.log("master")
        assert back[1]["link"]["safe_state_entries"] >= 1
    finally:
        if tel is not None:
            tel.close()
        procs.stop_all()


def test_wrong_password_client_fails_clearly(tmp_path):
    port = free_tcp_port()
    procs = Procs(tmp_path)
    try:
        procs.start("router", ["-m", "common.cli", "router", "--listen", f"tcp/127.0.0.1:{port}",
                               "--user", "arm", "--password", "right", "--duration-s", "20"])
        time.sleep(1.5)
        procs.start("master", ["-m", "master", "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}",
                               "--user", "arm", "--password", "wrong", "--duration-s", "5"])
        assert procs.wait("master", 20) == 2
        log = procs.log("master")
        assert "password" in log and "Traceback" not in log and "refused" in log
    finally:
        procs.stop_all()


def test_wrong_password_peer_exits_2_after_peer_timeout(tmp_path):
    ports = {"master": free_tcp_port(), "slave": free_tcp_port()}
    procs = Procs(tmp_path)
    to = ["--set", "realtime.peer_timeout_s=2", "--set", 'network.m2s="delay 50ms"',
          "--set", 'network.s2m="delay 50ms"', "--set", "realtime.use_netem=false"]
    try:
        procs.start("master", ["-m", "master", *endpoints(ports, "master"), "--user", "arm", "--password", "right",
                               "--duration-s", "15", *to])
        procs.start("slave", ["-m", "slave", *endpoints(ports, "slave"), "--user", "arm", "--password", "wrong",
                              "--duration-s", "15", *to])
        assert procs.wait("slave", 15) == 2
        log = procs.log("slave")
        assert "no master reachable" in log and "password" in log and "Traceback" not in log
    finally:
        procs.stop_all()


def test_master_without_peer_says_it_holds_the_start_pose(tmp_path):
    """No packet ever arrived: the master holds its start pose, which is not the safe state
    (its packets say not-safe, 0 safe-state entries), and its log says so in those words."""
    ports = {"master": free_tcp_port()}
    procs = Procs(tmp_path)
    try:
        procs.start("master", ["-m", "master", *endpoints(ports, "master"), "--duration-s", "3",
                               "--set", "realtime.peer_timeout_s=1", "--out", str(tmp_path)])
        assert procs.wait("master", 30) == 0, procs.log("master")
    finally:
        procs.stop_all()
    log = procs.log("master")
    assert "no slave reachable" in log and "; holding the start pose until it appears" in log, log
    assert "safe state" not in log, log
    s = json.loads((tmp_path / "master.json").read_text())
    assert s["link"]["safe_state_entries"] == 0 and s["link"]["received"] == 0 and not s["safe_at_exit"]


def test_sigusr1_prints_every_threads_stack_and_the_process_goes_on(tmp_path):
    """What a process that does not stop is waiting for: the tests send SIGUSR1 before they
    SIGKILL one (Procs.kill), so its log shows the stacks."""
    procs = Procs(tmp_path)
    try:
        # a session of its own: its default --connect endpoints are the demo's on loopback
        procs.start("netem", ["-m", "netem", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}",
                              "--session", f"usr1{os.getpid()}"])
        t_end = time.monotonic() + 30
        while "stats on" not in procs.log("netem") and time.monotonic() < t_end:
            time.sleep(0.1)
        os.kill(procs.procs["netem"].pid, signal.SIGUSR1)
        t_end = time.monotonic() + 10
        while "run_release" not in procs.log("netem") and time.monotonic() < t_end:
            time.sleep(0.1)
        assert procs.procs["netem"].poll() is None, procs.log("netem")
        assert procs.kill("netem", signal.SIGINT) < 5.0 and procs.procs["netem"].returncode == 0, procs.log("netem")
    finally:
        procs.stop_all()
    log = procs.log("netem")
    assert "Current thread" in log and "in run_release" in log and "stopped:" in log, log


def test_bad_cli_value_is_a_user_error(tmp_path):
    procs = Procs(tmp_path)
    try:
        procs.start("m", ["-m", "master", "--set", "link.watchdog_timeout_ms=-3", "--duration-s", "1"])
        assert procs.wait("m", 20) == 2
        log = procs.log("m")
        assert "watchdog_timeout_ms" in log and "Traceback" not in log
    finally:
        procs.stop_all()


def test_demo_writes_summary_and_recording(tmp_path):
    from mcap.reader import make_reader

    procs = Procs(tmp_path / "logs")
    out = tmp_path / "out"
    try:
        # 8 s: the sides' start-up (imports, kernels from the cache, zenoh) took 3.2 s of a 6 s
        # demo once in CI, leaving 2.8 s of steps
        procs.start("demo", ["-m", "common.cli", "demo", "--duration-s", "8", "--delay-ms", "50", "--no-dashboard",
                             "--base-port", str(free_port_block(4)),
                             "--out", str(out), "--record", str(tmp_path / "rec")])
        assert procs.wait("demo", 40) == 0, procs.log("demo")
    finally:
        procs.stop_all()
    s = json.loads((out / "summary.json").read_text())
    for side in ("master", "slave"):
        assert {"period_error_p50_us", "period_error_p99_us", "missed_deadlines", "steps"} <= set(s[side]["loop"])
        assert {"received", "lost", "reordered", "duplicates", "dropped", "safe_state_entries"} <= set(s[side]["link"])
    assert s["metrics"]["status"] == "ok" and s["metrics"]["sim_time_s"] > 3
    with open(tmp_path / "rec" / "master.mcap", "rb") as fh:
        topics = {ch.topic for _, ch, _ in make_reader(fh).iter_messages()}
    assert topics == {"bilateral/default/master/state", "bilateral/default/master/telemetry"}



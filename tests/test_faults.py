"""Faults: killed and restarted processes, recordings under SIGTERM/SIGKILL, network
outages, delay steps and loss bursts, and a soak.

Integration tests start real processes on loopback on free ports (``tests.proc_util``),
bounded in time and always cleaned up. The network faults are measured in lockstep
(``common.tools.sim`` with netem timelines): deterministic, and fast.
"""
from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.runtime.transport import Keys, ZenohConfig, free_port_block, free_tcp_port, open_session
from tests.proc_util import Procs, endpoints

WATCHDOG_S = 0.5
# watchdog + telemetry period (20 ms) + transport/scheduling slack on a loaded 2-core VM
SAFE_WITHIN_S = WATCHDOG_S + 0.4




class Watch:
    """Telemetry (both sides) and netem stats, as seen by a viewer process."""

    def __init__(self, zcfg: ZenohConfig, session: str = "default"):
        self.session = open_session(zcfg)
        keys = Keys(session)
        self.lock = threading.Lock()
        self.msgs: dict[str, list] = {"master": [], "slave": [], "netem": []}
        self.subs = [self.session.declare_subscriber(keys.master_telemetry, lambda s: self._on("master", s)),
                     self.session.declare_subscriber(keys.slave_telemetry, lambda s: self._on("slave", s)),
                     self.session.declare_subscriber(keys.netem_stats, lambda s: self._on("netem", s))]

    def _on(self, who: str, sample) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self.lock:
            self.msgs[who].append((time.monotonic(), msg))

    def since(self, who: str, t0: float) -> list:
        with self.lock:
            return [(t, m) for t, m in self.msgs[who] if t >= t0]

    def wait_for(self, who: str, pred, timeout_s: float, t0: float | None = None):
        """First (t, msg) from ``who`` received at or after t0 (default: now) with pred(msg)."""
        t0 = time.monotonic() if t0 is None else t0
        t_end = time.monotonic() + timeout_s
        seen = 0
        while time.monotonic() < t_end:
            with self.lock:
                lst = self.msgs[who]
                for t, m in lst[seen:]:
                    if t >= t0 and pred(m):
                        return t, m
                seen = len(lst)
                if len(lst) > 20000:  # keep memory bounded in long runs
                    del lst[:10000]
                    seen = len(lst)
            time.sleep(0.01)
        return None

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:
            pass


# ---------------------------------------------------------------------------- soak


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, ValueError, IndexError):
                pass
    return out


def _rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _cmd(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _trace_bytes(steps: int) -> int:
    """Bytes the side's TraceBuffer has allocated after ``steps`` steps (``--out`` keeps the
    whole run's per-step trace for the metrics, by design; bounded at 1 h), and the
    whole run's period errors (8 bytes a step, for the summary's percentiles)."""
    from common.runtime.trace import TRACE_FIELDS, TraceBuffer

    row = sum(TRACE_FIELDS.values()) * 8 + 1 + 8 + 8
    chunks = steps // TraceBuffer.CHUNK + 1
    return chunks * TraceBuffer.CHUNK * row + 8 * steps  # + SideLoop.period_errors_ns


SOAK_S = float(os.environ.get("BILATERAL_SOAK_S", "600"))


@pytest.mark.slow
@pytest.mark.integration
def test_soak_demo(tmp_path):
    """A long ``bilateral demo`` (10 min by default; BILATERAL_SOAK_S): memory flat, no growth
    of the loops' period error, counters consistent. Writes soak.json next to the run."""
    base = free_port_block(4)
    out = tmp_path / "out"
    procs = Procs(tmp_path / "logs")
    watch = None
    samples = []  # (t, {name: rss_kb}, {side: steps})
    try:
        procs.start("demo", ["-m", "common.cli", "demo", "--duration-s", str(SOAK_S), "--delay-ms", "50",
                             "--no-dashboard", "--base-port", str(base), "--out", str(out),
                             "--realtime-priority", "--set", "realtime.spin_us=100"])
        # the dashboard's endpoint is free with --no-dashboard: listen there, as the dashboard would
        watch = Watch(ZenohConfig(listen=(f"tcp/127.0.0.1:{base + 3}",)))
        demo = procs.procs["demo"]
        t_start = time.monotonic()
        names: dict[int, str] = {}
        while demo.poll() is None and time.monotonic() - t_start < SOAK_S + 60:
            for pid in _children(demo.pid):
                if pid not in names:
                    c = _cmd(pid)
                    names[pid] = next((n for n in ("master", "slave", "netem") if f"-m {n}" in c), c)
            rss = {names[p]: _rss_kb(p) for p in list(names)}
            steps = {}
            for side in ("master", "slave"):
                m = watch.since(side, time.monotonic() - 2.0)
                if m:
                    steps[side] = m[-1][1]["loop"].get("steps")
            samples.append((time.monotonic() - t_start, rss, steps))
            time.sleep(5.0)
        assert demo.wait(SOAK_S + 90) == 0, procs.log("demo")[-3000:]
        tel = {s: [(t - t_start, m) for t, m in watch.since(s, t_start)] for s in ("master", "slave")}
    finally:
        if watch is not None:
            watch.close()
        procs.stop_all()

    summary = json.loads((out / "summary.json").read_text())
    report: dict = {"duration_s": SOAK_S}
    # memory: RSS at 60 s (after warm-up) vs the last sample, net of the trace buffer (--out)
    # The late sample is the last one while the loops still ran: after SOAK_S the demo stops
    # its children, and each side then concatenates its whole trace for --out (briefly twice
    # the trace: 180 MB after 10 min), which is the write-out, not growth.
    early = next(s for s in samples if s[0] >= min(60.0, SOAK_S / 4))
    late = [s for s in samples if s[0] <= SOAK_S - 5 and all(v for v in s[1].values())][-1]
    report["rss_sample_s"] = {"early": round(early[0], 1), "late": round(late[0], 1)}
    report["rss_kb"] = {}
    for name in ("master", "slave", "netem"):
        r0, r1 = early[1].get(name), late[1].get(name)
        d_trace = 0
        if name in ("master", "slave") and early[2].get(name) and late[2].get(name):
            d_trace = (_trace_bytes(late[2][name]) - _trace_bytes(early[2][name])) // 1024
        report["rss_kb"][name] = {"start": r0, "end": r1, "trace_growth": d_trace,
                                  "end_net_of_trace": r1 - d_trace}
    # period error p99 over the loop's 2 s window: first vs last minute (after 30 s warm-up)
    report["period_error_p99_us"] = {}
    for side in ("master", "slave"):
        w = min(60.0, SOAK_S / 4)
        first = [m["loop"]["period_error_p99_us"] for t, m in tel[side] if 30.0 <= t < 30.0 + w]
        last = [m["loop"]["period_error_p99_us"] for t, m in tel[side] if SOAK_S - w - 5 <= t < SOAK_S - 5]
        missed = [(t, m["loop"]["missed_deadlines"]) for t, m in tel[side]]
        report["period_error_p99_us"][side] = {
            "first_median": float(np.median(first)), "last_median": float(np.median(last)),
            "whole_run": summary[side]["loop"]["period_error_p99_us"],
            "missed_deadlines": summary[side]["loop"]["missed_deadlines"], "steps": summary[side]["loop"]["steps"]}
        report["period_error_p99_us"][side]["missed_first_vs_last_window"] = _missed_rate(missed, SOAK_S)
    # counters: each direction, sender -> relay -> receiver
    report["counters"] = {}
    for d, src, dst in (("m2s", "master", "slave"), ("s2m", "slave", "master")):
        n = summary["netem"][d]
        sent = summary[src]["state_sent"]
        rl = summary[dst]["link"]
        relay_in = n["sent"]
        relay_out = n["delivered"]
        dropped = n["dropped_loss"] + n["dropped_limit"] + n["dropped_outage"] + n["dropped_corrupt"]
        report["counters"][d] = {"sent": sent, "relay_in": relay_in, "relay_delivered": relay_out,
                                 "relay_dropped": dropped, "relay_in_flight": n["in_flight"],
                                 "duplicated": n["duplicated"], "received": rl["received"], "lost": rl["lost"],
                                 "unaccounted": sent - rl["received"] - dropped - n["in_flight"]}
        # the relay's own identity is exact
        assert relay_in + n["duplicated"] == relay_out + dropped + n["in_flight"], n
        # sender -> relay and relay -> receiver: only the packets on the wire when the three
        # processes were stopped (all at once) may be missing: a few steps' worth
        assert 0 <= sent - relay_in <= 200, (d, sent, relay_in)
        assert 0 <= relay_out - rl["received"] <= 200, (d, relay_out, rl["received"])
        assert rl["lost"] <= sent - rl["received"], (d, rl)
        assert not any(summary[dst]["link"]["dropped"].values()), summary[dst]["link"]
    (tmp_path / "soak.json").write_text(json.dumps(report, indent=2))
    print("SOAK", json.dumps(report, indent=2))
    Path(os.environ.get("BILATERAL_SOAK_REPORT", "/tmp/bilateral_soak.json")).write_text(json.dumps(report, indent=2))
    for name, r in report["rss_kb"].items():
        assert r["end_net_of_trace"] <= 1.05 * r["start"], (name, r)
    for side, p in report["period_error_p99_us"].items():
        # no growth: the last minute's p99 within 2x (+100 us) of the first minute's
        assert p["last_median"] <= 2 * p["first_median"] + 100, (side, p)
    assert summary["metrics"]["status"] == "ok", summary["metrics"]


def _missed_rate(missed: list, total_s: float) -> dict:
    """Missed deadlines per minute in the first and the last minute."""
    def rate(a, b):
        pts = [(t, v) for t, v in missed if a <= t <= b]
        if len(pts) < 2:
            return None
        return (pts[-1][1] - pts[0][1]) / (pts[-1][0] - pts[0][0]) * 60
    w = min(60.0, total_s / 4)
    return {"first_per_min": rate(30.0, 30.0 + w), "last_per_min": rate(total_s - w - 5, total_s - 5)}


# ---------------------------------------------------------------------------- kill and restart

DELAY = ["--set", 'network.m2s="delay 20ms"', "--set", 'network.s2m="delay 20ms"']
RECOVERY: dict = {}  # measured numbers, printed by the tests (-s)


def _fresh(m):
    return not m["safe"] and m["link"].get("accepted", 0) > 0


@pytest.mark.integration
@pytest.mark.parametrize("victim", ["slave", "master", "netem"])
def test_kill_and_restart_peer_mode(tmp_path, victim):
    ports = {n: free_tcp_port() for n in ("master", "slave", "netem", "watch")}
    procs = Procs(tmp_path)
    args = {"slave": ["-m", "slave", *endpoints(ports, "slave"), "--duration-s", "40", *DELAY],
            "master": ["-m", "master", *endpoints(ports, "master"), "--duration-s", "40", *DELAY],
            "netem": ["-m", "netem", *endpoints(ports, "netem"), "--duration-s", "40", *DELAY]}
    survivors = [s for s in ("master", "slave") if s != victim]
    watch = None
    try:
        for name in ("netem", "slave", "master"):
            procs.start(name, args[name])
        watch = Watch(ZenohConfig(listen=(f"tcp/127.0.0.1:{ports['watch']}",),
                                  connect=tuple(f"tcp/127.0.0.1:{ports[n]}" for n in ("master", "slave", "netem"))))
        for s in ("master", "slave"):
            assert watch.wait_for(s, lambda m: _fresh(m) and m["link"]["accepted"] > 500, 25), procs.log(s)
        t_kill = time.monotonic()
        procs.kill(victim)  # SIGKILL
        safe_at = {}
        for s in survivors:
            hit = watch.wait_for(s, lambda m: m["safe"], 5, t0=t_kill)
            assert hit is not None, procs.log(s)
            safe_at[s] = hit[0] - t_kill
            assert safe_at[s] < SAFE_WITHIN_S, (s, safe_at[s])
        time.sleep(1.0)
        for s in survivors:  # still running, still in the safe state
            assert procs.procs[s].poll() is None
            assert watch.wait_for(s, lambda m: m["safe"], 2) is not None
        t_restart = time.monotonic()
        procs.start(victim, args[victim])
        back = {}
        for s in ("master", "slave"):
            hit = watch.wait_for(s, _fresh, 20, t0=t_restart)
            assert hit is not None, procs.log(s)
            back[s] = hit[0] - t_restart
        for s in survivors:
            m = watch.wait_for(s, lambda m: True, 2)[1]
            assert m["link"]["safe_state_entries"] >= 1
            if victim != "netem":
                assert m["link"]["peer_restarts"] >= 1
        RECOVERY[victim] = {"safe_after_kill_s": safe_at, "resumed_after_restart_s": back}
        print("RECOVERY", victim, json.dumps(RECOVERY[victim]))
    finally:
        if watch is not None:
            watch.close()
        procs.stop_all()


@pytest.mark.integration
def test_kill_and_restart_router_client_mode(tmp_path):
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    procs = Procs(tmp_path)
    router = ["-m", "common.cli", "router", "--listen", ep, "--duration-s", "60"]
    common = ["--duration-s", "40", "--mode", "client", "--connect", ep, "--set", "realtime.use_netem=false",
              "--set", "zenoh.connect_retry_max_ms=300"]
    watch = None
    try:
        procs.start("router", router)
        time.sleep(1.0)
        procs.start("slave", ["-m", "slave", *common])
        procs.start("master", ["-m", "master", *common])
        # the watcher listens too, and the sides cannot reach it without the router: use a
        # client of the router (it reconnects like the arms do)
        watch = Watch(ZenohConfig(mode="client", connect=(ep,), connect_retry_max_ms=300))
        for s in ("master", "slave"):
            assert watch.wait_for(s, lambda m: _fresh(m) and m["link"]["accepted"] > 500, 25), procs.log(s)
        procs.kill("router")
        t_kill = time.monotonic()
        # telemetry cannot reach us without the router: the sides' own view comes later
        time.sleep(2.0)
        for s in ("master", "slave"):
            assert procs.procs[s].poll() is None, procs.log(s)
        t_restart = time.monotonic()
        procs.start("router", router)
        back = {}
        for s in ("master", "slave"):
            hit = watch.wait_for(s, _fresh, 25, t0=t_restart)
            assert hit is not None, procs.log(s)
            back[s] = hit[0] - t_restart
            m = hit[1]
            assert m["link"]["safe_state_entries"] >= 1, m["link"]   # they did go safe meanwhile
        RECOVERY["router"] = {"outage_s": t_restart - t_kill, "resumed_after_restart_s": back}
        print("RECOVERY router", json.dumps(RECOVERY["router"]))
    finally:
        if watch is not None:
            watch.close()
        procs.stop_all()


# ---------------------------------------------------------------------------- recordings


def _read_mcap(path: Path) -> tuple[int, bool]:
    """(messages read, clean end) with mcap's reader; a torn file reads up to its last chunk."""
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as fh:
        try:
            n = sum(1 for _ in make_reader(fh).iter_messages())
            return n, True
        except Exception:
            pass
    from mcap.records import Message
    n = 0
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Message):
                    n += 1
        except Exception:
            pass
    return n, False


@pytest.mark.integration
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_recording_readable_after_sigterm_and_sigkill(tmp_path, sig):
    port = free_tcp_port()
    procs = Procs(tmp_path)
    rec = tmp_path / "master.mcap"
    procs.start("master", ["-m", "master", "--listen", f"tcp/127.0.0.1:{port}", "--connect",
                           f"tcp/127.0.0.1:{free_tcp_port()}", "--duration-s", "30", "--record", str(rec)])
    try:
        time.sleep(6.0)
        procs.kill("master", sig)
    finally:
        procs.stop_all()
    n, clean = _read_mcap(rec)
    if sig == signal.SIGTERM:
        assert clean and n > 2000, (n, clean, procs.log("master"))
    else:
        assert n > 500, (n, clean)  # everything up to the last complete chunk
    print("MCAP", sig.name, n, "messages", "clean" if clean else "torn")


# ---------------------------------------------------------------------------- network faults (lockstep)

FAULT_AT_S = 4.0
# name: (timeline of both directions, fault end (s), run length (s), measured sync error max
# (m), measured recovery (s)); bounds are about twice the measured values
NET_FAULTS = {
    # both directions out for 2 s
    "outage_2s": ("[[step]]\nat_s = 4.0\noutage_s = 2.0\n", 6.0, 12.0, 0.0342, 0.26),
    # delay step 50 -> 800 ms, and back 2 s later. Playout D rises to ~800 ms at once and, once
    # the 800 ms samples have left the delay window, slews back at 20 ms/s
    # (link.playout_slew_ms_per_s): 52 ms again at about 48.5 s, so this run is 50 s long
    "delay_50_800": ("[[step]]\nat_s = 4.0\nset = { delay_ms = 800 }\n[[step]]\nat_s = 6.0\nset = { delay_ms = 50 }\n",
                     6.0, 50.0, 0.0678, 12.7),
    # 30 % loss in bursts (Gilbert-Elliott: p = 10.7 %, r = 25 %, mean burst 4 packets) for
    # 2 s. (netem's correlated random loss, "loss 30% 75%", drops only about 4 %.)
    "loss_30pct_bursts": ('[[step]]\nat_s = 4.0\nset = { loss_model = "gemodel", loss_ge_p_pct = 10.7, '
                          'loss_ge_r_pct = 25 }\n[[step]]\nat_s = 6.0\nset = { loss_ge_p_pct = 0 }\n',
                          6.0, 12.0, 0.0121, 0.0),
}
NET_RESULTS: dict = {}


def _lockstep(timeline: str | None, duration_s: float = 12.0):
    from common.scenario import load_scenario
    from common.tools.sim import simulate

    over = [f"sim.duration_s={duration_s}", 'network.m2s="delay 50ms"', 'network.s2m="delay 50ms"']
    if timeline:
        over += [f"network.m2s_timeline={json.dumps(timeline)}", f"network.s2m_timeline={json.dumps(timeline)}"]
    return simulate(load_scenario("paper", over))


@pytest.fixture(scope="module")
def baselines():
    """The fault-free run of each length, computed once."""
    runs: dict = {}

    def get(duration_s: float):
        if duration_s not in runs:
            runs[duration_s] = _lockstep(None, duration_s)
        return runs[duration_s]
    return get


@pytest.mark.parametrize("fault", list(NET_FAULTS))
def test_network_fault_bounded_error_no_divergence(baselines, fault):
    timeline, end_s, duration_s, sync_max_m, recovery_s_measured = NET_FAULTS[fault]
    baseline = baselines(duration_s)
    r = _lockstep(timeline, duration_s)
    tr, b = r.trace, baseline.trace
    assert r.metrics["status"] == "ok", r.metrics
    sync = np.linalg.norm(tr["chi_m"][:, :2] - tr["chi_s"][:, :2], axis=1)
    sync_b = np.linalg.norm(b["chi_m"][:, :2] - b["chi_s"][:, :2], axis=1)
    # how far each arm is from where it is without the fault
    dev = np.maximum(np.linalg.norm(tr["chi_m"][:, :2] - b["chi_m"][:, :2], axis=1),
                     np.linalg.norm(tr["chi_s"][:, :2] - b["chi_s"][:, :2], axis=1))
    t = tr["t_s"]
    after = t >= end_s
    # recovered: the master-slave sync error back within the fault-free run's envelope + 2 mm
    # (the arms themselves need not return to the fault-free path: the master was held in its
    # safe state while the operator pushed, so it goes on from elsewhere)
    envelope = float(sync_b[after].max()) + 0.002
    over = np.nonzero(after & (sync > envelope))[0]
    recovery_s = float(t[over[-1]] - end_s) if len(over) else 0.0
    em, links = r.emulator_stats, r.link_stats
    res = {"sync_error_max_m": float(sync.max()), "baseline_sync_error_max_m": float(sync_b.max()),
           "deviation_from_baseline_max_m": float(dev.max()), "recovery_to_2mm_s": recovery_s,
           "deviation_at_end_m": float(dev[-1]), "peak_force_n": r.metrics["peak_force_n"],
           "baseline_peak_force_n": baseline.metrics["peak_force_n"],
           "safe_steps_m": int(tr["safe_m"].sum()), "safe_steps_s": int(tr["safe_s"].sum()),
           "dropped_loss": [em[d]["dropped_loss"] for d in ("m2s", "s2m")],
           "dropped_outage": [em[d]["dropped_outage"] for d in ("m2s", "s2m")],
           "lost": [links[s]["lost"] for s in ("slave", "master")],
           "playout_delay_ms_at_end": [links[s]["playout_delay_ms"] for s in ("master", "slave")]}
    NET_RESULTS[fault] = res
    print("NETFAULT", fault, json.dumps(res))
    assert np.isfinite(sync).all()
    assert sync.max() < 2 * sync_max_m, res                            # bounded
    assert recovery_s < max(0.6, 2 * recovery_s_measured), res          # synchronised again
    # measured 31.8-34.9 N, fault-free 34.9 N
    assert r.metrics["peak_force_n"] < 2 * baseline.metrics["peak_force_n"], res
    if fault == "outage_2s":
        assert res["safe_steps_m"] > 0 and res["safe_steps_s"] > 0   # the watchdog fired
        assert min(res["dropped_outage"]) > 1900 and res["lost"] == res["dropped_outage"], res
    if fault == "loss_30pct_bursts":
        # 30 % of the 2 s is 600 packets each way (measured 614 and 614), all seen as lost
        assert all(450 < n < 750 for n in res["dropped_loss"]) and res["lost"] == res["dropped_loss"], res
    if fault == "delay_50_800":
        assert res["playout_delay_ms_at_end"] == [52.0, 52.0], res   # D came back down

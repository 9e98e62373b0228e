"""`bilateral bench`: the quick run writes complete results (no timing asserts: the
machine is shared and noisy), and the statistics helpers are right."""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.tools.bench.realtime import _side_loop, bench_realtime_floor
from common.tools.bench.report import flat_results
from common.tools.bench.stats import (
    TARGETS,
    check_target,
    latency_stats,
    missed_fraction,
    quantile,
    ratio,
    step_stats,
)

ROOT = Path(__file__).resolve().parent.parent


def test_quantile_matches_numpy():
    rng = np.random.default_rng(0)
    v = rng.integers(0, 10**6, 1001).tolist()
    for q in (0.0, 0.01, 0.5, 0.99, 1.0):
        assert quantile(v, q) == pytest.approx(float(np.quantile(v, q)))
    assert quantile([5], 0.99) == 5
    assert math.isnan(quantile([], 0.5))
    with pytest.raises(ValueError):
        quantile([1, 2], 1.5)


def test_latency_stats_in_us_with_warmup_dropped():
    ns = [10_000_000] * 5 + [1000, 2000, 3000, 4000, 5000]  # warm-up outliers first
    s = latency_stats(ns, discard=5)
    assert s["n"] == 5
    assert s["p50_us"] == pytest.approx(3.0)
    assert s["max_us"] == pytest.approx(5.0)
    assert s["mean_us"] == pytest.approx(3.0)
    assert s["p99_us"] == pytest.approx(float(np.quantile([1, 2, 3, 4, 5], 0.99)))
    assert latency_stats([])["p50_us"] is None
    st = step_stats([1000, 3000, 2000])
    assert st == {"median_us": pytest.approx(2.0), "p99_us": pytest.approx(2.98), "n": 3}


def test_ratio_missed_fraction_and_targets():
    assert ratio(3.0, 2.0) == 1.5
    assert ratio(1.0, 0.0) is None
    assert ratio(None, 2.0) is None
    assert ratio(float("nan"), 2.0) is None
    assert missed_fraction(1, 999) == pytest.approx(0.001)
    assert missed_fraction(0, 0) == 0.0
    assert check_target(20.0, ">=", 20.0) is True
    assert check_target(7.0, "<=", 6.0) is False
    assert check_target(None, "<=", 6.0) is None


def _numbers(tree):
    if isinstance(tree, dict):
        for v in tree.values():
            yield from _numbers(v)
    elif isinstance(tree, list):
        for v in tree:
            yield from _numbers(v)
    elif isinstance(tree, (int, float)) and not isinstance(tree, bool):
        yield tree


@pytest.mark.integration
def test_quick_bench_writes_json_and_markdown(tmp_path):
    out = tmp_path / "bench"
    proc = subprocess.run([sys.executable, "-m", "common.cli", "bench", "--quick", "--skip-stress",
                           "--skip-realtime", "--steps", "500", "--lockstep-duration-s", "0.5",
                           "--fuzz-n", "2000", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    r = json.loads((out / "bench.json").read_text())
    for key in ("machine", "per_step_us", "lockstep", "packet_path", "results", "targets", "realtime", "stress"):
        assert key in r
    for key in ("cpu", "cores", "python", "numpy", "dartpy", "loadavg_start"):
        assert r["machine"][key] is not None
    for name in ("dart_step", "observer_step", "controller_step", "packet_encode", "packet_decode", "link",
                 "emulator", "side_step"):
        s = r["per_step_us"][name]
        assert s["median_us"] > 0 and s["p99_us"] >= s["median_us"] and s["n"] == 500
    flat = r["results"]
    for key in ("side_step_over_dart_step", "lockstep_realtime_factor", "lockstep_realtime_factor_pd",
                "packet_path_latency_over_bare_zenoh"):
        assert isinstance(flat[key], float) and math.isfinite(flat[key]) and flat[key] > 0, key
    assert r["realtime"] is None and r["stress"] is None
    assert flat["realtime_fifo_missed_deadlines"] is None
    prof = r["lockstep"]["profile"]
    assert sum(prof["share"].values()) == pytest.approx(1.0)
    share = {k.split(" (")[0]: v for k, v in prof["share"].items()}
    # every part's files are where the profile looks for them (a moved module would count as "other")
    assert share["DART calls"] > 0.02 and share["link"] > 0.02 and share["side step glue"] > 0.02
    assert share["lockstep loop, operator, environment"] > 0.005 and share["packets"] > 0.005
    assert any(k.startswith("compiled step kernels") and v > 0 for k, v in prof["share"].items())
    assert 50 < prof["calls_per_step"] < 1000
    pp = r["packet_path"]
    assert pp["packet_path"]["n"] > 1000 and pp["bare_zenoh_200B"]["n"] > 1000
    assert all(math.isfinite(x) for x in _numbers(r))
    assert {t["key"] for t in r["targets"]} == {t[0] for t in TARGETS}
    md = (out / "bench.md").read_text()
    assert "side step / DART step" in md and "| CPU |" in md and "target" in md
    assert "where a lockstep step goes" in md
    # the host's price of a wake-up, and the zenoh threads the children ran with
    wc = r["machine"]["wake_cost"]
    assert 0 < wc["timed_sleep_us"] < 1000 and 0 < wc["pipe_wakeup_us"] < 1000
    assert "CPU per wake-up" in md and r["machine"]["zenoh_runtime"] in md
    assert "lockstep_realtime_factor" in proc.stdout  # the one-screen summary


def test_wake_cost_counts_the_cpu_of_a_sleep_not_the_time_slept():
    """A thread that sleeps 1 ms between wake-ups uses a small part of each period; one that
    spun through it would show the whole millisecond."""
    from common.tools.bench.wake_cost import bench_wake_cost

    wc = bench_wake_cost(n=200)
    assert 0 < wc["timed_sleep_us"] < 500 and 0 < wc["pipe_wakeup_us"] < 500, wc


def test_realtime_floor_runs_bare_loops_in_child_processes():
    res = bench_realtime_floor(0.3, fifo=False, n_loops=2)
    assert len(res["loops"]) == 2
    for x in res["loops"]:
        # every deadline of 0.3 s of wall time at 1 kHz (the last wait may skip some past the end)
        assert 300 <= x["steps"] + x["missed_deadlines"] <= 302 + x["missed_deadlines"]
        assert x["period_us"] == 1000.0 and x["realtime"] is False
    assert res["missed_deadlines"] == sum(x["missed_deadlines"] for x in res["loops"])
    assert res["period_error_p99_us"] == max(x["period_error_p99_us"] for x in res["loops"])
    flat = flat_results({"realtime": {"floor_normal": res}})
    assert flat["realtime_floor_normal_missed_deadlines"] == res["missed_deadlines"]
    assert flat["realtime_floor_fifo_missed_deadlines"] is None


def test_receiver_delay_beyond_configured_per_side():
    summary = {"m2s": "delay 300ms 5ms", "s2m": "delay 120ms",
               "master": {"loop": {"steps": 10, "missed_deadlines": 0}, "link": {"delay_p50_ms": 120.5,
                                                                                "delay_p99_ms": 122.0}},
               "slave": {"loop": {"steps": 10, "missed_deadlines": 1}, "link": {"delay_p50_ms": 300.25,
                                                                               "delay_p99_ms": None}}}
    m, s = _side_loop(summary, "master"), _side_loop(summary, "slave")
    assert m["receiver_delay_excess_p50_ms"] == pytest.approx(0.5)     # the master receives s2m
    assert m["receiver_delay_excess_p99_ms"] == pytest.approx(2.0)
    assert s["receiver_delay_excess_p50_ms"] == pytest.approx(0.25)    # the slave receives m2s
    assert s["receiver_delay_excess_p99_ms"] is None and s["missed_fraction"] == pytest.approx(1 / 11)


def test_packet_path_children_report_cpu_per_message():
    from common.tools.bench.packet_path import _cpu_line

    assert _cpu_line("ready\ncpu_s 0.25 2000\n") == (0.25, 2000)
    assert _cpu_line("accepted 4000 of 4000\n") is None and _cpu_line(None) is None


def test_traffic_floor_carries_the_demos_messages_and_compares_its_cpu():
    """Three bare processes as the demo is wired: each side receives the other's 1 kHz
    stream through the relay (every message of its window but the delay's worth still in
    flight), and the bench reports the demo's three processes over their total."""
    from common.tools.bench.traffic_floor import bench_traffic_floor

    res = bench_traffic_floor(1.0, fifo=True, delay_ms=20.0, warmup_s=1.0)
    assert set(res["cpu_cores"]) == {"relay", "master", "slave"}
    # at most 1,000 per side per second. How many of them a loaded host lets three 1 kHz
    # processes send is its business (52-97 % here and in CI); the relay releases what both
    # sides receive (within 5-14 % over windows a start-up apart)
    m = res["messages"]
    assert 300 <= m["master"] <= 1100 and 300 <= m["slave"] <= 1100, m
    assert abs(m["relay"] - m["master"] - m["slave"]) <= 0.25 * (m["master"] + m["slave"]), m
    assert all(0 < c < 2.0 for c in res["cpu_cores"].values()), res["cpu_cores"]
    assert res["cpu_total_cores"] == pytest.approx(sum(res["cpu_cores"].values()))
    fifo = {"cpu_cores": {"slave": 0.4, "netem": 0.5, "master": 0.3, "dashboard": 0.1}}
    flat = flat_results({"realtime": {"fifo": fifo, "traffic_floor_fifo": {"cpu_total_cores": 0.8}}})
    assert flat["realtime_fifo_cpu_over_traffic_floor"] == pytest.approx(1.2 / 0.8)   # the dashboard left out
    assert flat["traffic_floor_fifo_cpu_total_cores"] == 0.8
    assert flat_results({"realtime": {"fifo": fifo}})["realtime_fifo_cpu_over_traffic_floor"] is None

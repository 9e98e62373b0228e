"""The bench's CPU budget: each demo process's CPU share from /proc/PID/stat, and the
report's targets for issue 14 (missed deadlines over the floor, simulated / wall time, cores)."""
from __future__ import annotations

import os
import time

import pytest

from common.tools.bench.report import flat_results, render_markdown, targets_table
from common.tools.demo import CpuShare, cpu_seconds


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="needs /proc")
def test_cpu_seconds_counts_this_process_working_not_sleeping():
    a = cpu_seconds(os.getpid())
    t_end = time.process_time() + 0.3
    while time.process_time() < t_end:
        pass
    b = cpu_seconds(os.getpid())
    time.sleep(0.3)
    c = cpu_seconds(os.getpid())
    assert 0.2 <= b - a <= 0.6 and c - b < 0.1
    assert cpu_seconds(2 ** 22 + 12345) is None   # no such process


@pytest.mark.skipif(not os.path.exists("/proc/self/stat"), reason="needs /proc")
def test_cpu_share_over_the_window_after_warmup():
    share = CpuShare({"me": os.getpid()}, warmup_s=0.0)
    assert share.result() is None
    share.sample()
    t0, c0 = time.monotonic(), time.process_time()
    while time.monotonic() < t0 + 0.6:   # busy (on a loaded host, less than a core)
        pass
    share.sample()
    used = (time.process_time() - c0) / (time.monotonic() - t0)   # Python's own count of the same
    r = share.result()
    assert r["window_s"] >= 0.6 and r["total"] == r["processes"]["me"]
    assert r["processes"]["me"] == pytest.approx(used, abs=0.06) and used > 0.05


def _run(missed, floor_missed, cpu, sim_over_wall):
    side = {"period_error_p50_us": 0.0, "period_error_p99_us": 20.0, "period_error_max_us": 900.0,
            "missed_deadlines": missed // 2, "steps": 60000, "sim_over_wall": sim_over_wall}
    return {"fifo": {"duration_s": 60.0, "missed_deadlines": missed, "master": side, "slave": side,
                     "sim_over_wall_min": sim_over_wall, "cpu_total_cores": sum(cpu.values()), "cpu_cores": cpu,
                     "cpu_window_s": 55.0, "relay_release_error_p50_us": 10.0, "relay_release_error_p99_us": 140.0},
            "floor_fifo": {"duration_s": 60.0, "missed_deadlines": floor_missed, "loops": []}}


def test_targets_of_the_real_time_run():
    cpu = {"master": 0.3, "slave": 0.3, "netem": 0.35, "dashboard": 0.1}
    r = {"realtime": _run(30, 20, cpu, 0.99999), "machine": {"cores": 2}}
    flat = flat_results(r)
    assert flat["realtime_fifo_missed_over_floor"] == pytest.approx(1.5)
    assert flat["realtime_fifo_cpu_total_cores"] == pytest.approx(1.05)
    met = {t["key"]: t["met"] for t in targets_table(flat)}
    assert met["realtime_fifo_missed_over_floor"] and met["realtime_fifo_sim_over_wall_min"]
    assert met["realtime_fifo_cpu_total_cores"]
    bad = flat_results({"realtime": _run(50, 0, dict(cpu, netem=0.6), 0.98)})
    assert bad["realtime_fifo_missed_over_floor"] == 50   # a floor of 0 counts as 1
    met = {t["key"]: t["met"] for t in targets_table(bad)}
    assert met["realtime_fifo_missed_over_floor"] is False and met["realtime_fifo_sim_over_wall_min"] is False
    assert met["realtime_fifo_cpu_total_cores"] is False


def test_report_has_the_cpu_table():
    cpu = {"master": 0.3, "slave": 0.31, "netem": 0.35, "dashboard": 0.1}
    r = {"realtime": _run(30, 20, cpu, 0.99999), "mode": "full", "started": "now", "skipped": [],
         "machine": {"cpu": "x", "cores": 2, "python": "3.11", "numpy": "2", "dartpy": "6", "zenoh": "1",
                     "loadavg_start": [1.0, 1.0, 1.0]}}
    r["results"] = flat_results(r)
    r["targets"] = targets_table(r["results"])
    md = render_markdown(r)
    assert "| master | slave | netem | dashboard | total |" in md and "| 0.30 | 0.31 | 0.35 | 0.10 | 1.06 |" in md

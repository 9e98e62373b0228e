"""The dashboard's pure parts (kinematics, ring buffers, derived errors, messages) and the
dashboard against fake telemetry publishers on loopback Zenoh peers."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from common.dashboard import model as dm
from common.runtime import telemetry
from tests.proc_util import wait_until

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------- kinematics


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0), (0.3, -0.7, 1.1), (math.pi / 2, math.pi / 2, -math.pi), (-2.0, 0.4, 0.25)])
def test_forward_kinematics_matches_closed_form(q):
    l1, l2, l3 = 2.05, 2.05, 0.5
    q1, q2, q3 = q
    pts = dm.joint_positions(q, (l1, l2, l3))
    expect = np.array([
        [0.0, 0.0],
        [l1 * math.cos(q1), l1 * math.sin(q1)],
        [l1 * math.cos(q1) + l2 * math.cos(q1 + q2), l1 * math.sin(q1) + l2 * math.sin(q1 + q2)],
        [l1 * math.cos(q1) + l2 * math.cos(q1 + q2) + l3 * math.cos(q1 + q2 + q3),
         l1 * math.sin(q1) + l2 * math.sin(q1 + q2) + l3 * math.sin(q1 + q2 + q3)],
    ])
    np.testing.assert_allclose(pts, expect, atol=1e-12)
    np.testing.assert_allclose(dm.end_effector_pose(q, (l1, l2, l3)), [*expect[-1], q1 + q2 + q3], atol=1e-12)


def test_forward_kinematics_zero_pose_is_stretched_along_x_and_rejects_bad_shapes():
    np.testing.assert_allclose(dm.end_effector_pose((0, 0, 0)), [4.6, 0.0, 0.0])
    with pytest.raises(ValueError):
        dm.joint_positions((0.0, 0.0), (1.0, 1.0, 1.0))


def test_fake_inverse_kinematics_round_trips_through_forward_kinematics():
    from common.dashboard.fake import inverse_kinematics

    for chi in ((2.5, -1.5, -0.6), (1.0, 2.0, 0.3), (-3.0, -1.0, 2.0)):
        np.testing.assert_allclose(dm.end_effector_pose(inverse_kinematics(chi)), chi, atol=1e-9)


def test_yaw_quaternion_round_trip_and_gizmo_target_in_master_frame():
    for phi in (-3.0, -0.5, 0.0, 1.2, 3.1):
        assert dm.yaw_of_quaternion(dm.yaw_quaternion(phi)) == pytest.approx(phi)
    off = (-3.5, 0.0, 0.0)
    pos, wxyz = dm.gizmo_from_target([1.0, -2.0, 0.4], off)
    np.testing.assert_allclose(pos, [-2.5, -2.0, 0.0])
    assert dm.target_from_gizmo(pos, wxyz, off) == pytest.approx([1.0, -2.0, 0.4])


# ---------------------------------------------------------------------------- ring buffers


def test_time_ring_keeps_order_across_wraparound_and_windows_by_time():
    r = dm.TimeRing(5, 2)
    assert len(r) == 0 and r.value_at(1.0) is None
    for i in range(8):
        r.append(float(i), [i, 10 * i])
    t, v = r.arrays()
    np.testing.assert_array_equal(t, [3, 4, 5, 6, 7])          # oldest overwritten
    np.testing.assert_array_equal(v[:, 1], [30, 40, 50, 60, 70])
    t, v = r.window(2.0)                                         # newest 2 s: 5, 6, 7
    np.testing.assert_array_equal(t, [5, 6, 7])
    t, _ = r.window(1.5, t_now=6.0)                              # up to t_now only
    np.testing.assert_array_equal(t, [5, 6])
    np.testing.assert_allclose(r.value_at(4.5), [4.5, 45.0])     # linear interpolation
    np.testing.assert_allclose(r.value_at(100.0), [7, 70])       # held at the ends
    assert r.last_time() == 7.0
    r.clear()
    assert len(r) == 0 and r.window(10.0)[0].size == 0


def test_time_ring_before_full_and_arrays_are_copies():
    r = dm.TimeRing(4, 1)
    r.append(0.0, [1.0])
    r.append(1.0, [2.0])
    t, v = r.arrays()
    v[:] = 99
    np.testing.assert_array_equal(r.arrays()[1][:, 0], [1.0, 2.0])
    with pytest.raises(ValueError):
        dm.TimeRing(0, 1)


def test_inbox_is_bounded_and_thread_safe():
    box = dm.Inbox(maxlen=100)

    def put(n):
        for i in range(n):
            box.put("master", b"x", float(i))

    threads = [threading.Thread(target=put, args=(500,)) for _ in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    items = box.drain()
    assert len(items) == 100 and box.overflowed == 1900
    assert box.drain() == []


# ---------------------------------------------------------------------------- derived series


def _tel(side: str, chi, chi_hat=None, x_d=None, link=None, safe=False, **extra) -> dict:
    msg = {"v": 1, "side": side, "j": 1, "t_s": 0.001, "wall_ns": 0, "q": [0.1, 0.2, 0.3],
           "link_lengths_m": [2.05, 2.05, 0.5], "chi": list(chi), "chi_dot": [0, 0, 0],
           "chi_hat": list(chi_hat if chi_hat is not None else chi), "chi_dot_hat": [0, 0, 0],
           "x_d": list(x_d if x_d is not None else [*chi, 0, 0, 0]), "theta_hat": [0.1, 0.2, 0.3],
           "theta_true": [0.1, 0.25, 0.3], "s": [0.01, -0.02, 0.0], "band": [0.05, 0.05, 0.02],
           "u": [1.0, 2.0, 3.0], "tau": [0, 0, 0], "force_ext": [0, 0, 0], "safe": safe,
           "controller": "dsmc", "observer": "aeso", "link": link or {}, "loop": {}}
    msg.update(extra)
    return msg


def test_derive_row_sync_tracking_and_estimation_errors():
    m = _tel("master", [1.0, 2.0, 0.1], chi_hat=[1.003, 2.004, 0.1])
    s = _tel("slave", [1.3, 2.4, 0.0], safe=True)
    row = dm.derive_row(m, s, chi_m_delayed=np.array([1.3, 2.0, 0.0]), delay_s=0.1)
    assert row[dm.COL["sync_err"]] == pytest.approx(0.5)              # |(0.3, 0.4)|
    assert row[dm.COL["track_err"]] == pytest.approx(0.4)             # |chi_s - chi_m(t - T)|
    assert row[dm.COL["pos_est_err_m"]] == pytest.approx(0.005)       # |(0.003, 0.004)|
    assert row[dm.COL["pos_est_err_s"]] == pytest.approx(0.0)
    assert row[dm.COL["safe_s"]] == 1.0 and row[dm.COL["safe_m"]] == 0.0
    assert row[dm.COL["chi_s_y"]] == 2.4 and row[dm.COL["band_m_phi"]] == 0.02
    assert row[dm.COL["track_delay_s"]] == 0.1


def test_derive_row_missing_side_and_nulls_give_nan():
    m = _tel("master", [1.0, 2.0, 0.1])
    m["theta_true"] = [None, 1.0, None]                                # non-finite -> null in JSON
    row = dm.derive_row(m, None, None, 0.0)
    assert math.isnan(row[dm.COL["sync_err"]]) and math.isnan(row[dm.COL["track_err"]])
    assert math.isnan(row[dm.COL["chi_s_x"]]) and math.isnan(row[dm.COL["theta_true_m_x"]])
    assert row[dm.COL["theta_true_m_y"]] == 1.0


def test_tracking_delay_is_the_slaves_reference_delay_then_the_relay():
    netem = {"m2s": {"impairment": {"delay_ms": 120.0}}}
    slave = _tel("slave", [0, 0, 0], link={"delay_p50_ms": 101.5})
    assert dm.tracking_delay_s(slave, netem) == pytest.approx(0.1015)
    assert dm.tracking_delay_s(_tel("slave", [0, 0, 0], link={"delay_p50_ms": None}), netem) == pytest.approx(0.12)
    assert dm.tracking_delay_s(None, None) == 0.0
    # playout mode: the reference is D old, not p50 (jitter: D covers the p99)
    playout = _tel("slave", [0, 0, 0], link={"delay_p50_ms": 101.5, "playout_delay_ms": 142.0})
    assert dm.tracking_delay_s(playout, netem) == pytest.approx(0.142)
    latest = _tel("slave", [0, 0, 0], link={"delay_p50_ms": 101.5, "playout_delay_ms": None})
    assert dm.tracking_delay_s(latest, netem) == pytest.approx(0.1015)


def test_model_delayed_tracking_error_uses_master_history():
    """The master moves at 1 m/s along x; the slave equals the master of 0.2 s ago:
    the sync error is 0.2 m, the delayed tracking error (T_m = 0.2 s) is ~0."""
    mdl = dm.DashboardModel(window_s=10.0, sample_hz=50.0)
    delay = 0.2
    for k in range(200):
        t = k * 0.02
        mdl.ingest("master", telemetry.encode(_tel("master", [t, 0.0, 0.0])), t)
        slave = _tel("slave", [max(0.0, t - delay), 0.0, 0.0], link={"delay_p50_ms": delay * 1e3})
        mdl.ingest("slave", telemetry.encode(slave), t)
        mdl.sample(t)
    _, rows = mdl.history.window(1.0)
    assert rows[-1, dm.COL["sync_err"]] == pytest.approx(0.2)
    assert rows[-1, dm.COL["track_err"]] == pytest.approx(0.0, abs=1e-9)


def test_model_counts_and_ignores_garbage():
    mdl = dm.DashboardModel()
    assert mdl.sample(0.0) is None                                     # nothing yet
    assert not mdl.ingest("master", b"\x00\xffnot json", 0.0)
    assert not mdl.ingest("master", telemetry.encode(_tel("slave", [0, 0, 0])), 0.0)  # wrong key
    assert not mdl.ingest("netem", b"[1, 2]", 0.0)
    assert not mdl.ingest("slave", json.dumps({"v": 99, "side": "slave"}).encode(), 0.0)
    assert mdl.garbage == {"master": 2, "slave": 1, "netem": 1}
    assert mdl.received == {"master": 0, "slave": 0, "netem": 0}
    assert mdl.ingest("master", telemetry.encode(_tel("master", [1, 2, 0])), 0.5)
    assert mdl.ingest("netem", json.dumps({"m2s": {"impairment": {"delay_ms": 5}}}).encode(), 0.5)
    assert mdl.received == {"master": 1, "slave": 0, "netem": 1}
    assert mdl.sample(0.6) is not None and len(mdl.history) == 1
    with pytest.raises(ValueError):
        mdl.ingest("bogus", b"", 0.0)


def test_model_arm_trail_and_clear():
    mdl = dm.DashboardModel(trail_s=1.0)
    for k in range(100):
        mdl.ingest("slave", telemetry.encode(_tel("slave", [k * 0.01, 0, 0])), k * 0.02)
    pts, pose, x_d = mdl.arm("slave")
    np.testing.assert_allclose(pts[-1], dm.joint_positions([0.1, 0.2, 0.3])[-1])
    assert pose[2] == pytest.approx(0.6) and x_d is not None
    trail = mdl.trail("slave", 1.98)
    assert len(trail) == 51 and trail[-1][0] == pytest.approx(0.99)  # the last 1 s at 50 Hz
    assert mdl.arm("master") is None
    mdl.clear()
    assert len(mdl.trail("slave", 1.98)) == 0


def test_fill_gaps_and_plot_data():
    np.testing.assert_array_equal(dm._fill_gaps(np.array([np.nan, 1.0, np.nan, 3.0, np.nan])), [1, 1, 1, 3, 3])
    np.testing.assert_array_equal(dm._fill_gaps(np.array([np.nan, np.nan])), [0, 0])
    spec = next(p for p in dm.PLOTS if p.name == "sliding")
    t = np.array([1.0, 2.0, 3.0])
    rows = np.zeros((3, len(dm.COLUMNS)))
    rows[:, dm.COL["s_m_y"]] = [1, 2, 3]
    rows[:, dm.COL["band_m_y"]] = 0.5
    data = dm.plot_data(spec, t, rows, t_now=3.0, axis="y")
    assert len(data) == len(spec.series) + 1
    np.testing.assert_array_equal(data[0], [-2.0, -1.0, 0.0])         # seconds before now
    np.testing.assert_array_equal(data[1], [1, 2, 3])                  # s_m (y)
    np.testing.assert_array_equal(data[3], [0.5] * 3)                  # +band_m
    np.testing.assert_array_equal(data[4], [-0.5] * 3)                 # -band_m
    with pytest.raises(ValueError):
        dm.plot_data(spec, t, rows, 3.0, axis="z")
    for p in dm.PLOTS:                                                 # every column exists
        for s in p.series:
            for a in dm.AXES:
                assert s.column.format(a=a) in dm.COL


def test_link_health_and_status_text():
    mdl = dm.DashboardModel()
    link = {"delay_p50_ms": 100.25, "delay_p99_ms": 130.0, "lost": 7, "reordered": 2, "duplicates": 3,
            "dropped": {"bad_crc": 4, "stale": 0}, "safe_state_entries": 1, "playout_delay_ms": 132.0,
            "delay_unmeasured": 310, "received": 1000, "delay_samples": 4096}
    loop = {"period_error_p50_us": -0.04, "period_error_p99_us": 55.5, "missed_deadlines": 9}
    mdl.ingest("slave", telemetry.encode(_tel("slave", [0, 0, 0], link=link, safe=True, loop=loop, sim_time_s=12.345,
                                              wall_time_s=12.3456, late_steps=31, max_late_ms=3000.25,
                                              braked_steps=2750)), 1.0)
    # the other direction with another sample count (the rows are the same: a bug once)
    mdl.ingest("master", telemetry.encode(_tel("master", [0, 0, 0], link={"delay_samples": 30})), 1.0)
    net = {"m2s": {"netem": "delay 100ms", "sent": 1000, "dropped_loss": 12, "loss_rate": 0.012},
           "s2m": {}, "release_error_us": {"p50": 1, "p99": 2, "max": 3},
           "config_errors": 1, "last_config_error": "bad field"}
    mdl.ingest("netem", json.dumps(net).encode(), 1.0)
    text = dm.link_health_markdown(mdl, 1.0)
    for piece in ("`delay 100ms`", "100.2 / 130.0 ms (4096 packets)", "(30 packets)", "bad_crc 4", "**SAFE STATE**", "55.5 us",
                  "| missed deadlines | – | 9 |", "last: bad field", "| period error p50 | – | 0.0 us |",
                  "| playout delay D (the delay its controller sees) | 132.0 ms | – |",
                  "310 (arrived late because the receiver itself had stalled)",
                  "| simulated / wall time | – | 12.345 / 12.346 s |", "| 31 (max 3000.2 ms) |",
                  "| braked by the drives' watchdog | – | **2750 periods** (the loop stalled past the drive timeout) |"):
        assert piece in text, piece
    assert "stale 0" not in text and "-0.0" not in text                # zero counts are not listed
    assert "own stalls" not in text and "(relay " not in text          # issue 20: no jargon
    # a change of the loss: the recent window shows it, not the average since the start
    # (0.99 % was shown after setting 5 %)
    mdl.ingest("slave", telemetry.encode(_tel("slave", [0, 0, 0], link={**link, "lost": 57, "received": 1950})), 7.0)
    net["m2s"].update(sent=2000, dropped_loss=112, loss_rate=0.056)
    mdl.ingest("netem", json.dumps(net).encode(), 7.0)
    text = dm.link_health_markdown(mdl, 7.0)
    assert "| dropped by the relay, last 5 s | 10.0 % (100 of 1000): loss 100 |" in text, text
    assert "| since start: dropped by the relay | loss 112 |" in text, text
    assert "| lost at the receiver, last 5 s | 5.0 % (50 of 1000) |" in text, text
    status = dm.status_markdown(mdl, 1.5, tick_ms=2.5)
    assert "**slave** 2 msgs" in status and "**master** 1 msgs" in status and "tick 2.50 ms" in status
    assert "stale 2.0 s" in dm.status_markdown(mdl, 9.0)


def test_condition_stale_safe_and_shaded_rows():
    """A side whose telemetry stopped is stale, one that reports its safe state is safe; the
    plot rows shade those intervals (the errors plot, and per direction the delay timeline)."""
    mdl = dm.DashboardModel()
    assert mdl.condition("master", 0.0) == "waiting"
    mdl.ingest("master", telemetry.encode(_tel("master", [0, 0, 0])), 1.0)
    mdl.ingest("slave", telemetry.encode(_tel("slave", [0, 0, 0], safe=True)), 1.0)
    assert mdl.condition("master", 1.2) == "ok" and mdl.condition("slave", 1.2) == "safe"
    row = mdl.sample(1.2)
    assert row[dm.COL["shade"]] == 1.0
    assert row[dm.COL["shade_m2s"]] == 1.0 and row[dm.COL["shade_s2m"]] == 0.0  # the slave receives m2s
    mdl.ingest("slave", telemetry.encode(_tel("slave", [0, 0, 0])), 1.3)
    row = mdl.sample(1.4)
    assert row[dm.COL["shade"]] == 0.0 and row[dm.COL["shade_m2s"]] == 0.0
    assert mdl.condition("master", 1.0 + dm.STALE_AFTER_S + 0.1) == "stale"
    row = mdl.sample(1.0 + dm.STALE_AFTER_S + 0.1)
    assert row[dm.COL["shade_m2s"]] == 1.0 and row[dm.COL["shade_s2m"]] == 1.0  # a frozen side: both
    spec = next(p for p in dm.PLOTS if p.name == "delay_m2s")
    t, rows = mdl.history.arrays()
    data = dm.plot_data(spec, t, rows, t[-1])
    assert len(data) == 1 + len(spec.series) + 1 and list(data[-1]) == [1.0, 0.0, 1.0]


def test_delay_timeline_columns():
    """Per direction: the relay's configured delay, the receiver's measured p50 and its playout D."""
    mdl = dm.DashboardModel()
    mdl.ingest("slave", telemetry.encode(_tel("slave", [0, 0, 0], link={"delay_p50_ms": 101.0,
                                                                      "playout_delay_ms": 104.0})), 1.0)
    mdl.ingest("master", telemetry.encode(_tel("master", [0, 0, 0], link={"delay_p50_ms": 51.0})), 1.0)
    mdl.ingest("netem", json.dumps({"m2s": {"impairment": {"delay_ms": 100.0}},
                                    "s2m": {"impairment": {"delay_ms": 50.0}}}).encode(), 1.0)
    row = mdl.sample(1.1)
    assert [row[dm.COL[f"delay_{k}_m2s"]] for k in ("cfg", "p50", "D")] == [100.0, 101.0, 104.0]
    assert row[dm.COL["delay_cfg_s2m"]] == 50.0 and row[dm.COL["delay_p50_s2m"]] == 51.0
    assert np.isnan(row[dm.COL["delay_D_s2m"]])                         # latest mode: no D
    names = [p.name for p in dm.PLOTS]
    assert "delay_m2s" in names and "delay_s2m" in names


def test_plot_specs_label_dashes_units_and_split_axes():
    task = next(p for p in dm.PLOTS if p.name == "task")
    assert {s.scale for s in task.series if s.label.startswith("phi")} == {"y2"} and task.y2_label == "rad"
    assert all(s.legend.endswith("(dashed)") == s.dash for p in dm.PLOTS for s in p.series)
    errors = next(p for p in dm.PLOTS if p.name == "errors")
    assert errors.unit == "mm" and all(s.sign == 1e3 for s in errors.series)


def test_operator_state_prefill_and_script_status():
    assert dm.operator_of(None) is None and dm.target_prefill(None) is None
    msg = _tel("master", [0.1, 0.2, 0.3])
    msg["chi"] = [2.5, -1.5, -0.6]
    assert dm.target_prefill(msg) == [2.5, -1.5, -0.6]                  # no operator field: the pose
    msg["operator"] = {"mode": "script", "target": None, "script_time_s": 12.34, "release_s": 20.0}
    assert dm.operator_of(msg)["mode"] == "script"
    assert dm.target_prefill(msg) == [2.5, -1.5, -0.6]                  # not dragging: the pose
    assert dm.script_status(msg) == "script at 12.3 s of 20.0 s"
    msg["operator"].update(script_time_s=25.0)
    assert dm.script_status(msg) == "script ended at 20.0 s (no operator force since): Reset replays it"
    msg["operator"].update(mode="drag", target=[1.0, 2.0, 0.5])
    assert dm.target_prefill(msg) == [1.0, 2.0, 0.5]                    # dragging: the target
    assert dm.script_status(msg).startswith("operator: drag (script ended")
    msg["operator"].update(mode="bogus")
    assert dm.operator_of(msg) is None


def test_link_health_shows_every_drop_reason_of_the_link_and_the_relay():
    """Each reason the receiver's link drops a packet for (common.wire.link stats()["dropped"])
    and each drop counter of the relay (netem.core stats(): dropped_loss, _limit, _outage,
    _corrupt; dropped_corrupt was missing) is in the Link health table, since the start and
    over the recent window."""
    from common.wire.packet import REASONS
    from netem.core import Emulator
    from netem.impairment import Impairment

    relay_keys = [k for k in Emulator(Impairment(), seed=1).stats() if k.startswith("dropped_")]
    assert {"dropped_loss", "dropped_limit", "dropped_outage", "dropped_corrupt"} <= set(relay_keys)
    mdl = dm.DashboardModel()
    link = {"received": 5000, "dropped": {r: 0 for r in REASONS}}
    em = {"netem": "delay 10ms", "sent": 1000, **{k: 0 for k in relay_keys}}
    mdl.ingest("slave", telemetry.encode(_tel("slave", [0, 0, 0], link=link)), 1.0)
    mdl.ingest("netem", json.dumps({"m2s": em, "s2m": {}}).encode(), 1.0)
    assert "| since start: dropped by the relay | 0 |" in dm.link_health_markdown(mdl, 1.0)
    link["dropped"] = {r: 100 + i for i, r in enumerate(REASONS)}
    em.update({k: 10 + i for i, k in enumerate(relay_keys)}, sent=2000)
    mdl.ingest("slave", telemetry.encode(_tel("slave", [0, 0, 0], link=link)), 7.0)
    mdl.ingest("netem", json.dumps({"m2s": em, "s2m": {}}).encode(), 7.0)
    text = dm.link_health_markdown(mdl, 7.0)
    rejected = next(line for line in text.splitlines() if line.startswith("| since start: rejected packets"))
    for i, r in enumerate(REASONS):
        assert f"{r} {100 + i}" in rejected, (r, rejected)
    since = next(line for line in text.splitlines() if line.startswith("| since start: dropped by the relay"))
    recent = next(line for line in text.splitlines() if line.startswith("| dropped by the relay, last 5 s"))
    for i, k in enumerate(relay_keys):
        name = dm.RELAY_DROP_NAMES.get(k, k.removeprefix("dropped_"))
        assert f"{name} {10 + i}" in since and f"{name} {10 + i}" in recent, (k, since, recent)
    assert "corrupted" in since
    total = sum(10 + i for i in range(len(relay_keys)))
    assert f"({total} of 1000)" in recent, recent


def test_link_health_of_the_fake_relay_shows_its_corrupted_drops(peers):
    """The fake source's relay drops corrupted packets (as netem's corrupt_mode = "drop"):
    the dashboard's table says so, through Zenoh and the render thread."""
    from common.dashboard.app import Dashboard
    from common.dashboard.fake import FakePeers
    from common.runtime.transport import free_tcp_port

    a, b, keys = peers
    dash = Dashboard(a, keys, port=free_tcp_port())
    fake = FakePeers(b, keys)
    fake.impairment["m2s"]["corrupt_pct"] = 20.0
    try:
        dash.start()
        fake.start()
        assert _wait(lambda: "corrupted " in dash.gui_link.content, 15.0), dash.gui_link.content
        line = next(x for x in dash.gui_link.content.splitlines() if x.startswith("| since start: dropped by"))
        assert line.split("|")[2].strip().startswith("corrupted"), line   # m2s only
        assert line.split("|")[3].strip() == "0", line
    finally:
        fake.close()
        dash.close()


def test_netem_text_feedback_applied_or_rejected():
    fb = dm.NetemTextFeedback(settle_s=1.0)
    net = {"m2s": {"netem": "delay 100ms"}, "config_errors": 0, "config_applied": 3}
    fb.sent("m2s", "delay 120ms", net, 0.0)
    fb.update(net, 0.5)
    assert "waiting" in fb.status["m2s"]
    fb.update({**net, "m2s": {"netem": "delay 120ms"}, "config_applied": 4}, 0.6)
    assert fb.status["m2s"] == "**applied**: relay now `delay 120ms`"
    fb.sent("s2m", "delay banana", net, 1.0)
    fb.update({**net, "config_errors": 1, "last_config_error": "s2m: bad delay 'banana'"}, 1.1)
    assert fb.status["s2m"] == "**rejected**: s2m: bad delay 'banana'"
    old_relay = {"m2s": {"netem": "delay 100ms"}, "config_errors": 0}  # no config_applied
    fb.sent("m2s", "delay 100ms", old_relay, 2.0)
    fb.update(old_relay, 2.5)
    assert "waiting" in fb.status["m2s"]
    fb.update(old_relay, 3.1)
    assert fb.status["m2s"].startswith("**applied**")


def test_impairment_of_reads_only_known_finite_fields():
    net = {"m2s": {"impairment": {"delay_ms": 120, "jitter_ms": None, "loss_pct": float("nan"), "rate": 5}}}
    assert dm.impairment_of(net, "m2s") == {"delay_ms": 120.0}
    assert dm.impairment_of(None, "s2m") == {}


# ---------------------------------------------------------------------------- outgoing messages


def test_outgoing_messages():
    assert json.loads(dm.netem_config_message("m2s", {"delay_ms": 120, "loss_pct": 1})) == \
        {"m2s": {"delay_ms": 120.0, "loss_pct": 1.0}}
    with pytest.raises(ValueError):
        dm.netem_config_message("up", {"delay_ms": 1})
    with pytest.raises(ValueError):
        dm.netem_config_message("m2s", {"rate": 1})
    assert json.loads(dm.operator_message("drag", [1, 2, 0.5], 200, 20)) == \
        {"mode": "drag", "target": [1.0, 2.0, 0.5], "stiffness_npm": 200.0, "damping_nspm": 20.0}
    assert json.loads(dm.operator_message("pause")) == {"mode": "pause"}
    with pytest.raises(ValueError):
        dm.operator_message("fly")
    with pytest.raises(ValueError):
        dm.operator_message("drag", [1.0, float("nan"), 0.0])
    assert json.loads(dm.reset_message()) == {"command": "reset"}


def test_model_module_imports_neither_viser_nor_zenoh():
    code = ("import sys; import common.dashboard.model; "
            "bad = [m for m in ('viser', 'zenoh') if m in sys.modules]; print(bad); sys.exit(bool(bad))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


# ---------------------------------------------------------------------------- against fake peers


@pytest.fixture
def peers():
    """Two loopback Zenoh peers on free ports (dashboard side listens, publisher dials)."""
    pytest.importorskip("zenoh")
    pytest.importorskip("viser")
    from tests.proc_util import loopback_session_pair

    a, b, keys = loopback_session_pair("dash")
    yield a, b, keys
    b.close()
    a.close()


_wait = wait_until  # tests.proc_util


def test_dashboard_consumes_fake_telemetry_and_posts_settings(peers):
    from common.dashboard.app import Dashboard
    from common.dashboard.fake import FakePeers
    from common.runtime.transport import free_tcp_port

    a, b, keys = peers
    dash = Dashboard(a, keys, port=free_tcp_port())
    fake = FakePeers(b, keys)
    try:
        dash.start()
        fake.start()
        b.put(keys.master_telemetry, b"garbage")
        assert _wait(lambda: min(dash.model.received.values()) >= 5 and dash.model.garbage["master"] == 1)
        assert _wait(lambda: "**master**" in dash.gui_status.content and "Hz" in dash.gui_status.content)
        assert _wait(lambda: "delay 0ms" in dash.gui_link.content)
        assert dash.ticks > 0 and len(dash.model.history) > 0
        # settings go out on their keys and the fake peers apply them
        dash.post_netem("m2s", {"delay_ms": 150.0})
        assert _wait(lambda: fake.impairment["m2s"]["delay_ms"] == 150.0)
        assert _wait(lambda: "delay 150ms" in dash.gui_link.content)      # back through netem/stats
        assert _wait(lambda: dash.gui_netem[("m2s", "delay_ms")].value == 150.0)  # slider synced
        dash.post_operator("drag", [2.0, -1.0, 0.0])
        assert _wait(lambda: fake.mode == "drag" and fake.target == [2.0, -1.0, 0.0])
        assert _wait(lambda: abs(dash.model.arm("master")[1][0] - 2.0) < 0.05)
        dash.post_reset()
        assert _wait(lambda: fake.control_msgs == 1)
        st = dash.tick_stats()
        assert st["p50_ms"] < 20.0, st
    finally:
        fake.close()
        dash.close()


def test_cli_dashboard_prints_url_and_runs(tmp_path):
    pytest.importorskip("zenoh")
    pytest.importorskip("viser")
    from common.runtime.transport import free_tcp_port, loopback_endpoint

    port = free_tcp_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "common.cli", "dashboard", "--port", str(port),
                        "--listen", loopback_endpoint(), "--connect", loopback_endpoint(),
                        "--session", "clitest", "--duration-s", "2"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"bilateral dashboard: http://127.0.0.1:{port}" in r.stdout
    assert "ticks, tick p50" in r.stdout


def test_contact_telemetry_rows_and_the_wall_segment():
    """The force channel's telemetry lands in the contact and energy plots; the slave's wall
    is a segment through its point along its surface."""
    from common.dashboard import model as dm

    slave = {"v": 1, "side": "slave", "chi": [2.8, 3.3, 1.5], "surface": {"normal": [1.0, 0.0], "point_m": [2.8, 0.0]},
             "force_channel": {"force_sent": [-19.0, 0.0, 0.0], "force_rendered": [0, 0, 0], "energy_j": 0.4}}
    master = {"v": 1, "side": "master", "chi": [2.81, 3.3, 1.5],
              "force_channel": {"force_sent": [20.0, 0.0, 0.0], "force_rendered": [-18.5, 0.0, 0.0],
                                "energy_j": None}}
    row = dm.derive_row(master, slave, None, 0.3)
    assert row[dm.COL["f_sent_s_x"]] == -19.0 and row[dm.COL["f_sent_m_x"]] == 20.0
    assert row[dm.COL["f_render_m_x"]] == -18.5 and row[dm.COL["energy_s"]] == 0.4
    assert np.isnan(row[dm.COL["energy_m"]])
    # along the surface, centred where the slave's tip is (y = 3.3), not at its point (y = 0)
    seg = dm.surface_segment(slave, 1.0)
    np.testing.assert_allclose(seg, [[2.8, 2.3], [2.8, 4.3]])
    tilted = {"chi": [1.0, 1.0, 0.0], "surface": {"normal": [0.6, 0.8], "point_m": [0.0, 0.0]}}
    np.testing.assert_allclose(dm.surface_segment(tilted, 1.0), [[0.96, -0.72], [-0.64, 0.48]], atol=1e-12)
    assert dm.surface_segment({"surface": {"normal": [1.0, 0.0], "point_m": [2.8, 0.0]}}, 1.0)[0].tolist() == \
        [2.8, -1.0]
    assert dm.surface_segment({"side": "slave"}) is None
    assert dm.surface_segment({"surface": {"normal": [0, 0], "point_m": [1, 2]}}) is None
    assert dm.surface_segment({"surface": {"normal": [2.0, 0.0], "point_m": [1, 2]}}) is None


def test_a_tick_sends_only_what_changed_in_a_few_batched_messages(peers):
    """Issue 14, 3: the render tick sends only what changed and batches the arms. Counted at
    viser's outgoing queue (every message a client would get), with the fake source: while
    the arms move a tick sends a handful of scene messages (both arms in batched nodes, 16
    before: one per joint, frame and pose field); at an instant with nothing new it sends none
    (the plots went out again each plot tick before, unchanged)."""
    from common.dashboard.app import Dashboard
    from common.dashboard.fake import FakePeers
    from common.runtime.transport import free_tcp_port

    a, b, keys = peers
    dash = Dashboard(a, keys, port=free_tcp_port())   # ticks driven here, not by its thread
    fake = FakePeers(b, keys)
    sent: list[str] = []
    ws = dash.server._websock_server
    queue = ws.queue_message

    def counting(message):
        sent.append(type(message).__name__)
        queue(message)

    ws.queue_message = counting
    dash._watched = lambda: True   # as if a browser were connected (a tick with none sends nothing)
    scene_types = ("SceneNodeUpdateMessage", "SetPositionMessage", "SetOrientationMessage",
                   "SetSceneNodeVisibilityMessage")
    try:
        fake.start()
        assert _wait(lambda: dash.inbox.drain() or False, 10.0)
        per_tick = []
        for _ in range(45):   # 1.5 s of live telemetry: the arms move every tick
            sent.clear()
            dash.tick()
            per_tick.append(list(sent))
            time.sleep(1 / 30)
        scene = [sum(t in scene_types for t in tick) for tick in per_tick[5:]]
        assert max(scene) <= 7 and np.median(scene) >= 4, scene     # moving, and batched
        plots = [tick.count("GuiUpdateMessage") for tick in per_tick[5:]]
        assert 0 < np.median(plots), plots
        fake.close()
        time.sleep(0.2)
        dash.tick()
        now = time.monotonic()
        for _ in range(2 * dash.plot_every):   # every plot (spread over the ticks) draws this instant
            dash.tick(now)
        quiet = []
        for _ in range(6):    # the same instant again, nothing new: nothing to send
            sent.clear()
            dash.tick(now)
            quiet.append(list(sent))
        assert all(not q for q in quiet), quiet
    finally:
        ws.queue_message = queue
        if fake._thread.is_alive():
            fake.close()
        dash.close()


def test_a_tick_with_no_browser_connected_samples_and_sends_no_scene_or_plots(peers):
    """With nobody watching the render tick sends no scene and no plots (most of the
    dashboard's CPU in a demo with no browser; the status text still goes out), but the model
    keeps sampling, so the first browser gets the plots' history and the arms where they are
    on its first tick."""
    from common.dashboard.app import Dashboard
    from common.dashboard.fake import FakePeers
    from common.runtime.transport import free_tcp_port

    a, b, keys = peers
    dash = Dashboard(a, keys, port=free_tcp_port())
    fake = FakePeers(b, keys)
    sent: list[str] = []
    ws = dash.server._websock_server
    queue = ws.queue_message
    ws.queue_message = lambda message: (sent.append((type(message).__name__, getattr(message, "uuid", None))),
                                        queue(message))
    try:
        fake.start()
        assert _wait(lambda: dash.inbox.drain() or False, 10.0)
        assert not dash.server.get_clients()
        for _ in range(30):
            dash.tick()
            time.sleep(1 / 30)
        plot_ids = {h._impl.uuid for h in dash.plots.values()}
        assert plot_ids and not [m for m in sent if m[0] != "GuiUpdateMessage" or m[1] in plot_ids], sent
        assert dash.unwatched_ticks == 30 and dash.model.samples > 20
        assert dash.model.latest["master"] is not None and dash.model.latest["slave"] is not None
        dash._watched = lambda: True   # a browser connects
        dash.tick()
        assert {m[0] for m in sent} & {"SceneNodeUpdateMessage", "SetPositionMessage"}, sent
    finally:
        ws.queue_message = queue
        if fake._thread.is_alive():
            fake.close()
        dash.close()



def test_the_mode_dropdown_keeps_a_pick_the_master_has_yet_to_echo(peers):
    """viser sets a picked value before it calls the dropdown's callback. A render tick in
    between saw "the master is in drag, the dropdown says script, no hold yet", put the
    dropdown back to drag, and the callback then posted drag: a pick of script or pause
    became drag (seen in a loaded browser test). The dropdown follows a change of the
    master's mode, or a difference that lasts MODE_HOLD_S, not one just seen."""
    from common.dashboard import app
    from common.dashboard.app import Dashboard
    from common.runtime.transport import free_tcp_port

    a, _, keys = peers
    dash = Dashboard(a, keys, port=free_tcp_port())   # no render thread: ticks driven here
    try:
        def master_says(mode):
            dash.model.latest["master"] = {"operator": {"mode": mode, "target": [1.0, -2.0, 0.0]}}

        t = 100.0
        master_says("drag")
        dash._follow_master_mode(t)
        assert dash.gui_mode.value == "drag"              # a change of the master's mode: followed
        dash.gui_mode.value = "script"                    # the user's pick, before its callback ran
        dash._follow_master_mode(t + 0.03)
        assert dash.gui_mode.value == "script"            # on the old code: back to drag
        dash._follow_master_mode(t + 0.03 + app.MODE_HOLD_S)
        assert dash.gui_mode.value == "drag"              # a pick the master never took: undone
        master_says("script")                             # a reset: the master back in script
        dash._follow_master_mode(t + 10.0)
        assert dash.gui_mode.value == "script"
    finally:
        dash.close()

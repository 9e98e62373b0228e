"""Integration: a real side process stopped for 200 ms (SIGSTOP, as a host that does not
schedule it) comes back with its arm where a free arm with the held torque would be after
200 ms, computed offline from the side's own trace, and its simulated time still equals its
wall time (tests/test_wall_time.py has the same with FakeClock)."""
from __future__ import annotations

import json
import math
import os
import signal
import time

import numpy as np
import pytest

from common.plant.arm import Arm, planar3_kinematics
from common.runtime.trace import load_side_trace
from common.runtime.transport import free_tcp_port
from common.scenario import load_scenario
from tests.proc_util import Procs, endpoints

pytestmark = pytest.mark.integration

STALL_MS = 200.0


def joint_state(cfg, chi, chi_dot):
    """(q, dq) of the planar 3R arm at task state (chi, chi_dot), on the elbow side of q0."""
    l1, l2, l3 = cfg.link_lengths_m
    x, y, phi = chi
    wx, wy = x - l3 * math.cos(phi), y - l3 * math.sin(phi)
    c2 = (wx * wx + wy * wy - l1 * l1 - l2 * l2) / (2 * l1 * l2)
    q1 = math.copysign(math.acos(max(-1.0, min(1.0, c2))), cfg.q0_rad[1])
    q0 = math.atan2(wy, wx) - math.atan2(l2 * math.sin(q1), l1 + l2 * math.cos(q1))
    q = np.array([q0, q1, phi - q0 - q1])
    _, J, _ = planar3_kinematics(cfg.link_lengths_m, q, np.zeros(3))
    return q, np.linalg.solve(J, np.asarray(chi_dot, float)), J


def offline(cfg, h_s, row, tr, n_held, held_torque: bool = True):
    """The arm stepped offline from trace row ``row``: that step's own torque, then
    ``n_held`` steps with it held (``held_torque``; else no torque: a limp arm)."""
    q, dq, J = joint_state(cfg, tr["chi"][row], tr["chi_dot"][row])
    arm = Arm(cfg, h_s, "offline")
    arm.skel.setPositions(q)
    arm.skel.setVelocities(dq)
    t0 = tr["sim_ns"][row] / 1e9
    held = tr["tau"][row] + J.T @ tr["force_ext"][row]   # tau = J^T u, plus J^T F_h
    if not held_torque:
        held = np.zeros(3)
    # past the drives' watchdog (a stall beyond 250 ms on a very loaded host) the brakes hold it
    for m in range(1 + min(n_held, arm.drive_timeout_periods)):
        arm.advance(held - arm.joint_disturbance(t0 + m * h_s))
    if n_held > arm.drive_timeout_periods:
        arm.skel.setVelocities(np.zeros(3))
    chi, J1, _ = planar3_kinematics(cfg.link_lengths_m, arm.skel.getPositions(), arm.skel.getVelocities())
    return chi, J1 @ arm.skel.getVelocities()


def test_stopped_side_comes_back_where_the_held_torque_took_its_arm(tmp_path):
    # the master alone: the operator script moves it, nothing else is needed
    ports = {"master": free_tcp_port()}
    procs = Procs(tmp_path / "logs")
    out = tmp_path / "out"
    try:
        p = procs.start("master", ["-m", "master", *endpoints(ports, "master"), "--duration-s", "5", "--out",
                                   str(out), "--set", "realtime.use_netem=false", "--set", "realtime.peer_timeout_s=30"])
        time.sleep(3.5)   # imports and kernels (~1 s), then the arm runs
        os.kill(p.pid, signal.SIGSTOP)
        time.sleep(STALL_MS / 1e3)
        os.kill(p.pid, signal.SIGCONT)
        assert procs.wait("master", 40) == 0, procs.log("master")
    finally:
        procs.stop_all()
    sc = load_scenario("paper")
    h = sc.h_s
    s = json.loads((out / "master.json").read_text())
    tr = load_side_trace(out / "master.npz")
    # its simulated time is its wall time, to within a step, stall and all
    assert abs(s["sim_time_s"] - s["wall_time_s"]) <= h + 1e-9, s
    assert s["sim_time_s"] > 2.0 and s["max_late_ms"] >= 0.9 * STALL_MS, s
    assert (tr["sim_ns"][-1] + sc.h_ns) / 1e9 == pytest.approx(s["sim_time_s"], abs=1e-9)
    # the stall: the one step after which the most periods were integrated
    periods = np.diff(tr["sim_ns"]) // sc.h_ns
    i = int(np.argmax(periods))
    n_held = int(periods[i]) - 1
    assert n_held >= 0.9 * STALL_MS, (n_held, periods.max())
    chi, chi_dot = offline(sc.arm, h, i, tr, n_held)
    moved = np.linalg.norm(tr["chi"][i + 1][:2] - tr["chi"][i][:2])
    np.testing.assert_allclose(tr["chi"][i + 1], chi, rtol=0, atol=1e-8)
    np.testing.assert_allclose(tr["chi_dot"][i + 1], chi_dot, rtol=0, atol=1e-7)
    # it did move meanwhile, and not as an arm that was frozen or went limp
    limp, _ = offline(sc.arm, h, i, tr, n_held, held_torque=False)
    assert moved > 1e-3 and np.linalg.norm(limp[:2] - chi[:2]) > 1e-2, (moved, limp, chi)

"""Contact: the wall, the operator models, the passivity layer, the force channel, the metrics."""
from __future__ import annotations

import math

import numpy as np
import pytest

from common.control.passivity import (
    PortEnergy,
    limit_output_force,
    limit_output_velocity,
    wave_decode_slave,
    wave_encode_master,
)
from common.errors import ConfigError
from common.metrics import contact_metrics
from common.scenario import EnvironmentConfig, OperatorConfig, load_scenario
from common.wire.link import Link, LinkConfig
from common.wire.packet import Codec, Side
from common.wire.sender import StateSender
from master.operator import HandArm, eased, scripted_force
from slave.wall import wall_force


# -- the wall ---------------------------------------------------------------------------
def test_wall_force_closed_form_along_its_normal():
    env = EnvironmentConfig(kind="wall", wall_x_m=1.0, wall_y_m=2.0, normal=(0.0, -2.0),
                            stiffness_npm=10000.0, damping_nspm=50.0)
    # 3 mm below the plane y = 2 (normal -y), moving in at 0.1 m/s: F = -(K d + B v) n
    f = wall_force(env, (5.0, 1.997, 0.0), (0.3, -0.1, 0.0))
    np.testing.assert_allclose(f, (0.0, 10000.0 * 0.003 + 50.0 * 0.1, 0.0), atol=1e-9)
    # moving out: no damping (the wall never pulls); outside: 0
    np.testing.assert_allclose(wall_force(env, (5.0, 1.997, 0.0), (0.0, 0.1, 0.0)), (0.0, 30.0, 0.0), atol=1e-9)
    assert not wall_force(env, (5.0, 2.001, 0.0), (0.0, -1.0, 0.0)).any()


def test_old_wall_key_is_the_plane_with_normal_plus_x():
    old = wall_force(EnvironmentConfig(kind="wall", wall_x_m=2.9, stiffness_npm=1e5), (2.9001, 0.0, 0.0),
                     (0.01, 0.0, 0.0))
    assert old[0] == pytest.approx(-(1e5 * 1e-4 + 20.0 * 0.01)) and old[1] == 0.0


def test_bad_environment_and_operator_name_the_field():
    with pytest.raises(ConfigError, match="normal"):
        EnvironmentConfig(normal=(0.0, 0.0))
    with pytest.raises(ConfigError, match="hand_path_m"):
        OperatorConfig(hand_path_m=[(1.0, 0.0), (0.5, 0.1)])
    with pytest.raises(ConfigError, match="passivity"):
        load_scenario("paper", ["architecture.passivity=tdpa"])


# -- the operator ---------------------------------------------------------------------------
def test_eased_path_hits_waypoints_with_zero_rate_and_holds_after():
    pts = [(0.0, 0.0), (2.0, 0.1), (3.0, 0.1)]
    assert eased(pts, 2.0) == (0.1, 0.0)
    v, r = eased(pts, 1.0)
    assert v == pytest.approx(0.05) and r == pytest.approx(0.1 * math.pi / 4)  # peak rate of the cosine
    assert eased(pts, 10.0) == (0.1, 0.0)


def test_hand_arm_is_a_spring_damper_to_the_scripted_hand():
    cfg = OperatorConfig(profile="hand", direction=(0.0, 1.0), hand_path_m=[(0.0, 0.02)], release_s=5.0,
                         hand_stiffness_npm=500.0, hand_damping_nspm=10.0)
    hand = HandArm(cfg, (1.0, 2.0, 0.0))
    f = hand.force(1.0, (1.0, 2.01, 0.3), (0.0, 0.1, 0.0))
    np.testing.assert_allclose(f, (0.0, 500.0 * 0.01 - 10.0 * 0.1, 0.0))
    assert not hand.force(5.0, (1.0, 2.01, 0.3), (0.0, 0.1, 0.0)).any()  # let go


def test_push_profile_along_its_direction():
    cfg = OperatorConfig(profile="push", direction=(3.0, 4.0), push_profile_n=[(0.0, 10.0)], release_s=2.0)
    np.testing.assert_allclose(scripted_force(cfg, 1.0), (6.0, 8.0, 0.0))
    assert not scripted_force(cfg, 2.0).any()


# -- the passivity layer ---------------------------------------------------------------------
def test_port_energy_of_a_known_flow():
    """f = F0 sin(w t), v = V0 sin(w t): P = F0 V0 sin^2(w t) >= 0, so over one period
    E_in = F0 V0 T / 2 = 3 J and E_out = 0; then a step of -5 W is output energy 5 h."""
    h, w = 1e-4, 2 * math.pi
    port = PortEnergy(h)
    for k in range(int(round(1.0 / h))):
        s = math.sin(w * k * h)
        port.add(3.0 * s * 2.0 * s)   # F0 = 3 N, V0 = 2 m/s
    assert port.e_in_j == pytest.approx(3.0, rel=1e-6) and port.e_out_j == 0.0
    port.add(-5.0)
    assert port.e_out_j == pytest.approx(5.0 * h)


def test_impedance_pc_lets_out_exactly_the_available_energy():
    h = 1e-3
    f, v = (10.0, -2.0), (0.5, 0.1)
    out = h * (f[0] * v[0] + f[1] * v[1])
    assert limit_output_force(f, v, 2 * out, h) == ((10.0, -2.0), 0.0)  # fits: untouched
    g, alpha = limit_output_force(f, v, 0.25 * out, h)
    assert alpha > 0 and h * (g[0] * v[0] + g[1] * v[1]) == pytest.approx(0.25 * out)
    g, _ = limit_output_force(f, v, -1.0, h)   # a negative W lets nothing out
    assert h * (g[0] * v[0] + g[1] * v[1]) == pytest.approx(0.0, abs=1e-15)


def test_admittance_pc_lets_out_exactly_the_available_energy():
    h = 1e-3
    v, f = (0.2, 0.0), (30.0, 5.0)
    u, beta = limit_output_velocity(v, f, 1e-3, h)
    assert beta > 0 and h * (f[0] * u[0] + f[1] * u[1]) == pytest.approx(1e-3)


def test_wave_variables_conserve_power():
    """v F = (u^2 - w^2) / 2 at each end (Niemeyer and Slotine)."""
    b = 100.0
    v, w_in = (0.03, -0.01), (0.4, 0.2)
    fm, u = wave_encode_master(v, w_in, b)
    for k in range(2):
        assert v[k] * fm[k] == pytest.approx((u[k] ** 2 - w_in[k] ** 2) / 2)
    u_in, f = (0.5, -0.3), (7.0, 1.0)
    vs, w = wave_decode_slave(u_in, f, b)
    for k in range(2):
        assert vs[k] * f[k] == pytest.approx((u_in[k] ** 2 - w[k] ** 2) / 2)


# -- the force channel in the link ------------------------------------------------------------
def test_link_keeps_the_newest_force_channel_and_counts_v1():
    link = Link(LinkConfig(mode="latest"), 1e-3, Side.SLAVE)
    snd = StateSender(Side.SLAVE, Codec(None), 7)
    x = (1.0, 2.0, 0.0, 0.0, 0.0, 0.0)
    a = snd.encode(1, 1_000_000, x, False, (1.0, 2.0, 0.0), (0.5, 0.25), 0.5)
    b = snd.encode(2, 2_000_000, x, False, (3.0, 4.0, 0.0), (0.0, 0.0), 0.75)
    assert link.receive(b, 2_100_000) and not link.receive(a, 2_200_000)  # reordered: older, dropped
    assert link.peer_force == (3.0, 4.0, 0.0) and link.peer_energy_j == 0.75
    v1 = bytearray(b[:80])
    v1[4] = 1
    import zlib
    v1 = bytes(v1) + zlib.crc32(bytes(v1)).to_bytes(4, "little")
    assert not link.receive(v1, 2_300_000) and link.dropped["bad_version"] == 1
    neg = snd.encode(3, 3_000_000, x, False, (0.0, 0.0, 0.0), (0.0, 0.0), -1.0)
    assert not link.receive(neg, 3_100_000) and link.dropped["out_of_range"] == 1


# -- metrics and the closed loop --------------------------------------------------------------
def test_hand_metrics_of_a_spring_entered_at_constant_speed():
    """Closed forms: the master enters a 5 kN/m wall at 0.1 m/s to 4 mm and holds, the hand
    feeling the wall's K d: loading stiffness and rate-hardness K, overshoot 4 mm, the force at
    half its hold value 20 ms in, E_op = K d^2 / 2 at the deepest point (then held), no motion
    in the hold."""
    from common.metrics import hand_metrics

    h, k, v = 1e-3, 5000.0, 0.1
    n_in, n = 40, 3000
    t = np.arange(n) * h
    depth = np.concatenate([[0.0], np.arange(1, n_in + 1) * v * h, np.full(n - n_in - 1, n_in * v * h)])
    cm = np.zeros((n, 3)); cm[:, 0] = 1.0 + depth - 1e-9
    vel = np.zeros((n, 3)); vel[1:n_in + 1, 0] = v
    fh = np.zeros((n, 3)); fh[:, 0] = k * np.maximum(depth, 0.0)
    holding = t > 0.5
    m = hand_metrics({"t_s": t, "chi_m": cm, "chi_dot_m": vel, "f_h_m": fh, "operator_holding_m": holding}, h,
                     (1.0, 0.0), (1.0, 0.0))
    assert m["entries"] == 1
    assert m["loading_stiffness_npm"] == pytest.approx(k, rel=1e-6)
    assert m["rate_hardness_npm"] == pytest.approx(k, rel=1e-6)
    assert m["overshoot_m"] == pytest.approx(0.004, rel=1e-6)
    assert m["force_onset_latency_s"] == pytest.approx(0.020, abs=1.5 * h)
    # E_op = h sum of F v over the entry: K v^2 h^2 (1 + ... + 40), the trapezoid of K d^2 / 2
    assert m["operator_energy_end_j"] == pytest.approx(k * v * v * h * h * n_in * (n_in + 1) / 2, rel=1e-9)
    assert m["operator_energy_min_j"] == 0.0
    assert m["hold_motion_pp_m"] == pytest.approx(0.0, abs=1e-12) and not m["limit_cycle"]
    # the same master pushed back out by 6 mm while the hand holds: a limit cycle
    cm2 = cm.copy(); cm2[2000:, 0] -= 0.006
    m = hand_metrics({"t_s": t, "chi_m": cm2, "chi_dot_m": vel, "f_h_m": fh, "operator_holding_m": holding}, h,
                     (1.0, 0.0), (1.0, 0.0))
    assert m["hold_motion_pp_m"] == pytest.approx(0.006, rel=1e-6) and m["limit_cycle"]
    assert m["master_contact_losses"] == 1  # out of the wall while the hand pushes


def test_contact_metrics_of_a_synthetic_hold():
    """Master 2 mm in, operator 20 N, wall -19 N for 2 s: felt 10 kN/m, 5 % error."""
    h = 1e-3
    n = 3000
    t = np.arange(n) * h
    z = np.zeros((n, 3))
    cm = z.copy(); cm[:, 0] = 1.002
    cs = z.copy(); cs[:, 0] = 1.0019
    fh = z.copy(); fh[:, 0] = 20.0
    fe = z.copy(); fe[:, 0] = -19.0
    cs[:500, 0] = 0.99   # not in contact for the first 0.5 s
    m = contact_metrics({"t_s": t, "chi_m": cm, "chi_s": cs, "chi_dot_m": z, "f_h_m": fh, "force_ext_s": fe}, h,
                        (1.0, 0.0), (1.0, 0.0), 10.0)
    assert m["static_stiffness_npm"] == pytest.approx(10000.0, rel=1e-6)
    assert m["force_tracking_error"] == pytest.approx(1.0 / 19.0)
    assert m["contact_losses"] == 0 and m["holds"] == 1 and m["ripple"] == 0.0
    # a bounce at the impact, then a loss in the hold while still pushed in
    cs2 = cs.copy()
    cs2[500:520, 0] = 1.0005
    cs2[520:530, 0] = 0.99
    cs2[2500:, 0] = 0.99
    m = contact_metrics({"t_s": t, "chi_m": cm, "chi_s": cs2, "chi_dot_m": z, "f_h_m": fh, "force_ext_s": fe}, h,
                        (1.0, 0.0), (1.0, 0.0), 10.0)
    assert (m["impact_bounces"], m["contact_losses"]) == (1, 1)
    assert m["slave_penetration_max_m"] == pytest.approx(0.0019)


def test_contact_position_force_tdpa_keeps_its_channel_passive_but_not_the_hand():
    """The built-in contact scenario (12 s: approach, 6 s hold, withdraw), position-force + TDPA:
    the static ratio reads a stiff wall (>= 2 kN/m against 10 kN/m, vs about 20 N/m
    position-position) and the passivity observers keep both flows' W >= 0; yet what reaches the
    hand says otherwise (issue 27): the arms give it over 1 J, pressing in feels like nothing
    (loading stiffness under 100 N/m), the master creeps while the hand holds (a limit cycle, not
    ok) and is pushed out of the wall while the hand pushes. The slave's disturbance-observer
    servo is not a passive termination of the observed channel."""
    from common.tools.sim import simulate

    m = simulate(load_scenario("contact", ["sim.duration_s=12"])).metrics
    assert m["static_stiffness_npm"] >= 2000.0
    assert m["force_tracking_error"] <= 0.10
    assert m["slave_penetration_max_m"] <= 0.005
    assert m["energy_left_j_min"] >= 0.0 and m["energy_right_j_min"] >= 0.0
    assert m["operator_energy_min_j"] < -1.0 and m["loading_stiffness_npm"] < 100.0
    assert m["status"] == "limit cycle" and m["hold_motion_pp_m"] > 0.005
    assert m["master_contact_losses"] == 1 and m["slave_contact_losses"] == 0
    pp = simulate(load_scenario("contact", ["sim.duration_s=12", "architecture.kind=position-position",
                                            "architecture.passivity=off",
                                            "architecture.slave_force_input=measured"])).metrics
    assert pp["static_stiffness_npm"] < 100.0   # the finding: a wall feels like free space


def test_real_time_side_loops_carry_and_render_the_force_channel():
    """The real-time side loop runs the same force channel as the lockstep: the slave
    publishes its sensed F_e and energy; a master running position-force renders a received
    F_e on top of F_h."""
    from common.parts import side_parts
    from common.runtime.loop import FakeClock
    from common.runtime.side_loop import SideLoop
    from common.wire.packet import decode

    sc = load_scenario("contact", ["environment.wall_x_m=2.0", "link.mode=latest"])  # the slave starts in the wall
    out = []
    slave = SideLoop(sc, side_parts("slave"), clock=FakeClock(), publish_state=out.append)
    slave.step()
    slave.step()
    p = decode(out[-1])
    assert p.force[0] < -1000.0   # 764 mm into a 10 kN/m wall: pushed back along -x
    out.clear()
    master = SideLoop(sc, side_parts("master"), clock=FakeClock(), publish_state=out.append)
    peer = StateSender(Side.SLAVE, Codec(None), 9)
    master.step()
    t = master.clock.now_ns()
    master.inbox.append((t, peer.encode(0, t, tuple(master.x0.tolist()), False, (-7.0, 0.0, 0.0), (0.0, 0.0), 0.1)))
    rec = master.step()
    assert master.link.peer_force == (-7.0, 0.0, 0.0)
    f_h = decode(out[-1]).force   # the master's packet carries F_h
    assert rec.force_ext[0] == pytest.approx(f_h[0] - 7.0)


def test_real_time_traces_give_the_lockstep_contact_metrics():
    """Two side loops stepped together (FakeClock, no delay) record the force channel, and
    the demo's combined trace yields the contact metrics as the lockstep does."""
    from common.metrics import contact_metrics
    from common.parts import side_parts
    from common.runtime.loop import FakeClock
    from common.runtime.side_loop import SideLoop
    from common.runtime.trace import combined_trace

    sc = load_scenario("contact", ["sim.duration_s=10", "link.mode=latest"])
    clock = FakeClock()
    sides = {}
    for name in ("master", "slave"):
        peer = "slave" if name == "master" else "master"
        sides[name] = SideLoop(sc, side_parts(name), clock=clock, record_trace=True,
                               publish_state=lambda b, peer=peer: sides[peer].inbox.append((clock.now_ns(), b)))
    for _ in range(10000):
        sides["master"].step()
        sides["slave"].step()
    tr = combined_trace(sides["master"].trace.arrays(), sides["slave"].trace.arrays(), sc.h_s)
    m = contact_metrics(tr, sc.h_s, (1.0, 0.0), (2.8, 0.0), 25.0)
    assert m["contacts"] >= 1 and m["steady_contact_s"] > 0.5
    assert m["static_stiffness_npm"] >= 2000.0   # position-force renders the wall (P-P: about 16 N/m)
    assert m["energy_left_j_min"] >= 0.0 and m["energy_right_j_min"] >= 0.0


def test_reaction_force_observer_recovers_a_known_contact_force():
    """With Theta^ = the true Theta of the nominal model (masses x k) for an arm pushed by
    F_e, the reaction force observer returns F_e (closed form, any pose and torque)."""
    from common.control.architecture import reaction_force

    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3))
    M = A @ A.T + 3 * np.eye(3)
    g, dq, tau = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    J = rng.normal(size=(3, 3)) + 2 * np.eye(3)
    k, d = 0.8, 0.5
    F = np.array([-19.0, 4.0, 0.0])
    Mi = np.linalg.inv(M)
    # Theta = chi'' - f - H u: the J' q' and C q' terms cancel between chi'' and f
    theta = J @ Mi @ (tau - g - d * dq + J.T @ F) - J @ Mi @ tau / k
    np.testing.assert_allclose(reaction_force(M, g, dq, J, theta, tau, k, d), F, atol=1e-9)


def test_sensorless_contact_feels_the_wall():
    from common.tools.sim import simulate

    m = simulate(load_scenario("contact", ["sim.duration_s=12", "architecture.force_source=observer"])).metrics
    assert m["status"] != "diverged" and m["static_stiffness_npm"] >= 2000.0 and m["force_tracking_error"] <= 0.10
    with pytest.raises(ConfigError, match="force_source"):
        load_scenario("contact", ["architecture.force_source=observer", "architecture.slave_force_input=measured"])


@pytest.mark.slow
def test_contact_stable_for_120_s_with_jitter_and_loss():
    """The issue's stability target, one case: 120 s, delay 300 ms +- 30 ms, 5 % loss, the
    hand path cycled (10 holds); position-force + TDPA keeps W >= 0 and loses no hold."""
    import json

    from common.tools.sim import simulate

    cyc = [(1.0, 0.0), (4.0, 0.076), (10.0, 0.076), (12.0, 0.0), (14.0, 0.0), (16.0, 0.076), (21.0, 0.076),
           (23.0, 0.0)]
    path = [(0.0, 0.0)] + [(t + 23.0 * c, v) for c in range(5) for t, v in cyc]
    m = simulate(load_scenario("contact", [
        "sim.duration_s=120", "operator.release_s=117", f"operator.hand_path_m={json.dumps(path)}",
        'network.m2s="delay 300ms 30ms loss 5%"', 'network.s2m="delay 300ms 30ms loss 5%"'])).metrics
    assert m["status"] == "ok" and m["holds"] == 10 and m["contact_losses"] == 0
    assert m["static_stiffness_npm"] >= 2000.0
    assert m["energy_left_j_min"] >= 0.0 and m["energy_right_j_min"] >= 0.0

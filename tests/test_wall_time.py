"""The plant keeps wall time: a real-time step that starts late integrates the periods it
missed with the torque held (Arm.advance_held), the observer predicts over them
(AESO.predict), and the side's sim_time_s equals its wall_time_s to within one step.
The lockstep never misses a step (its trajectories: tests/test_trajectory_regression.py).
A real process stopped for 200 ms: tests/test_processes.py."""
from __future__ import annotations

import numpy as np
import pytest

from common.control.observer import AESO, extended_matrices
from common.control.side import SideCore
from common.parts import side_parts
from common.plant.arm import Arm
from common.runtime.loop import FakeClock
from common.runtime.side_loop import SideLoop
from common.scenario import load_scenario
from master.operator import OperatorSource, scripted_force


def held_torque_reference(cfg, h_s, q, dq, t_s, held_c, n):
    """A free arm from (q, dq) at t_s, n steps with the joint torque held_c (control and
    external force) held, the joint disturbance at its own time: (q, dq) after."""
    arm = Arm(cfg, h_s, "reference")
    arm.skel.setPositions(np.asarray(q, float))
    arm.skel.setVelocities(np.asarray(dq, float))
    for m in range(n):
        arm.advance(np.asarray(held_c, float) - arm.joint_disturbance(t_s + m * h_s))
    return arm.skel.getPositions(), arm.skel.getVelocities()


@pytest.mark.parametrize("disturbance", [True, False])
def test_advance_held_is_n_steps_of_the_held_torque(disturbance):
    sc = load_scenario("paper", [] if disturbance else ["arm.disturbance_amplitude_nm=[0,0,0]"])
    arm = Arm(sc.arm, sc.h_s, "a")
    assert arm.advance_held(5) == 0 and arm.t_s == 0.0     # nothing held before a first step
    arm.step_scalar(1.5, -0.4, 0.2, [2.0, -1.0, 0.1])       # tau and F_h: applied = tau - B_q(0) + J^T F
    q, dq = arm.skel.getPositions().copy(), arm.skel.getVelocities().copy()
    t1 = arm.t_s
    held_c = arm._applied + arm.joint_disturbance(arm._applied_t_s)
    assert arm.advance_held(200) == 200
    assert arm.t_s == pytest.approx(t1 + 0.2)
    q_ref, dq_ref = held_torque_reference(sc.arm, sc.h_s, q, dq, t1, held_c, 200)
    np.testing.assert_allclose(arm.skel.getPositions(), q_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(arm.skel.getVelocities(), dq_ref, rtol=0, atol=1e-10)
    # it moved, and not as an arm without torque would (it would fall)
    assert np.abs(arm.skel.getPositions() - q).max() > 1e-3
    q_free, _ = held_torque_reference(sc.arm, sc.h_s, q, dq, t1, np.zeros(3), 200)
    assert np.abs(q_free - q_ref).max() > 1e-2


def test_advance_held_keeps_the_torque_of_the_first_step_held():
    sc = load_scenario("paper")
    arm = Arm(sc.arm, sc.h_s, "a")
    arm.step_scalar(1.5, -0.4, 0.2)
    held_c = arm._applied + arm.joint_disturbance(arm._applied_t_s)
    arm.advance_held(3)
    arm.advance_held(4)   # twice in a row: still the same held torque
    np.testing.assert_allclose(arm._applied + arm.joint_disturbance(arm._applied_t_s), held_c, atol=1e-12)


def test_observer_predicts_with_the_model_and_no_innovation():
    sc = load_scenario("paper")
    obs = AESO(sc.observer, sc.h_s)
    obs.initialise((3.0, 3.2, 1.0))
    obs._z[3:9] = (0.1, -0.2, 0.05, 0.3, -0.1, 0.2)
    z0 = obs.z   # rows: position, velocity, disturbance; columns: axes
    v = np.array([0.5, -1.0, 0.25])
    obs.predict(150, v)
    A, B, _ = extended_matrices(sc.h_s)
    n = 150
    An = np.linalg.matrix_power(A, n)
    S = sum(np.linalg.matrix_power(A, i) for i in range(n)) @ B
    expected = An @ z0 + np.outer(S, v)
    np.testing.assert_allclose(obs.z, expected, rtol=1e-12, atol=1e-12)
    assert obs.j == 0   # no update happened
    before = obs.z
    obs.predict(0, v)
    np.testing.assert_array_equal(obs.z, before)


def _loop(side="master", overrides=()):
    sc = load_scenario("paper", list(overrides))
    node = SideLoop(sc, side_parts(side), clock=FakeClock())
    return sc, node


def test_a_late_step_integrates_the_periods_it_missed():
    sc, node = _loop()
    h = sc.h_ns
    for _ in range(500):
        node.step()
    arm = node.core.arm
    q, dq, t_s = arm.skel.getPositions().copy(), arm.skel.getVelocities().copy(), arm.t_s
    held_c = arm._applied + arm.joint_disturbance(arm._applied_t_s)
    z_before = node.core.observer.z
    v_before = node.core.state[19:22].copy()   # SideCore.state S_V: v = H u + f of the last step
    node.clock.inject_stall(200_000_000 + h // 3)   # the next wake is 200.33 ms late
    rec = node.step()
    assert node.loop.timing.missed == 200
    # the step measured the arm 200 periods on: moved as a free arm with held torque would
    q_ref, dq_ref = held_torque_reference(sc.arm, sc.h_s, q, dq, t_s, held_c, 200)
    from common.plant.arm import planar3_kinematics
    chi_ref, J_ref, _ = planar3_kinematics(sc.arm.link_lengths_m, q_ref, dq_ref)
    np.testing.assert_allclose(rec.chi, chi_ref, rtol=0, atol=1e-10)
    np.testing.assert_allclose(rec.chi_dot, J_ref @ dq_ref, rtol=0, atol=1e-9)
    assert np.linalg.norm(rec.chi[:2] - planar3_kinematics(sc.arm.link_lengths_m, q, dq)[0][:2]) > 1e-3
    # the estimate it published was predicted over the 200 periods with the last input held
    A, B, _ = extended_matrices(sc.h_s)
    expected = np.linalg.matrix_power(A, 200) @ z_before + np.outer(
        sum(np.linalg.matrix_power(A, i) for i in range(200)) @ B, v_before)
    np.testing.assert_allclose(rec.x_hat, expected[:2].ravel(), rtol=1e-9, atol=1e-9)
    s = node.summary()
    assert s["caught_up_steps"] == 200 and s["late_steps"] == 1
    assert s["max_late_ms"] == pytest.approx(200.333 - 0.2, abs=1e-3)   # the stall hit the sleep, before the 200 us spin
    assert abs(s["sim_time_s"] - s["wall_time_s"]) < sc.h_s
    assert s["sim_time_s"] == pytest.approx(0.701)


def test_sim_time_matches_wall_time_through_many_stalls():
    sc, node = _loop(side="slave")
    rng = np.random.default_rng(3)
    for i in range(3000):
        if rng.random() < 0.01:
            node.clock.inject_stall(int(rng.integers(0, 30_000_000)))
        if rng.random() < 0.05:
            node.clock.advance(int(rng.integers(0, 1_500_000)))   # an overrunning step
        node.step()
    s = node.summary()
    assert s["late_steps"] > 30 and s["caught_up_steps"] > 100
    assert 0 <= s["wall_time_s"] - s["sim_time_s"] < sc.h_s
    assert s["sim_time_s"] == pytest.approx(node.core.arm.t_s, abs=1e-9)
    tel = node.telemetry_message(0, 0, node.last_record, [0.0, 0.0, 0.0], False)
    assert {"sim_time_s", "wall_time_s", "late_steps", "max_late_ms"} <= set(tel)
    assert tel["sim_time_s"] == s["sim_time_s"]


def test_without_late_steps_nothing_changes():
    sc, node = _loop()
    recs = [node.step().data.copy() for _ in range(300)]
    s = node.summary()
    assert s["late_steps"] == 0 and s["caught_up_steps"] == 0 and s["sim_time_s"] == pytest.approx(0.3)
    assert s["wall_time_s"] == pytest.approx(0.3)
    _, other = _loop()
    for r in recs:
        np.testing.assert_array_equal(other.step().data, r)


def test_trace_has_each_steps_simulated_time():
    sc = load_scenario("paper")
    node = SideLoop(sc, side_parts("slave"), clock=FakeClock(), record_trace=True)
    for _ in range(10):
        node.step()
    node.clock.inject_stall(7_000_000)
    for _ in range(5):
        node.step()
    tr = node.trace.arrays()
    # 7 ms late at the sleep, 6.8 ms after the deadline: 6 periods missed, integrated before step 10
    assert np.diff(tr["sim_ns"]).tolist() == [sc.h_ns] * 9 + [7 * sc.h_ns] + [sc.h_ns] * 4


def test_operator_script_keeps_the_arms_time_across_a_late_loop():
    """A late loop integrates the missed periods with the torque held (SideCore.catch_up):
    the script's clock follows, so after a 200-period stall the operator's force is the
    script's at the arm's simulated time, not 200 ms behind it."""
    sc = load_scenario("paper")
    core = SideCore(sc, "master", np.random.default_rng(0))
    op = OperatorSource(sc.operator, sc.h_s)
    x0 = core.own_state_estimate_tuple()
    for k in range(500):
        if k == 300:
            assert core.catch_up(200) == 200
        f = op.force(core.arm)
        assert op.script_time_s == pytest.approx(core.arm.t_s, abs=1e-9)
        core.step(x0, x0, f)
    assert np.allclose(f, scripted_force(sc.operator, 699 * sc.h_s))


def test_past_the_drive_timeout_the_brakes_hold_the_arm():
    """ArmConfig.drive_timeout_ms: the held torque for the timeout's periods (consecutive
    stalls count together), then the joints at rest where they stopped; a new command
    releases the brakes and starts the count again."""
    sc = load_scenario("paper", ["arm.drive_timeout_ms=50"])
    arm = Arm(sc.arm, sc.h_s, "a")
    assert arm.drive_timeout_periods == 50
    arm.step_scalar(1.5, -0.4, 0.2)
    q, dq, t1 = arm.skel.getPositions().copy(), arm.skel.getVelocities().copy(), arm.t_s
    held_c = arm._applied + arm.joint_disturbance(arm._applied_t_s)
    assert arm.advance_held(30) == 30 and not arm.braked and arm.braked_periods == 0
    assert arm.advance_held(170) == 170 and arm.braked   # 20 more held, then 150 braked
    assert arm.braked_periods == 150
    q_ref, dq_ref = held_torque_reference(sc.arm, sc.h_s, q, dq, t1, held_c, 50)
    # the brakes took it from (q_ref, dq_ref) to rest: within a few steps' motion of q_ref
    assert np.abs(arm.skel.getPositions() - q_ref).max() <= 5 * sc.h_s * np.abs(dq_ref).max()
    np.testing.assert_allclose(arm.skel.getVelocities(), np.zeros(3), rtol=0, atol=1e-9)
    assert arm.periods == 201 and arm.t_s == pytest.approx(t1 + 0.2, abs=1e-12)
    # it did move under the held torque first, and would have gone on moving
    q_on, _ = held_torque_reference(sc.arm, sc.h_s, q, dq, t1, held_c, 200)
    assert np.abs(q_ref - q).max() > 1e-4 and np.abs(q_on - q_ref).max() > 1e-2
    arm.step_scalar(1.5, -0.4, 0.2)   # a command: released, and 50 held periods again
    assert not arm.braked and all(arm.skel.getDof(i).getCoulombFriction() == 0.0 for i in range(3))
    assert arm.advance_held(50) == 50 and not arm.braked and arm.skel.getVelocities().any()


def _braking_arm(overrides, dq0):
    """An arm at q0 moving at dq0 whose drives' watchdog (1 ms) has just engaged the brakes."""
    sc = load_scenario("paper", ["arm.drive_timeout_ms=1", *overrides])
    arm = Arm(sc.arm, sc.h_s, "a")
    arm.step_scalar(*arm.skel.getGravityForces().tolist())   # a command that holds it
    arm.skel.setVelocities(np.asarray(dq0, float))
    arm.advance_held(1)   # the one held period
    return sc, arm


def test_the_brakes_stop_a_moving_joint_as_coulomb_friction_does():
    """The wrist turning at w with the shoulder and elbow braked, no gravity or damping: the
    brake's torque T decelerates its inertia I (M33, constant: the joints before it are
    held) at T/I, so it stops after I w / T and I w^2 / (2 T) rad, to within a step."""
    T = 0.5
    sc, arm = _braking_arm(["arm.gravity_mps2=0", "arm.disturbance_amplitude_nm=[0,0,0]",
                            "arm.joint_damping_nms_per_rad=0", f"arm.brake_torque_nm=[300,150,{T}]"],
                           (0.0, 0.0, 2.0))
    I = sc.arm.link_masses_kg[2] * sc.arm.link_lengths_m[2] ** 2 / 3   # a uniform rod about its end
    assert arm.skel.getMassMatrix()[2, 2] == pytest.approx(I)
    q_a, w = arm.skel.getPositions().copy(), float(arm.skel.getVelocities()[2])
    speeds = []
    for _ in range(300):
        arm.advance_held(1)
        speeds.append(float(arm.skel.getVelocities()[2]))
    assert arm.braked and arm.braked_periods == 1
    stop_steps = next(k for k, v in enumerate(speeds) if abs(v) < 1e-9) + 1
    assert abs(stop_steps - I * w / T / sc.h_s) <= 1.5
    moved = arm.skel.getPositions() - q_a
    assert abs(moved[2] - I * w ** 2 / (2 * T)) <= sc.h_s * w    # 0.1 rad, to within a step's motion
    assert np.abs(moved[:2]).max() < 1e-9                         # the shoulder and elbow held
    # the deceleration is the brake's T / I while it slides
    decel = -np.diff(speeds[:stop_steps - 1]) / sc.h_s
    np.testing.assert_allclose(decel, T / I, rtol=1e-6)


def test_the_brakes_hold_the_arm_against_gravity_and_a_brake_weaker_than_the_load_slips():
    """At rest under gravity the rated brakes (arm.brake_torque_nm) hold the arm for a second;
    a shoulder brake below the shoulder's gravity load lets the arm fall."""
    sc, arm = _braking_arm([], (0.0, 0.0, 0.0))
    load = np.abs(arm.skel.getGravityForces())
    assert (load < np.asarray(sc.arm.brake_torque_nm)).all()
    q_b, world_t = arm.skel.getPositions().copy(), arm.world.getTime()
    arm.advance_held(1000)
    assert arm.braked_periods == 1000 and arm.t_s == pytest.approx(1.002, abs=1e-9)
    assert np.abs(arm.skel.getPositions() - q_b).max() < 1e-6
    # once it holds, the rest is not integrated (the step resuming from a stall stays short)
    assert arm.world.getTime() - world_t < 10 * sc.h_s
    weak = [f"arm.brake_torque_nm=[{0.5 * load[0]:.3f},150,25]"]
    _, arm = _braking_arm(weak, (0.0, 0.0, 0.0))
    q_b, world_t = arm.skel.getPositions().copy(), arm.world.getTime()
    arm.advance_held(1000)
    assert np.abs(arm.skel.getPositions()[0] - q_b[0]) > 0.1
    assert arm.world.getTime() - world_t == pytest.approx(1.0)   # slipping: every step integrated


@pytest.mark.parametrize("timeout_ms", [250.0, 1e7])
def test_a_side_stalled_3_s_comes_back_braked_not_diverged(timeout_ms):
    """A 3 s stall of the slave: held torque for the drive timeout, brakes for the rest, and
    the side goes on without diverging. With the watchdog off (1e7 ms) the 3 s of held
    torque swing the elbow through radians and the side diverges on resuming."""
    sc, node = _loop("slave", [f"arm.drive_timeout_ms={timeout_ms}"])
    for _ in range(2000):
        node.step()
    arm = node.core.arm
    q = arm.skel.getPositions().copy()
    node.clock.inject_stall(3_000_000_000)
    node.step()
    missed = node.loop.timing.missed
    assert missed >= 2999
    if timeout_ms > 1e6:
        assert node.braked_steps == 0
        for _ in range(1000):
            node.step()
        assert node.divergences == 1
        return
    assert node.braked_steps == missed - 250
    q_braked = arm.skel.getPositions().copy()
    assert np.abs(q_braked - q).max() < 0.05    # 250 ms of held torque, then at rest
    # the observer took the hand at rest where the brakes stopped it (the step's update since)
    chi_hat = node.core.observer.z[0]
    assert np.linalg.norm(chi_hat[:2] - node.last_record.chi[:2]) < 0.01
    for _ in range(1000):
        node.step()
    assert node.divergences == 0 and not arm.braked
    s = node.summary()
    assert s["braked_steps"] == missed - 250 and abs(s["sim_time_s"] - s["wall_time_s"]) < sc.h_s

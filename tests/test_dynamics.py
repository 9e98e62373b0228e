"""The DART arm against the analytic 3-link model (M, g, C q'), and its kinematics."""
import numpy as np
import pytest

from common.plant.arm import Arm, planar3_kinematics
from common.plant.config import ArmConfig
from common.plant.dynamics import PlanarArmModel

RNG = np.random.default_rng(7)
CONFIGS = [(RNG.uniform(-np.pi, np.pi, 3), RNG.uniform(-2, 2, 3)) for _ in range(8)]


def closed_form_mass_matrix(q, l, m):
    """Textbook M(q) of a planar 3R arm of uniform rods, written out term by term."""
    l1, l2, l3 = l
    m1, m2, m3 = m
    c2, c3, c23 = np.cos(q[1]), np.cos(q[2]), np.cos(q[1] + q[2])
    I1, I2, I3 = m1 * l1**2 / 12, m2 * l2**2 / 12, m3 * l3**2 / 12
    a1, a2, a3 = l1 / 2, l2 / 2, l3 / 2
    M33 = I3 + m3 * a3**2
    M23 = M33 + m3 * l2 * a3 * c3
    M22 = I2 + m2 * a2**2 + I3 + m3 * (l2**2 + a3**2 + 2 * l2 * a3 * c3)
    M13 = M23 + m3 * l1 * a3 * c23
    M12 = M22 + m2 * l1 * a2 * c2 + m3 * (l1 * l2 * c2 + l1 * a3 * c23)
    M11 = (I1 + m1 * a1**2 + I2 + m2 * (l1**2 + a2**2 + 2 * l1 * a2 * c2)
           + I3 + m3 * (l1**2 + l2**2 + a3**2 + 2 * l1 * l2 * c2 + 2 * l1 * a3 * c23 + 2 * l2 * a3 * c3))
    return np.array([[M11, M12, M13], [M12, M22, M23], [M13, M23, M33]])


@pytest.fixture(scope="module")
def arm():
    return Arm(ArmConfig(), 1e-3)


@pytest.mark.parametrize("q,dq", CONFIGS)
def test_dart_matches_analytic_model(arm, q, dq):
    cfg = arm.cfg
    model = PlanarArmModel(cfg.link_lengths_m, cfg.link_masses_kg, cfg.gravity_mps2)
    sk = arm.skel
    sk.setPositions(q)
    sk.setVelocities(dq)
    np.testing.assert_allclose(sk.getMassMatrix(), model.mass_matrix(q), atol=1e-12)
    np.testing.assert_allclose(sk.getMassMatrix(), closed_form_mass_matrix(q, cfg.link_lengths_m,
                                                                            cfg.link_masses_kg), atol=1e-12)
    np.testing.assert_allclose(sk.getGravityForces(), model.gravity_forces(q), atol=1e-11)
    np.testing.assert_allclose(sk.getCoriolisForces(), model.coriolis_forces(q, dq), atol=1e-11)


@pytest.mark.parametrize("q,dq", CONFIGS)
def test_nominal_dynamics_is_the_analytic_model_with_scaled_masses(arm, q, dq):
    # the controller's fast path reads k M, k C dq, k g off the plant's skeleton
    cfg = arm.cfg
    k = cfg.nominal_mass_factor
    assert k != 1.0
    nominal = PlanarArmModel(cfg.link_lengths_m, tuple(k * m for m in cfg.link_masses_kg), cfg.gravity_mps2)
    arm.skel.setPositions(q)
    arm.skel.setVelocities(dq)
    M, Cdq, g = arm.nominal_dynamics_scalar(gravity=True)
    np.testing.assert_allclose(np.reshape(M, (3, 3)), nominal.mass_matrix(q), atol=1e-12)
    np.testing.assert_allclose(Cdq, nominal.coriolis_forces(q, dq), atol=1e-11)
    np.testing.assert_allclose(g, nominal.gravity_forces(q), atol=1e-11)
    for a, b in zip((np.reshape(M, (3, 3)), Cdq, g), arm.nominal_dynamics(q, dq)):  # the nominal skeleton
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-14)
    assert arm.nominal_dynamics_scalar(gravity=False)[2] is None


@pytest.mark.parametrize("q,dq", CONFIGS)
def test_coriolis_from_lagrangian(q, dq):
    """C(q, q') q' = M'(q) q' - 1/2 d/dq (q'^T M q'), by central differences."""
    model = PlanarArmModel((2.05, 2.05, 0.5), (1.0, 1.0, 0.3))
    eps = 1e-6
    Mdot = (model.mass_matrix(q + eps * dq) - model.mass_matrix(q - eps * dq)) / (2 * eps)
    grad = np.array([(dq @ model.mass_matrix(q + eps * e) @ dq - dq @ model.mass_matrix(q - eps * e) @ dq)
                     / (2 * eps) for e in np.eye(3)])
    np.testing.assert_allclose(model.coriolis_forces(q, dq), Mdot @ dq - 0.5 * grad, atol=1e-7)


@pytest.mark.parametrize("q,dq", CONFIGS)
def test_kinematics_101(q, dq):
    l = np.array([2.05, 2.05, 0.5])
    chi, J, J_dot = planar3_kinematics(l, q, dq)
    a = np.cumsum(q)
    np.testing.assert_allclose(chi, [l @ np.cos(a), l @ np.sin(a), a[2]], atol=1e-14)
    eps = 1e-6
    Jn = np.array([(planar3_kinematics(l, q + eps * e, dq)[0] - planar3_kinematics(l, q - eps * e, dq)[0])
                   / (2 * eps) for e in np.eye(3)]).T
    np.testing.assert_allclose(J, Jn, atol=1e-8)
    Jd = (planar3_kinematics(l, q + eps * dq, dq)[1] - planar3_kinematics(l, q - eps * dq, dq)[1]) / (2 * eps)
    np.testing.assert_allclose(J_dot, Jd, atol=1e-7)


def test_start_pose_is_well_conditioned():
    arm = Arm(ArmConfig(), 1e-3)
    st = arm.state()
    assert np.hypot(*st.chi[:2]) == pytest.approx(4.31, abs=0.01)
    assert np.linalg.cond(st.J) == pytest.approx(12.1, abs=0.2)


def test_step_holds_torque_and_integrates_semi_implicit():
    """With gravity off and no damping, one step from rest under torque tau gives
    dq = h M^-1 tau and q = q0 + h dq (semi-implicit Euler)."""
    cfg = ArmConfig(gravity_mps2=0.0, joint_damping_nms_per_rad=0.0, disturbance_amplitude_nm=(0, 0, 0))
    h = 1e-3
    arm = Arm(cfg, h)
    q0 = arm.skel.getPositions().copy()
    tau = np.array([1.0, -0.5, 0.2])
    M = arm.skel.getMassMatrix()
    arm.step(tau)
    dq = np.linalg.solve(M, tau) * h
    np.testing.assert_allclose(arm.skel.getVelocities(), dq, rtol=1e-9)
    np.testing.assert_allclose(arm.skel.getPositions(), q0 + h * dq, rtol=1e-9)

"""AESO (13)-(17): Riccati fixed points, error-dynamics spectra, the stability check,
and the paper's claim that the per-state theta is far quieter than a constant one."""
import numpy as np
import pytest
import scipy.linalg as sl

from common.control.config import ObserverConfig
from common.control.observer import (
    AESO,
    adaptive_theta,
    error_dynamics,
    extended_matrices,
    gain_schedule,
    process_noise,
    spectral_radius,
)
from common.errors import ConfigError

H = 1e-3


def steady(cfg):
    gains, P, converged = gain_schedule(cfg, H)
    assert converged
    return gains[-1], P


def test_theta_from_36():
    theta = adaptive_theta(ObserverConfig(), H)
    # theta_k = sqrt(Q_kk / P0_kk): (h^2 0.1 / 0.005, h 0.1 / 0.05, 0.1 / 0.04)
    np.testing.assert_allclose(theta, [2e-5, 2e-3, 2.5], rtol=1e-12)


@pytest.mark.parametrize("form,theta", [("kalman", 0.0), ("constant", 2.5), ("constant", 0.1)])
def test_riccati_fixed_point_matches_scipy_dare(form, theta):
    """With a scalar theta, T = (1+theta) P satisfies the DARE of the filter with
    A' = sqrt(1+theta) A~, Q' = (1+theta)(1+1/theta) Q (Q' = Q for theta = 0)."""
    cfg = ObserverConfig(form=form, constant_theta=theta)
    L, P = steady(cfg)
    A, _, C = extended_matrices(H)
    Q = process_noise(cfg, H)
    k = 1.0 + theta
    Qp = Q if theta == 0 else k * (1 + 1 / theta) * Q
    T_dare = sl.solve_discrete_are((np.sqrt(k) * A).T, C[:, None], Qp, np.array([[cfg.measurement_std_m**2]]))
    # the recursion's T is taken before the update: T = (1+theta) P
    np.testing.assert_allclose(k * P, T_dare, rtol=1e-6)
    L_dare = A @ T_dare @ C / (C @ T_dare @ C + cfg.measurement_std_m**2)
    np.testing.assert_allclose(L, L_dare, rtol=1e-6)


def test_symmetric_form_fixed_point_matches_dare():
    """T = S P S, S = (I+theta)^1/2: T solves the DARE with A' = S A~, Q' = S (I+theta^-1) Q S."""
    cfg = ObserverConfig(form="symmetric", allow_unstable=True)
    L, P = steady(cfg)
    A, _, C = extended_matrices(H)
    theta = adaptive_theta(cfg, H)
    S = np.diag(np.sqrt(1 + theta))
    Qp = S @ np.diag(1 + 1 / theta) @ process_noise(cfg, H) @ S
    T = sl.solve_discrete_are((S @ A).T, C[:, None], Qp, np.array([[cfg.measurement_std_m**2]]))
    np.testing.assert_allclose(S @ P @ S, T, rtol=1e-5)


def test_default_error_dynamics_stable_and_printed_unstable():
    L, _ = steady(ObserverConfig())                       # right: P (I + theta)
    assert spectral_radius(error_dynamics(L, H)) < 1
    assert spectral_radius(error_dynamics(L, H)) == pytest.approx(0.975, abs=0.002)
    L, _ = steady(ObserverConfig(form="printed", allow_unstable=True))
    assert spectral_radius(error_dynamics(L, H)) == pytest.approx(1.30, abs=0.01)


def test_printed_form_refused_unless_overridden():
    with pytest.raises(ConfigError) as e:
        AESO(ObserverConfig(form="printed"), H)
    assert e.value.field == "observer.form" and "spectral radius 1.30" in str(e.value)
    assert AESO(ObserverConfig(form="printed", allow_unstable=True), H).spectral_radius > 1


def test_printed_form_makes_P_non_symmetric():
    _, P = steady(ObserverConfig(form="printed", allow_unstable=True))
    assert np.max(np.abs(P - P.T)) > 1e-3 * np.max(np.abs(P))


def noise_std(cfg):
    """Stationary std of the estimate per unit measurement noise: e = F e + L n."""
    L, _ = steady(cfg)
    F = error_dynamics(L, H)
    return np.sqrt(np.diag(sl.solve_discrete_lyapunov(F, np.outer(L, L))))


def test_adaptive_theta_is_far_quieter_than_constant_theta():
    """The paper's claim: per-state theta vs a constant theta equal to its largest entry.
    Required: at least 10x lower disturbance-estimate noise (measured: ~640x)."""
    adaptive = noise_std(ObserverConfig())
    constant = noise_std(ObserverConfig(form="constant", constant_theta=2.5))
    assert constant[2] / adaptive[2] > 10
    assert constant[2] / adaptive[2] > 500


def test_observer_tracks_a_constant_disturbance():
    """Noise-free plant chi'' = v + Theta with constant Theta: the estimate converges."""
    obs = AESO(ObserverConfig(), H)
    A, B, _ = extended_matrices(H)
    z = np.zeros((3, 3))
    z[2] = [1.5, -2.0, 0.3]   # Theta per axis
    rng = np.random.default_rng(0)
    for _ in range(3000):
        v = rng.normal(0, 1, 3)
        obs.step(z[0].copy(), v)
        z = A @ z + np.outer(B, v)
    np.testing.assert_allclose(obs.theta_hat, [1.5, -2.0, 0.3], atol=1e-3)
    np.testing.assert_allclose(obs.chi_hat, z[0], atol=1e-6)


def test_gains_converge_in_a_few_hundred_steps():
    gains, _, converged = gain_schedule(ObserverConfig(), H)
    assert converged and 100 < len(gains) < 2000


@pytest.mark.parametrize("form,radius", [("right", 0.965), ("constant", 0.286), ("kalman", 0.974),
                                         ("printed", 2.62), ("symmetric", 1.07)])
def test_17_read_with_a_factor_9_leaves_three_forms_stable(form, radius):
    """Reading the "3n" of (17) as a factor (Q = 9 diag(h^4, h^2, 1) Q-bar) is the same as a
    process_std three times the paper's, theta (36) following Q. That reading is not what
    makes the printed method unstable: right, constant and kalman stay stable under it (so
    the code reads "3n" as the matrix size for consistency of dimensions, not for stability)."""
    cfg = ObserverConfig(form=form, process_std=3 * ObserverConfig().process_std, allow_unstable=True)
    np.testing.assert_allclose(process_noise(cfg, H), 9 * process_noise(ObserverConfig(), H), rtol=1e-12)
    L, _ = steady(cfg)
    r = spectral_radius(error_dynamics(L, H))
    assert r == pytest.approx(radius, abs=0.005)
    assert (r < 1) == (form in ("right", "constant", "kalman"))

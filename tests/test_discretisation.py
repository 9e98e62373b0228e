"""(8) and (13) are exact: expm of the continuous double / triple integrator."""
import numpy as np
import pytest
from scipy.linalg import expm

from common.control.observer import extended_matrices


def zoh(A, B, h):
    """Zero-order-hold discretisation via the augmented matrix exponential."""
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E = expm(M * h)
    return E[:n, :n], E[:n, n:]


@pytest.mark.parametrize("h", [1e-3, 2e-3, 0.05])
def test_extended_matrices_are_exact_zoh(h):
    # one axis of (13): Z = [chi, chi_dot, Theta], chi_ddot = v + Theta
    A = np.array([[0, 1, 0], [0, 0, 1], [0, 0, 0]], float)
    B = np.array([[0], [1], [0]], float)
    Ad, Bd = zoh(A, B, h)
    At, Bt, C = extended_matrices(h)
    np.testing.assert_allclose(At, Ad, rtol=0, atol=1e-15)
    np.testing.assert_allclose(Bt, Bd[:, 0], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(C, [1, 0, 0])


@pytest.mark.parametrize("h", [1e-3, 0.01])
def test_bar_matrices_of_8_are_exact_zoh(h):
    # (8): A-bar = [[I, hI], [0, I]], B-bar = [h^2/2 I; hI] with n = 3 (block form)
    n = 3
    A = np.block([[np.zeros((n, n)), np.eye(n)], [np.zeros((n, n)), np.zeros((n, n))]])
    B = np.vstack([np.zeros((n, n)), np.eye(n)])
    Ad, Bd = zoh(A, B, h)
    A_bar = np.block([[np.eye(n), h * np.eye(n)], [np.zeros((n, n)), np.eye(n)]])
    B_bar = np.vstack([h**2 / 2 * np.eye(n), h * np.eye(n)])
    np.testing.assert_allclose(Ad, A_bar, atol=1e-15)
    np.testing.assert_allclose(Bd, B_bar, atol=1e-15)
    # and the DSMC's diagonal Lambda B-bar uses exactly these blocks
    from common.control.config import DSMCConfig
    from common.control.sliding_mode import DSMC
    c = DSMCConfig()
    ctrl = DSMC(c, h)
    Lam = np.hstack([np.diag(c.lambda1), np.diag(c.lambda2)])
    np.testing.assert_allclose(np.diag(Lam @ B_bar), ctrl.lambda_b, rtol=1e-14)

"""Adaptive extended state observer, AESO (13)-(17), and its variants.

Extended state Z = [chi; chi_dot; Theta]. Every block of (13) is I_3-structured
and theta is per state type, so the 9-state filter is three identical 3-state
filters, one per task axis: we keep Z as a 3 x 3 array (rows: position,
velocity, disturbance; columns: axes) and one 3-vector gain L_j.

The gain recursion (15)-(16) does not depend on data: the gains are computed
at construction until they converge, then held.
"""
from __future__ import annotations

import numpy as np

from common.control.config import ObserverConfig
from common.errors import ConfigError
from common.jit import kernel


def extended_matrices(h_s: float):
    """A~, B~, C of (13) for one axis (exact: expm of the continuous triple integrator).

    Parameters
    ----------
    h_s : float
        Sampling period h (s).

    Returns
    -------
    A : ndarray, shape (3, 3)
        State transition A~ of (position, velocity, disturbance).
    B : ndarray, shape (3,)
        Input vector B~ of the acceleration input v.
    C : ndarray, shape (3,)
        Output vector C: the position is measured.
    """
    A = np.array([[1.0, h_s, h_s**2 / 2], [0.0, 1.0, h_s], [0.0, 0.0, 1.0]])
    B = np.array([h_s**2 / 2, h_s, 0.0])
    C = np.array([1.0, 0.0, 0.0])
    return A, B, C


def process_noise(cfg: ObserverConfig, h_s: float) -> np.ndarray:
    """Q = diag(h^4 Q-bar, h^2 Q-bar, Q-bar) (17), per axis.

    Parameters
    ----------
    cfg : ObserverConfig
        Observer settings; ``cfg.process_std`` is q of Q-bar = q^2.
    h_s : float
        Sampling period h (s).

    Returns
    -------
    ndarray, shape (3, 3)
        The diagonal process noise covariance Q of one axis.
    """
    q2 = cfg.process_std**2
    return np.diag([h_s**4 * q2, h_s**2 * q2, q2])


def adaptive_theta(cfg: ObserverConfig, h_s: float) -> np.ndarray:
    """theta_k = sqrt(Q_kk / P0_kk) (36), per state type.

    Parameters
    ----------
    cfg : ObserverConfig
        Observer settings: ``form``, and ``process_std`` and ``p0_std`` for (36);
        ``constant`` uses ``constant_theta``, ``kalman`` theta = 0.
    h_s : float
        Sampling period h (s).

    Returns
    -------
    ndarray, shape (3,)
        theta for the position, velocity and disturbance states (dimensionless).
    """
    if cfg.form == "constant":
        return np.full(3, cfg.constant_theta)
    if cfg.form == "kalman":
        return np.zeros(3)
    return np.sqrt(np.diag(process_noise(cfg, h_s)) / np.asarray(cfg.p0_std) ** 2)


def _inflate(form: str, P: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """T_j in (15)-(16) for each form."""
    if form == "printed":            # (I + theta) P, as printed
        return (1.0 + theta)[:, None] * P
    if form == "right":              # P (I + theta)
        return P * (1.0 + theta)[None, :]
    if form == "symmetric":          # (I + theta)^1/2 P (I + theta)^1/2
        s = np.sqrt(1.0 + theta)
        return s[:, None] * P * s[None, :]
    return (1.0 + theta[0]) * P      # constant, kalman: scalar theta


def gain_schedule(cfg: ObserverConfig, h_s: float, max_steps: int = 20000, tol: float = 1e-12):
    """Run (15)-(16) from P0 until the gain converges.

    Parameters
    ----------
    cfg : ObserverConfig
        Observer settings (``form``, R-bar, Q-bar, P0).
    h_s : float
        Sampling period h (s).
    max_steps : int, optional
        Most steps of the recursion.
    tol : float, optional
        Converged when no gain entry moves more than ``tol`` times the largest entry
        (at least 1) from one step to the next.

    Returns
    -------
    gains : ndarray, shape (N, 3)
        L_j for j = 0 .. N-1, one row per step; the last row is L_inf.
    P_final : ndarray, shape (3, 3)
        P after the last step.
    converged : bool
        False when ``max_steps`` ran out or P diverged (non-finite or above 1e12).
    """
    A, _, C = extended_matrices(h_s)
    Q = process_noise(cfg, h_s)
    theta = adaptive_theta(cfg, h_s)
    with np.errstate(divide="ignore"):
        q_gain = np.where(theta > 0, 1.0 + 1.0 / np.where(theta > 0, theta, 1.0), 1.0)
    Qj = np.diag(q_gain) @ Q                     # (I + theta^-1) Q; plain Q for theta = 0
    R = cfg.measurement_std_m**2
    P = np.diag(np.asarray(cfg.p0_std) ** 2)
    gains = []
    converged = False
    for _ in range(max_steps):
        T = _inflate(cfg.form, P, theta)
        L = A @ T @ C / (C @ T @ C + R)          # (15)
        F = A - np.outer(L, C)
        P = F @ T @ F.T + R * np.outer(L, L) + Qj  # (16)
        if gains and np.max(np.abs(L - gains[-1])) <= tol * max(1.0, np.max(np.abs(L))):
            converged = True
            gains.append(L)
            break
        gains.append(L)
        if not np.all(np.isfinite(P)) or np.max(np.abs(P)) > 1e12:
            break
    return np.array(gains), P, converged


def error_dynamics(L: np.ndarray, h_s: float) -> np.ndarray:
    """A~ - L C^T: the observer error e(j+1) = (A~ - L C^T) e(j) for constant Theta.

    Parameters
    ----------
    L : ndarray, shape (3,)
        Observer gain of one axis.
    h_s : float
        Sampling period h (s).

    Returns
    -------
    ndarray, shape (3, 3)
        The error dynamics matrix.
    """
    A, _, C = extended_matrices(h_s)
    return A - np.outer(L, C)


def spectral_radius(M: np.ndarray) -> float:
    """The largest eigenvalue modulus of a square matrix.

    Parameters
    ----------
    M : ndarray, shape (n, n)
        The matrix.

    Returns
    -------
    float
        max |eig(M)|; below 1 means the discrete dynamics M are stable.
    """
    return float(np.max(np.abs(np.linalg.eigvals(M))))


class AESO:
    """step(y, v) with y the measured task position and v = H u + f (+ H F_h when
    measured): Z^(j+1) = A~ Z^ + B~ v + L_j (Y - Z^_1) (13).

    The gain schedule (15)-(16) is computed at construction.

    Parameters
    ----------
    cfg : ObserverConfig
        Observer settings.
    h_s : float
        Sampling period h (s).

    Raises
    ------
    ConfigError
        When the error dynamics with L_inf have spectral radius >= 1 and
        ``cfg.allow_unstable`` is not set.
    """

    def __init__(self, cfg: ObserverConfig, h_s: float):
        self.cfg = cfg
        self.h_s = h_s
        self.gains, self.P_final, self.converged = gain_schedule(cfg, h_s)
        self.L_inf = self.gains[-1]
        self.spectral_radius = (spectral_radius(error_dynamics(self.L_inf, h_s))
                                if np.all(np.isfinite(self.L_inf)) else float("inf"))
        if not self.spectral_radius < 1.0 and not cfg.allow_unstable:
            raise ConfigError(
                "observer.form",
                f"'{cfg.form}' gives observer error dynamics with spectral radius "
                f"{self.spectral_radius:.3f} >= 1 (unstable); set observer.allow_unstable=true to run it anyway")
        A, B, _ = extended_matrices(h_s)
        # (A~_01, A~_02, B~_0, B~_1): the entries of (13) that are neither 0 nor 1
        self._consts = np.array([A[0, 1], A[0, 2], B[0], B[1]])
        # the schedule, C-contiguous for the kernel; its last row is L_inf
        self._gain_rows = np.ascontiguousarray(self.gains, dtype=float)
        # Z^ row-major: chi^ (3), chi_dot^ (3), Theta^ (3)
        self._z = np.zeros(9)
        self.j = 0
        self._started = False

    def reset(self) -> None:
        """Back to the state before the first step: Z^ = 0, j = 0, not initialised."""
        self._z[:] = 0.0  # in place: a side's step kernel holds this array
        self.j = 0
        self._started = False

    @property
    def z(self) -> np.ndarray:
        """Z^ as a 3 x 3 array (rows: position, velocity, disturbance; a copy)."""
        return self._z.reshape(3, 3).copy()

    @property
    def chi_hat(self) -> np.ndarray:
        """chi^, the estimated task position (3,): x, y (m), orientation (rad); a copy."""
        return self._z[0:3].copy()

    @property
    def chi_dot_hat(self) -> np.ndarray:
        """chi_dot^, the estimated task velocity (3,): m/s, m/s, rad/s; a copy."""
        return self._z[3:6].copy()

    @property
    def theta_hat(self) -> np.ndarray:
        """Theta^, the estimated lumped disturbance (3,), an acceleration as v; a copy."""
        return self._z[6:9].copy()

    def estimate(self) -> tuple:
        """The current estimate as plain floats.

        Returns
        -------
        x_hat : tuple of 6 float
            (chi^, chi_dot^): task position (m, m, rad) and velocity (m/s, m/s, rad/s).
        theta_hat : tuple of 3 float
            Theta^, the lumped disturbance (m/s^2, m/s^2, rad/s^2).
        """
        z = self._z.tolist()
        return tuple(z[0:6]), tuple(z[6:9])

    def initialise(self, y) -> None:
        """(14): Z^_1(0) = Y(0), the rest 0.

        Parameters
        ----------
        y : sequence of 3 float
            The first measured task position Y(0) (m, m, rad).
        """
        y0, y1, y2 = (float(x) for x in y)
        self._z[:] = (y0, y1, y2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._started = True

    def step(self, y, v) -> None:
        """One step of (13); the first one initialises Z^ from ``y`` (14) before it.

        Parameters
        ----------
        y : sequence of 3 float
            Measured task position (m, m, rad).
        v : sequence of 3 float
            Input v = H u + f (+ H F_h), an acceleration (m/s^2, m/s^2, rad/s^2).
        """
        self.step_scalar(*(float(x) for x in y), *(float(x) for x in v))

    def step_scalar(self, y0: float, y1: float, y2: float, v0: float, v1: float, v2: float) -> None:
        """(13) with the measured position y and v = H u + f (+ H F_h), one float each.

        Parameters
        ----------
        y0, y1, y2 : float
            Measured task position (m, m, rad).
        v0, v1, v2 : float
            Input v (m/s^2, m/s^2, rad/s^2).
        """
        if not self._started:
            self.initialise((y0, y1, y2))
        aeso_update(self._z, self._gain_rows, self.j, self._consts, y0, y1, y2, v0, v1, v2)
        self.j += 1

    def brake(self, y, y_dot) -> None:
        """The arm held by its drives' brakes at position y, velocity y_dot (a real-time stall
        past the drive watchdog; the drives report both as they release the brakes: at rest
        once the brakes have stopped it): Z^_1 = y, Z^_2 = y_dot, the lumped disturbance
        estimate Z^_3 kept.

        Parameters
        ----------
        y : sequence of 3 float
            Task position the drives report (m, m, rad).
        y_dot : sequence of 3 float
            Task velocity the drives report (m/s, m/s, rad/s).
        """
        if self._started:
            self._z[0:3] = [float(x) for x in y]
            self._z[3:6] = [float(x) for x in y_dot]

    def predict(self, n: int, v) -> None:
        """Predict Z^ over n steps that had no update (a late real-time loop), with the input
        v = H u + f of the last step held, as the arm held its torque. The gain schedule's
        index stays: its gains have converged long before any real-time stall.

        Parameters
        ----------
        n : int
            Steps with no update (nothing happens for n <= 0).
        v : sequence of 3 float
            The held input v (m/s^2, m/s^2, rad/s^2).
        """
        if n > 0 and self._started:
            aeso_predict(self._z, self._consts, int(n), float(v[0]), float(v[1]), float(v[2]))


@kernel
def aeso_predict(z, consts, n, v0, v1, v2):
    """n steps of (13) without innovation, in place: Z^ <- A~ Z^ + B~ v with v held (the
    model's prediction over steps that had no measurement update).

    Parameters
    ----------
    z : ndarray, shape (9,)
        Z^ row-major (chi^, chi_dot^, Theta^), updated in place.
    consts : ndarray, shape (4,)
        (A~_01, A~_02, B~_0, B~_1) of (13).
    n : int
        Steps to predict.
    v0, v1, v2 : float
        The held input v (m/s^2, m/s^2, rad/s^2).

    Returns
    -------
    int
        ``n``.
    """
    a01 = consts[0]
    a02 = consts[1]
    b0 = consts[2]
    b1 = consts[3]
    for _ in range(n):
        for k in range(3):
            p, d, t = z[k], z[3 + k], z[6 + k]
            v = v0 if k == 0 else (v1 if k == 1 else v2)
            z[k] = p + a01 * d + a02 * t + b0 * v
            z[3 + k] = d + a01 * t + b1 * v
    return n


@kernel
def aeso_update(z, gain_rows, j, consts, y0, y1, y2, v0, v1, v2):
    """(13) in place on Z^ (9 floats, row-major), per axis k:
    Z1 += a01 Z2 + a02 Z3 + b0 v + L0 (y - Z1), Z2 += a01 Z3 + b1 v + L1 (y - Z1),
    Z3 += L2 (y - Z1), with L_j = gain_rows[j] (held at the last row, L_inf).

    Parameters
    ----------
    z : ndarray, shape (9,)
        Z^ row-major (chi^, chi_dot^, Theta^), updated in place.
    gain_rows : ndarray, shape (N, 3)
        The gain schedule, C-contiguous.
    j : int
        Step index into the schedule.
    consts : ndarray, shape (4,)
        (A~_01, A~_02, B~_0, B~_1) of (13).
    y0, y1, y2 : float
        Measured task position (m, m, rad).
    v0, v1, v2 : float
        Input v (m/s^2, m/s^2, rad/s^2).
    """
    r = min(j, gain_rows.shape[0] - 1)
    l0 = gain_rows[r, 0]
    l1 = gain_rows[r, 1]
    l2 = gain_rows[r, 2]
    a01 = consts[0]
    a02 = consts[1]
    b0 = consts[2]
    b1 = consts[3]
    p0, p1, p2, d0, d1, d2, t0, t1, t2 = z[0], z[1], z[2], z[3], z[4], z[5], z[6], z[7], z[8]
    i0, i1, i2 = y0 - p0, y1 - p1, y2 - p2
    z[0] = p0 + a01 * d0 + a02 * t0 + b0 * v0 + l0 * i0
    z[1] = p1 + a01 * d1 + a02 * t1 + b0 * v1 + l0 * i1
    z[2] = p2 + a01 * d2 + a02 * t2 + b0 * v2 + l0 * i2
    z[3] = d0 + a01 * t0 + b1 * v0 + l1 * i0
    z[4] = d1 + a01 * t1 + b1 * v1 + l1 * i1
    z[5] = d2 + a01 * t2 + b1 * v2 + l1 * i2
    z[6] = t0 + l2 * i0
    z[7] = t1 + l2 * i1
    z[8] = t2 + l2 * i2

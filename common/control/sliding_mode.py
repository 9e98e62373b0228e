"""Discrete sliding surface (54), reaching law (82)-(83), and control law (84)."""
from __future__ import annotations

from math import exp, tanh

import numpy as np

from common.control.config import DSMCConfig, OFF3
from common.control.law import C_F, C_J_INV, C_M, C_S, C_THETA_HAT, C_U, C_X_D, C_X_D_NEXT, C_X_HAT
from common.jit import kernel
from common.kinds import ControllerKind, Variant


class ReachingLaw:
    """s(j+1) = (1 - p h) Phi s - (lambda / Phi) tanh(s / sigma)   (82)
    Phi(s) = delta + (1 - delta) exp(-phi |s|^gamma)               (83)
    elementwise; ``sign`` replaces tanh(s / sigma) by sign(s).

    Parameters
    ----------
    cfg : DSMCConfig
        The side's law: p (1/s), lambda = ``reaching_gain``, delta, phi, gamma, sigma and
        ``reaching`` (``"tanh"`` or ``"sign"``).
    h_s : float
        Sampling period h (s).
    """

    def __init__(self, cfg: DSMCConfig, h_s: float):
        self.cfg = cfg
        self.h_s = h_s
        self.decay = 1.0 - cfg.p * h_s

    def index(self, s: np.ndarray) -> np.ndarray:
        """The index term Phi(s) of (83), elementwise.

        Parameters
        ----------
        s : ndarray, shape (3,)
            The sliding variable s(j) (54).

        Returns
        -------
        ndarray, shape (3,)
            Phi(s), in (delta, 1]: 1 at s = 0, towards delta far from the surface.
        """
        c = self.cfg
        return c.delta + (1.0 - c.delta) * np.exp(-c.phi * np.abs(s) ** c.gamma)

    def switching(self, s: np.ndarray) -> np.ndarray:
        """The switching term of (82): tanh(s / sigma), or sign(s) with ``reaching = "sign"``.

        Parameters
        ----------
        s : ndarray, shape (3,)
            The sliding variable s(j) (54).

        Returns
        -------
        ndarray, shape (3,)
            The switching term, in [-1, 1].
        """
        if self.cfg.reaching == "sign":
            return np.sign(s)
        return np.tanh(s / self.cfg.sigma)

    def step(self, s: np.ndarray) -> np.ndarray:
        """The reaching law's target s*(j+1) of (82).

        Parameters
        ----------
        s : ndarray, shape (3,)
            The sliding variable s(j) (54).

        Returns
        -------
        ndarray, shape (3,)
            s*(j+1), the sliding variable the law (84) steers to at the next step.
        """
        phi = self.index(s)
        return self.decay * phi * s - (self.cfg.reaching_gain / phi) * self.switching(s)


class DSMC:
    """Control law (84), per side:

    u = -(Lambda B H)^-1 (Lambda A X + Lambda B f - Lambda X_d(j+1) - s*(j+1)) - M_o Theta^
    with s*(j+1) the reaching law's target and (Lambda B H)^-1 = M_o (Lambda B)^-1
    (Lambda B is diagonal). Additions that make the loop sound, each off when 0:
    damping injection -B chi_dot and a first-order low-pass on the received
    reference, whose next value X_d(j+1) is then known causally.

    Parameters
    ----------
    cfg : DSMCConfig
        The side's law: Lambda = [diag(lambda1), diag(lambda2)] of (54), the reaching law
        (82)-(83), the damping B (N s/m, N s/m, N m s/rad) and the low-passes' cut-offs (Hz;
        0 = off).
    h_s : float
        Sampling period h (s).
    """

    def __init__(self, cfg: DSMCConfig, h_s: float):
        self.cfg = cfg
        self.h_s = h_s
        self.reaching_law = ReachingLaw(cfg, h_s)
        self.lambda1 = np.asarray(cfg.lambda1, dtype=float)
        self.lambda2 = np.asarray(cfg.lambda2, dtype=float)
        # Lambda B-bar = Lambda1 h^2/2 + Lambda2 h (diagonal)
        self.lambda_b = self.lambda1 * h_s**2 / 2 + self.lambda2 * h_s
        # Lambda A-bar X = Lambda1 chi + (Lambda1 h + Lambda2) chi_dot
        self.lambda_a2 = self.lambda1 * h_s + self.lambda2
        self.damping = np.asarray(cfg.damping, dtype=float)
        fc = cfg.reference_cutoff_hz
        self.ref_alpha = 1.0 - np.exp(-2 * np.pi * fc * h_s) if fc > 0 else None
        fv = cfg.velocity_cutoff_hz
        self.vel_alpha = 1.0 - np.exp(-2 * np.pi * fv * h_s) if fv > 0 else None
        fd = cfg.disturbance_cutoff_hz
        self.dist_alpha = 1.0 - np.exp(-2 * np.pi * fd * h_s) if fd > 0 else None
        # the law's constants for the kernel (P_* index them; a cut-off of 0 leaves its alpha 0, off)
        P = np.zeros(P_SIZE)
        P[P_L1:P_L1 + 3] = self.lambda1
        P[P_L2:P_L2 + 3] = self.lambda2
        P[P_LB:P_LB + 3] = self.lambda_b
        P[P_LA2:P_LA2 + 3] = self.lambda_a2
        P[P_DAMP:P_DAMP + 3] = self.damping
        P[P_REF_A] = self.ref_alpha or 0.0
        P[P_VEL_A] = self.vel_alpha or 0.0
        P[P_DIST_A] = self.dist_alpha or 0.0
        P[P_DECAY] = self.reaching_law.decay
        P[P_DELTA] = cfg.delta
        P[P_ONE_M_DELTA] = 1.0 - cfg.delta
        P[P_NEG_PHI] = -cfg.phi
        P[P_GAMMA] = cfg.gamma
        P[P_GAIN] = cfg.reaching_gain
        P[P_SIGMA] = cfg.sigma
        P[P_SIGN] = cfg.reaching == "sign"
        P[P_COMPENSATE] = bool(cfg.compensate_disturbance)
        P[P_HAS_DAMP] = bool(self.damping.any())
        self.params = P
        # filter states, s and s*(j+1) (S_* index them); reset in place, a side's kernel holds it
        self.state = np.zeros(S_SIZE)

    def reset(self) -> None:
        self.state[:] = 0.0

    @property
    def kernel(self):
        """The law's kernel for the side's step (``common.control.law``)."""
        return dsmc_law

    def _filter(self, start: int, flag: int, n: int):
        return self.state[start:start + n].copy() if self.state[flag] else None

    # views for telemetry and tests (copies)
    @property
    def s(self) -> np.ndarray:
        return self.state[S_S:S_S + 3].copy()

    @property
    def s_target(self) -> np.ndarray:
        return self.state[S_S_TARGET:S_S_TARGET + 3].copy()

    @property
    def x_ref(self):
        """The low-passed reference (6), or None before the first step or with no filter."""
        return self._filter(S_X_REF, S_HAS_X_REF, 6)

    @property
    def v_f(self):
        """The low-passed own velocity (3), or None."""
        return self._filter(S_V_F, S_HAS_V_F, 3)

    @property
    def theta_comp(self):
        """The low-passed Theta^ the law compensates (3), or None."""
        return self._filter(S_THETA_COMP, S_HAS_THETA_COMP, 3)

    def sliding_variable(self, x: np.ndarray, x_d: np.ndarray) -> np.ndarray:
        """s = Lambda e, e = X - X_d (54).

        Parameters
        ----------
        x : array_like, shape (6,)
            The side's state X = (chi, chi_dot) (m, m, rad; m/s, m/s, rad/s).
        x_d : array_like, shape (6,)
            The reference X_d, as ``x``.

        Returns
        -------
        ndarray, shape (3,)
            s = lambda1 e_chi + lambda2 e_chi_dot, per task axis.
        """
        e = np.asarray(x) - np.asarray(x_d)
        return self.lambda1 * e[:3] + self.lambda2 * e[3:]

    def step(self, x: np.ndarray, x_d: np.ndarray, x_d_next: np.ndarray, M_o: np.ndarray,
             f: np.ndarray, theta_hat: np.ndarray) -> np.ndarray:
        """The law with the task inertia M_o given as a 3 x 3 array.

        Parameters
        ----------
        x : array_like, shape (6,)
            The side's estimate X^ = (chi^, chi_dot^) at j (m, m, rad; m/s, m/s, rad/s).
        x_d, x_d_next : array_like, shape (6,)
            The received reference X_d at j and j + 1, as ``x``.
        M_o : array_like, shape (3, 3)
            The nominal task inertia J^-T M J^-1 (kg, kg, kg m^2 on the diagonal).
        f : array_like, shape (3,)
            The nominal task drift J' q' - J M^-1 C q' of (5)-(7) (m/s^2, m/s^2, rad/s^2).
        theta_hat : array_like, shape (3,)
            The observer's lumped disturbance estimate Theta^ (m/s^2, m/s^2, rad/s^2).

        Returns
        -------
        ndarray, shape (3,)
            The task force u (N, N, N m), before the actuator limits. The law's state (its
            filters, s and s*(j+1)) is updated.
        """
        w0, w1, w2, xd0, xd1, xd2 = dsmc_w(self.params, self.state, _floats(x), _floats(x_d),
                                           _floats(x_d_next), _floats(f), _floats(theta_hat))
        m = np.asarray(M_o, dtype=float).ravel().tolist()
        u0, u1, u2 = -(m[0] * w0 + m[1] * w1 + m[2] * w2), -(m[3] * w0 + m[4] * w1 + m[5] * w2), \
            -(m[6] * w0 + m[7] * w1 + m[8] * w2)
        if self.params[P_HAS_DAMP]:
            d = self.damping
            u0, u1, u2 = u0 - d[0] * xd0, u1 - d[1] * xd1, u2 - d[2] * xd2
        return np.array([u0, u1, u2])

    def step_scalar(self, x, x_d, x_d_next, J_inv, M, f, theta_hat) -> tuple:
        """The law on floats (x, x_d, x_d_next: 6; f, theta_hat: 3; J^-1 and the joint-space
        M row-major, 9). Returns u (3 floats).

        Parameters
        ----------
        x : sequence of 6 float
            The side's estimate X^ = (chi^, chi_dot^) at j (m, m, rad; m/s, m/s, rad/s).
        x_d, x_d_next : sequence of 6 float
            The received reference X_d at j and j + 1, as ``x``.
        J_inv : sequence of 9 float
            The inverse task Jacobian J^-1, row-major.
        M : sequence of 9 float
            The nominal joint mass matrix, row-major (kg m^2).
        f : sequence of 3 float
            The nominal task drift J' q' - J M^-1 C q' of (5)-(7) (m/s^2, m/s^2, rad/s^2).
        theta_hat : sequence of 3 float
            The observer's lumped disturbance estimate Theta^ (m/s^2, m/s^2, rad/s^2).

        Returns
        -------
        tuple of 3 float
            The task force u (N, N, N m), before the actuator limits.
        """
        return dsmc_force(self.params, self.state, _floats(x), _floats(x_d), _floats(x_d_next),
                          _floats(J_inv), _floats(M), _floats(f), _floats(theta_hat))


# DSMC.params: Lambda1, Lambda2, Lambda B-bar, Lambda1 h + Lambda2, damping (3 each), then scalars
P_L1, P_L2, P_LB, P_LA2, P_DAMP = 0, 3, 6, 9, 12
(P_REF_A, P_VEL_A, P_DIST_A, P_DECAY, P_DELTA, P_ONE_M_DELTA, P_NEG_PHI, P_GAMMA, P_GAIN, P_SIGMA,
 P_SIGN, P_COMPENSATE, P_HAS_DAMP) = range(15, 28)
P_SIZE = 28
# DSMC.state: low-passed reference (6), own velocity (3) and Theta^ (3); s, s*(j+1); "has" flags
S_X_REF, S_V_F, S_THETA_COMP, S_S, S_S_TARGET = 0, 6, 9, 12, 15
S_HAS_X_REF, S_HAS_V_F, S_HAS_THETA_COMP = 18, 19, 20
S_SIZE = 21


@kernel
def _sign(x):
    return 1.0 if x > 0 else (-1.0 if x < 0 else (0.0 if x == 0 else x))


@kernel
def dsmc_reference(P, S, x_d, x_d_next):
    """(X_d(j), X_d(j+1)) the law tracks: as received, or low-passed (6 floats each).

    Parameters
    ----------
    P : ndarray, shape (P_SIZE,)
        The law's parameters, float64, indexed by the ``P_*`` constants (``DSMC.params``).
    S : ndarray, shape (S_SIZE,)
        The law's state, float64, indexed by the ``S_*`` constants (``DSMC.state``); updated
        in place.
    x_d, x_d_next : tuple of 6 float
        The received reference X_d at j and j + 1 (m, m, rad; m/s, m/s, rad/s).

    Returns
    -------
    ref : tuple of 6 float
        X_d(j) the law tracks: ``x_d``, or the low-pass's previous output (``x_d`` on the
        first step).
    ref_next : tuple of 6 float
        X_d(j+1): ``x_d_next``, or the low-pass's new output (stored in ``S``).
    """
    a = P[P_REF_A]
    if a == 0.0:
        return x_d, x_d_next
    if S[S_HAS_X_REF]:
        r = (S[S_X_REF], S[S_X_REF + 1], S[S_X_REF + 2], S[S_X_REF + 3], S[S_X_REF + 4], S[S_X_REF + 5])
    else:
        r = x_d
    r0, r1, r2, r3, r4, r5 = r
    d0, d1, d2, d3, d4, d5 = x_d
    new = (r0 + a * (d0 - r0), r1 + a * (d1 - r1), r2 + a * (d2 - r2),
           r3 + a * (d3 - r3), r4 + a * (d4 - r4), r5 + a * (d5 - r5))
    for k in range(6):
        S[S_X_REF + k] = new[k]
    S[S_HAS_X_REF] = 1.0
    return r, new


@kernel
def dsmc_w(P, S, x, x_d, x_d_next, f, theta_hat):
    """w with u = -M_o w (84), and the velocity the damping acts on.

    Also writes s (54) and s*(j+1) (82)-(83) and the filters' states into ``S``.

    Parameters
    ----------
    P : ndarray, shape (P_SIZE,)
        The law's parameters, float64, indexed by the ``P_*`` constants (``DSMC.params``).
    S : ndarray, shape (S_SIZE,)
        The law's state, float64, indexed by the ``S_*`` constants (``DSMC.state``); updated
        in place.
    x : tuple of 6 float
        The side's estimate X^ = (chi^, chi_dot^) at j (m, m, rad; m/s, m/s, rad/s).
    x_d, x_d_next : tuple of 6 float
        The received reference X_d at j and j + 1 (m, m, rad; m/s, m/s, rad/s).
    f : tuple of 3 float
        The nominal task drift J' q' - J M^-1 C q' of (5)-(7) (m/s^2, m/s^2, rad/s^2).
    theta_hat : tuple of 3 float
        The observer's lumped disturbance estimate Theta^ (m/s^2, m/s^2, rad/s^2).

    Returns
    -------
    w0, w1, w2 : float
        w, an acceleration (m/s^2, m/s^2, rad/s^2): u = -M_o w before the damping.
    xd0, xd1, xd2 : float
        The own velocity chi_dot^ the surface and the damping use, low-passed when
        ``velocity_cutoff_hz`` > 0 (m/s, m/s, rad/s).
    """
    ref, ref_next = dsmc_reference(P, S, x_d, x_d_next)
    x0, x1, x2, xd0, xd1, xd2 = x
    va = P[P_VEL_A]
    if va != 0.0:
        # low-passed own velocity: the observer's velocity is the noisiest input
        if S[S_HAS_V_F]:
            vf0, vf1, vf2 = S[S_V_F], S[S_V_F + 1], S[S_V_F + 2]
        else:
            vf0, vf1, vf2 = xd0, xd1, xd2
        xd0 = vf0 + va * (xd0 - vf0)
        xd1 = vf1 + va * (xd1 - vf1)
        xd2 = vf2 + va * (xd2 - vf2)
        S[S_V_F], S[S_V_F + 1], S[S_V_F + 2] = xd0, xd1, xd2
        S[S_HAS_V_F] = 1.0
    # (54)
    s0 = P[P_L1] * (x0 - ref[0]) + P[P_L2] * (xd0 - ref[3])
    s1 = P[P_L1 + 1] * (x1 - ref[1]) + P[P_L2 + 1] * (xd1 - ref[4])
    s2 = P[P_L1 + 2] * (x2 - ref[2]) + P[P_L2 + 2] * (xd2 - ref[5])
    S[S_S], S[S_S + 1], S[S_S + 2] = s0, s1, s2
    # reaching law (82)-(83)
    delta, omd, nphi, gam, gain, dec = (P[P_DELTA], P[P_ONE_M_DELTA], P[P_NEG_PHI], P[P_GAMMA],
                                        P[P_GAIN], P[P_DECAY])
    p0 = delta + omd * exp(nphi * abs(s0) ** gam)
    p1 = delta + omd * exp(nphi * abs(s1) ** gam)
    p2 = delta + omd * exp(nphi * abs(s2) ** gam)
    if P[P_SIGN]:
        w0, w1, w2 = _sign(s0), _sign(s1), _sign(s2)
    else:
        sg = P[P_SIGMA]
        w0, w1, w2 = tanh(s0 / sg), tanh(s1 / sg), tanh(s2 / sg)
    t0 = dec * p0 * s0 - (gain / p0) * w0
    t1 = dec * p1 * s1 - (gain / p1) * w1
    t2 = dec * p2 * s2 - (gain / p2) * w2
    S[S_S_TARGET], S[S_S_TARGET + 1], S[S_S_TARGET + 2] = t0, t1, t2
    w0 = ((P[P_L1] * x0 + P[P_LA2] * xd0 + P[P_LB] * f[0]
           - (P[P_L1] * ref_next[0] + P[P_L2] * ref_next[3]) - t0) / P[P_LB])
    w1 = ((P[P_L1 + 1] * x1 + P[P_LA2 + 1] * xd1 + P[P_LB + 1] * f[1]
           - (P[P_L1 + 1] * ref_next[1] + P[P_L2 + 1] * ref_next[4]) - t1) / P[P_LB + 1])
    w2 = ((P[P_L1 + 2] * x2 + P[P_LA2 + 2] * xd2 + P[P_LB + 2] * f[2]
           - (P[P_L1 + 2] * ref_next[2] + P[P_L2 + 2] * ref_next[5]) - t2) / P[P_LB + 2])
    if P[P_COMPENSATE]:
        th0, th1, th2 = theta_hat
        da = P[P_DIST_A]
        if da != 0.0:
            if S[S_HAS_THETA_COMP]:
                c0, c1, c2 = S[S_THETA_COMP], S[S_THETA_COMP + 1], S[S_THETA_COMP + 2]
                th0 = c0 + da * (th0 - c0)
                th1 = c1 + da * (th1 - c1)
                th2 = c2 + da * (th2 - c2)
            S[S_THETA_COMP], S[S_THETA_COMP + 1], S[S_THETA_COMP + 2] = th0, th1, th2
            S[S_HAS_THETA_COMP] = 1.0
        w0, w1, w2 = w0 + th0, w1 + th1, w2 + th2
    return w0, w1, w2, xd0, xd1, xd2


@kernel
def dsmc_force(P, S, x, x_d, x_d_next, J_inv, M, f, theta_hat):
    """The law (84) as task force u (3 floats). M_o = J^-T M J^-1 is applied as
    J^-T (M (J^-1 w)), never formed; J^-1 and the joint-space M row-major (9).

    Parameters
    ----------
    P : ndarray, shape (P_SIZE,)
        The law's parameters, float64, indexed by the ``P_*`` constants (``DSMC.params``).
    S : ndarray, shape (S_SIZE,)
        The law's state, float64, indexed by the ``S_*`` constants (``DSMC.state``); updated
        in place.
    x : tuple of 6 float
        The side's estimate X^ = (chi^, chi_dot^) at j (m, m, rad; m/s, m/s, rad/s).
    x_d, x_d_next : tuple of 6 float
        The received reference X_d at j and j + 1 (m, m, rad; m/s, m/s, rad/s).
    J_inv : tuple of 9 float
        The inverse task Jacobian J^-1, row-major.
    M : tuple of 9 float
        The nominal joint mass matrix, row-major (kg m^2).
    f : tuple of 3 float
        The nominal task drift J' q' - J M^-1 C q' of (5)-(7) (m/s^2, m/s^2, rad/s^2).
    theta_hat : tuple of 3 float
        The observer's lumped disturbance estimate Theta^ (m/s^2, m/s^2, rad/s^2).

    Returns
    -------
    tuple of 3 float
        The task force u (N, N, N m), damping included, before the actuator limits.
    """
    w0, w1, w2, xd0, xd1, xd2 = dsmc_w(P, S, x, x_d, x_d_next, f, theta_hat)
    a, b, c, d, e, g, h, i, k = J_inv
    # r = J^-1 w
    r0 = a * w0 + b * w1 + c * w2
    r1 = d * w0 + e * w1 + g * w2
    r2 = h * w0 + i * w1 + k * w2
    # p = M r
    m0, m1, m2, m3, m4, m5, m6, m7, m8 = M
    p0 = m0 * r0 + m1 * r1 + m2 * r2
    p1 = m3 * r0 + m4 * r1 + m5 * r2
    p2 = m6 * r0 + m7 * r1 + m8 * r2
    # u = -J^-T p - damping chi_dot
    u0 = -(a * p0 + d * p1 + h * p2)
    u1 = -(b * p0 + e * p1 + i * p2)
    u2 = -(c * p0 + g * p1 + k * p2)
    if P[P_HAS_DAMP]:
        u0 = u0 - P[P_DAMP] * xd0
        u1 = u1 - P[P_DAMP + 1] * xd1
        u2 = u2 - P[P_DAMP + 2] * xd2
    return u0, u1, u2


@kernel
def dsmc_law(P, S, ctx):
    """``dsmc_force`` on the side's context (``common.control.law``): u and s into ``ctx``.

    Parameters
    ----------
    P : ndarray, shape (P_SIZE,)
        The law's parameters, float64, indexed by the ``P_*`` constants (``DSMC.params``).
    S : ndarray, shape (S_SIZE,)
        The law's state, float64, indexed by the ``S_*`` constants (``DSMC.state``); updated
        in place.
    ctx : ndarray, shape (CONTEXT_SIZE,)
        The law's context (``common.control.law``): reads x_hat, x_d, x_d_next, J_inv, M, f
        and theta_hat, writes u (N, N, N m) and s.
    """
    c = ctx
    x = (c[C_X_HAT], c[C_X_HAT + 1], c[C_X_HAT + 2], c[C_X_HAT + 3], c[C_X_HAT + 4], c[C_X_HAT + 5])
    x_d = (c[C_X_D], c[C_X_D + 1], c[C_X_D + 2], c[C_X_D + 3], c[C_X_D + 4], c[C_X_D + 5])
    x_dn = (c[C_X_D_NEXT], c[C_X_D_NEXT + 1], c[C_X_D_NEXT + 2], c[C_X_D_NEXT + 3], c[C_X_D_NEXT + 4],
            c[C_X_D_NEXT + 5])
    ji = (c[C_J_INV], c[C_J_INV + 1], c[C_J_INV + 2], c[C_J_INV + 3], c[C_J_INV + 4], c[C_J_INV + 5],
          c[C_J_INV + 6], c[C_J_INV + 7], c[C_J_INV + 8])
    m = (c[C_M], c[C_M + 1], c[C_M + 2], c[C_M + 3], c[C_M + 4], c[C_M + 5], c[C_M + 6], c[C_M + 7], c[C_M + 8])
    u0, u1, u2 = dsmc_force(P, S, x, x_d, x_dn, ji, m, (c[C_F], c[C_F + 1], c[C_F + 2]),
                            (c[C_THETA_HAT], c[C_THETA_HAT + 1], c[C_THETA_HAT + 2]))
    c[C_U], c[C_U + 1], c[C_U + 2] = u0, u1, u2
    c[C_S], c[C_S + 1], c[C_S + 2] = S[S_S], S[S_S + 1], S[S_S + 2]


def _floats(v) -> tuple:
    """v as a tuple of floats (the kernels' argument type); a tuple is taken as it is."""
    return v if type(v) is tuple else tuple(np.asarray(v, dtype=float).ravel().tolist())


def switching_band(cfg: DSMCConfig, varsigma: np.ndarray, phi: np.ndarray | float = 1.0,
                   width: float | None = None) -> np.ndarray:
    """Theorem 3 (87): |s_k| <= 0.2785 w lambda / (lambda - varsigma_k Phi), for a
    per-step disturbance on s bounded by varsigma_k <= lambda (86). The paper writes
    delta for w; Lemma 5's width is tanh's, sigma, which is the default here.

    Parameters
    ----------
    cfg : DSMCConfig
        The side's law: lambda = ``reaching_gain`` and sigma.
    varsigma : array_like, shape (3,) or scalar
        The bound varsigma_k of the per-step disturbance on s_k, at most lambda (86).
    phi : array_like or float, optional
        The index term Phi (83); 1, its largest, by default.
    width : float or None, optional
        w of (87); None takes sigma.

    Returns
    -------
    ndarray
        The bound on |s_k|, shaped as ``varsigma`` broadcast with ``phi``.
    """
    lam = cfg.reaching_gain
    w = cfg.sigma if width is None else width
    return 0.2785 * w * lam / (lam - np.asarray(varsigma) * phi)


def _band(ctrl, side: str):
    return tuple(float(b) for b in switching_band(getattr(ctrl, side), 0.0) * np.ones(3))


KIND = ControllerKind(
    name="dsmc",
    build=lambda ctrl, side, h_s: DSMC(getattr(ctrl, side), h_s),
    switching_band=_band,
    local_damping_nspm=lambda ctrl, side: tuple(getattr(ctrl, side).damping),
    variants=(
        Variant("sign", "sign() reaching law", ("controller.master.reaching=sign", "controller.slave.reaching=sign")),
        Variant("paper-gains", "paper gains p=350, lambda=0.15", (
            "controller.master.p=350", "controller.master.reaching_gain=0.15",
            "controller.slave.p=350", "controller.slave.reaching_gain=0.15")),
        Variant("no-damping", "no damping injection", (f"controller.master.damping={OFF3}",)),
        Variant("no-reference-lowpass", "no reference low-pass", ("controller.master.reference_cutoff_hz=0",)),
        Variant("no-disturbance-lowpass", "no disturbance low-pass", (
            "controller.master.disturbance_cutoff_hz=0", "controller.slave.disturbance_cutoff_hz=0")),
    ),
)

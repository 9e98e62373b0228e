"""Discrete sliding surface (54), reaching law (82)-(83), and control law (84)."""
from __future__ import annotations

from math import exp, tanh

import numpy as np

from common.config import DSMCConfig


class ReachingLaw:
    """s(j+1) = (1 - p h) Phi s - (lambda / Phi) tanh(s / sigma)   (82)
    Phi(s) = delta + (1 - delta) exp(-phi |s|^gamma)               (83)
    elementwise; ``sign`` replaces tanh(s / sigma) by sign(s)."""

    def __init__(self, cfg: DSMCConfig, h_s: float):
        self.cfg = cfg
        self.h_s = h_s
        self.decay = 1.0 - cfg.p * h_s

    def index(self, s: np.ndarray) -> np.ndarray:
        c = self.cfg
        return c.delta + (1.0 - c.delta) * np.exp(-c.phi * np.abs(s) ** c.gamma)

    def switching(self, s: np.ndarray) -> np.ndarray:
        if self.cfg.reaching == "sign":
            return np.sign(s)
        return np.tanh(s / self.cfg.sigma)

    def step(self, s: np.ndarray) -> np.ndarray:
        phi = self.index(s)
        return self.decay * phi * s - (self.cfg.reaching_gain / phi) * self.switching(s)


class DSMC:
    """Control law (84), per side:

    u = -(Lambda B H)^-1 (Lambda A X + Lambda B f - Lambda X_d(j+1) - s*(j+1)) - M_o Theta^
    with s*(j+1) the reaching law's target and (Lambda B H)^-1 = M_o (Lambda B)^-1
    (Lambda B is diagonal). Additions that make the loop sound, each off when 0:
    damping injection -B chi_dot and a first-order low-pass on the received
    reference, whose next value X_d(j+1) is then known causally.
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
        # constants on Python floats for the scalar law (same values as the arrays)
        self._l1 = tuple(self.lambda1.tolist())
        self._l2 = tuple(self.lambda2.tolist())
        self._lb = tuple(self.lambda_b.tolist())
        self._la2 = tuple(self.lambda_a2.tolist())
        self._damp = tuple(self.damping.tolist()) if self.damping.any() else None
        self._ref_a = None if self.ref_alpha is None else float(self.ref_alpha)
        self._vel_a = None if self.vel_alpha is None else float(self.vel_alpha)
        self._dist_a = None if self.dist_alpha is None else float(self.dist_alpha)
        self._decay = float(self.reaching_law.decay)
        self._delta = float(cfg.delta)
        self._one_m_delta = 1.0 - cfg.delta
        self._neg_phi = -cfg.phi
        self._gamma = cfg.gamma
        self._gain = cfg.reaching_gain
        self._sigma = cfg.sigma
        self._sign = cfg.reaching == "sign"
        self._compensate = bool(cfg.compensate_disturbance)
        self.reset()

    def reset(self) -> None:
        self._v_f = None        # low-passed own velocity (3 floats)
        self._x_ref = None      # low-passed reference (6 floats)
        self._theta_comp = None  # low-passed Theta^ (3 floats)
        self._s = (0.0, 0.0, 0.0)
        self._s_target = (0.0, 0.0, 0.0)

    # filter states and s as arrays (views for telemetry and tests; the law runs on floats)
    @property
    def s(self) -> np.ndarray:
        return np.array(self._s)

    @property
    def s_target(self) -> np.ndarray:
        return np.array(self._s_target)

    @property
    def x_ref(self):
        return None if self._x_ref is None else np.array(self._x_ref)

    @property
    def v_f(self):
        return None if self._v_f is None else np.array(self._v_f)

    @property
    def theta_comp(self):
        return None if self._theta_comp is None else np.array(self._theta_comp)

    def sliding_variable(self, x: np.ndarray, x_d: np.ndarray) -> np.ndarray:
        """s = Lambda e, e = X - X_d (54)."""
        e = np.asarray(x) - np.asarray(x_d)
        return self.lambda1 * e[:3] + self.lambda2 * e[3:]

    def reference(self, x_d, x_d_next):
        """(X_d(j), X_d(j+1)) the law tracks: as received, or low-passed (6 floats each)."""
        a = self._ref_a
        if a is None:
            return x_d, x_d_next
        r = self._x_ref
        if r is None:
            r = tuple(x_d)
        r0, r1, r2, r3, r4, r5 = r
        d0, d1, d2, d3, d4, d5 = x_d
        new = (r0 + a * (d0 - r0), r1 + a * (d1 - r1), r2 + a * (d2 - r2),
               r3 + a * (d3 - r3), r4 + a * (d4 - r4), r5 + a * (d5 - r5))
        self._x_ref = new
        return r, new

    def _w(self, x, x_d, x_d_next, f, theta_hat):
        """w with u = -M_o w (84), and the velocity the damping acts on; all on floats."""
        ref, ref_next = self.reference(x_d, x_d_next)
        x0, x1, x2, xd0, xd1, xd2 = x
        va = self._vel_a
        if va is not None:
            # low-passed own velocity: the observer's velocity is the noisiest input
            vf = self._v_f
            if vf is None:
                vf = (xd0, xd1, xd2)
            xd0 = vf[0] + va * (xd0 - vf[0])
            xd1 = vf[1] + va * (xd1 - vf[1])
            xd2 = vf[2] + va * (xd2 - vf[2])
            self._v_f = (xd0, xd1, xd2)
        l1, l2 = self._l1, self._l2
        # (54)
        s0 = l1[0] * (x0 - ref[0]) + l2[0] * (xd0 - ref[3])
        s1 = l1[1] * (x1 - ref[1]) + l2[1] * (xd1 - ref[4])
        s2 = l1[2] * (x2 - ref[2]) + l2[2] * (xd2 - ref[5])
        self._s = (s0, s1, s2)
        # reaching law (82)-(83)
        delta, omd, nphi, gam, gain, dec = (self._delta, self._one_m_delta, self._neg_phi, self._gamma,
                                            self._gain, self._decay)
        p0 = delta + omd * exp(nphi * abs(s0) ** gam)
        p1 = delta + omd * exp(nphi * abs(s1) ** gam)
        p2 = delta + omd * exp(nphi * abs(s2) ** gam)
        if self._sign:
            w0, w1, w2 = _sign(s0), _sign(s1), _sign(s2)
        else:
            sg = self._sigma
            w0, w1, w2 = tanh(s0 / sg), tanh(s1 / sg), tanh(s2 / sg)
        t0 = dec * p0 * s0 - (gain / p0) * w0
        t1 = dec * p1 * s1 - (gain / p1) * w1
        t2 = dec * p2 * s2 - (gain / p2) * w2
        self._s_target = (t0, t1, t2)
        lb, la2 = self._lb, self._la2
        w0 = (l1[0] * x0 + la2[0] * xd0 + lb[0] * f[0] - (l1[0] * ref_next[0] + l2[0] * ref_next[3]) - t0) / lb[0]
        w1 = (l1[1] * x1 + la2[1] * xd1 + lb[1] * f[1] - (l1[1] * ref_next[1] + l2[1] * ref_next[4]) - t1) / lb[1]
        w2 = (l1[2] * x2 + la2[2] * xd2 + lb[2] * f[2] - (l1[2] * ref_next[2] + l2[2] * ref_next[5]) - t2) / lb[2]
        if self._compensate:
            th0, th1, th2 = theta_hat
            da = self._dist_a
            if da is not None:
                tc = self._theta_comp
                if tc is not None:
                    th0 = tc[0] + da * (th0 - tc[0])
                    th1 = tc[1] + da * (th1 - tc[1])
                    th2 = tc[2] + da * (th2 - tc[2])
                self._theta_comp = (th0, th1, th2)
            w0, w1, w2 = w0 + th0, w1 + th1, w2 + th2
        return w0, w1, w2, xd0, xd1, xd2

    def _damped(self, u0, u1, u2, xd0, xd1, xd2):
        d = self._damp
        if d is None:
            return u0, u1, u2
        return u0 - d[0] * xd0, u1 - d[1] * xd1, u2 - d[2] * xd2

    def step(self, x: np.ndarray, x_d: np.ndarray, x_d_next: np.ndarray, M_o: np.ndarray,
             f: np.ndarray, theta_hat: np.ndarray) -> np.ndarray:
        """The law with the task inertia M_o given as a 3 x 3 array."""
        w0, w1, w2, xd0, xd1, xd2 = self._w(_floats(x), _floats(x_d), _floats(x_d_next), _floats(f),
                                            _floats(theta_hat))
        m = np.asarray(M_o, dtype=float).ravel().tolist()
        u = self._damped(-(m[0] * w0 + m[1] * w1 + m[2] * w2), -(m[3] * w0 + m[4] * w1 + m[5] * w2),
                         -(m[6] * w0 + m[7] * w1 + m[8] * w2), xd0, xd1, xd2)
        return np.array(u)

    def step_scalar(self, x, x_d, x_d_next, J_inv, M, f, theta_hat) -> tuple:
        """The law on floats (sequences: x, x_d, x_d_next of 6, f, theta_hat of 3; J^-1 and the
        joint-space M row-major, 9). M_o = J^-T M J^-1 is applied as J^-T (M (J^-1 w)),
        never formed. Returns u (3 floats)."""
        w0, w1, w2, xd0, xd1, xd2 = self._w(x, x_d, x_d_next, f, theta_hat)
        a, b, c, d, e, g, h, i, k = J_inv
        # r = J^-1 w
        r0 = a * w0 + b * w1 + c * w2
        r1 = d * w0 + e * w1 + g * w2
        r2 = h * w0 + i * w1 + k * w2
        # p = M r
        m = M
        p0 = m[0] * r0 + m[1] * r1 + m[2] * r2
        p1 = m[3] * r0 + m[4] * r1 + m[5] * r2
        p2 = m[6] * r0 + m[7] * r1 + m[8] * r2
        # u = -J^-T p - damping chi_dot
        dm = self._damp
        if dm is None:
            return -(a * p0 + d * p1 + h * p2), -(b * p0 + e * p1 + i * p2), -(c * p0 + g * p1 + k * p2)
        return (-(a * p0 + d * p1 + h * p2) - dm[0] * xd0, -(b * p0 + e * p1 + i * p2) - dm[1] * xd1,
                -(c * p0 + g * p1 + k * p2) - dm[2] * xd2)


def _sign(x: float) -> float:
    return 1.0 if x > 0 else (-1.0 if x < 0 else (0.0 if x == 0 else x))


def _floats(v) -> tuple:
    return tuple(np.asarray(v, dtype=float).tolist())


def switching_band(cfg: DSMCConfig, varsigma: np.ndarray, phi: np.ndarray | float = 1.0,
                   width: float | None = None) -> np.ndarray:
    """Theorem 3 (87): |s_k| <= 0.2785 w lambda / (lambda - varsigma_k Phi), for a
    per-step disturbance on s bounded by varsigma_k <= lambda (86). The paper writes
    delta for w; Lemma 5's width is tanh's, sigma, which is the default here."""
    lam = cfg.reaching_gain
    w = cfg.sigma if width is None else width
    return 0.2785 * w * lam / (lam - np.asarray(varsigma) * phi)

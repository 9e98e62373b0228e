"""Discrete sliding surface (54), reaching law (82)-(83), and control law (84)."""
from __future__ import annotations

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
        self.v_f = None
        fd = cfg.disturbance_cutoff_hz
        self.dist_alpha = 1.0 - np.exp(-2 * np.pi * fd * h_s) if fd > 0 else None
        self.x_ref = None
        self.theta_comp = None
        self.s = np.zeros(3)
        self.s_target = np.zeros(3)

    def reset(self) -> None:
        self.v_f = None
        self.x_ref = None
        self.theta_comp = None
        self.s = np.zeros(3)

    def sliding_variable(self, x: np.ndarray, x_d: np.ndarray) -> np.ndarray:
        """s = Lambda e, e = X - X_d (54)."""
        e = x - x_d
        return self.lambda1 * e[:3] + self.lambda2 * e[3:]

    def reference(self, x_d: np.ndarray, x_d_next: np.ndarray):
        """(X_d(j), X_d(j+1)) the law tracks: as received, or low-passed."""
        if self.ref_alpha is None:
            return x_d, x_d_next
        if self.x_ref is None:
            self.x_ref = x_d.copy()
        current = self.x_ref.copy()
        self.x_ref += self.ref_alpha * (x_d - self.x_ref)
        return current, self.x_ref

    def step(self, x: np.ndarray, x_d: np.ndarray, x_d_next: np.ndarray, M_o: np.ndarray,
             f: np.ndarray, theta_hat: np.ndarray) -> np.ndarray:
        ref, ref_next = self.reference(x_d, x_d_next)
        if self.vel_alpha is not None:
            # low-passed own velocity: the observer's velocity is the noisiest input
            if self.v_f is None:
                self.v_f = x[3:].copy()
            self.v_f += self.vel_alpha * (x[3:] - self.v_f)
            x = np.concatenate([x[:3], self.v_f])
        self.s = s = self.sliding_variable(x, ref)
        self.s_target = self.reaching_law.step(s)
        lambda_x_next = self.lambda1 * ref_next[:3] + self.lambda2 * ref_next[3:]
        lambda_a_x = self.lambda1 * x[:3] + self.lambda_a2 * x[3:]
        w = (lambda_a_x + self.lambda_b * f - lambda_x_next - self.s_target) / self.lambda_b
        if self.cfg.compensate_disturbance:
            if self.dist_alpha is not None:
                if self.theta_comp is None:
                    self.theta_comp = theta_hat.copy()
                self.theta_comp += self.dist_alpha * (theta_hat - self.theta_comp)
                theta_hat = self.theta_comp
            w = w + theta_hat
        u = -(M_o @ w)
        if self.damping.any():
            u -= self.damping * x[3:]
        return u


def switching_band(cfg: DSMCConfig, varsigma: np.ndarray, phi: np.ndarray | float = 1.0,
                   width: float | None = None) -> np.ndarray:
    """Theorem 3 (87): |s_k| <= 0.2785 w lambda / (lambda - varsigma_k Phi), for a
    per-step disturbance on s bounded by varsigma_k <= lambda (86). The paper writes
    delta for w; Lemma 5's width is tanh's, sigma, which is the default here."""
    lam = cfg.reaching_gain
    w = cfg.sigma if width is None else width
    return 0.2785 * w * lam / (lam - np.asarray(varsigma) * phi)

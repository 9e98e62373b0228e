"""One side's control step, pure: measure -> observe -> control -> actuate.

``SideCore.step`` takes the reference the link delivered and the external task
force, steps the DART arm by one sampling period and returns what the side
publishes (its estimated state X^) and records (u, s, estimates, ground truth).
The same object runs in the lockstep simulator and in the real-time process.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.arm import Arm, inv3
from common.config import Scenario
from common.errors import ConfigError
from common.observer import AESO
from common.pd import DelayedPD
from common.sliding_mode import DSMC


@dataclass(slots=True)
class StepRecord:
    """Everything one step produced, for telemetry, traces and metrics."""
    chi: np.ndarray            # true task position (before the step)
    chi_dot: np.ndarray
    y: np.ndarray              # measured position (9)
    x_hat: np.ndarray          # published estimate (chi^, chi_dot^) at j
    x_d: np.ndarray            # reference tracked at j
    theta_hat: np.ndarray
    theta_true: np.ndarray     # ground-truth lumped disturbance at j
    s: np.ndarray
    u: np.ndarray              # task force (N, N, N m)
    tau: np.ndarray            # joint torque (N m)
    force_ext: np.ndarray      # F_h on the master, -F_e on the slave


class SideCore:
    """One arm with its observer and controller, stepped at h."""

    def __init__(self, scenario: Scenario, side: str, rng: np.random.Generator):
        if side not in ("master", "slave"):
            raise ValueError(f"side must be 'master' or 'slave', got {side!r}")
        h_s = scenario.h_s
        self.side = side
        self.h_s = h_s
        self.arm = Arm(scenario.arm, h_s, side)
        self.observer = AESO(scenario.observer, h_s)
        ctrl = scenario.controller
        self.kind = ctrl.kind
        if self.kind == "dsmc":
            self.controller = DSMC(ctrl.master if side == "master" else ctrl.slave, h_s)
        else:
            self.controller = DelayedPD(ctrl.pd, h_s)
        for part in (self.observer, self.controller):
            if part.h_s != h_s:
                raise ConfigError("sim.h_s", f"{type(part).__name__} has h = {part.h_s}, side has {h_s}")
        self.safe_damping = np.asarray(ctrl.safe_damping, dtype=float)
        self.safe_hold: np.ndarray | None = None
        self.noise_std_m = scenario.sim.noise_std_m
        self.rng = rng
        self.force_known = scenario.operator.force_input == "measured"
        self.j = 0

    def reset(self) -> None:
        self.safe_hold = None
        self.arm.reset()
        self.observer.reset()
        self.controller.reset()
        self.j = 0

    def own_state_estimate(self) -> np.ndarray:
        """X^(j) = (chi^, chi_dot^): what this side publishes at j."""
        if not self.observer._started:
            st = self.arm.state()
            return np.concatenate([st.chi, np.zeros(3)])
        return np.concatenate([self.observer.chi_hat, self.observer.chi_dot_hat])

    def step(self, x_d: np.ndarray, x_d_next: np.ndarray, force_ext: np.ndarray,
             safe: bool = False) -> StepRecord:
        arm = self.arm
        st = arm.state()
        y = st.chi + self.rng.normal(0.0, self.noise_std_m, 3) if self.noise_std_m > 0 else st.chi.copy()
        if not self.observer._started:
            self.observer.initialise(y)
        x_hat = np.concatenate([self.observer.chi_hat, self.observer.chi_dot_hat])
        theta_hat = self.observer.theta_hat.copy()
        # nominal model (5)-(7) from the encoders: M_o = J^-T M J^-1, H = M_o^-1,
        # f = J' q' - J M^-1 C q' (gravity and the rest are in Theta)
        Mq, Cdq, g = arm.nominal_dynamics(st.q, st.dq)
        Mq_inv = inv3(Mq)
        J_inv = inv3(st.J)
        M_o = J_inv.T @ Mq @ J_inv
        H = st.J @ Mq_inv @ st.J.T
        f = st.J_dot @ st.dq - st.J @ (Mq_inv @ Cdq)
        if safe:
            # safe state: the reference freezes where the side was when it entered it
            if self.safe_hold is None:
                self.safe_hold = np.concatenate([x_hat[:3], np.zeros(3)])
            x_d = x_d_next = self.safe_hold
        else:
            self.safe_hold = None
        if self.kind == "dsmc":
            u = self.controller.step(x_hat, x_d, x_d_next, M_o, f, theta_hat)
        else:
            u = self.controller.step(x_hat, x_d, J_inv.T @ g)
        if safe:
            u = u - self.safe_damping * x_hat[3:]
        tau = st.J.T @ u
        arm.step(tau, force_ext)
        chi_ddot = st.J @ arm.ddq + st.J_dot @ st.dq
        v = H @ u + f
        if self.force_known:
            v = v + H @ force_ext
        theta_true = chi_ddot - v
        self.observer.step(y, v)
        self.j += 1
        return StepRecord(st.chi, st.chi_dot, y, x_hat, x_d, theta_hat,
                          theta_true, self.controller.s.copy(), u, tau, force_ext)

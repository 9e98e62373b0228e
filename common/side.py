"""One side's control step, pure: measure -> observe -> control -> actuate.

``SideCore.step`` takes the reference the link delivered and the external task
force, steps the DART arm by one sampling period and returns what the side
publishes (its estimated state X^) and records (u, s, estimates, ground truth).
The same object runs in the lockstep simulator and in the real-time process.
"""
from __future__ import annotations

import numpy as np

from common.arm import Arm, inv3_scalar
from common.config import Scenario
from common.errors import ConfigError
from common.observer import AESO
from common.pd import DelayedPD
from common.sliding_mode import DSMC


_FIELDS = ("chi", "chi_dot", "y", "x_hat", "x_d", "theta_hat", "theta_true", "s", "u", "tau", "force_ext")


def _lazy_array(index: int):
    def get(self):
        arrays = self._arrays
        if arrays is None:
            arrays = self._arrays = [None] * len(_FIELDS)
        a = arrays[index]
        if a is None:
            v = self.values[index]
            a = arrays[index] = v if isinstance(v, np.ndarray) else np.array(v, dtype=float)
        return a

    return property(get, doc=f"{_FIELDS[index]} as a numpy array (built on first access)")


class StepRecord:
    """Everything one step produced, for telemetry, traces and metrics.

    The step computes on Python floats; each field is a numpy array built on first
    access (most steps of a lockstep run are only traced, through ``row()``).
    chi, chi_dot: true task state before the step; y: measured position; x_hat: the
    published estimate (chi^, chi_dot^) at j; x_d: the reference tracked at j;
    theta_hat; theta_true: ground-truth lumped disturbance at j; s; u: task force
    (N, N, N m); tau: joint torque (N m); force_ext: F_h on the master, -F_e on the slave.
    """

    __slots__ = ("values", "_arrays")

    def __init__(self, *values):
        # the fields in _FIELDS order: tuples of floats, or arrays as the caller gave them
        self.values = values
        self._arrays = None

    chi = _lazy_array(0)
    chi_dot = _lazy_array(1)
    y = _lazy_array(2)
    x_hat = _lazy_array(3)
    x_d = _lazy_array(4)
    theta_hat = _lazy_array(5)
    theta_true = _lazy_array(6)
    s = _lazy_array(7)
    u = _lazy_array(8)
    tau = _lazy_array(9)
    force_ext = _lazy_array(10)

    @property
    def x_hat_tuple(self) -> tuple:
        """x_hat as 6 floats (what the side publishes), without building an array."""
        return self.values[3]

    @property
    def u_tuple(self) -> tuple:
        return self.values[8]

    @property
    def chi_tuple(self) -> tuple:
        return self.values[0]

    def row(self) -> tuple:
        """chi, chi_dot, x_hat (6), theta_hat, theta_true, s, u, tau, force_ext, x_d (6):
        36 floats, the order of ``ROW_LAYOUT``."""
        chi, chi_dot, _, x_hat, xd, theta_hat, theta_true, s, u, tau, fe = self.values
        return (chi + chi_dot + x_hat + theta_hat + theta_true + s + u + tau
                + (tuple(fe.tolist()) if isinstance(fe, np.ndarray) else tuple(fe))
                + (tuple(xd.tolist()) if isinstance(xd, np.ndarray) else tuple(xd)))

    def __repr__(self) -> str:
        return "StepRecord(" + ", ".join(f"{f}={getattr(self, f)!r}" for f in _FIELDS) + ")"


# (name, first column, width) of StepRecord.row()
ROW_LAYOUT = (("chi", 0, 3), ("chi_dot", 3, 3), ("chi_hat", 6, 3), ("chi_dot_hat", 9, 3), ("theta_hat", 12, 3),
              ("theta_true", 15, 3), ("s", 18, 3), ("u", 21, 3), ("tau", 24, 3), ("force_ext", 27, 3),
              ("x_d", 30, 6))
ROW_WIDTH = 36


def _floats6(v):
    return v.tolist() if isinstance(v, np.ndarray) else v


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
        self.safe_damping = tuple(float(x) for x in ctrl.safe_damping)
        self.safe_hold: tuple | None = None
        self.noise_std_m = scenario.sim.noise_std_m
        self.rng = rng
        self.force_known = scenario.operator.force_input == "measured"
        self._noise_buf: list = []
        self._noise_i = 0
        self.j = 0

    def reset(self) -> None:
        self.safe_hold = None
        self.arm.reset()
        self.observer.reset()
        self.controller.reset()
        self.j = 0

    def own_state_estimate(self) -> np.ndarray:
        """X^(j) = (chi^, chi_dot^): what this side publishes at j."""
        return np.array(self.own_state_estimate_tuple())

    def own_state_estimate_tuple(self) -> tuple:
        """``own_state_estimate`` as 6 floats."""
        if not self.observer._started:
            return self.arm.kinematics()[2] + (0.0, 0.0, 0.0)
        return self.observer.estimate()[0]

    def _noise(self) -> tuple:
        """The next measurement noise sample (3 floats). Drawn from ``rng`` in blocks: a
        block of (n, 3) normals is the same stream as n draws of 3 (numpy Generator)."""
        buf = self._noise_buf
        i = self._noise_i
        if i >= len(buf):
            buf = self._noise_buf = self.rng.normal(0.0, self.noise_std_m, (self.NOISE_BLOCK, 3)).tolist()
            i = 0
        self._noise_i = i + 1
        return buf[i]

    NOISE_BLOCK = 1000

    def step(self, x_d, x_d_next, force_ext, safe: bool = False) -> StepRecord:
        """One step (see the module docstring). x_d, x_d_next: 6 values; force_ext: 3
        values (arrays or sequences). The arithmetic runs on Python floats: at 3 x 3,
        numpy's per-call overhead costs more than the arithmetic."""
        arm = self.arm
        q, dq, chi, chi_dot, J, Jd, q_a, dq_a = arm.kinematics()
        if self.noise_std_m > 0:
            n0, n1, n2 = self._noise()
            y = (chi[0] + n0, chi[1] + n1, chi[2] + n2)
        else:
            y = chi
        obs = self.observer
        if not obs._started:
            obs.initialise(y)
        x_hat, theta_hat = obs.estimate()
        # nominal model (5)-(7) from the encoders: M_o = J^-T M J^-1, H = M_o^-1 = J M^-1 J^T,
        # f = J' q' - J M^-1 C q' (gravity and the rest are in Theta)
        dsmc = self.kind == "dsmc"
        M, Cdq, g = arm.nominal_dynamics_scalar(gravity=not dsmc)
        Mi = inv3_scalar(M)
        Ji = inv3_scalar(J)
        j0, j1, j2, j3, j4, j5, j6, j7, j8 = J
        c0, c1, c2 = Cdq
        mc0 = Mi[0] * c0 + Mi[1] * c1 + Mi[2] * c2
        mc1 = Mi[3] * c0 + Mi[4] * c1 + Mi[5] * c2
        mc2 = Mi[6] * c0 + Mi[7] * c1 + Mi[8] * c2
        dq0, dq1, dq2 = dq
        jd0 = Jd[0] * dq0 + Jd[1] * dq1 + Jd[2] * dq2
        jd1 = Jd[3] * dq0 + Jd[4] * dq1 + Jd[5] * dq2
        jd2 = Jd[6] * dq0 + Jd[7] * dq1 + Jd[8] * dq2
        f = (jd0 - (j0 * mc0 + j1 * mc1 + j2 * mc2),
             jd1 - (j3 * mc0 + j4 * mc1 + j5 * mc2),
             jd2 - (j6 * mc0 + j7 * mc1 + j8 * mc2))
        if safe:
            # safe state: the reference freezes where the side was when it entered it
            if self.safe_hold is None:
                self.safe_hold = x_hat[:3] + (0.0, 0.0, 0.0)
            x_d = x_d_next = self.safe_hold
        else:
            self.safe_hold = None
        xd = _floats6(x_d)
        if dsmc:
            u0, u1, u2 = self.controller.step_scalar(x_hat, xd, _floats6(x_d_next), Ji, M, f, theta_hat)
        else:
            g0, g1, g2 = g  # task-space gravity J^-T g
            u0, u1, u2 = self.controller.step_scalar(x_hat, xd, (Ji[0] * g0 + Ji[3] * g1 + Ji[6] * g2,
                                                                 Ji[1] * g0 + Ji[4] * g1 + Ji[7] * g2,
                                                                 Ji[2] * g0 + Ji[5] * g1 + Ji[8] * g2))
        if safe:
            b = self.safe_damping
            u0, u1, u2 = u0 - b[0] * x_hat[3], u1 - b[1] * x_hat[4], u2 - b[2] * x_hat[5]
        # tau = J^T u
        tau = (j0 * u0 + j3 * u1 + j6 * u2, j1 * u0 + j4 * u1 + j7 * u2, j2 * u0 + j5 * u1 + j8 * u2)
        F = force_ext.tolist() if isinstance(force_ext, np.ndarray) else force_ext
        F0, F1, F2 = F
        has_f = F0 != 0.0 or F1 != 0.0 or F2 != 0.0
        a0, a1, a2 = arm.step_scalar(tau[0], tau[1], tau[2], F if has_f else None)
        # H w = J M^-1 J^T w with w = u (+ F_h when it is measured)
        if self.force_known and has_f:
            w0, w1, w2 = u0 + F0, u1 + F1, u2 + F2
            t0 = j0 * w0 + j3 * w1 + j6 * w2
            t1 = j1 * w0 + j4 * w1 + j7 * w2
            t2 = j2 * w0 + j5 * w1 + j8 * w2
        else:
            t0, t1, t2 = tau
        m0 = Mi[0] * t0 + Mi[1] * t1 + Mi[2] * t2
        m1 = Mi[3] * t0 + Mi[4] * t1 + Mi[5] * t2
        m2 = Mi[6] * t0 + Mi[7] * t1 + Mi[8] * t2
        v0 = j0 * m0 + j1 * m1 + j2 * m2 + f[0]
        v1 = j3 * m0 + j4 * m1 + j5 * m2 + f[1]
        v2 = j6 * m0 + j7 * m1 + j8 * m2 + f[2]
        # theta_true = chi'' - v, chi'' = J q'' + J' q'
        theta_true = (j0 * a0 + j1 * a1 + j2 * a2 + jd0 - v0,
                      j3 * a0 + j4 * a1 + j5 * a2 + jd1 - v1,
                      j6 * a0 + j7 * a1 + j8 * a2 + jd2 - v2)
        obs.step_scalar(y[0], y[1], y[2], v0, v1, v2)
        self.j += 1
        return StepRecord(chi, chi_dot, y, x_hat, x_d, theta_hat, theta_true, self.controller._s,
                          (u0, u1, u2), tau, force_ext)

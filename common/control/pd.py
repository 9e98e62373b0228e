"""Delayed task-space PD with local damping: the comparison controller.

u = -Kp e_p - Kd e_v - B chi_dot + g_task, e = X - X_d (common/ALGORITHM.md, the baseline).
"""
from __future__ import annotations

import numpy as np

from common.control.config import PDConfig
from common.control.law import C_GRAVITY, C_S, C_U, C_X_D, C_X_HAT
from common.jit import kernel
from common.kinds import ControllerKind, Variant


class DelayedPD:
    """Delayed task-space PD with local damping and gravity compensation (the baseline):
    u = -Kp e_p - Kd e_v - B chi_dot + g_task, e = X - X_d.

    Parameters
    ----------
    cfg : PDConfig
        Kp (N/m, N/m, N m/rad), Kd and the damping B (N s/m, N s/m, N m s/rad), and whether
        the task gravity is compensated.
    h_s : float
        Sampling period h (s).
    """

    def __init__(self, cfg: PDConfig, h_s: float):
        self.cfg = cfg
        self.h_s = h_s
        self.kp = np.asarray(cfg.kp, dtype=float)
        self.kd = np.asarray(cfg.kd, dtype=float)
        self.damping = np.asarray(cfg.damping, dtype=float)
        # the law's constants for the kernel (P_* index them)
        self.params = np.concatenate([self.kp, self.kd, self.damping, [float(bool(cfg.gravity_compensation))]])
        self.state = np.zeros(3)  # the position error, reported in place of a sliding variable
        self.s_target = np.zeros(3)

    @property
    def s(self) -> np.ndarray:
        return self.state.copy()

    def reset(self) -> None:
        self.state[:] = 0.0

    @property
    def kernel(self):
        """The law's kernel for the side's step (``common.control.law``)."""
        return pd_law

    def step(self, x: np.ndarray, x_d: np.ndarray, gravity_task: np.ndarray) -> np.ndarray:
        """The law on arrays.

        Parameters
        ----------
        x : array_like, shape (6,)
            The side's estimate X^ = (chi^, chi_dot^) (m, m, rad; m/s, m/s, rad/s).
        x_d : array_like, shape (6,)
            The reference X_d, as ``x``.
        gravity_task : array_like, shape (3,)
            The nominal task-space gravity J^-T g (N, N, N m).

        Returns
        -------
        ndarray, shape (3,)
            The task force u (N, N, N m), before the actuator limits.
        """
        return np.array(self.step_scalar(x, x_d, gravity_task))

    def step_scalar(self, x, x_d, gravity_task) -> tuple:
        """``step`` on floats (x, x_d: 6; gravity_task: 3); returns u (3 floats).

        Parameters
        ----------
        x : sequence of 6 float
            The side's estimate X^ = (chi^, chi_dot^) (m, m, rad; m/s, m/s, rad/s).
        x_d : sequence of 6 float
            The reference X_d, as ``x``.
        gravity_task : sequence of 3 float
            The nominal task-space gravity J^-T g (N, N, N m).

        Returns
        -------
        tuple of 3 float
            The task force u (N, N, N m), before the actuator limits.
        """
        f = lambda v: tuple(np.asarray(v, dtype=float).tolist())  # noqa: E731
        return pd_force(self.params, self.state, f(x), f(x_d), f(gravity_task))


# DelayedPD.params: Kp, Kd, damping B (3 each), gravity compensation on
P_KP, P_KD, P_DAMP, P_GRAVITY = 0, 3, 6, 9


@kernel
def pd_force(P, S, x, x_d, gravity_task):
    """u = -Kp e_p - Kd e_v - B chi_dot (+ g_task), e = X - X_d; S: e_p (reported as s).

    Parameters
    ----------
    P : ndarray, shape (10,)
        The law's parameters, float64, indexed by the ``P_*`` constants (``DelayedPD.params``).
    S : ndarray, shape (3,)
        The law's state, float64 (``DelayedPD.state``): the position error e_p, written in place.
    x : tuple of 6 float
        The side's estimate X^ = (chi^, chi_dot^) (m, m, rad; m/s, m/s, rad/s).
    x_d : tuple of 6 float
        The reference X_d, as ``x``.
    gravity_task : tuple of 3 float
        The nominal task-space gravity J^-T g (N, N, N m), added when ``P[P_GRAVITY]``.

    Returns
    -------
    tuple of 3 float
        The task force u (N, N, N m), before the actuator limits.
    """
    e0, e1, e2, e3, e4, e5 = (x[0] - x_d[0], x[1] - x_d[1], x[2] - x_d[2],
                              x[3] - x_d[3], x[4] - x_d[4], x[5] - x_d[5])
    S[0], S[1], S[2] = e0, e1, e2
    u0 = -P[P_KP] * e0 - P[P_KD] * e3 - P[P_DAMP] * x[3]
    u1 = -P[P_KP + 1] * e1 - P[P_KD + 1] * e4 - P[P_DAMP + 1] * x[4]
    u2 = -P[P_KP + 2] * e2 - P[P_KD + 2] * e5 - P[P_DAMP + 2] * x[5]
    if P[P_GRAVITY]:
        u0, u1, u2 = u0 + gravity_task[0], u1 + gravity_task[1], u2 + gravity_task[2]
    return u0, u1, u2


@kernel
def pd_law(P, S, ctx):
    """``pd_force`` on the side's context (``common.control.law``): u and s (the position error) into ``ctx``.

    Parameters
    ----------
    P : ndarray, shape (10,)
        The law's parameters, float64, indexed by the ``P_*`` constants (``DelayedPD.params``).
    S : ndarray, shape (3,)
        The law's state, float64 (``DelayedPD.state``): the position error e_p, written in place.
    ctx : ndarray, shape (CONTEXT_SIZE,)
        The law's context (``common.control.law``): reads x_hat, x_d and gravity_task, writes
        u (N, N, N m) and s.
    """
    c = ctx
    x = (c[C_X_HAT], c[C_X_HAT + 1], c[C_X_HAT + 2], c[C_X_HAT + 3], c[C_X_HAT + 4], c[C_X_HAT + 5])
    x_d = (c[C_X_D], c[C_X_D + 1], c[C_X_D + 2], c[C_X_D + 3], c[C_X_D + 4], c[C_X_D + 5])
    u0, u1, u2 = pd_force(P, S, x, x_d, (c[C_GRAVITY], c[C_GRAVITY + 1], c[C_GRAVITY + 2]))
    c[C_U], c[C_U + 1], c[C_U + 2] = u0, u1, u2
    c[C_S], c[C_S + 1], c[C_S + 2] = S[0], S[1], S[2]


KIND = ControllerKind(
    name="pd",
    build=lambda ctrl, side, h_s: DelayedPD(ctrl.pd, h_s),
    needs_gravity=True,
    local_damping_nspm=lambda ctrl, side: tuple(ctrl.pd.damping),
    variants=(
        Variant("pd", "PD baseline", ("controller.kind=pd",)),
        Variant("pd-contact", "delayed PD (position-position)", (
            "controller.kind=pd", "architecture.kind=position-position", "architecture.passivity=off"),
            table="contact"),
    ),
)

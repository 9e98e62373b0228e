"""Delayed task-space PD with local damping: the comparison controller.

u = -Kp e_p - Kd e_v - B chi_dot + g_task, e = X - X_d (ALGORITHM.md, baseline).
"""
from __future__ import annotations

import numpy as np

from common.config import PDConfig


class DelayedPD:
    def __init__(self, cfg: PDConfig, h_s: float):
        self.cfg = cfg
        self.h_s = h_s
        self.kp = np.asarray(cfg.kp, dtype=float)
        self.kd = np.asarray(cfg.kd, dtype=float)
        self.damping = np.asarray(cfg.damping, dtype=float)
        self._kp = tuple(self.kp.tolist())
        self._kd = tuple(self.kd.tolist())
        self._damp = tuple(self.damping.tolist())
        self._gravity = bool(cfg.gravity_compensation)
        self._s = (0.0, 0.0, 0.0)
        self.s_target = np.zeros(3)

    @property
    def s(self) -> np.ndarray:
        return np.array(self._s)

    def reset(self) -> None:
        self._s = (0.0, 0.0, 0.0)

    def step(self, x: np.ndarray, x_d: np.ndarray, gravity_task: np.ndarray) -> np.ndarray:
        f = lambda v: np.asarray(v, dtype=float).tolist()  # noqa: E731
        return np.array(self.step_scalar(f(x), f(x_d), f(gravity_task)))

    def step_scalar(self, x, x_d, gravity_task) -> tuple:
        """``step`` on floats (x, x_d: 6; gravity_task: 3); returns u (3 floats)."""
        kp, kd, b = self._kp, self._kd, self._damp
        e0, e1, e2, e3, e4, e5 = (x[0] - x_d[0], x[1] - x_d[1], x[2] - x_d[2],
                                  x[3] - x_d[3], x[4] - x_d[4], x[5] - x_d[5])
        self._s = (e0, e1, e2)  # reported in place of a sliding variable: the position error
        u0 = -kp[0] * e0 - kd[0] * e3 - b[0] * x[3]
        u1 = -kp[1] * e1 - kd[1] * e4 - b[1] * x[4]
        u2 = -kp[2] * e2 - kd[2] * e5 - b[2] * x[5]
        if self._gravity:
            g = gravity_task
            u0, u1, u2 = u0 + g[0], u1 + g[1], u2 + g[2]
        return u0, u1, u2

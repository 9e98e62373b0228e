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
        self.s = np.zeros(3)
        self.s_target = np.zeros(3)

    def reset(self) -> None:
        self.s = np.zeros(3)

    def step(self, x: np.ndarray, x_d: np.ndarray, gravity_task: np.ndarray) -> np.ndarray:
        e = x - x_d
        self.s = e[:3]  # reported in place of a sliding variable: the position error
        u = -self.kp * e[:3] - self.kd * e[3:] - self.damping * x[3:]
        if self.cfg.gravity_compensation:
            u = u + gravity_task
        return u

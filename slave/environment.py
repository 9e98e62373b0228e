"""The slave's environment force F_e (free space or a wall), from ``scenario.environment``.

The same model runs in the lockstep simulator and in the real-time slave.
"""
from __future__ import annotations

import numpy as np


def wall_force(env, chi, chi_dot) -> np.ndarray:
    """F_e of the wall x <= ``env.wall_x_m`` as it acts on the slave (pushing it back out)."""
    if env.kind == "free" or chi[0] <= env.wall_x_m:
        return np.zeros(3)
    pen = chi[0] - env.wall_x_m
    return np.array([-(env.stiffness_npm * pen + env.damping_nspm * max(chi_dot[0], 0.0)), 0.0, 0.0])


class EnvironmentSource:
    """The slave's F_e(chi, chi_dot) (``scenario.environment``) as a side loop's force source."""

    def __init__(self, env):
        self.env = env
        self._free = env.kind == "free"
        self._zero = np.zeros(3)

    def force(self, arm) -> np.ndarray:
        if self._free:  # F_e = 0 without reading the arm's state
            return self._zero
        kin = arm.kinematics()
        return wall_force(self.env, kin[2], kin[3])

    def reset(self) -> None:
        pass

    def handle(self, data: bytes) -> bool:
        return False  # the environment takes no live commands

    def telemetry(self) -> dict:
        return {"environment": self.env.kind}

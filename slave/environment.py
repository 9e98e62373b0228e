"""The slave's environment force F_e (free space or a wall), from ``scenario.environment``.

The wall is a half-plane in the task plane: the points p with n . (p - p0) > 0 are inside,
n = ``environment.normal`` (normalised; pointing into the wall), p0 = (``wall_x_m``,
``wall_y_m``) (so the old ``wall_x_m`` key alone is the plane x = wall_x_m, normal +x). Inside,
at depth d = n . (p - p0) and normal speed v_n = n . v:
F_e = -(K d + B max(v_n, 0)) n, a spring with a damper that only resists entering
(it never pulls the slave in). The same model runs in the lockstep and in the real-time slave.
"""
from __future__ import annotations

import math

import numpy as np


def wall_geometry(env) -> tuple[float, float, float, float]:
    """(n_x, n_y, p0_x, p0_y) of the wall: the unit normal and a point of its surface."""
    nx, ny = env.normal
    norm = math.hypot(nx, ny)
    return nx / norm, ny / norm, env.wall_x_m, env.wall_y_m


def wall_depth(env, chi) -> float:
    """Signed depth of ``chi`` into the wall (m; > 0 inside)."""
    nx, ny, px, py = wall_geometry(env)
    return nx * (chi[0] - px) + ny * (chi[1] - py)


def wall_force(env, chi, chi_dot) -> np.ndarray:
    """F_e of the wall as it acts on the slave (pushing it back out)."""
    if env.kind == "free":
        return np.zeros(3)
    nx, ny, px, py = wall_geometry(env)
    d = nx * (chi[0] - px) + ny * (chi[1] - py)
    if d <= 0.0:
        return np.zeros(3)
    vn = nx * chi_dot[0] + ny * chi_dot[1]
    mag = env.stiffness_npm * d + env.damping_nspm * max(vn, 0.0)
    return np.array([-mag * nx, -mag * ny, 0.0])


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
        if self._free:
            return {"environment": self.env.kind}
        nx, ny, px, py = wall_geometry(self.env)
        return {"environment": self.env.kind, "wall": {"normal": [nx, ny], "point_m": [px, py]}}

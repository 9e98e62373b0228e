"""A wall: the half-plane the slave's end effector presses into (``environment.kind = "wall"``).

The points p of the task plane with n . (p - p0) > 0 are inside, n = ``environment.normal``
(normalised here, the one place: the metrics, the plots and the dashboard read ``surface``),
p0 = (``wall_x_m``, ``wall_y_m``) (so ``wall_x_m`` alone is the plane x = wall_x_m, normal +x).
Inside, at depth d = n . (p - p0) and normal speed v_n = n . v:
F_e = -(K d + B max(v_n, 0)) n, a spring with a damper that only resists entering (it never
pulls the slave in). The same model runs in the lockstep and in the real-time slave.
"""
from __future__ import annotations

import math

import numpy as np

from common.kinds import EnvironmentKind
from common.parts import CommandlessSource


def wall_geometry(env) -> tuple[float, float, float, float]:
    """The wall's surface.

    Parameters
    ----------
    env : EnvironmentConfig
        The ``[environment]`` section.

    Returns
    -------
    tuple of 4 floats
        (n_x, n_y, p0_x, p0_y): the unit normal into the wall and a point of its surface (m).
    """
    nx, ny = env.normal
    norm = math.hypot(nx, ny)
    return nx / norm, ny / norm, env.wall_x_m, env.wall_y_m


def wall_depth(env, chi) -> float:
    """Signed depth of ``chi`` (m, m, rad) into the wall (m; > 0 inside).

    Parameters
    ----------
    env : EnvironmentConfig
        The ``[environment]`` section.
    chi : sequence of 3 floats
        The end effector's pose (m, m, rad).

    Returns
    -------
    float
        d = n . (p - p0) (m); > 0 inside.
    """
    nx, ny, px, py = wall_geometry(env)
    return nx * (chi[0] - px) + ny * (chi[1] - py)


def wall_force(env, chi, chi_dot) -> np.ndarray:
    """F_e of the wall as it acts on the slave (pushing it back out).

    Parameters
    ----------
    env : EnvironmentConfig
        The ``[environment]`` section (stiffness N/m, damping N s/m).
    chi, chi_dot : sequence of 3 floats
        The end effector's pose (m, m, rad) and velocity (m/s, m/s, rad/s).

    Returns
    -------
    ndarray, shape (3,)
        (F_x, F_y, 0) in N, N, N m.
    """
    nx, ny, px, py = wall_geometry(env)
    d = nx * (chi[0] - px) + ny * (chi[1] - py)
    if d <= 0.0:
        return np.zeros(3)
    vn = nx * chi_dot[0] + ny * chi_dot[1]
    mag = env.stiffness_npm * d + env.damping_nspm * max(vn, 0.0)
    return np.array([-mag * nx, -mag * ny, 0.0])


class WallSource(CommandlessSource):
    """The wall's F_e(chi, chi_dot) as the slave loop's force source (``common.parts.ForceSource``).

    Parameters
    ----------
    env : EnvironmentConfig
        The ``[environment]`` section (the wall's geometry, stiffness N/m and damping N s/m).
    """

    def __init__(self, env):
        self.env = env

    def force(self, arm) -> np.ndarray:
        """This step's F_e at the arm's current state (``wall_force``).

        Parameters
        ----------
        arm : Arm
            The slave's arm; its end effector's pose and velocity are read.

        Returns
        -------
        ndarray, shape (3,)
            (F_x, F_y, 0) in N, N, N m.
        """
        kin = arm.kinematics()
        return wall_force(self.env, kin[2], kin[3])

    def telemetry(self) -> dict:
        """What the wall adds to the slave's telemetry and summary.

        Returns
        -------
        dict
            ``{"environment": kind, "surface": {"normal": [n_x, n_y], "point_m": [p_x, p_y]}}``,
            the unit normal into the wall and a point of its surface (m).
        """
        nx, ny, px, py = wall_geometry(self.env)
        return {"environment": self.env.kind, "surface": {"normal": [nx, ny], "point_m": [px, py]}}


KIND = EnvironmentKind(name="wall", force_source=WallSource, surface=wall_geometry)

"""The simulated arm: a planar 3R arm in DART, stepped with held torques.

Joint-space plant (1)/(100): M q'' + C q' + g + f(q') + B_q(t) = tau + J^T F,
with tau = J^T u (u: task force). Kinematics (101) and the nominal model come
from the closed form in ``common.dynamics`` (checked against DART in tests).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from math import cos, sin

import dartpy as dart
import numpy as np

from common.config import ArmConfig
from common.dynamics import PlanarArmModel


@dataclass(slots=True)
class ArmState:
    q: np.ndarray
    dq: np.ndarray
    chi: np.ndarray       # task position (101)
    chi_dot: np.ndarray   # J dq
    J: np.ndarray
    J_dot: np.ndarray


def build_skeleton(cfg: ArmConfig, name: str = "arm") -> dart.dynamics.Skeleton:
    skel = dart.dynamics.Skeleton(name)
    parent = None
    for i, (length, mass) in enumerate(zip(cfg.link_lengths_m, cfg.link_masses_kg)):
        joint, body = skel.createRevoluteJointAndBodyNodePair(parent)
        joint.setAxis(np.array([0.0, 0.0, 1.0]))
        joint.setName(f"joint{i + 1}")
        body.setName(f"link{i + 1}")
        if parent is not None:
            tf = dart.math.Isometry3()
            tf.set_translation(np.array([cfg.link_lengths_m[i - 1], 0.0, 0.0]))
            joint.setTransformFromParentBodyNode(tf)
        izz = mass * length**2 / 12.0  # uniform thin rod
        body.setInertia(dart.dynamics.Inertia(mass, np.array([length / 2, 0.0, 0.0]),
                                              np.diag([1e-9, izz, izz])))
        joint.setDampingCoefficient(0, cfg.joint_damping_nms_per_rad)
        parent = body
    return skel


def planar3_kinematics(l, q, dq):
    """chi (101), J = d chi / dq and J-dot for the planar 3R arm, in closed form
    (scalar math: this runs several times per control step)."""
    l1, l2, l3 = l
    a1 = q[0]
    a2 = a1 + q[1]
    a3 = a2 + q[2]
    w1 = dq[0]
    w2 = w1 + dq[1]
    w3 = w2 + dq[2]
    c1, s1, c2, s2, c3, s3 = cos(a1), sin(a1), cos(a2), sin(a2), cos(a3), sin(a3)
    x3, y3 = l3 * c3, l3 * s3
    x2, y2 = l2 * c2 + x3, l2 * s2 + y3
    x1, y1 = l1 * c1 + x2, l1 * s1 + y2
    u3, v3 = x3 * w3, y3 * w3
    u2, v2 = l2 * c2 * w2 + u3, l2 * s2 * w2 + v3
    u1, v1 = l1 * c1 * w1 + u2, l1 * s1 * w1 + v2
    chi = np.array((x1, y1, a3))
    J = np.array(((-y1, -y2, -y3), (x1, x2, x3), (1.0, 1.0, 1.0)))
    J_dot = np.array(((-u1, -u2, -u3), (-v1, -v2, -v3), (0.0, 0.0, 0.0)))
    return chi, J, J_dot


def inv3(m: np.ndarray) -> np.ndarray:
    """Inverse of a 3x3 matrix by its adjugate (no LAPACK call overhead)."""
    (a, b, c), (d, e, f), (g, h, i) = m.tolist()
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    r = 1.0 / det
    return np.array(((A * r, (c * h - b * i) * r, (b * f - c * e) * r),
                     (B * r, (a * i - c * g) * r, (c * d - a * f) * r),
                     (C * r, (b * g - a * h) * r, (a * e - b * d) * r)))


class Arm:
    """One DART world with one arm. ``step(tau)`` holds tau over h (zero-order hold)."""

    def __init__(self, cfg: ArmConfig, h_s: float, name: str = "arm"):
        self.cfg = cfg
        self.h_s = h_s
        self.world = dart.simulation.World()
        self.world.setTimeStep(h_s)
        self.world.setGravity(np.array([0.0, -cfg.gravity_mps2, 0.0]))
        self.skel = build_skeleton(cfg, name)
        self.world.addSkeleton(self.skel)
        self.model = PlanarArmModel(cfg.link_lengths_m, cfg.link_masses_kg, cfg.gravity_mps2)
        # the controller's nominal model: the same arm with scaled masses, evaluated by DART
        nominal_cfg = replace(cfg, link_masses_kg=tuple(m * cfg.nominal_mass_factor
                                                        for m in cfg.link_masses_kg))
        self.nominal_skel = build_skeleton(nominal_cfg, name + "_nominal")
        self.nominal_skel.setGravity(np.array([0.0, -cfg.gravity_mps2, 0.0]))
        self._l = tuple(float(x) for x in cfg.link_lengths_m)
        self._dist_a = np.asarray(cfg.disturbance_amplitude_nm, dtype=float)
        self._dist_w = np.asarray(cfg.disturbance_freq_radps, dtype=float)
        self._dist_p = np.asarray(cfg.disturbance_phase_rad, dtype=float)
        self._state: ArmState | None = None
        self.reset()

    def reset(self, q0=None) -> None:
        self.world.reset()
        q0 = np.asarray(self.cfg.q0_rad if q0 is None else q0, dtype=float)
        self.skel.setPositions(q0)
        self.skel.setVelocities(np.zeros(3))
        self.ddq = np.zeros(3)
        self.t_s = 0.0
        self._state = None

    def joint_disturbance(self, t_s: float) -> np.ndarray:
        """B_q(t): the bounded external joint disturbance of section 4."""
        return self._dist_a * np.sin(self._dist_w * t_s + self._dist_p)

    def state(self) -> ArmState:
        """State at the current step (computed once per step, then cached)."""
        if self._state is None:
            q = self.skel.getPositions()
            dq = self.skel.getVelocities()
            chi, J, J_dot = planar3_kinematics(self._l, q, dq)
            self._state = ArmState(q, dq, chi, J @ dq, J, J_dot)
        return self._state

    def nominal_dynamics(self, q: np.ndarray, dq: np.ndarray):
        """Nominal joint-space M, C dq and g at (q, dq)."""
        sk = self.nominal_skel
        sk.setPositions(q)
        sk.setVelocities(dq)
        return sk.getMassMatrix(), sk.getCoriolisForces(), sk.getGravityForces()

    def step(self, tau: np.ndarray, task_force: np.ndarray | None = None) -> None:
        """Apply joint torque tau plus J^T F for an external task force F (operator or
        environment) and the joint disturbance, held over one step."""
        total = tau - self.joint_disturbance(self.t_s)
        if task_force is not None and task_force.any():
            total = total + self.state().J.T @ task_force
        self.skel.setForces(total)
        self.world.step()
        self.ddq = self.skel.getAccelerations()
        self.t_s += self.h_s
        self._state = None

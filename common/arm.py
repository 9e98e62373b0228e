"""The simulated arm: a planar 3R arm in DART, stepped with held torques.

Joint-space plant (1)/(100): M q'' + C q' + g + f(q') + B_q(t) = tau + J^T F,
with tau = J^T u (u: task force). Kinematics (101) and the nominal model come
from the closed form in ``common.dynamics`` (checked against DART in tests).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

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


def planar3_kinematics(l: np.ndarray, q: np.ndarray, dq: np.ndarray):
    """chi (101), J = d chi / dq and J-dot for the planar 3R arm, in closed form."""
    a = np.cumsum(q)
    da = np.cumsum(dq)
    c, s = np.cos(a), np.sin(a)
    lc, ls = l * c, l * s
    rc, rs = np.cumsum(lc[::-1])[::-1], np.cumsum(ls[::-1])[::-1]   # sum_{i>=k}
    rcd, rsd = np.cumsum((lc * da)[::-1])[::-1], np.cumsum((ls * da)[::-1])[::-1]
    chi = np.array([rc[0], rs[0], a[2]])
    J = np.array([-rs, rc, (1.0, 1.0, 1.0)])
    J_dot = np.array([-rcd, -rsd, (0.0, 0.0, 0.0)])
    return chi, J, J_dot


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
        self._l = np.asarray(cfg.link_lengths_m, dtype=float)
        self.reset()

    def reset(self, q0=None) -> None:
        self.world.reset()
        q0 = np.asarray(self.cfg.q0_rad if q0 is None else q0, dtype=float)
        self.skel.setPositions(q0)
        self.skel.setVelocities(np.zeros(3))
        self.ddq = np.zeros(3)
        self.t_s = 0.0

    def joint_disturbance(self, t_s: float) -> np.ndarray:
        """B_q(t): the bounded external joint disturbance of section 4."""
        c = self.cfg
        return np.asarray(c.disturbance_amplitude_nm) * np.sin(
            np.asarray(c.disturbance_freq_radps) * t_s + np.asarray(c.disturbance_phase_rad))

    def state(self) -> ArmState:
        q = self.skel.getPositions()
        dq = self.skel.getVelocities()
        chi, J, J_dot = planar3_kinematics(self._l, q, dq)
        return ArmState(q, dq, chi, J @ dq, J, J_dot)

    def nominal_dynamics(self, q: np.ndarray, dq: np.ndarray):
        """Nominal joint-space M, C dq and g at (q, dq)."""
        sk = self.nominal_skel
        sk.setPositions(q)
        sk.setVelocities(dq)
        return sk.getMassMatrix(), sk.getCoriolisForces(), sk.getGravityForces()

    def step(self, tau: np.ndarray, task_force: np.ndarray | None = None) -> None:
        """Apply joint torque tau plus J^T F for an external task force F (operator or
        environment) and the joint disturbance, held over one step."""
        q = self.skel.getPositions()
        total = tau - self.joint_disturbance(self.t_s)
        if task_force is not None:
            total = total + planar3_kinematics(self._l, q, q)[1].T @ task_force
        self.skel.setForces(total)
        self.world.step()
        self.ddq = self.skel.getAccelerations()
        self.t_s += self.h_s

"""The simulated arm: a planar 3R arm in DART, stepped with held torques.

Joint-space plant (1)/(100): M q'' + C q' + g + f(q') + B_q(t) = tau + J^T F,
with tau = J^T u (u: task force). Kinematics (101) and the nominal model come
from the closed form in ``common.plant.dynamics`` (checked against DART in tests).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from math import cos, sin

import dartpy as dart
import numpy as np

from common.jit import kernel
from common.plant.config import ArmConfig
from common.plant.dynamics import PlanarArmModel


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


@kernel
def planar3_kinematics_scalar(l, q0, q1, q2, dq0, dq1, dq2):
    """chi (101), J = d chi / dq and J-dot for the planar 3R arm, in closed form on
    Python floats (numpy calls cost more than the arithmetic at this size). Returns
    chi (3-tuple), chi_dot = J dq (3-tuple), J and J_dot row-major (9-tuples)."""
    l1, l2, l3 = l
    a1 = q0
    a2 = a1 + q1
    a3 = a2 + q2
    w1 = dq0
    w2 = w1 + dq1
    w3 = w2 + dq2
    c1, s1, c2, s2, c3, s3 = cos(a1), sin(a1), cos(a2), sin(a2), cos(a3), sin(a3)
    x3, y3 = l3 * c3, l3 * s3
    x2, y2 = l2 * c2 + x3, l2 * s2 + y3
    x1, y1 = l1 * c1 + x2, l1 * s1 + y2
    u3, v3 = x3 * w3, y3 * w3
    u2, v2 = l2 * c2 * w2 + u3, l2 * s2 * w2 + v3
    u1, v1 = l1 * c1 * w1 + u2, l1 * s1 * w1 + v2
    J = (-y1, -y2, -y3, x1, x2, x3, 1.0, 1.0, 1.0)
    J_dot = (-u1, -u2, -u3, -v1, -v2, -v3, 0.0, 0.0, 0.0)
    chi_dot = (-y1 * dq0 + -y2 * dq1 + -y3 * dq2, x1 * dq0 + x2 * dq1 + x3 * dq2, dq0 + dq1 + dq2)
    return (x1, y1, a3), chi_dot, J, J_dot


def planar3_kinematics(l, q, dq):
    """chi (101), J = d chi / dq and J-dot for the planar 3R arm as numpy arrays."""
    chi, _, J, J_dot = planar3_kinematics_scalar(tuple(float(x) for x in l), *(float(x) for x in q),
                                                 *(float(x) for x in dq))
    return np.array(chi), np.array(J).reshape(3, 3), np.array(J_dot).reshape(3, 3)


@kernel
def inv3_scalar(m):
    """Inverse of a row-major 3x3 (9 floats) by its adjugate, as 9 floats."""
    a, b, c, d, e, f, g, h, i = m
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    r = 1.0 / det
    return (A * r, (c * h - b * i) * r, (b * f - c * e) * r,
            B * r, (a * i - c * g) * r, (c * d - a * f) * r,
            C * r, (b * g - a * h) * r, (a * e - b * d) * r)


def inv3(m: np.ndarray) -> np.ndarray:
    """Inverse of a 3x3 matrix by its adjugate (no LAPACK call overhead)."""
    return np.array(inv3_scalar(tuple(np.asarray(m, dtype=float).ravel().tolist()))).reshape(3, 3)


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
        self.nominal_k = float(cfg.nominal_mass_factor)
        self._tau_buf = np.zeros(3)
        self.link_lengths = tuple(float(x) for x in cfg.link_lengths_m)
        self._dist_a = np.asarray(cfg.disturbance_amplitude_nm, dtype=float)
        self._dist_w = np.asarray(cfg.disturbance_freq_radps, dtype=float)
        self._dist_p = np.asarray(cfg.disturbance_phase_rad, dtype=float)
        # (amplitude, frequency, phase) per joint, for the kernel
        self.disturbance_params = np.column_stack([self._dist_a, self._dist_w, self._dist_p]).ravel()
        self.has_disturbance = bool(self._dist_a.any())
        self._state: ArmState | None = None
        self._kin: tuple | None = None
        self._applied: np.ndarray | None = None   # the joint torque advance() last held, and its time
        self._applied_t_s = 0.0
        # ArmConfig.drive_timeout_ms in periods: held-torque periods before the brakes engage
        self.drive_timeout_periods = max(1, round(cfg.drive_timeout_ms * 1e-3 / h_s))
        self.reset()

    def reset(self, q0=None) -> None:
        self.world.reset()
        q0 = np.asarray(self.cfg.q0_rad if q0 is None else q0, dtype=float)
        self.skel.setPositions(q0)
        self.skel.setVelocities(np.zeros(3))
        self.ddq = np.zeros(3)
        self.t_s = 0.0
        self.periods = 0   # steps of h integrated, held ones included (t_s = periods h, as floats sum)
        self._state = None
        self._kin = None
        self._joint = None
        self._applied = None
        self._held_periods = 0   # periods integrated with no new command since the last one
        self._set_brakes(0.0, 0.0, 0.0)
        self.braked = False      # the drives' brakes hold the joints (until the next command)
        self._brakes_hold = False  # braked, at rest, and no load can make them slip
        self.braked_periods = 0  # of the last advance_held call's steps, those braked

    def joint_disturbance(self, t_s: float) -> np.ndarray:
        """B_q(t): the bounded external joint disturbance of section 4."""
        return self._dist_a * np.sin(self._dist_w * t_s + self._dist_p)

    def kinematics(self) -> tuple:
        """(q, dq, chi, chi_dot, J, J_dot, q_array, dq_array) at the current step on
        Python floats: q, dq as lists, chi, chi_dot as 3-tuples, J, J_dot row-major
        9-tuples; then q and dq as DART returned them (cached per step)."""
        k = self._kin
        if k is None:
            qa, dqa = self.joint_state()
            q = qa.tolist()
            dq = dqa.tolist()
            k = self._kin = (q, dq) + planar3_kinematics_scalar(self.link_lengths, *q, *dq) + (qa, dqa)
        return k

    def joint_state(self) -> tuple:
        """(q, dq) as DART returned them (arrays, cached per step)."""
        js = self._joint
        if js is None:
            js = self._joint = (self.skel.getPositions(), self.skel.getVelocities())
        return js

    def state(self) -> ArmState:
        """State at the current step as numpy arrays (computed once per step, then cached)."""
        if self._state is None:
            _, _, chi, chi_dot, J, J_dot, q, dq = self.kinematics()
            self._state = ArmState(q, dq, np.array(chi), np.array(chi_dot),
                                   np.array(J).reshape(3, 3), np.array(J_dot).reshape(3, 3))
        return self._state

    def nominal_dynamics(self, q: np.ndarray, dq: np.ndarray):
        """Nominal joint-space M, C dq and g at (q, dq)."""
        sk = self.nominal_skel
        sk.setPositions(q)
        sk.setVelocities(dq)
        return sk.getMassMatrix(), sk.getCoriolisForces(), sk.getGravityForces()

    def nominal_dynamics_scalar(self, gravity: bool = True):
        """``nominal_dynamics`` at the arm's current state on floats: M (row-major, 9
        floats), C dq and g (3 floats each; g None unless ``gravity``). The nominal arm
        differs from the plant only by the factor k on every link's mass (and so inertia),
        and rigid-body dynamics are linear in those: M, C dq and g are k times the
        plant's, read from the plant's skeleton at no set-state cost."""
        sk = self.skel
        k = self.nominal_k
        (m0, m1, m2), (m3, m4, m5), (m6, m7, m8) = sk.getMassMatrix().tolist()
        c0, c1, c2 = sk.getCoriolisForces().tolist()
        M = (k * m0, k * m1, k * m2, k * m3, k * m4, k * m5, k * m6, k * m7, k * m8)
        if gravity:
            g0, g1, g2 = sk.getGravityForces().tolist()
            return M, (k * c0, k * c1, k * c2), (k * g0, k * g1, k * g2)
        return M, (k * c0, k * c1, k * c2), None

    def step(self, tau: np.ndarray, task_force: np.ndarray | None = None) -> None:
        """Apply joint torque tau plus J^T F for an external task force F (operator or
        environment) and the joint disturbance, held over one step."""
        F = None
        if task_force is not None and task_force.any():
            F = task_force.tolist()
        self.step_scalar(*np.asarray(tau, dtype=float).tolist(), F)

    def step_scalar(self, tau0: float, tau1: float, tau2: float, F=None) -> list:
        """``step`` on floats: joint torque (tau0, tau1, tau2), task force F (3 floats, or
        None for none). Returns ddq as a list (also kept as the array ``self.ddq``)."""
        has_f = F is not None
        buf = self._tau_buf
        buf[:] = applied_torque(float(tau0), float(tau1), float(tau2), self.t_s, self.disturbance_params,
                                self.has_disturbance, self.kinematics()[4],
                                tuple(float(x) for x in F) if has_f else (0.0, 0.0, 0.0), has_f)
        return self.advance(buf).tolist()

    def advance(self, joint_torque: np.ndarray) -> np.ndarray:
        """Hold the total joint torque (3, disturbance and J^T F included) over one step.
        Returns ddq (the array ``self.ddq``)."""
        skel = self.skel
        skel.setForces(joint_torque)  # copies it
        self.world.step()
        self.ddq = ddq = skel.getAccelerations()
        self._applied, self._applied_t_s = joint_torque, self.t_s  # a reference: callers own a buffer
        self.t_s = self.t_s + self.h_s
        self.periods += 1
        self._held_periods = 0   # a new command (advance_held restores its count)
        if self.braked:   # a command releases the brakes
            self._set_brakes(0.0, 0.0, 0.0)
            self.braked = False
        self._state = None
        self._kin = None
        self._joint = None
        return ddq

    def advance_held(self, n: int) -> int:
        """n more steps of h with no new command, as a real arm under a late controller:
        the actuators hold the joint torque of the last ``advance`` (operator or environment
        force included, as it was then), and the joint disturbance B_q(t) follows its own
        time. Once no command has come for ``drive_timeout_periods`` (consecutive calls
        count together) the drives' watchdog engages the holding brakes for the rest
        (``_brake``), and ``braked`` is True until the next ``advance`` releases them;
        ``braked_periods`` says how many of this call's steps were braked. Returns the
        steps done (0 before any ``advance``: nothing is held yet)."""
        self.braked_periods = 0
        if n <= 0 or self._applied is None:
            return 0
        n = int(n)
        held_before = self._held_periods
        k = min(n, max(0, self.drive_timeout_periods - held_before))
        if k:
            held = np.array(self._applied, dtype=float)
            if self.has_disturbance:
                held += self.joint_disturbance(self._applied_t_s)   # applied = tau - B_q(t) + J^T F
            for _ in range(k):
                tau = held - self.joint_disturbance(self.t_s) if self.has_disturbance else held
                self.advance(tau)   # keeps tau (= held - B_q(t)) as the torque applied last
        self._held_periods = held_before + k
        if n > k:
            self._brake(n - k)
        self.braked_periods = n - k
        return n

    def _brakes_hold_statically(self) -> bool:
        load = np.abs(self.skel.getGravityForces()) + np.abs(self._dist_a)
        return bool((load < np.asarray(self.cfg.brake_torque_nm)).all())

    def _set_brakes(self, t0: float, t1: float, t2: float) -> None:
        skel = self.skel
        for i, t in enumerate((t0, t1, t2)):
            skel.getDof(i).setCoulombFriction(t)

    def _brake(self, n: int) -> None:
        """n periods with the holding brakes engaged: the drives' torque is off and each
        joint takes up to ``brake_torque_nm`` of Coulomb friction (DART's joint friction
        constraint, solved with the dynamics), so the arm slides to rest and then holds
        against gravity, or slips where a load exceeds the brake. The joint disturbance
        B_q(t) goes on; the task force of the last command is not held (it belonged to a
        state the arm has left).

        Once at rest with every joint's largest load (gravity there plus the disturbance's
        amplitude) below its brake, nothing moves until the brakes are released, so the
        remaining periods are not integrated: integrating them would cost the side's step
        that resumes from a long stall a stall of its own (measured: see
        common/tools/bench/BENCHMARKS.md, "Plant and control")."""
        if not self.braked:
            self._set_brakes(*self.cfg.brake_torque_nm)
            self.braked = True
            self._brakes_hold = False
        skel, world = self.skel, self.world
        zero = np.zeros(3)
        m = 0
        while m < n and not self._brakes_hold:
            skel.setForces(-self.joint_disturbance(self.t_s) if self.has_disturbance else zero)
            world.step()
            self.t_s = self.t_s + self.h_s
            m += 1
            if np.abs(skel.getVelocities()).max() < 1e-9 and self._brakes_hold_statically():
                skel.setVelocities(zero)
                self._brakes_hold = True
        for _ in range(n - m):   # held at rest: t_s as the same float sum as the steps
            self.t_s = self.t_s + self.h_s
        self.ddq = zero if self._brakes_hold else skel.getAccelerations()
        self.periods += n
        self._held_periods += n
        self._state = None
        self._kin = None
        self._joint = None


@kernel
def applied_torque(tau0, tau1, tau2, t_s, disturbance_params, has_disturbance, J, F, has_f):
    """The joint torque the plant receives over a step: tau - B_q(t) (section 4's joint
    disturbance, amplitude a, frequency w, phase p per joint) + J^T F for a task force F."""
    if has_disturbance:
        d = disturbance_params
        tau0 = tau0 - d[0] * sin(d[1] * t_s + d[2])
        tau1 = tau1 - d[3] * sin(d[4] * t_s + d[5])
        tau2 = tau2 - d[6] * sin(d[7] * t_s + d[8])
    if has_f:
        f0, f1, f2 = F
        tau0 = tau0 + (J[0] * f0 + J[3] * f1 + J[6] * f2)
        tau1 = tau1 + (J[1] * f0 + J[4] * f1 + J[7] * f2)
        tau2 = tau2 + (J[2] * f0 + J[5] * f1 + J[8] * f2)
    return tau0, tau1, tau2

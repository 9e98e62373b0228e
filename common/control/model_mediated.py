"""Model-mediated teleoperation (Mitra and Niemeyer, IJRR 27(2) 2008): no delay in the force loop.

The slave estimates the surface it touches from its own position and its (sensed or
sensorless) force, ``SurfaceEstimator``: the surface's unit normal n (into it), its offset
c = n . p on it and its stiffness K, and sends them in its packet's ``model`` field. The master
renders that model at once from its own position, ``ModelMaster``: F_r = -(K d + B max(v_n, 0)) n
at depth d = n . x_m - c > 0, so contact is felt when the master reaches the modelled surface,
at any delay. A model update changes the energy U = 1/2 K d^2 stored under the hand. The master
measures what the operator has put into it, E_op = integral of F_h . v_m (its force sensor), and
takes an update only while U stays within E_op + ``model_tank_j``; past that the modelled
surface is placed at the depth that holds just that much and follows the model as the hand lets
it. Whatever the model does, the hand then gets back at most what it gave, plus the reserve:
min E_op >= -``model_tank_j``. The slave follows
the master's delayed motion as in position-force (its commanded velocity and drift); the master
sends the model it renders in its own packet, and while the master is inside it at depth d_r the
slave's reference along n is its own estimate's surface plus d_r, so it presses with the force
the hand feels (K d_r), bounded to ``model_max_force_n`` when the model is wrong (``ModelSlave``).
"""
from __future__ import annotations

import math

from common.control.architecture import NO_MODEL, MasterCoupling, _clip
from common.control.position_force import VelocityCommandSlave
from common.kinds import ArchitectureKind, Variant

# the surface's depth must vary this much (m, weighted std) before its offset is fitted with
# its stiffness; below it the offset from the contact's onset is kept and K alone is fitted
FIT_SPREAD_M = 0.0005
# the smallest stiffness that counts as a surface (N/m), and the largest the estimate gives
MIN_STIFFNESS_NPM = 10.0
MAX_STIFFNESS_NPM = 1e5
# K alone is fitted only from a mean depth past this (m): nearer the onset it is ill-conditioned
MIN_FIT_DEPTH_M = 0.0003


class SurfaceEstimator:
    """The slave's online estimate of a surface from (p, F): exponentially weighted least squares.

    In contact (|F| above ``contact_force_n``) the normal is the direction of -F, low-passed; the
    normal force F_n = |F| is fitted as F_n = K (s - c) with s = n . p over the samples of the
    last ``memory_s``: K and c together while s varies (``FIT_SPREAD_M``), else K with c from the
    contact's onset. Each new contact starts from its own onset (the surface may have moved); out
    of contact, the slave beyond the modelled surface with no force moves the surface to it.

    Parameters
    ----------
    h_s : float
        Sampling period (s).
    memory_s : float
        Time constant of the forgetting (s).
    contact_force_n : float
        Force magnitude above which the slave is in contact (N).
    """

    def __init__(self, h_s: float, memory_s: float, contact_force_n: float):
        self.h_s = h_s
        self.lam = math.exp(-h_s / memory_s)
        self.contact_force_n = contact_force_n
        self.n = (0.0, 0.0)
        self.c = 0.0
        self.k = 0.0
        self.in_contact = False
        self._sums = [0.0] * 5  # weighted: 1, s, s^2, F, F s

    @property
    def model(self) -> tuple:
        """(n_x, n_y, c, K, B) for the packet; ``NO_MODEL`` before any contact."""
        if self.k < MIN_STIFFNESS_NPM:
            return NO_MODEL
        return (self.n[0], self.n[1], self.c, self.k, 0.0)

    def step(self, p, f) -> tuple:
        """Take one sample.

        Parameters
        ----------
        p : sequence of float
            The slave's position (x, y; m).
        f : sequence of float
            The force on the slave from what it touches (x, y; N), pointing out of the surface.

        Returns
        -------
        tuple of 5 float
            The model after the sample (``model``).
        """
        mag = math.hypot(f[0], f[1])
        if mag > self.contact_force_n:
            nx, ny = -f[0] / mag, -f[1] / mag
            if not self.in_contact:
                self.n = (nx, ny)
                self.c = nx * p[0] + ny * p[1]  # the onset: the surface is here
                self._sums = [0.0] * 5
            else:
                a = 1.0 - self.lam
                mx, my = self.n[0] + a * (nx - self.n[0]), self.n[1] + a * (ny - self.n[1])
                m = math.hypot(mx, my)
                self.n = (mx / m, my / m)
            self.in_contact = True
            s = self.n[0] * p[0] + self.n[1] * p[1]
            S = self._sums
            lam = self.lam
            for i, v in enumerate((1.0, s, s * s, mag, mag * s)):
                S[i] = lam * S[i] + v
            mean_s = S[1] / S[0]
            var_s = max(S[2] / S[0] - mean_s * mean_s, 0.0)
            if var_s > FIT_SPREAD_M ** 2:
                det = S[0] * S[2] - S[1] * S[1]
                k = (S[0] * S[4] - S[1] * S[3]) / det
                if MIN_STIFFNESS_NPM < k <= MAX_STIFFNESS_NPM:
                    self.k = k
                    self.c = (S[1] * k - S[3]) / (S[0] * k)  # from K S1 - K c S0 = S3
                    return self.model
            d = mean_s - self.c
            if d > MIN_FIT_DEPTH_M:
                self.k = min((S[3] / S[0]) / d, MAX_STIFFNESS_NPM)
        else:
            self.in_contact = False
            if self.k >= MIN_STIFFNESS_NPM:
                s = self.n[0] * p[0] + self.n[1] * p[1]
                if s > self.c:  # the slave is beyond the modelled surface and touches nothing
                    self.c = s
        return self.model


class ModelMaster(MasterCoupling):
    """The master's port: renders the slave's surface model at once, its updates bounded by the
    operator's energy (module docstring).

    Parameters
    ----------
    cfg : ArchitectureConfig
        The ``[architecture]`` section (``render_limit_n``, ``model_tank_j``: the reserve, J;
        ``port_velocity_cutoff_hz``).
    h_s : float
        Sampling period (s).
    damping_nspm : sequence of 2 float
        The master's own damping injection (x, y; N s/m); unused here.
    """

    def __init__(self, cfg, h_s: float, damping_nspm=(0.0, 0.0)):
        super().__init__(cfg, h_s, damping_nspm)
        self.rendered = NO_MODEL  # the model under the hand: n_x, n_y, c, K, B
        self.operator_energy_j = 0.0  # E_op as the master measures it
        self.energy_j = cfg.model_tank_j  # the budget an update may fill: reserve + E_op - U

    @staticmethod
    def stored_j(model, x) -> float:
        """The energy a model's spring holds at a position.

        Parameters
        ----------
        model : tuple of 5 float
            (n_x, n_y, c, K, B): unit normal, offset (m), stiffness (N/m), damping (N s/m).
        x : sequence of float
            The master's position (x, y; m).

        Returns
        -------
        float
            1/2 K d^2 at depth d = n . x - c > 0 (J); 0 outside or without a model.
        """
        d = model[0] * x[0] + model[1] * x[1] - model[2]
        return 0.5 * model[3] * d * d if d > 0.0 and model[3] > 0.0 else 0.0

    def _update(self, target, x) -> None:
        """Move the rendered model to ``target`` as far as the budget allows at position ``x``."""
        if target == self.rendered or target[3] <= 0.0:
            return
        budget = max(self.cfg.model_tank_j + self.operator_energy_j, 0.0)
        if self.stored_j(target, x) <= budget:
            self.rendered = target
            return
        # the target would hold more under the hand than it gave: its surface is placed at the
        # depth that holds the budget, and follows the target as the hand lets it
        nx, ny, _, k, b = target
        depth = math.sqrt(2.0 * budget / k)
        self.rendered = (nx, ny, nx * x[0] + ny * x[1] - depth, k, b)

    def step(self, x_hat, x_peer, peer_force, peer_wave, peer_energy_j: float, safe: bool, peer_model=None,
             operator_force=None):
        """The master's reference and the model's force.

        Parameters
        ----------
        x_hat : sequence of 6 float
            The master's estimate (chi^, chi_dot^).
        x_peer : sequence of 6 float
            The slave's state from the link (its phi stays position-coupled).
        peer_force, peer_wave, peer_energy_j
            Unused (the slave's force is not rendered: its model is).
        safe : bool
            No fresh packet: the model last received is still rendered (it is local).
        peer_model : tuple of 5 float
            The slave's newest model (``NO_MODEL``: none yet).
        operator_force : sequence of float
            F_h as the master's force sensor reads it (N): its power into the master is E_op.

        Returns
        -------
        x_d : tuple of 6 float
            The master's reference: its own pose in (x, y) (compensated and damped), phi the slave's.
        force : tuple of 3 float
            The rendered force F_r (N, N, 0).
        """
        a = self._v_a
        self._v[0] += a * (x_hat[3] - self._v[0])
        self._v[1] += a * (x_hat[4] - self._v[1])
        v = (self._v[0], self._v[1])
        x = (x_hat[0], x_hat[1])
        if operator_force is not None:
            self.operator_energy_j += self.h_s * (operator_force[0] * x_hat[3] + operator_force[1] * x_hat[4])
        if peer_model is not None:
            self._update(tuple(peer_model), x)
        nx, ny, c, k, b = self.rendered
        d = nx * x[0] + ny * x[1] - c
        f = (0.0, 0.0)
        if k > 0.0 and d > 0.0:
            vn = nx * v[0] + ny * v[1]
            mag = k * d + b * max(vn, 0.0)
            m = self.cfg.render_limit_n
            f = (_clip(-mag * nx, m), _clip(-mag * ny, m))
        self.port.add(-(f[0] * v[0] + f[1] * v[1]))
        self.f_r = f
        self.energy_j = self.cfg.model_tank_j + self.operator_energy_j - self.stored_j(self.rendered, x)
        return (x_hat[0], x_hat[1], x_peer[2], x_hat[3], x_hat[4], x_peer[5]), (f[0], f[1], 0.0)

    def render(self, v, peer_force, peer_wave) -> tuple:
        """Not used: the model master renders its model in ``step``, from its own position.

        Parameters
        ----------
        v, peer_force, peer_wave
            As ``MasterCoupling.render``.

        Returns
        -------
        tuple
            Never: it raises ``NotImplementedError``.
        """
        raise NotImplementedError("ModelMaster renders its model in step")


class ModelSlave(VelocityCommandSlave):
    """The slave's port: follows the master's motion (``VelocityCommandSlave``), estimates the
    surface it touches and bounds its own push on it.

    Parameters
    ----------
    cfg : ArchitectureConfig
        The ``[architecture]`` section (``model_*``).
    h_s : float
        Sampling period (s).
    x0 : sequence of float
        The slave's start pose (x, y first; m).
    """

    def __init__(self, cfg, h_s: float, x0):
        super().__init__(cfg, h_s, x0)
        self.estimator = SurfaceEstimator(h_s, cfg.model_memory_s, cfg.model_contact_force_n)
        self._press = None  # the reference's depth while the master presses into its model (m)

    def step(self, x_d, peer_wave, peer_energy_j: float, force_e, safe: bool, own=None, peer_model=None):
        """``VelocityCommandSlave.step``, then the estimate from ``own`` and ``force_e``; while the
        master is inside the model it renders (``peer_model``) at depth d_r, the reference along n
        is the estimated surface plus d_r (plus the admittance's push); its depth is bounded to
        ``model_max_force_n`` / K (``x_sd`` moved with it).

        Parameters
        ----------
        x_d : sequence of 6 float
            The master's state from the link.
        peer_wave, peer_energy_j
            As ``SlaveCoupling.step`` (unused here).
        force_e : sequence of 3 float
            The slave's sensed (or estimated) F_e (N).
        safe : bool
            The slave is in its safe state.
        own : sequence of 6 float, optional
            The slave's own estimate (chi^, chi_dot^): the estimator's position.
        peer_model : tuple of 5 float, optional
            The model the master renders, from the link.

        Returns
        -------
        x_d, x_d_next : tuple of 6 float
            The slave controller's reference for j and j + 1.
        """
        xd, xdn = super().step(x_d, peer_wave, peer_energy_j, force_e, safe)
        if own is not None:
            self.model = self.estimator.step((own[0], own[1]), (force_e[0], force_e[1]))
        nx, ny, c, k, _ = self.model
        if k <= 0.0:
            return xd, xdn
        s = nx * self.x_sd[0] + ny * self.x_sd[1]
        target = s
        if peer_model is not None and peer_model[3] > 0.0:
            d_r = peer_model[0] * x_d[0] + peer_model[1] * x_d[1] - peer_model[2]
            if d_r > 0.0:
                # the master presses into its model with K_r d_r: press the surface as deep, and
                # push the reference on by the force still missing (an admittance: the slave's
                # servo is soft against a stiff surface)
                f_target = peer_model[3] * d_r
                f_n = -(nx * force_e[0] + ny * force_e[1])
                if self._press is None:
                    self._press = s - c
                self._press += self.h_s * self.cfg.model_admittance_mpns * (f_target - f_n)
                self._press = min(max(self._press, d_r), d_r + self.cfg.model_max_force_n / k)
                target = c + self._press
            else:
                self._press = None
        target = min(target, c + self.cfg.model_max_force_n / k)
        if target != s:
            self.x_sd[0] += (target - s) * nx
            self.x_sd[1] += (target - s) * ny
            xd = (self.x_sd[0], self.x_sd[1]) + tuple(xd[2:])
            xdn = (self.x_sd[0] + self.h_s * xd[3], self.x_sd[1] + self.h_s * xd[4]) + tuple(xdn[2:])
        return xd, xdn


KIND = ArchitectureKind(
    name="model-mediated",
    master_coupling=ModelMaster,
    slave_coupling=ModelSlave,
    variants=(
        Variant("mmt", "model-mediated", ("architecture.kind=model-mediated", "architecture.passivity=off"),
                table="contact"),
        Variant("mmt-push", "model-mediated, push (force-source operator)", (
            "architecture.kind=model-mediated", "architecture.passivity=off", "operator.profile=push"),
            table="contact"),
        Variant("mmt-sensorless", "model-mediated, sensorless F_e (reaction force observer)", (
            "architecture.kind=model-mediated", "architecture.passivity=off", "architecture.force_source=observer"),
            table="contact"),
    ),
)

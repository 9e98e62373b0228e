"""Bilateral architectures (Lawrence, IEEE TRA 1993) and the passivity layer, per side.

- ``position-position`` (the paper's): each side tracks the other's delayed state; the
  packets' force channel is carried but unused (``MasterCoupling``/``SlaveCoupling`` are not
  built: the step is exactly the paper's).
- ``position-force``: the slave tracks the master's delayed motion; the master has no
  position reference in (x, y) (its controller compensates its dynamics and damps it; phi
  stays position-coupled) and renders
  the slave's interaction force F_e (received, newest) on top of the operator's F_h.
  ``passivity = "tdpa"``: the time-domain passivity approach (``common.control.passivity``)
  at both ports: an impedance-type controller on the rendered force at the master, an
  admittance-type one on the slave's commanded velocity, each with its own flow's observer.
- ``wave``: wave variables (Niemeyer and Slotine) with impedance b on (x, y): the master
  renders -F_m but its b v_m part (that is its own damping injection), the slave integrates
  the commanded velocity; passive for any constant delay when implemented exactly.

Ports (x, y): master flow v_m (its velocity estimate), effort F_r (the force rendered on
it); power into the channel P_m = -F_r . v_m. Slave flow v_sd (its commanded velocity),
effort f_s = -F_e (its push on the environment); power into the channel P_s = -f_s . v_sd.
The right flow (master -> slave) enters at the master (P_m > 0) and leaves at the slave;
the left flow the other way. Channel energy of a flow: W = reserve + E_in(remote, newest)
- E_out(local) (J; the left flow also + what the master's damping dissipated, with
``refill_from_damping``), recorded on and off; the controllers act only with ``tdpa``.
Drift: the slave's commanded velocity adds drift_gain (x_m - x_sd) (Chawda and O'Malley;
Coelho et al.), which the admittance controller limits like the rest.
Pure objects: ``step`` takes the side's inputs and returns its outputs; no I/O, no clock.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from common.control.passivity import PortEnergy, limit_output_force, limit_output_velocity
from common.errors import ConfigError, positive
from common.kinds import ARCHITECTURES, CONTROLLERS


@dataclass
class ArchitectureConfig:
    """The ``[architecture]`` section: what crosses the channel and what each side does with it.
    ``kind`` is a registered architecture kind (``common.kinds``): position-position,
    position-force, wave."""
    kind: str = "position-position"
    passivity: Literal["off", "tdpa"] = "off"
    # the slave's F_e: measured (a force sensor feeds it to its observer as a known input,
    # so the controller does not fight it: the paper's slave, a soft servo at the wall, about
    # 20 N/m) or lumped (F_e is part of the slave's Theta and its disturbance compensation
    # pushes back: the slave holds the master's position, a disturbance-observer servo)
    slave_force_input: Literal["measured", "lumped"] = "measured"
    # the slave's reported interaction force: sensor = F_e + white noise + a constant bias;
    # observer = sensorless, the reaction force observer on the slave's lumped disturbance
    # estimate (``reaction_force``; needs slave_force_input = lumped)
    force_source: Literal["sensor", "observer"] = "sensor"
    force_noise_std_n: float = 0.0
    force_bias_n: tuple[float, float] = (0.0, 0.0)
    # rendered force = force_scale * received F_e, each component bounded by render_limit_n
    force_scale: float = 1.0
    render_limit_n: float = 100.0
    # tdpa: initial energy of each flow's tank (J); 0 = strict (the slave starves at contact)
    energy_reserve_j: float = 0.5
    # tdpa: credit the energy the master's own damping injection dissipates (h B |v_m|^2,
    # B = controller.master.damping) to the left flow's tank (Franken et al.'s two-layer
    # refill by local dissipation): energy the master's controller takes out of the operator
    # may be returned by the rendered force
    refill_from_damping: bool = True
    # slave drift compensation towards the master's received position (1/s)
    drift_gain_per_s: float = 2.0
    # model-mediated: the slave's surface estimate forgets with this time constant (s), takes
    # contact above this force (N), and bounds its own push on the modelled surface (N); the
    # master's model updates draw on a tank (J) refilled by its damping's dissipation
    model_memory_s: float = 0.2
    model_contact_force_n: float = 0.5
    model_max_force_n: float = 60.0
    model_tank_j: float = 0.02
    # model-mediated: the slave's reference advances by this per newton of force still missing (m/s/N)
    model_admittance_mpns: float = 0.002
    # wave variables: impedance b (N s/m). The b v_m part of the master's wave force is its
    # own damping injection (controller.master.damping, 40: keep them equal); rendered
    # explicitly through the velocity estimate it drove the master's light x-phi mode
    # (0.014 kg) unstable
    wave_impedance_nspm: float = 40.0
    # first-order low-pass on the velocities at the ports: the master's estimate (the wave's
    # b v_m, the passivity controller's alpha v_m) and the slave's commanded velocity from the
    # master's received one (noise splits into E_in and E_out and drains the tanks); 0 = off
    port_velocity_cutoff_hz: float = 20.0
    # wave: first-order low-pass on the slave's force in its wave transform (0 = off): the
    # undelayed loop f_s -> v_sd = (sqrt(2b) u - f_s)/b -> slave -> wall has gain K_wall/b
    wave_force_cutoff_hz: float = 0.0

    def __post_init__(self):
        positive("force_noise_std_n", self.force_noise_std_n, allow_zero=True)
        if not all(math.isfinite(b) for b in self.force_bias_n):
            raise ConfigError("force_bias_n", f"must be finite, got {self.force_bias_n}")
        positive("force_scale", self.force_scale, allow_zero=True)
        positive("render_limit_n", self.render_limit_n)
        positive("energy_reserve_j", self.energy_reserve_j, allow_zero=True)
        positive("drift_gain_per_s", self.drift_gain_per_s, allow_zero=True)
        positive("wave_impedance_nspm", self.wave_impedance_nspm)
        positive("wave_force_cutoff_hz", self.wave_force_cutoff_hz, allow_zero=True)
        positive("port_velocity_cutoff_hz", self.port_velocity_cutoff_hz, allow_zero=True)
        positive("model_memory_s", self.model_memory_s)
        positive("model_contact_force_n", self.model_contact_force_n)
        positive("model_max_force_n", self.model_max_force_n)
        positive("model_tank_j", self.model_tank_j, allow_zero=True)
        positive("model_admittance_mpns", self.model_admittance_mpns, allow_zero=True)
        if self.force_source == "observer" and self.slave_force_input != "lumped":
            raise ConfigError("force_source", "observer needs slave_force_input = 'lumped' (F_e must be in "
                              "the slave's Theta to be estimated from it)")
        kind = ARCHITECTURES.get(self.kind)
        if self.passivity == "tdpa" and not kind.supports_tdpa:
            tdpa = [k.name for k in ARCHITECTURES.all() if k.supports_tdpa]
            raise ConfigError("passivity", f"tdpa is for kind = {' or '.join(map(repr, tdpa))}, "
                              f"got kind = {self.kind!r}")


def reaction_force(M, g, dq, J, theta_hat, tau_prev, k: float, joint_damping: float) -> tuple:
    """Sensorless F_e: the reaction force observer (Ohnishi, Shibata, Murakami, IEEE/ASME TMech
    1996; Katsura, Matsumoto, Ohnishi, IEEE TIE 2007): the lumped disturbance estimate minus its
    identified free-space part, through the identified task inertia. With Theta = chi'' - f - H u
    for the nominal model (masses x k: f = J' q' - J M^-1 C q', H u = J M^-1 J^T u / k) and the
    identified arm M q'' + C q' + g = tau - d q' + J^T F_e:
    Theta_free = J M^-1 ((1 - 1/k) tau - g - d q'), and
    F_e^ = J^-T M J^-1 (Theta^ - Theta_free) = J^-T (M J^-1 Theta^ - (1 - 1/k) tau + g + d q').
    M, g: joint mass matrix and gravity forces (3x3, 3); J task Jacobian (3x3); tau_prev: the
    controller's joint torque of the last step. Returns (F_x, F_y, 0): the wall acts in (x, y).

    Parameters
    ----------
    M : ndarray, shape (3, 3)
        The identified arm's joint mass matrix (kg m^2).
    g : ndarray, shape (3,)
        Its gravity joint forces (N m).
    dq : ndarray, shape (3,)
        Joint velocities q' (rad/s).
    J : ndarray, shape (3, 3)
        The task Jacobian.
    theta_hat : array_like, shape (3,)
        The observer's lumped disturbance estimate Theta^ (m/s^2, m/s^2, rad/s^2).
    tau_prev : array_like, shape (3,)
        The controller's joint torque of the last step (N m).
    k : float
        The nominal mass factor: the nominal model's masses are k times the arm's.
    joint_damping : float
        The identified joint damping d (N m s/rad).

    Returns
    -------
    tuple of 3 float
        F_e^ = (F_x, F_y, 0) (N, N, N m).
    """
    Ji = np.linalg.inv(J)
    w = M @ (Ji @ np.asarray(theta_hat)) - (1.0 - 1.0 / k) * np.asarray(tau_prev) + g + joint_damping * dq
    f = Ji.T @ w
    return (float(f[0]), float(f[1]), 0.0)


# the packet's model field without a model (``common.wire.packet``: stiffness 0)
NO_MODEL = (0.0, 0.0, 0.0, 0.0, 0.0)


def _clip(x: float, m: float) -> float:
    return -m if x < -m else m if x > m else x


class MasterCoupling:
    """The master's port: what it tracks and what it renders (see the module docstring). An
    architecture kind's master subclasses it with ``render``, the force before its limits.

    Parameters
    ----------
    cfg : ArchitectureConfig
        The ``[architecture]`` section.
    h_s : float
        Sampling period h (s).
    damping_nspm : sequence of 2 float, optional
        The master's local damping in (x, y) (N s/m), whose dissipation refills the left flow
        with ``refill_from_damping``.
    """

    def __init__(self, cfg: ArchitectureConfig, h_s: float, damping_nspm=(0.0, 0.0)):
        self.cfg = cfg
        self.h_s = h_s
        self.port = PortEnergy(h_s)
        # the master's local damping (x, y), whose dissipation refills the left flow
        self.damping = (float(damping_nspm[0]), float(damping_nspm[1])) if cfg.refill_from_damping \
            else (0.0, 0.0)
        self.refill_j = 0.0
        fc = cfg.port_velocity_cutoff_hz
        self._v_a = 1.0 - math.exp(-2.0 * math.pi * fc * h_s) if fc > 0 else 1.0
        self._v = [0.0, 0.0]
        self.tdpa = cfg.passivity == "tdpa"
        self.u = (0.0, 0.0)
        self.f_r = (0.0, 0.0)
        self.energy_j = cfg.energy_reserve_j  # W of the left flow (at the master)
        self.alpha = 0.0

    def step(self, x_hat, x_peer, peer_force, peer_wave, peer_energy_j: float, safe: bool, peer_model=None,
             operator_force=None):
        """-> (x_d, rendered force F_r (3)). x_hat: own (chi^, chi_dot^); x_peer: the slave's
        state from the link (its phi stays position-coupled); the rest from the link.

        Parameters
        ----------
        x_hat : sequence of 6 float
            The master's own estimate (chi^, chi_dot^) (m, m, rad; m/s, m/s, rad/s).
        x_peer : sequence of 6 float
            The slave's state from the link, as ``x_hat``.
        peer_force : sequence of 3 float
            The slave's reported F_e, newest (N, N, N m).
        peer_wave : sequence of 2 float
            The slave's wave variable w, newest (sqrt(W)).
        peer_energy_j : float
            The slave's E_in of the left flow so far (J).
        safe : bool
            The master is in its safe state: nothing is rendered.
        peer_model : tuple of 5 float, optional
            The slave's surface model from the link; read by the model-mediated master only.
        operator_force : sequence of float, optional
            F_h from the master's force sensor (N); read by the model-mediated master only.

        Returns
        -------
        x_d : tuple of 6 float
            The master's reference: its own (x, y) state, the slave's phi and phi rate.
        F_r : tuple of 3 float
            The rendered force (N, N, 0), after ``render_limit_n`` and, with ``tdpa``, the
            passivity controller.
        """
        cfg = self.cfg
        a = self._v_a
        self._v[0] += a * (x_hat[3] - self._v[0])
        self._v[1] += a * (x_hat[4] - self._v[1])
        v = (self._v[0], self._v[1])
        if safe:  # no fresh packet: render nothing
            f = (0.0, 0.0)
            self.u = (0.0, 0.0)
        else:
            f = self.render(v, peer_force, peer_wave)
        m = cfg.render_limit_n
        f = (_clip(f[0], m), _clip(f[1], m))
        # left flow: W = reserve + E_in(slave) + refill - E_out(master); output this step h F_r . v
        self.refill_j += self.h_s * (self.damping[0] * v[0] * v[0] + self.damping[1] * v[1] * v[1])
        w = cfg.energy_reserve_j + peer_energy_j + self.refill_j - self.port.e_out_j
        if self.tdpa:
            f, self.alpha = limit_output_force(f, v, w, self.h_s)
        self.port.add(-(f[0] * v[0] + f[1] * v[1]))
        self.energy_j = cfg.energy_reserve_j + peer_energy_j + self.refill_j - self.port.e_out_j
        self.f_r = f
        # no position reference in (x, y): the controller compensates and damps; phi tracks the slave's
        return (x_hat[0], x_hat[1], x_peer[2], x_hat[3], x_hat[4], x_peer[5]), (f[0], f[1], 0.0)

    def render(self, v, peer_force, peer_wave) -> tuple:
        """The force (x, y; N) to render on the master before its limits; may set ``self.u``, the
        wave the master sends. v: its port velocity (m/s); the rest as received from the slave.

        Parameters
        ----------
        v : tuple of 2 float
            The master's port velocity v_m, low-passed (m/s).
        peer_force : sequence of 3 float
            The slave's reported F_e (N, N, N m).
        peer_wave : sequence of 2 float
            The slave's wave variable w (sqrt(W)).

        Returns
        -------
        tuple of 2 float
            The force to render in (x, y) (N).
        """
        raise NotImplementedError

    @property
    def send_energy_j(self) -> float:
        return self.port.e_in_j


class SlaveCoupling:
    """The slave's port: the reference it tracks from the master's (see the module docstring).
    An architecture kind's slave subclasses it with ``commanded_velocity``.

    Parameters
    ----------
    cfg : ArchitectureConfig
        The ``[architecture]`` section.
    h_s : float
        Sampling period h (s).
    x0 : sequence of float
        The slave's initial task state (chi, chi_dot); its (x, y) (m) start the commanded
        position x_sd.
    """

    def __init__(self, cfg: ArchitectureConfig, h_s: float, x0):
        self.cfg = cfg
        self.h_s = h_s
        self.port = PortEnergy(h_s)
        self.tdpa = cfg.passivity == "tdpa"
        self.x_sd = [float(x0[0]), float(x0[1])]
        fc = cfg.port_velocity_cutoff_hz
        self._v_a = 1.0 - math.exp(-2.0 * math.pi * fc * h_s) if fc > 0 else 1.0
        self.w = (0.0, 0.0)
        self.model = NO_MODEL  # the surface model the slave sends (model-mediated only)
        self.v_sd = (0.0, 0.0)
        self.energy_j = cfg.energy_reserve_j  # W of the right flow (at the slave)
        self.beta = 0.0

    def step(self, x_d, peer_wave, peer_energy_j: float, force_e, safe: bool, own=None, peer_model=None):
        """-> (x_d, x_d_next) for the slave's controller. x_d: the master's state from the
        link; force_e: the slave's (sensed) F_e.

        Parameters
        ----------
        x_d : sequence of 6 float
            The master's state from the link (m, m, rad; m/s, m/s, rad/s).
        peer_wave : sequence of 2 float
            The master's wave variable u, newest (sqrt(W)).
        peer_energy_j : float
            The master's E_in of the right flow so far (J).
        force_e : sequence of 3 float
            The slave's sensed F_e (N, N, N m).
        safe : bool
            The slave is in its safe state: the commanded velocity is 0.
        own : sequence of 6 float, optional
            The slave's own estimate (chi^, chi_dot^); read by the model-mediated slave only.
        peer_model : tuple of 5 float, optional
            The model the master renders, from the link; read by the model-mediated slave only.

        Returns
        -------
        x_d : tuple of 6 float
            The slave's reference at j: (x_sd, y_sd) and v_sd in (x, y), the master's phi and
            phi rate.
        x_d_next : tuple of 6 float
            The reference at j + 1, one step of h ahead.
        """
        cfg, h = self.cfg, self.h_s
        fs = (-force_e[0], -force_e[1])  # the slave's push on its environment
        k = cfg.drift_gain_per_s
        drift = (k * (x_d[0] - self.x_sd[0]), k * (x_d[1] - self.x_sd[1]))
        if safe:
            v = (0.0, 0.0)
            self.w = (0.0, 0.0)
        else:
            v = self.commanded_velocity(x_d, peer_wave, fs, drift)
        # right flow: W = reserve + E_in(master) - E_out(slave); output this step h f_s . v
        w = cfg.energy_reserve_j + peer_energy_j - self.port.e_out_j
        if self.tdpa:
            v, self.beta = limit_output_velocity(v, fs, w, h)
        self.port.add(-(fs[0] * v[0] + fs[1] * v[1]))
        self.energy_j = cfg.energy_reserve_j + peer_energy_j - self.port.e_out_j
        self.v_sd = v
        self.x_sd[0] += h * v[0]
        self.x_sd[1] += h * v[1]
        xd = (self.x_sd[0], self.x_sd[1], x_d[2], v[0], v[1], x_d[5])
        xdn = (self.x_sd[0] + h * v[0], self.x_sd[1] + h * v[1], x_d[2] + h * x_d[5], v[0], v[1], x_d[5])
        return xd, xdn

    def commanded_velocity(self, x_d, peer_wave, fs, drift) -> tuple:
        """The slave's commanded velocity (x, y; m/s) before the passivity controller; may set
        ``self.w``, the wave the slave sends. x_d: the master's state from the link; fs: the
        slave's push on its environment (N); drift: the drift compensation's velocity (m/s).

        Parameters
        ----------
        x_d : sequence of 6 float
            The master's state from the link (m, m, rad; m/s, m/s, rad/s).
        peer_wave : sequence of 2 float
            The master's wave variable u (sqrt(W)).
        fs : tuple of 2 float
            f_s = -F_e, the slave's push on its environment (N).
        drift : tuple of 2 float
            The drift compensation's velocity drift_gain (x_m - x_sd) (m/s).

        Returns
        -------
        tuple of 2 float
            The commanded velocity v_sd in (x, y) (m/s).
        """
        raise NotImplementedError

    @property
    def send_energy_j(self) -> float:
        return self.port.e_in_j


class ForceChannel:
    """One side's force channel per step, shared by the lockstep and the real-time side loop:
    the slave senses its F_e (noise, bias) and reports it; under position-force or wave the
    side's coupling (``MasterCoupling``/``SlaveCoupling``) sets its reference and, on the
    master, the rendered force. ``extra`` is what the side's packet carries (force, wave,
    energy_j); ``record`` is (F_r (3), W of the flow this side observes) for traces.

    Parameters
    ----------
    scenario : Scenario
        The run's settings (architecture, arm, controller, h).
    side : {"master", "slave"}
        Which side's channel this is.
    x0 : sequence of float
        The side's initial task state (chi, chi_dot); the slave's coupling starts x_sd at its
        (x, y) (m).
    rng : numpy.random.Generator or None, optional
        The source of the force sensor's noise; needed when ``force_noise_std_n`` > 0.
    """

    def __init__(self, scenario, side: str, x0, rng=None):
        arch = scenario.architecture
        self.side = side
        kind = ARCHITECTURES.get(arch.kind)
        self._observer = arch.force_source == "observer" and side == "slave"
        self._k = scenario.arm.nominal_mass_factor
        self._joint_damping = scenario.arm.joint_damping_nms_per_rad
        self.estimate: tuple = (0.0, 0.0, 0.0)
        self._std = arch.force_noise_std_n
        self._bias = arch.force_bias_n
        self._rng = rng
        self.coupling = None
        if side == "master" and kind.master_coupling is not None:
            ctrl = scenario.controller
            damping = CONTROLLERS.get(ctrl.kind).local_damping_nspm(ctrl, side)
            self.coupling = kind.master_coupling(arch, scenario.h_s, tuple(damping)[:2])
        elif side == "slave" and kind.slave_coupling is not None:
            self.coupling = kind.slave_coupling(arch, scenario.h_s, x0)
        self.coupled = self.coupling is not None
        self.extra: tuple = ((0.0, 0.0, 0.0), (0.0, 0.0), 0.0, NO_MODEL)
        self.record: tuple = ((0.0, 0.0, 0.0), math.nan)
        self.sent_force: tuple = (0.0, 0.0, 0.0)

    def sensed(self, f_e) -> tuple:
        """The slave's reported F_e: a force sensor with white noise and a constant bias.

        Parameters
        ----------
        f_e : sequence of 3 float
            The true F_e on the slave (N, N, N m).

        Returns
        -------
        tuple of 3 float
            (F_x, F_y, 0) as the sensor reports it (N, N, N m).
        """
        if self._std > 0:
            n = self._rng.normal(0.0, self._std, 2)
            return (f_e[0] + n[0] + self._bias[0], f_e[1] + n[1] + self._bias[1], 0.0)
        return (f_e[0] + self._bias[0], f_e[1] + self._bias[1], 0.0)

    def observe(self, core, prev_tau) -> None:
        """The slave's sensorless F_e^ before its step (``force_source = "observer"``): from its
        arm (the identified model), its observer's Theta^ and the last step's joint torque.

        Parameters
        ----------
        core : SideCore
            The slave's side: its arm and observer are read.
        prev_tau : ndarray, shape (3,) or None
            The last step's joint torque (N m); None before the first step (nothing is done).
        """
        if not self._observer or prev_tau is None:
            return
        arm = core.arm
        sk = arm.skel
        _, dq = arm.joint_state()
        st = arm.state()
        self.estimate = reaction_force(sk.getMassMatrix(), sk.getGravityForces(), dq, st.J,
                                       core.observer._z[6:9], prev_tau, self._k, self._joint_damping)

    def step(self, own_x_hat, x_d, x_d_next, link, f_ext, safe: bool):
        """-> (x_d, x_d_next, force applied to this side's arm). f_ext: F_h (master) or F_e (slave).

        Parameters
        ----------
        own_x_hat : sequence of 6 float
            This side's estimate (chi^, chi_dot^) (m, m, rad; m/s, m/s, rad/s).
        x_d, x_d_next : sequence of 6 float
            The reference from the link for j and j + 1, as ``own_x_hat``.
        link : Link
            The side's link (``common.wire.link``): its ``peer_force``, ``peer_wave`` and
            ``peer_energy_j`` are read.
        f_ext : array_like, shape (3,)
            F_h (master) or F_e (slave) (N, N, N m).
        safe : bool
            The side is in its safe state.

        Returns
        -------
        x_d, x_d_next : tuple of 6 float
            The reference for the side's controller (the link's own without a coupling).
        force : array_like, shape (3,)
            The force applied to this side's arm (N, N, N m): F_h + F_r on a coupled master,
            ``f_ext`` otherwise.
        """
        c = self.coupling
        if self.side == "master":
            f_h = (float(f_ext[0]), float(f_ext[1]), float(f_ext[2]))
            self.sent_force = f_h
            if c is None:
                self.extra = (f_h, (0.0, 0.0), 0.0, NO_MODEL)
                return x_d, x_d_next, f_ext
            xd, f_r = c.step(own_x_hat, x_d, link.peer_force, link.peer_wave, link.peer_energy_j, safe,
                             peer_model=link.peer_model, operator_force=f_h)
            self.extra = (f_h, c.u, c.send_energy_j, getattr(c, "rendered", NO_MODEL))
            self.record = (f_r, c.energy_j)
            return xd, xd, np.array((f_h[0] + f_r[0], f_h[1] + f_r[1], f_h[2] + f_r[2]))
        f_sent = self.estimate if self._observer else self.sensed(f_ext)
        self.sent_force = f_sent
        if c is None:
            self.extra = (f_sent, (0.0, 0.0), 0.0, NO_MODEL)
            return x_d, x_d_next, f_ext
        xd, xdn = c.step(x_d, link.peer_wave, link.peer_energy_j, f_sent, safe, own=own_x_hat,
                         peer_model=link.peer_model)
        self.extra = (f_sent, c.w, c.send_energy_j, c.model)
        self.record = ((0.0, 0.0, 0.0), c.energy_j)
        return xd, xdn, f_ext

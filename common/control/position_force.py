"""Position-force: the slave tracks the master's delayed motion, the master renders the slave's force.

The master has no position reference in (x, y) (its controller compensates its dynamics and damps
it; phi stays position-coupled) and renders ``force_scale`` times the slave's received F_e on top
of the operator's F_h. The slave integrates the master's received velocity, low-passed, plus its
drift compensation. ``passivity = "tdpa"`` puts the time-domain passivity approach's controllers
on both ports (``common.control.architecture``, ``common.control.passivity``).
"""
from __future__ import annotations

from common.control.architecture import MasterCoupling, SlaveCoupling
from common.kinds import ArchitectureKind, Variant


class ForceRenderingMaster(MasterCoupling):
    """The master's port of position-force: it renders the slave's force."""

    def render(self, v, peer_force, peer_wave) -> tuple:
        """``force_scale`` times the slave's received F_e.

        Parameters
        ----------
        v : tuple of 2 float
            The master's port velocity v_m, low-passed (m/s); unused.
        peer_force : sequence of 3 float
            The slave's reported F_e (N, N, N m).
        peer_wave : sequence of 2 float
            The slave's wave variable (sqrt(W)); unused.

        Returns
        -------
        tuple of 2 float
            The force to render in (x, y) (N).
        """
        k = self.cfg.force_scale
        return (k * peer_force[0], k * peer_force[1])


class VelocityCommandSlave(SlaveCoupling):
    """The slave's port of position-force: it follows the master's velocity (low-passed) and drift.

    Parameters
    ----------
    cfg : ArchitectureConfig
        The ``[architecture]`` section (``port_velocity_cutoff_hz`` sets the low-pass).
    h_s : float
        Sampling period h (s).
    x0 : sequence of float
        The slave's initial task state (chi, chi_dot); its (x, y) (m) start the commanded
        position x_sd.
    """

    def __init__(self, cfg, h_s: float, x0):
        super().__init__(cfg, h_s, x0)
        self._vm = [0.0, 0.0]  # the received master velocity, low-passed

    def commanded_velocity(self, x_d, peer_wave, fs, drift) -> tuple:
        """The master's received velocity, low-passed, plus the drift compensation.

        Parameters
        ----------
        x_d : sequence of 6 float
            The master's state from the link (m, m, rad; m/s, m/s, rad/s).
        peer_wave : sequence of 2 float
            The master's wave variable (sqrt(W)); unused.
        fs : tuple of 2 float
            f_s = -F_e, the slave's push on its environment (N); unused.
        drift : tuple of 2 float
            The drift compensation's velocity (m/s).

        Returns
        -------
        tuple of 2 float
            The commanded velocity v_sd in (x, y) (m/s).
        """
        a = self._v_a
        self._vm[0] += a * (x_d[3] - self._vm[0])
        self._vm[1] += a * (x_d[4] - self._vm[1])
        return (self._vm[0] + drift[0], self._vm[1] + drift[1])


_PF = ("architecture.kind=position-force",)
KIND = ArchitectureKind(
    name="position-force",
    master_coupling=ForceRenderingMaster,
    slave_coupling=VelocityCommandSlave,
    supports_tdpa=True,
    variants=(
        Variant("pf", "position-force, no passivity", (*_PF, "architecture.passivity=off"), table="contact"),
        Variant("pf-tdpa", "position-force + TDPA", (*_PF, "architecture.passivity=tdpa"), table="contact"),
        Variant("pf-tdpa-sensorless", "position-force + TDPA, sensorless F_e (reaction force observer)", (
            *_PF, "architecture.passivity=tdpa", "architecture.force_source=observer"), table="contact"),
        Variant("pf-push", "position-force, no passivity, push (force-source operator)", (
            *_PF, "architecture.passivity=off", "operator.profile=push"), table="contact"),
        Variant("pf-tdpa-push", "position-force + TDPA, push (force-source operator)", (
            *_PF, "architecture.passivity=tdpa", "operator.profile=push"), table="contact"),
    ),
)

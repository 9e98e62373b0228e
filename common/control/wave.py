"""Wave variables (Niemeyer and Slotine) with impedance b on (x, y).

The master renders -F_m but its b v_m part (that is its own damping injection, in its
controller); the slave integrates the commanded velocity decoded from the master's wave and its
own (optionally low-passed) force, plus its drift compensation. Passive for any constant delay
when implemented exactly (``common.control.passivity``).
"""
from __future__ import annotations

import math

from common.control.architecture import MasterCoupling, SlaveCoupling
from common.control.passivity import wave_decode_slave, wave_encode_master
from common.kinds import ArchitectureKind, Variant


class WaveMaster(MasterCoupling):
    """The master's port: encodes its wave u_m, renders the wave force without its b v_m part."""

    def render(self, v, peer_force, peer_wave) -> tuple:
        """-F_m but its b v_m part; sets ``self.u``, the wave the master sends.

        Parameters
        ----------
        v : tuple of 2 float
            The master's port velocity v_m, low-passed (m/s).
        peer_force : sequence of 3 float
            The slave's reported F_e (N, N, N m); unused.
        peer_wave : sequence of 2 float
            The slave's wave variable w, newest (sqrt(W)).

        Returns
        -------
        tuple of 2 float
            The force to render in (x, y) (N).
        """
        b = self.cfg.wave_impedance_nspm
        fm, self.u = wave_encode_master(v, peer_wave, b)
        # the b v_m part of -F_m is the master's own damping injection (in its controller)
        return (-fm[0] - b * v[0], -fm[1] - b * v[1])


class WaveSlave(SlaveCoupling):
    """The slave's port: decodes its commanded velocity and its wave w_s from the master's wave.

    Parameters
    ----------
    cfg : ArchitectureConfig
        The ``[architecture]`` section (``wave_impedance_nspm``, ``wave_force_cutoff_hz``).
    h_s : float
        Sampling period h (s).
    x0 : sequence of float
        The slave's initial task state (chi, chi_dot); its (x, y) (m) start the commanded
        position x_sd.
    """

    def __init__(self, cfg, h_s: float, x0):
        super().__init__(cfg, h_s, x0)
        fc = cfg.wave_force_cutoff_hz
        self._fs_a = 1.0 - math.exp(-2.0 * math.pi * fc * h_s) if fc > 0 else 1.0
        self._fs = [0.0, 0.0]

    def commanded_velocity(self, x_d, peer_wave, fs, drift) -> tuple:
        """The velocity decoded from the master's wave and the slave's (low-passed) force, plus
        the drift compensation; sets ``self.w``, the wave the slave sends.

        Parameters
        ----------
        x_d : sequence of 6 float
            The master's state from the link (m, m, rad; m/s, m/s, rad/s); unused.
        peer_wave : sequence of 2 float
            The master's wave variable u, newest (sqrt(W)).
        fs : tuple of 2 float
            f_s = -F_e, the slave's push on its environment (N).
        drift : tuple of 2 float
            The drift compensation's velocity (m/s).

        Returns
        -------
        tuple of 2 float
            The commanded velocity v_sd in (x, y) (m/s).
        """
        a = self._fs_a
        self._fs[0] += a * (fs[0] - self._fs[0])
        self._fs[1] += a * (fs[1] - self._fs[1])
        v, self.w = wave_decode_slave(peer_wave, self._fs, self.cfg.wave_impedance_nspm)
        return (v[0] + drift[0], v[1] + drift[1])


KIND = ArchitectureKind(
    name="wave",
    master_coupling=WaveMaster,
    slave_coupling=WaveSlave,
    variants=(
        Variant("wave", "wave variables (b = 40 N s/m)", ("architecture.kind=wave", "architecture.passivity=off"),
                table="contact"),
    ),
)

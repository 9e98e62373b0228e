"""Time-domain passivity approach (TDPA): passivity observer and controller at one port.

Sources: Hannaford and Ryu, IEEE TRA 18(1) 2002; Ryu, Kwon, Hannaford, IEEE TRA 20(2) 2004;
Artigas, Ryu, Preusche, Hirzinger, IROS 2011 (the time delay power network: one energy flow
per direction); the reserve is the initial level of an energy tank (Franken et al., IEEE TRO
27(4) 2011). Pure: no I/O, no clock; ``h`` travels with the object.

At a port with power P(n) = f(n) . v(n) (P > 0: into the channel), the observer keeps
E_in = h sum max(P, 0) and E_out = h sum max(-P, 0), both non-decreasing. E_in crosses the
channel with every packet (cumulative: a lost packet loses nothing). The receiver's
observer of that flow is W = reserve + E_in,remote (newest received) - E_out,local: the
energy still in the channel (the tank level). The controller lets out at most W per step:
- impedance port (outputs a force f for a measured velocity v): f' = f - alpha v with
  alpha >= 0 just large enough that h f'.v <= W (series damping);
- admittance port (outputs a velocity v for a measured force f): v' = v - beta f with
  beta >= 0 just large enough that h f.v' <= W.
"""
from __future__ import annotations

import math


def _dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1]


class PortEnergy:
    """Passivity observer of one port: cumulative input and output energy (J).

    Parameters
    ----------
    h_s : float
        Sampling period h (s).

    Attributes
    ----------
    e_in_j : float
        E_in = h sum max(P, 0), energy into the channel so far (J).
    e_out_j : float
        E_out = h sum max(-P, 0), energy out of the channel so far (J).
    """

    __slots__ = ("h_s", "e_in_j", "e_out_j")

    def __init__(self, h_s: float):
        self.h_s = h_s
        self.e_in_j = 0.0
        self.e_out_j = 0.0

    def add(self, power_w: float) -> None:
        """One step of power P (> 0 into the channel).

        Parameters
        ----------
        power_w : float
            Power P(n) = f(n) . v(n) at the port this step (W); > 0 adds to ``e_in_j``,
            < 0 to ``e_out_j``.
        """
        if power_w > 0.0:
            self.e_in_j += power_w * self.h_s
        else:
            self.e_out_j -= power_w * self.h_s


def limit_output_force(f, v, available_j: float, h_s: float) -> tuple[tuple[float, float], float]:
    """Impedance-type passivity controller: (f', alpha) with f' = f - alpha v and
    h max(f'.v, 0) <= max(available_j, 0); alpha = 0 while the step's output fits.

    Parameters
    ----------
    f : sequence of 2 float
        Force the port would output (N).
    v : sequence of 2 float
        Measured velocity at the port (m/s).
    available_j : float
        Energy W the port may let out this step (J); below 0 counts as 0.
    h_s : float
        Sampling period h (s).

    Returns
    -------
    f_out : tuple of 2 float
        The limited force f' (N).
    alpha : float
        The series damping applied (N s/m), >= 0.
    """
    out = h_s * _dot(f, v)
    room = max(available_j, 0.0)
    vv = _dot(v, v)
    if out <= room or vv <= 0.0:
        return (f[0], f[1]), 0.0
    alpha = (out - room) / (h_s * vv)
    return (f[0] - alpha * v[0], f[1] - alpha * v[1]), alpha


def limit_output_velocity(v, f, available_j: float, h_s: float) -> tuple[tuple[float, float], float]:
    """Admittance-type passivity controller: (v', beta) with v' = v - beta f and
    h max(f.v', 0) <= max(available_j, 0).

    Parameters
    ----------
    v : sequence of 2 float
        Velocity the port would output (m/s).
    f : sequence of 2 float
        Measured force at the port (N).
    available_j : float
        Energy W the port may let out this step (J); below 0 counts as 0.
    h_s : float
        Sampling period h (s).

    Returns
    -------
    v_out : tuple of 2 float
        The limited velocity v' (m/s).
    beta : float
        The admittance applied (m/(N s)), >= 0.
    """
    out = h_s * _dot(f, v)
    room = max(available_j, 0.0)
    ff = _dot(f, f)
    if out <= room or ff <= 0.0:
        return (v[0], v[1]), 0.0
    beta = (out - room) / (h_s * ff)
    return (v[0] - beta * f[0], v[1] - beta * f[1]), beta


def wave_encode_master(v, w_received, b: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Wave variables at the master (Niemeyer and Slotine 1991; u = (b v + F)/sqrt(2b),
    w = (b v - F)/sqrt(2b), power v.F = (u^2 - w^2)/2): from the master's velocity and
    the received w, the force F_m = b v - sqrt(2b) w the channel takes from the master,
    and the u to send, u = sqrt(2b) v - w.

    Parameters
    ----------
    v : sequence of 2 float
        The master's velocity (m/s).
    w_received : sequence of 2 float
        The newest wave variable w received from the slave (sqrt(W)).
    b : float
        Wave impedance (N s/m), > 0.

    Returns
    -------
    F_m : tuple of 2 float
        The force the channel takes from the master (N).
    u : tuple of 2 float
        The wave variable to send to the slave (sqrt(W)).
    """
    r = math.sqrt(2.0 * b)
    fm = (b * v[0] - r * w_received[0], b * v[1] - r * w_received[1])
    u = (r * v[0] - w_received[0], r * v[1] - w_received[1])
    return fm, u


def wave_decode_slave(u_received, f, b: float) -> tuple[tuple[float, float], tuple[float, float]]:
    """Wave variables at the slave: from the received u and the slave's force on its
    environment f, the commanded velocity v = (sqrt(2b) u - f) / b and the w to send,
    w = u - sqrt(2/b) f.

    Parameters
    ----------
    u_received : sequence of 2 float
        The newest wave variable u received from the master (sqrt(W)).
    f : sequence of 2 float
        The slave's force on its environment (N).
    b : float
        Wave impedance (N s/m), > 0.

    Returns
    -------
    v : tuple of 2 float
        The commanded velocity of the slave (m/s).
    w : tuple of 2 float
        The wave variable to send to the master (sqrt(W)).
    """
    r = math.sqrt(2.0 * b)
    v = ((r * u_received[0] - f[0]) / b, (r * u_received[1] - f[1]) / b)
    w = (u_received[0] - (2.0 / r) * f[0], u_received[1] - (2.0 / r) * f[1])
    return v, w

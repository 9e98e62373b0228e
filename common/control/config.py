"""The ``[observer]`` and ``[controller]`` sections: AESO, DSMC (per side), PD, safe state."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from common.errors import ConfigError, positive, positive_all
from common.kinds import CONTROLLERS
from common.plant.config import Vec3

# a Vec3 of zeros as an override value (``controller.master.damping=[0.0, 0.0, 0.0]``)
OFF3 = "[0.0, 0.0, 0.0]"

ObserverForm = Literal["printed", "symmetric", "right", "constant", "kalman"]


@dataclass
class ObserverConfig:
    """AESO (13)-(17). ``form`` selects T_j in (15)-(16):
    printed = (I+theta) P (unstable), symmetric = (I+theta)^1/2 P (I+theta)^1/2,
    right = P (I+theta), constant = scalar theta = constant_theta,
    kalman = theta = 0 (plain Kalman ESO)."""
    form: ObserverForm = "right"
    # R-bar = r^2 I: the paper's 2 mm
    measurement_std_m: float = 0.002
    # Q-bar = q^2 I (Q = diag(h^4, h^2, 1) Q-bar, (17))
    process_std: float = 0.1
    # P0 = diag(p_pos^2, p_vel^2, p_dist^2) per axis
    p0_std: Vec3 = (0.005, 0.05, 0.04)
    constant_theta: float = 2.5
    # refuse an observer whose error dynamics have spectral radius >= 1 unless set
    allow_unstable: bool = False

    def __post_init__(self):
        positive("measurement_std_m", self.measurement_std_m)
        positive("process_std", self.process_std)
        positive_all("p0_std", self.p0_std)
        positive("constant_theta", self.constant_theta, allow_zero=True)

@dataclass
class DSMCConfig:
    """Discrete sliding surface (54), reaching law (82)-(83), control law (84),
    and the changes that make the loop sound (see README, 'Making it sound')."""
    lambda1: Vec3 = (0.3, 0.2, 0.2)          # Lambda = [diag(lambda1), diag(lambda2)]
    lambda2: Vec3 = (0.05, 0.02, 0.02)
    reaching_gain: float = 0.15              # lambda in (82)
    delta: float = 0.25
    phi: float = 20.0
    gamma: float = 10.0
    sigma: float = 1.0
    p: float = 350.0
    reaching: Literal["tanh", "sign"] = "tanh"
    # damping injection -B chi_dot^ added to u (N s/m, N s/m, N m s/rad); 0 = as printed
    damping: Vec3 = (0.0, 0.0, 0.0)
    # first-order low-pass on the received reference X_d; 0 = off (as printed)
    reference_cutoff_hz: float = 0.0
    # compensate the estimated lumped disturbance (- M_o Theta-hat in (84))
    compensate_disturbance: bool = True
    # first-order low-pass on Theta-hat before it is compensated; 0 = off (as printed)
    disturbance_cutoff_hz: float = 0.0
    # first-order low-pass on the own velocity estimate used in s and the damping; 0 = off
    velocity_cutoff_hz: float = 0.0

    def __post_init__(self):
        positive_all("lambda1", self.lambda1)
        positive_all("lambda2", self.lambda2)
        positive("reaching_gain", self.reaching_gain, allow_zero=True)
        if not 0 < self.delta <= 1:
            raise ConfigError("delta", f"must be in (0, 1], got {self.delta}")
        positive("phi", self.phi, allow_zero=True)
        positive("gamma", self.gamma)
        positive("sigma", self.sigma)
        positive("p", self.p, allow_zero=True)
        positive_all("damping", self.damping, allow_zero=True)
        positive("reference_cutoff_hz", self.reference_cutoff_hz, allow_zero=True)
        positive("disturbance_cutoff_hz", self.disturbance_cutoff_hz, allow_zero=True)
        positive("velocity_cutoff_hz", self.velocity_cutoff_hz, allow_zero=True)

@dataclass
class PDConfig:
    """Delayed task-space PD with local damping and gravity compensation (baseline)."""
    kp: Vec3 = (200.0, 200.0, 20.0)
    kd: Vec3 = (10.0, 10.0, 1.0)
    damping: Vec3 = (40.0, 40.0, 2.0)
    gravity_compensation: bool = True

    def __post_init__(self):
        positive_all("kp", self.kp, allow_zero=True)
        positive_all("kd", self.kd, allow_zero=True)
        positive_all("damping", self.damping, allow_zero=True)

def sound_master_dsmc() -> DSMCConfig:
    """The default master DSMC: the paper's surface (54) and tanh reaching law with
    the index term (82)-(83), with noise-aware gains (reaching bandwidth
    p + lambda/(sigma h) = 25 /s instead of 500 /s), damping injection (the only
    damping in the delayed loop), a 1 Hz low-passed reference (whose next value
    gives X_d(j+1) causally) and low-passed Theta^ (5 Hz) and velocity (20 Hz)
    inputs. README 'Making it sound' has the ablation behind each choice."""
    return DSMCConfig(p=18.75, reaching_gain=0.00625, damping=(40.0, 40.0, 2.0),
                      reference_cutoff_hz=1.0, disturbance_cutoff_hz=5.0, velocity_cutoff_hz=20.0)

def sound_slave_dsmc() -> DSMCConfig:
    """The default slave DSMC: stiffer (40 /s), no damping and only a light 3 Hz
    reference filter, so it tracks the master with little added lag; the master's
    damping alone breaks the marginal delayed loop."""
    return DSMCConfig(p=30.0, reaching_gain=0.01, reference_cutoff_hz=3.0,
                      disturbance_cutoff_hz=5.0, velocity_cutoff_hz=20.0)

@dataclass
class ControllerConfig:
    """The ``[controller]`` section: the law (``kind``, a registered controller kind,
    ``common.kinds``) and its settings."""
    kind: str = "dsmc"
    # per side; DSMCConfig() alone is the law exactly as printed
    master: DSMCConfig = field(default_factory=sound_master_dsmc)
    slave: DSMCConfig = field(default_factory=sound_slave_dsmc)
    pd: PDConfig = field(default_factory=PDConfig)
    # the settings of a kind that brings its own ([controller.params]; its build reads them)
    params: dict = field(default_factory=dict)
    # safe state (no fresh packet for the watchdog timeout): the reference is frozen
    # at the side's own position and this damping is added (N s/m, N s/m, N m s/rad)
    safe_damping: Vec3 = (40.0, 40.0, 2.0)

    def __post_init__(self):
        positive_all("safe_damping", self.safe_damping, allow_zero=True)
        CONTROLLERS.get(self.kind)  # an unknown kind names the field and the known ones

"""Every setting of a run, as typed dataclasses: the one source of defaults.

A scenario TOML file mirrors this tree (``[arm]``, ``[observer]``, ...); CLI
``--set section.key=value`` overrides are applied on top. Values are checked
in ``__post_init__`` and a bad one raises ``ConfigError`` naming the field.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from common.errors import ConfigError

Vec3 = tuple[float, float, float]


def _positive(name: str, value: float, allow_zero: bool = False) -> None:
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ConfigError(name, f"must be {'>= 0' if allow_zero else '> 0'}, got {value}")


def _positive_all(name: str, values, allow_zero: bool = False) -> None:
    for i, v in enumerate(values):
        _positive(f"{name}[{i}]", v, allow_zero)


@dataclass
class ArmConfig:
    """The planar 3R arm of section 4 (both sides identical)."""
    link_lengths_m: Vec3 = (2.05, 2.05, 0.5)
    # uniform rods
    link_masses_kg: Vec3 = (1.0, 1.0, 0.3)
    joint_damping_nms_per_rad: float = 0.5
    gravity_mps2: float = 9.81
    # well-conditioned start: hand at 4.31 m of 4.6 m reach, cond(J) = 12
    q0_rad: Vec3 = (0.5, 0.6, 0.4)
    # B_q(t) = a sin(w t + phase): 0.3 sin 1.5t, 0.2 cos 1.1t, 0.1 sin 2.3t N m
    disturbance_amplitude_nm: Vec3 = (0.3, 0.2, 0.1)
    disturbance_freq_radps: Vec3 = (1.5, 1.1, 2.3)
    disturbance_phase_rad: Vec3 = (0.0, math.pi / 2, 0.0)
    # the controller's model has these masses times this factor (model error)
    nominal_mass_factor: float = 0.8

    def __post_init__(self):
        _positive_all("link_lengths_m", self.link_lengths_m)
        _positive_all("link_masses_kg", self.link_masses_kg)
        _positive("joint_damping_nms_per_rad", self.joint_damping_nms_per_rad, allow_zero=True)
        _positive("nominal_mass_factor", self.nominal_mass_factor)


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
        _positive("measurement_std_m", self.measurement_std_m)
        _positive("process_std", self.process_std)
        _positive_all("p0_std", self.p0_std)
        _positive("constant_theta", self.constant_theta, allow_zero=True)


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
        _positive_all("lambda1", self.lambda1)
        _positive_all("lambda2", self.lambda2)
        _positive("reaching_gain", self.reaching_gain, allow_zero=True)
        if not 0 < self.delta <= 1:
            raise ConfigError("delta", f"must be in (0, 1], got {self.delta}")
        _positive("phi", self.phi, allow_zero=True)
        _positive("gamma", self.gamma)
        _positive("sigma", self.sigma)
        _positive("p", self.p, allow_zero=True)
        _positive_all("damping", self.damping, allow_zero=True)
        _positive("reference_cutoff_hz", self.reference_cutoff_hz, allow_zero=True)
        _positive("disturbance_cutoff_hz", self.disturbance_cutoff_hz, allow_zero=True)
        _positive("velocity_cutoff_hz", self.velocity_cutoff_hz, allow_zero=True)


@dataclass
class PDConfig:
    """Delayed task-space PD with local damping and gravity compensation (baseline)."""
    kp: Vec3 = (200.0, 200.0, 20.0)
    kd: Vec3 = (10.0, 10.0, 1.0)
    damping: Vec3 = (40.0, 40.0, 2.0)
    gravity_compensation: bool = True

    def __post_init__(self):
        _positive_all("kp", self.kp, allow_zero=True)
        _positive_all("kd", self.kd, allow_zero=True)
        _positive_all("damping", self.damping, allow_zero=True)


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
    kind: Literal["dsmc", "pd"] = "dsmc"
    # per side; DSMCConfig() alone is the law exactly as printed
    master: DSMCConfig = field(default_factory=sound_master_dsmc)
    slave: DSMCConfig = field(default_factory=sound_slave_dsmc)
    pd: PDConfig = field(default_factory=PDConfig)
    # safe state (no fresh packet for the watchdog timeout): the reference is frozen
    # at the side's own position and this damping is added (N s/m, N s/m, N m s/rad)
    safe_damping: Vec3 = (40.0, 40.0, 2.0)

    def __post_init__(self):
        _positive_all("safe_damping", self.safe_damping, allow_zero=True)


@dataclass
class OperatorConfig:
    """Operator force F_h on the master's end effector (task space, N, N, N m)."""
    profile: Literal["sine", "none"] = "sine"
    # F_h = a sin(w t) for 0 <= t < release_s, then 0
    amplitude_n: Vec3 = (5.0, 3.0, 0.0)
    freq_radps: Vec3 = (0.5, 0.3, 0.0)
    release_s: float = 20.0
    # measured: a force sensor feeds F_h to the observer as a known input and the
    # controller does not cancel it; lumped: as printed, F_h is part of Theta
    force_input: Literal["measured", "lumped"] = "measured"

    def __post_init__(self):
        _positive("release_s", self.release_s, allow_zero=True)

    def force(self, t_s: float) -> np.ndarray:
        if self.profile == "none" or t_s >= self.release_s:
            return np.zeros(3)
        # math.sin on the 3 components (numpy's per-call overhead dominates at size 3;
        # same values as np.sin)
        a, w = self.amplitude_n, self.freq_radps
        return np.array([a[0] * math.sin(w[0] * t_s), a[1] * math.sin(w[1] * t_s), a[2] * math.sin(w[2] * t_s)])


@dataclass
class EnvironmentConfig:
    """Environment force F_e on the slave: free space, or a wall x <= wall_x_m."""
    kind: Literal["free", "wall"] = "free"
    wall_x_m: float = 3.0
    stiffness_npm: float = 2000.0
    damping_nspm: float = 20.0

    def force(self, chi: np.ndarray, chi_dot: np.ndarray) -> np.ndarray:
        """F_e as it acts on the slave (pushing it back out of the wall)."""
        if self.kind == "free" or chi[0] <= self.wall_x_m:
            return np.zeros(3)
        pen = chi[0] - self.wall_x_m
        return np.array([-(self.stiffness_npm * pen + self.damping_nspm * max(chi_dot[0], 0.0)), 0.0, 0.0])


@dataclass
class SimConfig:
    h_s: float = 0.001
    duration_s: float = 30.0
    # white Gaussian noise on the task-position measurement Y = chi + n (9)
    noise_std_m: float = 0.0002
    seed: int = 0
    # |u| above this is divergence (N)
    divergence_force_n: float = 1e5

    def __post_init__(self):
        _positive("h_s", self.h_s)
        if self.h_s > 0.1:
            raise ConfigError("h_s", f"must be <= 0.1 s, got {self.h_s}")
        _positive("duration_s", self.duration_s)
        _positive("noise_std_m", self.noise_std_m, allow_zero=True)
        _positive("divergence_force_n", self.divergence_force_n)


# -- the network and the processes -------------------------------------------

from netem.core import Impairment  # noqa: E402  (after the control sections on purpose)
from common.link import LinkConfig  # noqa: E402
from common.transport import ZenohConfig  # noqa: E402


@dataclass
class NetworkConfig:
    """Per-direction impairment: a table of Impairment fields or tc-netem text,
    e.g. m2s = "delay 300ms 20ms loss 1%"."""
    # master -> slave (what the slave receives)
    m2s: Impairment = field(default_factory=lambda: Impairment(delay_ms=300.0))
    # slave -> master
    s2m: Impairment = field(default_factory=lambda: Impairment(delay_ms=300.0))
    # seed of the emulator's randomness (each direction derives its own stream)
    seed: int = 1
    # optional scripted timeline per direction (netem/timeline.py): a timeline TOML
    # path, inline TOML text, or a table; without its own `base` it starts from m2s/s2m
    m2s_timeline: str | dict = ""
    s2m_timeline: str | dict = ""

    def __post_init__(self):
        for d in ("m2s", "s2m"):  # a bad timeline fails at load, naming the field
            try:
                self.timeline(d)
            except ConfigError as exc:
                raise ConfigError(f"{d}_timeline.{exc.field}", exc.reason) from None

    def timeline(self, direction: str):
        """The direction's ``netem.timeline.Timeline``, or None when none is set."""
        import tomllib
        from pathlib import Path

        from common.dataclass_io import load_toml
        from netem.timeline import Timeline

        spec = getattr(self, f"{direction}_timeline")
        if not spec:
            return None
        if isinstance(spec, str):
            try:
                spec = tomllib.loads(spec) if "\n" in spec or "=" in spec else load_toml(Path(spec))
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError("toml", f"not valid TOML: {exc}") from None
        return Timeline.from_dict(spec, None if "base" in spec else getattr(self, direction))


@dataclass
class RealtimeConfig:
    """Pacing and publication of the real-time processes."""
    telemetry_rate_hz: float = 50.0
    # SCHED_FIFO when permitted (root or CAP_SYS_NICE)
    realtime_priority: bool = False
    spin_us: float = 200.0
    # without SCHED_FIFO, ask the fair scheduler for this time slice (us; 0 = the kernel's
    # default, 1.4 ms here): a waking loop then waits less behind other tasks
    fair_slice_us: float = 100.0
    # telemetry is built on the loop thread only when this much time is left before the
    # loop starts to spin for the next deadline (else a later step sends it)
    telemetry_slack_us: float = 500.0
    # wait this long for the peer's liveliness token before saying it is unreachable
    peer_timeout_s: float = 5.0
    # run for this long and exit (0 = until Ctrl-C)
    duration_s: float = 0.0
    # emulator on: the sides read net/<peer>/state; off: <peer>/state directly
    use_netem: bool = True
    # shared HMAC key for state packets (or env BILATERAL_KEY); empty = no tag
    key: str = ""

    def __post_init__(self):
        _positive("telemetry_rate_hz", self.telemetry_rate_hz)
        _positive("spin_us", self.spin_us, allow_zero=True)
        _positive("telemetry_slack_us", self.telemetry_slack_us, allow_zero=True)
        if not (self.fair_slice_us == 0 or 100.0 <= self.fair_slice_us <= 100_000.0):
            raise ConfigError("fair_slice_us", f"must be 0 (kernel default) or in [100, 100000] us, "
                                               f"got {self.fair_slice_us}")
        _positive("peer_timeout_s", self.peer_timeout_s)
        _positive("duration_s", self.duration_s, allow_zero=True)


@dataclass
class Scenario:
    """Everything a run needs; a TOML scenario file mirrors it section by section."""
    name: str = "paper"
    sim: SimConfig = field(default_factory=SimConfig)
    arm: ArmConfig = field(default_factory=ArmConfig)
    observer: ObserverConfig = field(default_factory=ObserverConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    environment: EnvironmentConfig = field(default_factory=EnvironmentConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)

    @property
    def h_s(self) -> float:
        return self.sim.h_s

    @property
    def steps(self) -> int:
        return int(round(self.sim.duration_s / self.sim.h_s))

    @property
    def h_ns(self) -> int:
        return int(round(self.sim.h_s * 1e9))


SCENARIO_DIR = __import__("pathlib").Path(__file__).with_name("scenarios")


def builtin_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(name_or_path: str | None = "paper", overrides: list[str] | None = None,
                  extra: dict | None = None) -> Scenario:
    """A built-in scenario name or a TOML path, then ``extra`` (a dict merged on
    top, e.g. from CLI flags), then ``section.key=value`` overrides."""
    from pathlib import Path

    from common.dataclass_io import apply_overrides, from_dict, load_toml, merge

    data: dict = {}
    if name_or_path:
        path = Path(name_or_path)
        if not path.suffix and (SCENARIO_DIR / f"{name_or_path}.toml").exists():
            path = SCENARIO_DIR / f"{name_or_path}.toml"
        elif not path.exists():
            raise ConfigError("scenario", f"'{name_or_path}' is neither a file nor a built-in "
                              f"scenario ({', '.join(builtin_scenarios())})")
        data = load_toml(path)
        data.setdefault("name", path.stem)
    if extra:
        data = merge(data, extra)
    if overrides:
        data = apply_overrides(data, overrides)
    return from_dict(Scenario, data)

"""A run as one typed tree: the scenario, assembled from the sections beside their code.

A scenario TOML file mirrors ``Scenario`` (``[arm]``, ``[observer]``, ...); CLI ``--set
section.key=value`` overrides are applied on top. Values are checked in ``__post_init__``
and a bad one raises ``ConfigError`` naming the field. Each section lives beside the
code it configures (``ArmConfig`` in ``common.plant.config``, ``LinkConfig`` in
``common.wire.link``, ...); the operator's task and the environment are sections of
the scenario itself (what the experiment is), turned into forces by ``master.operator``
and the environment kinds (``slave.wall``, ``slave.free_space``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from common.control.architecture import ArchitectureConfig
from common.control.config import ControllerConfig, ObserverConfig
from common.errors import ConfigError, positive, positive_all
from common.kinds import ENVIRONMENTS
from common.plant.config import ArmConfig, Vec3
from common.runtime.loop import RealtimeConfig
from common.runtime.transport import ZenohConfig
from common.wire.link import LinkConfig
from netem.network import NetworkConfig


@dataclass
class OperatorConfig:
    """Operator force F_h on the master's end effector (task space, N, N, N m), ``master.operator``.

    profile sine: F_h = a sin(w t) (the paper's); push: a force along ``direction`` following
    ``push_profile_n``; hand: a human arm, F_h = K_h (x_hand - x_m) + B_h (v_hand - v_m) in
    (x, y), with x_hand = x_m(0) + offset(t) direction, offset from ``hand_path_m``; none: 0.
    Profiles are [[t_s, value], ...] waypoints, eased (cosine) between them, held after the
    last. Every profile gives F_h = 0 from release_s on (the operator lets go)."""
    profile: Literal["sine", "push", "hand", "none"] = "sine"
    # F_h = a sin(w t) for 0 <= t < release_s, then 0
    amplitude_n: Vec3 = (5.0, 3.0, 0.0)
    freq_radps: Vec3 = (0.5, 0.3, 0.0)
    release_s: float = 20.0
    # measured: a force sensor feeds F_h to the observer as a known input and the
    # controller does not cancel it; lumped: as printed, F_h is part of Theta
    force_input: Literal["measured", "lumped"] = "measured"
    # push / hand: the direction of the push (x, y; normalised)
    direction: tuple[float, float] = (1.0, 0.0)
    push_profile_n: list[tuple[float, float]] = field(default_factory=lambda: [(0.0, 0.0)])
    hand_path_m: list[tuple[float, float]] = field(default_factory=lambda: [(0.0, 0.0)])
    # human arm impedance (Hogan; Kuchenbecker et al.: K_h 200-1000 N/m, B_h 5-20 N s/m)
    hand_stiffness_npm: float = 500.0
    hand_damping_nspm: float = 10.0
    # the drag mode's virtual spring (commanded over master/operator) is saturated to this
    # (N, N, N m): 10x the paper's scripted F_h
    max_force_n: Vec3 = (50.0, 50.0, 5.0)

    def __post_init__(self):
        positive("release_s", self.release_s, allow_zero=True)
        if not all(math.isfinite(v) for v in self.direction) or math.hypot(*self.direction) < 1e-9:
            raise ConfigError("direction", f"must be a finite non-zero 2D vector, got {self.direction}")
        for name in ("push_profile_n", "hand_path_m"):
            pts = getattr(self, name)
            if not pts:
                raise ConfigError(name, "needs at least one [t_s, value] point")
            ts = [p[0] for p in pts]
            if not all(math.isfinite(t) and math.isfinite(v) for t, v in pts) or ts[0] < 0 \
                    or any(b <= a for a, b in zip(ts, ts[1:])):
                raise ConfigError(name, f"times must be finite, >= 0 and increasing, got {ts}")
        positive("hand_stiffness_npm", self.hand_stiffness_npm, allow_zero=True)
        positive("hand_damping_nspm", self.hand_damping_nspm, allow_zero=True)
        positive_all("max_force_n", self.max_force_n)


@dataclass
class EnvironmentConfig:
    """Environment force F_e on the slave: ``kind`` is a registered environment kind
    (``common.kinds``): free space, or a wall (``slave.wall``): the half-plane
    n . (p - p0) > 0 with n = ``normal`` (into the wall, normalised) and p0 = (wall_x_m,
    wall_y_m); the defaults make it the wall x >= wall_x_m. ``params``: the settings of a
    kind that brings its own (``[environment.params]``)."""
    kind: str = "free"
    wall_x_m: float = 3.0
    wall_y_m: float = 0.0
    normal: tuple[float, float] = (1.0, 0.0)
    stiffness_npm: float = 2000.0
    damping_nspm: float = 20.0
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        ENVIRONMENTS.get(self.kind)  # an unknown kind names the field and the known ones
        if not all(math.isfinite(v) for v in self.normal) or math.hypot(*self.normal) < 1e-9:
            raise ConfigError("normal", f"must be a finite non-zero 2D vector, got {self.normal}")
        for name in ("wall_x_m", "wall_y_m"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(name, f"must be finite, got {getattr(self, name)}")
        positive("stiffness_npm", self.stiffness_npm, allow_zero=True)
        positive("damping_nspm", self.damping_nspm, allow_zero=True)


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
        positive("h_s", self.h_s)
        if self.h_s > 0.1:
            raise ConfigError("h_s", f"must be <= 0.1 s, got {self.h_s}")
        positive("duration_s", self.duration_s)
        positive("noise_std_m", self.noise_std_m, allow_zero=True)
        positive("divergence_force_n", self.divergence_force_n)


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
    architecture: ArchitectureConfig = field(default_factory=ArchitectureConfig)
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


SCENARIO_DIR = Path(__file__).with_name("scenarios")


def builtin_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(name_or_path: str | None = "paper", overrides: list[str] | None = None,
                  extra: dict | None = None) -> Scenario:
    """A built-in scenario name or a TOML path, then ``extra`` (a dict merged on
    top, e.g. from CLI flags), then ``section.key=value`` overrides."""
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

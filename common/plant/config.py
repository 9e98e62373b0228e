"""The ``[arm]`` section: the planar 3R arm of section 4 (both sides identical)."""
from __future__ import annotations

import math
from dataclasses import dataclass

from common.errors import ConfigError, positive, positive_all

Vec3 = tuple[float, float, float]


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
    # actuator limits, the command is saturated to these before it reaches the arm. The
    # paper scenario peaks at |u| = (14, 31, 4.2) and |tau| = (67, 24, 2.9); with 2 mm of
    # sensor noise at (45, 63, 10) and (221, 115, 18). Task force (N, N, N m):
    max_task_force_n: Vec3 = (150.0, 150.0, 20.0)
    # joint torque (N m per joint)
    max_joint_torque_nm: Vec3 = (300.0, 150.0, 25.0)
    # the reference's wrist point (the hand minus the last link) is kept within this fraction
    # of l1 + l2 (and as far from |l1 - l2|): away from the elbow's singularities, where the
    # task-space model breaks down. The paper scenario reaches 0.977.
    workspace_fraction: float = 0.98
    # the drives' command watchdog: a drive that gets no new command for this long (a stalled
    # controller) stops holding its last torque and engages the joint's holding brake, as
    # industrial servo drives do (safe stop). Up to it a late controller's arm moves under the
    # held torque; 3 s of held torque swung joint 2 through 7.9 rad and the side diverged
    drive_timeout_ms: float = 250.0
    # the holding brakes' rated torque per joint (N m): engaged, a joint takes up to this much
    # friction, so a moving arm slides to rest (at 1 rad/s: the elbow in 9 mrad and 19 ms, the
    # shoulder in 22 mrad and 46 ms) and a load above it slips. Rated as the drives' limits
    # (max_joint_torque_nm): 5.7x the shoulder's gravity load at full reach (53 N m)
    brake_torque_nm: Vec3 = (300.0, 150.0, 25.0)

    def __post_init__(self):
        positive_all("link_lengths_m", self.link_lengths_m)
        positive_all("link_masses_kg", self.link_masses_kg)
        positive("joint_damping_nms_per_rad", self.joint_damping_nms_per_rad, allow_zero=True)
        positive("nominal_mass_factor", self.nominal_mass_factor)
        positive_all("max_task_force_n", self.max_task_force_n)
        positive_all("max_joint_torque_nm", self.max_joint_torque_nm)
        positive("drive_timeout_ms", self.drive_timeout_ms)
        positive_all("brake_torque_nm", self.brake_torque_nm)
        if not 0.5 < self.workspace_fraction <= 1.0:
            raise ConfigError("workspace_fraction", f"must be in (0.5, 1], got {self.workspace_fraction}")

"""The paper's architecture: each side tracks the other's delayed state (position-position).

The packets' force channel is carried but unused: no coupling is built, so the step is exactly
the paper's (``common.control.architecture``).
"""
from __future__ import annotations

from common.kinds import ArchitectureKind, Variant

KIND = ArchitectureKind(
    name="position-position",
    variants=(
        Variant("pp-measured", "position-position (paper: its slave, F_e measured)", (
            "architecture.kind=position-position", "architecture.passivity=off",
            "architecture.slave_force_input=measured"), table="contact"),
        Variant("pp-lumped", "position-position, F_e lumped (stiff slave)", (
            "architecture.kind=position-position", "architecture.passivity=off"), table="contact"),
    ),
)

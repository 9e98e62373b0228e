"""The slave's pieces for the shared side loop: the environment's force F_e (its registered kind)."""
from common.kinds import ENVIRONMENTS
from common.parts import SideParts
from common.wire.packet import Side

PARTS = SideParts(
    side=Side.SLAVE,
    force_source=lambda scenario: ENVIRONMENTS.get(scenario.environment.kind).force_source(scenario.environment),
)

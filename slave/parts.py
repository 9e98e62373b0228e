"""The slave's pieces for the shared side loop: the environment's force F_e."""
from common.parts import SideParts
from common.wire.packet import Side
from slave.environment import EnvironmentSource

PARTS = SideParts(
    side=Side.SLAVE,
    force_source=lambda scenario: EnvironmentSource(scenario.environment),
)

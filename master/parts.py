"""The master's pieces for the shared side loop: the operator's force F_h and its command key."""
from common.parts import SideParts
from common.wire.packet import Side
from master.operator import OperatorSource

PARTS = SideParts(
    side=Side.MASTER,
    force_source=lambda scenario: OperatorSource(scenario.operator, scenario.h_s),
    command_key="master_operator",
)

"""`bilateral master`: the master arm in real time (operator force: master.operator)."""
from common.runtime.shell import side_command
from master.parts import PARTS

add_arguments, run = side_command(PARTS)

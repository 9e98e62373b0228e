"""`bilateral slave`: the slave arm in real time (environment force: slave.environment)."""
from common.runtime.shell import side_command
from slave.parts import PARTS

add_arguments, run = side_command(PARTS)

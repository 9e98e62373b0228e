"""`python -m netem` == `bilateral netem`."""
import sys

from common.cli import main
from common.node import exit_process

exit_process(main(["netem", *sys.argv[1:]]))

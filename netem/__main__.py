"""`python -m netem` == `bilateral netem`."""
import sys

from common.cli import main
from common.runtime.shell import exit_process

exit_process(main(["netem", *sys.argv[1:]]))
